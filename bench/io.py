"""Bytes and decode time per frame: ``python -m bench.io [--data DIR] [--frames N] [--repeats R]``.

Side by side in one run, on the same frames: our shard format version 1 and version 2 (the frames' arrays decoded
from the dataset and written again by ``generator.formats.frames_v2.write_frame`` in each version; version 1
keeps the normals, as it always stored them; version 2 only when ``--normals``), and the BOP export of the dataset
(``python -m generator export-bop``: RGB PNG, uint16 depth PNG, amodal + visible mask PNGs). Bytes are file sizes per
frame, also per channel group (each group written alone: an estimate of its share). Decode time is wall-clock per
frame, the median over ``--repeats`` rounds that visit the formats in turn (so a busy machine slows them alike), for
all images and for RGB + depth + instance mask (BOP: RGB + depth + visible masks, read with OpenCV).

Without ``--data`` a small default-preset dataset (1 shard, 2 scenes x 3 views, 640x480, version 1 with normals) is
rendered with Blender into ``data/bench-io`` (several minutes on 2 cores) or reused from there.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["main"]

DEFAULT_DATA = Path("data/bench-io")
RENDER_SETTINGS = ["scene.scenes_per_shard=2", "scene.views_per_scene=3", "output.format_version=1",
                   "output.normals=true"]
GROUPS = {"rgb": ("rgb",), "depth": ("depth",), "instance": ("instance",), "uv": ("uv",), "normal": ("normal",)}


def _render(out: Path) -> None:
    cmd = [sys.executable, "-m", "generator", "render", "--config", "default", "--out", str(out), "--shards", "1",
           "--workers", "0", "--quiet"]
    for s in RENDER_SETTINGS:
        cmd += ["--set", s]
    print("rendering a small default-preset dataset:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _frames(root: Path, n: int) -> list[dict[str, np.ndarray]]:
    from generator.shards import open_dataset

    ds = open_dataset(root)
    return [ds.read_frame(s, f).images for s, f in list(ds.frames())[:n]]


def _write_ours(frames: list[dict[str, np.ndarray]], out: Path, version: int, normals: bool) -> list[Path]:
    from generator.formats.frames_v2 import write_frame

    out.mkdir(parents=True)
    paths = []
    for i, im in enumerate(frames):
        im = {k: v for k, v in im.items() if normals or k != "normal"}
        p = out / f"{i:06d}.{'exr' if version == 1 else 'zip'}"
        write_frame(p, im, version)
        paths.append(p)
    return paths


def _group_bytes(frames: list[dict[str, np.ndarray]], tmp: Path, version: int, normals: bool) -> dict[str, float]:
    """KiB per frame of each channel group written alone (the required ones need company: the others are zero)."""
    from generator.formats.frames_v2 import write_frame

    out: dict[str, float] = {}
    for g, keys in GROUPS.items():
        if g == "normal" and not normals or any(k not in frames[0] for k in keys):
            continue
        total = 0
        for im in frames:
            alone = {k: (v if k in keys else np.zeros_like(v)) for k, v in im.items() if k != "normal" or g == k}
            p = tmp / "g.frame"
            write_frame(p, alone, version)
            size = p.stat().st_size
            zeros = {k: np.zeros_like(v) for k, v in alone.items()}
            write_frame(p, zeros, version)
            total += size - p.stat().st_size  # minus the header and the all-zero channels
        out[g] = total / len(frames) / 1024
    return out


def _bop_files(bop: Path, n: int) -> list[dict[str, list[Path]]]:
    out = []
    for scene in sorted((bop / "train_pbr").iterdir()):
        for rgb in sorted((scene / "rgb").glob("*.png")):
            im = rgb.stem
            out.append({"rgb": [rgb], "depth": [scene / "depth" / f"{im}.png"],
                        "mask_visib": sorted((scene / "mask_visib").glob(f"{im}_*.png")),
                        "mask": sorted((scene / "mask").glob(f"{im}_*.png"))})
    return out[:n]


def _time(fn, items: list, repeats: int) -> list[float]:
    """Per round: mean seconds per item."""
    rounds = []
    for _ in range(repeats):
        t = time.perf_counter()
        for it in items:
            fn(it)
        rounds.append((time.perf_counter() - t) / len(items))
    return rounds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.io", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help=f"dataset folder to reuse (default: render or reuse {DEFAULT_DATA})")
    ap.add_argument("--frames", type=int, default=50, help="frames to measure (default: up to 50)")
    ap.add_argument("--repeats", type=int, default=7, help="timing rounds (default 7; the median is printed)")
    ap.add_argument("--normals", action="store_true", help="version 2 with normals (version 1 always has them)")
    args = ap.parse_args(argv)
    import cv2

    from generator.formats.bop_export import export_bop
    from generator.formats.frames_v2 import read_frame

    data = args.data
    if data is None:
        data = DEFAULT_DATA
        if not (data / "dataset.json").exists() or not list((data / "shards").glob("shard-*/manifest.json")):
            _render(data)
    frames = _frames(data, args.frames)
    if not frames:
        print(f"error: {data}: no complete shard with frames", file=sys.stderr)
        return 1
    H, W = frames[0]["depth"].shape
    with tempfile.TemporaryDirectory(prefix="bench-io-") as td:
        tmp = Path(td)
        v1 = _write_ours(frames, tmp / "v1", 1, normals=True)
        v2 = _write_ours(frames, tmp / "v2", 2, normals=args.normals)
        export_bop(data, tmp / "bop", progress=False)
        bop = _bop_files(tmp / "bop", len(frames))
        n = min(len(bop), len(frames))
        v1, v2, bop = v1[:n], v2[:n], bop[:n]
        kib = {
            "v1": sum(p.stat().st_size for p in v1) / n / 1024,
            "v2": sum(p.stat().st_size for p in v2) / n / 1024,
        }
        bop_parts = {k: sum(p.stat().st_size for b in bop for p in b[k]) / n / 1024 for k in bop[0]}
        kib["bop"] = sum(bop_parts.values())
        groups = {"v1": _group_bytes(frames[:n], tmp, 1, True), "v2": _group_bytes(frames[:n], tmp, 2, args.normals)}

        def bop_read(b):
            cv2.imread(str(b["rgb"][0]), cv2.IMREAD_UNCHANGED)
            cv2.imread(str(b["depth"][0]), cv2.IMREAD_UNCHANGED)
            for p in b["mask_visib"]:
                cv2.imread(str(p), cv2.IMREAD_UNCHANGED)

        rdi = ("rgb", "depth", "instance")
        cases = {
            "v1 all": (lambda p: read_frame(p, version=1), v1),
            "v1 rgb+depth+inst": (lambda p: read_frame(p, rdi, version=1), v1),
            "v2 all": (lambda p: read_frame(p, version=2), v2),
            "v2 rgb+depth+inst": (lambda p: read_frame(p, rdi, version=2), v2),
            "bop rgb+depth+mask_visib": (bop_read, bop),
        }
        for fn, items in cases.values():  # warm the page cache and the libraries
            for it in items:
                fn(it)
        rounds: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(args.repeats):
            for k, (fn, items) in cases.items():
                rounds[k] += _time(fn, items, 1)
        ms = {k: 1000 * statistics.median(v) for k, v in rounds.items()}

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"bench-io: {n} frames of {data} ({W}x{H}); load average {load:.1f} on {os.cpu_count()} CPUs; OpenCV "
          f"{cv2.__version__} threads {cv2.getNumThreads()}")
    print(f"{'':28s}{'KiB/frame':>10s}{'x BOP':>8s}   per channel group (KiB)")
    for k in ("v1", "v2"):
        parts = "  ".join(f"{g} {v:.0f}" for g, v in groups[k].items())
        print(f"{'ours ' + k:28s}{kib[k]:10.0f}{kib[k] / kib['bop']:8.2f}   {parts}")
    parts = "  ".join(f"{g} {v:.0f}" for g, v in bop_parts.items())
    print(f"{'BOP export (PNG)':28s}{kib['bop']:10.0f}{1.0:8.2f}   {parts}")
    print(f"{'':28s}{'ms/frame':>10s}{'x BOP':>8s}")
    for k, v in ms.items():
        print(f"{k:28s}{v:10.1f}{v / ms['bop rgb+depth+mask_visib']:8.2f}")
    goal_b = kib["v2"] <= 1.25 * kib["bop"]
    goal_t = ms["v2 all"] <= ms["bop rgb+depth+mask_visib"]
    print(f"goal bytes v2 <= 1.25 x BOP: {'met' if goal_b else 'MISSED'} ({kib['v2'] / kib['bop']:.2f} x); "
          f"goal decode v2 (all images, UV included) <= BOP PNGs: {'met' if goal_t else 'MISSED'} "
          f"({ms['v2 all'] / ms['bop rgb+depth+mask_visib']:.2f} x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
