"""``python -m trainer eval``: its parser and run; the checkpoint with its own config (+ ``--set``) that ``eval`` and
``predict`` load. The protocol itself is ``trainer.eval.protocol``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from trainer.eval.protocol import evaluate
from trainer.eval.settings import EvalError, EvalSettings, GroundTruthMatcher, ModelMatcher
from trainer.eval.sources import resolve_sources

__all__ = ["add_eval_parser", "checkpoint_and_config", "resolve_eval_config"]


def resolve_eval_config(checkpoint: Path, overrides: list[str]) -> tuple[Any, Any]:
    """The checkpoint's own resolved config (the model's crop size, point count...) with ``--set`` overrides
    (e.g. another split, or ``model.match_threshold``), and the model rebuilt from it: the overridden ``model``
    section is the model's own config (it applies ``match_threshold`` itself)."""
    from trainer.checkpoint import load_model
    from trainer.config import ConfigError, apply_overrides, config_from_dict
    from trainer.model.net import build_model

    model, cfg, ckpt = load_model(checkpoint)
    if overrides:
        cfg = config_from_dict(apply_overrides(cfg.to_dict(), overrides))
        if cfg.model != model.cfg:
            rebuilt = build_model(cfg).eval()
            try:
                rebuilt.load_state_dict(ckpt["model"])
            except RuntimeError as e:
                raise ConfigError(f"{checkpoint}: the --set model.* overrides change the network's shape; its "
                                  f"weights do not fit ({str(e).splitlines()[0]})") from e
            model = rebuilt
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


def _run_eval(args: Any) -> int:
    import sys

    from trainer.config import ConfigError
    from trainer.data.bop import BopFormatError, open_any
    from trainer.data.splits import make_split

    if args.oracle:
        from trainer.config import load_config

        model, cfg = None, load_config(args.config or "default", args.overrides)
    else:
        loaded = checkpoint_and_config(args.checkpoint, args.overrides, missing_hint=" (or pass --oracle)")
        if loaded is None:
            return 2
        model, cfg = loaded
    from generator.shards import ShardFormatError, is_url, open_dataset

    try:  # a dataset URL (s3://...) is read through its local cache folder
        data = open_dataset(args.data).root if is_url(args.data) else Path(args.data)
    except ShardFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    baselines = tuple(b for b in args.baselines.split(",") if b) if args.baselines else ()
    unknown = sorted(set(baselines) - {"tp_ub", "gt_matches", "fpfh"})
    if unknown:
        print(f"error: --baselines: unknown {unknown} (known: tp_ub, gt_matches, fpfh)", file=sys.stderr)
        return 2
    settings = EvalSettings(k_support=args.k, icp=args.icp, max_queries_per_object=args.max_queries,
                            baselines=baselines, seed=args.seed, support_split=args.support_split,
                            query_split=args.query_split, targets=args.targets, symmetric_from=args.symmetric_from,
                            protocol=args.protocol, batch_size=args.batch_size, views=args.views,
                            ransac_iters=args.ransac_iters, select=args.select)
    try:
        if not data.exists():
            raise FileNotFoundError(f"{data}: no such folder")
        src = resolve_sources(data, settings)
        ds = open_any(data, src.query_split)
    except (EvalError, BopFormatError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        print(f"error: {data}: {e}", file=sys.stderr)
        return 2
    ids = sorted(int(i) for i in ds.objects)
    try:
        obj_ids = ids if args.objects == "all" else list(make_split(ids, cfg.split).test_obj_ids)
    except ConfigError as e:
        print(f"error: split: {e}", file=sys.stderr)
        return 2
    if not obj_ids:
        print(f"error: no objects to evaluate in {data} (split {cfg.split})", file=sys.stderr)
        return 2
    device = "cuda" if args.device == "auto" and torch.cuda.is_available() else ("cpu" if args.device == "auto"
                                                                                  else args.device)
    matcher = GroundTruthMatcher() if model is None else ModelMatcher(model, device)
    name = "gt_matches" if model is None else "fs6d_dpm"
    try:
        r = evaluate(data, cfg.data, obj_ids, args.out, matcher=matcher, method_name=name, settings=settings,
                     progress=not args.quiet)
    except (EvalError, BopFormatError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "results.md").read_text())
    extra = ", predictions_bop_icp.csv" if args.icp else ""
    print(f"wrote {args.out}/results.md, results.csv, results.json, summary.json, accuracy_threshold.png, "
          f"predictions_bop.csv{extra}")
    return 0 if r["tables"] else 1


def add_eval_parser(sub: Any) -> None:
    import argparse

    p = sub.add_parser(
        "eval",
        help="the FS6D protocol on novel objects: ADD-S / ADD / ADD(S) AUC, ADD-0.1d, ADD(S)-0.1d, baselines, BOP CSV",
        description="Evaluate a checkpoint with the FS6D protocol: for every evaluated object, 16 support views by "
        "farthest rotation sampling; poses by batched RANSAC over the support views (best view wins), no iterative "
        "refinement. BOP folders: supports from the training split, queries from the test split (its BOP19 targets "
        "when test_targets_bop19.json exists); our shards: supports and queries from disjoint scenes. The splits "
        "used are printed and written in the table's header and summary.json. Baselines in the same table: TP-UB, "
        "the pose solver on ground-truth matches, Open3D FPFH registration (if installed), none refined.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  python -m trainer eval --data data/shapenet6d --checkpoint runs/tiny/best.pt --out "
        "evals/tiny\n  python -m trainer eval --data data/bop/lm --checkpoint runs/lm-g0/best.pt --out evals/lm-g0 "
        "\\\n      --set split.preset='\"linemod\"' --set split.test_group=0   # supports: train, queries: test "
        "(BOP19 targets)\n  python -m trainer eval --data data/bop/ycbv --checkpoint runs/ycbv-g1/best.pt --out "
        "evals/ycbv-g1 \\\n      --set split.preset='\"ycbv\"' --set split.test_group=1   # supports: train_real\n\n"
        "writes EVAL/results.md (the layout of the paper's Table 2 for YCB-V, Table 3 per group for LineMOD, with "
        "FS6D-DPM's own numbers in a \"paper\" column), results.csv (every metric per object and method), "
        "results.json, summary.json (splits, symmetric set, means), accuracy_threshold.png and predictions_bop.csv "
        "(scene_id,im_id,obj_id,score,R,t,time; the source's scene_id / im_id, R row-major, t mm, time per image).",
    )
    p.add_argument("--data", default="data/shapenet6d", help="dataset folder: shards or a BOP dataset")
    p.add_argument("--checkpoint", type=Path, help="a checkpoint of `python -m trainer fit` (best.pt / last.pt)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--objects", choices=("test-group", "all"), default="test-group",
                   help="test-group: the checkpoint split's held-out objects; all: every object is novel")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override the checkpoint's config, e.g. --set split.test_group=1")
    p.add_argument("--config", default=None, help="with --oracle: the config preset/file (data settings)")
    p.add_argument("--oracle", action="store_true", help="no model: ground-truth matches (the solver's upper bound)")
    p.add_argument("--support-split", default=None, metavar="SPLIT",
                   help="BOP folders: the split of the support views (default: LineMOD train, else train_real; YCB-V "
                   "train_real; a folder's only split otherwise)")
    p.add_argument("--query-split", default=None, metavar="SPLIT",
                   help="BOP folders: the split of the queries (default: test for LineMOD / YCB-V)")
    p.add_argument("--targets", choices=("auto", "bop19", "all"), default="auto",
                   help="queries on a BOP split: bop19 = the instances of test_targets_bop19.json, all = every "
                   "annotated instance; auto = bop19 on the test split when the file exists")
    p.add_argument("--symmetric-from", choices=("auto", "paper", "models_info", "none"), default="auto",
                   help="objects that use ADD-S in the ADD(S) columns: paper = LineMOD eggbox+glue / YCB-V PoseCNN set "
                   "(024, 036, 051, 052, 061); models_info = the dataset's symmetries; auto = paper for LineMOD / "
                   "YCB-V, models_info otherwise")
    p.add_argument("--protocol", choices=("auto", "linemod", "ycbv", "none"), default="auto",
                   help="the paper layout and numbers to compare with (auto: from the BOP folder name, lm / ycbv)")
    p.add_argument("--k", type=int, default=16, help="support views per object (paper: 16)")
    p.add_argument("--views", choices=("best", "pooled"), default="best",
                   help="best: a RANSAC pose per support view, the least alignment loss wins (the paper, §3.3.5); "
                   "pooled: one RANSAC over the matches of all views (not the paper's rule; every method row)")
    p.add_argument("--select", choices=("loss", "fitness"), default="loss",
                   help="with --views best, how the views' poses are ranked: loss = each pose's own matches' alignment "
                   "loss (the paper, §3.3.5); fitness = the whole object (every support view's points) moved onto "
                   "the query's points, mean truncated distance (a cloud-to-cloud check like Open3D's "
                   "evaluate_registration; every method row)")
    p.add_argument("--ransac-iters", type=int, default=EvalSettings.ransac_iters, metavar="N",
                   help="RANSAC hypotheses per support view at most (default %(default)s; each view stops early at "
                   "99.9%% confidence); the same solver for the method and the ground-truth-match oracle")
    p.add_argument("--icp", action="store_true",
                   help="also report the method's poses refined by point-to-point ICP, as a separate '+icp' row (the "
                   "paper compares every method without refinement)")
    p.add_argument("--max-queries", type=int, default=None, metavar="N",
                   help="at most N queries per object: a seeded sample over all of the object's query images")
    p.add_argument("--baselines", default="tp_ub,gt_matches,fpfh",
                   help="comma-separated: tp_ub, gt_matches, fpfh (fpfh needs open3d: make setup-bench)")
    p.add_argument("--batch-size", type=int, default=EvalSettings.batch_size, metavar="B",
                   help="queries of one object per network and solver call (default %(default)s); the support views' "
                   "features are computed once per object")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run_eval)
