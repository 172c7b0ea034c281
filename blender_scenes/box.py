"""Geometry of the open box the objects rest in, in pure numpy (shared by the Blender scene and the tests).

The box is ONE triangle mesh: the floor (z = 0, ``size[0]`` x ``size[1]``, centred on the origin) and, when
``walls_visible``, four walls of height ``size[2]`` standing on the floor's edges. Walls and floor share their
corner vertices, so the mesh is watertight along the floor/wall creases (Cycles' triangle intersection is
watertight within one mesh; two separate meshes meeting at an edge could let a ray slip through). Every face's
normal points into the box. Faces are flat-shaded (``use_smooth = False``): the normals pass is the true plane
normal.

The walls' inner faces are at ``x = +-size[0] / 2`` and ``y = +-size[1] / 2``: the physics walls (any thickness)
must have their inner faces there too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from generator.core.spec import BoxSpec

__all__ = ["FLOOR", "WALL", "BoxMesh", "box_mesh"]

FLOOR = 0  #: ``material_index`` of floor faces
WALL = 1  #: ``material_index`` of wall faces


@dataclass
class BoxMesh:
    """vertices (N, 3) float64 world metres; faces (F, 3) int64; corner_uv (F, 3, 2) float64 texture coordinates
    per face corner (floor: x/y over the floor in [0, 1]; walls: along the wall and up, in [0, 1]);
    material_index (F,) int64 (``FLOOR`` or ``WALL``)."""

    vertices: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray
    material_index: np.ndarray


def box_mesh(box: BoxSpec) -> BoxMesh:
    sx, sy, h = (float(s) for s in box.size)
    if sx <= 0 or sy <= 0 or h <= 0:
        raise ValueError(f"box size must be positive, got {box.size}")
    hx, hy = sx / 2, sy / 2
    floor = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])  # counter-clockwise from +z
    faces = [[0, 1, 2], [0, 2, 3]]
    mat = [FLOOR, FLOOR]
    V = floor
    if box.walls_visible:
        V = np.concatenate([floor, floor + [0.0, 0.0, h]])  # top corner i + 4 above floor corner i
        for i in range(4):
            j = (i + 1) % 4
            # Edge c_i -> c_j runs counter-clockwise, so the box interior is on its left; the winding
            # (c_i, t_j, c_j), (c_i, t_i, t_j) makes the normal (t_j - c_i) x (c_j - c_i) point inwards.
            faces += [[i, j + 4, j], [i, i + 4, j + 4]]
            mat += [WALL, WALL]
    F = np.asarray(faces, dtype=np.int64)
    corner_uv = np.zeros((len(F), 3, 2))
    for k, f in enumerate(F):
        P = V[f]
        if mat[k] == FLOOR:
            corner_uv[k] = np.stack([(P[:, 0] + hx) / sx, (P[:, 1] + hy) / sy], axis=1)
        else:
            c_i = V[f[0]]  # every wall triangle starts at its wall's first floor corner
            t = P[:, :2] - c_i[:2]
            wall_len = sx if abs(t[:, 0]).max() > 1e-12 else sy
            corner_uv[k] = np.stack([np.abs(t).sum(1) / wall_len, P[:, 2] / h], axis=1)
    return BoxMesh(vertices=V, faces=F, corner_uv=corner_uv, material_index=np.asarray(mat, dtype=np.int64))
