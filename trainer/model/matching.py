"""Matching support prototypes to query points: masked Sinkhorn with a dustbin, predictions, metrics.

FS6D (He et al., CVPR 2022, §3.3.4) matches the dense prototypes of a support view to the query points by optimal
transport, as SuperGlue (Sarlin et al., CVPR 2020, §3.2): scores ``C(i, j) = <P_i, Q_j> / sqrt(d)`` (SuperGlue eq. 7)
are augmented with a dustbin row and column holding one learned score ``alpha`` (eq. 8), and ``sinkhorn_iters``
Sinkhorn iterations find the soft partial assignment whose rows sum to 1 (valid support points), whose
columns sum to 1 (valid query points), and whose dustbin row / column absorb ``n`` / ``m`` units (eq. 9; ``m``,
``n`` = the numbers of valid points). The iterations run as SuperGlue's log-sum-exps (``impl="log"``) or, the
model's default, as matrix-vector products with one ``exp`` and an analytic backward pass (``impl="matvec"``,
``_MatvecSinkhorn``): the same assignment up to float32 rounding. The training loss is the NLL of the ground-truth
assignment (``trainer.geometry.correspondence.assignment_nll``, SuperGlue eq. 10).

Masks: padding points (``*_valid`` False) get no mass: their rows/columns have marginal "log 0" (a large negative
finite number, ``NEG``, so that no ``-inf - -inf`` NaN can appear in the forward or the backward pass) and their scores
are ``NEG``; their entries of the log-assignment come out near ``NEG`` (probability exactly 0 in float32).

Layout: the k support views of an episode are matched to the query one at a time, batched as ``B * k``
(query, view) pairs (see ``trainer.model.net``); everything here takes any leading batch shape ``(*, M, N)``.

Metrics (``match_counts``): a predicted match (support i -> query j) is *correct* when, after aligning with the ground
truth (support point in the object frame vs ``inv(T_cam_obj) @ query point``), the two points are within the
episode's correspondence radius ``corr_threshold_m`` (the radius the ground truth was built with; the exact
ground-truth partner always qualifies). ``precision = correct predicted / predicted``, ``recall = ground-truth
matches whose support point got a correct prediction / ground-truth matches``. The ``*_exact`` variants count only
predictions equal to the ground-truth partner. Counts are summed over a whole set (micro-average).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch.utils.checkpoint import checkpoint

__all__ = [
    "NEG",
    "MatchCounts",
    "invert_matches",
    "log_optimal_transport",
    "match_counts",
    "mutual_nearest_matches_torch",
    "predict_matches",
    "view_consensus",
]

#: "log 0" of the masked Sinkhorn: exp(NEG) == 0 in float32, and NEG dominates any score.
NEG = -1e4


def _sinkhorn_step(Z: torch.Tensor, u: torch.Tensor, v: torch.Tensor, log_mu: torch.Tensor,
                   log_nu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One log-space Sinkhorn iteration (SuperGlue ``log_sinkhorn_iterations``): rows, then columns."""
    u = log_mu - torch.logsumexp(Z + v[..., None, :], dim=-1)  # (*, M+1)
    v = log_nu - torch.logsumexp(Z + u[..., :, None], dim=-2)  # (*, N+1)
    return u, v


#: A matrix-product Sinkhorn sum below this (float32) may have lost its terms to underflow: the call falls back to the
#: log-space iterations (``_sinkhorn_matvec``).
_MATVEC_MIN_SUM = 1e-30


def _fill_rows_cols_(T: torch.Tensor, row_ok: torch.Tensor, col_ok: torch.Tensor, value: float,
                     by_index: bool | None = None) -> torch.Tensor:
    """``T`` (*, R, C) with ``value`` in place on every row where ``row_ok`` (*, R) is False and every column where
    ``col_ok`` (*, C) is False: ``T.masked_fill_(~(row_ok[..., :, None] & col_ok[..., None, :]), value)``. On the CPU
    (``by_index`` None: ``T``'s device decides) without the (*, R, C) boolean mask -- torch's boolean kernels on
    such a matrix cost several times its float passes there -- through integer indices, the work that of the masked
    entries; elsewhere the mask (``nonzero`` would wait for the GPU). Differentiable as ``masked_fill_`` (no
    gradient reaches a filled entry)."""
    if not (T.device.type == "cpu" if by_index is None else by_index):
        return T.masked_fill_(~(row_ok[..., :, None] & col_ok[..., None, :]), value)
    T[(~row_ok).nonzero(as_tuple=True)] = value  # integer indices: with the boolean mask as the index, 10x slower
    T.transpose(-1, -2)[(~col_ok).nonzero(as_tuple=True)] = value
    return T


def _all_live(mask: torch.Tensor) -> bool:
    """True when no entry of ``mask`` is padding and it is on the CPU: the mask work may be skipped, as the values are
    the same (a fill under an all-False mask, a ``where`` under an all-True one are the identity). On a GPU always
    False: reading the mask would wait for the device, and the general path costs little there."""
    return mask.device.type == "cpu" and bool(mask.all())


def _masked_exp_(D: torch.Tensor, row_ok: torch.Tensor, col_ok: torch.Tensor) -> torch.Tensor:
    """``exp(D)`` in place on the live entries (``row_ok`` x ``col_ok``), exactly 0 on the others: bit for bit
    ``D.exp().masked_fill(~ok, 0)``, but ``exp`` never sees a masked entry (set to 0 before, to 0 after). A masked
    entry is ``NEG`` minus its row's maximum, and torch's vectorised CPU ``exp`` takes a slow path for every input
    whose result is denormal or 0 (below about -87.3): measured on an AVX-512 CPU, one thread, 16 x 258 x 258
    entries, 1.0 ms for inputs in [-87, 0], 20 ms at -1e4, 56 ms at -88. (A live entry that far below its row's
    maximum still pays it: its denormal result is what the iterations have always used.) A GPU's ``exp`` has no such
    path: there the masked entries are only zeroed afterwards."""
    if D.device.type == "cpu":
        _fill_rows_cols_(D, row_ok, col_ok, 0.0)
    return _fill_rows_cols_(D.exp_(), row_ok, col_ok, 0.0)


def _matvec_iterations(Z: torch.Tensor, ok: torch.Tensor | None, log_mu: torch.Tensor, log_nu: torch.Tensor, iters: int,
                       keep: bool = False, row_ok: torch.Tensor | None = None,
                       col_ok: torch.Tensor | None = None) -> tuple | None:
    """The iterations of ``_sinkhorn_step`` with one ``exp`` of the scores instead of two per iteration: each
    log-sum-exp becomes a matrix-vector product with ``K = exp(Z - rowmax)`` (masked entries exactly 0), the vector
    shifted by its own maximum (``LSE_j(Z_ij + v_j) = c_i + max v + log sum_j K_ij exp(v_j - max v)``). Both
    products are written as a row vector times a matrix (``x^T K^T`` for ``K x``, with a contiguous ``K^T``): 8x
    faster than ``K @ x`` on the CPU (torch's batched matrix-vector product is a matrix product of width 1). Same
    ``u``, ``v`` as the log-space iterations up to float32 rounding; masked rows / columns get what the log-space
    iteration gives them (``log mu_i - NEG - LSE(v)``). Returns None when a sum came out below ``_MATVEC_MIN_SUM``
    (terms may have underflowed: scores spread over more than ~60 nats), and the caller runs the log-space
    iterations instead. Else ``(u, v)``, and with ``keep`` also what ``_MatvecSinkhorn.backward`` reads: ``K``,
    ``K^T`` and per iteration the vectors that scale ``K`` into the two soft-max matrices of that iteration.
    ``ok`` (*, M+1, N+1): the live entries, always an outer product ``row_ok x col_ok``; a caller with ``row_ok``
    (*, M+1) / ``col_ok`` (*, N+1) passes those instead (``ok`` None). ``Z`` is ``NEG`` where not ``ok``
    (``log_optimal_transport``): a live row's maximum is over its live entries (the dustbin column is always live
    and above ``NEG``). On the CPU (one thread, 16 pairs of 257 x 257, 10 iterations, no padding) the set-up's
    passes over the matrix cost about as much as the iterations: ``_fill_rows_cols_`` and ``_masked_exp_`` keep
    them to float passes and an ``exp`` of live entries only (1.8x faster forward than with boolean masks)."""
    row_ok = ok.any(-1) if row_ok is None else row_ok  # (*, M+1)
    col_ok = ok.any(-2) if col_ok is None else col_ok  # (*, N+1)
    c = torch.where(row_ok, Z.amax(-1), 0.0)  # (*, M+1) row maxima (a masked row: 0, its K row is 0)
    K = _masked_exp_(torch.sub(Z, c[..., None]), row_ok, col_ok)  # (*, M+1, N+1), every entry in [0, 1]
    Kt = K.transpose(-1, -2).contiguous()
    neg = torch.tensor(NEG, dtype=Z.dtype, device=Z.device)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    small = torch.zeros((), dtype=torch.bool, device=Z.device)
    saved = []
    # Padding rows / columns (usually none): on the CPU their masking and their log-space u / v only where there are
    # some (the same values: a fill under an all-False mask and a where under an all-True one are the identity).
    rows_all, cols_all = _all_live(row_ok), _all_live(col_ok)
    not_row, not_col = ~row_ok, ~col_ok
    lows = []  # all rows / columns live: the smallest sums, compared with _MATVEC_MIN_SUM once at the end
    for _ in range(int(iters)):
        vm = (v if cols_all else v.masked_fill(not_col, float("-inf"))).amax(-1, keepdim=True)  # (*, 1)
        gam = torch.exp(v - vm) if cols_all else torch.exp(v - vm).masked_fill_(not_col, 0.0)  # (*, N+1)
        s = (gam[..., None, :] @ Kt)[..., 0, :]  # (*, M+1) = K @ gam (a row vector times a matrix)
        if rows_all:
            lows.append(s.amin())
        else:
            small = small | ((s < _MATVEC_MIN_SUM) & row_ok).any()
        v_prev = v
        u = log_mu - (c + vm + torch.log(s.clamp(min=_MATVEC_MIN_SUM)))
        if not rows_all:
            u = torch.where(row_ok, u, log_mu - neg - torch.logsumexp(v, -1, keepdim=True))
        w = c + u if rows_all else (c + u).masked_fill_(not_row, float("-inf"))  # column sums: sum_i K_ij e^(c_i+u_i)
        wm = w.amax(-1, keepdim=True)
        alp = torch.exp(w - wm) if rows_all else torch.exp(w - wm).masked_fill_(not_row, 0.0)  # (*, M+1)
        s2 = (alp[..., None, :] @ K)[..., 0, :]  # (*, N+1) = K^T @ alp
        if cols_all:
            lows.append(s2.amin())
        else:
            small = small | ((s2 < _MATVEC_MIN_SUM) & col_ok).any()
        v = log_nu - (wm + torch.log(s2.clamp(min=_MATVEC_MIN_SUM)))
        if not cols_all:
            v = torch.where(col_ok, v, log_nu - neg - torch.logsumexp(u, -1, keepdim=True))
        if keep:
            saved.append((v_prev, gam, 1.0 / s.clamp(min=_MATVEC_MIN_SUM), u, alp,
                          1.0 / s2.clamp(min=_MATVEC_MIN_SUM)))
    if lows:
        small = small | (torch.stack(lows).amin() < _MATVEC_MIN_SUM)
    if bool(small):
        return None
    return (u, v, K, Kt, row_ok, col_ok, saved) if keep else (u, v)


def _sinkhorn_matvec(Z: torch.Tensor, ok: torch.Tensor | None, log_mu: torch.Tensor, log_nu: torch.Tensor,
                     iters: int, row_ok: torch.Tensor | None = None, col_ok: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(u, v)`` of ``_matvec_iterations`` (None: fall back to the log-space iterations), differentiable in ``Z``
    through ``_MatvecSinkhorn`` when ``Z`` requires a gradient."""
    if torch.is_grad_enabled() and Z.requires_grad and int(iters) > 0:
        out = _matvec_iterations(Z.detach(), ok, log_mu, log_nu, iters, keep=True, row_ok=row_ok, col_ok=col_ok)
        if out is None:
            return None
        return _MatvecSinkhorn.apply(Z, out)
    return _matvec_iterations(Z, ok, log_mu, log_nu, iters, row_ok=row_ok, col_ok=col_ok)


class _MatvecSinkhorn(torch.autograd.Function):
    """The gradient of the Sinkhorn iterations in ``Z`` without storing a (*, M+1, N+1) matrix per iteration.

    Each iteration's two log-sum-exps have soft-max Jacobians that are ``K`` scaled by a row and a column vector:
    the u-step ``u_i = log mu_i - LSE_j(Z_ij + v_j)`` has ``R_ij = K_ij * exp(v_j - max v) / s_i``, the v-step
    ``Q_ij = K_ij * exp(c_i + u_i - max) / s'_j``. Backwards through the iterations, ``dL/dv`` and ``dL/du`` propagate
    by matrix-vector products with ``K`` / ``K^T``, and ``dL/dZ = -K * (sum of 2 x iters outer products)``: one
    (*, M+1, 2 iters) x (*, 2 iters, N+1) product at the end. The same gradient as autograd through
    ``_sinkhorn_step`` up to float32 rounding (``tests/test_trainer_model.py``); the forward is
    ``_matvec_iterations``'s. Masked rows / columns: their ``u_i = log mu_i - NEG - LSE(v)`` depends on ``v``
    through a soft-max of all of ``v``, kept in the backward pass (their entries of ``K`` are 0).
    """

    @staticmethod
    def forward(ctx, Z, out):  # noqa: D102 (autograd's interface)
        u, v, K, Kt, row_ok, col_ok, saved = out
        ctx.K, ctx.Kt, ctx.row_ok, ctx.col_ok, ctx.saved = K, Kt, row_ok, col_ok, saved
        return u.clone(), v.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gu, gv):  # noqa: D102
        K, Kt, row_ok, col_ok = ctx.K, ctx.Kt, ctx.row_ok, ctx.col_ok
        gu = torch.zeros_like(ctx.saved[-1][3]) if gu is None else gu.clone()
        gv = torch.zeros_like(ctx.saved[-1][0]) if gv is None else gv.clone()
        rows, cols = [], []
        for v_prev, gam, inv_s, u, alp, inv_s2 in reversed(ctx.saved):
            # v-step: v_j = log nu_j - LSE_i(Z_ij + u_i) (live columns); masked columns: log nu_j - NEG - LSE(u)
            b = torch.where(col_ok, gv, torch.zeros_like(gv)) * inv_s2  # (*, N+1)
            rows.append(alp)
            cols.append(b)
            gu = gu - alp * (b[..., None, :] @ Kt)[..., 0, :]
            gm = torch.where(col_ok, torch.zeros_like(gv), gv).sum(-1, keepdim=True)
            gu = gu - torch.softmax(u, -1) * gm
            # u-step: u_i = log mu_i - LSE_j(Z_ij + v_prev_j) (live rows); masked rows: log mu_i - NEG - LSE(v_prev)
            a = torch.where(row_ok, gu, torch.zeros_like(gu)) * inv_s  # (*, M+1)
            rows.append(a)
            cols.append(gam)
            gv = -gam * (a[..., None, :] @ K)[..., 0, :]
            gm = torch.where(row_ok, torch.zeros_like(gu), gu).sum(-1, keepdim=True)
            gv = gv - torch.softmax(v_prev, -1) * gm
            gu = torch.zeros_like(gu)
        A = torch.stack(rows, -1)  # (*, M+1, 2 iters)
        B = torch.stack(cols, -2)  # (*, 2 iters, N+1)
        return -(K * (A @ B)), None


def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int, mask_s: torch.Tensor | None = None,
                          mask_q: torch.Tensor | None = None, *, use_checkpoint: bool = False,
                          impl: str = "log") -> torch.Tensor:
    """Masked log-space Sinkhorn with a dustbin (SuperGlue ``log_optimal_transport``, with padding masks).

    Args:
        scores: (*, M, N) similarity scores (support rows, query columns). alpha: () learned dustbin score.
        iters: Sinkhorn iterations. mask_s: (*, M) bool, mask_q: (*, N) bool (False = padding; default all valid).
        use_checkpoint: recompute each iteration in the backward pass (saves the (*, M+1, N+1) intermediates of
            every iteration; use it for large M, N) -- same values and gradients.
        impl: ``"log"`` (SuperGlue's log-space iterations: two log-sum-exps over the whole matrix per iteration, and
            autograd keeps every iteration's (*, M+1, N+1) intermediates) or ``"matvec"`` (``_matvec_iterations``:
            one ``exp``, then matrix-vector products; the same assignment up to float32 rounding; the backward pass
            ``_MatvecSinkhorn``'s, which keeps two (*, M+1, N+1) matrices and a few vectors per iteration, so
            ``use_checkpoint`` does not apply; the log-space iterations whenever a sum might have underflowed).
            Forward and backward of 8 pairs of 257 x 257 at 10 iterations, one CPU thread: 86 ms log, 20 ms matvec.

    Returns:
        (*, M+1, N+1) float32 log-assignment, last row/column = dustbin, scaled as SuperGlue's (``log P + log(m+n)``):
        ``exp`` of it sums to 1 over each valid row/column, to ``n`` over the dustbin row (without its corner) ...
        precisely: rows sum to the row marginals ``[1]*m + [n]`` and columns to ``[1]*n + [m]`` (the corner entry
        belongs to both), invalid rows/columns to 0.
    """
    with torch.autocast(device_type=scores.device.type, enabled=False):
        scores = scores.float()
        *lead, M, N = scores.shape
        ms_mask = torch.ones(*lead, M, dtype=torch.bool, device=scores.device) if mask_s is None else mask_s.bool()
        mq_mask = torch.ones(*lead, N, dtype=torch.bool, device=scores.device) if mask_q is None else mask_q.bool()
        m = ms_mask.sum(-1).float()  # (*,) valid support points
        n = mq_mask.sum(-1).float()  # (*,) valid query points
        one = torch.ones((), dtype=torch.bool, device=scores.device)
        row_ok = torch.cat([ms_mask, one.expand(*lead, 1)], dim=-1)  # (*, M+1), dustbin row always present
        col_ok = torch.cat([mq_mask, one.expand(*lead, 1)], dim=-1)  # (*, N+1)
        a = alpha.float().reshape(()).expand(*lead, 1, 1)
        grad = torch.is_grad_enabled() and (scores.requires_grad or alpha.requires_grad)
        if grad:  # (autograd's graph of the concatenation: the dustbin's gradient summed as it always was)
            Z = torch.cat([torch.cat([scores, a.expand(*lead, M, 1)], dim=-1),
                           torch.cat([a.expand(*lead, 1, N), a], dim=-1)], dim=-2)  # (*, M+1, N+1)  SuperGlue eq. 8
        else:  # the same matrix, written once
            Z = scores.new_empty(*lead, M + 1, N + 1)
            Z[..., :M, :N] = scores
            Z[..., :, N:] = a
            Z[..., M:, :N] = a
        Z = _fill_rows_cols_(Z, row_ok, col_ok, NEG)  # (padding rows / columns; ok = row_ok x col_ok)

        # Marginals (SuperGlue eq. 9), normalised to total mass 1 in log space: mu = [1]*m + [n], nu = [1]*n + [m].
        norm = -torch.log((m + n).clamp(min=1.0))  # (*,)
        log_n = torch.where(n > 0, torch.log(n.clamp(min=1.0)), torch.full_like(n, NEG))
        log_m = torch.where(m > 0, torch.log(m.clamp(min=1.0)), torch.full_like(m, NEG))
        log_mu = torch.cat([torch.where(ms_mask, norm[..., None], torch.full_like(scores[..., 0], NEG)),
                            (log_n + norm)[..., None]], dim=-1)  # (*, M+1)
        log_nu = torch.cat([torch.where(mq_mask, norm[..., None], torch.full_like(scores[..., 0, :], NEG)),
                            (log_m + norm)[..., None]], dim=-1)  # (*, N+1)

        if impl == "matvec":
            uv = _sinkhorn_matvec(Z, None, log_mu, log_nu, iters, row_ok, col_ok)
            if uv is not None:
                out = (Z.add_ if not grad else Z.add)(uv[0][..., :, None])  # (the log-space return's sums, in place)
                out += uv[1][..., None, :]
                out -= norm[..., None, None]
                return out
        elif impl != "log":
            raise ValueError(f"impl must be 'log' or 'matvec', got {impl!r}")
        u = torch.zeros_like(log_mu)
        v = torch.zeros_like(log_nu)
        ckpt = use_checkpoint and torch.is_grad_enabled() and Z.requires_grad
        for _ in range(int(iters)):
            if ckpt:
                u, v = checkpoint(_sinkhorn_step, Z, u, v, log_mu, log_nu, use_reentrant=False)
            else:
                u, v = _sinkhorn_step(Z, u, v, log_mu, log_nu)
        return Z + u[..., :, None] + v[..., None, :] - norm[..., None, None]  # (*, M+1, N+1): log P + log(m + n)


def predict_matches(
    log_P: torch.Tensor,
    threshold: float,
    valid_support: torch.Tensor | None = None,
    valid_query: torch.Tensor | None = None,
    top_k: int = 0,
    query_prob: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mutual-argmax matches above a probability threshold (SuperGlue's inference rule, LoFTR ``coarse_matching``).

    Args:
        log_P: (*, Ns+1, Nq+1) log-assignment (e.g. (B, k, Ns+1, Nq+1): one matrix per query/support-view pair).
        threshold: minimum assignment probability ``exp(log_P[i, j])`` of a match (in the scale of
            ``log_optimal_transport``'s output, where a certain match has probability 1).
        valid_support / valid_query: optional (*, Ns) / (*, Nq) bool; padding points never match.
        top_k: > 0 keeps, per pair, only the ``top_k`` most probable of those matches (ties at the cut are kept).
        query_prob: optional (*, Nq) probability of each query point's best support point of its pair (e.g. the
            views' consensus, ``view_consensus``): a mutual match is thresholded and ranked by it instead of by
            ``P_ij`` (a mutual match's support point is its query point's best).

    Returns:
        (*, Ns) int64: for support point i of each pair, the query index it matches, -1 = none (the layout of
        ``match_s2q``). A match ``i -> j`` means j's best support point (over the real points, dustbin excluded) is i
        and i's best query point is j, and ``P_ij > threshold``.
    """
    inner = log_P[..., :-1, :-1]  # (*, Ns, Nq)
    if valid_support is not None or valid_query is not None:  # padding rows / columns filled, only if there are any
        vs = torch.ones_like(inner[..., :, 0], dtype=torch.bool) if valid_support is None else valid_support.bool()
        vq = torch.ones_like(inner[..., 0, :], dtype=torch.bool) if valid_query is None else valid_query.bool()
        if not (_all_live(vs) and _all_live(vq)):
            inner = _fill_rows_cols_(inner.clone(), vs, vq, NEG * 2)
    best_q, j = inner.max(dim=-1)  # (*, Ns): best query of each support point
    i_of_q = inner.max(dim=-2).indices  # (*, Nq): best support point of each query point (argmax's first maximum;
    # max's reduction over -2 is 1.6x faster than argmax's on the CPU)
    ar = torch.arange(inner.shape[-2], device=log_P.device)
    mutual = i_of_q.gather(-1, j) == ar  # (*, Ns)
    prob = best_q.exp() if query_prob is None else query_prob.gather(-1, j)
    ok = mutual & (prob > threshold)
    if valid_support is not None:
        ok &= valid_support.bool()
    if 0 < top_k < ok.shape[-1]:
        score = prob.masked_fill(~ok, float("-inf"))
        ok &= score >= score.topk(int(top_k), dim=-1).values[..., -1:]
    return torch.where(ok, j, torch.full_like(j, -1))


def invert_matches(s2q: torch.Tensor, num_query: int) -> torch.Tensor:
    """(*, Ns) one-to-one ``s2q`` (-1 = none) -> (*, Nq) ``q2s``."""
    q2s = torch.full((*s2q.shape[:-1], num_query + 1), -1, dtype=torch.int64, device=s2q.device)
    src = torch.arange(s2q.shape[-1], device=s2q.device).expand_as(s2q)
    q2s.scatter_(-1, torch.where(s2q >= 0, s2q, torch.full_like(s2q, num_query)), src)
    return q2s[..., :num_query]


@torch.no_grad()
def mutual_nearest_matches_torch(
    p_support: torch.Tensor,
    p_query: torch.Tensor,
    threshold: torch.Tensor | float,
    valid_support: torch.Tensor | None = None,
    valid_query: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched torch version of ``trainer.geometry.correspondence.mutual_nearest_matches`` (the same rule: mutual
    nearest
    neighbours closer than ``threshold``, padding never matches), for ground truth on a subset of the points.

    Args:
        p_support: (*, Ns, 3), p_query: (*, Nq, 3) in one frame (the object frame). threshold: (*,) or a float, metres.

    Returns:
        ``match_s2q`` (*, Ns), ``match_q2s`` (*, Nq) int64, -1 = unmatched.
    """
    d = torch.cdist(p_support.double(), p_query.double())  # (*, Ns, Nq)
    big = torch.finfo(d.dtype).max
    if valid_support is not None:
        d = d.masked_fill(~valid_support.bool()[..., :, None], big)
    if valid_query is not None:
        d = d.masked_fill(~valid_query.bool()[..., None, :], big)
    dmin, j = d.min(dim=-1)  # (*, Ns)
    i_of_q = d.argmin(dim=-2)  # (*, Nq)
    Ns = p_support.shape[-2]
    thr = torch.as_tensor(threshold, dtype=d.dtype, device=d.device)
    thr = thr.reshape(*thr.shape, 1) if thr.dim() else thr
    ok = (i_of_q.gather(-1, j) == torch.arange(Ns, device=d.device)) & (dmin <= thr) & (dmin < big)
    s2q = torch.where(ok, j, torch.full_like(j, -1))
    return s2q, invert_matches(s2q, p_query.shape[-2])


@dataclass
class MatchCounts:
    """Summed match counts over a set of (query, support-view) pairs; ``+`` adds, properties give the rates."""

    predicted: float = 0.0
    correct: float = 0.0
    correct_exact: float = 0.0
    gt: float = 0.0
    recovered: float = 0.0
    recovered_exact: float = 0.0

    def __add__(self, other: MatchCounts) -> MatchCounts:
        return MatchCounts(*(getattr(self, f.name) + getattr(other, f.name) for f in fields(self)))

    def as_tensor(self, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor([getattr(self, f.name) for f in fields(self)], dtype=torch.float64, device=device)

    @staticmethod
    def from_tensor(t: torch.Tensor) -> MatchCounts:
        return MatchCounts(*(float(x) for x in t.tolist()))

    def _rate(self, num: str, den: str) -> float:
        d = getattr(self, den)
        return getattr(self, num) / d if d else 0.0

    precision = property(lambda self: self._rate("correct", "predicted"), doc="correct / predicted (0 if none)")
    recall = property(lambda self: self._rate("recovered", "gt"), doc="recovered / gt (0 if none)")
    precision_exact = property(lambda self: self._rate("correct_exact", "predicted"), doc="exact partner / predicted")
    recall_exact = property(lambda self: self._rate("recovered_exact", "gt"), doc="exact partner recovered / gt")

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0

    def summary(self) -> dict[str, float]:
        return {"precision": self.precision, "recall": self.recall, "f1": self.f1,
                "precision_exact": self.precision_exact, "recall_exact": self.recall_exact,
                "predicted": self.predicted, "gt": self.gt}


@torch.no_grad()
def match_counts(
    pred_s2q: torch.Tensor,
    gt_s2q: torch.Tensor,
    support_points_obj: torch.Tensor,
    query_points_obj: torch.Tensor,
    threshold_m: torch.Tensor,
) -> MatchCounts:
    """Counts of predicted / correct / ground-truth matches (definitions in the module docstring).

    Args:
        pred_s2q, gt_s2q: (B, k, Ns) int64 (-1 = none). support_points_obj: (B, k, Ns, 3) object frame.
        query_points_obj: (B, Nq, 3) the query points mapped into the object frame by the ground-truth pose.
        threshold_m: (B,) correspondence radius of each episode.
    """
    B, k, Ns = pred_s2q.shape
    has = pred_s2q >= 0
    j = pred_s2q.clamp(min=0)  # (B, k, Ns)
    q = query_points_obj[:, None].expand(B, k, *query_points_obj.shape[1:])  # (B, k, Nq, 3)
    pq = q.gather(2, j[..., None].expand(B, k, Ns, 3))  # (B, k, Ns, 3) predicted partner
    dist = (support_points_obj.double() - pq.double()).norm(dim=-1)  # (B, k, Ns)
    correct = has & (dist <= threshold_m.double()[:, None, None])
    exact = has & (pred_s2q == gt_s2q)
    gt = gt_s2q >= 0
    return MatchCounts(predicted=float(has.sum()), correct=float(correct.sum()), correct_exact=float(exact.sum()),
                       gt=float(gt.sum()), recovered=float((gt & correct).sum()),
                       recovered_exact=float((gt & exact).sum()))


def view_consensus(log_P: torch.Tensor, support_points: torch.Tensor, radius: torch.Tensor | float,
                   valid_support: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Each view's best partner of every query point, and the probability all k views together give it.

    The k support views of an episode share the object frame (their points are in it), so the k assignments of a
    query point ``j`` (column ``j`` of each view's ``log_P``: its mass on each support point, the rest on the
    dustbin) are one distribution over the object's surface: the mixture ``(1/k) sum_u P_u[:, j]`` of the views'
    columns. Its *consensus* at a support point ``c`` is the mixture's mass within ``radius`` of ``c`` (every view's
    support points there, ``c``'s own view included): the probability that ``j`` lies within the radius of ``c`` on
    the object. Here ``c`` is view ``v``'s most probable support point of ``j`` (its column's argmax over the real
    points: the partner of any mutual match of ``j`` in ``v``). Mass that the views put on one place adds up; a
    view that sees nothing of ``j`` puts its mass on the dustbin and adds nothing -- a consensus above 0.2 needs
    several views to agree (one view is ``1/k`` of the mixture).

    Args:
        log_P: (B, k, M+1, N+1) log-assignments (dustbin last; ``log_optimal_transport``'s scale: a column sums to 1).
        support_points: (B, k, M, 3) the support points in the object frame. radius: (B,) or a float (metres).
        valid_support: (B, k, M) bool (padding points hold no mass and are nobody's partner).

    Returns:
        ``(partner, prob)``: (B, k, N) int64 view ``v``'s best support point of each query point, and (B, k, N)
        float32 its consensus probability.
    """
    B, k, M1, N1 = log_P.shape
    M, N = M1 - 1, N1 - 1
    P = log_P[..., :M, :N].float().exp()  # (B, k, M, N)
    if valid_support is not None:
        P = P * valid_support[..., None].to(P.dtype)
    X = support_points[:, :, :M].float().reshape(B, k * M, 3)
    r = torch.as_tensor(radius, dtype=X.dtype, device=X.device).reshape(-1).expand(B)
    flat = P.reshape(B, k * M, N)  # (B, kM, N): query j's mass on every support point of every view
    partner = P.argmax(dim=2)  # (B, k, N)
    cand = partner + torch.arange(k, device=P.device)[None, :, None] * M  # flat indices
    prob = torch.empty(B, k, N, dtype=P.dtype, device=P.device)
    for b in range(B):  # one episode at a time: (k * N, kM) distances
        # exact differences (not the |x|^2 + |y|^2 - 2xy product form): a point is at distance 0 of itself
        near = torch.cdist(X[b][cand[b].reshape(-1)], X[b], compute_mode="donot_use_mm_for_euclid_dist") <= r[b]
        if valid_support is not None:
            near &= valid_support[b].reshape(1, k * M)
        prob[b] = torch.einsum("vji,ij->vj", near.view(k, N, k * M).to(P.dtype), flat[b]) / k
    return partner, prob
