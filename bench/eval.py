"""Eval throughput: ``python -m bench.eval [--views 16] [--queries 8] [--batch-size 4] [--device auto]``.

Per-query network and pose time of ``trainer eval`` at ``--views`` support views, measured in one run on the same
model and queries (``trainer.eval.protocol.evaluate`` with a ``ModelMatcher``; the ``gt_matches`` oracle on, so the
pose time includes its views in the same solver call):

* ``no cache, B=1``: every query runs the Siamese backbone over its 1 + k views (the code before the cache);
* ``no cache, B=--batch-size``: the same, queries batched;
* ``cache, B=1`` and ``cache, B=--batch-size``: the support views' backbone features computed once per object
  (``FS6DModel.encode_supports``), only the queries go through the backbone;
* the cached runs again with ``model.sinkhorn_impl="log"`` (SuperGlue's log-space Sinkhorn iterations, the default
  before the matrix-vector products of ``trainer.model.matching``), their poses compared with the default's;
* the cached runs again with ``model.head="union"`` (the query updated once from all k views instead of once per
  pair: the same parameters, another network, so other poses; its accuracy is not measured here);
* and with ``model.head="oneway"`` (cross layers update the query only, the views see themselves: the whole support
  side -- features, attention, final descriptors -- is cached per object; per query the query's own layers, the k
  score matrices and Sinkhorns remain).

Next to them: one view's forward pass (backbone + fusion on a single view, the unit of the goal "per-query network
time within 2x of one view's forward pass") and the cached runs' poses compared with the uncached ones (they must
be the same). The model is the ``tiny`` preset's, randomly initialised (seeded; speed does not depend on training)
and its match threshold 0 (every mutual argmax: a realistic number of matches for the solver). The dataset is a
fake one rendered into a temporary folder (``generator.testing.make_fake_dataset``), 128 x 96 as ``make demo``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["main"]


def _one_view_ms(model, batch, device: torch.device, repeats: int) -> float:
    """Median time of backbone + fusion on the first support view alone (ms)."""
    eye = batch.support_T_cam_obj[0, :1, :3, :3]
    args = (batch.support_rgb[0, :1], batch.support_pix[0, :1], batch.support_valid[0, :1],
            batch.support_points[0, :1], batch.support_normals[0, :1], eye, batch.diameter_m[:1])
    args = tuple(a.to(device) for a in args)
    times = []
    with torch.no_grad():
        for i in range(repeats + 1):
            t = time.perf_counter()
            model._encode_views(*args)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if i:
                times.append(1000 * (time.perf_counter() - t))
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    from generator.testing import make_fake_dataset
    from trainer.config import load_config
    from trainer.data.batch import EpisodeDataset, collate
    from trainer.eval.protocol import ModelMatcher, evaluate
    from trainer.eval.settings import EvalSettings
    from trainer.model.net import build_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=16, help="support views per object (paper: 16)")
    ap.add_argument("--queries", type=int, default=8, help="queries per object")
    ap.add_argument("--objects", type=int, default=2, help="objects evaluated")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    ap.add_argument("--data", default=None, help="an existing dataset folder (default: a fake one, made here)")
    args = ap.parse_args(argv)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU(s), torch threads "
          f"{torch.get_num_threads()}, device {device}, load average {load[0]:.2f} (other jobs running make every "
          f"number slower)", flush=True)
    cfg = load_config("tiny", ["model.match_threshold=0.0", f"data.k_support={args.views}"])
    with tempfile.TemporaryDirectory(prefix="bench-eval-") as tmp:
        if args.data is None:
            t = time.perf_counter()
            root = make_fake_dataset(Path(tmp) / "ds", shards=2, width=128, height=96, num_objects=args.objects,
                                     scenes_per_shard=4, views_per_scene=max(8, args.views // 2),
                                     objects_per_scene=(args.objects, args.objects), seed=0)
            print(f"fake dataset: {time.perf_counter() - t:.1f} s", flush=True)
        else:
            root = Path(args.data)
        obj_ids = list(range(1, args.objects + 1))
        torch.manual_seed(0)
        model = build_model(cfg).eval().to(device)
        ep = EpisodeDataset(root, cfg.data, obj_ids[:1], augment=False, seed=0)
        one = collate([ep[0]])
        one_samples = []
        rows = []
        sizes = sorted({1, int(args.batch_size)})
        plan = [(cache, bs, "matvec", "pairs") for cache in (False, True) for bs in sizes]
        plan += [(True, bs, "log", "pairs") for bs in sizes] + [(True, bs, "matvec", "union") for bs in sizes]
        plan += [(True, bs, "matvec", "oneway") for bs in sizes]
        for cache, bs, impl, head in plan:
            if True:
                model.cfg = dataclasses.replace(model.cfg, sinkhorn_impl=impl, head=head)
                one_samples.append(_one_view_ms(model, one, device, repeats=5))  # beside every run: a busy machine
                s = EvalSettings(k_support=args.views, max_queries_per_object=args.queries, baselines=("gt_matches",),
                                 batch_size=bs)
                out = Path(tmp) / f"out-{cache}-{bs}-{impl}-{head}"
                r = evaluate(root, cfg.data, obj_ids, out, matcher=ModelMatcher(model, device, cache_supports=cache),
                             settings=s, progress=False)
                summary = json.loads((out / "summary.json").read_text())
                rows.append((cache, bs, impl, head, r, summary.get("support_prepare_ms_per_object", 0.0)))
    print(f"\n{args.views} support views, {args.queries} queries x {args.objects} objects, tiny preset "
          f"(crop {cfg.data.crop_size}, {cfg.data.num_points} points), ms per query (median over queries)")
    one_ms = statistics.median(one_samples)
    print(f"one view's forward pass (backbone + fusion): {one_ms:.1f} ms (median; before each run: "
          f"{', '.join(f'{v:.1f}' for v in one_samples)})")
    print("| run | network | pose (+ gt oracle) | network / one view | supports, once per object |")
    print("|---|---:|---:|---:|---:|")
    for cache, bs, impl, head, r, sup in rows:
        net, pose = r["timing"]["network_s"]["median"], r["timing"]["pose_s"]["median"]
        name = (f"{'cache' if cache else 'no cache'}, B={bs}" + (", log-space Sinkhorn" if impl == "log" else "")
                + (f", {head} head" if head != "pairs" else ""))
        print(f"| {name} | {net:.1f} | {pose:.1f} | {net / one_ms:.1f}x | {f'{sup:.1f}' if cache else '-'} |")

    def poses(r):
        return np.stack([np.r_[np.ravel(p["R"]), p["t"]] for p in r["predictions"]])

    ref = {(bs, impl): r for cache, bs, impl, head, r, _ in rows if not cache}
    cached = {(bs, impl): r for cache, bs, impl, head, r, _ in rows if cache and head == "pairs"}
    for (bs, impl), r in cached.items():
        other = ref[(bs, "matvec")] if impl == "matvec" else cached[(bs, "matvec")]
        label = "cache vs no cache" if impl == "matvec" else "log-space Sinkhorn vs matrix products (cached)"
        d = np.abs(poses(r) - poses(other)).max()
        print(f"{label}, B={bs}: max |pose difference| {d:.2e} ({len(r['predictions'])} queries)")
    _sinkhorn_sizes()
    return 0


def _sinkhorn_sizes() -> None:
    """The Sinkhorn alone, log-space vs matrix products, 16 pairs, at the tiny preset's and the default's sizes."""
    from trainer.model.matching import log_optimal_transport

    print("\nSinkhorn alone, 16 (query, view) pairs, ms (best of 3), log-space vs matrix-product iterations:")
    g = torch.Generator().manual_seed(0)
    for n, iters in ((256, 10), (256, 50), (512, 50)):
        sc = torch.randn(16, n, n, generator=g) * 3
        ms, mq = torch.rand(16, n, generator=g) > 0.1, torch.rand(16, n, generator=g) > 0.1
        t = {}
        for impl in ("log", "matvec"):
            runs = []
            for _ in range(3):
                t0 = time.perf_counter()
                log_optimal_transport(sc, torch.tensor(1.0), iters, ms, mq, impl=impl)
                runs.append(1000 * (time.perf_counter() - t0))
            t[impl] = min(runs)
        print(f"  {n} points, {iters} iterations: log {t['log']:.1f}, matvec {t['matvec']:.1f} "
              f"({t['log'] / t['matvec']:.2f}x)")


if __name__ == "__main__":
    raise SystemExit(main())
