"""``python -m generator``: render datasets, render one shard (array jobs), verify, stats, preview, assets."""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from pathlib import Path

from generator.errors import (
    EXIT_DEADLINE,
    EXIT_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PROBLEMS,
    EXIT_TEMPFAIL,
    EXIT_USAGE,
    UsageError,
    error_line,
)

DEFAULT_OUT = "data/shapenet6d"
MAX_SHARDS = 1_000_000  # shard indices have 6 digits (shard-NNNNNN)
MAX_WORKERS = 1024  # local worker processes
DEFAULT_WAIT_S = 3600.0  # render --wait: how long to wait for shards another worker holds
INDEX_ENV = ("SHARD_INDEX", "SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX")


def make_renderer(cfg, threads: int = 0):
    """The command line's renderer choice (``render.renderer``): Blender/Cycles, or the numpy fake for tests. The
    CLI is the composition root: the only module of ``generator`` that names ``blender_scenes``, and only here, at
    run time; executors receive this function and send it to their workers. ``threads``: Cycles' CPU threads
    (``--threads``; 0: all cores), a resource of the worker, not a setting of the scenes (no pixel depends on it)."""
    if cfg.render.renderer == "fake":
        from generator.testing.fake_renderer import FakeRenderer

        return FakeRenderer()
    from blender_scenes import BlenderRenderer

    return BlenderRenderer(threads=threads)  # every Cycles setting comes with each scene (spec.render, cfg.render)


def _factory(args: argparse.Namespace):
    """``make_renderer`` with ``--threads`` bound (picklable: it travels to spawned workers)."""
    if not 0 <= args.threads <= 1024:
        raise UsageError(f"--threads must be in [0, 1024] (0: all cores), got {args.threads}")
    return functools.partial(make_renderer, threads=args.threads) if args.threads else make_renderer


def _resolve_config(args: argparse.Namespace):
    from generator.config import load_config

    overrides = list(args.set or [])
    if getattr(args, "meshes", None):
        overrides.append(f"assets.meshes={json.dumps(args.meshes)}")
    if getattr(args, "hdris", None):
        overrides.append(f"assets.hdris={json.dumps(str(Path(args.hdris).resolve()))}")
    if getattr(args, "textures", None):
        overrides.append(f"assets.textures={json.dumps(str(Path(args.textures).resolve()))}")
    if getattr(args, "pbr_textures", None):
        overrides.append(f"assets.pbr_textures={json.dumps(str(Path(args.pbr_textures).resolve()))}")
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    return load_config(args.config, overrides)


def _check_asset_dirs(args: argparse.Namespace) -> None:
    for name in ("hdris", "textures", "pbr_textures"):
        v = getattr(args, name, None)
        if v and not Path(v).is_dir():
            raise SystemExit(f"error: --{name.replace('_', '-')} {v}: no such folder")
    m = getattr(args, "meshes", None)
    if m and m != "default":
        p = m.split(":", 1)[1] if m.startswith(("shapenet:", "folder:")) else m
        if not Path(p).is_dir():
            raise SystemExit(f"error: --meshes {m}: no such folder")
        if not os.access(p, os.R_OK | os.X_OK):
            raise SystemExit(f"error: --meshes {m}: folder is not readable")


#: Mesh sources that are the embedded library (``generator.assets.meshes``), not a user's folder.
_EMBEDDED_SOURCES = ("default", "pybullet", "procedural")


def library_note(cfg) -> str | None:
    """What ``render`` says when a config meant for ShapeNetCore (``assets.meant_for = "shapenet"``: the
    ``paper`` preset and configs based on it) renders the embedded library instead; None otherwise."""
    meshes = str(cfg.assets.meshes).strip()
    if cfg.assets.meant_for != "shapenet" or meshes.split(":", 1)[0] not in _EMBEDDED_SOURCES:
        return None
    return (
        f"note: this config is meant for ShapeNetCore (assets.meant_for = \"shapenet\", as in the paper preset: "
        f"ShapeNet6D renders ShapeNet's objects), but it renders assets.meshes = {meshes!r}, the embedded library "
        "(pybullet_data models, procedural shapes, random_urdfs shapes), which is NOT ShapeNet: the objects, "
        "categories and sizes differ from the paper's.\n"
        "  To render ShapeNet: download ShapeNetCore (v1 or v2, https://shapenet.org, free registration) and pass "
        "--meshes /path/to/ShapeNetCore.v2 (or --set assets.meshes='\"shapenet:/path\"'); "
        "'assets list --meshes PATH' shows what it finds."
    )


def cmd_render(args: argparse.Namespace) -> int:
    from generator.run.executors import render_dataset

    _check_asset_dirs(args)
    cfg = _resolve_config(args)
    note = library_note(cfg)
    if note:
        print(note, file=sys.stderr)
    gpus = None
    if args.gpus is not None:  # one worker per listed GPU, each with its CUDA_VISIBLE_DEVICES
        from generator.run.executors import parse_gpus

        gpus = parse_gpus(args.gpus, args.workers)
        args.workers = len(gpus)
        if str(cfg.render.device).upper() == "CPU":
            print("note: --gpus with render.device CPU: Cycles renders on the CPU (--set render.device='\"GPU\"' "
                  "renders on the GPUs)", file=sys.stderr)
    if args.shards < 0 or args.start < 0 or args.workers < 0:
        print("error: --shards, --start and --workers must be >= 0", file=sys.stderr)
        return EXIT_USAGE
    if args.start + args.shards > MAX_SHARDS or args.workers > MAX_WORKERS or args.retries < 0:
        print(f"error: --start + --shards must be <= {MAX_SHARDS}, --workers <= {MAX_WORKERS} and --retries >= 0 "
              f"(got --start {args.start} --shards {args.shards} --workers {args.workers} --retries {args.retries})",
              file=sys.stderr)
        return EXIT_USAGE
    if args.timeout is not None and not args.timeout > 0:
        print(f"error: --timeout must be > 0 seconds, got {args.timeout}", file=sys.stderr)
        return EXIT_USAGE
    if not 0 <= args.wait <= 7 * 86400:
        print(f"error: --wait must be in [0, {7 * 86400}] seconds, got {args.wait}", file=sys.stderr)
        return EXIT_USAGE
    summary = render_dataset(args.out, cfg, args.shards, workers=args.workers, progress=not args.quiet,
                             start=args.start, executor=args.executor, timeout_s=args.timeout, retries=args.retries,
                             ray_address=args.ray_address, make_renderer=_factory(args), wait_s=args.wait, gpus=gpus)
    print(f"{args.out}: {summary.line()}")
    for i, msg in summary.failed:
        print(f"  shard {i} FAILED: {msg.splitlines()[0] if msg else ''}", file=sys.stderr)
    if summary.failed:
        return EXIT_INPUT
    if summary.busy:  # not complete yet: `render && trainer fit` must not start on a partial dataset
        shown = ", ".join(str(i) for i in sorted(summary.busy)[:10]) + (", ..." if len(summary.busy) > 10 else "")
        print(f"error: shard(s) {shown} of {args.out} are still being rendered by another worker: the dataset is not "
              f"complete yet; exit {EXIT_TEMPFAIL}: rerun the same command later (it renders what is left)",
              file=sys.stderr)
        return EXIT_TEMPFAIL
    return EXIT_OK


def _index_from_env() -> int | None:
    for k in INDEX_ENV:
        if os.environ.get(k, "").strip():
            try:
                return int(os.environ[k])
            except ValueError as e:
                raise SystemExit(f"error: ${k}={os.environ[k]!r} is not an integer") from e
    return None


def cmd_render_shard(args: argparse.Namespace) -> int:
    """Exit 0 when the shard is complete (rendered now or before), 75 (EX_TEMPFAIL) when another live worker holds
    it, so that array schedulers retry the task later."""
    from generator.run.claims import EX_TEMPFAIL, render_claimed
    from generator.run.dataset import load_dataset_config, open_or_create_dataset

    index = args.index if args.index is not None else _index_from_env()
    if index is None:
        print(f"error: no shard index: pass --index or set one of {', '.join('$' + k for k in INDEX_ENV)}",
              file=sys.stderr)
        return 2
    index += args.index_offset
    if index < 0:
        print(f"error: shard index {index} is negative", file=sys.stderr)
        return 2
    _check_asset_dirs(args)
    from generator.formats.remote import is_url

    if is_url(args.out):  # object storage: render in local scratch space, upload the shard, manifest last
        from generator.run.upload import render_shard_to_url

        def config(local):
            if args.config is None and local is not None:
                return load_dataset_config(local)
            args.config = args.config or "default"
            return _resolve_config(args)

        status = render_shard_to_url(args.out, index, config, _factory(args), progress=not args.quiet)
        if status == "busy":
            print(f"shard {index}: busy (another worker holds its claim); exit {EX_TEMPFAIL}: retry later")
            return EX_TEMPFAIL
        print(f"shard {index}: {status} ({args.out.rstrip('/')}/shards/shard-{index:06d})")
        return 0
    out = Path(args.out)
    if args.config is None and (out / "dataset.json").exists():
        cfg = load_dataset_config(out)
    else:
        args.config = args.config or "default"
        cfg = _resolve_config(args)
    ctx = open_or_create_dataset(out, cfg, progress=not args.quiet)
    status = render_claimed(ctx, index, _factory(args))
    if status == "busy":
        print(f"shard {index}: busy (another worker holds its claim); exit {EX_TEMPFAIL}: retry later")
        return EX_TEMPFAIL
    print(f"shard {index}: {status}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from generator.tools.verify import verify_dataset

    if args.expect_shards is not None and not 0 <= args.expect_shards <= MAX_SHARDS:
        print(f"error: --expect-shards must be in [0, {MAX_SHARDS}], got {args.expect_shards}", file=sys.stderr)
        return EXIT_USAGE
    if not 1 <= args.workers <= 256:
        print(f"error: --workers must be in [1, 256], got {args.workers}", file=sys.stderr)
        return EXIT_USAGE
    from generator.tools.verify_bop import bop_target, print_report, verify_bop

    bop = bop_target(args.dir, args.split)  # a BOP dataset folder (or one of its split folders): its own checks
    if bop is not None:
        return print_report(verify_bop(bop[0], split=bop[1], deep=not args.shallow, workers=args.workers,
                                       expect_shards=args.expect_shards, progress=not args.quiet), args.strict)
    rep = verify_dataset(args.dir, deep=not args.shallow, progress=not args.quiet, expect_shards=args.expect_shards,
                         workers=args.workers)
    for p in rep.problems:
        print(f"PROBLEM  {p}")
    for p in rep.incomplete:
        print(f"INCOMPLETE  {p} (no manifest: will be re-rendered on resume)")
    source = "--expect-shards" if args.expect_shards is not None else "dataset.json num_shards"
    for i in rep.missing:
        print(f"MISSING  shard {i} (shards/shard-{i:06d}): no shard folder, {source} is {rep.expected_shards}")
    missing = f", {len(rep.missing)} missing of {rep.expected_shards}" if rep.expected_shards is not None else ""
    print(f"{args.dir}: {len(rep.shards_ok)} shard(s) OK, {len(rep.problems)} problem(s), "
          f"{len(rep.incomplete)} incomplete{missing}, {rep.frames_checked} frame(s) decoded")
    if rep.problems:
        return EXIT_INPUT
    return EXIT_PROBLEMS if args.strict and (rep.incomplete or rep.missing) else EXIT_OK


def cmd_stats(args: argparse.Namespace) -> int:
    from generator.tools.stats import dataset_stats, format_stats

    if not 1 <= args.workers <= 256:
        print(f"error: --workers must be in [1, 256], got {args.workers}", file=sys.stderr)
        return EXIT_USAGE
    st = dataset_stats(args.dir, split=args.split, workers=args.workers)
    print(json.dumps(st, indent=1) if args.json else format_stats(st))
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    from generator.tools.preview import MAX_PREVIEW_FRAMES, write_preview

    if not 1 <= args.frames <= MAX_PREVIEW_FRAMES:
        print(f"error: --frames must be in [1, {MAX_PREVIEW_FRAMES}], got {args.frames}", file=sys.stderr)
        return EXIT_USAGE
    if args.shard is not None and args.shard < 0:
        print(f"error: --shard must be >= 0, got {args.shard}", file=sys.stderr)
        return EXIT_USAGE

    image = args.image
    if args.out is not None and str(args.out).lower().endswith(".png"):  # the old --out FILE.png: an alias
        if image is not None:
            print("error: --out FILE.png (the old name of --image) and --image exclude each other", file=sys.stderr)
            return EXIT_USAGE
        print(f"note: --out {args.out}: --out is a folder now; a .png path is taken as --image (deprecated)",
              file=sys.stderr)
        image = args.out
    elif args.out is not None:
        if image is not None:
            print("error: --out (a folder: OUT/preview.png) and --image FILE exclude each other", file=sys.stderr)
            return EXIT_USAGE
        image = Path(args.out) / "preview.png"
    out = write_preview(args.dir, image, max_frames=args.frames, shard=args.shard, poses=args.poses, split=args.split)
    print(f"wrote {out}")
    return 0


def cmd_export_bop(args: argparse.Namespace) -> int:
    from generator.formats.bop_export import export_bop

    if args.depth_scale is not None and not 0 < args.depth_scale <= 1000:
        print(f"error: --depth-scale must be in (0, 1000] mm per step, got {args.depth_scale}", file=sys.stderr)
        return EXIT_USAGE

    if args.layout == "webdataset":
        from generator.formats.bop_webdataset import WEBDATASET_SPLIT, export_webdataset

        if args.images_per_shard < 1:
            print(f"error: --images-per-shard must be >= 1, got {args.images_per_shard}", file=sys.stderr)
            return EXIT_USAGE
        summary = export_webdataset(args.dir, args.out, split=args.split or WEBDATASET_SPLIT,
                                    images_per_shard=args.images_per_shard, seed=args.seed,
                                    image_format=args.image_format, ply_format=args.ply_format,
                                    depth_scale=args.depth_scale, overwrite=args.overwrite, progress=not args.quiet,
                                    workers=args.workers)
    else:
        summary = export_bop(args.dir, args.out, split=args.split or "train_pbr", image_format=args.image_format,
                             ply_format=args.ply_format, depth_scale=args.depth_scale, overwrite=args.overwrite,
                             progress=not args.quiet, workers=args.workers)
    print(f"{args.out}: {summary.line()}")
    for note in summary.notes:
        print(f"  note: {note}")
    return 0


def cmd_migrate(args: argparse.Namespace) -> int:
    from generator.formats.migrate import migrate_dataset

    summary = migrate_dataset(args.dir, drop_normals=args.drop_normals, progress=not args.quiet)
    print(f"{args.dir}: {summary.line()}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m generator",
        description="ShapeNet6D factory: drop random meshes into an HDRI-lit box, settle them with PyBullet, render "
        "RGB-D, instance masks, UV and 6D poses with Blender/Cycles into sharded, checksummed datasets.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  python -m generator render --out data/shapenet6d --shards 2\n"
        "  python -m generator render --config tiny --set render.samples=8 --shards 4 --workers 2\n"
        "  SLURM_ARRAY_TASK_ID=7 python -m generator render-shard --out /scratch/ds --config default\n"
        "  python -m generator verify --data data/shapenet6d && python -m generator stats --data data/shapenet6d\n"
        "every command that reads a dataset takes it as --data DIR (the positional DIR is kept); --out is always a "
        "folder; --quiet silences progress",
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    def common_config(sp: argparse.ArgumentParser, default: str | None = "default") -> None:
        sp.add_argument(
            "--config", default=default,
            help="preset name (default, tiny, paper, fake) or a JSON file (may say \"base\": PRESET)",
        )
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override one config value, e.g. --set render.samples=32 (repeatable)")
        sp.add_argument("--seed", type=int, help="base seed (shard i uses derive_seed(seed, i))")
        sp.add_argument(
            "--meshes",
            help="mesh source: a ShapeNetCore root, any folder of OBJ/GLB/PLY/STL files, 'shapenet:DIR', "
            "'folder:DIR' or 'default' (embedded pybullet_data + procedural shapes)",
        )
        sp.add_argument("--hdris", help="folder of equirectangular .exr/.hdr environment maps (default: procedural)")
        sp.add_argument("--textures", help="folder of texture images (default: embedded photographs + procedural)")
        sp.add_argument("--pbr-textures", help="folder of PBR texture sets, ambientCG or Poly Haven layout (base "
                        "colour + roughness + normal maps; default: procedural)")
        sp.add_argument("--quiet", action="store_true", help="no progress bars")

    r = sub.add_parser("render", help="render shards 0..N-1 (resumes: complete shards are skipped)")
    r.add_argument("--out", default=DEFAULT_OUT, help=f"dataset folder (default {DEFAULT_OUT})")
    r.add_argument("--shards", type=int, required=True, help="number of shards")
    r.add_argument("--start", type=int, default=0, help="first shard index (default 0)")
    r.add_argument("--workers", type=int, default=1,
                   help="parallel shards: worker processes, one per shard (0 = render in this process)")
    r.add_argument("--gpus", metavar="LIST", default=None,
                   help="comma-separated GPU ids, e.g. 0,1: one worker per entry, each with CUDA_VISIBLE_DEVICES set "
                   "to it (0,0,1,1: two workers per GPU); sets the workers, needs render.device GPU, OPTIX or CUDA")
    r.add_argument("--threads", type=int, default=0, metavar="N",
                   help="Cycles CPU threads per worker (default 0: all cores; K workers on a C-core CPU node: C/K)")
    r.add_argument("--executor", default="local", choices=["local", "ray"],
                   help="local process pool (default) or Ray tasks (one per shard)")
    r.add_argument("--ray-address", default=None, help="Ray cluster address ('auto' to join one); default: local")
    r.add_argument("--timeout", type=float, default=None, help="seconds per shard before its worker is killed")
    r.add_argument("--retries", type=int, default=1, help="further attempts for a failed shard (default 1)")
    r.add_argument("--wait", type=float, default=DEFAULT_WAIT_S, metavar="SECONDS",
                   help="wait this long for shards of the range that another worker is rendering (rendering them "
                   "itself if that worker dies); exit 75 if some are still held then, 0 only when every shard of the "
                   f"range is complete (default {DEFAULT_WAIT_S:g}; 0: do not wait)")
    common_config(r)
    r.set_defaults(func=cmd_render)

    rs = sub.add_parser("render-shard", help="render one shard: what a Slurm/Kubernetes array task runs",
                        description="Render one shard. Exit 0 when it is complete (rendered now or before), 75 "
                        "(EX_TEMPFAIL) when another live worker holds it: let the scheduler retry the task.")
    rs.add_argument("--out", default=DEFAULT_OUT,
                    help=f"dataset folder or URL (s3://bucket/ds, gs://..., any fsspec URL; default {DEFAULT_OUT})")
    rs.add_argument("--index", type=int, help=f"shard index (default: ${' / $'.join(INDEX_ENV)})")
    rs.add_argument("--index-offset", type=int, default=0, help="added to the index (array ids starting at 1 etc.)")
    rs.add_argument("--threads", type=int, default=0, metavar="N",
                    help="Cycles CPU threads per worker (default 0: all cores; K workers on a C-core CPU node: C/K)")
    common_config(rs, default=None)
    rs.set_defaults(func=cmd_render_shard)

    v = sub.add_parser("verify", help="check complete shards against their manifests; exit 1 on any problem")
    v.add_argument("dir", help="dataset folder or URL (s3://bucket/ds, ...: read through a local cache)")
    v.add_argument("--shallow", action="store_true", help="sizes/checksums/annotations only, do not decode images")
    v.add_argument("--strict", action="store_true", help="exit 3 when incomplete or missing shards exist")
    v.add_argument("--expect-shards", type=int, default=None, metavar="N",
                   help="the dataset should hold shards 0..N-1: list those missing (exit 3 with --strict; default: "
                   "the N of `render --shards N`, recorded in dataset.json)")
    v.add_argument("--quiet", action="store_true", help="no progress bar or progress lines")
    v.add_argument("--workers", type=int, default=1, metavar="K",
                   help="check the shards in K processes (the same report as one; default 1)")
    v.add_argument("--split", default=None, metavar="NAME", help="BOP dataset folders: check only this split "
                   "(default: every split folder)")
    v.set_defaults(func=cmd_verify)

    s = sub.add_parser("stats", help="counts: shards, frames, objects, instances per frame, visible fractions")
    s.add_argument("dir", help="dataset folder or URL")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--workers", type=int, default=1, metavar="K",
                   help="read the shards in K processes where the dataset index is missing or stale (the same "
                   "report as one; default 1)")
    s.add_argument("--split", default=None, metavar="NAME", help="BOP dataset folders: the split to count "
                   "(needed when the folder has several, e.g. LineMOD's train and test)")
    s.set_defaults(func=cmd_stats)

    from generator.tools.index import add_index_parser

    add_index_parser(sub)

    pv = sub.add_parser("preview", help="PNG contact sheet: RGB, depth, mask overlay, projected axes and boxes")
    pv.add_argument("dir", help="dataset folder: our shards or a BOP dataset")
    pv.add_argument("--image", metavar="FILE", help="PNG file to write (default DIR/preview.png)")
    pv.add_argument("--out", metavar="DIR", help="folder to write preview.png into (an --out ending in .png is "
                    "taken as --image: the old, deprecated form)")
    pv.add_argument("--frames", type=int, default=8, help="frames to show")
    pv.add_argument("--shard", type=int, default=None, help="only this shard (BOP folders: this scene)")
    pv.add_argument("--poses", action="store_true", help="two more tiles per row: each instance's mesh under its "
                    "ground-truth pose, its silhouette contour over the RGB and rendered minus measured depth")
    pv.add_argument("--split", default=None, metavar="NAME", help="BOP dataset folders: the split to preview "
                    "(needed when the folder has several, e.g. LineMOD's train and test)")
    pv.set_defaults(func=cmd_preview)

    eb = sub.add_parser("export-bop", help="write the dataset in BOP format (models in mm, train_pbr/ scenes, masks)")
    eb.add_argument("dir", help="dataset folder or URL")
    eb.add_argument("out", help="BOP dataset folder to write (an export of the same dataset is updated/resumed)")
    eb.add_argument("--layout", default="scenewise", choices=["scenewise", "webdataset"],
                    help="BOP-scenewise scene folders (default) or BOP-webdataset tar shards (docs/bop.md)")
    eb.add_argument("--split", default=None,
                    help="split folder name (default train_pbr; with --layout webdataset train_pbr_web)")
    eb.add_argument("--images-per-shard", type=int, default=1000,
                    help="--layout webdataset: images per tar shard (default 1000, as BOP's)")
    eb.add_argument("--seed", type=int, default=0,
                    help="--layout webdataset: seed of the shuffle of the images over the shards (default 0)")
    eb.add_argument("--image-format", default="png", choices=["png", "jpg"], help="rgb images (default png)")
    eb.add_argument("--ply-format", default="ascii", choices=["ascii", "binary"], help="models (default ascii)")
    eb.add_argument("--depth-scale", type=float, default=None,
                    help="mm per depth PNG step (default: smallest of 0.1, 0.25, 0.5, 1, ... that does not clip)")
    eb.add_argument("--overwrite", action="store_true", help="replace a BOP folder holding another dataset")
    eb.add_argument("--workers", type=int, default=1, help="processes exporting shards in parallel (default 1)")
    eb.add_argument("--quiet", action="store_true", help="no progress bars")
    eb.set_defaults(func=cmd_export_bop)

    mg = sub.add_parser("migrate", help="rewrite version-1 shards in shard format version 2 (atomic per shard, "
                        "resumable) and a version-2 dataset.json in version 3 (objects in objects.json)")
    mg.add_argument("dir", help="dataset folder")
    mg.add_argument("--drop-normals", action="store_true",
                    help="leave the normal images out (new version-2 renders have none by default)")
    mg.add_argument("--quiet", action="store_true", help="no progress bars")
    mg.set_defaults(func=cmd_migrate)
    from generator.tools.config_show import add_config_parser  # config show / config presets (issue 33)

    add_config_parser(sub)

    try:
        from generator.assets.cli import add_assets_parser
    except ImportError:
        add_assets_parser = None
    if add_assets_parser is not None:
        add_assets_parser(sub)
    from generator.cli_names import alias_positionals  # --data DIR / --out DIR beside the positional forms

    for sp in sub.choices.values():
        alias_positionals(sp)
    return p


def main(argv: list[str] | None = None) -> int:
    from generator.config import ConfigError
    from generator.errors import UsageError, UserError, stdout_closed
    from generator.formats.shards import ShardFormatError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        from generator.cli_names import resolve_aliases

        resolve_aliases(args)
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"error: config: {e}", file=sys.stderr)
        return EXIT_USAGE
    except UsageError as e:
        print(error_line(e), file=sys.stderr)
        return EXIT_USAGE
    except (ShardFormatError, UserError) as e:
        print(error_line(e), file=sys.stderr)
        return EXIT_INPUT
    except TimeoutError as e:  # a deadline of the project's own (generator.run.deadlines, a lock)
        print(error_line(e), file=sys.stderr)
        return EXIT_DEADLINE
    except BrokenPipeError:  # `... | head`: the reader has what it wanted
        return stdout_closed()
    except OSError as e:  # a path the user named that cannot be read or written
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("interrupted: complete shards are kept; rerun the same command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
