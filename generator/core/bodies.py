"""Rigid-body geometry of a scene object for physics: its mesh vertices, the convex parts of its collision shape
and mass properties (volume, centre of mass, inertia of a uniform solid), cached per file. Pure numpy."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
import trimesh

from generator.core.conventions import (
    invert_T,
    make_T,
    transform_points,
)
from generator.core.spec import ObjectInstance


def _read_obj(path: str) -> tuple[np.ndarray, list[np.ndarray]]:
    """Minimal OBJ reader: vertices (N, 3) float64 and the parts (one int array of vertex indices per ``o``/``g``
    group that has faces, in file order; one part with every vertex if the file has no faces).

    Parts follow PyBullet's own OBJ loader (tinyobjloader), which starts a new shape at every ``o`` or ``g`` line, so
    the mass properties computed here match the compound PyBullet builds from the same file.
    """
    verts: list[tuple[float, float, float]] = []
    parts: list[set[int]] = [set()]
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                x, y, z = line.split()[1:4]
                verts.append((float(x), float(y), float(z)))
            elif line.startswith("f "):
                n = len(verts)
                for tok in line.split()[1:]:
                    i = int(tok.split("/", 1)[0])
                    parts[-1].add(i - 1 if i > 0 else n + i)  # OBJ is 1-based; negative indices count back
            elif line.startswith(("o ", "g ")) and parts[-1]:
                parts.append(set())
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError(f"{path}: no vertices")
    idx = [np.array(sorted(p), dtype=np.int64) for p in parts if p]
    return v, idx or [np.arange(len(v))]


def _load_vertices(path: str) -> np.ndarray:
    """Vertices (N, 3) float64 of a canonical mesh, object frame, metres.

    OBJ is read by ``_read_obj`` (kept local so physics does not depend on the asset module's loader; it reads the
    same ``v`` lines, so the two agree); other formats go through trimesh without processing (no merging/reordering).
    """
    if path.lower().endswith(".obj"):
        return _read_obj(path)[0]
    mesh = trimesh.load(path, force="mesh", process=False)
    return np.asarray(mesh.vertices, dtype=np.float64)


def _mass_props(points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Volume (m^3), centre of mass (3,), inertia tensor about it for density 1 (3, 3), and the hull vertices (M, 3)
    of the convex hull of ``points`` (N, 3).

    Degenerate hulls (flat or linear point sets, zero volume) fall back to the box of the points in their principal
    axes, thickened to 2 mm, so a flat mesh still gets a finite, positive inertia.
    """
    try:
        hull = trimesh.convex.convex_hull(points)
        vol = float(hull.volume)
    except Exception:  # qhull raises on coplanar/collinear input
        hull, vol = None, 0.0
    if hull is not None and vol > 1e-12:
        com, inertia = np.asarray(hull.center_mass, float), np.asarray(hull.moment_inertia, float)
        return vol, com, inertia, np.asarray(hull.vertices, float)
    mean = points.mean(axis=0)
    _, _, Vt = np.linalg.svd(points - mean, full_matrices=True)  # rows: principal directions (3, 3)
    local = (points - mean) @ Vt.T
    lo, hi = local.min(axis=0), local.max(axis=0)
    ext = np.maximum(hi - lo, 0.002)
    vol = float(np.prod(ext))
    I_local = vol / 12.0 * np.diag([ext[1] ** 2 + ext[2] ** 2, ext[0] ** 2 + ext[2] ** 2, ext[0] ** 2 + ext[1] ** 2])
    return vol, mean + Vt.T @ ((lo + hi) / 2.0), Vt.T @ I_local @ Vt, points


@dataclass(frozen=True)
class _ObjectGeometry:
    """What physics needs of one (mesh, collision file) pair, all in the object frame unless noted.

    ``vertices`` (N, 3): canonical mesh. ``sphere_center`` (3,), ``sphere_radius``: a bounding sphere of it.
    ``T_obj_body`` (4, 4): pose of the body frame (centre of mass, principal axes of the collision geometry) in the
    object frame. ``inertia_per_kg`` (3,): principal moments per kilogram (m^2). ``hull_body`` (M, 3): hull vertices
    in the body frame, when the collision shape is the hull of the mesh; ``collision_path``: the convex-pieces OBJ
    otherwise.
    """

    vertices: np.ndarray
    sphere_center: np.ndarray
    sphere_radius: float
    T_obj_body: np.ndarray
    inertia_per_kg: np.ndarray
    hull_body: np.ndarray | None
    collision_path: str | None


def _file_key(path: str) -> tuple[str, int, int]:
    st = os.stat(path)
    return os.path.abspath(path), st.st_mtime_ns, st.st_size


@functools.lru_cache(maxsize=256)  # keyed on (path, mtime, size): a rewritten file is reloaded
def _geometry_cached(mesh_key: tuple[str, int, int], coll_key: tuple[str, int, int] | None) -> _ObjectGeometry:
    verts = _load_vertices(mesh_key[0])
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    center = (lo + hi) / 2.0
    radius = float(np.linalg.norm(verts - center, axis=1).max())

    if coll_key is None:
        pieces = [verts]
    else:
        cv, parts = _read_obj(coll_key[0])
        pieces = [cv[p] for p in parts]
    # Union of the pieces' hulls: volumes add, inertias move to the common centre of mass (parallel axis theorem).
    props = [_mass_props(p) for p in pieces]
    vol = sum(p[0] for p in props)
    com = sum(p[0] * p[1] for p in props) / vol
    inertia = np.zeros((3, 3))
    for v_i, c_i, I_i, _ in props:
        d = c_i - com
        inertia += I_i + v_i * (d @ d * np.eye(3) - np.outer(d, d))
    moments, axes = np.linalg.eigh(inertia / vol)  # per unit mass; columns of `axes` = principal axes (object frame)
    moments = np.maximum(moments, 1e-9)  # a needle's smallest moment can round to <= 0; Bullet needs > 0
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1.0  # a proper rotation, not a reflection
    T_obj_body = make_T(axes, com)
    hull_body = None
    if coll_key is None:
        hull_body = transform_points(invert_T(T_obj_body), props[0][3])
    for a in (verts, center, T_obj_body, moments, hull_body):
        if a is not None:
            a.setflags(write=False)  # shared through the cache: nobody may modify them
    return _ObjectGeometry(vertices=verts, sphere_center=center, sphere_radius=radius, T_obj_body=T_obj_body,
                           inertia_per_kg=moments, hull_body=hull_body,
                           collision_path=None if coll_key is None else coll_key[0])


def _geometry(obj: ObjectInstance) -> _ObjectGeometry:
    coll = _file_key(obj.collision_path) if obj.collision_path else None
    return _geometry_cached(_file_key(obj.mesh_path), coll)


