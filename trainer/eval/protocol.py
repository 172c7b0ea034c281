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
with the lowest alignment loss wins (§3.3.5). What depends only on the support views (the network's backbone
features, ``FS6DModel.encode_supports``) is computed once per object (``Matcher.prepare``, timed apart as
``support_prepare_ms_per_object``); an object's queries go through the network and the solver ``--batch-size`` at a
time, and the ``gt_matches`` oracle's views ride in the same solver call as the method's. Per-query network and
pose times are the batch's divided by its size (``pose_s`` includes the oracle's views when that baseline is on).
No iterative refinement in any compared row (§4.3: "all baselines and the proposed one are not equipped with
iterative refinement, e.g., ICP"); ``--icp`` adds a separate row
``<method>+icp`` (the same poses refined by point-to-point ICP), as the appendix's ``tab:lm_gt_seg`` reports
"Ours+ICP" apart. Errors are ADD / ADD-S on the model's vertices (``trainer.eval.metrics``): per object and mean, ADD-S
AUC, plain ADD AUC, ADD(S) AUC, ADD-0.1d and ADD(S)-0.1d. Symmetric objects (ADD-S in the ADD(S) columns):
LineMOD's eggbox and glue, YCB-V's PoseCNN set (``trainer.eval.paper``), else the dataset's ``models_info`` symmetries
(``--symmetric-from``). The Markdown table mirrors Table 2 (YCB-V) and Tables 3 / ``tab:lm_details`` (LineMOD, per
group) with a "paper" column of FS6D-DPM's own numbers.

Baselines in the same table (none refines), each labelled with what it receives beyond the method's inputs
(``trainer.config.BASELINES``):
  * ``tp_ub`` -- the paper's template upper bound, an oracle: the support view whose rotation is closest to the
    query's ground truth, translated by the "center shift" from its points' centre to the centre of the query's
    points inside the ground-truth mask (``trainer.eval.baselines.tp_ub``).
  * ``fpfh`` -- point-cloud registration: Open3D FPFH + RANSAC, no ICP, from the merged support points to the
    query's points inside the ground-truth mask (given the segmentation; needs the optional ``open3d``).
  * ``fpfh_crop`` -- the same registration to every point of the method's crop (the method's own input).
  * ``gt_matches`` -- the pose solver on ground-truth correspondences: an upper bound of what matching can give.

The method sees what FS6D's setting gives it: the k support views (RGB-D, mask, pose) and the query crop from the
relaxed ground-truth box. Every size and threshold it uses (its input scale, RANSAC, fitness and ICP thresholds)
is a fraction of the object's size as the support views give it (``trainer.data.support.support_size``); so are
the FPFH baselines' voxels (``eval.fpfh_voxel_div``). The CAD model is read for the metrics only: ADD / ADD-S on
``eval.model_points`` seeded, area-weighted samples of its surface (``model_surface_points``; written to
``model_points.npz`` beside the tables so that consumers of ``predictions_bop.csv`` score with the same points), and
its diameter for ADD-0.1d. The query's ground truth (pose, mask, matches) feeds the metrics, the oracles (TP-UB,
``gt_matches``) and the ``fpfh`` row's segmentation, never the method.

Validation sweep (``eval.sweep``, ``--sweep``; only with ``--objects val``): every FPFH voxel of
``eval.fpfh_sweep`` for both FPFH rows, and the method's eval-side options (view rule, ranking, match threshold:
``method_grid``), each run on the validation objects; the winner of each (highest mean ADD-S AUC, then ADD AUC) is
written to ``tuned.json``, which ``--tuned DIR`` applies to a test evaluation (``apply_tuned``).

BOP results CSV (``predictions_bop.csv``): one row per (image, object instance) with the source's own ``scene_id``
and ``im_id`` (BOP folders: theirs; our shards: shard index and frame index, docs/FORMAT.md) and ``time`` = the
whole time spent on that image, the sum over its instances (BOP's definition), counted from the decoded image to
the pose (crop, network, pose solver; not the image decoding nor the per-object support-view preparation); with
``--batch-size`` > 1 the batch's network and solver time is shared equally by its queries.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from generator.core.conventions import invert_T, make_rng
from trainer.data.batch import collate, episode_to_tensors
from trainer.data.episodes import EpisodeBuilder, EpisodeNp
from trainer.data.support import point_cloud_diameter, select_support_views, support_size
from trainer.data.views import EpisodeError
from trainer.eval.baselines import tp_ub
from trainer.eval.metrics import per_object_table
from trainer.eval.report import (
    _per_image_time,
    _write_outputs,
    write_bop_csv,  # noqa: F401 (part of this module's API)
)
from trainer.eval.settings import (
    EvalError,
    EvalSettings,
    GroundTruthMatcher,
    Matcher,
    ModelMatcher,
)
from trainer.eval.solve import (
    _errors,
    _icp_refine,
    _ransac_batch,
    model_surface_points,
)
from trainer.eval.sources import (
    EvalSources,  # noqa: F401 (part of this module's API)
    _query_candidates,
    _symmetric_ids,
    resolve_sources,
)
from trainer.geometry.correspondence import correspondence_radius, mutual_nearest_matches_views

__all__ = ["EvalError", "EvalPlan", "EvalSettings", "EvalSources", "GroundTruthMatcher", "Matcher", "ModelMatcher",
           "eval_depth", "evaluate", "fpfh_rows", "plan_eval", "report_eval", "resolve_sources", "run_eval",
           "write_bop_csv"]


def _sample_queries(q: np.ndarray, n: int | None, seed: int, oid: int) -> np.ndarray:
    """At most ``n`` of an object's query rows: a seeded sample over all of them (sorted), not the first ``n``."""
    if n is None or len(q) <= n:
        return q
    return np.sort(make_rng(seed, "eval-queries", int(oid)).choice(q, size=int(n), replace=False))


def fpfh_rows(cfg: EvalSettings) -> dict[str, tuple[str, float]]:
    """The FPFH rows of a table: name -> (input, voxel divisor). Input ``"gt_seg"``: the query's points inside its
    ground-truth mask (``fpfh``); ``"crop"``: every crop point (``fpfh_crop``). With ``cfg.sweep`` every divisor of
    ``cfg.fpfh_sweep`` is a row of its own, named ``fpfh@size/D`` (``fpfh_crop@size/D``)."""
    out: dict[str, tuple[str, float]] = {}
    for name, inp, div in (("fpfh", "gt_seg", cfg.fpfh_voxel_div), ("fpfh_crop", "crop", cfg.fpfh_crop_voxel_div)):
        if name not in cfg.baselines:
            continue
        if cfg.sweep:
            for d in cfg.fpfh_sweep:
                out[f"{name}@size/{float(d):g}"] = (inp, float(d))
        else:
            out[name] = (inp, float(div))
    return out


# -------------------------------------------------------------------------------------------------------- plan
@dataclass
class EvalPlan:
    """What an evaluation will do (``plan_eval``): the sources, the builders of support views and queries, the
    methods (table rows), and per object its support-view rows and query rows; ``skipped`` says what is left out."""

    src: Any
    sb: EpisodeBuilder
    qb: EpisodeBuilder
    data_cfg: Any
    methods: list[str]
    fpfh: dict[str, tuple[str, float]]
    sym_ids: set[int]
    sym_source: str
    items: list[tuple[int, np.ndarray, np.ndarray]]
    skipped: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(len(q) for _, _, q in self.items)


def _check_settings(cfg: EvalSettings) -> None:
    if cfg.batch_size < 1:
        raise EvalError(f"--batch-size must be >= 1, got {cfg.batch_size}")
    if cfg.ransac_iters < 1:
        raise EvalError(f"--ransac-iters must be >= 1, got {cfg.ransac_iters}")
    if cfg.views not in ("best", "pooled"):
        raise EvalError(f"--views must be 'best' or 'pooled', got {cfg.views!r}")
    if cfg.max_queries_per_object is not None and cfg.max_queries_per_object < 1:
        raise EvalError(f"--max-queries must be >= 1, got {cfg.max_queries_per_object}")
    if cfg.k_support < 1:
        raise EvalError(f"--k must be >= 1, got {cfg.k_support}")


def eval_depth(root: str | Path, cfg: EvalSettings) -> str:
    """The depth supports and queries see (``EpisodeBuilder``'s ``depth``): ``"none"`` (exact) unless
    ``cfg.depth == "sensor"``: then the frames' stored ``depth_sensor`` image where the dataset has one, else
    ``cfg.sensor_model`` simulated online (BOP folders keep their own depth either way)."""
    if cfg.depth == "exact":
        return "none"
    import json

    try:
        info = json.loads((Path(root) / "dataset.json").read_text())
        stored = info.get("config", {}).get("sensor", {}).get("model", "none") != "none"
    except (OSError, ValueError, AttributeError):
        stored = False
    return "stored" if stored else cfg.sensor_model


def plan_eval(root: str | Path, data_cfg: Any, obj_ids: list[int], cfg: EvalSettings,
              method_name: str = "fs6d_dpm") -> EvalPlan:
    """Resolve the sources, open the builders and choose, per object, its k support views (farthest rotation
    sampling, seeded) and its queries (a seeded sample of ``cfg.max_queries_per_object``)."""
    _check_settings(cfg)
    src = resolve_sources(root, cfg)
    data_cfg = dataclasses.replace(data_cfg, k_support=cfg.k_support)
    depth = eval_depth(root, cfg)
    sb = EpisodeBuilder(root, data_cfg, obj_ids, augment=False, num_textures=0, cache_frames=cfg.k_support + 4,
                        split=src.support_split, depth=depth)
    qb = sb if src.rule == "disjoint-scenes" else EpisodeBuilder(root, data_cfg, obj_ids, augment=False,
                                                                 num_textures=0, cache_frames=4,
                                                                 split=src.query_split, depth=depth)
    sym_ids, sym_source = _symmetric_ids(qb.dataset, obj_ids, cfg.symmetric_from, src.protocol)
    methods = [method_name] + ([f"{method_name}+icp"] if cfg.icp else [])
    methods += [b for b in cfg.baselines if b not in (method_name, "fpfh", "fpfh_crop")]
    fpfh = fpfh_rows(cfg)
    skipped: list[str] = []
    if fpfh:
        try:
            import open3d  # noqa: F401
        except ImportError:
            fpfh = {}
            skipped.append("the FPFH baselines need open3d (`make setup-bench`): not run")
            print("note: the FPFH baselines need open3d (`make setup-bench`); skipped", flush=True)
    methods += list(fpfh)
    six, qix = sb.index, qb.index
    query_cands = _query_candidates(qb, src, obj_ids, data_cfg.min_px_visib, skipped)
    items = []
    for oid in obj_ids:
        oid = int(oid)
        rng = make_rng(cfg.seed, "eval", oid)
        cands = sb.support_rows.get(oid, np.zeros(0, dtype=np.int64))
        if len(cands) == 0:
            where = f"split {src.support_split!r}" if src.support_split else "the dataset"
            skipped.append(f"object {oid}: no view in {where} visible enough to be a support view "
                           f"(data.support_visib_min={data_cfg.support_visib_min})")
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
                               "--support-split and --query-split to take them from two)")
                continue
        else:
            sup = cands[select_support_views(None, cfg.k_support, rng, quats=sb.quats[cands])]
            if len(q) == 0:
                skipped.append(f"object {oid}: no query instance in split {src.query_split!r} ({src.targets})")
                continue
        items.append((oid, sup, _sample_queries(q, cfg.max_queries_per_object, cfg.seed, oid)))
    return EvalPlan(src, sb, qb, data_cfg, methods, fpfh, sym_ids, sym_source, items, skipped)


# --------------------------------------------------------------------------------------------------------- run
@dataclass
class EvalRun:
    """What ``run_eval`` measured: per method the per-query errors, the method's predictions (BOP CSV rows), times,
    the support views used and each object's support-view size and CAD diameter."""

    records: dict[str, list[dict[str, Any]]]
    predictions: list[dict[str, Any]]
    icp_predictions: list[dict[str, Any]]
    timing: dict[str, list[float]]
    support_views: dict[int, list[dict[str, Any]]]
    support_s: list[float]
    sizes: dict[int, dict[str, float]]
    model_points: dict[int, np.ndarray]


def _object_supports(plan: EvalPlan, oid: int, sup: np.ndarray, cfg: EvalSettings) -> dict[str, Any]:
    """An object's support views and everything derived from them alone (no CAD model, no query)."""
    from trainer.data.bop import image_ids

    sb = plan.sb
    rng = make_rng(cfg.seed, "eval-views", oid)
    supports, kept = [], []
    for r in sup:
        try:
            supports.append(sb.support_view(int(r), rng))
            kept.append(int(r))
        except EpisodeError:  # no depth on the object in this view's crop (a sensor's dropout): left out
            continue
    if not supports:
        return {}
    sup = np.asarray(kept, dtype=np.int64)
    merged = np.concatenate([s.points_obj[s.valid] for s in supports])
    return {
        "rng": rng,
        "supports": supports,
        "views": [dict(zip(("scene_id", "im_id"), image_ids(sb.dataset, int(sb.index.shard[r]),
                                                               int(sb.index.frame[r])), strict=True),
                       split=plan.src.support_split or "shards") for r in sup],
        "size": support_size(merged),
        "sup_R": np.stack([s.T_cam_obj[:3, :3] for s in supports]),
        "centroids": np.stack([s.points_obj[s.valid].mean(0) for s in supports]),
        "merged": merged,
        "sup_obj": np.stack([s.points_obj for s in supports]),
        "sup_valid": np.stack([s.valid for s in supports]),
        "sup_ref": np.stack([sb.ref(int(r)) for r in sup]),
    }


def run_eval(plan: EvalPlan, matcher: Matcher, method_name: str, cfg: EvalSettings,
             progress: bool = True) -> EvalRun:
    """Pose every planned query with the method and every baseline; errors on the CAD model's surface points."""
    from generator.progress import tqdm  # a bar on a terminal, else periodic lines
    from trainer.data.bop import image_ids

    qb = plan.qb
    ds = qb.dataset
    qix = qb.index
    methods = plan.methods
    icp_name = f"{method_name}+icp"
    records: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    predictions: list[dict[str, Any]] = []
    icp_predictions: list[dict[str, Any]] = []
    timing: dict[str, list[float]] = {"preprocess_s": [], "network_s": [], "pose_s": [], "total_s": []}
    if cfg.icp:
        timing["icp_s"] = []
    gen = torch.Generator().manual_seed(cfg.seed)
    support_views: dict[int, list[dict[str, Any]]] = {}
    support_s: list[float] = []  # per object: the matcher's support preparation (not in the per-query times)
    sizes: dict[int, dict[str, float]] = {}
    model_pts: dict[int, np.ndarray] = {}
    no_depth: list[str] = []  # queries whose crop has no depth on the object
    bs = int(cfg.batch_size)
    gt_base = "gt_matches" in methods and method_name != "gt_matches"
    bar = tqdm(total=plan.total, unit="query", desc=f"eval {len(plan.items)} object(s)", disable=not progress)
    for oid, sup, queries in plan.items:
        o = _object_supports(plan, oid, sup, cfg)
        if not o:
            plan.skipped.append(f"object {oid}: none of its {len(sup)} support views has depth on the object")
            bar.update(len(queries))
            continue
        if len(o["supports"]) < len(sup):
            plan.skipped.append(f"object {oid}: {len(sup) - len(o['supports'])} of its {len(sup)} support views "
                                "had no depth on the object and were left out")
        rng, supports, size = o["rng"], o["supports"], o["size"]
        support_views[oid] = o["views"]
        # The metrics' side: the CAD model (surface samples, diameter); never passed to the method.
        pts = model_surface_points(ds, oid, cfg.model_points, cfg.seed)
        model_pts[oid] = pts
        cad_d = float(ds.objects.get(oid, {}).get("diameter_m") or point_cloud_diameter(pts))
        sizes[oid] = {"support_size_m": size, "cad_diameter_m": cad_d}
        symmetric = oid in plan.sym_ids
        # Ground-truth matches (the training loss's, the gt_matches oracle's) at the method's radius.
        thr = correspondence_radius(plan.data_cfg.corr_threshold, size)
        prepared, t_sup, ready = None, 0.0, False
        for c0 in range(0, len(queries), bs):
            # One batch of this object's queries: the network and the solver run once for all of them.
            items, eps = [], []
            for q_row in queries[c0: c0 + bs]:
                q_row = int(q_row)
                shard, frame = int(qix.shard[q_row]), int(qix.frame[q_row])
                qb.read_images(shard, frame)  # decoded before the clock starts (BOP's time excludes image loading)
                t0 = time.perf_counter()
                try:
                    query = qb.query_view(q_row, rng)
                except EpisodeError:  # no depth on the object in the crop (e.g. a sensor's dropout): no method can
                    fail = {"add": np.inf, "adds": np.inf, "re_deg": 180.0, "te_m": np.inf}  # pose it: a failure
                    scene_id, im_id = image_ids(ds, shard, frame)
                    for m in records:
                        records[m].append({"obj_id": oid, "scene_id": scene_id, "im_id": im_id, "shard": shard,
                                           "frame": frame, "diameter": cad_d, "symmetric": oid in plan.sym_ids,
                                           **fail})
                    no_depth.append(f"{oid}:{shard}:{frame}")
                    bar.update(1)
                    continue
                t_pre = time.perf_counter() - t0
                T_gt = query.T_cam_obj
                T_obj_cam = invert_T(T_gt)
                q_obj = query.points @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
                on = query.valid & query.on_obj
                # Ground-truth correspondences (for the episode and the gt_matches baseline): not part of the timing.
                s2q, q2s = mutual_nearest_matches_views(o["sup_obj"], q_obj, thr, valid_supports=o["sup_valid"],
                                                        valid_query=on)
                eps.append(EpisodeNp(obj_id=oid, query=query, supports=supports, match_s2q=s2q, match_q2s=q2s,
                                     query_ref=qb.ref(q_row), support_ref=o["sup_ref"], diameter_m=size,
                                     corr_threshold_m=thr))
                items.append((shard, frame, *image_ids(ds, shard, frame), query, T_gt, on, t_pre))
            nb = len(eps)
            if nb == 0:
                continue
            t1 = time.perf_counter()
            batch = collate([episode_to_tensors(ep) for ep in eps])
            t_col = (time.perf_counter() - t1) / nb  # preprocessing, shared by the batch
            t1 = time.perf_counter()
            first = not ready
            if first:
                ts = time.perf_counter()
                prepared = matcher.prepare(batch)  # once per object: what depends only on its support views
                t_sup = time.perf_counter() - ts
                ready = True
            with torch.no_grad():
                m = matcher(batch, prepared)
            t2 = time.perf_counter()
            # The gt_matches oracle rides in the same solver call (its views are part of pose_s).
            sets = [m] + ([batch.match_s2q] if gt_base else [])
            solved = _ransac_batch(batch, sets, size, cfg, gen)
            t3 = time.perf_counter()
            t_net = (t2 - t1 - (t_sup if first else 0.0)) / nb
            t_pose = (t3 - t2) / nb
            for b, (shard, frame, scene_id, im_id, query, T_gt, on, t_pre) in enumerate(items):
                T, sinfo = solved[0][b]
                t_pre += t_col
                t_inst = t_pre + t_net + t_pose
                timing["preprocess_s"].append(t_pre)
                timing["network_s"].append(t_net)
                timing["pose_s"].append(t_pose)
                timing["total_s"].append(t_inst)
                base = {"obj_id": oid, "scene_id": scene_id, "im_id": im_id, "shard": shard, "frame": frame,
                        "diameter": cad_d, "symmetric": symmetric}
                records[method_name].append({**base, **_errors(T, T_gt, pts)})
                pred = {"scene_id": scene_id, "im_id": im_id, "obj_id": oid, "score": sinfo["score"],
                        "R": T[:3, :3], "t": T[:3, 3], "time_instance": t_inst, "method": method_name}
                predictions.append(pred)
                if cfg.icp:
                    t4 = time.perf_counter()
                    Ti = _icp_refine(batch, T, size, cfg, b=b)
                    t_icp = time.perf_counter() - t4
                    timing["icp_s"].append(t_icp)
                    records[icp_name].append({**base, **_errors(Ti, T_gt, pts)})
                    icp_predictions.append({**pred, "R": Ti[:3, :3], "t": Ti[:3, 3], "time_instance": t_inst + t_icp,
                                            "method": icp_name})
                if gt_base:
                    records["gt_matches"].append({**base, **_errors(solved[1][b][0], T_gt, pts)})
                # A baseline without points to work on (the sampled crop points miss the object's few pixels that
                # a sensor left with depth) fails that query, as the method would.
                fail = {"add": np.inf, "adds": np.inf, "re_deg": 180.0, "te_m": np.inf}
                if "tp_ub" in records:
                    if on.sum() < 1:
                        records["tp_ub"].append({**base, **fail})
                    else:
                        tm = tp_ub(o["sup_R"], o["centroids"], T_gt[:3, :3], query.points, on)
                        Tt = np.eye(4)
                        Tt[:3, :3], Tt[:3, 3] = tm.R, tm.t
                        records["tp_ub"].append({**base, **_errors(Tt, T_gt, pts)})
                for name, (inp, div) in plan.fpfh.items():
                    from trainer.eval.baselines import fpfh_ransac_registration

                    # No ICP: FS6D §4.3 compares every method without iterative refinement. The voxel is a fraction
                    # of the support views' size, as every threshold of the method is.
                    dst = query.points[on] if inp == "gt_seg" else query.points[query.valid]
                    if len(dst) < 3:
                        records[name].append({**base, **fail})
                        continue
                    r = fpfh_ransac_registration(o["merged"], dst, voxel_size=size / div, icp=False, seed=cfg.seed)
                    Tf = np.eye(4)
                    Tf[:3, :3], Tf[:3, 3] = r.R, r.t
                    records[name].append({**base, **_errors(Tf, T_gt, pts)})
                bar.update(1)
        support_s.append(t_sup)
    bar.close()
    if no_depth:
        plan.skipped.append(f"{len(no_depth)} queries had no depth on the object in their crop (object:shard:frame "
                            f"{', '.join(no_depth[:10])}{' ...' if len(no_depth) > 10 else ''}): counted as failures "
                            "of every method (infinite error)")
    for preds in (predictions, icp_predictions):
        _per_image_time(preds)
    return EvalRun(records, predictions, icp_predictions, timing, support_views, support_s, sizes, model_pts)


# ------------------------------------------------------------------------------------------------------ report
def report_eval(plan: EvalPlan, run: EvalRun, root: str | Path, out_dir: str | Path, cfg: EvalSettings,
                method_name: str) -> dict[str, Any]:
    """Tables, curves, summary.json, the BOP CSV and the metric points (``model_points.npz``) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tables = {m: per_object_table(run.records[m]) for m in plan.methods if run.records.get(m)}
    summary = {
        "dataset": str(root),
        "protocol": plan.src.protocol,
        "splits": plan.src.to_dict(),
        "objects": [int(o) for o, _, _ in plan.items],
        "queries": plan.total,
        "settings": dataclasses.asdict(cfg),
        "symmetric": {"obj_ids": sorted(plan.sym_ids), "source": plan.sym_source},
        "skipped": plan.skipped,
        "timing_ms": {k: {"mean": 1000 * float(np.mean(v)), "median": 1000 * float(np.median(v))}
                      for k, v in run.timing.items() if v},
        "support_prepare_ms_per_object": 1000 * float(np.mean(run.support_s)) if run.support_s else 0.0,
        "support_views": {str(k): v for k, v in run.support_views.items()},
        "object_sizes": {str(k): v for k, v in run.sizes.items()},
        "method": method_name,
        "tables": tables,
    }
    _write_outputs(out, summary, run.records, run.predictions, run.icp_predictions, plan.qb.dataset)
    np.savez_compressed(out / "model_points.npz", **{f"obj_{k:06d}": v.astype(np.float32)
                                                     for k, v in run.model_points.items()})
    return {"tables": tables, "timing": summary["timing_ms"], "predictions": run.predictions,
            "records": run.records, "skipped": plan.skipped, "sources": plan.src,
            "support_views": run.support_views, "symmetric": sorted(plan.sym_ids),
            "icp_predictions": run.icp_predictions, "sizes": run.sizes}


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
    """Run the protocol for ``obj_ids`` of the dataset at ``root``; write tables, curves, timings and the BOP CSV
    (``plan_eval`` -> ``run_eval`` -> ``report_eval``).

    Returns a dict with ``tables`` (method -> per-object rows), ``timing``, ``predictions`` (list of dicts, the
    BOP CSV's rows), ``records`` (method -> per-query errors), ``skipped``, ``sources`` (``EvalSources``),
    ``support_views`` (obj_id -> the support views' split, scene_id, im_id), ``symmetric`` and ``sizes`` (obj_id ->
    the support-view size the method used and the CAD diameter the metrics used).
    """
    cfg = settings or EvalSettings()
    plan = plan_eval(root, data_cfg, obj_ids, cfg, method_name)
    print(f"eval: {plan.src.describe()}", flush=True)
    run = run_eval(plan, matcher or GroundTruthMatcher(), method_name, cfg, progress)
    return report_eval(plan, run, root, out_dir, cfg, method_name)
