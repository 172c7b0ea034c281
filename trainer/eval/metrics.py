"""6D pose metrics with the YCB-Video (PoseCNN) and LineMOD (Hinterstoisser) conventions, numpy + scipy only.

* ADD (Hinterstoisser et al., ACCV 2012): mean distance between the model points under the predicted and the
  ground-truth pose, ``mean_i ||(R_p x_i + t_p) - (R_g x_i + t_g)||``.
* ADD-S (PoseCNN, Xiang et al., RSS 2018; "ADI" in the sixd/BOP toolkits): mean closest-point distance, for every
  point under the ground-truth pose the nearest point under the predicted pose (KD-tree on the predicted points,
  queried with the ground-truth points, as ``sixd_toolkit`` ``pose_error.adi`` and FFB6D ``cal_adds_cuda`` do).
* ADD(-S): ADD-S for objects marked symmetric, ADD for the others.
* YCB-V reports the area under the accuracy-threshold curve up to 10 cm (``auc_accuracy_threshold``, the exact
  PoseCNN / FFB6D computation, percent); LineMOD reports ADD(-S) < 0.1 x object diameter (``add_01d_recall``).

FS6D (He et al., CVPR 2022) Table 2 (YCB-V) lists, per object, the ADD-S AUC and the plain ADD AUC (ADD for every
object, symmetric or not: 024 bowl 74.7 vs 0.9); Table 3 (LineMOD) lists ADD-0.1d with ADD-S for the symmetric
eggbox and glue, i.e. ADD(S)-0.1d. ``per_object_table`` builds five columns, each named for what it computes --
ADD-S AUC, ADD AUC (plain), ADD(S) AUC (ADD-S for the symmetric objects), ADD-0.1d (plain), ADD(S)-0.1d -- plus a
mean row (mean over objects, as the papers do). Which objects are symmetric is the caller's choice
(``trainer.eval.paper``: LineMOD's and PoseCNN's YCB-V sets; else the dataset's ``models_info`` symmetries).

Units: metres for points, translations and errors (the AUC's 10 cm is ``max_threshold=0.1``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "METRIC_KEYS",
    "METRIC_LABELS",
    "PoseErrorRecord",
    "add",
    "add_01d_recall",
    "add_or_adds",
    "adds",
    "auc_accuracy_threshold",
    "auc_exact",
    "format_table",
    "per_object_table",
    "rotation_error_deg",
    "translation_error",
]


def _transform(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    p = np.asarray(points, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"need R (3,3), t (3,), points (N,3); got {R.shape}, {t.shape}, {p.shape}")
    return p @ R.T + t


def add(R_pred: np.ndarray, t_pred: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: ``mean_i ||(R_pred x_i + t_pred) - (R_gt x_i + t_gt)||``.

    Args:
        R_pred, R_gt: (3, 3). t_pred, t_gt: (3,) metres. points: (N, 3) model points, object frame.

    Returns:
        The error in metres (float).
    """
    return float(np.linalg.norm(_transform(R_pred, t_pred, points) - _transform(R_gt, t_gt, points), axis=1).mean())


def adds(R_pred: np.ndarray, t_pred: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD-S: ``mean_i min_j ||(R_gt x_i + t_gt) - (R_pred x_j + t_pred)||`` (KD-tree on the predicted points).

    Same arguments as ``add``; the error in metres. Invariant to any symmetry that maps the model onto itself.
    """
    p_pred = _transform(R_pred, t_pred, points)
    p_gt = _transform(R_gt, t_gt, points)
    d, _ = cKDTree(p_pred).query(p_gt, k=1)
    return float(np.mean(d))


def add_or_adds(
    R_pred: np.ndarray, t_pred: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray, symmetric: bool
) -> float:
    """ADD(-S): ``adds`` if ``symmetric`` else ``add`` (metres)."""
    return (adds if symmetric else add)(R_pred, t_pred, R_gt, t_gt, points)


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations (*, 3, 3) -> (*,) degrees."""
    M = np.einsum("...ji,...jk->...ik", np.asarray(R_pred, np.float64), np.asarray(R_gt, np.float64))
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_error(t_pred: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """``||t_pred - t_gt||`` for (*, 3) -> (*,), metres."""
    return np.linalg.norm(np.asarray(t_pred, np.float64) - np.asarray(t_gt, np.float64), axis=-1)


# ------------------------------------------------------------------------------------------------------------ AUC
def auc_accuracy_threshold(errors: Iterable[float], max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve up to ``max_threshold``, in percent, exactly as PoseCNN and FFB6D.

    Reproduces PoseCNN's ``YCB_Video_toolbox`` (``plot_accuracy_keyframe.m``: ``D(D > max_distance) = inf;
    d = sort(D); accuracy = cumsum(ones(1, n)) / n; VOCap(d, accuracy)``) and its Python port in FFB6D
    (``ffb6d/utils/basic_utils.py``: ``Basic_Utils.cal_auc`` + ``VOCap``), also used by PVN3D and FS6D:

    1. errors above the threshold become ``inf``; sort; ``acc_j = j / n`` for the j-th smallest (n counts all
       errors, including the ``inf`` ones); keep the finite errors ``d_1 <= ... <= d_m``;
    2. ``mrec = [0, d_1, ..., d_m, max_threshold]``, ``mpre = [0, acc_1, ..., acc_m, acc_m]`` (a running max
       over ``mpre``, a no-op here since ``acc`` already increases);
    3. sum over the indices ``i`` where ``mrec`` changes of ``(mrec[i] - mrec[i-1]) * mpre[i]``, divided by
       ``max_threshold`` (upstream hard-codes 0.1 and "* 10"; identical for the default), times 100.

    Note what step 3 integrates: on ``(d_{j-1}, d_j]`` it uses ``acc_j``, the accuracy *including* the j-th pose,
    although the empirical accuracy (fraction with error < threshold) there is ``acc_{j-1}``. So this VOC-style
    area exceeds the exact area under the empirical curve (``auc_exact``) by exactly ``100 * d_m / (n *
    max_threshold)``, ``d_m`` the largest error not above the threshold (ties do not change that). The published
    YCB-V numbers use this definition; use ``auc_exact`` for the textbook area. (Accuracies are float64 here as in
    the MATLAB original; FFB6D's float32 ``cumsum`` differs by < 1e-5 percentage points.)

    Args:
        errors: (n,) ADD / ADD-S errors in metres (``inf`` allowed: a failed prediction).
        max_threshold: the curve's end, metres (YCB-V: 0.1).

    Returns:
        AUC in percent, 0 for an empty list or when no error is within the threshold.
    """
    D = np.asarray(list(errors) if not isinstance(errors, np.ndarray) else errors, dtype=np.float64).reshape(-1)
    n = D.size
    if n == 0:
        return 0.0
    D = np.where(D > max_threshold, np.inf, D)
    D = np.where(np.isnan(D), np.inf, D)  # a NaN error counts as a failure (upstream would propagate NaN)
    d = np.sort(D)
    acc = np.arange(1, n + 1, dtype=np.float64) / n  # cumsum(ones) / n
    finite = np.isfinite(d)
    if not finite.any():
        return 0.0
    rec, prec = d[finite], acc[finite]
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)  # PoseCNN's "mpre(i) = max(mpre(i), mpre(i-1))" loop
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    ap = np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold
    return float(ap * 100.0)


def auc_exact(errors: Iterable[float], max_threshold: float = 0.1) -> float:
    """Exact area under the empirical accuracy curve ``acc(tau) = #{e_i < tau} / n`` on ``[0, max_threshold]``,
    normalised by ``max_threshold``, in percent: ``100 * mean_i max(0, 1 - e_i / max_threshold)``.

    (Each error ``e`` contributes ``1/n`` on ``(e, max_threshold]``.) Differs from the published YCB-V number
    ``auc_accuracy_threshold`` by ``100 * d_m / (n * max_threshold)``; see there.
    """
    e = np.asarray(list(errors) if not isinstance(errors, np.ndarray) else errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return 0.0
    e = np.where(np.isnan(e), np.inf, e)
    return float(100.0 * np.mean(np.clip(1.0 - e / max_threshold, 0.0, 1.0)))


def add_01d_recall(errors: Iterable[float], diameters: float | Iterable[float], fraction: float = 0.1) -> float:
    """LineMOD's ADD-0.1d: the fraction (in [0, 1]) of poses with error strictly below ``fraction * diameter``.

    Args:
        errors: (n,) ADD(-S) errors, metres. diameters: object diameter(s), metres, scalar or (n,).
        fraction: 0.1 for the standard metric.
    """
    e = np.asarray(list(errors) if not isinstance(errors, np.ndarray) else errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return 0.0
    dia = np.broadcast_to(np.asarray(diameters, dtype=np.float64), e.shape)
    return float(np.mean(e < fraction * dia))


# ---------------------------------------------------------------------------------------------------------- table
@dataclass(frozen=True)
class PoseErrorRecord:
    """One prediction's errors: ``add`` and ``adds`` in metres, the object's ``diameter`` (metres) and symmetry."""

    obj_id: Any
    add: float
    adds: float
    diameter: float
    symmetric: bool = False


def _field(r: Any, name: str) -> Any:
    return r[name] if isinstance(r, Mapping) else getattr(r, name)


def per_object_table(records: Iterable[PoseErrorRecord | Mapping[str, Any]], max_threshold: float = 0.1) -> list[dict]:
    """Per-object rows and a mean row, the columns of FS6D Tables 2 (YCB-V) and 3 (LineMOD).

    Args:
        records: ``PoseErrorRecord`` or mappings with keys ``obj_id, add, adds, diameter, symmetric``.
        max_threshold: the AUC curve's end (metres).

    Returns:
        Rows (dicts) sorted by ``obj_id``, then a row with ``obj_id == "mean"`` (mean over objects, not over
        predictions, as PoseCNN / FFB6D / FS6D report). Keys (percent): ``obj_id``, ``n`` (predictions),
        ``symmetric``, ``adds_auc`` (ADD-S AUC), ``add_auc`` (plain ADD AUC, every object), ``add_s_auc`` (ADD(S)
        AUC: ADD-S for symmetric objects, ADD otherwise), ``add_01d`` (plain ADD < 0.1 d), ``add_s_01d`` (ADD(S) <
        0.1 d, the same ADD-S/ADD choice).
    """
    groups: dict[Any, list[Any]] = {}
    for r in records:
        groups.setdefault(_field(r, "obj_id"), []).append(r)
    rows = []
    for oid in sorted(groups, key=lambda k: (str(type(k)), k)):
        rs = groups[oid]
        sym = bool(_field(rs[0], "symmetric"))
        e_add = np.array([float(_field(r, "add")) for r in rs])
        e_adds = np.array([float(_field(r, "adds")) for r in rs])
        dia = np.array([float(_field(r, "diameter")) for r in rs])
        e_sel = e_adds if sym else e_add
        rows.append({
            "obj_id": oid,
            "n": len(rs),
            "symmetric": sym,
            "adds_auc": auc_accuracy_threshold(e_adds, max_threshold),
            "add_auc": auc_accuracy_threshold(e_add, max_threshold),
            "add_s_auc": auc_accuracy_threshold(e_sel, max_threshold),
            "add_01d": 100.0 * add_01d_recall(e_add, dia),
            "add_s_01d": 100.0 * add_01d_recall(e_sel, dia),
            # the textbook area under the same curves (VOCap's above exceed it by 100 d_m / (n * max_threshold))
            "adds_auc_exact": auc_exact(e_adds, max_threshold),
            "add_auc_exact": auc_exact(e_add, max_threshold),
            **_rotation_stats(rs),
        })
    if rows:
        rows.append({
            "obj_id": "mean",
            "n": int(sum(r["n"] for r in rows)),
            "symmetric": None,
            **{k: float(np.mean([r[k] for r in rows])) for k in (*METRIC_KEYS, *EXTRA_KEYS) if k in rows[0]},
        })
    return rows


def _rotation_stats(rs: list[Any]) -> dict[str, float]:
    """Median rotation error (degrees) and the share (%) of rotations off by more than 90 degrees, where the
    records carry ``re_deg``."""
    try:
        re = np.array([float(_field(r, "re_deg")) for r in rs])
    except (KeyError, AttributeError):
        return {}
    return {"rot_median_deg": float(np.median(re)), "rot_over_90": 100.0 * float(np.mean(re > 90.0))}


#: Further keys of ``per_object_table`` rows: exact-area AUCs and rotation statistics (not in the paper's tables).
EXTRA_KEYS = ("adds_auc_exact", "add_auc_exact", "rot_median_deg", "rot_over_90")


#: The metric keys of ``per_object_table`` rows and their column labels (percent).
METRIC_KEYS = ("adds_auc", "add_auc", "add_s_auc", "add_01d", "add_s_01d")
METRIC_LABELS = {"adds_auc": "ADD-S AUC", "add_auc": "ADD AUC", "add_s_auc": "ADD(S) AUC", "add_01d": "ADD-0.1d",
                 "add_s_01d": "ADD(S)-0.1d"}


def format_table(rows: list[dict]) -> str:
    """Rows of ``per_object_table`` -> a Markdown table (percent, two decimals; symmetric objects starred: their
    ADD(S) columns use ADD-S)."""
    lines = ["| object | n | " + " | ".join(METRIC_LABELS[k] for k in METRIC_KEYS) + " |",
             "|---|---:|" + "---:|" * len(METRIC_KEYS)]
    for r in rows:
        name = f"{r['obj_id']}{'*' if r['symmetric'] else ''}"
        lines.append(f"| {name} | {r['n']} | " + " | ".join(f"{r[k]:.2f}" for k in METRIC_KEYS) + " |")
    return "\n".join(lines)
