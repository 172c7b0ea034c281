"""Procedural shapes (no download): superquadrics, boxes, cylinders and capsules with random aspect ratios, watertight,
drawn from a numpy generator. ``generator.assets.meshes.ProceduralSource`` writes them into the cache."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PROCEDURAL_KINDS", "make_procedural_mesh"]

PROCEDURAL_KINDS = ("superquadric", "box", "cylinder", "capsule")
_PROCEDURAL_VERSION = 1  # bump when make_procedural_mesh changes: new file names, so caches never mix versions


def _superquadric(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices, 1280 faces, watertight
    d = np.asarray(sphere.vertices, dtype=np.float64)
    a, b, c = 1.0, rng.uniform(0.4, 1.0), rng.uniform(0.3, 1.5)
    e1, e2 = rng.uniform(0.25, 1.6), rng.uniform(0.25, 1.6)
    # Inside-outside function F(x) = (|x/a|^(2/e2) + |y/b|^(2/e2))^(e2/e1) + |z/c|^(2/e1) (Barr 1981) is
    # homogeneous of degree 2/e1, so the surface point along unit direction d is r d with r = F(d)^(-e1/2).
    # Mapping the sphere's vertices this way keeps its (watertight) connectivity.
    with np.errstate(divide="ignore"):
        F = (np.abs(d[:, 0] / a) ** (2 / e2) + np.abs(d[:, 1] / b) ** (2 / e2)) ** (e2 / e1) + np.abs(d[:, 2] / c) ** (
            2 / e1
        )
    V = d * (F ** (-e1 / 2))[:, None]
    return V, np.asarray(sphere.faces, dtype=np.int64), {"a": a, "b": b, "c": c, "e1": e1, "e2": e2}


def make_procedural_mesh(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """One random watertight shape of ``kind`` (``PROCEDURAL_KINDS``) with random aspect ratios.

    Returns:
        vertices (N, 3) float64 in raw units (largest extent ~1-3), faces (F, 3) int64, and the sampled params.
    """
    import trimesh

    if kind == "superquadric":
        return _superquadric(rng)
    if kind == "box":
        ext = (1.0, rng.uniform(0.3, 1.0), rng.uniform(0.15, 1.0))
        m = trimesh.creation.box(extents=ext)
        params: dict[str, Any] = {"extents": list(ext)}
    elif kind == "cylinder":
        r, h = rng.uniform(0.2, 0.5), rng.uniform(0.2, 1.2)
        m = trimesh.creation.cylinder(radius=r, height=h, sections=32)
        params = {"radius": r, "height": h}
    elif kind == "capsule":
        r, h = rng.uniform(0.15, 0.4), rng.uniform(0.2, 1.0)
        m = trimesh.creation.capsule(height=h, radius=r, count=[16, 16])
        params = {"radius": r, "height": h}
    else:
        raise ValueError(f"unknown procedural kind {kind!r} (choose from {PROCEDURAL_KINDS})")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64), params
