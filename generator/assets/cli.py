"""``python -m generator assets list|prepare|stats|fetch-hdris``: the asset library from the command line.

``add_assets_parser(subparsers)`` registers the ``assets`` command on an ``argparse`` sub-parser collection; each
sub-command stores its handler in ``args.func`` (``cmd_list`` etc.), which returns a process exit code.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

DEFAULT_CACHE = "data/cache"
DEFAULT_MANIFEST = "hdri_manifest/polyhaven.json"
DEFAULT_HDRI_DEST = "data/hdris"

__all__ = ["add_assets_parser", "cmd_fetch_hdris", "cmd_list", "cmd_prepare", "cmd_stats", "main"]


def _scale_frame(args: argparse.Namespace, source) -> tuple[str, str]:
    """(scale, frame): ``--scale`` / ``--frame`` where given, else the source's defaults."""
    from generator.assets.meshes import source_defaults

    scale, frame = source_defaults(source)
    return getattr(args, "scale", None) or scale, getattr(args, "frame", None) or frame


def _params(args: argparse.Namespace, source=None):
    from generator.assets.prepare import PrepareParams

    kw = {"collision": getattr(args, "collision", "vhacd")}
    kw["scale_mode"], kw["frame"] = _scale_frame(args, source)
    if getattr(args, "size_jitter", None) is not None:
        kw["size_jitter"] = args.size_jitter
    if getattr(args, "max_faces", None):
        kw["max_faces"] = args.max_faces
    if getattr(args, "prepare_timeout", None) is not None:
        kw["prepare_timeout_s"] = args.prepare_timeout
    return PrepareParams(**kw)


#: Bounds of the assets commands' counts (checked before anything is read): a bad value is exit 2.
MAX_ASSET_WORKERS = 256


def check_asset_args(args: argparse.Namespace) -> None:
    """Raise ``UsageError`` (exit 2) for an out-of-range count or size flag of ``assets list / prepare / stats``."""
    from generator.errors import UsageError

    checks = [
        ("--max-objects", getattr(args, "max_objects", None), lambda v: v >= 1, ">= 1"),
        ("--workers", getattr(args, "workers", None), lambda v: 0 <= v <= MAX_ASSET_WORKERS,
         f"in [0, {MAX_ASSET_WORKERS}]"),
        ("--prepare-timeout", getattr(args, "prepare_timeout", None), lambda v: v >= 0, ">= 0 (0: none)"),
        ("--max-faces", getattr(args, "max_faces", None), lambda v: v >= 4, ">= 4"),
        ("--size-jitter", getattr(args, "size_jitter", None), lambda v: 0 <= v <= 0.5, "in [0, 0.5]"),
    ]
    for flag, v, ok, what in checks:
        if v is not None and not ok(v):
            raise UsageError(f"{flag} must be {what}, got {v}")


def cmd_list(args: argparse.Namespace) -> int:
    """Print the records of ``--meshes`` (id, category, source, path) and a per-category count."""
    from generator.assets.meshes import balanced_subset, open_source

    check_asset_args(args)

    src = open_source(args.meshes, args.cache, seed=args.seed)
    recs = balanced_subset(src.records(), args.max_objects, args.seed)
    if args.json:
        print(json.dumps([r.to_dict() for r in recs], indent=1))
        return 0
    for r in recs:
        print(f"{r.object_id}\t{r.category}\t{r.source}\t{r.mesh_path}")
    cats = Counter(r.category for r in recs)
    print(f"# {len(recs)} meshes in {len(cats)} categories: " + ", ".join(f"{c} {n}" for c, n in cats.most_common()))
    scale, frame = _scale_frame(args, src)
    given = getattr(args, "scale", None) or getattr(args, "frame", None)
    origin = "as given" if given else "the source's defaults"
    print(f"# scale {scale}, frame {frame} ({origin}; config keys assets.scale / assets.frame)")
    for path, why in src.skipped:
        print(f"# skipped {path}: {why}")
    return 0


def _prepare(args: argparse.Namespace):
    from generator.assets.meshes import open_source
    from generator.assets.prepare import prepare_library

    check_asset_args(args)
    source = open_source(args.meshes, args.cache, seed=args.seed)
    return prepare_library(
        source, args.cache, max_objects=args.max_objects, seed=args.seed, workers=args.workers,
        progress=not args.quiet, params=_params(args, source),
    )


def cmd_prepare(args: argparse.Namespace) -> int:
    """Prepare (or load from the cache) the library; print the summary and every rejection. ``--table FILE``
    (``--out`` is its old name) writes the prepared object table as JSON. Exit code 1 when nothing could be prepared."""
    objects, report = _prepare(args)
    print(report.summary())
    for r in report.rejected:
        print(f"  rejected {r.object_id}: {r.reason}: {r.detail}")
    for oid, notes in report.repairs.items():
        print(f"  repaired {oid}: {'; '.join(notes)}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        table = {"objects": [o.to_dict() for o in objects], "report": report.to_dict()}
        Path(args.out).write_text(json.dumps(table, indent=1))
        print(f"wrote {args.out}")
    return 0 if objects or not report.n_records else 1


def cmd_stats(args: argparse.Namespace) -> int:
    """Statistics of the prepared library (prepares what is not cached yet): counts per category and source,
    diameter / face-count distribution, textured fraction, collision methods, rejection reasons."""
    objects, report = _prepare(args)
    print(report.summary())
    if not objects:
        return 1
    diam = np.array([o.diameter_m for o in objects])
    faces = np.array([o.n_faces for o in objects])
    print(f"diameter m: min {diam.min():.3f}  median {np.median(diam):.3f}  max {diam.max():.3f}")
    print(f"faces:      min {faces.min()}  median {int(np.median(faces))}  max {faces.max()}")
    print(f"textured:   {sum(o.texture_path is not None for o in objects)}/{len(objects)}")
    print("uv source:  " + ", ".join(f"{k} {v}" for k, v in Counter(o.meta.get("uv_source") for o in objects).items()))
    col = Counter(o.meta.get("collision_method") for o in objects)
    print("collision:  " + ", ".join(f"{k} {v}" for k, v in col.items()))
    print("sources:    " + ", ".join(f"{k} {v}" for k, v in Counter(o.source for o in objects).most_common()))
    print("categories: " + ", ".join(f"{k} {v}" for k, v in Counter(o.category for o in objects).most_common()))
    return 0


def cmd_fetch_hdris(args: argparse.Namespace) -> int:
    """Download the manifest's HDRIs into ``--dest`` (checksummed, resumable); exit code 1 on any failure."""
    from generator.assets.fetch import default_manifest_path, fetch_manifest

    manifest = Path(args.manifest)
    if not manifest.is_file() and args.manifest == DEFAULT_MANIFEST:
        manifest = default_manifest_path()  # run from outside the repository: use the installed copy
    report = fetch_manifest(manifest, args.dest, ids=args.ids or None, progress=not args.quiet)
    for hid, res in report.results.items():
        print(f"{res.status:10s} {hid}  {res.path}" + (f"  ({res.note})" if res.note else ""))
    for hid, err in report.failures.items():
        print(f"FAILED     {hid}: {err}", file=sys.stderr)
    print(f"{len(report.results)} ok, {len(report.failures)} failed -> {args.dest}")
    return 0 if report.ok else 1


def add_assets_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``assets {list,prepare,stats,fetch-hdris}`` on ``subparsers``; returns the ``assets`` parser."""
    assets = subparsers.add_parser("assets", help="mesh library, HDRIs and textures")
    sub = assets.add_subparsers(dest="assets_command", required=True)

    def mesh_opts(p: argparse.ArgumentParser) -> None:
        p.add_argument("--meshes", default="default",
                       help="mesh source: default | pybullet | procedural[:N] | shapenet:PATH | folder:PATH | PATH")
        p.add_argument("--cache", default=DEFAULT_CACHE, help=f"cache folder (default {DEFAULT_CACHE})")
        p.add_argument("--max-objects", type=int, default=None,
                       help="a seeded, category-stratified subset of N meshes (every category before any repeats)")
        p.add_argument("--seed", type=int, default=0, help="seed: procedural shapes, sizes, --max-objects")
        p.add_argument("--scale", choices=("table", "keep", "auto"), default=None,
                       help="raw units -> metres: table (category sizes), keep (metres), auto (m or mm, detected); "
                            "default: the source's (folder: auto, others: table)")
        p.add_argument("--frame", choices=("canonical", "source"), default=None,
                       help="stored mesh frame: canonical (bbox-centred) or source (the mesh's own origin and axes); "
                            "default: the source's (folder: source, others: canonical)")

    def prep_opts(p: argparse.ArgumentParser) -> None:
        mesh_opts(p)
        p.add_argument("--workers", type=int, default=1,
                       help="worker processes preparing meshes in parallel (each mesh with a deadline; "
                            "0: in this process, no deadline)")
        p.add_argument("--prepare-timeout", type=float, default=None, metavar="S",
                       help="seconds one mesh may take before it is rejected as 'timeout' (default 120; 0: none)")
        p.add_argument("--collision", choices=("vhacd", "hull"), default="vhacd", help="collision shape method")
        p.add_argument("--max-faces", type=int, default=None, help="decimate meshes above this face count")
        p.add_argument("--size-jitter", type=float, default=None, metavar="F",
                       help="table sizes vary by +- this fraction per object (default 0)")
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = sub.add_parser("list", help="list the meshes of a source")
    mesh_opts(p)
    p.add_argument("--json", action="store_true", help="print the records as JSON")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("prepare", help="preprocess meshes into canonical objects (cached)")
    prep_opts(p)
    p.add_argument("--table", dest="out", metavar="FILE", default=None,
                   help="write the prepared object table (JSON) to FILE")
    p.add_argument("--out", dest="out", default=None, help=argparse.SUPPRESS)  # the old name of --table (a file)
    p.set_defaults(func=cmd_prepare)

    p = sub.add_parser("stats", help="statistics of the prepared library")
    prep_opts(p)
    p.set_defaults(func=cmd_stats)

    p = sub.add_parser("fetch-hdris", help="download the HDRIs of a manifest (sha256-verified, resumable)")
    p.add_argument("--manifest", default=DEFAULT_MANIFEST, help=f"manifest JSON (default {DEFAULT_MANIFEST})")
    p.add_argument("--dest", default=DEFAULT_HDRI_DEST, help=f"download folder (default {DEFAULT_HDRI_DEST})")
    p.add_argument("--ids", nargs="*", default=None, help="only these manifest ids")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_fetch_hdris)
    return assets


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m generator.assets.cli assets ...``) until ``python -m generator`` wires it."""
    parser = argparse.ArgumentParser(prog="generator")
    add_assets_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
