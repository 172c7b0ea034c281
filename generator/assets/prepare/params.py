"""Preprocessing parameters, results and rejections; metric target sizes and the content hash of a raw mesh."""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.assets.meshes import MeshRecord
from generator.core.conventions import derive_seed

__all__ = [
    "AUTO_MM_ABOVE_UNITS",
    "CATEGORY_DIAMETER_M",
    "FRAMES",
    "PHYSICAL_DIAMETER_RANGE_M",
    "PREPROCESS_VERSION",
    "SCALE_MODES",
    "MeshRejectedError",
    "PrepareParams",
    "PrepareReport",
    "PreparedObject",
    "RejectedItem",
    "content_hash",
    "resolved_target",
    "source_units",
    "target_diameter",
]

#: Bump whenever a change here alters the canonical output: every cache entry is then rebuilt.
PREPROCESS_VERSION = 1

#: Target diameters (max distance between two surface points) in metres, per category. Tabletop scale: large
#: real-world categories (airplane, car, sofa, ...) are scaled to toy size so they fit the ~0.6 m box.
CATEGORY_DIAMETER_M: dict[str, float] = {
    # ShapeNetCore's 55 categories (names as in generator.assets.shapenet.SHAPENET_SYNSETS)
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
}

#: ``scale_mode`` values: ``table`` scales to ``target_diameter`` (the category table, else ``size_range_m``), ``keep``
#: takes the raw units as metres, ``auto`` detects metres vs millimetres (``source_units``) and keeps the size.
SCALE_MODES = ("table", "keep", "auto")
#: ``frame`` values: ``canonical`` centres the mesh at its bounding-box centre, ``source`` keeps the source's origin
#: and axes (poses then refer to the user's own model, in metres).
FRAMES = ("canonical", "source")
#: ``auto``: a raw diameter above this many units is read as millimetres (no tabletop object is 3 m across, none is
#: 3 mm across; BOP models are in mm, YCB / Google Scanned Objects in m). A centimetre mesh reads as mm: use ``keep``
#: after converting it, or ``table``.
AUTO_MM_ABOVE_UNITS = 3.0
#: Physical diameters a ``keep`` / ``auto`` object may have (m): outside it the units were surely misread.
PHYSICAL_DIAMETER_RANGE_M = (0.002, 2.0)

_TEXT_SUFFIXES = (".obj", ".gltf")
_IMAGE_COPY_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class PrepareParams:
    """Preprocessing parameters. All but the collision ones enter the canonical mesh's content hash."""

    max_faces: int = 100_000
    size_range_m: tuple[float, float] = (0.05, 0.30)  # diameter range for categories not in the table
    size_jitter: float = 0.0  # relative +-jitter on table diameters (0: exactly the table value)
    scale_mode: str = "table"  # SCALE_MODES: how raw units become metres
    frame: str = "canonical"  # FRAMES: which origin and axes the stored mesh (and every pose) has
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

    def __post_init__(self) -> None:
        if self.scale_mode not in SCALE_MODES:
            raise ValueError(f"scale_mode must be one of {', '.join(SCALE_MODES)}, got {self.scale_mode!r}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {', '.join(FRAMES)}, got {self.frame!r}")

    def mesh_key(self) -> dict[str, Any]:
        key: dict[str, Any] = {
            "max_faces": self.max_faces,
            "min_raw_extent": self.min_raw_extent,
            "max_raw_extent": self.max_raw_extent,
            "min_uv_coverage": self.min_uv_coverage,
        }
        # Only when not the defaults, so that table + canonical objects keep the hashes (cache entries) they had.
        if self.scale_mode != "table":
            key["scale_mode"] = self.scale_mode
        if self.frame != "canonical":
            key["frame"] = self.frame
        return key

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
        mesh_path: canonical OBJ (metres, vertex-aligned UVs; centred at its bounding-box centre in the
            ``canonical`` frame, the source's own origin and axes in the ``source`` frame).
        collision_path: OBJ of convex parts (one ``o`` each) for physics, same frame and units.
        texture_path: image beside the mesh (PNG/JPG) or None when the source had no usable texture.
        scale: factor applied to the raw coordinates: ``p_canonical = scale * (p_raw - c)`` with ``c`` the raw
            bounding-box centre (``canonical`` frame) or 0 (``source`` frame).
        diameter_m: max distance between two vertices of the canonical mesh (over its convex hull's vertices).
        bbox_min, bbox_max: (3,) axis-aligned bounds of the canonical mesh, metres (``bbox_min == -bbox_max`` in
            the ``canonical`` frame).
        frame: ``canonical`` or ``source`` (``PrepareParams.frame``).
        n_faces: triangles in the canonical mesh. area_m2: its surface area.
        content_hash: sha256 (hex) of source bytes + sidecars + parameters: the cache key.
        source_path: the raw mesh file.
        meta: ``uv_source`` (``source``, ``xatlas``, ``planar``, ``+baked`` when the appearance was re-baked),
            ``collision_method`` (``vhacd``, ``hull`` or ``bbox``), ``notes`` (repairs and conversions),
            ``n_vertices``, ``scale_mode`` (``table``, ``keep``, ``auto``), ``source_units`` (``m`` / ``mm``, not
            with ``table``), and when present ``base_color`` (linear-ish RGB in [0, 1] of an untextured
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
    frame: str = "canonical"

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

    n_records: int = 0  # meshes chosen for preparation (all of the source's, or the max_objects subset)
    n_candidates: int = 0  # meshes the source listed
    candidate_categories: dict[str, int] = field(default_factory=dict)  # category -> meshes the source listed
    chosen: list[tuple[str, str]] = field(default_factory=list)  # (object id, category) of the chosen meshes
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
def source_units(raw_diameter: float) -> tuple[str, float]:
    """``assets.scale=auto``: (``"mm"``, 0.001) when a raw diameter exceeds ``AUTO_MM_ABOVE_UNITS``, else
    (``"m"``, 1.0)."""
    return ("mm", 1e-3) if raw_diameter > AUTO_MM_ABOVE_UNITS else ("m", 1.0)


def resolved_target(record: MeshRecord, seed: int, params: PrepareParams) -> float:
    """The diameter ``table`` scales to (``target_diameter``); 0.0 for ``keep`` / ``auto``, which keep the size."""
    return target_diameter(record.category, record.object_id, seed, params) if params.scale_mode == "table" else 0.0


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


