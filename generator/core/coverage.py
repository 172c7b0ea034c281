"""Coverage masks: which pixel centres a mesh covers, alone (no occluder) — the amodal masks of the BOP export and the
unoccluded pixel counts (``px_count_all``) of both renderers.

``coverage_mask`` is bit-identical to ``generator.core.raster.rasterize(...).mask`` (the same pixel-centre rule:
the same projection, the same dropped triangles, the same screen-space edge functions evaluated with the same
floating-point operations, the same ``-1e-9`` tolerance) but computes only what a mask needs: no depth, no
barycentrics, no z-buffer sort. Each triangle's candidates are the pixel centres of its own ``bw x bh`` box (the
z-buffer rasteriser tests an ``s x s`` square per triangle, ``s`` the longer side, so long thin triangles cost it
``s / min(bw, bh)`` times more), all triangles of a mesh at once. ``tests/test_fast_raster.py`` checks the
identity on random meshes and poses; ``bench/export.py`` times it (``docs/benchmarks.md``, "export-bop").
"""

from __future__ import annotations

import numpy as np

from generator.core.conventions import _check_K

__all__ = ["coverage_counts", "coverage_mask"]


def coverage_mask(
    V_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    near: float = 1e-3,
    max_candidates: int = 2_000_000,
) -> np.ndarray:
    """(H, W) bool: the pixel centres the triangles (V_cam (N, 3) in the OpenCV camera frame, faces (F, 3)) cover;
    equal to ``rasterize(V_cam, faces, K, height, width, near).mask``. ``max_candidates`` bounds memory."""
    K = _check_K(K)
    V = np.asarray(V_cam, dtype=np.float64)
    Fc = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or Fc.ndim != 2 or Fc.shape[1] != 3:
        raise ValueError(f"coverage_mask: need V (N,3) and faces (F,3), got {V.shape}, {Fc.shape}")
    H, W = int(height), int(width)
    mask = np.zeros(H * W, dtype=bool)
    if len(Fc) == 0:
        return mask.reshape(H, W)
    # Everything up to the kept triangles is rasterize()'s own arithmetic (bit-identity depends on it).
    z = V[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * V[:, 0] / z + K[0, 1] * V[:, 1] / z + K[0, 2]
        v = K[1, 1] * V[:, 1] / z + K[1, 2]
    # Per-vertex columns (F,) instead of (F, 3) reductions: numpy reduces short rows slowly; min/max are exact.
    f0, f1, f2 = Fc[:, 0], Fc[:, 1], Fc[:, 2]
    z0, z1, z2 = z[f0], z[f1], z[f2]
    keep = (z0 >= near) & (z1 >= near) & (z2 >= near)
    a0, a1, a2 = u[f0], u[f1], u[f2]
    b0, b1, b2 = v[f0], v[f1], v[f2]
    fu_min, fu_max = np.minimum(np.minimum(a0, a1), a2), np.maximum(np.maximum(a0, a1), a2)
    fv_min, fv_max = np.minimum(np.minimum(b0, b1), b2), np.maximum(np.maximum(b0, b1), b2)
    u0 = np.clip(np.ceil(fu_min), 0, W - 1)
    u1 = np.clip(np.floor(fu_max), 0, W - 1)
    v0 = np.clip(np.ceil(fv_min), 0, H - 1)
    v1 = np.clip(np.floor(fv_max), 0, H - 1)
    keep &= (fu_max >= 0) & (fu_min <= W - 1) & (fv_max >= 0) & (fv_min <= H - 1)
    keep &= (u1 >= u0) & (v1 >= v0)
    area = (a1 - a0) * (b2 - b0) - (a2 - a0) * (b1 - b0)
    keep &= np.abs(area) > 1e-12
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        return mask.reshape(H, W)
    a0, a1, a2, b0, b1, b2 = a0[idx], a1[idx], a2[idx], b0[idx], b1[idx], b2[idx]
    z0, z1, z2, area, u0, v0 = z0[idx], z1[idx], z2[idx], area[idx], u0[idx], v0[idx]
    bw = (u1[idx] - u0 + 1).astype(np.int64)
    bh = (v1[idx] - v0 + 1).astype(np.int64)
    n = bw * bh  # pixel centres of each triangle's box
    tri = (a0, a1, a2, b0, b1, b2, z0, z1, z2, area)
    for rows in (False, True):
        sel = np.nonzero((n > SPAN_MIN_PIXELS) == rows)[0]
        ends = np.cumsum(n[sel])
        start = 0
        while start < len(sel):  # chunks of at most max_candidates box pixels (at least one triangle)
            base = int(ends[start - 1]) if start else 0
            stop = max(start + 1, int(np.searchsorted(ends, base + max_candidates, side="right")))
            t = sel[start:stop]
            start = stop
            if rows:
                t, px, py = _row_candidates(t, tri, u0, v0, bw, bh)
            else:
                t, px, py = _box_candidates(t, u0, v0, bw, n)
            pix = _covered(t, px, py, tri, W)
            mask[pix] = True
    return mask.reshape(H, W)


#: Triangles whose box holds more pixel centres than this are scanned row by row (``_row_candidates``).
SPAN_MIN_PIXELS = 48


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For runs of ``counts[i]`` items: (run index, position within the run) of every item."""
    r = np.repeat(np.arange(len(counts)), counts)
    return r, np.arange(len(r)) - np.repeat(np.cumsum(counts) - counts, counts)


def _box_candidates(t: np.ndarray, u0: np.ndarray, v0: np.ndarray, bw: np.ndarray, n: np.ndarray) -> tuple:
    """Every pixel centre of the boxes of triangles ``t``: (triangle, px, py), px/py integer-valued float64."""
    r, local = _expand(n[t])
    t = t[r]
    w = bw[t]
    oy = local // w
    return t, u0[t] + (local - oy * w), v0[t] + oy  # float64 + int64: the integer pixel centre, as in rasterize()


def _row_candidates(t: np.ndarray, tri: tuple, u0: np.ndarray, v0: np.ndarray, bw: np.ndarray,
                    bh: np.ndarray) -> tuple:
    """The pixel centres of triangles ``t`` within 2 px of the triangle on each of its box's rows (a superset of
    the covered ones: the centres this drops are more than a pixel outside, where no edge function is near its
    ``-1e-9`` tolerance): (triangle, px, py)."""
    a0, a1, a2, b0, b1, b2 = tri[:6]
    r, oy = _expand(bh[t])
    t = t[r]
    y = v0[t] + oy
    lo = np.full(len(t), np.inf)
    hi = np.full(len(t), -np.inf)
    for xa, ya, xb, yb in ((a0, b0, a1, b1), (a1, b1, a2, b2), (a2, b2, a0, b0)):
        xa, ya, xb, yb = xa[t], ya[t], xb[t], yb[t]
        on = (np.minimum(ya, yb) <= y) & (y <= np.maximum(ya, yb))  # the row meets this edge
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.clip((y - ya) / (yb - ya), 0.0, 1.0)
        x = np.where(ya == yb, xa, xa + s * (xb - xa))
        x_lo = np.where(ya == yb, np.minimum(xa, xb), x)
        x_hi = np.where(ya == yb, np.maximum(xa, xb), x)
        lo = np.where(on, np.minimum(lo, x_lo), lo)
        hi = np.where(on, np.maximum(hi, x_hi), hi)
    x0 = np.maximum(u0[t], np.ceil(lo - 2.0))
    x1 = np.minimum(u0[t] + (bw[t] - 1), np.floor(hi + 2.0))
    counts = np.maximum(x1 - x0 + 1, 0).astype(np.int64)
    r, ox = _expand(counts)
    return t[r], x0[r] + ox, y[r]


def _covered(t: np.ndarray, px: np.ndarray, py: np.ndarray, tri: tuple, W: int) -> np.ndarray:
    """Flat indices of the candidates (triangle ``t``, pixel centre ``px``, ``py``) that rasterize() would set: the
    same edge functions, in the same floating-point operations, with the same tolerance."""
    a0, a1, a2, b0, b1, b2, z0, z1, z2, area = tri
    a = area[t]
    l0 = ((a1[t] - px) * (b2[t] - py) - (a2[t] - px) * (b1[t] - py)) / a
    l1 = ((a2[t] - px) * (b0[t] - py) - (a0[t] - px) * (b2[t] - py)) / a
    l2 = 1.0 - l0 - l1
    eps = -1e-9
    inside = np.nonzero((l0 >= eps) & (l1 >= eps) & (l2 >= eps))[0]
    # rasterize() sets a pixel when its perspective-correct depth 1 / sum(l_i / z_i) is < inf.
    ti = t[inside]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_z = (l0[inside] / z0[ti] + l1[inside] / z1[ti]) + l2[inside] / z2[ti]
        inside = inside[(1.0 / inv_z) < np.inf]
    return (py[inside] * W + px[inside]).astype(np.int64)


def coverage_counts(
    meshes: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray, height: int, width: int, near: float = 1e-3
) -> np.ndarray:
    """The pixels each mesh (V_cam (N, 3), faces (F, 3)) covers alone -> (len(meshes),) int32 (``px_count_all``)."""
    counts = [int(coverage_mask(Vc, F, K, height, width, near=near).sum()) for Vc, F in meshes]
    return np.array(counts, dtype=np.int32).reshape(len(meshes))
