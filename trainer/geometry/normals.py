"""Surface normals from a depth image, at given pixels: what the points carry when a dataset has no normal pass.

FFB6D (He et al., CVPR 2021, §4) feeds the point network each point's normal, computed from the depth image
(BOP datasets and our shards by default store no normal pass). ``estimate_normals_at`` does it per pixel from the
full-resolution source depth: back-project the pixel and its four neighbours (the exact camera model,
``generator.core.conventions.backproject_pixels``), take one tangent per image axis -- the central difference where
both neighbours lie on the same surface, else the one-sided difference towards the neighbour with the smaller depth
step, none where both steps exceed ``max_rel_jump`` of the depth (a silhouette: the normal would be the
background's) -- and their cross product, unit length, turned towards the camera (``n . p < 0``). Pixels with no
depth, or with no usable tangent on one axis, get 0 (the convention of ``ViewCrop.normals_at`` for "no normal").

Exact for planes (any pair of tangents spans the plane); on curved surfaces the error is that of a one-pixel finite
difference (``tests/test_trainer_normals.py`` checks both against analytic geometry).
"""

from __future__ import annotations

import numpy as np

from generator.core.conventions import backproject_pixels

__all__ = ["MAX_REL_JUMP", "estimate_normals_at"]

#: A neighbour whose depth differs from the pixel's by more than this fraction is taken to be another surface. A
#: surface seen at 80 degrees from its normal steps ~tan(80 deg) = 5.7 pixel footprints per pixel: at a footprint of
#: d / f this is 5.7 d / f, 1 % of d for f ~ 570 px and ~6 % for f ~ 100 px (a 128-px-wide render), so 10 % keeps
#: grazing surfaces of small renders while a step from an object to the table behind it (centimetres at tens of
#: centimetres) is cut.
MAX_REL_JUMP = 0.1


def estimate_normals_at(depth: np.ndarray, K: np.ndarray, v: np.ndarray, u: np.ndarray,
                        max_rel_jump: float = MAX_REL_JUMP) -> np.ndarray:
    """Camera-frame unit normals at source pixels ``(v, u)`` of a depth image (module docstring).

    Args:
        depth: (H, W) metres, 0 (or non-finite) = no depth. K: (3, 3) its intrinsics. v, u: (n,) int pixel rows and
            columns (inside the image). max_rel_jump: the largest neighbour depth step, as a fraction of the depth,
            still taken as the same surface.

    Returns:
        (n, 3) float64, 0 where no normal can be estimated.
    """
    depth = np.asarray(depth)
    H, W = depth.shape
    v = np.asarray(v, dtype=np.int64).reshape(-1)
    u = np.asarray(u, dtype=np.int64).reshape(-1)
    K = np.asarray(K, dtype=np.float64)

    def depth_at(vv: np.ndarray, uu: np.ndarray) -> np.ndarray:
        inside = (vv >= 0) & (vv < H) & (uu >= 0) & (uu < W)
        d = depth[np.clip(vv, 0, H - 1), np.clip(uu, 0, W - 1)].astype(np.float64)
        d[~inside | ~np.isfinite(d)] = 0.0
        return d

    d0 = depth_at(v, u)
    p0 = backproject_pixels(d0, K, v, u)
    limit = max_rel_jump * d0

    def tangent(dv: int, du: int) -> tuple[np.ndarray, np.ndarray]:
        """The tangent along +(dv, du) and whether one exists, per pixel."""
        d_plus, d_minus = depth_at(v + dv, u + du), depth_at(v - dv, u - du)
        step_plus = np.where(d_plus > 0, np.abs(d_plus - d0), np.inf)
        step_minus = np.where(d_minus > 0, np.abs(d_minus - d0), np.inf)
        ok_plus, ok_minus = step_plus <= limit, step_minus <= limit
        p_plus = backproject_pixels(d_plus, K, v + dv, u + du)
        p_minus = backproject_pixels(d_minus, K, v - dv, u - du)
        central = p_plus - p_minus
        forward, backward = p_plus - p0, p0 - p_minus
        use_forward = ok_plus & (~ok_minus | (step_plus <= step_minus))
        t = np.where((ok_plus & ok_minus)[:, None], central, np.where(use_forward[:, None], forward, backward))
        return t, ok_plus | ok_minus

    t_u, ok_u = tangent(0, 1)
    t_v, ok_v = tangent(1, 0)
    n = np.cross(t_u, t_v)
    norm = np.linalg.norm(n, axis=-1)
    ok = (d0 > 0) & ok_u & ok_v & (norm > 0)
    n = np.where(ok[:, None], n / np.where(norm > 0, norm, 1.0)[:, None], 0.0)
    flip = (n * p0).sum(-1) > 0  # towards the camera
    n[flip] *= -1.0
    return n
