"""``python -m trainer eval``: its parser and run; the checkpoint with its own config (+ ``--set``) that ``eval`` and
``predict`` load. The protocol itself is ``trainer.eval.protocol``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

# torch and the protocol (which imports it) are imported where they are used, so that building the parser
# (`python -m trainer --help`) does not import torch.

__all__ = ["EVAL_FLAGS", "METHOD_GRID", "add_eval_parser", "apply_tuned", "checkpoint_and_config", "eval_objects",
           "flag_overrides", "resolve_eval_config", "with_overrides"]

#: The eval flags and the ``eval`` config key each one sets (``--k 8`` = ``--set eval.k_support=8``).
EVAL_FLAGS = {"k": "k_support", "objects": "objects", "views": "views", "select": "select",
              "ransac_iters": "ransac_iters", "icp": "icp", "max_queries": "max_queries_per_object",
              "baselines": "baselines", "batch_size": "batch_size", "seed": "seed", "support_split": "support_split",
              "query_split": "query_split", "targets": "targets", "symmetric_from": "symmetric_from",
              "protocol": "protocol", "sweep": "sweep", "depth": "depth"}

#: The method's eval-side options a validation sweep tries (``--sweep``): view rule and ranking, and the match
#: probability threshold (``model.match_threshold``; None = the checkpoint's own).
METHOD_GRID = [
    {"views": "best", "select": "loss"},  # FS6D §3.3.5: each view's pose, the least alignment loss wins
    {"views": "best", "select": "fitness"},
    {"views": "pooled", "select": "loss"},
]
THRESHOLD_GRID = (0.0, None)


def with_overrides(cfg: Any, model: Any, overrides: list[str], where: Any = "the checkpoint") -> tuple[Any, Any]:
    """``cfg`` with ``overrides`` applied, and the model rebuilt from it when its ``model`` section changed (the
    model applies ``match_threshold`` itself), carrying the same weights; ``model`` may be None (``--oracle``). An
    override that changes the network's shape is a ``ConfigError``."""
    from trainer.config import ConfigError, apply_overrides, config_from_dict
    from trainer.model.net import build_model

    new = config_from_dict(apply_overrides(cfg.to_dict(), overrides)) if overrides else cfg
    if model is not None and new.model != model.cfg:
        rebuilt = build_model(new).eval()
        try:
            rebuilt.load_state_dict(model.state_dict())
        except RuntimeError as e:
            raise ConfigError(f"{where}: the --set model.* overrides change the network's shape; its "
                              f"weights do not fit ({str(e).splitlines()[0]})") from e
        model = rebuilt
    return new, model


def resolve_eval_config(checkpoint: Path, overrides: list[str]) -> tuple[Any, Any]:
    """The checkpoint's own resolved config (the model's crop size, point count...) with ``--set`` overrides
    (e.g. another split, or ``model.match_threshold``), and the model rebuilt from it (``with_overrides``)."""
    from trainer.checkpoint import load_model

    model, cfg, _ = load_model(checkpoint)
    cfg, model = with_overrides(cfg, model, overrides, checkpoint)
    return model, cfg


def checkpoint_and_config(checkpoint: Path | None, overrides: list[str], missing_hint: str = "") -> tuple | None:
    """``resolve_eval_config`` for a command (``eval``, ``predict``): ``(model, cfg)``, or None after printing the
    error (no such checkpoint file; a ``--set`` the config rejects)."""
    import sys

    from trainer.config import ConfigError

    if checkpoint is None or not Path(checkpoint).is_file():
        print(f"error: --checkpoint {checkpoint}: no such file{missing_hint}", file=sys.stderr)
        return None
    try:
        return resolve_eval_config(Path(checkpoint), overrides)
    except ConfigError as e:
        print(f"error: config: {e}", file=sys.stderr)
        return None


def checkpoint_status(checkpoint: Path | None) -> int:
    """The exit status after ``checkpoint_and_config`` returned None: 1 when the checkpoint file is missing (an
    input that cannot be read), 2 when no checkpoint was named or a ``--set`` was refused (usage)."""
    from generator.errors import EXIT_INPUT, EXIT_USAGE

    return EXIT_INPUT if checkpoint is not None and not Path(checkpoint).is_file() else EXIT_USAGE


def flag_overrides(args: Any, flags: dict[str, str] = EVAL_FLAGS, section: str = "eval") -> list[str]:
    """``--set``-style overrides for the flags given on the command line (a flag left out changes nothing)."""
    import json

    out = []
    for flag, key in flags.items():
        v = getattr(args, flag, None)
        if v is None:
            continue
        if flag == "baselines":
            v = [b for b in str(v).split(",") if b]
        if flag == "objects" and v == "test-group":
            v = "test"
        out.append(f"{section}.{key}={json.dumps(v)}")
    return out


def apply_tuned(tuned_dir: Path, cfg: Any, split: Any, data: Path) -> list[str]:
    """The overrides a validation sweep chose (``TUNED/tuned.json``), after checking that it was made on this
    dataset's validation objects under the same split; raises ``EvalError`` otherwise."""
    import json

    from trainer.eval.settings import EvalError

    f = Path(tuned_dir) / "tuned.json"
    try:
        t = json.loads(f.read_text())
        chosen = t["overrides"]
        made_on = t["val_obj_ids"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise EvalError(f"--tuned {tuned_dir}: no readable tuned.json of a `trainer eval --objects val --sweep` "
                        f"({e})") from e
    if sorted(int(i) for i in made_on) != sorted(split.val_obj_ids) or not made_on:
        raise EvalError(f"--tuned {tuned_dir}: tuned on objects {made_on}, but this checkpoint's validation objects "
                        f"are {list(split.val_obj_ids)}: tune on the same split")
    if Path(t.get("dataset", "")).resolve() != Path(data).resolve():
        print(f"note: --tuned {tuned_dir} was tuned on {t.get('dataset')}, evaluating {data}", flush=True)
    if not isinstance(chosen, list) or not all(isinstance(c, str) for c in chosen):
        raise EvalError(f"--tuned {tuned_dir}: 'overrides' must be a list of KEY=VALUE strings")
    return chosen


def eval_objects(cfg: Any, ids: list[int], bop: bool) -> tuple[list[int], Any]:
    """The objects ``cfg.eval.objects`` names under the checkpoint's split, and the split."""
    from trainer.data.splits import make_split
    from trainer.eval.settings import EvalError

    split = make_split(ids, cfg.split, bop=bop)
    which = cfg.eval.objects
    if which == "all":
        return ids, split
    if which == "val":
        if split.val_images is not None:
            raise EvalError("--objects val on a BOP folder: its validation set is held-out training images "
                            "(split.val_mode 'images'), which fit validates on; tune eval settings on rendered "
                            "shards' validation objects, or pass --set split.val_mode='\"objects\"'")
        if not split.val_obj_ids:
            raise EvalError(f"--objects val: the split has no validation objects ({split.to_dict()}; "
                            "split.val_fraction > 0 makes some)")
        return list(split.val_obj_ids), split
    return list(split.test_obj_ids), split


def _sweep(data: Path, cfg: Any, model: Any, obj_ids: list[int], out: Path, device: str, quiet: bool,
           base: dict[str, Any], split: Any) -> dict[str, Any]:
    """The validation sweep (``--objects val --sweep``): the method's options (``METHOD_GRID`` x thresholds) and
    every FPFH voxel; writes ``tuned.json`` (the winners as overrides) and ``sweep.md``; returns tuned.json's dict."""
    import dataclasses
    import json

    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import ModelMatcher

    def score(row: dict[str, Any]) -> tuple[float, float]:
        return (round(float(row["adds_auc"]), 6), round(float(row["add_auc"]), 6))

    lines = ["# Validation sweep", "", f"- validation objects {obj_ids}; every row on the same queries",
             "- chosen: the highest mean ADD-S AUC, then ADD AUC", ""]
    chosen: list[str] = []
    # 1. the baselines, every FPFH voxel in one pass (the method's rows of this pass are the grid's first entry)
    fp = {m: r[-1] for m, r in base["tables"].items() if m.startswith("fpfh")}
    lines += ["| baseline | voxel = size / | ADD-S AUC | ADD AUC |", "|---|---:|---:|---:|"]
    for name in ("fpfh", "fpfh_crop"):
        rows = {m: r for m, r in fp.items() if m.split("@")[0] == name}
        if not rows:
            continue
        best = max(rows, key=lambda m: score(rows[m]))
        for m, r in rows.items():
            mark = " **chosen**" if m == best else ""
            lines.append(f"| {name} | {m.split('/')[-1]} | {r['adds_auc']:.1f} | {r['add_auc']:.1f}{mark} |")
        key = "fpfh_voxel_div" if name == "fpfh" else "fpfh_crop_voxel_div"
        chosen.append(f"eval.{key}={float(best.split('/')[-1]):g}")
    # 2. the method's options
    own = float(model.cfg.match_threshold)
    grid = []
    for g in METHOD_GRID:
        for th in THRESHOLD_GRID:
            t = own if th is None else th
            if th is None and own in THRESHOLD_GRID:
                continue
            grid.append({**g, "match_threshold": t})
    lines += ["", "| views | select | match_threshold | ADD-S AUC | ADD AUC | rotations off by > 90° (%) |",
              "|---|---|---:|---:|---:|---:|"]
    results = []
    for i, g in enumerate(grid):
        ov = [f"eval.views={json.dumps(g['views'])}", f"eval.select={json.dumps(g['select'])}",
              f"model.match_threshold={g['match_threshold']}"]
        c, m = with_overrides(cfg, model, ov + ["eval.sweep=false", "eval.baselines=[]"])
        if not quiet:
            print(f"sweep {i + 1}/{len(grid)}: {g}", flush=True)
        r = evaluate(data, c.data, obj_ids, out / "sweep" / f"method-{i}", matcher=ModelMatcher(m, device),
                     settings=c.eval, progress=not quiet)
        row = r["tables"]["fs6d_dpm"][-1]
        results.append((g, row, ov))
    best = max(range(len(results)), key=lambda i: score(results[i][1]))
    for i, (g, row, _) in enumerate(results):
        mark = " **chosen**" if i == best else ""
        lines.append(f"| {g['views']} | {g['select']} | {g['match_threshold']:g} | {row['adds_auc']:.1f} | "
                     f"{row['add_auc']:.1f}{mark} | {row.get('rot_over_90', float('nan')):.0f} |")
    chosen += results[best][2]
    tuned = {"dataset": str(data), "val_obj_ids": list(obj_ids), "split": split.to_dict(), "overrides": chosen,
             "settings": dataclasses.asdict(cfg.eval)}
    (out / "tuned.json").write_text(json.dumps(tuned, indent=1) + "\n")
    lines += ["", "Chosen (`tuned.json`, applied to a test evaluation by `--tuned " + str(out) + "`): "
              + ", ".join(f"`{c}`" for c in chosen)]
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    return tuned


def _run_eval(args: Any) -> int:
    import sys

    import torch

    from generator.errors import EXIT_INPUT, EXIT_USAGE
    from trainer.config import ConfigError
    from trainer.data.bop import BopFormatError, is_bop_folder, open_any
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalError, GroundTruthMatcher, ModelMatcher
    from trainer.eval.sources import resolve_sources

    flags = flag_overrides(args)
    if args.vis < 0:
        print(f"error: --vis must be >= 0 (pictures to write), got {args.vis}", file=sys.stderr)
        return EXIT_USAGE
    if args.oracle:
        from trainer.config import load_config

        try:
            model, cfg = None, load_config(args.config or "default", args.overrides + flags)
        except ConfigError as e:
            print(f"error: config: {e}", file=sys.stderr)
            return 2
    else:
        loaded = checkpoint_and_config(args.checkpoint, args.overrides, missing_hint=" (or pass --oracle)")
        if loaded is None:
            return checkpoint_status(args.checkpoint)
        model, cfg = loaded
    from generator.shards import ShardFormatError, is_url, open_dataset

    try:  # a dataset URL (s3://...) is read through its local cache folder
        data = open_dataset(args.data).root if is_url(args.data) else Path(args.data)
    except ShardFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    try:
        if not data.exists():
            raise FileNotFoundError(f"--data {data}: no such folder")
        from trainer.fit import note_missing_shards

        note_missing_shards(data, "evaluating")  # recorded shards that are not complete: never silent
        if flags:
            cfg, model = with_overrides(cfg, model, args.overrides + flags)
        src = resolve_sources(data, cfg.eval)
        ds = open_any(data, src.query_split)
        ids = sorted(int(i) for i in ds.objects)
        obj_ids, split = eval_objects(cfg, ids, is_bop_folder(data))
        if args.tuned is not None:
            tuned = apply_tuned(args.tuned, cfg, split, data)
            print(f"eval: settings tuned on the validation objects ({args.tuned}/tuned.json): {' '.join(tuned)}",
                  flush=True)
            cfg, model = with_overrides(cfg, model, tuned + args.overrides + flags)
        settings = cfg.eval
        if settings.sweep and settings.objects != "val":
            raise EvalError("--sweep tunes on the validation objects only: pass --objects val (the test objects are "
                            "evaluated once, with --tuned DIR)")
        if settings.sweep and model is None:
            raise EvalError("--sweep needs a checkpoint (the method's options are part of the sweep)")
    except (ConfigError, EvalError) as e:
        print(f"error: {'config: ' if isinstance(e, ConfigError) else ''}{e}", file=sys.stderr)
        return EXIT_USAGE
    except (BopFormatError, ShardFormatError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except Exception as e:  # noqa: BLE001 - a dataset that cannot be read, whatever its reader raised
        print(f"error: {data}: {e}", file=sys.stderr)
        return EXIT_INPUT
    if not obj_ids:
        print(f"error: no objects to evaluate in {data} (split {cfg.split})", file=sys.stderr)
        return 2
    names = {"test": "the test objects", "val": "the validation objects", "all": "every object (all novel)"}
    print(f"eval: objects: {names[settings.objects]} {obj_ids} (split: train {list(split.train_obj_ids)}, "
          f"validation {list(split.val_obj_ids)}, test {list(split.test_obj_ids)})", flush=True)
    device = "cuda" if args.device == "auto" and torch.cuda.is_available() else ("cpu" if args.device == "auto"
                                                                                  else args.device)
    matcher = GroundTruthMatcher() if model is None else ModelMatcher(model, device)
    name = "gt_matches" if model is None else "fs6d_dpm"
    out = Path(args.out)
    vis: list[Path] = []
    try:
        r = evaluate(data, cfg.data, obj_ids, out, matcher=matcher, method_name=name, settings=settings,
                     progress=not args.quiet)
        if settings.sweep:
            _sweep(data, cfg, model, obj_ids, out, device, args.quiet, r, split)
        if args.vis:
            from trainer.eval.vis import write_eval_vis

            vis = write_eval_vis(data, r, out / "vis", args.vis, name)
    except EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except (BopFormatError, ShardFormatError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    print((out / "results.md").read_text())
    if settings.sweep:
        print((out / "sweep.md").read_text())
    extra = ", predictions_bop_icp.csv" if settings.icp else ""
    sweep = ", sweep.md, tuned.json" if settings.sweep else ""
    vis_note = f", vis/ ({len(vis)} PNG)" if args.vis else ""
    print(f"wrote {out}/results.md, results.csv, results.json, summary.json, accuracy_threshold.png, "
          f"predictions_bop.csv{extra}, model_points.npz{sweep}{vis_note}")
    return 0 if r["tables"] else 1


def add_eval_parser(sub: Any) -> None:
    import argparse

    from trainer.config import BASELINES, EvalConfig

    d = EvalConfig()
    base_help = "; ".join(f"{k} = {v}" for k, v in BASELINES.items())
    p = sub.add_parser(
        "eval",
        help="the FS6D protocol on novel objects: ADD-S / ADD / ADD(S) AUC, ADD-0.1d, ADD(S)-0.1d, baselines, BOP CSV",
        description="Evaluate a checkpoint with the FS6D protocol: for every evaluated object, 16 support views by "
        "farthest rotation sampling; poses by batched RANSAC over the support views (best view wins), no iterative "
        "refinement. BOP folders: supports from the training split, queries from the test split (its BOP19 targets "
        "when test_targets_bop19.json exists); our shards: supports and queries from disjoint scenes. The method "
        "sees the k support views (RGB-D, mask, pose) and the query crop only: every size it uses comes from the "
        "support views; the CAD model is for the metrics (ADD / ADD-S on surface samples, its diameter for "
        "ADD-0.1d). Object sets: --objects test (default: evaluated once per configuration), val (where every "
        "choice is made: --sweep tries the method's eval options and the FPFH voxels and writes tuned.json), all. "
        "Every flag below is an alias of one key of the config's eval section (--set eval.KEY=VALUE).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  python -m trainer eval --data data/shapenet6d --checkpoint runs/tiny/best.pt --out "
        "evals/tiny\n  python -m trainer eval --data data/small --checkpoint runs/small/best.pt --objects val "
        "--sweep --out evals/small-val\n  python -m trainer eval --data data/small --checkpoint runs/small/best.pt "
        "--tuned evals/small-val --out evals/small   # the test objects, with what validation chose\n"
        "  python -m trainer eval --data data/bop/lm --checkpoint runs/lm-g0/best.pt --out evals/lm-g0 "
        "\\\n      --set split.preset=linemod --set split.test_group=0   # supports: train, queries: test "
        "(BOP19 targets)\n\n"
        "baselines (what each receives):\n" + "\n".join(f"  {k}: {v}" for k, v in BASELINES.items()) + "\n\n"
        "writes EVAL/results.md (the layout of the paper's Table 2 for YCB-V, Table 3 per group for LineMOD, with "
        "FS6D-DPM's own numbers in a \"paper\" column), results.csv (every metric per object and method), "
        "results.json, summary.json (splits, symmetric set, means, each object's support-view size and CAD "
        "diameter), accuracy_threshold.png, predictions_bop.csv (scene_id,im_id,obj_id,score,R,t,time; the "
        "source's scene_id / im_id, R row-major, t mm, time per image), model_points.npz (the metric points) and, with "
        "--vis N, vis/ (N pose pictures).",
    )
    p.add_argument("--data", default="data/shapenet6d", help="dataset folder: shards or a BOP dataset")
    p.add_argument("--checkpoint", type=Path, help="a checkpoint of `python -m trainer fit` (best.pt / last.pt)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--objects", choices=("test", "val", "all", "test-group"), default=None,
                   help="eval.objects: test = the split's test objects (default), val = its validation objects, all "
                   "= every object is novel (test-group: the same as test)")
    p.add_argument("--sweep", action="store_const", const=True, default=None,
                   help="eval.sweep: with --objects val, try the method's eval options (view rule, ranking, match "
                   "threshold) and every FPFH voxel (eval.fpfh_sweep), write OUT/tuned.json and OUT/sweep.md")
    p.add_argument("--tuned", type=Path, default=None, metavar="DIR",
                   help="apply the settings a validation sweep chose (DIR/tuned.json, made on this split's "
                   "validation objects); flags and --set still override them")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override the checkpoint's config, e.g. --set split.test_group=1, --set eval.model_points=5000")
    p.add_argument("--config", default=None, help="with --oracle: the config preset/file (data settings)")
    p.add_argument("--oracle", action="store_true", help="no model: ground-truth matches (the solver's upper bound)")
    p.add_argument("--support-split", default=None, metavar="SPLIT",
                   help="eval.support_split: BOP folders: the split of the support views (default: LineMOD train, "
                   "else train_real; YCB-V train_real; a folder's only split otherwise)")
    p.add_argument("--query-split", default=None, metavar="SPLIT",
                   help="eval.query_split: BOP folders: the split of the queries (default: test for LineMOD / YCB-V)")
    p.add_argument("--targets", choices=("auto", "bop19", "all"), default=None,
                   help="eval.targets: queries on a BOP split: bop19 = the instances of test_targets_bop19.json, all "
                   "= every annotated instance; auto (default) = bop19 on the test split when the file exists")
    p.add_argument("--symmetric-from", choices=("auto", "paper", "models_info", "detect", "none"), default=None,
                   help="eval.symmetric_from: objects that use ADD-S in the ADD(S) columns: paper = LineMOD "
                   "eggbox+glue / YCB-V PoseCNN set (024, 036, 051, 052, 061); models_info = the dataset's "
                   "symmetries; detect = detected from the CAD models (1 %% of the diameter); auto (default) = "
                   "paper for LineMOD / YCB-V, models_info for other BOP folders, our shards' dataset.json "
                   "symmetry else detected")
    p.add_argument("--protocol", choices=("auto", "linemod", "ycbv", "none"), default=None,
                   help="eval.protocol: the paper layout and numbers to compare with (auto: from the BOP folder name)")
    p.add_argument("--k", type=int, default=None,
                   help=f"eval.k_support: support views per object, 1-64 (default {d.k_support}, the paper's)")
    p.add_argument("--views", choices=("best", "pooled"), default=None,
                   help="eval.views: best (default) = a RANSAC pose per support view, one wins (the paper, §3.3.5); "
                   "pooled = one RANSAC over the matches of all views (not the paper's rule)")
    p.add_argument("--select", choices=("loss", "fitness"), default=None,
                   help="eval.select: with --views best, how the views' poses are ranked: loss (default) = each "
                   "pose's own matches' alignment loss (the paper, §3.3.5); fitness = every support view's points "
                   "moved by the pose onto the query crop's points, mean truncated distance")
    p.add_argument("--ransac-iters", type=int, default=None, metavar="N",
                   help=f"eval.ransac_iters: RANSAC hypotheses per support view at most (default {d.ransac_iters}; "
                   "each view stops early at 99.9%% confidence); the same solver for the method and the oracle")
    p.add_argument("--icp", action="store_const", const=True, default=None,
                   help="eval.icp: also report the method's poses refined by point-to-point ICP, as a separate '+icp' "
                   "row (the paper compares every method without refinement)")
    p.add_argument("--max-queries", type=int, default=None, metavar="N",
                   help="eval.max_queries_per_object: at most N queries per object, a seeded sample (default: all)")
    p.add_argument("--baselines", default=None,
                   help=f"eval.baselines: comma-separated, default {','.join(d.baselines)}; fpfh rows need open3d "
                   f"(make setup-bench). {base_help}")
    p.add_argument("--batch-size", type=int, default=None, metavar="B",
                   help=f"eval.batch_size: queries of one object per network and solver call (default {d.batch_size})")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the network runs")
    p.add_argument("--seed", type=int, default=None, help="eval.seed: support views, query sample, RANSAC (default 0)")
    p.add_argument("--depth", choices=("exact", "sensor"), default=None,
                   help="eval.depth: the depth of supports and queries alike: exact (default) or sensor (the frames' "
                   "depth_sensor image where the dataset has one, else eval.sensor_model, kinect, simulated online, "
                   "seeded); BOP folders keep their own depth")
    p.add_argument("--vis", type=int, default=0, metavar="N",
                   help="also write N pictures of evaluated queries to OUT/vis/ (not a config key): the predicted "
                   "(magenta) and ground-truth (green) poses' CAD contours over the RGB, the predicted pose's "
                   "rendered minus measured depth, the rotation and translation errors")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_eval)
