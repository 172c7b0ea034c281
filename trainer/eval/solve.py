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
from trainer.geometry.pose_result import select_by_fitness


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


def _ransac_batch(batch: Episode, matches: list[torch.Tensor], diameter: float, cfg: EvalSettings,
                  gen: torch.Generator) -> list[list[tuple[np.ndarray, dict[str, Any]]]]:
    """B queries of one object, G match sets each (e.g. the method's and the ground-truth oracle's), all in ONE
    batched RANSAC call over ``B * G * k`` views; per query and set the best view wins (no refinement). With
    ``cfg.views == "pooled"`` the k views' matches form one set per query (``info["view"]`` is then -1).

    Args:
        matches: G tensors (B, k, N) int64 (-1 = none). diameter: the object's (scales ``cfg.ransac_threshold``).

    Returns:
        ``out[g][b] = (T (4, 4), info)``.
    """
    B, k, N, _ = batch.support_points.shape
    G = len(matches)
    sp = batch.support_points.double()[:, None].expand(B, G, k, N, 3)  # object frame
    qp = batch.query_points.double()[:, None].expand(B, G, N, 3)  # camera frame
    sv = batch.support_valid[:, None].expand(B, G, k, N)
    src, dst, mask = correspondences_from_matches(sp, qp, torch.stack([m.cpu() for m in matches], 1), sv)
    if cfg.views == "pooled":  # one correspondence set per query and match set: (B, G, 1, k * N)
        src, dst, mask = src.reshape(B, G, 1, k * N, 3), dst.reshape(B, G, 1, k * N, 3), mask.reshape(B, G, 1, k * N)
    elif cfg.views != "best":
        raise ValueError(f"views must be 'best' or 'pooled', got {cfg.views!r}")
    res = ransac_umeyama(src, dst, mask, iters=cfg.ransac_iters, threshold=cfg.ransac_threshold * diameter,
                         generator=gen)  # (B, G, k)
    if cfg.select == "fitness" and cfg.views == "best":
        model = batch.support_points.double().reshape(B, 1, k * N, 3).expand(B, G, k * N, 3)
        model_ok = batch.support_valid.reshape(B, 1, k * N).expand(B, G, k * N)
        best, pose = select_by_fitness(res, model, model_ok, qp, batch.query_valid[:, None].expand(B, G, N),
                                       cfg.ransac_threshold * diameter)
    elif cfg.select in ("loss", "fitness"):
        best, pose = select_best_view(res)  # (B, G)
    else:
        raise ValueError(f"select must be 'loss' or 'fitness', got {cfg.select!r}")
    R, t = pose.R.cpu().numpy(), pose.t.cpu().numpy()
    out: list[list[tuple[np.ndarray, dict[str, Any]]]] = [[] for _ in range(G)]
    for g in range(G):
        for b in range(B):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[b, g], t[b, g]
            info = {"view": int(best[b, g]) if cfg.views == "best" else -1, "inliers": int(pose.num_inliers[b, g]),
                    "score": float(pose.inlier_ratio[b, g]), "valid": bool(pose.valid[b, g])}
            out[g].append((T, info))
    return out


def _ransac(batch: Episode, s2q: torch.Tensor, diameter: float, cfg: EvalSettings,
            gen: torch.Generator) -> tuple[np.ndarray, dict[str, Any]]:
    """Matches (1, k, N) of a one-query batch -> pose (4, 4) via batched RANSAC over the k views (``_ransac_batch``)."""
    return _ransac_batch(batch, [s2q], diameter, cfg, gen)[0][0]


def _icp_refine(batch: Episode, T: np.ndarray, diameter: float, cfg: EvalSettings,
                query_mask: torch.Tensor | None = None, b: int = 0) -> np.ndarray:
    """Point-to-point ICP from the support points to the query points of episode ``b``, starting at ``T``."""
    sp = batch.support_points[b].double()
    qp = batch.query_points[b].double()
    qm = batch.query_valid[b] if query_mask is None else query_mask
    icp = icp_point_to_point(sp.reshape(-1, 3), qp, torch.as_tensor(T[:3, :3], dtype=sp.dtype),
                             torch.as_tensor(T[:3, 3], dtype=sp.dtype), max_dist=cfg.icp_max_dist * diameter,
                             src_mask=batch.support_valid[b].reshape(-1), dst_mask=qm)
    out = np.eye(4)
    out[:3, :3] = icp.R.cpu().numpy()
    out[:3, 3] = icp.t.cpu().numpy()
    return out


def _solve(batch: Episode, s2q: torch.Tensor, diameter: float, cfg: EvalSettings, gen: torch.Generator,
           query_mask: torch.Tensor | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """RANSAC pose, refined by ICP when ``cfg.icp`` (``predict``; ``evaluate`` keeps the two apart)."""
    T, info = _ransac(batch, s2q, diameter, cfg, gen)
    if cfg.icp:
        T = _icp_refine(batch, T, diameter, cfg, query_mask)
    return T, info


def _errors(T: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> dict[str, float]:
    return {"add": add(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts),
            "adds": adds(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts)}


