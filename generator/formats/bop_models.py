"""BOP's ``models_info.json`` entries of the exported models ([BOP-fmt] "3D object models"; ``bop_export``): size,
diameter and the symmetries (dataset.json's, or detected from the model by ``generator.core.symmetry``)."""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from generator.core.mesh import mesh_diameter

__all__ = ["SYMMETRY_SOURCES", "models_info_entry", "object_symmetry"]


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
