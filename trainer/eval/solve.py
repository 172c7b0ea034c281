"""Pose from predicted matches: batched RANSAC-Umeyama per support view, best view, optional ICP, pose errors."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from trainer.data.batch import Episode
from trainer.eval.metrics import add, adds, rotation_error_deg, translation_error
from trainer.eval.settings import (
    EvalSettings,
)
from trainer.geometry.pose import correspondences_from_matches, icp_point_to_point, ransac_umeyama, select_best_view
from trainer.geometry.pose_result import select_by_fitness


# ------------------------------------------------------------------------------------------------------ solver
def _load_mesh(ds: Any, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(ds, "load_object_mesh"):
        V, F = ds.load_object_mesh(obj_id)[:2]
    else:
        from generator.core.meshio import load_obj

        V, F = load_obj(ds.object_mesh_path(obj_id))[:2]
    return np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64).reshape(-1, 3)


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniformly distributed over the surface of the triangle mesh ``(V, F)``: a triangle drawn with
    probability proportional to its area, a point in it from uniform barycentric coordinates (``sqrt`` rule). A
    mesh with no area (no faces, or all degenerate) gives ``n`` of its vertices (with repeats when it has fewer)."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    area = (0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
            if len(F) else np.zeros(0))
    if not len(F) or not np.isfinite(area).all() or area.sum() <= 0:
        return V[rng.choice(len(V), size=n, replace=len(V) < n)]
    f = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    a, b, c = V[F[f, 0]], V[F[f, 1]], V[F[f, 2]]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def model_surface_points(ds: Any, obj_id: int, n: int, seed: int) -> np.ndarray:
    """The metric points of an object (ADD / ADD-S, every row of an eval alike): ``n`` seeded, area-weighted samples
    of its CAD model's surface (``sample_surface``, RNG ``make_rng(seed, "model-points", obj_id)``), not its raw
    vertices (8 corners for a box). ``trainer eval`` writes them to ``model_points.npz``."""
    from generator.core.conventions import make_rng

    V, F = _load_mesh(ds, obj_id)
    return sample_surface(V, F, int(n), make_rng(int(seed), "model-points", int(obj_id)))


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
    """ADD and ADD-S (metres) on ``pts``, and the rotation (degrees) and translation (metres) errors."""
    return {"add": add(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts),
            "adds": adds(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], pts),
            "re_deg": float(rotation_error_deg(T[:3, :3], T_gt[:3, :3])),
            "te_m": float(translation_error(T[:3, 3], T_gt[:3, 3]))}
