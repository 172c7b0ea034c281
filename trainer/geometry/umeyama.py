"""Weighted Umeyama (least-squares rigid or similarity transform between point sets, reflection-safe), batched,
and the shape checks the pose solvers share."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor


# ------------------------------------------------------------------------------------------------------- helpers
def _check_points(name: str, src: Tensor, dst: Tensor) -> None:
    if src.ndim < 2 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise ValueError(f"{name}: need src and dst of equal shape (*, N, 3), got {tuple(src.shape)}, "
                         f"{tuple(dst.shape)}")
    if not src.is_floating_point() or src.dtype != dst.dtype:
        raise ValueError(f"{name}: need floating point src and dst of one dtype, got {src.dtype}, {dst.dtype}")


def _rel_eps(dtype: torch.dtype) -> float:
    """Relative tolerance for rank tests: sqrt(machine eps) (float32: 3.5e-4, float64: 1.5e-8)."""
    return math.sqrt(torch.finfo(dtype).eps)


def _det3(M: Tensor) -> Tensor:
    """(*, 3, 3) -> (*,) determinant by the triple product (cheaper than an LU for many tiny matrices)."""
    return (torch.linalg.cross(M[..., 0, :], M[..., 1, :], dim=-1) * M[..., 2, :]).sum(-1)


def _eye_like(x: Tensor, batch: tuple[int, ...]) -> Tensor:
    return torch.eye(3, dtype=x.dtype, device=x.device).expand(*batch, 3, 3).clone()


# ------------------------------------------------------------------------------------------------------- Umeyama
class UmeyamaResult(NamedTuple):
    """Similarity ``dst ≈ s R src + t``. Unpacks as ``R, t, s, valid = umeyama(...)``.

    R: (*, 3, 3) proper rotation (det +1). t: (*, 3). s: (*,) scale (1 unless ``with_scale``).
    valid: (*,) bool, False where the input was degenerate; there R = I, s = 1 and t is the shift of the weighted
    centroids (0 when every weight is 0): finite values, never NaN.
    """

    R: Tensor
    t: Tensor
    s: Tensor
    valid: Tensor


def umeyama(
    src: Tensor, dst: Tensor, weights: Tensor | None = None, with_scale: bool = False
) -> UmeyamaResult:
    """Weighted least-squares similarity (Umeyama 1991, "Least-squares estimation of transformation parameters
    between two point patterns", eqs. 34-42; Kabsch when ``with_scale=False``), batched.

    Minimises ``sum_i w_i ||dst_i - (s R src_i + t)||^2`` over proper rotations R (the ``diag(1, 1, d)`` of eq. 39
    with ``d = sign(det U det V)`` rules out reflections, also for planar and mirrored configurations).

    Args:
        src: (*, N, 3) source points (here: support points, object frame).
        dst: (*, N, 3) destination points (here: matched query points, camera frame), same dtype and device.
        weights: optional (*, N) non-negative weights or a bool mask; 0 removes a point (padding, outliers).
            Negative weights are clamped to 0. Default: all ones.
        with_scale: also estimate the scale s (eq. 42); otherwise s = 1.

    Returns:
        ``UmeyamaResult(R (*, 3, 3), t (*, 3), s (*,), valid (*,))``. ``valid`` is False when fewer than 3 points
        have positive weight, or when the weighted cross-covariance has rank < 2 (all points collinear or
        coincident in src or dst: the rotation about that line is undetermined); see ``UmeyamaResult``.
    """
    _check_points("umeyama", src, dst)
    batch = src.shape[:-2]
    tiny = torch.finfo(src.dtype).tiny
    if weights is None:
        count = torch.full(batch, src.shape[-2], dtype=torch.long, device=src.device)
        wn = torch.full(src.shape[:-1], 1.0 / max(1, src.shape[-2]), dtype=src.dtype, device=src.device)
    else:
        if weights.shape != src.shape[:-1]:
            raise ValueError(f"umeyama: weights must be (*, N) = {tuple(src.shape[:-1])}, got {tuple(weights.shape)}")
        w = weights.to(src.dtype).clamp_min(0.0)
        # Zero-weight points may hold anything (padding, NaN): zero them so they cannot leak through 0 * NaN.
        keep = w > 0
        zero = torch.zeros((), dtype=src.dtype, device=src.device)
        src = torch.where(keep[..., None], src, zero)
        dst = torch.where(keep[..., None], dst, zero)
        count = keep.sum(-1)  # (*,)
        wn = w / w.sum(-1, keepdim=True).clamp_min(tiny)  # (*, N) normalised weights
    mu_s = (wn[..., None, :] @ src)[..., 0, :]  # (*, 3)
    mu_d = (wn[..., None, :] @ dst)[..., 0, :]
    xs = src - mu_s[..., None, :]  # (*, N, 3)
    yd = dst - mu_d[..., None, :]
    # Cross-covariance Sigma_xy = sum_i w_i (y_i - mu_y)(x_i - mu_x)^T (Umeyama eq. 38), (*, 3, 3).
    Sigma = (yd * wn[..., None]).transpose(-1, -2) @ xs
    U, S, Vh = torch.linalg.svd(Sigma)  # (*, 3, 3), (*, 3), (*, 3, 3)
    d = torch.sign(_det3(U) * _det3(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1)  # (*, 3) diagonal of eq. 39's S
    R = (U * D[..., None, :]) @ Vh  # U diag(D) V^T
    var_s = (wn * xs.square().sum(-1)).sum(-1)  # (*,) sigma_x^2 (eq. 36)
    if with_scale:
        s = (S * D).sum(-1) / var_s.clamp_min(tiny)  # eq. 42: tr(D S) / sigma_x^2
    else:
        s = torch.ones_like(var_s)
    t = mu_d - s[..., None] * (R @ mu_s[..., None])[..., 0]  # eq. 41
    # Degeneracy: rank(Sigma) < 2. The absolute floor is relative to the points' raw magnitude, where rounding
    # leaves centred coordinates ~eps * |p| even for coincident points.
    ms = ((wn * src.square().sum(-1)).sum(-1) * (wn * dst.square().sum(-1)).sum(-1)).sqrt()  # (*,)
    eps = torch.finfo(src.dtype).eps
    valid = (
        (count >= 3)
        & (S[..., 1] > _rel_eps(src.dtype) * S[..., 0])
        & (S[..., 0] > 16 * eps * ms)
        & torch.isfinite(S).all(-1)
        & torch.isfinite(mu_s).all(-1)
        & torch.isfinite(mu_d).all(-1)
        & torch.isfinite(s)
    )
    eye = _eye_like(src, batch)
    R = torch.where(valid[..., None, None], R, eye)
    s = torch.where(valid, s, torch.ones_like(s))
    t = torch.where(valid[..., None], t, mu_d - mu_s)
    return UmeyamaResult(R, t, s, valid)


