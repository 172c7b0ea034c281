"""``python -m trainer eval``: the FS6D evaluation protocol, baselines in the same table, BOP results CSV.

Protocol (FS6D, He et al., CVPR 2022, §4 and the appendix; constants in ``trainer.eval.paper``): for every evaluated
object, k = 16 support views are chosen once by farthest rotation sampling (``trainer.data.support``); every query is
posed from them. Where supports and queries come from:

* **BOP dataset folders** (LineMOD ``lm``, YCB-V ``ycbv``, ...): two splits. The appendix: "We select support views
  from the training set" -- ``--support-split`` (LineMOD default ``train``, else ``train_real``; YCB-V
  ``train_real``) -- and the queries are the test images, ``--query-split`` (default ``test``). On the test split
  of a folder with ``test_targets_bop19.json`` the queries are the BOP19 targets (``--targets all``: every annotated
  instance). A split that is missing is an error, never replaced by another one; the splits used are printed,
  written in the table's header and in ``summary.json``. A dataset with a single split (our own export) uses the
  rule below.
* **Our shards** (and a BOP folder evaluated on one split): supports and queries from disjoint scenes -- half of
  the object's scenes (seeded) hold the support candidates, every frame of the other scenes that shows the object
  enough is a query.

Per query: the matcher (the trained FS6D-DPM, or the ground-truth oracle) gives dense support<->query matches for
each of the k support views; batched RANSAC-Umeyama (``trainer.geometry.pose``) fits one pose per view and the view
with the
lowest alignment loss wins (§3.3.5). No iterative refinement in any compared row (§4.3: "all baselines and the
proposed one are not equipped with iterative refinement, e.g., ICP"); ``--icp`` adds a separate row
``<method>+icp`` (the same poses refined by point-to-point ICP), as the appendix's ``tab:lm_gt_seg`` reports
"Ours+ICP" apart. Errors are ADD / ADD-S on the model's vertices (``trainer.eval.metrics``): per object and mean, ADD-S
AUC, plain ADD AUC, ADD(S) AUC, ADD-0.1d and ADD(S)-0.1d. Symmetric objects (ADD-S in the ADD(S) columns):
LineMOD's eggbox and glue, YCB-V's PoseCNN set (``trainer.eval.paper``), else the dataset's ``models_info`` symmetries
(``--symmetric-from``). The Markdown table mirrors Table 2 (YCB-V) and Tables 3 / ``tab:lm_details`` (LineMOD, per
group) with a "paper" column of FS6D-DPM's own numbers.

Baselines in the same table (none refines):
  * ``tp_ub`` -- the paper's template upper bound: the support view whose rotation is closest to the ground truth,
    translation by the centre shift (``trainer.eval.baselines.tp_ub``).
  * ``fpfh`` -- point-cloud registration: Open3D FPFH + RANSAC, no ICP, from the merged support points to the
    query's object points (needs the optional ``open3d``; skipped with a note otherwise).
  * ``gt_matches`` -- the pose solver on ground-truth correspondences: an upper bound of what matching can give.

Query points given to the solver and the FPFH baseline are the crop's points inside the ground-truth mask for the
baselines (they have no segmentation of their own) and all crop points for the matcher (it has to find the
object itself, as in the paper, which crops with the ground-truth box).

BOP results CSV (``predictions_bop.csv``): one row per (image, object instance) with the source's own ``scene_id``
and ``im_id`` (BOP folders: theirs; our shards: shard index and frame index, docs/FORMAT.md) and ``time`` = the
whole time spent on that image, the sum over its instances (BOP's definition), counted from the decoded image to
the pose (crop, network, pose solver; not the image decoding nor the per-object support-view preparation).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from generator.core.conventions import invert_T, make_rng
from trainer.data.batch import Episode, collate, episode_to_tensors
from trainer.data.episodes import EpisodeBuilder, EpisodeNp
from trainer.data.support import select_support_views
from trainer.eval.baselines import tp_ub
from trainer.eval.metrics import METRIC_KEYS, METRIC_LABELS, add, adds, format_table, per_object_table
from trainer.geometry.correspondence import mutual_nearest_matches_views
from trainer.geometry.pose import correspondences_from_matches, icp_point_to_point, ransac_umeyama, select_best_view

__all__ = ["EvalError", "EvalSettings", "EvalSources", "GroundTruthMatcher", "evaluate", "resolve_sources",
           "write_bop_csv"]  # fmt: skip

Matcher = Callable[[Episode], torch.Tensor]  # collated episode (B = 1) -> match_s2q (B, k, N) int64, -1 = none


class EvalError(ValueError):
    """Bad evaluation input (a split, targets or symmetry choice that does not fit the dataset); the message says
    what exists and what to pass."""


@dataclass
class EvalSettings:
    k_support: int = 16
    ransac_iters: int = 1000
    ransac_threshold: float = 0.04  # inlier distance as a fraction of the object diameter
    icp: bool = False  # also report "<method>+icp" (the same poses refined by ICP) as a separate row
    icp_max_dist: float = 0.02  # fraction of the diameter
    baselines: tuple[str, ...] = ("tp_ub", "gt_matches", "fpfh")
    max_queries_per_object: int | None = None  # a seeded sample of this many of the object's queries
    max_model_points: int = 2000
    seed: int = 0
    support_split: str | None = None  # BOP folders: None = the protocol's default (trainer.eval.paper.DEFAULT_SPLITS)
    query_split: str | None = None
    targets: str = "auto"  # "auto" (BOP19 targets where the query split has them), "bop19", "all"
    symmetric_from: str = "auto"  # "auto" (the paper's set for LineMOD / YCB-V, else models_info), "paper",
    # "models_info", "none"
    protocol: str = "auto"  # "auto" (from the BOP folder's name: lm, ycbv), "linemod", "ycbv", "none"


class GroundTruthMatcher:
    """The oracle: the episode's ground-truth matches (an upper bound; also what tests use without a model)."""

    name = "gt_matches"

    def __call__(self, batch: Episode) -> torch.Tensor:
        return batch.match_s2q


# ---------------------------------------------------------------------------------------------------- sources
@dataclass
class EvalSources:
    """Where supports and queries come from (``resolve_sources``); printed, in the table header and summary.json.

    kind: ``"shards"`` or ``"bop"``. rule: ``"two-splits"`` (supports from ``support_split``, queries from
    ``query_split``) or ``"disjoint-scenes"`` (one split or our shards). targets: ``"bop19"`` (the instances of
    ``targets_file``), ``"all"`` (every annotated instance with at least ``data.min_px_visib`` visible pixels) or
    ``"visible"`` (disjoint-scenes rule: instances with ``visib_fract >= data.query_visib_min``).
    """

    kind: str
    root: str
    protocol: str | None
    support_split: str | None
    query_split: str | None
    rule: str
    targets: str
    targets_file: str | None = None
    why: dict[str, str] = field(default_factory=dict)

    def describe(self) -> str:
        if self.kind == "shards":
            return ("supports and queries from our shards, disjoint scenes (half of each object's scenes, seeded, "
                    "hold the support candidates; the other scenes' frames are the queries)")  # fmt: skip
        q = {"bop19": f"the BOP19 targets ({self.targets_file})", "all": "every annotated instance",
             "visible": "the instances visible enough"}[self.targets]  # fmt: skip
        if self.rule == "disjoint-scenes":
            return (f"supports and queries from split {self.query_split!r} ({self.why.get('query', 'given')}), "
                    f"disjoint scenes; queries: {q}")  # fmt: skip
        return (f"supports from split {self.support_split!r} ({self.why.get('support', 'given')}), queries from split "
                f"{self.query_split!r} ({self.why.get('query', 'given')}): {q}")  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _protocol(root: Path, want: str, bop: bool) -> str | None:
    from trainer.eval.paper import PROTOCOLS, protocol_of

    if want == "none":
        return None
    if want == "auto":
        return protocol_of(root.name) if bop else None
    if want not in PROTOCOLS:
        raise EvalError(f"--protocol {want!r}: choose one of auto, none, {', '.join(PROTOCOLS)}")
    return want


def resolve_sources(root: str | Path, cfg: EvalSettings) -> EvalSources:
    """Which splits and targets an evaluation of ``root`` uses under ``cfg`` (raises ``EvalError`` /
    ``BopFormatError`` with what exists when a requested or default split is missing: never another split)."""
    from trainer.data.bop import TARGETS_BOP19, bop_splits, default_split, is_bop_folder

    root = Path(root)
    if cfg.targets not in ("auto", "bop19", "all"):
        raise EvalError(f"--targets {cfg.targets!r}: choose auto, bop19 or all")
    if not is_bop_folder(root):
        if cfg.support_split or cfg.query_split:
            raise EvalError(f"{root} is our shard dataset, which has no splits: --support-split / --query-split are "
                            "for BOP folders (shards use disjoint scenes)")  # fmt: skip
        if cfg.targets == "bop19":
            raise EvalError(f"--targets bop19: {root} is our shard dataset (no {TARGETS_BOP19})")
        return EvalSources("shards", str(root), _protocol(root, cfg.protocol, False), None, None, "disjoint-scenes",
                           "visible")  # fmt: skip
    protocol = _protocol(root, cfg.protocol, True)
    splits = bop_splits(root)
    why: dict[str, str] = {}
    chosen = {}
    for role, given in (("support", cfg.support_split), ("query", cfg.query_split)):
        if given is not None:
            if given not in splits:
                raise EvalError(f"--{role}-split {given}: {root} has no such split (splits: {splits})")
            chosen[role], why[role] = given, f"--{role}-split"
        else:
            chosen[role], why[role] = default_split(root, role, protocol)
    rule = "disjoint-scenes" if chosen["support"] == chosen["query"] else "two-splits"
    tfile = root / TARGETS_BOP19
    if cfg.targets == "bop19":
        if not tfile.is_file():
            raise EvalError(f"--targets bop19: {tfile} does not exist (--targets all evaluates every instance)")
        if chosen["query"] != "test":
            raise EvalError(f"--targets bop19: {TARGETS_BOP19} lists images of the test split, but the queries come "
                            f"from split {chosen['query']!r} (--query-split test, or --targets all)")  # fmt: skip
        targets = "bop19"
    elif cfg.targets == "all":
        targets = "all"
    else:  # BOP19 targets list test images: use them for the test split
        targets = "bop19" if tfile.is_file() and chosen["query"] == "test" else "all"
    if rule == "disjoint-scenes" and targets == "all":
        targets = "visible"
    return EvalSources("bop", str(root), protocol, chosen["support"], chosen["query"], rule, targets,
                       str(tfile) if targets == "bop19" else None, why)  # fmt: skip


def _image_ids(b: EpisodeBuilder) -> np.ndarray:
    """(I,) the BOP im_id (shards: the frame index) of every row of the builder's instance index."""
    from trainer.data.bop import BopDataset

    ix = b.index
    ds = b.dataset
    if not isinstance(ds, BopDataset):
        return ix.frame.copy()
    out = np.zeros(len(ix), dtype=np.int64)
    for s in np.unique(ix.shard):
        m = ix.shard == s
        out[m] = ds.shard(int(s)).im_ids[ix.frame[m]]
    return out


def _query_candidates(qb: EpisodeBuilder, src: EvalSources, obj_ids: list[int], min_px: int,
                      notes: list[str]) -> dict[int, np.ndarray]:  # fmt: skip
    """Query rows of ``qb``'s index per object: the BOP19 targets, every annotated instance, or (disjoint-scenes
    rule without targets) the builder's visible-enough query rows."""
    ix = qb.index
    want = set(int(o) for o in obj_ids)
    if src.targets == "visible":
        return {o: qb.query_rows[ix.obj_id[qb.query_rows] == o] for o in want}
    big = ix.px_count_visib >= min_px
    if src.targets == "all":
        out = {o: np.flatnonzero((ix.obj_id == o) & big) for o in want}
        for o in sorted(want):
            n_small = int(np.count_nonzero((ix.obj_id == o) & ~big))
            if n_small:
                notes.append(f"object {o}: {n_small} instance(s) with fewer than data.min_px_visib={min_px} visible "
                             "pixels not evaluated")  # fmt: skip
        return out
    from trainer.data.bop import read_bop19_targets

    im = _image_ids(qb)
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for r in range(len(ix)):
        by_key.setdefault((int(ix.shard[r]), int(im[r]), int(ix.obj_id[r])), []).append(r)
    rows: dict[int, list[int]] = {o: [] for o in want}
    missing, small = dict.fromkeys(want, 0), dict.fromkeys(want, 0)
    for t in read_bop19_targets(src.root):
        o = t["obj_id"]
        if o not in want:
            continue
        cand = by_key.get((t["scene_id"], t["im_id"], o), [])
        if not cand:
            missing[o] += 1
            continue
        cand = sorted(cand, key=lambda r: -float(ix.visib_fract[r]))[: max(1, t["inst_count"])]
        for r in cand:
            if big[r]:
                rows[o].append(r)
            else:
                small[o] += 1
    for o in sorted(want):
        if missing[o]:
            notes.append(f"object {o}: {missing[o]} BOP19 target(s) not annotated in split {src.query_split!r}")
        if small[o]:
            notes.append(f"object {o}: {small[o]} BOP19 target instance(s) with fewer than data.min_px_visib={min_px} "
                         "visible pixels not evaluated")  # fmt: skip
    return {o: np.asarray(sorted(r), dtype=np.int64) for o, r in rows.items()}


def _symmetric_ids(ds: Any, obj_ids: list[int], how: str, protocol: str | None) -> tuple[set[int], str]:
    """The objects whose ADD(S) metrics use ADD-S, and where that set comes from."""
    from trainer.eval.paper import paper_symmetric

    if how == "auto":
        how = "paper" if protocol is not None else "models_info"
    if how == "paper":
        if protocol is None:
            raise EvalError("--symmetric-from paper: only for the paper's datasets (LineMOD, YCB-V; --protocol)")
        why = f"the FS6D protocol's set for {protocol} (trainer.eval.paper)"
        return set(paper_symmetric(protocol)) & set(obj_ids), why
    if how == "models_info":
        src = "models_info.json symmetries" if hasattr(ds, "split") else "dataset.json symmetry"
        return {o for o in obj_ids if ds.objects.get(o, {}).get("symmetry") not in (None, "", "none")}, src
    if how == "none":
        return set(), "none (--symmetric-from none)"
    raise EvalError(f"--symmetric-from {how!r}: choose auto, paper, models_info or none")


# ------------------------------------------------------------------------------------------------------ solver
def _model_points(ds: Any, obj_id: int, n: int, rng: np.random.Generator) -> np.ndarray:
    if hasattr(ds, "load_object_mesh"):
        V = ds.load_object_mesh(obj_id)[0]
    else:
        from generator.core.meshio import load_obj

        V = load_obj(ds.object_mesh_path(obj_id))[0]
    if len(V) > n:
        V = V[np.sort(rng.choice(len(V), n, replace=False))]
    return np.asarray(V, dtype=np.float64)


def _ransac(batch: Episode, s2q: torch.Tensor, diameter: float, cfg: EvalSettings,
            gen: torch.Generator) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """Matches (k, N) -> pose (4, 4) via batched RANSAC over the k views, the best view wins (no refinement)."""
    sp = batch.support_points[0].double()  # (k, N, 3) object frame
    qp = batch.query_points[0].double()  # (N, 3) camera frame
    src, dst, mask = correspondences_from_matches(sp, qp, s2q[0], batch.support_valid[0])
    res = ransac_umeyama(src, dst, mask, iters=cfg.ransac_iters, threshold=cfg.ransac_threshold * diameter,
                         generator=gen)  # fmt: skip
    best, pose = select_best_view(res)
    T = np.eye(4)
    T[:3, :3] = pose.R.cpu().numpy()
    T[:3, 3] = pose.t.cpu().numpy()
    info = {"view": int(best), "inliers": int(pose.num_inliers), "score": float(pose.inlier_ratio),
            "valid": bool(pose.valid)}  # fmt: skip
    return T, info


def _icp_refine(batch: Episode, T: np.ndarray, diameter: float, cfg: EvalSettings,
                query_mask: torch.Tensor | None = None) -> np.ndarray:  # fmt: skip
    """Point-to-point ICP from the support points to the query points, starting at ``T``."""
    sp = batch.support_points[0].double()
    qp = batch.query_points[0].double()
    qm = batch.query_valid[0] if query_mask is None else query_mask
    icp = icp_point_to_point(sp.reshape(-1, 3), qp, torch.as_tensor(T[:3, :3], dtype=sp.dtype),
                             torch.as_tensor(T[:3, 3], dtype=sp.dtype), max_dist=cfg.icp_max_dist * diameter,
                             src_mask=batch.support_valid[0].reshape(-1), dst_mask=qm)  # fmt: skip
    out = np.eye(4)
    out[:3, :3] = icp.R.cpu().numpy()
    out[:3, 3] = icp.t.cpu().numpy()
    return out


def _solve(batch: Episode, s2q: torch.Tensor, diameter: float, cfg: EvalSettings, gen: torch.Generator,
           query_mask: torch.Tensor | None = None) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """RANSAC pose, refined by ICP when ``cfg.icp`` (``predict``; ``evaluate`` keeps the two apart)."""
    T, info = _ransac(batch, s2q, diameter, cfg, gen)
    if cfg.icp:
        T = _icp_refine(batch, T, diameter, cfg, query_mask)
    return T, info


def _errors(T: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> dict[str, float]:
    return {"add": add(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts),
            "adds": adds(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts)}  # fmt: skip


def _sample_queries(q: np.ndarray, n: int | None, seed: int, oid: int) -> np.ndarray:
    """At most ``n`` of an object's query rows: a seeded sample over all of them (sorted), not the first ``n``."""
    if n is None or len(q) <= n:
        return q
    return np.sort(make_rng(seed, "eval-queries", int(oid)).choice(q, size=int(n), replace=False))


# ---------------------------------------------------------------------------------------------------- evaluate
def evaluate(
    root: str | Path,
    data_cfg: Any,
    obj_ids: list[int],
    out_dir: str | Path,
    *,
    matcher: Matcher | None = None,
    method_name: str = "fs6d_dpm",
    settings: EvalSettings | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the protocol for ``obj_ids`` of the dataset at ``root``; write tables, curves, timings and the BOP CSV.

    Returns a dict with ``tables`` (method -> per-object rows), ``timing``, ``predictions`` (list of dicts, the
    BOP CSV's rows), ``records`` (method -> per-query errors), ``skipped``, ``sources`` (``EvalSources``),
    ``support_views`` (obj_id -> the support views' split, scene_id, im_id) and ``symmetric``.
    """
    import dataclasses

    from tqdm import tqdm

    from trainer.data.bop import image_ids

    cfg = settings or EvalSettings()
    if cfg.max_queries_per_object is not None and cfg.max_queries_per_object < 1:
        raise EvalError(f"--max-queries must be >= 1, got {cfg.max_queries_per_object}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = resolve_sources(root, cfg)
    print(f"eval: {src.describe()}", flush=True)
    data_cfg = dataclasses.replace(data_cfg, k_support=cfg.k_support)
    sb = EpisodeBuilder(root, data_cfg, obj_ids, augment=False, num_textures=0, cache_frames=cfg.k_support + 4,
                        split=src.support_split)  # fmt: skip
    qb = sb if src.rule == "disjoint-scenes" else EpisodeBuilder(root, data_cfg, obj_ids, augment=False,
                                                                 num_textures=0, cache_frames=4,
                                                                 split=src.query_split)  # fmt: skip
    ds = qb.dataset
    sym_ids, sym_source = _symmetric_ids(ds, obj_ids, cfg.symmetric_from, src.protocol)
    matcher = matcher or GroundTruthMatcher()
    icp_name = f"{method_name}+icp"
    methods = [method_name] + ([icp_name] if cfg.icp else []) + [b for b in cfg.baselines if b != method_name]
    if "fpfh" in methods:
        try:
            import open3d  # noqa: F401
        except ImportError:
            methods.remove("fpfh")
            print("note: the FPFH baseline needs open3d (`make setup-bench`); skipped", flush=True)
    records: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    predictions: list[dict[str, Any]] = []
    icp_predictions: list[dict[str, Any]] = []
    timing: dict[str, list[float]] = {"preprocess_s": [], "network_s": [], "pose_s": [], "total_s": []}
    if cfg.icp:
        timing["icp_s"] = []
    skipped: list[str] = []
    gen = torch.Generator().manual_seed(cfg.seed)
    six, qix = sb.index, qb.index
    query_cands = _query_candidates(qb, src, obj_ids, data_cfg.min_px_visib, skipped)
    plan = []
    for oid in obj_ids:
        oid = int(oid)
        rng = make_rng(cfg.seed, "eval", oid)
        cands = sb.support_rows.get(oid, np.zeros(0, dtype=np.int64))
        if len(cands) == 0:
            where = f"split {src.support_split!r}" if src.support_split else "the dataset"
            skipped.append(f"object {oid}: no view in {where} visible enough to be a support view "
                           f"(data.support_visib_min={data_cfg.support_visib_min})")  # fmt: skip
            continue
        q = query_cands.get(oid, np.zeros(0, dtype=np.int64))
        if src.rule == "disjoint-scenes":
            # Support and query frames come from disjoint scenes: half of the object's scenes (chosen with the seed,
            # at least one) hold the support candidates, the rest the queries, so small datasets keep queries too.
            scenes = np.unique(np.concatenate([six.scene[cands], qix.scene[q]]))
            if len(scenes) >= 2:
                sup_half = rng.permutation(scenes)[: max(1, len(scenes) // 2)]
                in_half = np.isin(six.scene[cands], sup_half)
                if in_half.any():
                    cands = cands[in_half]
            sup = cands[select_support_views(None, cfg.k_support, rng, quats=sb.quats[cands])]
            q = q[~np.isin(qix.scene[q], list(set(six.scene[sup].tolist())))]
            if len(q) == 0:
                skipped.append(f"object {oid}: no query frame outside the support views' scenes (one split: pass "
                               "--support-split and --query-split to take them from two)")  # fmt: skip
                continue
        else:
            sup = cands[select_support_views(None, cfg.k_support, rng, quats=sb.quats[cands])]
            if len(q) == 0:
                skipped.append(f"object {oid}: no query instance in split {src.query_split!r} ({src.targets})")
                continue
        plan.append((oid, sup, _sample_queries(q, cfg.max_queries_per_object, cfg.seed, oid)))
    total = sum(len(q) for _, _, q in plan)
    support_views: dict[int, list[dict[str, Any]]] = {}
    bar = tqdm(total=total, unit="query", desc=f"eval {len(plan)} object(s)", disable=not progress)
    for oid, sup, queries in plan:
        rng = make_rng(cfg.seed, "eval-views", oid)
        supports = [sb.support_view(int(r), rng) for r in sup]
        support_views[oid] = [dict(zip(("scene_id", "im_id"), image_ids(sb.dataset, int(six.shard[r]),
                                                                         int(six.frame[r])), strict=True),
                                   split=src.support_split or "shards") for r in sup]  # fmt: skip
        pts = _model_points(ds, oid, cfg.max_model_points, rng)
        info = ds.objects.get(oid, {})
        diameter = float(info.get("diameter_m") or sb.diameter(oid, pts))
        symmetric = oid in sym_ids
        sup_R = np.stack([s.T_cam_obj[:3, :3] for s in supports])
        sup_centroids = np.stack([s.points_obj[s.valid].mean(0) for s in supports])
        merged_support = np.concatenate([s.points_obj[s.valid] for s in supports])
        sup_obj = np.stack([s.points_obj for s in supports])
        sup_valid = np.stack([s.valid for s in supports])
        sup_ref = np.stack([sb.ref(int(r)) for r in sup])
        for q_row in queries:
            q_row = int(q_row)
            shard, frame = int(qix.shard[q_row]), int(qix.frame[q_row])
            scene_id, im_id = image_ids(ds, shard, frame)
            qb.read_images(shard, frame)  # decoded before the clock starts (BOP's time excludes image loading)
            t0 = time.perf_counter()
            query = qb.query_view(q_row, rng)
            t_pre = time.perf_counter() - t0
            T_gt = query.T_cam_obj
            T_obj_cam = invert_T(T_gt)
            q_obj = query.points @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
            thr = data_cfg.corr_threshold * diameter
            on = query.valid & query.on_obj
            # Ground-truth correspondences (for the episode and the gt_matches baseline): not part of the timing.
            s2q, q2s = mutual_nearest_matches_views(sup_obj, q_obj, thr, valid_supports=sup_valid, valid_query=on)
            ep = EpisodeNp(obj_id=oid, query=query, supports=supports, match_s2q=s2q, match_q2s=q2s,
                           query_ref=qb.ref(q_row), support_ref=sup_ref, diameter_m=diameter,
                           corr_threshold_m=thr)  # fmt: skip
            t1 = time.perf_counter()
            batch = collate([episode_to_tensors(ep)])
            with torch.no_grad():
                m = matcher(batch)
            t2 = time.perf_counter()
            T, sinfo = _ransac(batch, m, diameter, cfg, gen)
            t3 = time.perf_counter()
            t_inst = t_pre + (t3 - t1)
            timing["preprocess_s"].append(t_pre)
            timing["network_s"].append(t2 - t1)
            timing["pose_s"].append(t3 - t2)
            timing["total_s"].append(t_inst)
            base = {"obj_id": oid, "scene_id": scene_id, "im_id": im_id, "shard": shard, "frame": frame,
                    "diameter": diameter, "symmetric": symmetric}  # fmt: skip
            records[method_name].append({**base, **_errors(T, T_gt, pts)})
            pred = {"scene_id": scene_id, "im_id": im_id, "obj_id": oid, "score": sinfo["score"], "R": T[:3, :3],
                    "t": T[:3, 3], "time_instance": t_inst, "method": method_name}  # fmt: skip
            predictions.append(pred)
            if cfg.icp:
                t4 = time.perf_counter()
                Ti = _icp_refine(batch, T, diameter, cfg)
                t_icp = time.perf_counter() - t4
                timing["icp_s"].append(t_icp)
                records[icp_name].append({**base, **_errors(Ti, T_gt, pts)})
                icp_predictions.append({**pred, "R": Ti[:3, :3], "t": Ti[:3, 3], "time_instance": t_inst + t_icp,
                                        "method": icp_name})  # fmt: skip

            if "gt_matches" in methods and method_name != "gt_matches":
                Tg, _ = _ransac(batch, batch.match_s2q, diameter, cfg, gen)
                records["gt_matches"].append({**base, **_errors(Tg, T_gt, pts)})
            if "tp_ub" in methods:
                tm = tp_ub(sup_R, sup_centroids, T_gt[:3, :3], query.points, on)
                Tt = np.eye(4)
                Tt[:3, :3], Tt[:3, 3] = tm.R, tm.t
                records["tp_ub"].append({**base, **_errors(Tt, T_gt, pts)})
            if "fpfh" in methods:
                from trainer.eval.baselines import fpfh_ransac_registration

                # No ICP: FS6D §4.3 compares every method without iterative refinement.
                r = fpfh_ransac_registration(merged_support, query.points[on], voxel_size=max(0.002, diameter / 40),
                                             icp=False, seed=cfg.seed)  # fmt: skip
                Tf = np.eye(4)
                Tf[:3, :3], Tf[:3, 3] = r.R, r.t
                records["fpfh"].append({**base, **_errors(Tf, T_gt, pts)})
            bar.update(1)
    bar.close()
    for preds in (predictions, icp_predictions):
        _per_image_time(preds)

    tables = {m: per_object_table(records[m]) for m in methods if records[m]}
    summary = {
        "dataset": str(root),
        "protocol": src.protocol,
        "splits": src.to_dict(),
        "objects": [int(o) for o, _, _ in plan],
        "queries": total,
        "settings": dataclasses.asdict(cfg),
        "symmetric": {"obj_ids": sorted(sym_ids), "source": sym_source},
        "skipped": skipped,
        "timing_ms": {k: {"mean": 1000 * float(np.mean(v)), "median": 1000 * float(np.median(v))}
                      for k, v in timing.items() if v},  # fmt: skip
        "support_views": {str(k): v for k, v in support_views.items()},
        "method": method_name,
        "tables": tables,
    }
    _write_outputs(out, summary, records, predictions, icp_predictions, ds)
    return {"tables": tables, "timing": summary["timing_ms"], "predictions": predictions, "records": records,
            "skipped": skipped, "sources": src, "support_views": support_views, "symmetric": sorted(sym_ids),
            "icp_predictions": icp_predictions}  # fmt: skip


def _per_image_time(predictions: list[dict[str, Any]]) -> None:
    """BOP's ``time``: the whole time spent on an image, i.e. the sum over its instances; set on every row."""
    tot: dict[tuple[int, int], float] = {}
    for p in predictions:
        key = (int(p["scene_id"]), int(p["im_id"]))
        tot[key] = tot.get(key, 0.0) + float(p["time_instance"])
    for p in predictions:
        p["time"] = tot[(int(p["scene_id"]), int(p["im_id"]))]


def write_bop_csv(path: Path, predictions: list[dict[str, Any]]) -> None:
    """BOP results format: ``scene_id,im_id,obj_id,score,R,t,time`` with R row-major (9 numbers) and t in mm,
    space-separated (bop_toolkit ``inout.save_bop_results``); one row per (image, object instance). ``scene_id`` and
    ``im_id`` are the source's own (a BOP folder's; for our shards the shard index and the frame index, the mapping
    of ``generator.formats.bop_export``'s export, docs/FORMAT.md); ``time`` is the image's whole time in seconds (every
    row of an
    image carries the same value, as BOP requires)."""
    with open(path, "w", newline="") as f:
        f.write("scene_id,im_id,obj_id,score,R,t,time\n")
        for p in predictions:
            R = " ".join(f"{v:.8f}" for v in np.asarray(p["R"]).reshape(-1))
            t = " ".join(f"{1000.0 * v:.4f}" for v in np.asarray(p["t"]).reshape(-1))
            f.write(f"{p['scene_id']},{p['im_id']},{p['obj_id']},{p['score']:.6f},{R},{t},{p['time']:.6f}\n")


# ------------------------------------------------------------------------------------------------------ outputs
def _label(oid: Any, names: dict[int, str], symmetric: bool) -> str:
    s = f"{oid} {names.get(oid, '')}".strip()
    return f"**{s}**" if symmetric else s  # symmetric objects in bold, as the paper's tables


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def _method_table_md(tables: dict[str, list[dict[str, Any]]], names: dict[int, str]) -> str:
    """Datasets without a paper layout: a row per object, the five metric columns per method."""
    methods = list(tables)
    head = ["object"] + [f"{m} {METRIC_LABELS[k]}" for m in methods for k in METRIC_KEYS]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    by_obj: dict[Any, dict[str, dict[str, Any]]] = {}
    for m, rows in tables.items():
        for r in rows:
            by_obj.setdefault(r["obj_id"], {})[m] = r
    keys = [k for k in by_obj if k != "mean"] + (["mean"] if "mean" in by_obj else [])
    for k in keys:
        sym = any(r.get("symmetric") for r in by_obj[k].values())
        cells = ["**mean**" if k == "mean" else _label(k, names, sym)]
        for m in methods:
            r = by_obj[k].get(m)
            cells += [f"{r[c]:.1f}" for c in METRIC_KEYS] if r else ["-"] * len(METRIC_KEYS)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _paper_table_md(protocol: str, tables: dict[str, list[dict[str, Any]]], names: dict[int, str],
                    method: str) -> tuple[str, dict[str, Any]]:  # fmt: skip
    """The layout of FS6D's Table 2 (YCB-V: ADD-S and ADD AUC per object) or Table 3 / ``tab:lm_details``
    (LineMOD: ADD(S)-0.1d per object and per group), a "paper" column of FS6D-DPM's own numbers beside ours.
    Returns the Markdown and the paper numbers shown (for summary.json)."""
    from trainer.data.splits import GROUP_PRESETS
    from trainer.eval import paper

    if protocol == "linemod":
        cols = ["add_s_01d"]
        per_obj = {"add_s_01d": paper.LINEMOD_ADD01D}
        groups = GROUP_PRESETS["linemod"]
    else:
        cols = ["adds_auc", "add_auc"]
        per_obj = {"adds_auc": paper.YCBV_ADDS_AUC, "add_auc": paper.YCBV_ADD_AUC}
        groups = GROUP_PRESETS["ycbv"]
    short = {"add_s_01d": "ADD(S)-0.1d", "adds_auc": "ADD-S AUC", "add_auc": "ADD AUC"}
    methods = list(tables)
    rows_of = {m: {r["obj_id"]: r for r in tables[m]} for m in methods}
    objs = sorted(o for o in rows_of[methods[0]] if o != "mean") if methods else []
    group_of = {o: g for g, grp in enumerate(groups) for o in grp}
    head = ["group", "object"]
    for m in methods:
        for c in cols:
            head.append(f"{m} {short[c]}")
            if m == method:
                head.append(f"paper {short[c]}")
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    shown: dict[str, Any] = {"objects": {}, "groups": {}}

    def cells(vals: dict[str, dict[str, float | None]], paper_vals: dict[str, float | None]) -> list[str]:
        out = []
        for m in methods:
            for c in cols:
                out.append(_f(vals[m][c]))
                if m == method:
                    out.append(_f(paper_vals[c]))
        return out

    present = sorted({group_of.get(o, -1) for o in objs})
    group_means: dict[int, tuple[dict[str, dict[str, float | None]], dict[str, float | None]]] = {}
    for g in present:
        members = [o for o in objs if group_of.get(o, -1) == g]
        for o in members:
            sym = bool(rows_of[methods[0]][o]["symmetric"])
            vals = {m: {c: (rows_of[m][o][c] if o in rows_of[m] else None) for c in cols} for m in methods}
            pv = {c: per_obj[c].get(o) for c in cols}
            shown["objects"][str(o)] = pv
            lines.append(f"| {g if g >= 0 else '-'} | {_label(o, names, sym)} | " + " | ".join(cells(vals, pv)) + " |")
        if g < 0:
            continue
        vals = {m: {c: _mean([rows_of[m][o][c] for o in members if o in rows_of[m]]) for c in cols} for m in methods}
        complete = set(members) == set(groups[g])
        if protocol == "linemod" and complete:
            pv = {"add_s_01d": paper.LINEMOD_GROUP_ADD01D[g]}  # Table 3
        else:
            pv = {c: _mean([per_obj[c][o] for o in members if o in per_obj[c]]) for c in cols}
        shown["groups"][str(g)] = {**pv, "complete": complete}
        group_means[g] = (vals, pv)
        lines.append(f"| {g} | **mean** | " + " | ".join(cells(vals, pv)) + " |")
    real = [g for g in present if g >= 0]
    if protocol == "linemod" and len(real) > 1:  # Table 3's "Mean": the mean of the groups
        vals = {m: {c: _mean([group_means[g][0][m][c] for g in real]) for c in cols} for m in methods}
        full = len(real) == 3 and all(shown["groups"][str(g)]["complete"] for g in real)
        pv = {"add_s_01d": paper.LINEMOD_GROUP_MEAN_ADD01D if full else _mean([group_means[g][1]["add_s_01d"]
                                                                              for g in real])}  # fmt: skip
        shown["mean_of_groups"] = pv
        lines.append("| all | **mean of the groups** | " + " | ".join(cells(vals, pv)) + " |")
    if protocol == "ycbv" and len(real) > 1:  # Table 2's "MEAN": over the objects
        vals = {m: {c: rows_of[m]["mean"][c] if "mean" in rows_of[m] else None for c in cols} for m in methods}
        full = set(objs) == set(paper.YCBV_ADDS_AUC)
        pv = ({"adds_auc": paper.YCBV_MEAN[0], "add_auc": paper.YCBV_MEAN[1]} if full else
              {c: _mean([per_obj[c][o] for o in objs if o in per_obj[c]]) for c in cols})  # fmt: skip
        shown["mean"] = pv
        lines.append("| all | **MEAN** | " + " | ".join(cells(vals, pv)) + " |")
    return "\n".join(lines), shown


def _mean(v: list[float]) -> float | None:
    return float(np.mean(v)) if v else None


def _paper_note(protocol: str) -> str:
    from trainer.eval import paper

    if protocol == "linemod":
        pre = " / ".join(f"{paper.LINEMOD_GROUP_ADD01D_PRETRAINED_ONLY[g]:.1f}" for g in range(3))
        return ("paper = FS6D-DPM's own ADD(S)-0.1d (%): per object from the appendix's `tab:lm_details`, per group "
                "from Table 3 (`tab:linemod_result`; pretrained on ShapeNet6D, fine-tuned on the two other groups for "
                f"5 epochs); without fine-tuning the paper has {pre} for groups 0 / 1 / 2 (`tab:linemod_cross_domain"
                "+effect_of_pretrain`). A group's paper mean over part of its objects is the mean of their values.")
    return ("paper = FS6D-DPM's own ADD-S AUC and ADD AUC (%) from Table 2 (`tab:ycb_result`); a group's paper mean is "
            "the mean of its objects' values (Table 2 gives only the overall MEAN, 88.4 / 42.1).")


def _write_outputs(out: Path, summary: dict[str, Any], records: dict[str, list[dict[str, Any]]],
                   predictions: list[dict[str, Any]], icp_predictions: list[dict[str, Any]],
                   ds: Any) -> None:  # fmt: skip
    names = {int(k): str(v.get("name", "")) for k, v in ds.objects.items()}
    tables = summary["tables"]
    sp = summary["splits"]
    protocol = summary["protocol"]
    method = summary["method"]
    paper_shown = None
    if protocol in ("linemod", "ycbv") and method in tables:
        table_md, paper_shown = _paper_table_md(protocol, tables, names, method)
    else:
        table_md = _method_table_md(tables, names)
    src = EvalSources(**sp)
    timing = ", ".join(f"{k} {v['mean']:.1f} mean / {v['median']:.1f} median" for k, v in summary["timing_ms"].items())
    sym = summary["symmetric"]
    sym_txt = ", ".join(_label(o, names, False) for o in sym["obj_ids"]) or "none"
    layout = {"linemod": "FS6D Table 3 / appendix `tab:lm_details` (LineMOD)",
              "ycbv": "FS6D Table 2 (YCB-V)"}.get(protocol or "", "per object, every metric")  # fmt: skip
    icp = [m for m in tables if m.endswith("+icp")]
    md = ["# Evaluation", "",
          f"- dataset `{summary['dataset']}`, protocol: {protocol or 'none'} (table layout: {layout})",
          f"- splits: {src.describe()}",
          f"- {summary['queries']} queries over {len(summary['objects'])} object(s) {summary['objects']}, k = "
          f"{summary['settings']['k_support']} support views per object (farthest rotation sampling)",
          "- no iterative refinement in any compared row (FS6D §4.3)" + (
              f"; {', '.join(icp)}: the same poses refined by ICP, reported apart" if icp else ""),
          f"- symmetric objects (ADD-S in the ADD(S) columns, bold): {sym_txt} ({sym['source']})",
          "- AUC of the accuracy-threshold curve up to 10 cm (%); ADD-0.1d recall (%); ADD = plain ADD for every "
          "object, ADD(S) = ADD-S for the symmetric ones", "",
          table_md, ""]  # fmt: skip
    if paper_shown is not None:
        md += [_paper_note(protocol), ""]
        summary["paper"] = paper_shown
    md += ["Timing per query (ms): " + timing]
    if summary["skipped"]:
        md += ["", "Skipped: " + "; ".join(summary["skipped"])]
    for m, rows in tables.items():
        md += ["", f"## {m}", "", format_table(rows)]
    (out / "results.md").write_text("\n".join(md) + "\n")
    (out / "results.json").write_text(json.dumps(summary, indent=1, default=float))
    brief = {k: summary[k] for k in ("dataset", "protocol", "splits", "objects", "queries", "symmetric", "skipped",
                                     "timing_ms", "method")}  # fmt: skip
    brief["means"] = {m: {k: r[-1][k] for k in METRIC_KEYS} for m, r in tables.items() if r}
    if paper_shown is not None:
        brief["paper"] = paper_shown
    (out / "summary.json").write_text(json.dumps(brief, indent=1, default=float))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "obj_id", "name", "n", "symmetric", *METRIC_KEYS])
        for m, rows in tables.items():
            for r in rows:
                name = names.get(r["obj_id"], "") if r["obj_id"] != "mean" else ""
                w.writerow([m, r["obj_id"], name, r["n"], r["symmetric"], *(f"{r[k]:.3f}" for k in METRIC_KEYS)])
    write_bop_csv(out / "predictions_bop.csv", predictions)
    if icp_predictions:
        write_bop_csv(out / "predictions_bop_icp.csv", icp_predictions)
    _plot_curves(out / "accuracy_threshold.png", records)


def _plot_curves(path: Path, records: dict[str, list[dict[str, Any]]], max_threshold: float = 0.1) -> None:
    """Accuracy-threshold curves (ADD-S and ADD(S)), one line per method, all queries pooled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    th = np.linspace(0, max_threshold, 201)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, key in zip(axes, ("adds", "add_s"), strict=True):
        for m, rs in records.items():
            if not rs:
                continue
            e = np.array([r["adds"] if (key == "adds" or r["symmetric"]) else r["add"] for r in rs])
            acc = (e[None, :] < th[:, None]).mean(1) * 100
            ax.plot(th * 100, acc, label=f"{m} ({len(e)})")
        ax.set_xlabel("threshold (cm)")
        ax.set_ylabel("accuracy (%)")
        ax.set_title("ADD-S" if key == "adds" else "ADD(S)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------------- CLI
class ModelMatcher:
    """The trained FS6D-DPM as a matcher: ``MatchOutput.predict`` (mutual argmax above the probability threshold)."""

    name = "fs6d_dpm"

    def __init__(self, model: Any, threshold: float, device: str | torch.device = "cpu") -> None:
        self.model = model.to(device).eval()
        self.threshold = float(threshold)
        self.device = torch.device(device)

    def __call__(self, batch: Episode) -> torch.Tensor:
        out = self.model(batch.to(self.device))
        return out.predict(self.threshold).cpu()


def resolve_eval_config(checkpoint: Path, overrides: list[str]) -> tuple[Any, Any]:
    """The checkpoint's own resolved config (the model's crop size, point count...) with ``--set`` overrides
    (e.g. another split), and the model rebuilt from it."""
    from trainer.checkpoint import load_model
    from trainer.config import _deep_merge, config_from_dict, parse_override

    model, cfg, ckpt = load_model(checkpoint)
    if overrides:
        data = cfg.to_dict()
        for o in overrides:
            data = _deep_merge(data, parse_override(o))
        cfg = config_from_dict(data)
    return model, cfg




def _run_eval(args: Any) -> int:
    import sys

    from trainer.config import ConfigError
    from trainer.data.bop import BopFormatError, open_any
    from trainer.data.splits import make_split

    if args.oracle:
        from trainer.config import load_config

        model, cfg = None, load_config(args.config or "default", args.overrides)
    else:
        if args.checkpoint is None or not Path(args.checkpoint).is_file():
            print(f"error: --checkpoint {args.checkpoint}: no such file (or pass --oracle)", file=sys.stderr)
            return 2
        try:
            model, cfg = resolve_eval_config(Path(args.checkpoint), args.overrides)
        except ConfigError as e:
            print(f"error: config: {e}", file=sys.stderr)
            return 2
    data = Path(args.data)
    baselines = tuple(b for b in args.baselines.split(",") if b) if args.baselines else ()
    unknown = sorted(set(baselines) - {"tp_ub", "gt_matches", "fpfh"})
    if unknown:
        print(f"error: --baselines: unknown {unknown} (known: tp_ub, gt_matches, fpfh)", file=sys.stderr)
        return 2
    settings = EvalSettings(k_support=args.k, icp=args.icp, max_queries_per_object=args.max_queries,
                            baselines=baselines, seed=args.seed, support_split=args.support_split,
                            query_split=args.query_split, targets=args.targets, symmetric_from=args.symmetric_from,
                            protocol=args.protocol)  # fmt: skip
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
                                                                                  else args.device)  # fmt: skip
    matcher = GroundTruthMatcher() if model is None else ModelMatcher(model, cfg.model.match_threshold, device)
    name = "gt_matches" if model is None else "fs6d_dpm"
    try:
        r = evaluate(data, cfg.data, obj_ids, args.out, matcher=matcher, method_name=name, settings=settings,
                     progress=not args.quiet)  # fmt: skip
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
                   help="test-group: the checkpoint split's held-out objects; all: every object is novel")  # fmt: skip
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override the checkpoint's config, e.g. --set split.test_group=1")  # fmt: skip
    p.add_argument("--config", default=None, help="with --oracle: the config preset/file (data settings)")
    p.add_argument("--oracle", action="store_true", help="no model: ground-truth matches (the solver's upper bound)")
    p.add_argument("--support-split", default=None, metavar="SPLIT",
                   help="BOP folders: the split of the support views (default: LineMOD train, else train_real; YCB-V "
                   "train_real; a folder's only split otherwise)")  # fmt: skip
    p.add_argument("--query-split", default=None, metavar="SPLIT",
                   help="BOP folders: the split of the queries (default: test for LineMOD / YCB-V)")
    p.add_argument("--targets", choices=("auto", "bop19", "all"), default="auto",
                   help="queries on a BOP split: bop19 = the instances of test_targets_bop19.json, all = every "
                   "annotated instance; auto = bop19 on the test split when the file exists")  # fmt: skip
    p.add_argument("--symmetric-from", choices=("auto", "paper", "models_info", "none"), default="auto",
                   help="objects that use ADD-S in the ADD(S) columns: paper = LineMOD eggbox+glue / YCB-V PoseCNN set "
                   "(024, 036, 051, 052, 061); models_info = the dataset's symmetries; auto = paper for LineMOD / "
                   "YCB-V, models_info otherwise")  # fmt: skip
    p.add_argument("--protocol", choices=("auto", "linemod", "ycbv", "none"), default="auto",
                   help="the paper layout and numbers to compare with (auto: from the BOP folder name, lm / ycbv)")
    p.add_argument("--k", type=int, default=16, help="support views per object (paper: 16)")
    p.add_argument("--icp", action="store_true",
                   help="also report the method's poses refined by point-to-point ICP, as a separate '+icp' row (the "
                   "paper compares every method without refinement)")  # fmt: skip
    p.add_argument("--max-queries", type=int, default=None, metavar="N",
                   help="at most N queries per object: a seeded sample over all of the object's query images")
    p.add_argument("--baselines", default="tp_ub,gt_matches,fpfh",
                   help="comma-separated: tp_ub, gt_matches, fpfh (fpfh needs open3d: make setup-bench)")  # fmt: skip
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run_eval)
