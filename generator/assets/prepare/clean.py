"""Geometry checks and repairs (NaN, degenerate, decimation), the exact diameter, loading raw meshes with trimesh."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from generator.assets.meshes import MESH_EXTENSIONS
from generator.assets.prepare.params import (
    _IMAGE_COPY_SUFFIXES,
    _TEXT_SUFFIXES,
    MeshRejectedError,
    PrepareParams,
    _obj_sidecars,
)
from generator.core.mesh import max_pairwise_distance, mesh_diameter  # noqa: F401 (re-exported)


# ---------------------------------------------------------------------------------------------------- geometry
def _face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F,) triangle areas of faces F (F, 3) over points V (N, 2 or 3)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    if V.shape[1] == 2:
        e1, e2 = b - a, c - a
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def uv_coverage(V: np.ndarray, F: np.ndarray, uv: np.ndarray | None) -> float:
    """Fraction (0..1) of the surface area whose UV triangles are non-degenerate; 0 when ``uv`` is missing,
    not vertex-aligned (N, 2) or non-finite. A mesh with all-zero UVs (trimesh's filler for untextured parts)
    scores 0."""
    if uv is None or uv.shape != (len(V), 2) or not np.all(np.isfinite(uv)) or len(F) == 0:
        return 0.0
    area3 = _face_areas(V, F)
    total = float(area3.sum())
    if total <= 0:
        return 0.0
    span = float(np.max(np.ptp(uv, axis=0)))
    if span <= 0:
        return 0.0
    good = _face_areas(uv, F) > 1e-12 * span * span
    return float(area3[good].sum() / total)


def decimate_vertex_clustering(V: np.ndarray, F: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a mesh below ``max_faces`` faces by vertex clustering (Rossignac & Borrel 1993): snap vertices to a
    uniform grid, merge each cell to its mean, drop collapsed and duplicate faces. The grid is coarsened until
    the limit holds. V (N, 3) float64, F (F, 3) int64 -> (V', F'). Crude but dependency-free (trimesh's quadric
    decimation needs the optional ``fast_simplification`` package).

    Raises:
        MeshRejectedError("too_many_faces"): even the coarsest grid leaves too many faces, or none at all.
    """
    lo = V.min(axis=0)
    ext = float(np.max(V.max(axis=0) - lo))
    # cells along the longest side: start where a surface mesh has ~max_faces faces (~2 per cell per side^2)
    cells = max(4, int(np.sqrt(max_faces / 2.0) * 2))
    while cells >= 4:
        key = np.floor((V - lo) / (ext / cells)).astype(np.int64)
        key = np.minimum(key, cells - 1)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        n = int(inv.max()) + 1
        counts = np.bincount(inv, minlength=n).astype(np.float64)
        newV = np.stack([np.bincount(inv, weights=V[:, k], minlength=n) for k in range(3)], axis=1) / counts[:, None]
        newF = inv[F]
        keep = (newF[:, 0] != newF[:, 1]) & (newF[:, 1] != newF[:, 2]) & (newF[:, 0] != newF[:, 2])
        newF = newF[keep]
        if len(newF):
            _, first = np.unique(np.sort(newF, axis=1), axis=0, return_index=True)
            newF = newF[np.sort(first)]
        if 0 < len(newF) <= max_faces:
            used = np.unique(newF)
            remap = np.full(n, -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            return newV[used], remap[newF]
        cells = int(cells / 1.4)
    raise MeshRejectedError("too_many_faces", f"{len(F)} faces > max_faces={max_faces} and decimation failed")


def clean_mesh(
    V: np.ndarray, F: np.ndarray, uv: np.ndarray | None = None, params: PrepareParams | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[str]]:
    """Repair what can be repaired, reject the rest. V (N, 3), F (F, 3), uv (N, 2) | None in raw units.

    Returns:
        (V (N', 3) float64, F (F', 3) int64, uv (N', 2) | None, notes) with unreferenced vertices removed and
        one note per repair (uv is dropped, with a note, when it is misaligned, non-finite or decimated away).

    Raises:
        MeshRejectedError: ``no_geometry``, ``no_faces``, ``non_finite_vertices``, ``zero_area``, ``too_large``,
        ``too_small``, ``too_many_faces``.
    """
    c = _clean(V, F, params or PrepareParams())
    notes = list(c.notes)
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape != (len(np.asarray(V).reshape(-1, 3)), 2):
            uv, _ = None, notes.append("dropped UVs not aligned with vertices")
        elif not np.all(np.isfinite(uv)):
            uv, _ = None, notes.append("dropped non-finite UVs")
        elif c.vert_idx is None:
            uv = None
        else:
            uv = uv[c.vert_idx]
    return c.V, c.F, uv, notes


@dataclass
class _Cleaned:
    """Result of ``_clean``: the repaired mesh plus, unless it was decimated, where each vertex and face came
    from (``vert_idx`` (N',) into the input vertices, ``face_idx`` (F',) into the input faces), so per-vertex
    and per-face attributes (UVs, colours) can follow."""

    V: np.ndarray
    F: np.ndarray
    vert_idx: np.ndarray | None
    face_idx: np.ndarray | None
    notes: list[str]


def _clean(V: np.ndarray, F: np.ndarray, params: PrepareParams) -> _Cleaned:
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(F).reshape(-1, 3).astype(np.int64)
    face_idx = np.arange(len(F))
    notes: list[str] = []
    if len(V) == 0:
        raise MeshRejectedError("no_geometry", "the file holds no vertices")
    if len(F) == 0:
        raise MeshRejectedError("no_faces", f"{len(V)} vertices but no faces (a point cloud?)")

    def keep(mask: np.ndarray) -> None:
        nonlocal F, face_idx
        F, face_idx = F[mask], face_idx[mask]

    bad_idx = (F < 0).any(axis=1) | (F >= len(V)).any(axis=1)
    if bad_idx.any():
        keep(~bad_idx)
        notes.append(f"dropped {int(bad_idx.sum())} faces with out-of-range vertex indices")
        if len(F) == 0:
            raise MeshRejectedError("no_faces", "every face has an out-of-range vertex index")

    finite = np.all(np.isfinite(V), axis=1)
    if not finite.all():
        n_bad = int((~finite).sum())
        if not finite.any():
            raise MeshRejectedError("non_finite_vertices", f"all {len(V)} vertices are NaN/inf")
        touch = ~finite[F].all(axis=1)
        keep(~touch)
        if len(F) == 0:
            detail = f"{n_bad}/{len(V)} vertices NaN/inf; no face left without one"
            raise MeshRejectedError("non_finite_vertices", detail)
        notes.append(f"dropped {int(touch.sum())} faces touching {n_bad} NaN/inf vertices")

    used = np.unique(F)
    ext = float(np.max(np.ptp(V[used], axis=0)))
    # zero-area test relative to the mesh size, so it means the same for a 1 mm and a 10 km object
    degenerate = _face_areas(V, F) <= 1e-14 * max(ext, 1e-300) ** 2
    if degenerate.all():
        raise MeshRejectedError("zero_area", f"all {len(F)} faces have zero area (degenerate triangles)")
    if degenerate.any():
        keep(~degenerate)
        notes.append(f"dropped {int(degenerate.sum())} zero-area faces")

    vert_idx = np.unique(F)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[vert_idx] = np.arange(len(vert_idx))
    V, F = V[vert_idx], remap[F]

    # The size check runs on raw units, before rescaling: a "10 km" mug is a broken export, not a big mug.
    ext = float(np.max(np.ptp(V, axis=0)))
    if ext > params.max_raw_extent:
        raise MeshRejectedError("too_large", f"raw extent {ext:.4g} units > max_raw_extent {params.max_raw_extent:g}")
    if ext < params.min_raw_extent:
        raise MeshRejectedError("too_small", f"raw extent {ext:.4g} units < min_raw_extent {params.min_raw_extent:g}")

    if len(F) > params.max_faces:
        n0 = len(F)
        V, F = decimate_vertex_clustering(V, F, params.max_faces)
        notes.append(f"decimated {n0} -> {len(F)} faces (vertex clustering; source UVs/colours/texture dropped)")
        return _Cleaned(V, F, None, None, notes)
    return _Cleaned(V, F, vert_idx, face_idx, notes)


# ---------------------------------------------------------------------------------------------------- loading
@dataclass
class RawMesh:
    """A loaded source mesh in raw units: V (N, 3), F (F, 3), vertex-aligned uv (N, 2) | None, the diffuse
    texture (PIL image) if any, the texture file when it can be copied verbatim, and a base colour."""

    V: np.ndarray
    F: np.ndarray
    uv: np.ndarray | None
    image: Any = None
    texture_file: Path | None = None
    base_color: tuple[float, float, float] | None = None
    n_geometries: int = 1
    vertex_colors: np.ndarray | None = None  # (N, 3) uint8 sRGB, when not uniform (e.g. BOP-style PLY models)
    face_colors: np.ndarray | None = None  # (F, 3) uint8 sRGB, when not uniform


def _sniff(path: Path) -> None:
    """Reject files trimesh would choke on (or hang/crash) before loading them."""
    if not path.is_file():
        raise MeshRejectedError("missing_file", f"{path} does not exist")
    size = path.stat().st_size
    if size == 0:
        raise MeshRejectedError("empty_file", "the file is 0 bytes")
    suffix = path.suffix.lower()
    if suffix not in MESH_EXTENSIONS:
        raise MeshRejectedError("unsupported_format", f"suffix {suffix!r} is not one of {MESH_EXTENSIONS}")
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if suffix in _TEXT_SUFFIXES:
        # A text format with NUL bytes or many control bytes is binary data with the wrong name (bytes >= 128 are
        # allowed: UTF-8 comments and names).
        b = np.frombuffer(head, dtype=np.uint8)
        n_ctrl = int(np.count_nonzero(((b < 32) & (b != 9) & (b != 10) & (b != 13)) | (b == 127)))
        if b"\x00" in head or n_ctrl > 0.02 * len(b):
            raise MeshRejectedError("not_text", f"binary data in a {suffix} file ({n_ctrl} control bytes)")
    elif suffix == ".glb" and not head.startswith(b"glTF"):
        raise MeshRejectedError("load_error", "not a GLB file (missing 'glTF' magic)")


def _material_image(visual: Any) -> Any:
    mat = getattr(visual, "material", None)
    if mat is None:
        return None
    img = getattr(mat, "image", None)  # SimpleMaterial (OBJ)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)  # PBRMaterial (glTF)
    return img


def _material_color(visual: Any) -> tuple[float, float, float] | None:
    mat = getattr(visual, "material", None)
    col = getattr(mat, "main_color", None) if mat is not None else None
    if col is None:
        return None
    c = np.asarray(col, dtype=np.float64).reshape(-1)[:3] / 255.0
    return tuple(float(x) for x in c) if c.shape == (3,) else None


def load_raw_mesh(path: str | os.PathLike) -> RawMesh:
    """Load any supported mesh file with trimesh (``process=False``: we repair ourselves, with notes), scenes
    flattened with their transforms and concatenated (what ``force="mesh"`` does).

    Raises:
        MeshRejectedError: ``missing_file``, ``empty_file``, ``unsupported_format``, ``not_text``, ``load_error``,
        ``no_geometry``, ``no_faces``.
    """
    import trimesh

    path = Path(path)
    _sniff(path)
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises anything from ValueError to ImportError on bad input
        raise MeshRejectedError("load_error", f"trimesh could not read it: {type(e).__name__}: {e}") from e

    if isinstance(loaded, trimesh.Scene):
        parts = loaded.dump()
    else:
        parts = [loaded]
    meshes = [g for g in parts if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        n_vert = sum(len(getattr(g, "vertices", ())) for g in parts)
        if n_vert:
            raise MeshRejectedError("no_faces", f"{n_vert} vertices but no faces (a point cloud?)")
        raise MeshRejectedError("no_geometry", "no vertices or faces")
    if len(meshes) == 1:
        mesh = meshes[0]
    else:
        try:  # trimesh packs the parts' textures into one atlas when all parts are textured
            mesh = trimesh.util.concatenate(meshes)
        except Exception as e:
            raise MeshRejectedError("load_error", f"could not concatenate {len(meshes)} parts: {e}") from e

    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    uv = None
    image = None
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        if visual.uv is not None and len(visual.uv) == len(V):
            uv = np.asarray(visual.uv, dtype=np.float64)
        image = _material_image(visual)
    vertex_colors = face_colors = None
    if isinstance(visual, trimesh.visual.ColorVisuals):
        kind = visual.kind
        if kind == "vertex":
            vc = np.asarray(visual.vertex_colors)[:, :3]
            vertex_colors = vc if len(vc) == len(V) and np.ptp(vc, axis=0).max() > 0 else None
        elif kind == "face":
            fc = np.asarray(visual.face_colors)[:, :3]
            face_colors = fc if len(fc) == len(F) and np.ptp(fc, axis=0).max() > 0 else None
    texture_file = None
    if image is not None and len(meshes) == 1 and path.suffix.lower() == ".obj":
        imgs = [p for p in _obj_sidecars(path) if p.suffix.lower() in _IMAGE_COPY_SUFFIXES]
        maps = [p for p in _obj_sidecars(path) if p.suffix.lower() != ".mtl"]
        if len(maps) == 1 and len(imgs) == 1:
            texture_file = imgs[0]  # the one image the material uses: copy its bytes, no re-encoding
    base = _material_color(visual) if image is None else None
    uniform = vertex_colors is None and face_colors is None
    if image is None and isinstance(visual, trimesh.visual.ColorVisuals) and uniform:
        main = np.asarray(visual.main_color, dtype=np.float64)[:3] / 255.0
        base = tuple(float(x) for x in main)
    return RawMesh(V, F, uv, image, texture_file, base, len(meshes), vertex_colors, face_colors)


