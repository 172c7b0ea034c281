"""UVs for meshes without usable ones (xatlas, planar fallback) and baking their appearance into a texture."""

from __future__ import annotations

import numpy as np


# ---------------------------------------------------------------------------------------------------- UVs
def _unwrap(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
    """UV-unwrap a mesh V (N, 3), F (F, 3).

    Returns:
        (V' (M, 3) with seam vertices duplicated, F' (F, 3) in the same face order, uv (M, 2) in [0, 1],
        vmap (M,) index of each new vertex in V, method): ``"xatlas"`` (charts packed with a 4-texel gutter at
        1024 px so textures baked or blended onto them do not bleed across charts), or ``"planar"`` (projection
        on the two widest axes) when xatlas is missing or fails.
    """
    try:
        import xatlas

        atlas = xatlas.Atlas()
        atlas.add_mesh(V.astype(np.float32), F.astype(np.uint32))
        pack = xatlas.PackOptions()
        pack.resolution, pack.padding = 1024, 4
        atlas.generate(pack_options=pack)
        vmap, idx, uvs = atlas[0]
        vmap = vmap.astype(np.int64)
        if len(idx) == len(F) and np.all(np.isfinite(uvs)):
            return V[vmap], idx.astype(np.int64), uvs.astype(np.float64), vmap, "xatlas"
    except Exception:  # xatlas is a C++ extension: any failure means "use the fallback"
        pass
    ax = np.argsort(np.ptp(V, axis=0))[::-1][:2]
    P = V[:, ax]
    span = np.maximum(np.ptp(P, axis=0), 1e-12)
    return V, F, (P - P.min(axis=0)) / span, np.arange(len(V)), "planar"


def _rasterize_uv(uv: np.ndarray, F: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Which face covers each texel of a size x size texture, and where.

    Texel (row r, column c) has its centre at ``u = (c + 0.5) / S``, ``v = 1 - (r + 0.5) / S`` (row 0 at v = 1:
    the OBJ / Blender convention, v up). uv (M, 2), F (F, 3).

    Returns:
        face (S, S) int64, -1 where no face covers the texel centre; bary (S, S, 3) float32 barycentric weights.
    """
    S = int(size)
    P = np.stack([uv[:, 0] * S - 0.5, (1.0 - uv[:, 1]) * S - 0.5], axis=1)
    T = P[F]  # (F, 3, 2) pixel-space triangle corners (x = column, y = row)
    lo = np.clip(np.floor(T.min(axis=1)).astype(np.int64), 0, S - 1)
    hi = np.clip(np.ceil(T.max(axis=1)).astype(np.int64), 0, S - 1)
    wh = hi - lo + 1
    order = np.argsort(wh[:, 0] * wh[:, 1], kind="stable")  # similar-size boxes batch together
    face = np.full((S, S), -1, dtype=np.int64)
    bary = np.zeros((S, S, 3), dtype=np.float32)
    budget = 1 << 22  # texels evaluated per batch: bounds memory to ~100 MB
    i, n = 0, len(F)
    while i < n:
        k = min(n - i, 65536)
        mw = np.maximum.accumulate(wh[order[i : i + k], 0])
        mh = np.maximum.accumulate(wh[order[i : i + k], 1])
        k = max(1, int(np.searchsorted(np.arange(1, k + 1) * mw * mh, budget, side="right")))
        idx = order[i : i + k]
        W, H = int(mw[k - 1]), int(mh[k - 1])
        gx = lo[idx, 0][:, None, None] + np.arange(W)[None, None, :]  # (k, 1, W)
        gy = lo[idx, 1][:, None, None] + np.arange(H)[None, :, None]  # (k, H, 1)
        a, b, c = T[idx, 0], T[idx, 1], T[idx, 2]  # (k, 2)
        e1, e2 = b - a, c - a
        det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
        det = np.where(np.abs(det) > 1e-12, det, np.nan)[:, None, None]  # degenerate UV triangles cover nothing
        px, py = gx - a[:, 0, None, None], gy - a[:, 1, None, None]
        l1 = (px * e2[:, 1, None, None] - e2[:, 0, None, None] * py) / det
        l2 = (e1[:, 0, None, None] * py - px * e1[:, 1, None, None]) / det
        l0 = 1.0 - l1 - l2
        eps = 1e-6
        inside = (l0 >= -eps) & (l1 >= -eps) & (l2 >= -eps)
        inside &= (gx <= hi[idx, 0][:, None, None]) & (gy <= hi[idx, 1][:, None, None])
        kk, yy, xx = np.nonzero(inside)
        Y, X = gy[kk, yy, 0], gx[kk, 0, xx]
        face[Y, X] = idx[kk]
        bary[Y, X] = np.stack([l0[kk, yy, xx], l1[kk, yy, xx], l2[kk, yy, xx]], axis=1)
        i += k
    return face, bary


def _dilate(tex: np.ndarray, filled: np.ndarray, steps: int) -> np.ndarray:
    """Grow filled texels into empty ones (mean of filled 4-neighbours), ``steps`` times: a gutter so bilinear
    filtering and mip-mapping at chart borders do not pull in the empty background."""
    tex = tex.astype(np.float32)
    filled = filled.copy()
    for _ in range(steps):
        if filled.all():
            break
        acc = np.zeros_like(tex)
        cnt = np.zeros(filled.shape, dtype=np.float32)
        for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
            m = np.roll(filled, shift, axis=axis)
            acc += np.roll(tex, shift, axis=axis) * m[..., None]
            cnt += m
        new = ~filled & (cnt > 0)
        tex[new] = acc[new] / cnt[new][:, None]
        filled |= new
    return tex


def bake_texture(uv_new: np.ndarray, F: np.ndarray, size: int, *, uv_old: np.ndarray | None = None,
                 image: np.ndarray | None = None, vertex_colors: np.ndarray | None = None,
                 face_colors: np.ndarray | None = None) -> np.ndarray:
    """Re-bake a mesh's appearance into a texture laid out by new UVs (after unwrapping).

    Exactly one source: ``uv_old`` (M, 2) + ``image`` (h, w, 3) uint8 (nearest texel, UVs wrapped so tiled
    textures stay tiled), ``vertex_colors`` (M, 3) uint8 (interpolated), or ``face_colors`` (F, 3) uint8 (flat).
    uv_new (M, 2) and F (F, 3) describe the new layout; every array is indexed by the *new* vertices/faces.

    Returns:
        (size, size, 3) uint8 texture, row 0 at v = 1 (``_rasterize_uv``'s convention).
    """
    face, bary = _rasterize_uv(uv_new, F, size)
    hit = face >= 0
    f = face[hit]
    w = bary[hit][..., None]  # (n, 3, 1)
    if image is not None and uv_old is not None:
        uvo = (uv_old[F[f]] * w).sum(axis=1)  # (n, 2)
        h, wd = image.shape[:2]
        col = np.clip(np.floor(np.mod(uvo[:, 0], 1.0) * wd), 0, wd - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - np.mod(uvo[:, 1], 1.0)) * h), 0, h - 1).astype(np.int64)
        vals = image[row, col, :3].astype(np.float32)
    elif vertex_colors is not None:
        vals = (vertex_colors[F[f]].astype(np.float32) * w).sum(axis=1)
    elif face_colors is not None:
        vals = face_colors[f].astype(np.float32)
    else:
        raise ValueError("bake_texture: give uv_old + image, vertex_colors or face_colors")
    tex = np.zeros((size, size, 3), dtype=np.float32)
    tex[hit] = vals
    if hit.any():
        tex[~hit] = vals.mean(axis=0)  # beyond the gutter: the mean colour, never black seams
        tex = _dilate(np.where(hit[..., None], tex, 0), hit, steps=8)
        tex[~hit & (tex.sum(axis=2) == 0)] = vals.mean(axis=0)
    return np.clip(np.round(tex), 0, 255).astype(np.uint8)


