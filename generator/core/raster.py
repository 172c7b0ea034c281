"""A small, exact z-buffer rasteriser in numpy: the geometric reference the renders are checked against.

It uses ``generator.core.conventions`` (OpenCV camera, pixel centres at integer coordinates, planar depth) and answers
"which triangle does the ray through the centre of pixel (v, u) hit first, at what planar depth, with which
barycentric coordinates". It serves three purposes:

* the reference in the geometry tests (project the canonical mesh with K and ``T_cam_obj``, compare with the
  rendered instance mask and depth),
* the ``FakeRenderer`` used by tests that have no Blender,
* unoccluded pixel counts (``px_count_all``) without a second path-traced render: rasterising one object alone is
  milliseconds, a Cycles render is seconds.

Triangles are vectorised in chunks of similar screen size (no Python loop per triangle). Depth and attributes are
interpolated perspective-correctly; triangles crossing the near plane are dropped (objects in our scenes are far
from the camera's near plane).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from generator.core.conventions import _check_K
from generator.core.coverage import coverage_counts

__all__ = ["Raster", "interpolate", "rasterize", "rasterize_many", "unoccluded_pixel_counts"]


@dataclass
class Raster:
    """Result of rasterising triangles into an H x W image.

    depth: (H, W) float64 planar z in metres, ``inf`` where no triangle covers the pixel centre.
    tri: (H, W) int64 index of the visible triangle, -1 where none.
    bary: (H, W, 3) float64 perspective-correct barycentric weights of the visible triangle's vertices.
    """

    depth: np.ndarray
    tri: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.tri >= 0


def rasterize(
    V_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    near: float = 1e-3,
    max_candidates: int = 4_000_000,
) -> Raster:
    """Rasterise triangles given in camera coordinates.

    Args:
        V_cam: (N, 3) vertices in the OpenCV camera frame, metres.
        faces: (F, 3) integer vertex indices.
        K: (3, 3) intrinsics (pixel centres at integer coordinates).
        height, width: image size in pixels.
        near: triangles with any vertex at z < near are dropped.
        max_candidates: memory bound (candidate pixel tests held at once).
    """
    K = _check_K(K)
    V = np.asarray(V_cam, dtype=np.float64)
    Fc = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or Fc.ndim != 2 or Fc.shape[1] != 3:
        raise ValueError(f"rasterize: need V (N,3) and faces (F,3), got {V.shape}, {Fc.shape}")
    H, W = int(height), int(width)
    depth = np.full(H * W, np.inf)
    tri = np.full(H * W, -1, dtype=np.int64)
    bary = np.zeros((H * W, 3))
    if len(Fc) == 0:
        return Raster(depth.reshape(H, W), tri.reshape(H, W), bary.reshape(H, W, 3))

    z = V[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * V[:, 0] / z + K[0, 1] * V[:, 1] / z + K[0, 2]
        v = K[1, 1] * V[:, 1] / z + K[1, 2]
    fz = z[Fc]  # (F, 3)
    keep = np.all(fz >= near, axis=1)
    fu, fv = u[Fc], v[Fc]
    # Pixel-centre bounding boxes (centres at integers): the pixels whose centres can lie inside.
    u0 = np.clip(np.ceil(fu.min(1)), 0, W - 1)
    u1 = np.clip(np.floor(fu.max(1)), 0, W - 1)
    v0 = np.clip(np.ceil(fv.min(1)), 0, H - 1)
    v1 = np.clip(np.floor(fv.max(1)), 0, H - 1)
    keep &= (fu.max(1) >= 0) & (fu.min(1) <= W - 1) & (fv.max(1) >= 0) & (fv.min(1) <= H - 1)
    keep &= (u1 >= u0) & (v1 >= v0)
    # Signed double area; degenerate (zero-area) triangles cover no pixel centre.
    area = (fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0]) - (fu[:, 2] - fu[:, 0]) * (fv[:, 1] - fv[:, 0])
    keep &= np.abs(area) > 1e-12
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        return Raster(depth.reshape(H, W), tri.reshape(H, W), bary.reshape(H, W, 3))
    bw = (u1 - u0 + 1).astype(np.int64)
    bh = (v1 - v0 + 1).astype(np.int64)
    side = np.maximum(bw, bh)[idx]
    idx = idx[np.argsort(side, kind="stable")]
    side = np.maximum(bw, bh)[idx]

    start = 0
    while start < len(idx):
        # The longest run of triangles whose s x s windows (s: the run's largest side; sides are sorted) fit in
        # max_candidates. Chunks do not change the result: a z tie goes to the earlier triangle within and across
        # them. (Windows of the side of a triangle up to max_candidates ahead made runs of small triangles before
        # a large one cost s^2 each: minutes for a 640x480 scene with a floor.)
        ahead = side[start:start + max_candidates]
        cost = np.arange(1, len(ahead) + 1) * ahead * ahead  # non-decreasing
        stop = start + max(1, int(np.searchsorted(cost, max_candidates, side="right")))
        s = int(side[stop - 1])
        t = idx[start:stop]
        start = stop
        oy, ox = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
        px = u0[t][:, None, None] + ox[None]  # (C, s, s) candidate pixel centres
        py = v0[t][:, None, None] + oy[None]
        inside = (px <= u1[t][:, None, None]) & (py <= v1[t][:, None, None])
        a = area[t][:, None, None]
        uu, vv = fu[t], fv[t]
        # Screen-space barycentrics of the pixel centre.
        l0 = ((uu[:, 1, None, None] - px) * (vv[:, 2, None, None] - py)
              - (uu[:, 2, None, None] - px) * (vv[:, 1, None, None] - py)) / a
        l1 = ((uu[:, 2, None, None] - px) * (vv[:, 0, None, None] - py)
              - (uu[:, 0, None, None] - px) * (vv[:, 2, None, None] - py)) / a
        l2 = 1.0 - l0 - l1
        eps = -1e-9  # pixel centres exactly on a shared edge are covered by both triangles; the z-test decides
        inside &= (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        ci, cy, cx = np.nonzero(inside)
        if len(ci) == 0:
            continue
        L = np.stack([l0[ci, cy, cx], l1[ci, cy, cx], l2[ci, cy, cx]], axis=1)
        tz = fz[t[ci]]
        inv_z = (L / tz).sum(1)  # perspective-correct: 1/z is affine in screen space
        zc = 1.0 / inv_z
        Lp = (L / tz) * zc[:, None]  # perspective-correct barycentrics
        pix = (py[ci, cy, cx] * W + px[ci, cy, cx]).astype(np.int64)
        order = np.lexsort((zc, pix))
        ps = pix[order]
        first = np.ones(len(ps), dtype=bool)
        first[1:] = ps[1:] != ps[:-1]
        sel = order[first]
        p = pix[sel]
        better = zc[sel] < depth[p]
        p, sel = p[better], sel[better]
        depth[p] = zc[sel]
        tri[p] = t[ci[sel]]
        bary[p] = Lp[sel]
    return Raster(depth.reshape(H, W), tri.reshape(H, W), bary.reshape(H, W, 3))


def unoccluded_pixel_counts(
    meshes: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray, height: int, width: int, near: float = 1e-3
) -> np.ndarray:
    """``px_count_all`` of one view: the pixels each mesh (V_cam (N,3), faces (F,3)) covers rasterised alone
    (nothing occludes it) -> (len(meshes),) int32. What both renderers report (``generator.core.spec``). Counted
    by ``generator.core.coverage`` (bit-identical to ``rasterize(...).mask``, without its depth and z-buffer)."""
    return coverage_counts(meshes, K, height, width, near=near)


def rasterize_many(
    meshes: list[tuple[np.ndarray, np.ndarray]],
    K: np.ndarray,
    height: int,
    width: int,
    near: float = 1e-3,
) -> tuple[Raster, np.ndarray, np.ndarray]:
    """Rasterise several meshes (each (V_cam (N,3), faces (F,3))) into one z-buffer.

    Returns the combined ``Raster`` (triangle indices refer to the concatenation), ``owner`` (H, W) int64 — the
    index in ``meshes`` of the visible surface, -1 where none — and ``tri_offsets`` (len(meshes)+1,) to map a
    global triangle index back to a mesh's own.
    """
    verts, faces, offsets, v_off = [], [], [0], 0
    for V, Fm in meshes:
        verts.append(np.asarray(V, dtype=np.float64))
        faces.append(np.asarray(Fm, dtype=np.int64) + v_off)
        v_off += len(V)
        offsets.append(offsets[-1] + len(Fm))
    V_all = np.concatenate(verts) if verts else np.zeros((0, 3))
    F_all = np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64)
    r = rasterize(V_all, F_all, K, height, width, near=near)
    tri_offsets = np.asarray(offsets, dtype=np.int64)
    owner = np.where(r.tri >= 0, np.searchsorted(tri_offsets, r.tri, side="right") - 1, -1)
    return r, owner, tri_offsets


def interpolate(r: Raster, faces: np.ndarray, attr: np.ndarray) -> np.ndarray:
    """Interpolate per-vertex attributes (N, C) at the visible surface -> (H, W, C); 0 where nothing is visible."""
    Fm = np.asarray(faces, dtype=np.int64)
    attr = np.asarray(attr, dtype=np.float64)
    H, W = r.tri.shape
    out = np.zeros((H, W, attr.shape[1]))
    m = r.tri >= 0
    fv = Fm[r.tri[m]]  # (P, 3)
    out[m] = np.einsum("pk,pkc->pc", r.bary[m], attr[fv])
    return out
