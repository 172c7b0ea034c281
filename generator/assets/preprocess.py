"""Raw mesh -> canonical object: metres, centred, vertex-aligned UVs, collision shape, cached by content hash.

The canonical object is what every pose in a dataset refers to (``generator.conventions``: the object frame is
the frame of the stored mesh after centring and scaling). Steps, for one ``MeshRecord``:

1. **Load** with trimesh (scenes concatenated, as ``force="mesh"`` does) after sniffing the bytes: empty files and
   binary garbage with a text suffix are rejected before trimesh sees them.
2. **Repair or reject**, every outcome recorded: faces touching NaN/inf vertices, out-of-range indices and
   zero-area faces are dropped (a note per repair); the mesh is rejected when nothing is left (``no_faces``,
   ``non_finite_vertices``, ``zero_area``), or when its *raw* extent (before any rescaling) is absurd
   (``too_large`` > ``max_raw_extent`` units, ``too_small`` < ``min_raw_extent``). More than ``max_faces`` faces:
   decimated by vertex clustering, rejected (``too_many_faces``) if that cannot get under the limit.
3. **Centre** at the bounding-box centre and **scale** to a metric diameter: ``CATEGORY_DIAMETER_M`` for known
   categories, uniform in ``size_range_m`` for the others, drawn from ``make_rng(seed, object_id)`` so an
   object's size depends only on (seed, object id). ``scale`` is the factor applied to the raw coordinates.
4. **UVs**: the source UVs when usable (finite, vertex-aligned, covering >= ``min_uv_coverage`` of the surface
   area with non-degenerate UV triangles), else an xatlas unwrap. Appearance the new UVs would lose is re-baked
   into a texture on them (``bake_texture``): a partially textured or colour-only multi-material OBJ (trimesh
   packs its materials into an atlas with degenerate UVs), per-vertex colours (BOP-style PLY) or face colours.
5. **Write** ``model.obj`` in ``generator.meshio``'s subset (metres, one ``vt`` per ``v``) + ``model.mtl`` and the
   texture image beside it when the source has one.
6. **Collision shape**: PyBullet's V-HACD (convex decomposition, one ``o`` per part) or the convex hull; V-HACD
   failures fall back to the hull, a flat mesh's hull to an inflated bounding box. Cached separately, keyed by
   the canonical mesh's hash and the collision parameters, so changing them never redoes step 1-5.

Cache layout (``<cache_dir>/objects/<hash[:20]>/``): ``model.obj``, ``model.mtl``, ``texture.*``,
``collision-<method>-<key>.obj`` (+ ``.json`` recording the method actually used), and ``prepared.json`` written
**last** by atomic rename, so a folder without it is incomplete and redone. Deterministic rejections are cached
as ``rejected.json``. The hash covers the source file's bytes, its sidecar files (MTL, textures, glTF buffers),
``PREPROCESS_VERSION``, the mesh parameters and the resolved target diameter: a second run does no work.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.assets.meshes import MESH_EXTENSIONS, MeshRecord, open_source
from generator.conventions import derive_seed
from generator.deadlines import map_with_deadline
from generator.meshio import load_obj, write_obj

__all__ = [
    "CATEGORY_DIAMETER_M",
    "PREPROCESS_VERSION",
    "MeshRejectedError",
    "PrepareParams",
    "PrepareReport",
    "PreparedObject",
    "RejectedItem",
    "bake_texture",
    "clean_mesh",
    "content_hash",
    "decimate_vertex_clustering",
    "load_obj",
    "load_raw_mesh",
    "make_collision",
    "max_pairwise_distance",
    "mesh_diameter",
    "prepare_library",
    "prepare_object",
    "target_diameter",
    "uv_coverage",
]

#: Bump whenever a change here alters the canonical output: every cache entry is then rebuilt.
PREPROCESS_VERSION = 1

#: Target diameters (max distance between two surface points) in metres, per category. Tabletop scale: large
#: real-world categories (airplane, car, sofa, ...) are scaled to toy size so they fit the ~0.6 m box.
CATEGORY_DIAMETER_M: dict[str, float] = {
    # ShapeNetCore's 55 categories (names as in generator.assets.meshes.SHAPENET_SYNSETS)
    "airplane": 0.30, "trash_bin": 0.25, "bag": 0.25, "basket": 0.25, "bathtub": 0.30, "bed": 0.30,
    "bench": 0.30, "birdhouse": 0.20, "bookshelf": 0.30, "bottle": 0.25, "bowl": 0.16, "bus": 0.30,
    "cabinet": 0.30, "camera": 0.12, "can": 0.12, "cap": 0.22, "car": 0.25, "cellphone": 0.15, "chair": 0.30,
    "clock": 0.20, "keyboard": 0.35, "dishwasher": 0.30, "display": 0.35, "earphone": 0.15, "faucet": 0.20,
    "file_cabinet": 0.30, "guitar": 0.35, "helmet": 0.28, "jar": 0.18, "knife": 0.22, "lamp": 0.30,
    "laptop": 0.35, "loudspeaker": 0.25, "mailbox": 0.25, "microphone": 0.18, "microwave": 0.30,
    "motorbike": 0.30, "mug": 0.12, "piano": 0.30, "pillow": 0.30, "pistol": 0.20, "flowerpot": 0.20,
    "printer": 0.30, "remote": 0.18, "rifle": 0.35, "rocket": 0.30, "skateboard": 0.35, "sofa": 0.30,
    "stove": 0.30, "table": 0.30, "telephone": 0.20, "tower": 0.30, "train": 0.30, "watercraft": 0.30,
    "washer": 0.30,
    # embedded pybullet_data models (generator.assets.meshes.PYBULLET_MODELS)
    "duck": 0.12, "teddy": 0.20, "ball": 0.18, "torus": 0.12, "bunny": 0.15, "sphere": 0.10, "lego": 0.06,
    "block": 0.08, "domino": 0.06, "toy": 0.08,
}  # fmt: skip

_TEXT_SUFFIXES = (".obj", ".gltf")
_IMAGE_COPY_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class PrepareParams:
    """Preprocessing parameters. All but the collision ones enter the canonical mesh's content hash."""

    max_faces: int = 100_000
    size_range_m: tuple[float, float] = (0.05, 0.30)  # diameter range for categories not in the table
    size_jitter: float = 0.0  # relative +-jitter on table diameters (0: exactly the table value)
    min_raw_extent: float = 1e-6  # raw units, checked before rescaling
    max_raw_extent: float = 1000.0
    min_uv_coverage: float = 0.95  # fraction of surface area with non-degenerate UV triangles
    collision: str = "vhacd"  # "vhacd" | "hull"
    vhacd_resolution: int = 100_000
    vhacd_concavity: float = 0.0025
    vhacd_max_vertices_per_hull: int = 64
    # Deadlines (not in any hash: they never change a prepared object). A mesh whose whole preparation takes
    # longer is rejected as ``timeout``; a V-HACD run that takes longer falls back to the convex hull.
    prepare_timeout_s: float = 120.0  # <= 0: no deadline
    vhacd_timeout_s: float = 60.0

    def mesh_key(self) -> dict[str, Any]:
        return {
            "max_faces": self.max_faces,
            "min_raw_extent": self.min_raw_extent,
            "max_raw_extent": self.max_raw_extent,
            "min_uv_coverage": self.min_uv_coverage,
        }

    def collision_key(self) -> dict[str, Any]:
        if self.collision == "hull":
            return {"collision": "hull"}
        return {
            "collision": self.collision,
            "resolution": self.vhacd_resolution,
            "concavity": self.vhacd_concavity,
            "max_vertices": self.vhacd_max_vertices_per_hull,
        }


@dataclass(frozen=True)
class PreparedObject:
    """A canonical object, ready for scenes.

    Attributes:
        mesh_path: canonical OBJ (metres, centred at its bounding-box centre, vertex-aligned UVs).
        collision_path: OBJ of convex parts (one ``o`` each) for physics, same frame and units.
        texture_path: image beside the mesh (PNG/JPG) or None when the source had no usable texture.
        scale: factor applied to the raw coordinates (after centring): ``p_canonical = scale * (p_raw - c)``.
        diameter_m: max distance between two vertices of the canonical mesh (over its convex hull's vertices).
        bbox_min, bbox_max: (3,) axis-aligned bounds of the canonical mesh, metres (``bbox_min == -bbox_max``).
        n_faces: triangles in the canonical mesh. area_m2: its surface area.
        content_hash: sha256 (hex) of source bytes + sidecars + parameters: the cache key.
        source_path: the raw mesh file.
        meta: ``uv_source`` (``source``, ``xatlas``, ``planar``, ``+baked`` when the appearance was re-baked),
            ``collision_method`` (``vhacd``, ``hull`` or ``bbox``), ``notes`` (repairs and conversions),
            ``n_vertices``, and when present ``base_color`` (linear-ish RGB in [0, 1] of an untextured
            single-material source) and ``n_source_parts``.
    """

    object_id: str
    category: str
    source: str
    mesh_path: str
    collision_path: str
    texture_path: str | None
    scale: float
    diameter_m: float
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    n_faces: int
    content_hash: str
    area_m2: float = 0.0
    source_path: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bbox_min"] = list(self.bbox_min)
        d["bbox_max"] = list(self.bbox_max)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PreparedObject:
        d = dict(d)
        d["bbox_min"] = tuple(float(x) for x in d["bbox_min"])
        d["bbox_max"] = tuple(float(x) for x in d["bbox_max"])
        return PreparedObject(**d)


@dataclass(frozen=True)
class RejectedItem:
    """A mesh that could not be prepared. ``reason`` is a short code (``empty_file``, ``not_text``,
    ``load_error``, ``no_geometry``, ``no_faces``, ``non_finite_vertices``, ``zero_area``, ``too_large``,
    ``too_small``, ``too_many_faces``, ``unsupported_format``, ``missing_file``, ``prepare_error``,
    ``worker_crashed``); ``detail`` says what was found."""

    object_id: str
    mesh_path: str
    reason: str
    detail: str


class MeshRejectedError(Exception):
    """Raised by the preprocessing steps when a mesh cannot be used; carries a ``RejectedItem`` reason code."""

    def __init__(self, reason: str, detail: str, *, cached: bool = False):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.cached = cached  # True when read back from a cached rejected.json (no work was done)


@dataclass
class PrepareReport:
    """What ``prepare_library`` did: counts, rejections with reasons, repairs per object, wall time."""

    n_records: int = 0
    n_prepared: int = 0
    n_cached: int = 0  # prepared objects and rejections served from the cache (no processing)
    rejected: list[RejectedItem] = field(default_factory=list)
    repairs: dict[str, list[str]] = field(default_factory=dict)  # object id -> repairs/conversions applied
    elapsed_s: float = 0.0

    def reasons(self) -> Counter:
        return Counter(r.reason for r in self.rejected)

    def summary(self) -> str:
        lines = [
            f"{self.n_prepared}/{self.n_records} objects prepared ({self.n_cached} from cache), "
            f"{len(self.rejected)} rejected, {len(self.repairs)} repaired, {self.elapsed_s:.1f} s"
        ]
        for reason, n in sorted(self.reasons().items()):
            lines.append(f"  rejected {reason}: {n}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------- sizes, hash
def target_diameter(category: str, object_id: str, seed: int = 0, params: PrepareParams | None = None) -> float:
    """Metric diameter (m) the object is scaled to: the category's table value (optionally jittered), else
    uniform in ``params.size_range_m``; random draws come from ``Generator(PCG64(derive_seed(seed, object_id)))``."""
    params = params or PrepareParams()
    rng = np.random.Generator(np.random.PCG64(derive_seed(seed, object_id)))
    if category in CATEGORY_DIAMETER_M:
        d = CATEGORY_DIAMETER_M[category]
        if params.size_jitter > 0:
            d *= 1.0 + rng.uniform(-params.size_jitter, params.size_jitter)
        return float(d)
    lo, hi = params.size_range_m
    if not 0 < lo <= hi:
        raise ValueError(f"size_range_m must satisfy 0 < lo <= hi, got {params.size_range_m}")
    return float(rng.uniform(lo, hi))


def _obj_sidecars(path: Path) -> list[Path]:
    """MTL files named by an OBJ and the images those MTLs reference (existing ones, in file order)."""
    out: list[Path] = []
    try:
        head = path.read_bytes()
    except OSError:
        return out
    for m in re.finditer(rb"^mtllib[ \t]+(.+?)[ \t]*$", head, flags=re.M):
        mtl = path.parent / m.group(1).decode("utf-8", "replace").strip()
        if not mtl.is_file():
            continue
        out.append(mtl)
        for line in mtl.read_text("utf-8", "replace").splitlines():
            tok = line.strip().split()
            if tok and tok[0].lower().startswith("map_") and len(tok) > 1:
                img = (mtl.parent / tok[-1].replace("\\", "/")).resolve()
                if img.is_file() and img not in out:
                    out.append(img)
    return out


def _gltf_sidecars(path: Path) -> list[Path]:
    try:
        doc = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError):
        return []
    uris = [b.get("uri") for b in doc.get("buffers", []) + doc.get("images", []) if isinstance(b, dict)]
    return [path.parent / u for u in uris if isinstance(u, str) and not u.startswith("data:")]


def _source_files(mesh_path: Path) -> list[Path]:
    suffix = mesh_path.suffix.lower()
    side = _obj_sidecars(mesh_path) if suffix == ".obj" else _gltf_sidecars(mesh_path) if suffix == ".gltf" else []
    return [mesh_path] + [p for p in side if p.is_file()]


def content_hash(record: MeshRecord, target_d: float, params: PrepareParams) -> str:
    """sha256 hex of everything the canonical mesh depends on: source bytes (mesh + sidecars), the mesh
    parameters, the resolved target diameter and ``PREPROCESS_VERSION``."""
    h = hashlib.sha256()
    h.update(f"preprocess-v{PREPROCESS_VERSION}\n".encode())
    h.update(json.dumps({**params.mesh_key(), "target_d": repr(float(target_d))}, sort_keys=True).encode())
    mesh_path = Path(record.mesh_path)
    for p in _source_files(mesh_path):
        h.update(b"\nfile:" + (p.name if p == mesh_path else os.path.relpath(p, mesh_path.parent)).encode())
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------- geometry
def max_pairwise_distance(points: np.ndarray, block: int = 2048) -> float:
    """Largest Euclidean distance between two of ``points`` (N, 3), exact, in blocks of ``block`` rows (memory
    O(block * N))."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"max_pairwise_distance: need (N,3), got {P.shape}")
    if len(P) < 2:
        return 0.0
    sq = np.einsum("ij,ij->i", P, P)
    best = 0.0
    for s in range(0, len(P), block):
        B = P[s : s + block]
        d2 = sq[s : s + block, None] + sq[None, :] - 2.0 * B @ P.T  # (b, N)
        best = max(best, float(d2.max()))
    return float(np.sqrt(max(best, 0.0)))


def _hull_vertices(V: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``V`` (N, 3); the input for flat/degenerate point sets (qhull can't)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(V) < 5:
        return V
    try:
        return V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        try:  # flat sets: joggled input still returns indices into V (options 'QJ')
            return V[ConvexHull(V, qhull_options="QJ").vertices]
        except (QhullError, ValueError):
            return V


def mesh_diameter(V: np.ndarray) -> float:
    """Diameter of a vertex set (N, 3): max pairwise distance over its convex hull's vertices (same units)."""
    return max_pairwise_distance(_hull_vertices(np.asarray(V, dtype=np.float64)))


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


def bake_texture(
    uv_new: np.ndarray,
    F: np.ndarray,
    size: int,
    *,
    uv_old: np.ndarray | None = None,
    image: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
    face_colors: np.ndarray | None = None,
) -> np.ndarray:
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


# ---------------------------------------------------------------------------------------------------- collision
def _write_hull(V: np.ndarray, out: Path) -> str:
    import trimesh

    try:
        hull = trimesh.convex.convex_hull(V)
        if len(hull.faces) >= 4 and hull.volume > 0:
            write_obj(out, hull.vertices, hull.faces, object_name="hull_0", header="convex hull (metres)")
            return "hull"
    except Exception:
        pass
    # Flat or degenerate: a box around the bounds, at least 1 mm thick so physics has a volume.
    lo, hi = V.min(axis=0), V.max(axis=0)
    box = trimesh.creation.box(extents=np.maximum(hi - lo, 1e-3))
    box.apply_translation((lo + hi) / 2)
    write_obj(out, box.vertices, box.faces, object_name="box_0", header="bounding box (metres)")
    return "bbox"


def make_collision(mesh_path: str | os.PathLike, out_path: str | os.PathLike, params: PrepareParams) -> str:
    """Write a collision shape for the canonical mesh at ``mesh_path`` to ``out_path`` (OBJ, one ``o`` per convex
    part, metres). Returns the method actually used: ``"vhacd"``, ``"hull"`` or ``"bbox"``."""
    out = Path(out_path)
    V, _, _ = load_obj(mesh_path)
    if params.collision not in ("vhacd", "hull"):
        raise ValueError(f"collision must be 'vhacd' or 'hull', got {params.collision!r}")
    if params.collision == "vhacd":
        tmp = out.with_name(f".{out.name}.vhacd{os.getpid()}.obj")
        log = out.with_name(f".{out.name}.vhacd{os.getpid()}.log")
        try:
            # V-HACD is native code that can take arbitrarily long (or hang): it runs in its own process with a
            # deadline (killed past it), which also keeps pybullet's C-level printing out of our output.
            cmd = [sys.executable, "-m", "generator.assets._vhacd", str(mesh_path), str(tmp), str(log),
                   str(int(params.vhacd_resolution)), repr(float(params.vhacd_concavity)),
                   str(int(params.vhacd_max_vertices_per_hull))]  # fmt: skip
            timeout = params.vhacd_timeout_s if params.vhacd_timeout_s > 0 else None
            subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           timeout=timeout, check=True, env=_child_env())  # fmt: skip
            if tmp.is_file():
                Vc, Fc, _ = load_obj(tmp)
                if len(Vc) >= 4 and len(Fc) >= 4:
                    os.replace(tmp, out)
                    return "vhacd"
        except (subprocess.TimeoutExpired, subprocess.CalledProcessError, OSError, ValueError):
            pass  # V-HACD is best effort: the hull below is always a valid (coarser) shape
        finally:
            for p in (tmp, log):
                p.unlink(missing_ok=True)
    return _write_hull(V, out)


def _child_env() -> dict[str, str]:
    """The environment for a child Python: this process's, with the directory holding ``generator`` first on
    ``PYTHONPATH`` (so the child runs this very code, also from a checkout that is not installed)."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


# ---------------------------------------------------------------------------------------------------- one object
def _obj_dir(cache_dir: Path, h: str) -> Path:
    return cache_dir / "objects" / h[:20]


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _save_texture(raw: RawMesh, out_dir: Path) -> Path:
    if raw.texture_file is not None:
        dst = out_dir / f"texture{raw.texture_file.suffix.lower().replace('.jpeg', '.jpg')}"
        shutil.copyfile(raw.texture_file, dst)
        return dst
    dst = out_dir / "texture.png"
    img = raw.image
    if img.mode not in ("RGB", "RGBA", "L", "LA"):
        img = img.convert("RGBA" if "A" in img.getbands() or "transparency" in img.info else "RGB")
    tmp = out_dir / ".texture.tmp.png"
    img.save(tmp, format="PNG")
    os.replace(tmp, dst)
    return dst


def _build_canonical(record: MeshRecord, target_d: float, params: PrepareParams, out_dir: Path) -> dict[str, Any]:
    """Steps 1-5 of the module docstring for one record; writes into ``out_dir``; returns the mesh facts."""
    raw = load_raw_mesh(record.mesh_path)
    c = _clean(raw.V, raw.F, params)
    V, F, notes = c.V, c.F, list(c.notes)
    uv = vcol = fcol = None
    if c.vert_idx is not None:  # per-vertex / per-face appearance follows the repairs (not a decimation)
        if raw.uv is not None and np.all(np.isfinite(raw.uv)):
            uv = raw.uv[c.vert_idx]
        if raw.vertex_colors is not None:
            vcol = raw.vertex_colors[c.vert_idx]
        if raw.face_colors is not None:
            fcol = raw.face_colors[c.face_idx]
    image = np.asarray(raw.image.convert("RGB")) if raw.image is not None and uv is not None else None

    lo, hi = V.min(axis=0), V.max(axis=0)
    V = V - (lo + hi) / 2.0
    raw_d = mesh_diameter(V)
    if raw_d <= 0:
        raise MeshRejectedError("zero_area", "all vertices coincide")
    scale = float(target_d / raw_d)
    V = V * scale

    out_dir.mkdir(parents=True, exist_ok=True)
    texture_path: Path | None = None
    cov = uv_coverage(V, F, uv)
    if cov >= params.min_uv_coverage:
        uv_source = "source"
        if image is not None:
            texture_path = _save_texture(raw, out_dir)
    else:
        V, F, new_uv, vmap, uv_source = _unwrap(V, F)
        # Appearance that the new UVs would lose is re-baked into a texture laid out by them: a packed
        # multi-material atlas (ShapeNet), per-vertex (BOP-style PLY) or per-face colours.
        baked = None
        if image is not None:
            size = int(np.clip(max(image.shape[:2]), 256, 1024))
            baked = bake_texture(new_uv, F, size, uv_old=uv[vmap], image=image)
            notes.append(f"source UVs cover {cov:.0%} of the surface: texture re-baked onto {uv_source} UVs")
        elif vcol is not None:
            baked = bake_texture(new_uv, F, 1024 if len(F) > 20_000 else 512, vertex_colors=vcol[vmap])
            notes.append(f"vertex colours baked into a texture on {uv_source} UVs")
        elif fcol is not None:
            baked = bake_texture(new_uv, F, 1024 if len(F) > 20_000 else 512, face_colors=fcol)
            notes.append(f"face colours baked into a texture on {uv_source} UVs")
        if baked is not None:
            from PIL import Image

            texture_path = out_dir / "texture.png"
            tmp = out_dir / ".texture.tmp.png"
            Image.fromarray(baked).save(tmp)
            os.replace(tmp, texture_path)
            uv_source += "+baked"
        uv = new_uv

    mtllib = None
    if texture_path is not None:
        mtllib = "model.mtl"
        (out_dir / "model.mtl").write_text(f"newmtl material_0\nKd 1 1 1\nKs 0 0 0\nmap_Kd {texture_path.name}\n")
    write_obj(
        out_dir / "model.obj", V, F, uv, mtllib=mtllib, material="material_0" if mtllib else None,
        header=f"canonical mesh of {record.object_id} (metres, bbox-centred, scale {scale:.9g})",
    )  # fmt: skip

    meta: dict[str, Any] = {"uv_source": uv_source, "notes": notes, "n_vertices": int(len(V))}
    if raw.base_color is not None and texture_path is None:
        meta["base_color"] = list(raw.base_color)
    if raw.n_geometries > 1:
        meta["n_source_parts"] = raw.n_geometries
    return {
        "mesh_file": "model.obj",  # names relative to the entry's folder: a moved cache stays valid
        "texture_file": texture_path.name if texture_path is not None else None,
        "scale": scale,
        "diameter_m": mesh_diameter(V),
        "bbox_min": V.min(axis=0).tolist(),
        "bbox_max": V.max(axis=0).tolist(),
        "n_faces": int(len(F)),
        "area_m2": float(_face_areas(V, F).sum()),
        "meta": meta,
    }


def _collision_for(mesh_path: Path, h: str, params: PrepareParams) -> tuple[Path, str, bool]:
    """(collision path, method used, served from cache) for the canonical mesh with hash ``h``."""
    key = hashlib.sha256((h + json.dumps(params.collision_key(), sort_keys=True)).encode()).hexdigest()[:12]
    out = mesh_path.parent / f"collision-{params.collision}-{key}.obj"
    info = out.with_suffix(".json")
    if out.is_file() and info.is_file():
        return out, json.loads(info.read_text())["method"], True
    method = make_collision(mesh_path, out, params)
    _write_json(info, {"method": method, "params": params.collision_key()})
    return out, method, False


def prepare_object(
    record: MeshRecord, cache_dir: str | os.PathLike, *, seed: int = 0, params: PrepareParams | None = None
) -> tuple[PreparedObject, bool]:
    """Prepare one record (or serve it from the cache).

    Returns:
        (the canonical object, True when nothing had to be computed).

    Raises:
        MeshRejectedError: the mesh cannot be used (also when a cached rejection is found).
    """
    params = params or PrepareParams()
    cache_dir = Path(cache_dir)
    if not Path(record.mesh_path).is_file():
        raise MeshRejectedError("missing_file", f"{record.mesh_path} does not exist")
    target_d = target_diameter(record.category, record.object_id, seed, params)
    h = content_hash(record, target_d, params)
    d = _obj_dir(cache_dir, h)
    done, rejected = d / "prepared.json", d / "rejected.json"

    if rejected.is_file():
        r = json.loads(rejected.read_text())
        raise MeshRejectedError(r["reason"], r["detail"], cached=True)
    facts = None
    if done.is_file():
        facts = json.loads(done.read_text())
        files = [facts.get("mesh_file")] + ([facts["texture_file"]] if facts.get("texture_file") else [])
        if facts.get("version") != PREPROCESS_VERSION or not all(f and (d / f).is_file() for f in files):
            facts = None
    cached = facts is not None
    if facts is None:
        try:
            facts = _build_canonical(record, target_d, params, d)
        except MeshRejectedError as e:
            d.mkdir(parents=True, exist_ok=True)
            _write_json(rejected, {"reason": e.reason, "detail": e.detail, "mesh_path": record.mesh_path})
            raise
        facts["version"] = PREPROCESS_VERSION
        _write_json(done, facts)  # last: marks the folder complete

    mesh_path = d / facts["mesh_file"]
    col, method, col_cached = _collision_for(mesh_path, h, params)
    meta = dict(facts["meta"])
    meta["collision_method"] = method
    obj = PreparedObject(
        object_id=record.object_id,
        category=record.category,
        source=record.source,
        mesh_path=str(mesh_path),
        collision_path=str(col),
        texture_path=str(d / facts["texture_file"]) if facts.get("texture_file") else None,
        scale=float(facts["scale"]),
        diameter_m=float(facts["diameter_m"]),
        bbox_min=tuple(float(x) for x in facts["bbox_min"]),
        bbox_max=tuple(float(x) for x in facts["bbox_max"]),
        n_faces=int(facts["n_faces"]),
        content_hash=h,
        area_m2=float(facts["area_m2"]),
        source_path=str(record.mesh_path),
        meta=meta,
    )
    return obj, cached and col_cached


def _prepare_safe(record: MeshRecord, cache_dir: str, seed: int, params: PrepareParams) -> tuple[str, Any, bool]:
    """Never raises: ("ok", PreparedObject, cached) or ("rejected", RejectedItem, cached)."""
    try:
        obj, cached = prepare_object(record, cache_dir, seed=seed, params=params)
        return "ok", obj, cached
    except MeshRejectedError as e:
        return "rejected", RejectedItem(record.object_id, record.mesh_path, e.reason, e.detail), e.cached
    except Exception as e:  # one broken mesh (or a bug it triggers) must never stop a library run
        item = RejectedItem(record.object_id, record.mesh_path, "prepare_error", f"{type(e).__name__}: {e}")
        return "rejected", item, False


# ---------------------------------------------------------------------------------------------------- library
def _records_of(source: Any, cache_dir: Path, seed: int) -> list[MeshRecord]:
    if isinstance(source, str | os.PathLike) or source is None:
        return open_source(source, cache_dir, seed=seed).records()
    if hasattr(source, "records"):
        return list(source.records())
    return list(source)


def record_rejection(record: MeshRecord, cache_dir: str | os.PathLike, seed: int, params: PrepareParams,
                     reason: str, detail: str) -> None:
    """Cache a rejection decided outside ``prepare_object`` (a ``timeout``), so the next run skips the mesh too."""
    try:
        target_d = target_diameter(record.category, record.object_id, seed, params)
        d = _obj_dir(Path(cache_dir), content_hash(record, target_d, params))
        d.mkdir(parents=True, exist_ok=True)
        _write_json(d / "rejected.json", {"reason": reason, "detail": detail, "mesh_path": record.mesh_path})
    except OSError:  # the file vanished or the cache is unwritable: the rejection is still reported
        pass


def prepare_library(
    source: str | os.PathLike | Iterable[MeshRecord] | Any,
    cache_dir: str | os.PathLike,
    *,
    max_objects: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    params: PrepareParams | None = None,
    preparer: Callable[..., tuple[str, Any, bool]] | None = None,
) -> tuple[list[PreparedObject], PrepareReport]:
    """Prepare every mesh of ``source`` (a spec string/path, a ``MeshSource`` or ``MeshRecord``s).

    Bad meshes are rejected with a recorded reason and never stop the run (a spec naming a path that does not
    exist raises ``FileNotFoundError`` before any work: that is a configuration error, not a bad mesh).
    Results keep the source's order.

    ``workers >= 1`` prepares in that many spawned worker processes (``generator.deadlines``), each mesh with a
    deadline of ``params.prepare_timeout_s``: a mesh past it is killed with its worker and rejected as
    ``timeout`` (cached, like other rejections), a worker that dies (a native crash) costs its mesh as
    ``worker_crashed`` (not cached: it may be the machine), and the run goes on with a fresh worker.
    ``workers=0`` prepares in this process, without deadlines (debugging, tests that patch the steps).
    ``preparer`` replaces ``_prepare_safe`` (same signature; picklable): a hook for tests.
    Everything is cached under ``cache_dir``: a second run with the same inputs only hashes files.

    Returns:
        (prepared objects, report).
    """
    t0 = time.perf_counter()
    params = params or PrepareParams()
    cache_dir = Path(cache_dir)
    records = _records_of(source, cache_dir, seed)
    if max_objects is not None:
        records = records[: max(0, int(max_objects))]
    report = PrepareReport(n_records=len(records))
    results: list[tuple[str, Any, bool] | None] = [None] * len(records)
    prep = preparer or _prepare_safe

    bar = _progress(len(records), progress, "preparing meshes")
    try:
        if workers <= 0:
            for i, rec in enumerate(records):
                results[i] = prep(rec, str(cache_dir), seed, params)
                bar.update(1)
        else:
            call = functools.partial(_apply_preparer, prep, cache_dir=str(cache_dir), seed=seed, params=params)
            timeout = params.prepare_timeout_s if params.prepare_timeout_s > 0 else None
            for i, out in map_with_deadline(call, records, workers=workers, timeout_s=timeout):
                rec = records[i]
                if out.status == "ok":
                    results[i] = out.value
                else:
                    reason = {"timeout": "timeout", "crashed": "worker_crashed"}.get(out.status, "prepare_error")
                    detail = out.detail if out.status != "timeout" else (
                        f"preparation took longer than assets.prepare_timeout_s = {params.prepare_timeout_s:g} s "
                        "(worker killed)")
                    if reason == "timeout":
                        record_rejection(rec, cache_dir, seed, params, reason, detail)
                        bar.write(f"{rec.object_id}: rejected ({detail})")
                    results[i] = ("rejected", RejectedItem(rec.object_id, rec.mesh_path, reason, detail), False)
                bar.update(1)
    finally:
        bar.close()

    objects: list[PreparedObject] = []
    for status, item, cached in results:  # type: ignore[misc]
        report.n_cached += int(cached)
        if status == "ok":
            objects.append(item)
            if item.meta.get("notes"):
                report.repairs[item.object_id] = list(item.meta["notes"])
        else:
            report.rejected.append(item)
    report.n_prepared = len(objects)
    report.elapsed_s = time.perf_counter() - t0
    return objects, report


def _apply_preparer(prep: Callable[..., tuple[str, Any, bool]], record: MeshRecord, *, cache_dir: str, seed: int,
                    params: PrepareParams) -> tuple[str, Any, bool]:
    return prep(record, cache_dir, seed, params)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def write(self, msg: str) -> None:  # quiet: the report's summary lists every rejection
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, desc: str) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, desc=desc, unit="mesh", file=sys.stderr)


def objects_table(objects: Sequence[PreparedObject]) -> list[dict[str, Any]]:
    """JSON-ready rows (``PreparedObject.to_dict``) for a dataset's object table."""
    return [o.to_dict() for o in objects]
