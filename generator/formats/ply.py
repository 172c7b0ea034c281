"""PLY meshes as BOP stores its models: the writer (``write_ply``, what ``export-bop`` writes: ASCII, vertex normals,
per-vertex UVs, ``TextureFile``) and a reader for every PLY a BOP dataset may hold (ASCII or binary, per-vertex or
per-face UVs). Pure numpy; units are the file's (mm for BOP models)."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.files import atomic_write_bytes
from generator.formats.layout import ShardFormatError

__all__ = ["BopFormatError", "PlyMesh", "load_ply", "read_ply", "write_ply"]


class BopFormatError(ShardFormatError):
    """A BOP folder or file is missing or malformed. The message names the file (a ``ShardFormatError``, so the
    CLIs report it like a bad shard)."""


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
_UV_NAMES = (("texture_u", "texture_v"), ("u", "v"), ("s", "t"), ("texture_s", "texture_t"))


@dataclass
class PlyMesh:
    """A triangle mesh read from PLY, in the file's units (mm for BOP models).

    vertices: (N, 3) float64. faces: (M, 3) int64, 0-based (polygons fan-triangulated). normals: (N, 3) float64
    or None. uv: (N, 2) float64 per-vertex texture coordinates or None (per-face ``texcoord`` is converted to
    per-vertex by un-welding the vertices). texture_file: the ``comment TextureFile`` name, relative to the PLY.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture_file: str | None = None
    comments: list[str] = field(default_factory=list)


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str, str | None]]  # (name, value dtype, list-count dtype or None)


def _parse_ply_header(data: bytes, path: Path) -> tuple[str, list[_PlyElement], list[str], int]:
    if not data.startswith(b"ply"):
        raise BopFormatError(f"{path}: not a PLY file")
    m = re.search(rb"end_header[ \t]*\r?\n", data)
    if m is None:
        raise BopFormatError(f"{path}: PLY header has no end_header")
    lines = data[: m.start()].decode("ascii", errors="replace").splitlines()
    fmt = ""
    elements: list[_PlyElement] = []
    comments: list[str] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(tok) > 1 else "")
        elif tok[0] == "element" and len(tok) == 3:
            elements.append(_PlyElement(tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            try:
                if tok[1] == "list" and len(tok) == 5:
                    elements[-1].props.append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
                elif len(tok) == 3:
                    elements[-1].props.append((tok[2], _PLY_TYPES[tok[1]], None))
                else:
                    raise KeyError(line)
            except KeyError as e:
                raise BopFormatError(f"{path}: unsupported PLY property line {line!r}") from e
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise BopFormatError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, comments, m.end()


def _read_element_ascii(el: _PlyElement, tok: list[bytes], pos: int, path: Path) -> tuple[dict[str, Any], int]:
    """Columns of one element from the ASCII token stream starting at ``pos``. List columns are (count, k) arrays
    when every row has the same length k, else lists of arrays."""
    n, props = el.count, el.props
    if all(p[2] is None for p in props):
        w = len(props)
        if pos + n * w > len(tok):
            raise BopFormatError(f"{path}: PLY data ends inside element {el.name!r}")
        a = np.array(tok[pos:pos + n * w], dtype=np.float64).reshape(n, w)
        return {p[0]: a[:, i] for i, p in enumerate(props)}, pos + n * w
    # Fast path: every list has the length of the first row's (triangles); verified, else row by row.
    if n and all(p[2] is not None for p in props):
        lens, q = [], pos
        for _ in props:
            lens.append(int(tok[q]))
            q += 1 + lens[-1]
        w = q - pos
        if pos + n * w <= len(tok):
            a = np.array(tok[pos:pos + n * w], dtype=np.float64).reshape(n, w)
            cols, c, ok = {}, 0, True
            for (name, _, _), k in zip(props, lens, strict=True):
                ok &= bool(np.all(a[:, c] == k))
                cols[name] = a[:, c + 1:c + 1 + k]
                c += 1 + k
            if ok:
                return cols, pos + n * w
    out: dict[str, list[Any]] = {p[0]: [] for p in props}
    for _ in range(n):
        for name, _, cnt in props:
            if cnt is None:
                out[name].append(float(tok[pos]))
                pos += 1
            else:
                k = int(tok[pos])
                out[name].append(np.array(tok[pos + 1:pos + 1 + k], dtype=np.float64))
                pos += 1 + k
    return {k: (np.array(v) if v and np.ndim(v[0]) == 0 else v) for k, v in out.items()}, pos


def _read_element_binary(el: _PlyElement, data: bytes, pos: int, endian: str,
                         path: Path) -> tuple[dict[str, Any], int]:
    n, props = el.count, el.props
    try:
        if all(p[2] is None for p in props):
            dt = np.dtype([(p[0], endian + p[1]) for p in props])
            a = np.frombuffer(data, dtype=dt, count=n, offset=pos)
            return {p[0]: a[p[0]].astype(np.float64) for p in props}, pos + n * dt.itemsize
        if n == 0:
            return {p[0]: np.zeros((0, 0)) for p in props}, pos
        # Fast path: fixed list lengths taken from the first row, verified on every row.
        fields, q = [], pos
        for name, vt, cnt in props:
            if cnt is None:
                fields.append((name, endian + vt))
                q += np.dtype(vt).itemsize
            else:
                k = int(np.frombuffer(data, dtype=endian + cnt, count=1, offset=q)[0])
                fields += [(f"{name}#n", endian + cnt), (name, endian + vt, (k,))]
                q += np.dtype(cnt).itemsize + k * np.dtype(vt).itemsize
        dt = np.dtype(fields)
        if pos + n * dt.itemsize <= len(data):
            a = np.frombuffer(data, dtype=dt, count=n, offset=pos)
            ok = all(np.all(a[f"{p[0]}#n"] == a.dtype[p[0]].shape[0]) for p in props if p[2] is not None)
            if ok:
                return {p[0]: a[p[0]].astype(np.float64) for p in props}, pos + n * dt.itemsize
        out: dict[str, list[Any]] = {p[0]: [] for p in props}
        for _ in range(n):  # general case, row by row
            for name, vt, cnt in props:
                if cnt is None:
                    out[name].append(float(np.frombuffer(data, dtype=endian + vt, count=1, offset=pos)[0]))
                    pos += np.dtype(vt).itemsize
                else:
                    k = int(np.frombuffer(data, dtype=endian + cnt, count=1, offset=pos)[0])
                    pos += np.dtype(cnt).itemsize
                    out[name].append(np.frombuffer(data, dtype=endian + vt, count=k, offset=pos).astype(np.float64))
                    pos += k * np.dtype(vt).itemsize
        return {k: (np.array(v) if v and np.ndim(v[0]) == 0 else v) for k, v in out.items()}, pos
    except ValueError as e:  # frombuffer past the end
        raise BopFormatError(f"{path}: PLY data ends inside element {el.name!r}") from e


def _triangulate(polys: Any, path: Path) -> np.ndarray:
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        if polys.shape[1] == 3:
            return polys.astype(np.int64)
        if polys.shape[1] < 3:
            raise BopFormatError(f"{path}: faces with fewer than 3 vertices")
        k = polys.shape[1]  # fan triangulation of convex polygons
        return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, k - 1)]).astype(np.int64)
    tris = [[p[0], p[i], p[i + 1]] for p in polys for i in range(1, len(p) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def read_ply(path: str | os.PathLike) -> PlyMesh:
    """Read a PLY mesh: ASCII or binary (little or big endian); vertex ``x y z`` (+ ``nx ny nz``, + ``texture_u
    texture_v`` / ``u v`` / ``s t``), faces ``vertex_indices`` (or ``vertex_index``), optional per-face
    ``texcoord``; other elements and properties are skipped. Units are the file's (mm for BOP models)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as e:
        raise BopFormatError(f"{path}: missing") from e
    fmt, elements, comments, pos = _parse_ply_header(data, path)
    cols: dict[str, dict[str, Any]] = {}
    if fmt == "ascii":
        tok = data[pos:].split()
        p = 0
        for el in elements:
            cols[el.name], p = _read_element_ascii(el, tok, p, path)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        for el in elements:
            cols[el.name], pos = _read_element_binary(el, data, pos, endian, path)
    v = cols.get("vertex")
    if v is None or not all(k in v for k in ("x", "y", "z")):
        raise BopFormatError(f"{path}: PLY has no vertex x, y, z")
    V = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64).reshape(-1, 3)
    normals = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(np.float64) if all(
        k in v for k in ("nx", "ny", "nz")) else None
    uv = next((np.stack([v[a], v[b]], axis=1).astype(np.float64) for a, b in _UV_NAMES if a in v and b in v), None)
    fc = cols.get("face", {})
    key = "vertex_indices" if "vertex_indices" in fc else ("vertex_index" if "vertex_index" in fc else None)
    F = _triangulate(fc[key], path) if key else np.zeros((0, 3), dtype=np.int64)
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise BopFormatError(f"{path}: face index out of range [0, {len(V)})")
    tc = fc.get("texcoord")
    if uv is None and isinstance(tc, np.ndarray) and tc.ndim == 2 and tc.shape[1] == 6 and len(tc) == len(F):
        # Per-face (wedge) UVs: un-weld so every corner gets its own vertex and the UVs become per-vertex.
        V, normals = V[F].reshape(-1, 3), (normals[F].reshape(-1, 3) if normals is not None else None)
        uv = tc.reshape(-1, 2)
        F = np.arange(len(V), dtype=np.int64).reshape(-1, 3)
    tex = next((c.split(None, 1)[1].strip() for c in comments if c.startswith("TextureFile") and " " in c), None)
    return PlyMesh(vertices=V, faces=F, normals=normals, uv=uv, texture_file=tex, comments=comments)


def load_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(vertices (N, 3) float64 in the file's units, faces (M, 3) int64, uv (N, 2) | None)``, like
    ``generator.core.meshio.load_obj``."""
    m = read_ply(path)
    return m.vertices, m.faces, m.uv



def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    uv: np.ndarray | None = None,
    texture_file: str | None = None,
    binary: bool = False,
    comments: tuple[str, ...] = (),
) -> None:
    """Write a triangle mesh as PLY in the layout of BOP models (and of bop_toolkit's ``save_ply``), atomically.

    Vertex properties ``float x y z [nx ny nz] [texture_u texture_v]``, faces ``list uchar int vertex_indices``
    (types bop_toolkit's ``load_ply`` understands in binary files). ``format ascii 1.0`` (BOP's models are ASCII)
    or ``binary_little_endian 1.0``. ``texture_file`` adds ``comment TextureFile NAME`` (a path relative to the
    PLY, how BOP models name their texture).

    Args:
        vertices: (N, 3) in the file's units (the exporter passes millimetres). faces: (M, 3) int, 0-based.
        normals: optional (N, 3). uv: optional (N, 2) per-vertex texture coordinates (OBJ convention, v up).
    """
    V = np.asarray(vertices, dtype=np.float32)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"write_ply: need vertices (N,3) and faces (M,3), got {V.shape}, {F.shape}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"write_ply: face index out of range [0, {len(V)})")
    cols = [("x", V[:, 0]), ("y", V[:, 1]), ("z", V[:, 2])]
    if normals is not None:
        Nn = np.asarray(normals, dtype=np.float32).reshape(len(V), 3)
        cols += [("nx", Nn[:, 0]), ("ny", Nn[:, 1]), ("nz", Nn[:, 2])]
    if uv is not None:
        T = np.asarray(uv, dtype=np.float32).reshape(len(V), 2)
        cols += [("texture_u", T[:, 0]), ("texture_v", T[:, 1])]
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    head += [f"comment {c}" for c in comments]
    if texture_file:
        head.append(f"comment TextureFile {texture_file}")
    head.append(f"element vertex {len(V)}")
    head += [f"property float {name}" for name, _ in cols]
    head += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    header = ("\n".join(head) + "\n").encode("ascii")
    if binary:
        vdt = np.dtype([(name, "<f4") for name, _ in cols])
        va = np.empty(len(V), dtype=vdt)
        for name, c in cols:
            va[name] = c
        fa = np.empty(len(F), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        fa["n"] = 3
        fa["i"] = F.astype(np.int32)
        body = va.tobytes() + fa.tobytes()
    else:
        A = np.stack([c.astype(np.float32) for _, c in cols], axis=1)
        # %.9g prints a float32 exactly (9 significant digits round-trip any float32).
        vtxt = "\n".join(" ".join(f"{x:.9g}" for x in row) for row in A.tolist())
        ftxt = "\n".join(f"3 {a} {b} {c}" for a, b, c in F.tolist())
        body = (vtxt + ("\n" if len(V) else "") + ftxt + ("\n" if len(F) else "")).encode("ascii")
    atomic_write_bytes(Path(path), header + body)


