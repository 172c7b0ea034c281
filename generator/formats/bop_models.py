"""BOP's ``models/`` folder of an export (``bop_export``, ``bop_webdataset``): the PLYs in mm (``write_models``) and
the ``models_info.json`` entries ([BOP-fmt] "3D object models"): size, diameter and the symmetries (dataset.json's,
or detected from the model by ``generator.core.symmetry``)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from generator.core.mesh import mesh_diameter

__all__ = ["SYMMETRY_SOURCES", "models_info_entry", "object_symmetry", "write_models"]


def models_info_entry(V_mm: np.ndarray, symmetry: Any) -> dict[str, Any]:
    """models_info.json entry ([BOP-fmt] "3D object models"): diameter, min_x/y/z, size_x/y/z in mm. Symmetries
    (``symmetries_discrete`` / ``symmetries_continuous``) only where known (``symmetry``: dataset.json's form, in
    metres, or what ``object_symmetry`` detected); without, the keys are omitted (as BOP does for objects without
    symmetries). ``V_mm``: (N, 3) mm."""
    lo, hi = V_mm.min(0), V_mm.max(0)
    info: dict[str, Any] = {"diameter": mesh_diameter(V_mm)}
    for k, axis in enumerate("xyz"):
        info[f"min_{axis}"] = float(lo[k])
        info[f"size_{axis}"] = float(hi[k] - lo[k])
    if isinstance(symmetry, dict):
        # A symmetry table with BOP's keys, in project units (metres): discrete 4x4 transforms (16 row-major values
        # or nested) and continuous {axis, offset}; translations/offsets become mm, as [BOP-fmt] stores them.
        if symmetry.get("symmetries_discrete"):
            mats = []
            for T in symmetry["symmetries_discrete"]:
                T = np.asarray(T, dtype=np.float64).reshape(4, 4).copy()
                T[:3, 3] *= 1000.0
                mats.append(T.reshape(-1).tolist())
            info["symmetries_discrete"] = mats
        if symmetry.get("symmetries_continuous"):
            info["symmetries_continuous"] = [
                {"axis": [float(a) for a in c["axis"]],
                 "offset": [1000.0 * float(o) for o in c.get("offset", (0.0, 0.0, 0.0))]}
                for c in symmetry["symmetries_continuous"]
            ]
    return info


#: Where ``export_bop`` takes an object's symmetries from: "detect" = dataset.json's ``symmetry`` where it is set,
#: else detected from the model (``generator.core.symmetry``); "dataset" = dataset.json's only.
SYMMETRY_SOURCES = ("detect", "dataset")
_DETECTED: dict[str, dict[str, Any] | None] = {}  # mesh content hash -> detected symmetry (dataset.json form)


def object_symmetry(V: np.ndarray, F: np.ndarray, diameter: float | None = None) -> dict[str, Any] | None:
    """The symmetries of the model ``(V, F)`` (metres; ``diameter`` its diameter when known, e.g. dataset.json's
    ``diameter_m``) detected at export time (``generator.core.symmetry`` at its defaults: 1 % of the diameter, 20000
    samples, seed 0), in dataset.json's form (``as_dataset_symmetry``), or None. Cached in memory by the mesh's
    content (an export and its resumes detect each model once)."""
    from generator.core.symmetry import as_dataset_symmetry, detect_symmetries

    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = hashlib.sha256(V.tobytes() + b"|" + F.tobytes()).hexdigest()
    if key not in _DETECTED:
        _DETECTED[key] = as_dataset_symmetry(detect_symmetries(V, F, diameter=diameter))
    return _DETECTED[key]


def write_models(ds: Any, models_dir: Path, *, ply_format: str, symmetries: str,
                 notes: list[str]) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[str, Any], dict[str, str]]:
    """Write every object of the dataset ``ds`` as ``models_dir/obj_NNNNNN.ply`` (mm, vertex normals, uv and the
    copied texture where the object has them; ``ply_format`` ``"ascii"`` or ``"binary"``). Returns ``(meshes``
    obj_id -> (V metres, F)``, models_info`` (str obj_id -> entry; the caller writes ``models_info.json``)``,
    symmetry source`` per str obj_id: ``"dataset.json"``, ``"detected"``, ``"detected: none"``, ``"none"``)``;
    ``symmetries`` is one of ``SYMMETRY_SOURCES``; a dataset.json symmetry not in BOP form is skipped with a note."""
    from generator.core.mesh import vertex_normals
    from generator.core.meshio import load_obj
    from generator.formats.files import atomic_write_bytes
    from generator.formats.ply import write_ply
    from generator.formats.shards import safe_relpath

    models_dir.mkdir(exist_ok=True)
    meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    models_info: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for obj_id, o in sorted(ds.objects.items()):
        V, F, uv = load_obj(ds.object_mesh_path(obj_id))
        meshes[int(obj_id)] = (V, F)
        V_mm = (V * 1000.0).astype(np.float32)
        tex_name = None
        if o.get("texture"):
            tex_src = safe_relpath(ds.root, o["texture"], ds.root / "dataset.json")
            if tex_src.exists():
                tex_name = f"obj_{int(obj_id):06d}{tex_src.suffix.lower()}"
                atomic_write_bytes(models_dir / tex_name, tex_src.read_bytes(), fsync=False)
        write_ply(models_dir / f"obj_{int(obj_id):06d}.ply", V_mm, F, normals=vertex_normals(V_mm, F), uv=uv,
                  texture_file=tex_name if uv is not None else None, binary=ply_format == "binary",
                  comments=(f"shapenet6d obj_id {int(obj_id)} {o.get('name', '')}".strip(), "units: mm"))
        sym, sym_from = o.get("symmetry"), "dataset.json"
        if sym is not None and not isinstance(sym, dict):
            notes.append(f"obj {obj_id}: symmetry {sym!r} not in BOP form, not exported")
        elif sym is None and symmetries == "detect":
            sym = object_symmetry(V, F, o.get("diameter_m"))
            sym_from = "detected" if sym else "detected: none"
        elif sym is None:
            sym_from = "none"
        models_info[str(int(obj_id))] = models_info_entry(V_mm.astype(np.float64), sym)
        sources[str(obj_id)] = sym_from
    return meshes, models_info, sources
