"""Pose from predicted matches: batched RANSAC-Umeyama per support view, best view, optional ICP, pose errors."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from trainer.data.batch import Episode
from trainer.eval.metrics import add, adds
from trainer.eval.settings import (
    EvalSettings,
)
from trainer.geometry.pose import correspondences_from_matches, icp_point_to_point, ransac_umeyama, select_best_view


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


