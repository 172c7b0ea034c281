"""Episode throughput vs training: ``python -m bench.data [--data DIR] [--presets tiny,default] [--workers 0,1,2]``.

For each preset: builds episodes of the training side of the config's split through ``make_loader`` (persistent
workers, the frame cache of ``data.frame_cache_mb``, the backbone's neighbourhoods computed in the loader) and
prints episodes/s for each worker count (the first batch, which pays for worker start-up, is timed separately),
a per-stage profile of single-process episode building (frame decoding, cropping and correspondences, the
neighbourhoods, tensor conversion), then the training side measured by ``bench.train``'s own code on the same
preset in the same run (optimiser steps on one fixed batch on the CPU: steps/s x batch = episodes consumed per
second) and the ratio ``episodes/s per worker / episodes consumed per second`` (goal >= 3: one worker keeps ahead
of training with room to spare). Without ``--data`` a fake dataset is rendered into a temporary folder with
``generator.testing.make_fake_dataset``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _profile(ds, n: int) -> dict[str, float]:
    """Mean seconds per episode of each stage, measured in this process (no loader, cold frame cache)."""
    from generator.core.conventions import make_rng
    from trainer.data.batch import episode_neighbours, episode_to_tensors

    b = ds.builder
    t = dict.fromkeys(("decode frames", "crop+sample+match", "neighbourhoods", "to tensors+blend"), 0.0)
    done = 0
    for i in range(n):
        j = i % len(ds)
        b.clear_cache()
        rng = make_rng(ds.seed, 10**6, j)
        t0 = time.perf_counter()
        q_row = int(b.query_rows[j])
        rows = [q_row, *b._support_candidates(q_row)[: ds.cfg.k_support].tolist()]
        for r in rows:
            b.read_images(int(b.index.shard[r]), int(b.index.frame[r]))
        t1 = time.perf_counter()
        try:
            ep = b.build(j, rng)
        except Exception:  # an unusable view: not part of the timing
            continue
        t2 = time.perf_counter()
        if ds.neighbours is not None:
            episode_neighbours(ep, ds.neighbours)
        t3 = time.perf_counter()
        episode_to_tensors(ep, ds.textures)
        t4 = time.perf_counter()
        for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            t[k] += dt
        done += 1
    return {k: v / max(done, 1) for k, v in t.items()}


def _loader_rate(ds, nw: int, batch_size: int, episodes: int, seed: int) -> tuple[float, float]:
    """(episodes/s after the first batch, seconds to the first batch) through ``make_loader`` with nw workers."""
    from trainer.data.batch import make_loader

    loader = make_loader(ds, batch_size, workers=nw, seed=seed, persistent_workers=True)
    n = 0
    t0 = time.perf_counter()
    t_first = None
    while n < episodes:
        for batch in loader:
            if t_first is None:
                t_first = time.perf_counter()
            n += int(batch.obj_id.shape[0])
            if n >= episodes:
                break
    t1 = time.perf_counter()
    del loader  # its workers
    return max(n - batch_size, 1) / max(t1 - t_first, 1e-9), t_first - t0


def bench_preset(root: Path, preset: str, args) -> dict[str, float] | None:
    """Loader rates, the profile and the training consumption of one preset; prints them, returns the summary."""
    import torch

    from bench.train import bench_fixed_batch
    from trainer.config import load_config
    from trainer.data.batch import collate, make_episode_datasets

    cfg = load_config(preset, args.overrides)
    textures = "pool" if args.textures else None
    ds, _, split = make_episode_datasets(root, cfg, textures=textures,
                                         cache_dir=Path(tempfile.gettempdir()) / "bench-data-cache")
    d = cfg.data
    print(f"\npreset {cfg.name}: crop {d.crop_size}, {d.num_points} points, k={d.k_support}, frame cache "
          f"{d.frame_cache_mb:g} MB/worker; {len(ds)} training queries, objects {list(split.train_obj_ids)}; "
          f"torch threads {torch.get_num_threads()}")
    if len(ds) == 0:
        print("no episodes: the dataset has no usable training instances", file=sys.stderr)
        return None
    prof = _profile(ds, min(16, args.episodes))
    print("single-process profile (s/episode): " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in prof.items()))
    print(f"{'workers':>8} {'episodes/s':>11} {'per worker':>11} {'first batch s':>14}")
    per_worker = []
    for nw in (int(x) for x in args.workers.split(",") if x.strip()):
        rate, first = _loader_rate(ds, nw, args.batch_size, args.episodes, cfg.seed)
        print(f"{nw:>8} {rate:>11.1f} {rate / max(nw, 1):>11.1f} {first:>14.2f}")
        if nw > 0:
            per_worker.append(rate / nw)
    bs = cfg.train.batch_size
    batch = collate([ds[i % len(ds)] for i in range(bs)])
    r = bench_fixed_batch(cfg, batch, torch.device("cpu"), args.train_steps, 1)
    consumed = r["episodes_per_s"]
    r0 = bench_fixed_batch(cfg, dataclasses.replace(batch, neighbours=None), torch.device("cpu"), args.train_steps, 1)
    print(f"training without the loader's neighbourhoods (the backbone computes them every forward, as before): "
          f"{r0['steps_per_s']:.3f} steps/s x {bs} = {r0['episodes_per_s']:.2f} episodes/s")
    best = max(per_worker) if per_worker else float("nan")
    print(f"training (bench.train's optimiser step, fixed batch of {bs}, CPU): {r['steps_per_s']:.3f} steps/s x {bs} "
          f"= {consumed:.2f} episodes/s consumed")
    print(f"loader / training: {best:.1f} episodes/s per worker vs {consumed:.2f} consumed = {best / consumed:.1f}x "
          f"(goal >= 3x)")
    return {"per_worker": best, "consumed": consumed, "ratio": best / consumed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.data", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: a fake one in a temp folder)")
    ap.add_argument("--presets", "--preset", "--config", dest="presets", default="tiny,default",
                    help="comma-separated trainer presets or JSON files")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="override, e.g. data.num_points=512")
    ap.add_argument("--workers", default="0,1,2", help="comma-separated worker counts")
    ap.add_argument("--episodes", type=int, default=64, help="episodes per measurement")
    ap.add_argument("--batch-size", type=int, default=4, help="loader batch size")
    ap.add_argument("--train-steps", type=int, default=3, help="timed optimiser steps per preset (after 1 warm-up)")
    ap.add_argument("--textures", action="store_true", help="blend textures from the embedded texture pool")
    ap.add_argument("--fake-size", default="160x120", help="image size of the fake dataset (WxH)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads of this process (0: torch's default; 1 "
                    "avoids OpenMP's oversubscription slowdowns on a machine shared with other jobs)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)

    tmp = None
    root = args.data
    if root is None:
        from generator.testing import make_fake_dataset

        tmp = tempfile.TemporaryDirectory(prefix="bench-data-")
        w, h = (int(v) for v in args.fake_size.lower().split("x"))
        t0 = time.perf_counter()
        root = make_fake_dataset(Path(tmp.name) / "fake", shards=2, width=w, height=h, num_objects=6,
                                 scenes_per_shard=3, views_per_scene=6)
        print(f"fake dataset {w}x{h}: rendered in {time.perf_counter() - t0:.1f} s -> {root}")
    try:
        rows = {p: bench_preset(root, p, args) for p in args.presets.split(",") if p.strip()}
        print("\nsummary (episodes/s per loader worker / episodes/s a CPU training step consumes):")
        for p, r in rows.items():
            if r is not None:
                print(f"  {p:<10} {r['per_worker']:8.1f} / {r['consumed']:6.2f} = {r['ratio']:5.1f}x")
        return 0 if all(r is not None for r in rows.values()) else 1
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    raise SystemExit(main())
