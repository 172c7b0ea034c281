"""Training throughput: ``python -m bench.train [--data DIR] [--steps N] [--gpu-presets paper,default]``.

CPU: the ``tiny`` preset, (a) the whole training step as ``fit`` runs it (episode loading included, the preset's
``train.workers``) and (b) the optimiser step alone on one fixed batch (forward, NLL, backward, clip, AdamW);
steps/s, episodes/s and memory: the process's peak RSS (``resource.getrusage``) and its growth over the timed steps.

Both with each Sinkhorn implementation (``model.sinkhorn_impl``: ``"log"``, SuperGlue's log-space iterations with
autograd through them, and ``"matvec"``, matrix-vector products with an analytic backward pass; same values up to
float32 rounding), side by side in one run, and their ratio.

GPU (when CUDA is available): each of ``--gpu-presets`` (default ``paper``) with its AMP setting (``train.amp``:
bf16 where supported), the optimiser step on one fixed batch of ``train.batch_size`` episodes built once on the CPU
(episode building for the paper preset is the data workers' job and not part of this number); steps/s, episodes/s,
``torch.cuda.max_memory_allocated``, for both Sinkhorn implementations. Without CUDA it prints one line saying the
GPU part was skipped.

Without ``--data`` a fake dataset is rendered into a temporary folder (``generator.testing.make_fake_dataset``).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

__all__ = ["main"]

#: The Sinkhorn implementations timed side by side (``model.sinkhorn_impl``).
IMPLS = ("log", "matvec")


def _rss_mb() -> float:
    """Current resident set size (MB), from /proc (Linux) or the peak as a fallback."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return _peak_rss_mb()


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _optim_step_fn(cfg, device: torch.device):
    """(model, step(batch) -> loss) as ``trainer.fit`` does one step (AMP per ``train.amp`` on CUDA)."""
    from trainer.fit import amp_dtype, configure_optimizer
    from trainer.model.net import build_model, matching_loss

    torch.manual_seed(cfg.seed)
    model = build_model(cfg).to(device).train()
    opt = configure_optimizer(model, cfg.optim, device)
    dtype = amp_dtype(cfg, device)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)

    def step(batch) -> torch.Tensor:
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            out = model(batch)
            loss, _ = matching_loss(out, batch, cfg.model.match_loss_balance, cfg.model.unmatched_margin,
                                         cfg.model.match_positives)
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip or 1e9)
        scaler.step(opt)
        scaler.update()
        opt.zero_grad(set_to_none=True)
        return loss.detach()

    return model, step, dtype


def bench_fixed_batch(cfg, batch, device: torch.device, steps: int, warmup: int) -> dict[str, float]:
    """Optimiser steps on one fixed batch: steps/s, episodes/s, peak memory."""
    from trainer.model.net import count_parameters

    model, step, dtype = _optim_step_fn(cfg, device)
    batch = batch.to(device)
    for _ in range(warmup):
        step(batch)
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    for _ in range(steps):
        loss = step(batch)
    _sync(device)
    dt = time.perf_counter() - t0
    out = {"steps_per_s": steps / dt, "episodes_per_s": steps * len(batch.obj_id) / dt, "loss": float(loss),
           "params_M": count_parameters(model)["total"] / 1e6,
           "amp": str(dtype).replace("torch.", "") if dtype else "off (float32)"}
    if device.type == "cuda":
        out["cuda_max_allocated_GB"] = torch.cuda.max_memory_allocated(device) / 2**30
    else:
        out["rss_growth_MB"] = _rss_mb() - rss0
        out["peak_rss_MB"] = _peak_rss_mb()
    return out


def bench_with_loader(cfg, ds, steps: int, warmup: int) -> dict[str, float]:
    """The CPU training step including episode loading (``trainer.fit.train_batches``)."""
    from trainer.fit import Dist, train_batches

    d = Dist()
    _, step, _ = _optim_step_fn(cfg, d.device)
    it = train_batches(ds, cfg, 0, d)
    for _ in range(warmup):
        step(next(it))
    t0 = time.perf_counter()
    for _ in range(steps):
        step(next(it))
    dt = time.perf_counter() - t0
    return {"steps_per_s": steps / dt, "episodes_per_s": steps * cfg.train.batch_size / dt,
            "peak_rss_MB": _peak_rss_mb()}


def _fmt(d: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in d.items())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.train", description=__doc__.splitlines()[0],
                                 epilog=__doc__.split("\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: a fake one in a temp folder)")
    ap.add_argument("--steps", type=int, default=20, help="timed CPU steps (after --warmup)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--gpu-steps", type=int, default=10)
    ap.add_argument("--gpu-presets", default="paper", help="comma-separated presets timed on the GPU")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="override for every preset")
    args = ap.parse_args(argv)

    from trainer.config import load_config
    from trainer.data.batch import EpisodeDataset, collate, make_episode_datasets
    from trainer.model.neighbours import NeighbourSpec

    tmp = None
    root = args.data
    if root is None:
        from generator.testing import make_fake_dataset

        tmp = tempfile.TemporaryDirectory(prefix="bench-train-")
        t0 = time.perf_counter()
        root = make_fake_dataset(Path(tmp.name) / "fake", shards=2, width=128, height=96, num_objects=6,
                                 scenes_per_shard=2, views_per_scene=4, seed=0)
        print(f"fake dataset: 2 shards, 128x96, 6 objects ({time.perf_counter() - t0:.1f} s) in {root}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, CUDA: "
          f"{torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none'}")

    cfg = load_config("tiny", args.overrides)
    train, _, _ = make_episode_datasets(root, cfg)
    batch = collate([train[i % len(train)] for i in range(cfg.train.batch_size)])
    cpu = torch.device("cpu")
    rate = {}
    for impl in IMPLS:
        r = bench_fixed_batch(load_config("tiny", [*args.overrides, f'model.sinkhorn_impl="{impl}"']), batch, cpu,
                              args.steps, args.warmup)
        rate[impl] = r["steps_per_s"]
        print(f"cpu tiny, fixed batch of {cfg.train.batch_size}, sinkhorn_impl={impl}: {_fmt(r)}")
    print(f"cpu tiny: matvec / log steps per second = {rate['matvec'] / rate['log']:.2f}x")
    r = bench_with_loader(cfg, train, args.steps, args.warmup)
    print(f"cpu tiny, with episode loading (workers={cfg.train.workers}): {_fmt(r)}")

    if not torch.cuda.is_available():
        print("gpu: skipped, no CUDA device is present (torch.cuda.is_available() is False)")
        return 0
    dev = torch.device("cuda")
    for name in [p for p in args.gpu_presets.split(",") if p]:
        c = load_config(name, args.overrides)
        split_ids = make_episode_datasets(root, c, textures=None)[2].train_obj_ids
        nb = NeighbourSpec.from_model_config(c.model) if c.data.loader_neighbours else None  # as fit's loader
        ds = EpisodeDataset(root, c.data, split_ids, augment=True, seed=c.seed, neighbours=nb)
        t0 = time.perf_counter()
        b = collate([ds[i % len(ds)] for i in range(c.train.batch_size)])
        t_build = time.perf_counter() - t0
        for impl in IMPLS:
            ci = load_config(name, [*args.overrides, f'model.sinkhorn_impl="{impl}"'])
            try:
                r = bench_fixed_batch(ci, b, dev, args.gpu_steps, args.warmup)
            except torch.OutOfMemoryError as e:
                print(f"gpu {name}, sinkhorn_impl={impl}: out of memory at batch size {c.train.batch_size}: "
                      f"{str(e).splitlines()[0]}")
                torch.cuda.empty_cache()
                continue
            print(f"gpu {name}, sinkhorn_impl={impl}, fixed batch of {c.train.batch_size} (S={c.data.crop_size}, "
                  f"N={c.data.num_points}, k={c.data.k_support}, M={c.model.match_points or c.data.num_points}; built "
                  f"in {t_build:.1f} s on the CPU): {_fmt(r)}")
            torch.cuda.empty_cache()
        del b
        torch.cuda.empty_cache()
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
