"""Pose recovery from 3D-3D correspondences: weighted Umeyama, batched RANSAC, best-view selection, ICP.

FS6D (He et al., CVPR 2022, §3.3.5) turns the dense matches between the query and each of its k support views into
a pose with "the Umeyama algorithm within RANSAC", one pose per support view, and keeps the view whose pose has the
minimum alignment loss. This module does exactly that in torch, batched so that all k views (and all RANSAC
hypotheses of all views) are solved by one batched SVD, on whatever device the inputs live on.

Conventions (``generator.core.conventions``): a pose is ``T_cam_obj``, ``p_cam = R p_obj + t``, metres. Here the
*source* points are support points in the OBJECT frame and the *destination* points are the matched query points in
the query's CAMERA frame, so every solver returns the query's ``T_cam_obj`` directly.

Shapes follow kornia's docstring style; ``*`` is any number of leading batch dimensions (e.g. ``(K,)`` for the K
support views of one query, ``(Q, K)`` for Q queries), N the number of correspondences (padded: a mask or zero
weights say which are real).

Randomness: RANSAC draws its minimal sets from an explicit ``torch.Generator`` (never the global RNG). The draw is one
``torch.rand((B, H, 3), dtype=float64)`` on the generator's device, moved to the inputs' device, so a CPU generator
gives the same hypotheses on the CPU and on a GPU, and view ``b`` of a batch uses draws ``[3 H b, 3 H (b + 1))`` of
the stream (the tests rely on that to check batched == looped).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "IcpResult",
    "PoseResult",
    "UmeyamaResult",
    "correspondences_from_matches",
    "icp_point_to_point",
    "ransac_umeyama",
    "select_best_view",
    "umeyama",
]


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


# -------------------------------------------------------------------------------------------------------- RANSAC
@dataclass
class PoseResult:
    """Per-view pose from ``ransac_umeyama`` (``*`` = its batch shape, N = correspondences per view).

    Fields:
        R: (*, 3, 3) rotation of ``T_cam_obj``. t: (*, 3) translation, metres.
        num_inliers: (*,) int64, correspondences with residual < ``threshold`` under (R, t).
        num_valid: (*,) int64, real (unmasked) correspondences of the view.
        inlier_ratio: (*,) ``num_inliers / num_valid`` (0 where a view has none).
        residual: (*,) mean ``||dst - (R src + t)||`` over the inliers, metres (``inf`` where there are none).
        valid: (*,) bool, a non-degenerate hypothesis was found and ``num_inliers >= min_inliers``.
        inlier_mask: (*, N) bool.
        threshold: the inlier threshold used, metres.
    """

    R: Tensor
    t: Tensor
    num_inliers: Tensor
    num_valid: Tensor
    inlier_ratio: Tensor
    residual: Tensor
    valid: Tensor
    inlier_mask: Tensor
    threshold: float

    @property
    def T_cam_obj(self) -> Tensor:
        """(*, 4, 4) homogeneous pose."""
        T = torch.zeros(self.R.shape[:-2] + (4, 4), dtype=self.R.dtype, device=self.R.device)
        T[..., :3, :3] = self.R
        T[..., :3, 3] = self.t
        T[..., 3, 3] = 1.0
        return T

    def alignment_loss(self) -> Tensor:
        """(*,) the best-view criterion of ``select_best_view``: the mean *truncated* residual over all real
        correspondences, ``(1 / n_valid) sum_i min(r_i, threshold)``.

        Since inliers are exactly the correspondences with ``r_i < threshold``, this equals
        ``inlier_ratio * residual + (1 - inlier_ratio) * threshold``: the mean inlier residual, plus a penalty of
        one threshold per outlier (the MSAC cost of Torr & Zisserman 2000, normalised by the number of matches). A
        view with few inliers cannot win by fitting those few well. Views with no real correspondence get
        ``threshold`` (as if all were outliers).
        """
        ratio = self.inlier_ratio
        res = torch.where(self.num_inliers > 0, self.residual, torch.zeros_like(self.residual))
        return ratio * res + (1.0 - ratio) * self.threshold

    def select(self, index: Tensor) -> PoseResult:
        """Pick one view along the last batch dimension: ``index`` (*[:-1]) int64 -> a result of batch shape *[:-1]."""
        def take(x: Tensor) -> Tensor:
            extra = x.ndim - index.ndim - 1
            idx = index.reshape(index.shape + (1,) + (1,) * extra).expand(index.shape + (1,) + x.shape[index.ndim + 1:])
            return torch.gather(x, index.ndim, idx).squeeze(index.ndim)

        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "threshold"}
        return PoseResult(**{k: take(v) for k, v in fields.items()}, threshold=self.threshold)

    def to(self, device: torch.device | str) -> PoseResult:
        names = [f.name for f in dataclasses.fields(self) if f.name != "threshold"]
        return dataclasses.replace(self, **{k: getattr(self, k).to(device) for k in names})


def _sample_minimal_sets(n_valid: Tensor, hypotheses: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """(B,) counts -> (B, H, 3) int64 *ranks* in [0, n_b), three distinct ranks per hypothesis (uniform 3-subsets).

    Sampling without replacement by index shifting: draw ``a`` in [0, n), ``b`` in [0, n - 1), ``c`` in [0, n - 2)
    and skip the already drawn ranks in increasing order. Views with n < 3 get ranks clamped into range (their
    hypotheses are flagged invalid by the caller).
    """
    B = n_valid.shape[0]
    u = torch.rand((B, hypotheses, 3), generator=generator, dtype=torch.float64, device=generator.device).to(device)
    n = n_valid.to(device=device, dtype=torch.float64)[:, None]  # (B, 1)
    top = (n_valid.to(device)[:, None] - 1).clamp_min(0)  # (B, 1) highest legal rank
    a = torch.minimum(torch.floor(u[..., 0] * n).long(), top)
    b = torch.minimum(torch.floor(u[..., 1] * (n - 1).clamp_min(0)).long(), (top - 1).clamp_min(0))
    c = torch.minimum(torch.floor(u[..., 2] * (n - 2).clamp_min(0)).long(), (top - 2).clamp_min(0))
    b = b + (b >= a).long()
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    c = c + (c >= lo).long()
    c = c + (c >= hi).long()
    return torch.stack([a, b, c], dim=-1).clamp_max(top[..., None])


def _residual_features(src: Tensor, dst: Tensor) -> Tensor:
    """(B, N, 3) x2 -> (B, N, 17) point features F such that ``|d - R s - t|^2 = G(R, t) . F`` (see ``_hyp_coeffs``)."""
    outer = (dst[..., :, None] * src[..., None, :]).flatten(-2)  # (B, N, 9): d_i s_j
    sq = (dst.square().sum(-1) + src.square().sum(-1))[..., None]  # (B, N, 1)
    one = torch.ones_like(sq)
    return torch.cat([outer, src, dst, one, sq], dim=-1)


def _hyp_coeffs(R: Tensor, t: Tensor) -> Tensor:
    """(B, H, 3, 3), (B, H, 3) -> (B, H, 17) coefficients G.

    ``|d - R s - t|^2 = |d|^2 + |s|^2 + |t|^2 - 2 sum_ij R_ij d_i s_j - 2 d.t + 2 s.(R^T t)`` (R orthonormal), so
    scoring every hypothesis on every correspondence is one batched matmul (B, H, 17) @ (B, 17, N).
    """
    Rt_t = (R.transpose(-1, -2) @ t[..., None])[..., 0]  # (B, H, 3)
    tt = t.square().sum(-1, keepdim=True)  # (B, H, 1)
    return torch.cat([-2.0 * R.flatten(-2), 2.0 * Rt_t, -2.0 * t, tt, torch.ones_like(tt)], dim=-1)


def _residuals(R: Tensor, t: Tensor, src: Tensor, dst: Tensor) -> Tensor:
    """(B, 3, 3), (B, 3), (B, N, 3) x2 -> (B, N) exact distances ``||dst - (R src + t)||``."""
    return (dst - (src @ R.transpose(-1, -2) + t[:, None, :])).norm(dim=-1)


def ransac_umeyama(
    src: Tensor,
    dst: Tensor,
    mask: Tensor | None = None,
    *,
    iters: int = 1000,
    threshold: float = 0.01,
    min_inliers: int = 3,
    generator: torch.Generator | None = None,
    refit_iters: int = 2,
    max_chunk_elems: int | None = None,
) -> PoseResult:
    """RANSAC over 3D-3D correspondences with minimal 3-point Umeyama, batched over views AND hypotheses.

    For all B views at once: draw ``iters`` minimal sets per view (one tensor op), solve all B x iters rigid
    transforms with one batched SVD (``umeyama``), count inliers (residual < ``threshold``) of every hypothesis on
    every correspondence (one batched matmul per chunk, see ``_hyp_coeffs``), keep per view the hypothesis with the
    most inliers (ties: the smaller sum of squared inlier residuals), then refit it on its inliers by weighted
    Umeyama and re-collect inliers, ``refit_iters`` times.

    Args:
        src: (*, N, 3) support points, object frame. dst: (*, N, 3) the matched query points, camera frame.
        mask: optional (*, N) bool, False = no correspondence (padding; views may have different match counts).
        iters: hypotheses per view (no early stopping: every view gets exactly ``iters``).
        threshold: inlier distance, metres.
        min_inliers: a view's result is ``valid`` only with at least this many inliers.
        generator: ``torch.Generator`` for the minimal sets (on any device; see the module docstring). Default: a
            fresh CPU generator seeded with 0, so results are deterministic, never drawn from the global RNG.
        refit_iters: inlier refits after the hypothesis search (0 = return the best minimal-set pose).
        max_chunk_elems: at most this many (view, hypothesis, correspondence) residuals are held at once
            (default: 2^20 on the CPU, where cache-sized blocks are fastest; 2^24 on a GPU).

    Returns:
        ``PoseResult`` with batch shape ``*`` (see its docstring). Views with fewer than 3 real correspondences or
        only degenerate samples get R = I, t = centroid shift and ``valid = False``.
    """
    _check_points("ransac_umeyama", src, dst)
    if iters < 1:
        raise ValueError(f"ransac_umeyama: iters must be >= 1, got {iters}")
    batch, N, device, dtype = src.shape[:-2], src.shape[-2], src.device, src.dtype
    src = src.reshape(-1, N, 3)
    dst = dst.reshape(-1, N, 3)
    B = src.shape[0]
    if mask is None:
        mask = torch.ones((B, N), dtype=torch.bool, device=device)
    else:
        if mask.shape != batch + (N,):
            raise ValueError(f"ransac_umeyama: mask must be (*, N) = {tuple(batch + (N,))}, got {tuple(mask.shape)}")
        mask = mask.reshape(B, N).to(device=device, dtype=torch.bool)
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    zero = torch.zeros((), dtype=dtype, device=device)
    src = torch.where(mask[..., None], src, zero)
    dst = torch.where(mask[..., None], dst, zero)
    n_valid = mask.sum(-1)  # (B,)
    # Centre both sets (masked means) so the expanded residual of _hyp_coeffs does not cancel catastrophically in
    # float32: coordinates become object-sized instead of camera-distance-sized.
    cnt = n_valid.clamp_min(1).to(dtype)[:, None]
    c_s = src.sum(1) / cnt  # (B, 3)
    c_d = dst.sum(1) / cnt
    src0 = torch.where(mask[..., None], src - c_s[:, None], zero)  # (B, N, 3)
    dst0 = torch.where(mask[..., None], dst - c_d[:, None], zero)

    # 1. Minimal sets for all views and hypotheses: ranks among each view's valid points -> point indices.
    H = int(iters)
    ranks = _sample_minimal_sets(n_valid, H, generator, device)  # (B, H, 3)
    order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)  # (B, N): valid indices first, ascending
    idx = torch.gather(order, 1, ranks.reshape(B, H * 3)).reshape(B, H, 3)
    bidx = torch.arange(B, device=device)[:, None, None]
    # 2. One batched SVD for all B x H hypotheses.
    hyp = umeyama(src0[bidx, idx], dst0[bidx, idx])  # R (B, H, 3, 3), t (B, H, 3), valid (B, H)
    hyp_ok = hyp.valid & (n_valid >= 3)[:, None]
    # 3. Score all hypotheses on all correspondences, chunked over H.
    thr2 = float(threshold) ** 2
    feats = _residual_features(src0, dst0)  # (B, N, 17)
    # Padding: its features are 0 but for the last one, which adds a constant > thr^2 to every hypothesis'
    # residual, so padded correspondences are never inliers (no mask op in the hot loop).
    feats[..., -1] = torch.where(mask, feats[..., -1], torch.full_like(feats[..., -1], 4.0 * thr2 + 1.0))
    feats = feats.transpose(1, 2).contiguous()  # (B, 17, N)
    if max_chunk_elems is None:
        max_chunk_elems = 1 << 20 if device.type == "cpu" else 1 << 24
    h_chunk = max(1, min(H, max_chunk_elems // max(1, B * N)))
    best_score = torch.full((B,), -1.0, dtype=torch.float64, device=device)
    best_idx = torch.zeros((B,), dtype=torch.long, device=device)
    for h0 in range(0, H, h_chunk):
        h1 = min(H, h0 + h_chunk)
        r2 = _hyp_coeffs(hyp.R[:, h0:h1], hyp.t[:, h0:h1]) @ feats  # (B, h, N) squared residuals
        r2 = r2.clamp_max_(thr2)  # min(r_i^2, thr^2)
        trunc = r2.sum(-1).to(torch.float64)  # (B, h) truncated cost (MSAC)
        # Inlier count = #{r_i^2 < thr^2} = -sum sign(min(r_i^2, thr^2) - thr^2), in place: cheaper than a compare
        # and a bool reduction, and no new (B, h, N) buffer.
        count = -r2.sub_(thr2).sign_().sum(-1).to(torch.float64)  # (B, h)
        # Lexicographic (count, -trunc): among equal counts a lower truncated cost is a lower inlier SSE, and
        # trunc / thr2 <= N keeps the tie-break term below 1.
        score = count - trunc / thr2 / (N + 1)
        score = torch.where(hyp_ok[:, h0:h1], score, torch.full_like(score, -1.0))
        s_max, s_arg = score.max(dim=1)
        better = s_max > best_score  # strict: the earliest hypothesis wins ties (deterministic)
        best_score = torch.where(better, s_max, best_score)
        best_idx = torch.where(better, s_arg + h0, best_idx)
    found = best_score >= 0  # (B,) some non-degenerate hypothesis exists
    ar = torch.arange(B, device=device)
    R = torch.where(found[:, None, None], hyp.R[ar, best_idx], _eye_like(src, (B,)))
    t = torch.where(found[:, None], hyp.t[ar, best_idx], torch.zeros_like(c_s))

    # 4. Refit on the inliers (weighted Umeyama), re-collecting the inliers after each refit.
    res = _residuals(R, t, src0, dst0)
    inl = (res < threshold) & mask
    for _ in range(max(0, int(refit_iters))):
        fit = umeyama(src0, dst0, weights=inl)
        res_new = _residuals(fit.R, fit.t, src0, dst0)
        inl_new = (res_new < threshold) & mask
        # Always keep a valid least-squares refit: it is what averages the noise out. (Keeping it only when it does
        # not lose a single inlier would often keep the noisy minimal-set pose over one boundary point.)
        take = found & fit.valid & (inl_new.sum(-1) >= 3)
        R = torch.where(take[:, None, None], fit.R, R)
        t = torch.where(take[:, None], fit.t, t)
        res = torch.where(take[:, None], res_new, res)
        inl = torch.where(take[:, None], inl_new, inl)

    # 5. Statistics, and back from the centred frames: dst - c_d = R (src - c_s) + t0  =>  t = t0 + c_d - R c_s.
    num = inl.sum(-1)
    ratio = num.to(dtype) / n_valid.clamp_min(1).to(dtype)
    mean_res = torch.where(
        num > 0,
        torch.where(inl, res, zero).sum(-1) / num.clamp_min(1).to(dtype),
        torch.full_like(ratio, math.inf),
    )
    t_full = t + c_d - (R @ c_s[..., None])[..., 0]
    return PoseResult(
        R=R.reshape(batch + (3, 3)),
        t=t_full.reshape(batch + (3,)),
        num_inliers=num.reshape(batch),
        num_valid=n_valid.reshape(batch),
        inlier_ratio=ratio.reshape(batch),
        residual=mean_res.reshape(batch),
        valid=(found & (num >= min_inliers)).reshape(batch),
        inlier_mask=inl.reshape(batch + (N,)),
        threshold=float(threshold),
    )


def select_best_view(results: PoseResult) -> tuple[Tensor, PoseResult]:
    """FS6D §3.3.5: of the k poses of a query (one per support view), keep the one with the minimum alignment loss.

    The loss is ``PoseResult.alignment_loss()``, the mean truncated residual over the view's correspondences
    (``inlier_ratio * mean_inlier_residual + (1 - inlier_ratio) * threshold``). Views whose result is not ``valid``
    (degenerate, or fewer than ``min_inliers`` inliers) rank after every valid view; among invalid views the loss
    still orders them (so a query whose views are all invalid still gets its least-bad pose, flagged invalid).
    Ties go to the lowest view index.

    Args:
        results: ``PoseResult`` of batch shape (*, K): the last batch dimension indexes the support views.

    Returns:
        ``(best (*,) int64 view index, PoseResult of batch shape (*,))``.
    """
    if results.R.ndim < 3:
        raise ValueError("select_best_view: results need a view dimension, batch shape (*, K)")
    loss = results.alignment_loss()  # (*, K), each in [0, threshold]
    penalty = 2.0 * results.threshold + 1.0
    loss = torch.where(results.valid, loss, loss + penalty)
    best = loss.argmin(dim=-1)  # first minimum on ties
    return best, results.select(best)


def correspondences_from_matches(
    support_points: Tensor, query_points: Tensor, match_s2q: Tensor, support_valid: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Dense matches (``trainer.geometry.correspondence`` layout) -> padded correspondence sets for ``ransac_umeyama``.

    Args:
        support_points: (*, K, N_s, 3) object frame. query_points: (*, N_q, 3) camera frame.
        match_s2q: (*, K, N_s) int64, query index matched to each support point, -1 = none.
        support_valid: optional (*, K, N_s) bool.

    Returns:
        ``src (*, K, N_s, 3)``, ``dst (*, K, N_s, 3)`` (the matched query point, 0 where unmatched) and
        ``mask (*, K, N_s)`` bool.
    """
    mask = match_s2q >= 0
    if support_valid is not None:
        mask = mask & support_valid
    K = support_points.shape[-3]
    q = query_points[..., None, :, :].expand(*query_points.shape[:-2], K, *query_points.shape[-2:])  # (*, K, N_q, 3)
    j = match_s2q.clamp_min(0)[..., None].expand(*match_s2q.shape, 3)
    dst = torch.gather(q, -2, j)
    dst = torch.where(mask[..., None], dst, torch.zeros((), dtype=dst.dtype, device=dst.device))
    return support_points, dst, mask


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
