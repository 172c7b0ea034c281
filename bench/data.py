"""Episode throughput: ``python -m bench.data [--data DIR] [--preset default] [--workers 0,1,2]``.

Builds episodes of the training side of the config's split through ``make_loader`` and prints episodes/s for each
worker count (the first batch, which pays for worker start-up, is timed separately), plus a per-stage profile of
single-process episode building (frame decoding, cropping, correspondences, tensor conversion). Without ``--data``
a fake dataset is rendered into a temporary folder with ``generator.testing.make_fake_dataset``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _profile(ds, n: int) -> dict[str, float]:
    """Mean seconds per episode of each stage, measured in this process (no loader)."""
    from generator.core.conventions import make_rng
    from trainer.data.batch import episode_to_tensors

    b = ds.builder
    t_read = t_build = t_tensor = 0.0
    done = 0
    for i in range(n):
        j = i % len(ds)
        b._cache.clear()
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
        episode_to_tensors(ep, ds.textures)
        t3 = time.perf_counter()
        t_read += t1 - t0
        t_build += t2 - t1
        t_tensor += t3 - t2
        done += 1
    done = max(done, 1)
    return {"decode frames": t_read / done, "crop+sample+match": t_build / done, "to tensors+blend": t_tensor / done}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.data", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: a fake one in a temp folder)")
    ap.add_argument("--preset", "--config", dest="preset", default="default", help="trainer preset or JSON file")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="override, e.g. data.num_points=512")
    ap.add_argument("--workers", default="0,1,2", help="comma-separated worker counts")
    ap.add_argument("--episodes", type=int, default=64, help="episodes per measurement")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--textures", action="store_true", help="blend textures from the embedded texture pool")
    ap.add_argument("--fake-size", default="160x120", help="image size of the fake dataset (WxH)")
    args = ap.parse_args(argv)

    import torch

    from trainer.config import load_config
    from trainer.data.batch import make_episode_datasets, make_loader

    cfg = load_config(args.preset, args.overrides)
    tmp = None
    root = args.data
    if root is None:
        from generator.testing import make_fake_dataset

        tmp = tempfile.TemporaryDirectory(prefix="bench-data-")
        w, h = (int(v) for v in args.fake_size.lower().split("x"))
        t0 = time.perf_counter()
        root = make_fake_dataset(Path(tmp.name) / "fake", shards=2, width=w, height=h, num_objects=6,
                                 scenes_per_shard=3, views_per_scene=6)  # fmt: skip
        print(f"fake dataset {w}x{h}: rendered in {time.perf_counter() - t0:.1f} s -> {root}")
    try:
        textures = "pool" if args.textures else None
        ds, _, split = make_episode_datasets(root, cfg, textures=textures,
                                             cache_dir=Path(tempfile.gettempdir()) / "bench-data-cache")  # fmt: skip
        d = cfg.data
        print(f"preset {cfg.name}: crop {d.crop_size}, {d.num_points} points, k={d.k_support}; "
              f"{len(ds)} training queries, objects {list(split.train_obj_ids)}; torch threads "
              f"{torch.get_num_threads()}")  # fmt: skip
        if len(ds) == 0:
            print("no episodes: the dataset has no usable training instances", file=sys.stderr)
            return 1
        prof = _profile(ds, min(16, args.episodes))
        print("single-process profile (s/episode): " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in prof.items()))
        print(f"{'workers':>8} {'episodes/s':>11} {'per worker':>11} {'first batch s':>14}")
        for nw in (int(x) for x in args.workers.split(",") if x.strip()):
            loader = make_loader(ds, args.batch_size, workers=nw, seed=cfg.seed, persistent_workers=True)
            n = 0
            t0 = time.perf_counter()
            t_first = None
            while n < args.episodes:
                for batch in loader:
                    if t_first is None:
                        t_first = time.perf_counter()
                    n += int(batch.obj_id.shape[0])
                    if n >= args.episodes:
                        break
            t1 = time.perf_counter()
            n_timed = max(n - args.batch_size, 1)
            rate = n_timed / max(t1 - t_first, 1e-9)
            print(f"{nw:>8} {rate:>11.1f} {rate / max(nw, 1):>11.1f} {t_first - t0:>14.2f}")
        return 0
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    raise SystemExit(main())
