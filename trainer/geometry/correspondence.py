"""Ground-truth correspondences between a support view and the query, and their NLL over a Sinkhorn assignment.

FS6D (He et al., CVPR 2022, §3.3) matches query points to support points with an optimal-transport (Sinkhorn)
assignment augmented with a dustbin row and column, trained with the negative log-likelihood of the ground-truth
assignment (as in SuperGlue, Sarlin et al. 2020, eq. 10). The ground truth comes from the poses: map the support
points (already in the object frame) and the query points (``inv(T_cam_obj) p_cam``) into the object frame; support
point i matches query point j when they are *mutual* nearest neighbours and closer than a threshold. Points without a
partner (background query points, parts of the object one view sees and the other does not) go to the dustbin.

A matching is stored densely, which collates into fixed-shape batches:

* ``match_s2q`` (N_s,) int64: the query index matched to support point i, or -1 (dustbin);
* ``match_q2s`` (N_q,) int64: the support index matched to query point j, or -1 (dustbin).

The two are consistent (``match_q2s[match_s2q[i]] == i``); ``matches_to_pairs`` gives the (P, 2) index pairs and
``assignment_nll`` the loss over a log-assignment matrix of size (N_s + 1) x (N_q + 1) (last row/column = dustbin).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "assignment_nll",
    "correspondence_radius",
    "matches_to_pairs",
    "mutual_nearest_matches",
    "mutual_nearest_matches_views",
    "unmatched_masks",
]


def correspondence_radius(corr_threshold: float, diameter_m: float) -> float:
    """The correspondence radius in metres: ``corr_threshold`` (``data.corr_threshold``, a fraction of the object
    diameter) times the object's diameter. The one place it is computed; every episode carries it as
    ``corr_threshold_m`` (the ground truth, the metrics and the loss's ignore band use that value)."""
    return corr_threshold * diameter_m


def mutual_nearest_matches(p_support: np.ndarray, p_query: np.ndarray, threshold: float, *,
                           valid_support: np.ndarray | None = None,
                           valid_query: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours within ``threshold`` between two point sets given in the same (object) frame.

    Args:
        p_support: (N_s, 3) support points. p_query: (N_q, 3) query points (same frame, metres).
        threshold: maximum distance of a pair, metres.
        valid_support / valid_query: optional (N,) bool; invalid points (padding) never match.

    Returns:
        ``match_s2q`` (N_s,) int64 and ``match_q2s`` (N_q,) int64, -1 = unmatched (see the module docstring).
    """
    ps = np.asarray(p_support, dtype=np.float64)
    pq = np.asarray(p_query, dtype=np.float64)
    if ps.ndim != 2 or ps.shape[1] != 3 or pq.ndim != 2 or pq.shape[1] != 3:
        raise ValueError(f"mutual_nearest_matches: need (N_s,3) and (N_q,3), got {ps.shape}, {pq.shape}")
    iq, tree = _query_tree(pq, valid_query)
    return _match(ps, pq, threshold, valid_support, iq, tree)


def mutual_nearest_matches_views(p_supports: np.ndarray, p_query: np.ndarray, threshold: float, *,
                                 valid_supports: np.ndarray | None = None,
                                 valid_query: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``mutual_nearest_matches`` of k support views against one query (the query's KD-tree is built once).

    Args:
        p_supports: (k, N_s, 3). p_query: (N_q, 3). valid_supports: optional (k, N_s) bool. valid_query: (N_q,).

    Returns:
        ``match_s2q`` (k, N_s) and ``match_q2s`` (k, N_q) int64, -1 = unmatched, one matching per view.
    """
    ps = np.asarray(p_supports, dtype=np.float64)
    pq = np.asarray(p_query, dtype=np.float64)
    if ps.ndim != 3 or ps.shape[2] != 3 or pq.ndim != 2 or pq.shape[1] != 3:
        raise ValueError(f"mutual_nearest_matches_views: need (k,N_s,3) and (N_q,3), got {ps.shape}, {pq.shape}")
    iq, tree = _query_tree(pq, valid_query)
    out = [_match(ps[v], pq, threshold, None if valid_supports is None else valid_supports[v], iq, tree)
           for v in range(len(ps))]
    if not out:
        return np.zeros((0, ps.shape[1]), np.int64), np.zeros((0, len(pq)), np.int64)
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def _query_tree(pq: np.ndarray, valid_query: np.ndarray | None) -> tuple[np.ndarray, cKDTree | None]:
    """The valid query points' indices and a KD-tree over them (None when there are none)."""
    iq = np.flatnonzero(np.ones(len(pq), bool) if valid_query is None else np.asarray(valid_query, bool))
    return iq, cKDTree(pq[iq]) if len(iq) else None


def _match(ps: np.ndarray, pq: np.ndarray, threshold: float, valid_support: np.ndarray | None, iq: np.ndarray,
           tree: cKDTree | None) -> tuple[np.ndarray, np.ndarray]:
    """Core of the matching; ``tree`` is a KD-tree over ``pq[iq]`` (the valid query points)."""
    vs = np.ones(len(ps), bool) if valid_support is None else np.asarray(valid_support, bool)
    s2q = np.full(len(ps), -1, dtype=np.int64)
    q2s = np.full(len(pq), -1, dtype=np.int64)
    is_ = np.flatnonzero(vs)
    if len(is_) == 0 or tree is None:
        return s2q, q2s
    # Nearest query of each support point and nearest support of each query point (among the valid ones).
    d_sq, nn_sq = tree.query(ps[is_], k=1)
    _, nn_qs = cKDTree(ps[is_]).query(pq[iq], k=1)
    mutual = nn_qs[nn_sq] == np.arange(len(is_))
    ok = mutual & (d_sq <= threshold)
    s_idx = is_[ok]
    q_idx = iq[nn_sq[ok]]
    s2q[s_idx] = q_idx
    q2s[q_idx] = s_idx
    return s2q, q2s


def matches_to_pairs(match_s2q: np.ndarray) -> np.ndarray:
    """(N_s,) dense matching -> (P, 2) int64 pairs ``(support_index, query_index)``."""
    m = np.asarray(match_s2q)
    i = np.flatnonzero(m >= 0)
    return np.stack([i, m[i]], axis=1).astype(np.int64)


def unmatched_masks(match_s2q: np.ndarray, match_q2s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N_s,) and (N_q,) bool: the points whose ground truth is the dustbin."""
    return np.asarray(match_s2q) < 0, np.asarray(match_q2s) < 0


def assignment_nll(log_assign, match_s2q, match_q2s, valid_support=None, valid_query=None):
    """Mean negative log-likelihood of the ground-truth assignment (SuperGlue eq. 10, used by FS6D §3.3).

    Args:
        log_assign: (*, N_s + 1, N_q + 1) torch tensor, log of the (Sinkhorn) assignment with the dustbin as the last
            row and column.
        match_s2q: (*, N_s) int64 tensor, match_q2s: (*, N_q) int64 tensor (-1 = dustbin).
        valid_support / valid_query: optional (*, N_s) / (*, N_q) bool tensors; invalid points are left out.

    Returns:
        (*,) tensor: ``-(sum_{(i,j) matched} log P_ij + sum_{i unmatched} log P_i,dust + sum_{j unmatched}
        log P_dust,j) / count`` per matching.
    """
    import torch

    Ns, Nq = match_s2q.shape[-1], match_q2s.shape[-1]
    if log_assign.shape[-2:] != (Ns + 1, Nq + 1):
        raise ValueError(f"assignment_nll: log_assign is {tuple(log_assign.shape)}, expected (*, {Ns + 1}, {Nq + 1})")
    vs = torch.ones_like(match_s2q, dtype=torch.bool) if valid_support is None else valid_support.bool()
    vq = torch.ones_like(match_q2s, dtype=torch.bool) if valid_query is None else valid_query.bool()
    # Each support row i: its partner's column, or the dustbin column N_q. This covers matched pairs and unmatched
    # support points; unmatched query points add the dustbin row's entries.
    col = torch.where(match_s2q >= 0, match_s2q, torch.full_like(match_s2q, Nq))
    rows = log_assign[..., :Ns, :].gather(-1, col.unsqueeze(-1)).squeeze(-1)  # (*, N_s)
    dust_row = log_assign[..., Ns, :Nq]  # (*, N_q)
    q_un = (match_q2s < 0) & vq
    total = (rows * vs).sum(-1) + (dust_row * q_un).sum(-1)
    count = vs.sum(-1) + q_un.sum(-1)
    return -total / count.clamp(min=1)
