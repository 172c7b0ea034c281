"""One table of an evaluation's means, optionally over a subset of its objects.

    python -m trainer.eval.summary evals/small [--objects 3,6,9] [--fresh-of data/small 0]

Reads ``EVAL/results.json`` (``trainer eval``) and prints, per method, the mean over objects of ADD-S AUC, ADD AUC,
ADD(S) AUC (ADD-S for the symmetric objects; VOCap, as the paper reports them; then the exact areas), ADD-0.1d, the
median rotation error and the share of rotations off by more than 90 degrees. ``--objects`` restricts the means to
those object ids (the per-object rows are ``trainer.eval.metrics.per_object_table``'s, so a subset's mean is the
mean of its rows). ``--fresh-of DS SEED`` keeps only the objects of dataset ``DS`` whose source mesh is not in the
embedded library's draw of the same size with seed ``SEED`` (the draw on which earlier settings were tuned): see
docs/results.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

COLUMNS = (("adds_auc", "ADD-S AUC"), ("add_auc", "ADD AUC"), ("add_s_auc", "ADD(S) AUC"),
           ("adds_auc_exact", "ADD-S AUC (exact area)"),
           ("add_auc_exact", "ADD AUC (exact area)"), ("add_01d", "ADD-0.1d"),
           ("rot_median_deg", "median rotation error (°)"), ("rot_over_90", "rotations off by > 90° (%)"))


def summary_table(results: dict[str, Any], objects: set[int] | None = None,
                  labels: dict[str, str] | None = None) -> str:
    """Markdown: a row per method, the means over ``objects`` (all when None) of ``COLUMNS``."""
    head = "| method | objects | queries | " + " | ".join(c for _, c in COLUMNS) + " |"
    lines = [head, "|---|---:|---:|" + "---:|" * len(COLUMNS)]
    for m, rows in results["tables"].items():
        rs = [r for r in rows if r["obj_id"] != "mean" and (objects is None or int(r["obj_id"]) in objects)]
        if not rs:
            continue
        cells = []
        for k, _ in COLUMNS:
            v = [float(r[k]) for r in rs if r.get(k) is not None]
            cells.append(f"{sum(v) / len(v):.1f}" if v else "-")
        name = (labels or {}).get(m, m)
        lines.append(f"| {name} | {len(rs)} | {sum(int(r['n']) for r in rs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fresh_objects(dataset: Path, seed: int) -> set[int]:
    """The object ids of ``dataset`` whose source mesh the embedded library's draw with ``seed`` (of the same
    number of objects, ``generator.assets.meshes.balanced_subset``) does not hold."""
    from generator.assets.meshes import balanced_subset, open_source
    from generator.shards import read_dataset_info

    info = read_dataset_info(dataset)  # any version (3 keeps the objects in objects.json)
    objs = info["objects"]
    src = open_source("default", Path(info["config"]["assets"]["cache"]), seed=seed)
    old = {r.object_id for r in balanced_subset(src.records(), len(objs), seed)}
    return {int(o["obj_id"]) for o in objs if o["name"] not in old}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.eval.summary", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("eval_dir", type=Path, help="an output folder of `trainer eval` (its results.json)")
    ap.add_argument("--objects", default=None, help="comma-separated object ids: the means over these only")
    ap.add_argument("--fresh-of", nargs=2, metavar=("DATASET", "SEED"), default=None,
                    help="only the objects whose source mesh is not in the embedded library's draw with SEED")
    args = ap.parse_args(argv)
    try:
        res = json.loads((args.eval_dir / "results.json").read_text())
    except (OSError, ValueError) as e:
        print(f"error: {args.eval_dir}/results.json: {e}", file=sys.stderr)
        return 1
    objects = None
    if args.objects:
        try:
            objects = {int(v) for v in args.objects.split(",") if v}
        except ValueError:
            print(f"error: --objects {args.objects!r}: expected comma-separated integers", file=sys.stderr)
            return 2
    if args.fresh_of:
        fresh = fresh_objects(Path(args.fresh_of[0]), int(args.fresh_of[1]))
        objects = fresh if objects is None else objects & fresh
        print(f"objects not in the seed-{args.fresh_of[1]} draw: {sorted(set(res['objects']) & fresh)}")
    print(summary_table(res, objects))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
