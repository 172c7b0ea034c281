"""The project's own small OBJ dialect: writer and fast numpy reader (no trimesh, importable anywhere).

Canonical meshes (``generator.assets.prepare``) and collision shapes are written in exactly this subset, so
the fake renderer and tests can load them in milliseconds:

- ``v x y z`` vertex positions in metres (object frame);
- ``vt u v`` texture coordinates, *vertex-aligned*: either none, or exactly one ``vt`` per ``v`` with the same
  index, so a vertex's UV is ``uv[i]`` (seams are represented by duplicated vertices);
- ``f a b c`` (no UVs) or ``f a/a b/b c/c`` (with UVs), 1-based, triangles only;
- ignored lines: comments ``#``, ``o`` / ``g`` (object/group names, e.g. one ``o`` per convex part of a
  collision shape), ``s``, ``mtllib``, ``usemtl``, ``vn``.

Anything else (quads, ``v/t`` index pairs that differ, negative indices) is not part of the subset and raises
``ValueError``: use trimesh for arbitrary OBJ files.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["load_obj", "write_obj"]


def write_obj(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None = None,
    *,
    mtllib: str | None = None,
    material: str | None = None,
    object_name: str | None = None,
    header: str | None = None,
) -> None:
    """Write a triangle mesh in the subset described in the module docstring, atomically (temp file + rename).

    Args:
        path: output ``.obj`` path.
        vertices: (N, 3) float, metres.
        faces: (F, 3) int, 0-based vertex indices.
        uv: optional (N, 2) float, one texture coordinate per vertex (``v`` up, OBJ convention).
        mtllib / material: optional ``mtllib`` file name and ``usemtl`` name (ignored by ``load_obj``; lets other
            viewers find the texture).
        object_name: optional ``o`` line.
        header: optional comment text (one ``#`` line per line of text).
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"write_obj: vertices must be (N,3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"write_obj: faces must be (F,3) triangles, got {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"write_obj: faces must be integers, got {F.dtype}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"write_obj: face index out of range [0, {len(V)})")
    if not np.all(np.isfinite(V)):
        raise ValueError("write_obj: non-finite vertex coordinates")
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(V), 2):
            raise ValueError(f"write_obj: uv must be (N,2) with N={len(V)} (vertex-aligned), got {uv.shape}")
        if not np.all(np.isfinite(uv)):
            raise ValueError("write_obj: non-finite uv")

    parts: list[str] = []
    if header:
        parts.extend(f"# {line}\n" for line in header.splitlines())
    if mtllib:
        parts.append(f"mtllib {mtllib}\n")
    if object_name:
        parts.append(f"o {object_name}\n")
    # %.9g keeps ~1e-9 relative precision: sub-micron for objects of a few decimetres.
    if len(V):
        parts.append("\n".join(f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in V.tolist()) + "\n")
    if uv is not None and len(uv):
        parts.append("\n".join(f"vt {a:.7g} {b:.7g}" for a, b in uv.tolist()) + "\n")
    if material:
        parts.append(f"usemtl {material}\n")
    F1 = (F.astype(np.int64) + 1).tolist()
    if len(F1):
        if uv is not None:
            parts.append("\n".join(f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in F1) + "\n")
        else:
            parts.append("\n".join(f"f {a} {b} {c}" for a, b, c in F1) + "\n")

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text("".join(parts), encoding="ascii")
    os.replace(tmp, path)


def load_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read an OBJ in the project's subset (see module docstring).

    Returns:
        vertices: (N, 3) float64, file units (metres for canonical meshes).
        faces: (F, 3) int64, 0-based.
        uv: (N, 2) float64 vertex-aligned texture coordinates, or None when the file has no ``vt`` lines.

    Raises:
        ValueError: on anything outside the subset (non-triangles, ``a/b`` with ``a != b``, index out of range,
            ``vt`` count different from ``v`` count).
    """
    text = Path(path).read_text(encoding="ascii", errors="strict")
    v_rows: list[str] = []
    vt_rows: list[str] = []
    f_rows: list[str] = []
    for line in text.splitlines():
        if line.startswith("v "):
            v_rows.append(line[2:])
        elif line.startswith("vt "):
            vt_rows.append(line[3:])
        elif line.startswith("f "):
            f_rows.append(line[2:])
        # everything else ('#', 'o', 'g', 's', 'mtllib', 'usemtl', 'vn', blank) carries nothing we use

    V = _parse_floats(v_rows, 3, "v", path)
    uv = _parse_floats(vt_rows, 2, "vt", path) if vt_rows else None
    if uv is not None and len(uv) != len(V):
        raise ValueError(f"{path}: {len(uv)} vt for {len(V)} v: not vertex-aligned")

    if f_rows:
        # Tokens are either 'a' or 'a/a'; splitting on '/' as well gives 3 or 6 integers per face.
        first = f_rows[0].split()
        per_face = 6 if "/" in first[0] else 3
        flat = " ".join(f_rows).replace("/", " ").split()
        if len(flat) != per_face * len(f_rows):
            raise ValueError(f"{path}: faces must all be triangles written the same way ('a b c' or 'a/a b/b c/c')")
        idx = np.array(flat, dtype=np.int64).reshape(len(f_rows), per_face)
        if per_face == 6:
            if not np.array_equal(idx[:, 0::2], idx[:, 1::2]):
                raise ValueError(f"{path}: face 'v/vt' indices differ: not vertex-aligned")
            idx = idx[:, 0::2]
        F = idx - 1
        if F.min() < 0 or F.max() >= len(V):
            raise ValueError(f"{path}: face index out of range [1, {len(V)}] (negative indices are not supported)")
    else:
        F = np.zeros((0, 3), dtype=np.int64)
    return V, F, uv


def _parse_floats(rows: list[str], width: int, tag: str, path: str | os.PathLike) -> np.ndarray:
    if not rows:
        return np.zeros((0, width), dtype=np.float64)
    flat = " ".join(rows).split()
    if len(flat) != width * len(rows):
        # 'v x y z w' or 'vt u v w' would break the fixed width; we never write those.
        raise ValueError(f"{path}: every '{tag}' line must have exactly {width} numbers")
    return np.array(flat, dtype=np.float64).reshape(len(rows), width)
