"""Frames per second of ``export-bop``: ``python -m bench.export [--data DIR] [--workers K] [--repeats R]``.

Side by side in one run, on the same dataset: the exporter as it was (amodal masks by the z-buffer
rasteriser ``generator.core.raster.rasterize``, PNG compression level 3: ``export_bop(amodal="rasterize",
png_level=3)``), the new default in one process (``generator.core.coverage.coverage_mask``) and the new default
with ``--workers K`` (shards exported in parallel processes). The rounds visit the three in turn (so a busy machine
slows them alike) and the best round of each is printed. Every output is compared with the first (old) export: the
BOP JSON files equal, ``models/`` byte-identical, every image's decoded pixels equal (PNG bytes may differ with the
compression level).

Without ``--data`` a default-preset-like dataset is rendered with the numpy fake renderer (no Blender: seconds per
frame) into ``data/bench-export`` or reused from there: 640x480, default-preset camera (fx 572.4, 0.45-0.9 m),
3-8 objects per scene of 0.5k-20k faces (ellipsoids, tori, cylinders of long thin triangles, subdivided boxes),
12 shards x 2 scenes x 3 views = 72 frames (about 4 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

__all__ = ["compare_exports", "main", "meshy_objects"]

DEFAULT_DATA = Path("data/bench-export")


def meshy_objects(cache: Path, n: int = 8, seed: int = 0) -> list[SimpleNamespace]:
    """``n`` canonical meshes of 0.5k-20k faces (6-16 cm), written as OBJ into ``cache``: prepared-object records."""
    import trimesh

    from generator.core.meshio import write_obj
    from generator.testing import _spherical_uv

    cache.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        kind = ["ellipsoid", "torus", "cylinder", "box"][k % 4]
        a, b, c = rng.uniform(0.03, 0.08, 3)
        if kind == "ellipsoid":
            m = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
            m.apply_scale((a, b, c))
        elif kind == "torus":
            m = trimesh.creation.torus(a, min(a, b) / 2.5, major_sections=96, minor_sections=64)  # 12288
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=min(a, b), height=2 * c, sections=128)  # 512, long thin ones
        else:
            m = trimesh.creation.box(extents=(2 * a, 2 * b, 2 * c))
            for _ in range(4):
                m = m.subdivide()  # 3072 faces
        V = np.asarray(m.vertices) - (m.bounds[0] + m.bounds[1]) / 2
        F = np.asarray(m.faces)
        name = f"meshy_{kind}_{k:03d}"
        path = cache / f"{name}.obj"
        write_obj(path, V, F, _spherical_uv(V))
        d = float(np.max(np.linalg.norm(V[:, None] - V[None], axis=-1))) if len(V) < 3000 else float(
            np.max(np.linalg.norm(V - V.mean(0), axis=1)) * 2)
        out.append(SimpleNamespace(
            object_id=name, category=kind, source="procedural", mesh_path=str(path), collision_path=None,
            texture_path=None, scale=1.0, diameter_m=d, bbox_min=V.min(0), bbox_max=V.max(0), n_faces=len(F),
            content_hash=hashlib.sha256(path.read_bytes()).hexdigest(),
        ))
    return out


def render_dataset(root: Path, shards: int = 12) -> Path:
    """The default-preset-like fake dataset (module docstring) in ``root`` (complete shards are kept)."""
    from generator.config import load_config
    from generator.run.dataset import open_or_create_dataset
    from generator.run.shard import render_shard
    from generator.testing.fake_renderer import FakeRenderer

    cfg = load_config("fake", [
        "seed=0", "camera.width=640", "camera.height=480", "camera.fx=572.4", "camera.fy=573.6",
        "camera.distance_m=[0.45, 0.9]", "scene.scenes_per_shard=2", "scene.views_per_scene=3",
        "scene.objects_per_scene=[3, 8]", "scene.box_size_m=[0.5, 0.8]",
    ])
    objs = meshy_objects(root / ".procedural")
    ctx = open_or_create_dataset(root, cfg, progress=False, prepared=objs, pools=([], []))
    r = FakeRenderer()
    for i in range(shards):
        if (root / "shards" / f"shard-{i:06d}" / "manifest.json").exists():
            continue
        t = time.perf_counter()
        render_shard(ctx, i, r)
        print(f"  rendered shard {i} in {time.perf_counter() - t:.1f} s", flush=True)
    return root


def _png_pixels(p: Path) -> bytes:
    from PIL import Image

    with Image.open(p) as im:
        a = np.asarray(im)
    return str(a.dtype).encode() + str(a.shape).encode() + a.tobytes()


def compare_exports(a: Path, b: Path) -> list[str]:
    """Differences between two BOP exports: file lists, JSON (``bop_export.json`` without its timing line and
    source path), ``models/`` bytes, decoded image pixels. Empty when they are equal."""
    diffs: list[str] = []
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    if fa != fb:
        return [f"file lists differ: {sorted(set(fa) ^ set(fb))[:5]}"]
    for rel in fa:
        pa, pb = a / rel, b / rel
        if rel.suffix == ".json":
            ja, jb = json.loads(pa.read_text()), json.loads(pb.read_text())
            if rel.name == "bop_export.json":
                for j in (ja, jb):
                    j["source"].pop("path", None)
                    for sp in j["splits"].values():
                        sp.pop("summary", None)
            same = ja == jb
        elif rel.parts[0] == "models":
            same = pa.read_bytes() == pb.read_bytes()
        elif rel.suffix == ".png":
            same = _png_pixels(pa) == _png_pixels(pb)
        else:
            same = pa.read_bytes() == pb.read_bytes()
        if not same:
            diffs.append(str(rel))
    return diffs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.export", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help=f"dataset folder (default: render or reuse {DEFAULT_DATA})")
    ap.add_argument("--workers", type=int, default=2, help="processes of the parallel run (default 2)")
    ap.add_argument("--repeats", type=int, default=3, help="rounds (default 3; the best of each is printed)")
    ap.add_argument("--png-level", type=int, default=None, help="the new runs' PNG level (default: export_bop's)")
    args = ap.parse_args(argv)
    from generator.formats.bop_export import export_bop
    from generator.shards import open_dataset

    data = args.data
    if data is None:
        data = DEFAULT_DATA
        if not (data / "dataset.json").exists() or len(list((data / "shards").glob("shard-*/manifest.json"))) < 12:
            print(f"rendering the benchmark dataset into {data} (fake renderer, 640x480)", flush=True)
            render_dataset(data)
    ds = open_dataset(data)
    frames = sum(s.num_frames for s in ds.shards())
    insts = sum(len(s.annotations.inst_id) for s in ds.shards())
    new = {} if args.png_level is None else {"png_level": args.png_level}
    runs = {"old: rasterize, png 3, 1 process": {"amodal": "rasterize", "png_level": 3, "workers": 1},
            "new, 1 process": {**new, "workers": 1},
            f"new, --workers {args.workers}": {**new, "workers": args.workers}}
    best = {k: (float("inf"), float("inf")) for k in runs}  # (scenes s, total s)
    diffs: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-export-") as td:
        for r in range(args.repeats):
            for i, (name, kw) in enumerate(runs.items()):
                out = Path(td) / f"r{r}-{i}"
                t = time.perf_counter()
                summary = export_bop(data, out, progress=False, **kw)
                total = time.perf_counter() - t
                best[name] = (min(best[name][0], summary.scenes_seconds), min(best[name][1], total))
                if r == 0 and i:
                    diffs[name] = compare_exports(Path(td) / "r0-0", out)
                if r:
                    shutil.rmtree(out)
    print(f"export-bop of {data}: {frames} frames, {insts} instances, {ds.shards()[0].image_size[::-1]} px; best of "
          f"{args.repeats} rounds. Scenes: step 3 (the per-frame work: images, masks, JSON); total: with models/, "
          "models_info.json (diameters, symmetry detection) and the depth pass")
    base_s, base_t = (frames / t for t in best[next(iter(runs))])
    for name in runs:
        fs, ft = (frames / t for t in best[name])
        same = "" if name not in diffs else ("  outputs identical" if not diffs[name] else
                                             f"  DIFFERS: {diffs[name][:5]}")
        print(f"  {name:34s} scenes {best[name][0]:6.2f} s {fs:6.2f} frames/s {fs / base_s:5.2f}x | total "
              f"{best[name][1]:6.2f} s {ft:6.2f} frames/s {ft / base_t:5.2f}x{same}")
    bad = [n for n, d in diffs.items() if d]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
