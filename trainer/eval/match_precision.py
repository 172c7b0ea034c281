"""Validation-object match precision of a checkpoint, by object category and by the matches' own probability.

    python -m trainer.eval.match_precision --data data/small --checkpoint runs/small/best.pt [--episodes 150]
        [--set model.sinkhorn_iters=50] [--set split.test_group=1]

The model's mutual-argmax matches (``match_threshold`` 0) on a seeded, evenly spaced sample of the validation
objects' episodes (the split the checkpoint was trained with; never a test object), under eval's conditions by
default: ``eval.k_support`` support views (16), none from the query's scene (``--training-views``: the episodes as
``fit`` draws them); a match is correct when its two points lie within the
episode's correspondence radius in the object frame (``trainer.model.matching``). Printed: precision per object
category (``dataset.json``'s ``category``; procedural primitives, whose shapes are symmetric and only their texture
tells their sides apart, summed as ``primitive``), then the precision of the most probable matches (top 1 %, 5 %
...) and of those above probability thresholds: whether the model knows which of its matches are right, and what a
thresholded matcher (FS6D's 0.2) would keep; beside them the same thresholds on each match's probability pooled over
the query points within the correspondence radius of its partner, and how many such points a partner has (any
would be as correct a partner: a matcher that cannot tell them apart keeps every single probability low), and the
same thresholds on each match's k-view consensus (``trainer.model.matching.view_consensus``: the mass all k support
views of the episode put within the radius of its support point, in the object frame they share -- what
``--set model.match_probability='"consensus"'`` thresholds). ``--set``
overrides the checkpoint's config as ``trainer eval``'s does (the model is rebuilt from it: e.g. more Sinkhorn
iterations at test time, or the episodes of another split).
``--query-on-object``: the query's points off the object's mask are left out (padding) -- the query as FS6D's
appendix gives it with ground-truth segmentation (Table "with ground truth segmentation", LatentFusion's setting)
instead of the relaxed box: how much of the matcher's error the background causes.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

__all__ = ["PRIMITIVES", "main", "match_precision", "pooled_within_radius"]

#: Categories of the embedded library's symmetric procedural shapes.
PRIMITIVES = frozenset({"box", "capsule", "cylinder", "superquadric", "sphere", "ball"})


def pooled_within_radius(assign: torch.Tensor, partner: torch.Tensor, query_points: torch.Tensor,
                         live: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Each match's probability pooled over the live query points within ``radius`` of its partner, and their number.

    ``assign`` (k, M, N) probabilities (dustbin dropped), ``partner`` (k, M) the query index of each support point's
    match, ``query_points`` (N, 3) in any one rigid frame (the camera's: distances are the object frame's),
    ``live`` (N,) the query points that take part. Returns (k, M) float and (k, M) int. The partner itself counts
    when it is live (distance 0)."""
    within = (torch.cdist(query_points[partner].reshape(-1, 3), query_points) <= radius) & live
    within = within.reshape(*partner.shape, -1)
    return (assign * within).sum(-1), within.sum(-1)


def match_precision(model, dataset, categories: dict[int, str], episodes: int = 150,
                    thresholds: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2),
                    fractions: tuple[float, ...] = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0),
                    query_on_object: bool = False) -> dict:
    """Counts and precisions (module docstring) of ``model`` on ``episodes`` evenly spaced episodes of ``dataset``;
    ``query_on_object``: only the query's points on the object's mask take part (the others are padding).

    Also, per match, the probability pooled over the query points within the correspondence radius of its partner
    (the partner included; no ground truth needed: the radius is the episode's, the points are the query's own) and
    how many such points there are -- any of them would be as correct a partner, so a matcher that cannot
    tell them apart spreads its mass over them and its own probability stays near one over their number.

    Returns ``{"by_category": {name: (correct, predicted)}, "top": [(fraction, min prob, precision, n)],
    "above": [(threshold, n, precision)], "pooled_above": [(threshold, n, precision)] (the pooled probability),
    "consensus_above": the same for the k views' consensus (``view_consensus``),
    "partners_within_radius": (median, mean) query points within the radius of a match's partner,
    "query_on_object": fraction of the query's valid points on the object}``; precision is None where nothing was
    predicted."""
    from trainer.data.batch import collate
    from trainer.model.matching import predict_matches, view_consensus
    from trainer.model.net import query_points_object_frame

    counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    k_views = 0
    probs, oks, on, pooled, near, cons = [], [], [], [], [], []
    n = len(dataset)
    step = max(1, n // max(1, episodes))
    with torch.no_grad():
        for i in range(0, n, step)[:episodes]:
            b = collate([dataset[i]])
            on.append(float((b.query_valid & b.query_on_obj).sum()) / max(1.0, float(b.query_valid.sum())))
            if query_on_object:
                b = dataclasses.replace(b, query_valid=b.query_valid & b.query_on_obj)
            o = model(b)
            k_views = int(o.log_assign.shape[1])
            pred = predict_matches(o.log_assign, 0.0, o.support_valid,
                                   o.query_valid[:, None].expand_as(o.support_valid))  # (1, k, M)
            has = pred >= 0
            j = pred.clamp(min=0)
            qo = query_points_object_frame(b)  # (1, N, 3)
            M = pred.shape[2]
            pq = qo[:, None].expand(1, pred.shape[1], *qo.shape[1:]).gather(2, j[..., None].expand(*j.shape, 3))
            ok = has & ((b.support_points[:, :, :M] - pq).norm(dim=-1) <= b.corr_threshold_m)
            assign = o.log_assign[..., :-1, :-1].exp()  # (1, k, M, N)
            p = assign.gather(-1, j[..., None])[..., 0]
            pool, count = pooled_within_radius(assign[0], j[0], b.query_points[0, : assign.shape[-1]],
                                               o.query_valid[0, : assign.shape[-1]],
                                               float(b.corr_threshold_m.reshape(-1)[0]))
            pooled.append(pool[has[0]].numpy())
            c = view_consensus(o.log_assign, b.support_points[:, :, :M], b.corr_threshold_m.reshape(-1),
                               o.support_valid)[1]  # (1, k, M): of each query point's best partner per view
            cons.append(c.gather(-1, j)[has].numpy())  # a mutual match's partner is its query point's best
            near.append(count[has[0]].numpy())
            cat = categories.get(int(b.obj_id[0]), "?")
            for key in ("all", "primitive" if cat in PRIMITIVES else "other", cat):
                counts[key][0] += int(ok.sum())
                counts[key][1] += int(has.sum())
            probs.append(p[has].numpy())
            oks.append(ok[has].numpy())
    p = np.concatenate(probs) if probs else np.zeros(0)
    k = np.concatenate(oks) if oks else np.zeros(0, bool)
    order = np.argsort(-p, kind="stable")
    top = []
    for f in fractions:
        sel = order[: max(1, int(round(f * len(p))))] if len(p) else order
        top.append((f, float(p[sel].min()) if len(sel) else None, float(k[sel].mean()) if len(sel) else None,
                    int(len(sel))))
    pp = np.concatenate(pooled) if pooled else np.zeros(0)
    nn = np.concatenate(near) if near else np.zeros(0)
    cc = np.concatenate(cons) if cons else np.zeros(0)
    return {"by_category": {c: tuple(v) for c, v in counts.items()}, "top": top,
            "above": _above(p, k, thresholds), "pooled_above": _above(pp, k, thresholds),
            "consensus_above": _above(cc, k, thresholds),
            "partners_within_radius": (float(np.median(nn)), float(nn.mean())) if len(nn) else (0.0, 0.0),
            "query_on_object": float(np.mean(on)) if on else 0.0, "k": k_views}


def _above(p: np.ndarray, ok: np.ndarray, thresholds: tuple[float, ...]) -> list[tuple[float, int, float | None]]:
    """(threshold, matches with ``p`` above it, their precision; None where none) per threshold."""
    return [(t, int((p > t).sum()), float(ok[p > t].mean()) if (p > t).any() else None) for t in thresholds]


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.eval.match_precision", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="the dataset folder the checkpoint was trained on")
    ap.add_argument("--checkpoint", required=True, help="a trainer checkpoint (best.pt / last.pt)")
    ap.add_argument("--episodes", type=int, default=150, help="validation episodes, evenly spaced (default 150)")
    ap.add_argument("--training-views", action="store_true",
                    help="episodes as fit draws them (data.k_support views, possibly from the query's scene) instead "
                    "of eval's conditions (the default: eval.k_support views, none from the query's scene)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override the checkpoint's config (repeatable), e.g. model.sinkhorn_iters=50")
    ap.add_argument("--query-on-object", action="store_true",
                    help="leave out the query's points off the object's mask (ground-truth segmentation, FS6D's "
                         "appendix) instead of all of its relaxed box: how much the background costs the matcher")
    args = ap.parse_args(argv)
    from trainer.eval.cli import checkpoint_and_config
    from trainer.fit_data import open_datasets

    loaded = checkpoint_and_config(Path(args.checkpoint), args.overrides)
    if loaded is None:
        from trainer.eval.cli import checkpoint_status

        return checkpoint_status(Path(args.checkpoint))
    model, cfg = loaded
    if not args.training_views:  # eval's conditions: its k, support views never from the query's scene
        from trainer.config import apply_overrides, config_from_dict

        cfg = config_from_dict(apply_overrides(cfg.to_dict(), [f"data.k_support={cfg.eval.k_support}",
                                                                "data.support_exclude_same_scene=true"]))
    _, held_out, _ = open_datasets(Path(args.data), cfg)
    from generator.shards import read_dataset_info

    info = read_dataset_info(args.data)  # any version (3 keeps the objects in objects.json)
    cats = {int(o["obj_id"]): str(o.get("category", "?")) for o in info.get("objects", [])}
    r = match_precision(model, held_out, cats, args.episodes, query_on_object=args.query_on_object)
    print(f"validation objects' mutual-argmax match precision, {min(args.episodes, len(held_out))} episodes, "
          f"{cfg.data.k_support} support views"
          f"{' (training episodes)' if args.training_views else ' from other scenes (eval conditions)'}; query points: "
          + ("those on the object's mask only (ground-truth segmentation)" if args.query_on_object else
             f"the relaxed box's, {100 * r['query_on_object']:.0f} % of them on the object"))
    print("| objects | precision | matches |\n|---|---:|---:|")
    for c, (ok, n) in sorted(r["by_category"].items(), key=lambda kv: -kv[1][1]):
        print(f"| {c} | {_fmt(ok / n if n else None)} | {n} |")
    print("\n| most probable matches | probability >= | precision |\n|---|---:|---:|")
    for f, pmin, prec, n in r["top"]:
        print(f"| top {100 * f:g} % ({n}) | {_fmt(pmin)} | {_fmt(prec)} |")
    print("\n| probability > | matches | precision | pooled within the radius | matches | precision "
          "| k-view consensus | matches | precision |")
    print("|---|---:|---:|---|---:|---:|---|---:|---:|")
    for (t, n, prec), (_, n_pool, prec_pool), (_, n_c, prec_c) in zip(r["above"], r["pooled_above"],
                                                                       r["consensus_above"], strict=True):
        print(f"| {t:g} | {n} | {_fmt(prec)} | > {t:g} | {n_pool} | {_fmt(prec_pool)} | > {t:g} | {n_c} "
              f"| {_fmt(prec_c)} |")
    med, mean = r["partners_within_radius"]
    print(f"\na match's partner has {med:g} query points (median; mean {mean:.1f}) within the correspondence radius, "
          "any of which would be as correct a partner: the pooled columns sum the match's probability over them; "
          f"the consensus columns: the mass all {r['k']} support views of an episode put within the radius of the "
          "match's support point (the object frame they share)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
