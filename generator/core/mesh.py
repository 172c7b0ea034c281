"""Mesh geometry shared by the asset preparation and the BOP export: the exact diameter, vertex normals.

One diameter for the whole project: BOP's definition ("the largest distance between any pair of model vertices"),
computed exactly (over the convex hull's vertices, pruned by grid cells for large hulls).
"""

from __future__ import annotations

import numpy as np

__all__ = ["hull_vertices", "max_pairwise_distance", "mesh_diameter", "vertex_normals"]


def hull_vertices(V: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``V`` (N, 3); the input itself for point sets qhull cannot take (flat ones
    are joggled first)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(V) < 5:
        return V
    try:
        return V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        try:  # flat sets: joggled input still returns indices into V (options 'QJ')
            return V[ConvexHull(V, qhull_options="QJ").vertices]
        except (QhullError, ValueError):
            return V


def max_pairwise_distance(points: np.ndarray, block: int = 2048) -> float:
    """Largest Euclidean distance between two of ``points`` (N, 3), exact, in blocks of ``block`` rows (memory
    O(block * N))."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"max_pairwise_distance: need (N,3), got {P.shape}")
    if len(P) < 2:
        return 0.0
    return max(_max_dist(P[s:s + block], P) for s in range(0, len(P), block))


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit per-vertex normals (N, 3): the angle-weighted sum of incident face normals, as MeshLab computes the
    normals of BOP models ([BOP-fmt] "3D object models", after Thürrner & Wüthrich 1998). Vertices on no (or only
    degenerate) faces get (0, 0, 0). Orientation follows the face winding."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    N = np.zeros_like(V)
    if len(F) == 0:
        return N
    P = V[F]  # (M, 3, 3) corners
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    for c in range(3):
        a = P[:, (c + 1) % 3] - P[:, c]
        b = P[:, (c + 2) % 3] - P[:, c]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        ang = np.arccos(np.clip(cos, -1.0, 1.0))  # (M,) interior angle at corner c
        np.add.at(N, F[:, c], fn * ang[:, None])
    n = np.linalg.norm(N, axis=1, keepdims=True)
    return np.where(n > 1e-12, N / np.maximum(n, 1e-300), 0.0)


def mesh_diameter(V: np.ndarray) -> float:
    """Largest distance between two vertices ([BOP-fmt]: "the largest distance between any pair of model
    vertices"), exact. (N, 3) -> float, in V's units.

    The farthest pair lies on the convex hull. Small hulls are compared all-pairs; large ones (a finely tessellated
    sphere has all its vertices on the hull) are grouped into grid cells, and only the points of cell pairs whose
    distance bound ``|c_i - c_j| + r_i + r_j`` exceeds a lower bound (two farthest-point sweeps) are compared.
    """
    V = np.asarray(V, dtype=np.float64)
    if len(V) < 2:
        return 0.0
    P = hull_vertices(V) if len(V) > 64 else V
    if len(P) <= 2048:
        return _max_dist(P, P)
    a = P[np.argmax(np.linalg.norm(P - P.mean(0), axis=1))]
    lower = 0.0
    for _ in range(3):  # farthest-point sweeps: a lower bound, usually the diameter itself
        i = int(np.argmax(np.linalg.norm(P - a, axis=1)))
        lower = max(lower, float(np.linalg.norm(P[i] - a)))
        a = P[i]
    lo, ext = P.min(0), np.maximum(np.ptp(P, axis=0), 1e-12)
    g = max(2, int(np.ceil((len(P) / 16) ** (1 / 3))))
    cell = np.minimum((((P - lo) / ext) * g).astype(np.int64), g - 1)
    _, group = np.unique(cell[:, 0] * g * g + cell[:, 1] * g + cell[:, 2], return_inverse=True)
    order = np.argsort(group, kind="stable")
    bounds = np.searchsorted(group[order], np.arange(group.max() + 2))
    members = [P[order[bounds[k]:bounds[k + 1]]] for k in range(len(bounds) - 1)]
    centre = np.array([m.mean(0) for m in members])
    radius = np.array([np.linalg.norm(m - m.mean(0), axis=1).max() for m in members])
    best = lower
    ub = np.linalg.norm(centre[:, None] - centre[None], axis=-1) + radius[:, None] + radius[None]
    cand = np.nonzero(np.triu(ub > best))
    for k in np.argsort(-ub[cand]):  # most promising cell pairs first: ``best`` grows early, pruning more
        i, j = cand[0][k], cand[1][k]
        if ub[i, j] <= best:
            continue
        # Point-level bound: |a - b| <= |a - c_j| + r_j; keep only points that can still beat ``best``.
        A, B = members[i], members[j]
        A = A[np.linalg.norm(A - centre[j], axis=1) + radius[j] > best]
        B = B[np.linalg.norm(B - centre[i], axis=1) + radius[i] > best]
        if len(A) and len(B):
            best = max(best, _max_dist(A, B))
    return best


def _max_dist(A: np.ndarray, B: np.ndarray) -> float:
    """max |a - b| over a in A (n, 3), b in B (m, 3), in chunks of about 1e6 pairs."""
    best = 0.0
    step = max(1, 1_000_000 // len(B))
    for i in range(0, len(A), step):
        d2 = ((A[i:i + step, None, :] - B[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


