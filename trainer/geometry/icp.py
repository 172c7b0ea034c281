"""Point-to-point ICP (the query moves), batched over views, for the optional +ICP refinement."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from trainer.geometry.umeyama import (
    umeyama,
)


# ----------------------------------------------------------------------------------------------------------- ICP
class IcpResult(NamedTuple):
    """R: (*, 3, 3), t: (*, 3) refined ``T_cam_obj``; num_pairs: (*,) int64 query points with a partner within
    ``max_dist`` under the final pose; rmse: (*,) over those pairs (``inf`` where none); iters: iterations run."""

    R: Tensor
    t: Tensor
    num_pairs: Tensor
    rmse: Tensor
    iters: int


def _nearest(q: Tensor, p: Tensor, p_mask: Tensor | None, chunk: int) -> tuple[Tensor, Tensor]:
    """For each of q (B, N, 3) its nearest valid point of p (B, M, 3) -> (dist (B, N), index (B, N)), chunked.

    The search ranks by ``|p|^2 - 2 q.p`` (one batched matmul per chunk, the ``cdist`` "mm" trick, ``|q|^2`` being
    constant per row), then the distance to the chosen point is recomputed exactly. Both sets are object-frame
    (object-sized coordinates), so the expansion does not lose float32 precision that matters.
    """
    if p_mask is not None:  # masked points may hold NaN: zero them, then price them out with +inf
        p = torch.where(p_mask[..., None], p, torch.zeros((), dtype=p.dtype, device=p.device))
    p2 = p.square().sum(-1)  # (B, M)
    if p_mask is not None:
        p2 = torch.where(p_mask, p2, torch.full_like(p2, math.inf))
    idxs = []
    for n0 in range(0, q.shape[1], chunk):
        score = torch.baddbmm(p2[:, None, :], q[:, n0:n0 + chunk], p.transpose(1, 2), alpha=-2.0)  # (B, n, M)
        idxs.append(score.argmin(dim=-1))
    idx = torch.cat(idxs, 1)  # (B, N)
    nearest = torch.gather(p, 1, idx[..., None].expand(*idx.shape, 3))
    dist = (q - nearest).norm(dim=-1)
    if p_mask is not None:
        dist = torch.where(p_mask.any(-1, keepdim=True), dist, torch.full_like(dist, math.inf))
    return dist, idx


def icp_point_to_point(
    src_points: Tensor,
    dst_points: Tensor,
    R0: Tensor,
    t0: Tensor,
    iters: int = 30,
    max_dist: float = 0.01,
    *,
    src_mask: Tensor | None = None,
    dst_mask: Tensor | None = None,
    tol: float = 1e-7,
    chunk: int = 2048,
) -> IcpResult:
    """Point-to-point ICP (Besl & McKay 1992) refining ``T_cam_obj``, batched, nearest neighbours by ``torch.cdist``.

    Which set moves: the QUERY points. Each iteration maps every query point into the object frame with the
    inverse of the current pose, ``R^T (q - t)``, pairs it with its nearest support point (the support points stay
    fixed in the object frame; a query point farther than ``max_dist`` from all of them, e.g. background, gets no
    partner), and re-solves the pose support -> query on those pairs by Umeyama. Pairing each *query* point (not
    each support point) suits a partial, cluttered query against a support cloud that covers more of the object.

    Args:
        src_points: (*, M, 3) support points, object frame. dst_points: (*, N, 3) query points, camera frame.
        R0: (*, 3, 3), t0: (*, 3) initial ``T_cam_obj`` (e.g. from ``ransac_umeyama``).
        iters: maximum iterations. max_dist: pairing distance, metres.
        src_mask: optional (*, M) bool; dst_mask: optional (*, N) bool (False = padding).
        tol: stop when no element's pose moves more than this (max abs change of R entries and of t in metres).
        chunk: query points per ``cdist`` block.

    Returns:
        ``IcpResult``; an element whose pairs become degenerate keeps its previous pose.
    """
    if src_points.shape[-1] != 3 or dst_points.shape[-1] != 3 or src_points.shape[:-2] != dst_points.shape[:-2]:
        raise ValueError(f"icp_point_to_point: need (*, M, 3) and (*, N, 3) with equal batch shapes, got "
                         f"{tuple(src_points.shape)}, {tuple(dst_points.shape)}")
    batch, M, N = src_points.shape[:-2], src_points.shape[-2], dst_points.shape[-2]
    src = src_points.reshape(-1, M, 3)
    dst = dst_points.reshape(-1, N, 3)
    B, device, dtype = src.shape[0], src.device, src.dtype
    sm = None if src_mask is None else src_mask.reshape(B, M).to(device=device, dtype=torch.bool)
    if dst_mask is None:
        dm = torch.ones((B, N), dtype=torch.bool, device=device)
    else:
        dm = dst_mask.reshape(B, N).to(device=device, dtype=torch.bool)
    R = R0.reshape(B, 3, 3).to(dtype)
    t = t0.reshape(B, 3).to(dtype)

    def pairs(R: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        q_obj = (dst - t[:, None, :]) @ R  # (B, N, 3): rows of R^T (q - t)
        dist, nn = _nearest(q_obj, src, sm, chunk)
        ok = dm & (dist < max_dist)
        return nn, ok, dist

    done = 0
    for _ in range(int(iters)):
        nn, ok, _ = pairs(R, t)
        matched = torch.gather(src, 1, nn[..., None].expand(B, N, 3))  # (B, N, 3) support partner of each query pt
        fit = umeyama(matched, dst, weights=ok)
        R_new = torch.where(fit.valid[:, None, None], fit.R, R)
        t_new = torch.where(fit.valid[:, None], fit.t, t)
        delta = torch.maximum((R_new - R).abs().amax(dim=(-1, -2)), (t_new - t).abs().amax(-1))
        R, t = R_new, t_new
        done += 1
        if bool((delta <= tol).all()):
            break
    _, ok, dist = pairs(R, t)
    num = ok.sum(-1)
    rmse = torch.where(
        num > 0,
        (torch.where(ok, dist.square(), torch.zeros((), dtype=dtype, device=device)).sum(-1)
         / num.clamp_min(1).to(dtype)).sqrt(),
        torch.full((B,), math.inf, dtype=dtype, device=device),
    )
    return IcpResult(R.reshape(batch + (3, 3)), t.reshape(batch + (3,)), num.reshape(batch), rmse.reshape(batch), done)
