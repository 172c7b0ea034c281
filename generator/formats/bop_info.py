"""What every BOP reader shares (``bop_read``: scenewise folders, ``bop_tar``: BOP-webdataset shards): the objects
of a ``models_info.json`` in metres (``bop_objects``; the unit conversions: ``bop_read``'s docstring), LineMOD's and
YCB-V's object names, the format document's URL and the name of our export's record.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.ply import BopFormatError

__all__ = ["BOP_FORMAT_DOC", "EXPORT_MARKER", "KNOWN_OBJECT_NAMES", "bop_objects"]

BOP_FORMAT_DOC = "https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md"
EXPORT_MARKER = "bop_export.json"  # written by generator.formats.bop_export (ours, not BOP's)

#: Object names of the BOP versions of LineMOD (LM, LM-O share ids) and YCB-Video, by BOP obj_id.
_LM_NAMES = ("ape", "benchvise", "bowl", "camera", "can", "cat", "cup", "driller", "duck", "eggbox", "glue",
             "holepuncher", "iron", "lamp", "phone")
_YCBV_NAMES = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
               "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
               "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug",
               "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker", "051_large_clamp",
               "052_extra_large_clamp", "061_foam_brick")
KNOWN_OBJECT_NAMES: dict[str, dict[int, str]] = {
    "lm": dict(enumerate(_LM_NAMES, start=1)),
    "lmo": dict(enumerate(_LM_NAMES, start=1)),
    "ycbv": dict(enumerate(_YCBV_NAMES, start=1)),
}


def bop_objects(info: Any, path: Path, *, dataset: str, mesh_dir: str,
                ours: dict[str, Any] | None = None) -> dict[int, dict[str, Any]]:
    """``objects`` of a BOP dataset from its ``models_info.json`` content ``info`` (read from ``path``): metres,
    names from our export's record ``ours`` (its ``objects``) or ``KNOWN_OBJECT_NAMES[dataset]``, ``mesh`` =
    ``MESH_DIR/obj_NNNNNN.ply`` (relative to the dataset's root)."""
    if not isinstance(info, dict):
        raise BopFormatError(f"{path}: expected a JSON object keyed by obj_id")
    names = KNOWN_OBJECT_NAMES.get(dataset.lower(), {})
    out: dict[int, dict[str, Any]] = {}
    for k, v in sorted(info.items(), key=lambda kv: int(kv[0])):
        obj_id = int(k)
        try:
            lo = np.array([v["min_x"], v["min_y"], v["min_z"]], dtype=np.float64) / 1000.0
            size = np.array([v["size_x"], v["size_y"], v["size_z"]], dtype=np.float64) / 1000.0
            diameter_m = float(v["diameter"]) / 1000.0  # mm -> m
        except (KeyError, TypeError, ValueError) as e:
            raise BopFormatError(f"{path}: obj {k}: {e!r}") from e
        mine = (ours or {}).get(str(obj_id)) or {}  # our export records names and categories
        name = mine.get("name") or names.get(obj_id) or f"obj_{obj_id:06d}"
        out[obj_id] = {
            "obj_id": obj_id, "name": name, "category": mine.get("category") or "bop",
            "source": f"bop:{dataset}",
            "mesh": f"{mesh_dir}/obj_{obj_id:06d}.ply", "diameter_m": diameter_m,
            "bbox_min": lo.tolist(), "bbox_max": (lo + size).tolist(), "symmetry": _symmetry_m(v),
        }
    return out


def _symmetry_m(v: dict[str, Any]) -> dict[str, Any] | None:
    """models_info symmetries ([BOP-fmt]; 4x4 row-major with mm translations, continuous ``{axis, offset mm}``)
    converted to metres, or None when the object has none."""
    out: dict[str, Any] = {}
    if v.get("symmetries_discrete"):
        mats = []
        for s in v["symmetries_discrete"]:
            T = np.asarray(s, dtype=np.float64).reshape(4, 4).copy()
            T[:3, 3] /= 1000.0
            mats.append(T.tolist())
        out["symmetries_discrete"] = mats
    if v.get("symmetries_continuous"):
        out["symmetries_continuous"] = [
            {"axis": [float(a) for a in s["axis"]], "offset": [float(o) / 1000.0 for o in s.get("offset", [0, 0, 0])]}
            for s in v["symmetries_continuous"]
        ]
    return out or None
