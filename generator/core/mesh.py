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
    sq = np.einsum("ij,ij->i", P, P)
    best = 0.0
    for s in range(0, len(P), block):
        B = P[s : s + block]
        d2 = sq[s : s + block, None] + sq[None, :] - 2.0 * B @ P.T  # (b, N)
        best = max(best, float(d2.max()))
    return float(np.sqrt(max(best, 0.0)))


def mesh_diameter(V: np.ndarray) -> float:
    """Largest distance between two vertices ([BOP-fmt]: "the largest distance between any pair of model
    vertices"), exact: the farthest pair lies on the convex hull, whose vertices are compared all-pairs.
    (N, 3) -> float, in V's units."""
    V = np.asarray(V, dtype=np.float64)
    if len(V) < 2:
        return 0.0
    return max_pairwise_distance(hull_vertices(V))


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
