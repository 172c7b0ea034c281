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
``torch.rand((B, H, 3), dtype=float64)`` on the generator's device (H = ``max_iterations``, drawn whether or not a
view stops early), moved to the inputs' device, so a CPU generator gives the same hypotheses on the CPU and on a
GPU, and view ``b`` of a batch uses draws ``[3 H b, 3 H (b + 1))`` of the stream (the tests rely on that to check
batched == looped).

Precision: RANSAC hypotheses are solved and scored in float32 (also for float64 inputs: the 3-point poses only pick
the inliers), the final inlier refit runs in float64, and results come back in the inputs' dtype.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from trainer.geometry.icp import IcpResult, icp_point_to_point  # noqa: F401 (part of this module's API)
from trainer.geometry.pose_result import PoseResult, select_best_view  # noqa: F401 (part of this module's API)
from trainer.geometry.threads import free_cpu_threads, torch_threads  # noqa: F401 (part of this module's API)
from trainer.geometry.umeyama import (  # noqa: F401 (part of this module's API)
    UmeyamaResult,
    _check_points,
    _eye_like,
    umeyama,
)

__all__ = [
    "IcpResult",
    "PoseResult",
    "UmeyamaResult",
    "correspondences_from_matches",
    "free_cpu_threads",
    "icp_point_to_point",
    "ransac_iterations_needed",
    "ransac_umeyama",
    "select_best_view",
    "torch_threads",
    "umeyama",
]


# -------------------------------------------------------------------------------------------------------- RANSAC
def _sample_minimal_sets(n_valid: Tensor, hypotheses: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """(B,) counts -> (B, H, 3) int64 *ranks* in [0, n_b), three distinct ranks per hypothesis (uniform 3-subsets).

    Sampling without replacement by index shifting: draw ``a`` in [0, n), ``b`` in [0, n - 1), ``c`` in [0, n - 2)
    and skip the already drawn ranks in increasing order. Views with n < 3 get ranks clamped into range (their
    hypotheses are flagged invalid by the caller).
    """
    B = n_valid.shape[0]
    u = torch.rand((B, hypotheses, 3), generator=generator, dtype=torch.float64, device=generator.device).to(device)
    return _ranks_from_uniform(u, n_valid.to(device))


def _ranks_from_uniform(u: Tensor, n_valid: Tensor) -> Tensor:
    """(B, H, 3) uniforms in [0, 1) and (B,) counts -> (B, H, 3) int64 ranks (see ``_sample_minimal_sets``)."""
    n = n_valid.to(dtype=torch.float64)[:, None]  # (B, 1)
    top = (n_valid[:, None] - 1).clamp_min(0)  # (B, 1) highest legal rank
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


def ransac_iterations_needed(inlier_ratio: Tensor, confidence: float, sample_size: int = 3) -> Tensor:
    """The standard RANSAC bound (Fischler & Bolles 1981; Hartley & Zisserman, eq. 4.18): the number of minimal
    samples after which at least one all-inlier sample was drawn with probability ``confidence``,
    ``N = log(1 - confidence) / log(1 - w^s)`` for inlier ratio ``w`` and sample size ``s``.

    (*,) float ratios -> (*,) float64: 0 where ``w = 1``, ``inf`` where ``w = 0`` or ``confidence = 1``.
    """
    w = inlier_ratio.to(torch.float64).clamp(0.0, 1.0)
    ws = w.pow(sample_size)
    if confidence >= 1.0:
        return torch.full_like(ws, math.inf)
    need = math.log1p(-confidence) / torch.log1p(-ws.clamp_max(1.0 - 1e-16))
    need = torch.where(ws > 0, need, torch.full_like(need, math.inf))
    return torch.where(ws >= 1.0, torch.zeros_like(need), need)


def _valid_matches(src: Tensor, dst: Tensor, mask: Tensor | None, counts: Tensor | None) -> Tensor:
    """(B, N, 3) x2 + optional mask (B, N) and counts (B,) -> (B, N) bool: the real correspondences."""
    B, N = src.shape[:2]
    valid = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1)  # NaN / inf padding drops out by itself
    if mask is not None:
        mask = mask.to(src.device)
        valid &= mask if mask.dtype == torch.bool else (mask > 0)  # weights: 0, negative or NaN = no match
    if counts is not None:
        valid &= torch.arange(N, device=src.device)[None, :] < counts.to(src.device).reshape(B, 1)
    return valid


def ransac_umeyama(
    src: Tensor,
    dst: Tensor,
    mask: Tensor | None = None,
    *,
    counts: Tensor | None = None,
    max_iterations: int = 1000,
    confidence: float = 0.999,
    threshold: float = 0.01,
    min_inliers: int = 3,
    generator: torch.Generator | None = None,
    refit_iters: int = 2,
    round_size: int = 32,
    threads: int | str | None = None,
    max_chunk_elems: int | None = None,
    iters: int | None = None,
) -> PoseResult:
    """RANSAC over 3D-3D correspondences with minimal 3-point Umeyama, batched over views AND hypotheses, each view
    stopping as soon as the confidence bound on its best inlier ratio is met.

    The real correspondences of every view are first compacted to the front (width = the largest real count of
    the batch), so padding never enters the scoring. Then, in rounds of ``round_size`` hypotheses for all views
    still running at once: draw their minimal sets, solve them by one batched SVD (``umeyama``, float32), count
    the inliers (residual < ``threshold``) of every hypothesis on every real correspondence (one batched float32
    matmul per chunk, see ``_hyp_coeffs``) and keep per view the hypothesis with the most inliers (ties: the
    smaller sum of squared inlier residuals, then the earliest). A view is done once the hypotheses it has drawn
    reach ``ransac_iterations_needed(best inlier ratio, confidence)`` (s = 3); done views are masked out of the
    later rounds; the loop ends when every view is done or ``max_iterations`` is reached. Finally the winner is
    refit on its inliers by weighted Umeyama in float64, re-collecting the inliers, ``refit_iters`` times.

    Results do not depend on the batch: round boundaries are fixed (multiples of ``round_size``), a view's draws
    are its own part of the generator's stream (module docstring) and its stop depends only on its own inliers.

    Args:
        src: (*, N, 3) support points, object frame. dst: (*, N, 3) the matched query points, camera frame.
        mask: optional (*, N) bool (False = no correspondence) or weights (0, negative or NaN = none).
        counts: optional (*,) int: only the first ``counts`` correspondences of a view are real.
            Whatever the mask and counts, correspondences with a non-finite coordinate are dropped, so padding
            written as NaN needs no mask at all.
        max_iterations: the cap on hypotheses per view (``iters``: the same, the name older callers use).
        confidence: the probability of having drawn one all-inlier sample at which a view stops; 1 (or more)
            disables early stopping: every view gets exactly ``max_iterations`` hypotheses.
        threshold: inlier distance, metres.
        min_inliers: a view's result is ``valid`` only with at least this many inliers.
        generator: ``torch.Generator`` for the minimal sets (on any device; see the module docstring). Default: a
            fresh CPU generator seeded with 0, so results are deterministic, never drawn from the global RNG.
        refit_iters: inlier refits after the hypothesis search (0 = return the best minimal-set pose).
        round_size: hypotheses per view per round when stopping early (the granularity of the stop).
        threads: torch CPU threads for this call (``torch_threads``: an int, ``"auto"`` = the cores free right
            now, None = torch's current setting); the previous setting is restored on return.
        max_chunk_elems: at most this many (view, hypothesis, correspondence) residuals are held at once
            (default: 2^20 on the CPU, where cache-sized blocks are fastest; 2^24 on a GPU).

    Returns:
        ``PoseResult`` with batch shape ``*`` in the inputs' dtype (see its docstring; ``iterations`` says how
        many hypotheses each view drew). Views with fewer than 3 real correspondences or only degenerate samples
        get R = I, t = centroid shift and ``valid = False``.
    """
    _check_points("ransac_umeyama", src, dst)
    if iters is not None:
        max_iterations = iters
    if int(max_iterations) < 1:
        raise ValueError(f"ransac_umeyama: max_iterations must be >= 1, got {max_iterations}")
    if not 0.0 < float(confidence):
        raise ValueError(f"ransac_umeyama: confidence must be in (0, 1], got {confidence}")
    if int(round_size) < 1:
        raise ValueError(f"ransac_umeyama: round_size must be >= 1, got {round_size}")
    batch, N = src.shape[:-2], src.shape[-2]
    if mask is not None and mask.shape != batch + (N,):
        raise ValueError(f"ransac_umeyama: mask must be (*, N) = {tuple(batch + (N,))}, got {tuple(mask.shape)}")
    if counts is not None and tuple(counts.shape) != tuple(batch):
        raise ValueError(f"ransac_umeyama: counts must be (*,) = {tuple(batch)}, got {tuple(counts.shape)}")
    with torch_threads(threads):
        return _ransac(src, dst, mask, counts, int(max_iterations), float(confidence), float(threshold),
                       int(min_inliers), generator, int(refit_iters), int(round_size), max_chunk_elems)


def _ransac(src: Tensor, dst: Tensor, mask: Tensor | None, counts: Tensor | None, H: int, confidence: float,
            threshold: float, min_inliers: int, generator: torch.Generator | None, refit_iters: int,
            round_size: int, max_chunk_elems: int | None) -> PoseResult:
    batch, N, device, dtype = src.shape[:-2], src.shape[-2], src.device, src.dtype
    src = src.reshape(-1, N, 3)
    dst = dst.reshape(-1, N, 3)
    B = src.shape[0]
    valid = _valid_matches(src, dst, None if mask is None else mask.reshape(B, N),
                           None if counts is None else counts.reshape(B))
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    n_valid = valid.sum(-1)  # (B,)
    f64, f32 = torch.float64, torch.float32

    # 0. Compact: the real correspondences of each view first (ascending), width M = the batch's largest count.
    M = max(1, int(n_valid.max())) if B else 1
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[:, :M]  # (B, M) original indices
    cvalid = torch.arange(M, device=device)[None, :] < n_valid[:, None]  # (B, M)
    zero = torch.zeros((), dtype=f64, device=device)
    cs = torch.where(cvalid[..., None], torch.gather(src, 1, order[..., None].expand(B, M, 3)).to(f64), zero)
    cd = torch.where(cvalid[..., None], torch.gather(dst, 1, order[..., None].expand(B, M, 3)).to(f64), zero)
    # Centre both sets (float64 means) so the expanded residual of _hyp_coeffs does not cancel catastrophically in
    # float32: coordinates become object-sized instead of camera-distance-sized.
    cnt = n_valid.clamp_min(1).to(f64)[:, None]
    c_s = cs.sum(1) / cnt  # (B, 3)
    c_d = cd.sum(1) / cnt
    s0 = torch.where(cvalid[..., None], cs - c_s[:, None], zero)  # (B, M, 3) float64, for the refit
    d0 = torch.where(cvalid[..., None], cd - c_d[:, None], zero)
    s0f, d0f = s0.to(f32), d0.to(f32)  # hypotheses and scoring

    thr2 = threshold**2
    feats = _residual_features(s0f, d0f)  # (B, M, 17)
    # Padding (views with fewer than M matches): features 0 but for the last one, which adds a constant > thr^2 to
    # every hypothesis' residual: never an inlier, and exactly 0 in the clamped sums below (no mask op in the loop).
    feats[..., -1] = torch.where(cvalid, feats[..., -1], torch.full_like(feats[..., -1], 4.0 * thr2 + 1.0))
    feats = feats.transpose(1, 2).contiguous()  # (B, 17, M)
    if max_chunk_elems is None:
        max_chunk_elems = 1 << 20 if device.type == "cpu" else 1 << 24

    # 1. Hypothesis rounds over the views still running.
    u = torch.rand((B, H, 3), generator=generator, dtype=f64, device=generator.device).to(device)
    adaptive = confidence < 1.0
    step = min(H, round_size) if adaptive else H
    best_score = torch.full((B,), -1.0, dtype=f64, device=device)
    best_count = torch.zeros((B,), dtype=f64, device=device)
    best_R = _eye_like(s0f, (B,))
    best_t = torch.zeros((B, 3), dtype=f32, device=device)
    iterations = torch.zeros((B,), dtype=torch.long, device=device)
    done = n_valid < 3  # nothing to sample
    tie_scale = thr2 * (n_valid.to(f64) + 1.0)  # gain / tie_scale < 1: the tie-break never outweighs one inlier
    for h0 in range(0, H, step):
        h1 = min(H, h0 + step)
        act = (~done).nonzero().squeeze(1)
        Ba = int(act.numel())
        if Ba == 0:
            break
        every = Ba == B

        def sub(x: Tensor, act: Tensor = act, every: bool = every) -> Tensor:
            return x if every else x[act]

        iterations[act] = h1
        nv = sub(n_valid)
        ranks = _ranks_from_uniform(sub(u)[:, h0:h1], nv)  # (Ba, h, 3): indices into the compacted sets
        bi = torch.arange(Ba, device=device)[:, None, None]
        hyp = umeyama(sub(s0f)[bi, ranks], sub(d0f)[bi, ranks])  # R (Ba, h, 3, 3), t (Ba, h, 3), float32
        F = sub(feats)
        ts = sub(tie_scale)
        h = h1 - h0
        h_chunk = max(1, min(h, max_chunk_elems // max(1, Ba * M)))
        r_best = sub(best_score)
        c_best = sub(best_count)
        R_best, t_best = sub(best_R), sub(best_t)
        ar = torch.arange(Ba, device=device)
        for c0 in range(0, h, h_chunk):
            c1 = min(h, c0 + h_chunk)
            Rc, tc = hyp.R[:, c0:c1], hyp.t[:, c0:c1]
            r2 = _hyp_coeffs(Rc, tc) @ F  # (Ba, c, M) squared residuals
            r2 = r2.clamp_max_(thr2).sub_(thr2)  # min(r_i^2, thr^2) - thr^2: < 0 on inliers, 0 elsewhere
            gain = -r2.sum(-1).to(f64)  # (Ba, c) sum over inliers of (thr^2 - r_i^2)
            # Inlier count = -sum sign(...), in place: cheaper than a compare and a bool reduction, no new buffer.
            count = -r2.sign_().sum(-1).to(f64)
            # Lexicographic (count, gain): among equal counts a larger gain is a lower inlier SSE.
            score = count + gain / ts[:, None]
            score = torch.where(hyp.valid[:, c0:c1], score, torch.full_like(score, -1.0))
            s_max, s_arg = score.max(dim=1)
            better = s_max > r_best  # strict: the earliest hypothesis wins ties (deterministic)
            r_best = torch.where(better, s_max, r_best)
            c_best = torch.where(better, count[ar, s_arg], c_best)
            R_best = torch.where(better[:, None, None], Rc[ar, s_arg], R_best)
            t_best = torch.where(better[:, None], tc[ar, s_arg], t_best)
        if every:
            best_score, best_count, best_R, best_t = r_best, c_best, R_best, t_best
        else:
            best_score[act], best_count[act], best_R[act], best_t[act] = r_best, c_best, R_best, t_best
        if adaptive:
            need = ransac_iterations_needed(c_best / nv.clamp_min(1).to(f64), confidence, 3)
            done[act] = need <= h1
    found = best_score >= 0  # (B,) some non-degenerate hypothesis exists

    # 2. Refit on the inliers (weighted Umeyama, float64), re-collecting the inliers after each refit.
    R = torch.where(found[:, None, None], best_R.to(f64), _eye_like(s0, (B,)))
    t = torch.where(found[:, None], best_t.to(f64), torch.zeros_like(c_s))
    res = _residuals(R, t, s0, d0)
    inl = (res < threshold) & cvalid
    for _ in range(max(0, refit_iters)):
        fit = umeyama(s0, d0, weights=inl)
        res_new = _residuals(fit.R, fit.t, s0, d0)
        inl_new = (res_new < threshold) & cvalid
        # Always keep a valid least-squares refit: it is what averages the noise out. (Keeping it only when it does
        # not lose a single inlier would often keep the noisy minimal-set pose over one boundary point.)
        take = found & fit.valid & (inl_new.sum(-1) >= 3)
        R = torch.where(take[:, None, None], fit.R, R)
        t = torch.where(take[:, None], fit.t, t)
        res = torch.where(take[:, None], res_new, res)
        inl = torch.where(take[:, None], inl_new, inl)

    # 3. Statistics, and back from the centred frames: dst - c_d = R (src - c_s) + t0  =>  t = t0 + c_d - R c_s.
    num = inl.sum(-1)
    ratio = num.to(f64) / n_valid.clamp_min(1).to(f64)
    mean_res = torch.where(
        num > 0,
        torch.where(inl, res, zero).sum(-1) / num.clamp_min(1).to(f64),
        torch.full_like(ratio, math.inf),
    )
    t_full = t + c_d - (R @ c_s[..., None])[..., 0]
    inlier_mask = torch.zeros((B, N), dtype=torch.bool, device=device).scatter_(1, order, inl)
    return PoseResult(
        R=R.to(dtype).reshape(batch + (3, 3)),
        t=t_full.to(dtype).reshape(batch + (3,)),
        num_inliers=num.reshape(batch),
        num_valid=n_valid.reshape(batch),
        inlier_ratio=ratio.to(dtype).reshape(batch),
        residual=mean_res.to(dtype).reshape(batch),
        valid=(found & (num >= min_inliers)).reshape(batch),
        inlier_mask=inlier_mask.reshape(batch + (N,)),
        iterations=iterations.reshape(batch),
        threshold=float(threshold),
    )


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


