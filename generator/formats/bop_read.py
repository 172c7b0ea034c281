"""Read BOP dataset folders through the interface of ``generator.formats.shards.Dataset``, so trainer code runs on them.

Reads the BOP-scenewise layout of the BOP toolkit's format document (``docs/bop_datasets_format.md`` of
https://github.com/thodan/bop_toolkit, cited as [BOP-fmt]): our own export (``python -m generator export-bop``) and
the datasets as downloaded from the BOP site — ``lm`` (LineMOD), ``lmo`` (LineMOD-Occluded), ``ycbv`` (YCB-Video)
with splits such as ``test``, ``train_real``, ``train_pbr``, ``train_synt`` and models in ``models/`` or
``models_eval/``::

    from generator.shards import open_any

    ds = open_any("data/bop/lm", split="test")     # a BopDataset; open_any("data/shapenet6d") -> our Dataset
    for shard, frame in ds.frames():               # shard = BOP scene_id, frame = rank of the im_id in the scene
        ann = ds.frame_annotation(shard, frame)    # metres, T_cam_obj 4x4, like our shards
    fr = ds.read_frame(shard, frame)               # rgb uint8, depth float32 metres, instance uint16

Conversions (BOP -> ours, done here and in ``generator.formats.bop_scene``, nowhere else):

* Units: BOP's millimetres ([BOP-fmt] "Units": models and translations in mm) -> metres. ``cam_t_m2c / 1000``,
  ``cam_t_w2c / 1000``, ``diameter / 1000``, model vertices / 1000 (``load_object_mesh``).
* Poses: ``T_cam_obj = [[cam_R_m2c (row-major 3x3), cam_t_m2c / 1000], [0, 0, 0, 1]]``; ``T_world_cam`` is the
  inverse of ``[cam_R_w2c, cam_t_w2c / 1000]`` when ``scene_camera.json`` has them, else the identity.
* K: ``cam_K`` row-major, unchanged: BOP and we both put pixel centres at integer coordinates (OpenCV).
* Depth: ``depth_m = stored * depth_scale / 1000`` (float32; [BOP-fmt]: "Multiply the depth image with this factor
  to get depth in mm"); 0 = no measurement.
* Instance mask: composed from ``mask_visib/IMID_GTID.png``; ``inst_id = GTID + 1`` (GTID = index in the image's
  ``scene_gt`` list), as ``inst_id`` in the annotations. Where visible masks of a real dataset overlap, the pixel
  goes to the lower GT index.
* Boxes: BOP's ``[x, y, w, h]`` has ``w = x_max - x_min`` (bop_toolkit ``misc.calc_2d_bbox``); ours counts pixels
  (``w = x_max - x_min + 1``): ``w + 1``, ``h + 1``, and BOP's empty box ``[-1, -1, -1, -1]`` -> ``[-1, -1, 0, 0]``.
* Frames: a BOP scene folder is one pseudo-shard (``.index`` = scene_id); frame ``f`` is the ``f``-th im_id in
  sorted order (``.im_ids[f]``; ``.frame_of(im_id)`` goes back). Our ``scene_id`` / ``view_id`` are the BOP
  scene_id / the frame index, except for our own exports, whose ``bop_export.json`` restores the original ones.

What BOP data does not have: no ``uv`` or ``normal`` images (those keys are simply absent from ``read_images``),
so the trainer's online texture blending, which needs UV, is skipped for BOP data; no manifests or checksums
(``verify=`` is accepted and ignored); ``scene_gt_info.json`` missing -> zero pixel counts and empty boxes
(run bop_toolkit's ``scripts/calc_gt_info.py``); ``scene_gt.json`` missing -> frames without instances.

This module needs numpy, Pillow and ``generator.formats.shards`` only (no torch). Consumers import its names from
``generator.shards``; ``trainer.data.bop`` adds the paper protocols' default splits.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.bop_info import (  # noqa: F401 (_symmetry_m: re-exported)
    BOP_FORMAT_DOC,
    EXPORT_MARKER,
    KNOWN_OBJECT_NAMES,
    _symmetry_m,
    bop_objects,
)
from generator.formats.bop_remote import mirror_webdataset, remote_webdataset_url
from generator.formats.bop_scene import BopScene, _read_json, bbox_from_bop
from generator.formats.bop_tar import BopWebDataset
from generator.formats.ply import BopFormatError, PlyMesh, load_ply, read_ply  # noqa: F401 (re-exported)
from generator.formats.remote import is_url
from generator.formats.shards import Dataset, DatasetAccess, open_dataset

__all__ = [
    "BopDataset",
    "BopFormatError",
    "BopScene",
    "BOP_FORMAT_DOC",
    "KNOWN_OBJECT_NAMES",
    "PlyMesh",
    "bbox_from_bop",
    "load_ply",
    "TARGETS_BOP19",
    "bop_splits",
    "image_ids",
    "is_bop_folder",
    "is_webdataset_folder",
    "local_folder",
    "open_any",
    "read_bop19_targets",
    "read_ply",
]

_SCENE_DIR = re.compile(r"^\d+$")
_TAR_SHARD = re.compile(r"^shard-(\d+)\.tar$")


# -------------------------------------------------------------------------------------------------------- dataset
def _find_camera_file(root: Path) -> Path | None:
    """``camera.json``; else ``camera_uw.json`` (YCB-V's default sensor in bop_toolkit), else the first
    ``camera_*.json``."""
    for name in ("camera.json", "camera_uw.json"):
        if (root / name).is_file():
            return root / name
    others = sorted(root.glob("camera_*.json"))
    return others[0] if others else None


def is_webdataset_folder(path: str | os.PathLike) -> bool:
    """``path`` holds BOP-webdataset shards (``shard-NNNNNN.tar``; ``generator.formats.bop_tar`` reads them), or is
    the read cache folder of such shards at a URL."""
    p = Path(path)
    return p.is_dir() and (any(_TAR_SHARD.match(q.name) for q in p.glob("shard-*.tar"))
                           or remote_webdataset_url(p) is not None)


def local_folder(url: str, *, cache_dir: str | os.PathLike | None = None) -> Path:
    """The local folder a dataset URL is read through, for code that takes folders (``open_any`` on it reads the
    URL): the read cache of our dataset (``open_dataset(url).root``) or of BOP-webdataset shards
    (``bop_remote.mirror_webdataset``: the split, or the root with its split folders). A path is returned as is."""
    if not is_url(url):
        return Path(url)
    local = mirror_webdataset(str(url), cache_dir=cache_dir)
    return local if local is not None else open_dataset(str(url), cache_dir=cache_dir).root


def _list_splits(root: Path) -> list[str]:
    out = []
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if p.is_dir() and not p.name.startswith(".") and not p.name.startswith("models"):
            if any(q.is_dir() and _SCENE_DIR.match(q.name) and (q / "scene_camera.json").exists() for q in p.iterdir()):
                out.append(p.name)
            elif is_webdataset_folder(p):  # SPLIT/shard-*.tar (bop_toolkit's train_pbr_web)
                out.append(p.name)
    return out


class BopDataset(DatasetAccess):
    """A BOP dataset folder (one split, one model set) with the interface of ``generator.formats.shards.Dataset``.

    Args:
        root: the dataset folder (``lm``, ``lmo``, ``ycbv``, or an export of ours): ``camera*.json``,
            ``models*/``, split folders.
        split: the split folder (``train_pbr``, ``test``, ``train_real``, ``train_synt``, ``val``, ...).
        models: the model folder (``models``, ``models_eval``, ``models_cad``, ...); its ``models_info.json`` fills
            ``objects`` (metres) and its PLYs are ``object_mesh_path``.

    ``objects``: obj_id -> ``{"obj_id", "name", "diameter_m", "mesh" (path relative to root), "bbox_min",
    "bbox_max" (m), "symmetry" (None or ``{"symmetries_discrete": [4x4, t in m], "symmetries_continuous":
    [{"axis", "offset" (m)}]}``), "source"}``. Pseudo-shards are the split's scene folders (``shard(i)`` takes a
    BOP scene_id).
    """

    def __init__(self, root: str | os.PathLike, split: str = "train_pbr", *, models: str = "models") -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopFormatError(f"{self.root}: not a BOP dataset folder (does not exist)")
        self.split = str(split)
        self.split_dir = self.root / self.split
        if not self.split_dir.is_dir():
            raise BopFormatError(f"{self.root}: no split {self.split!r} (splits here: {_list_splits(self.root)})")
        self.models_name = str(models)
        self.models_dir = self.root / self.models_name
        info_path = self.models_dir / "models_info.json"
        if not info_path.is_file():
            dirs = sorted(p.name for p in self.root.glob("models*") if p.is_dir())
            raise BopFormatError(f"{info_path}: missing (model folders here: {dirs})")
        cam_path = _find_camera_file(self.root)
        self.camera: dict[str, Any] | None = _read_json(cam_path) if cam_path else None
        self.export_record: dict[str, Any] | None = None
        if (self.root / EXPORT_MARKER).is_file():
            try:
                self.export_record = json.loads((self.root / EXPORT_MARKER).read_text())
            except (OSError, ValueError):
                self.export_record = None
        self.objects: dict[int, dict[str, Any]] = self._objects(_read_json(info_path), info_path)
        self.info: dict[str, Any] = {
            "schema": "bop", "name": self.root.name, "split": self.split, "models": self.models_name,
            "units": "metres (converted from BOP millimetres)", "format_doc": BOP_FORMAT_DOC,
            "camera": self.camera, "objects": list(self.objects.values()),
        }
        self._shards: dict[int, BopScene] | None = None

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r}, split={self.split!r}, models={self.models_name!r})"

    # -- objects
    def _objects(self, info: Any, path: Path) -> dict[int, dict[str, Any]]:
        ours = (self.export_record or {}).get("objects") or {}
        return bop_objects(info, path, dataset=self.root.name, mesh_dir=self.models_name, ours=ours)

    def object_mesh_path(self, obj_id: int) -> Path:
        """The model PLY of ``obj_id`` (BOP units: mm; ``load_object_mesh`` gives metres)."""
        return self.root / self.objects[int(obj_id)]["mesh"]

    def load_object_mesh(self, obj_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(V (N, 3) float64 metres, F (M, 3) int64, uv (N, 2) | None)`` of the model the poses refer to."""
        V, F, uv = load_ply(self.object_mesh_path(obj_id))
        return V / 1000.0, F, uv

    # -- scenes (pseudo-shards)
    def _export_scene_record(self, name: str) -> dict[str, Any] | None:
        rec = self.export_record
        if not isinstance(rec, dict):
            return None
        sc = ((rec.get("splits") or {}).get(self.split) or {}).get("scenes") or {}
        r = sc.get(name)
        return r if isinstance(r, dict) else None

    def _scan(self) -> dict[int, BopScene]:
        if self._shards is None:
            found: dict[int, BopScene] = {}
            for p in sorted(self.split_dir.iterdir()):
                if p.is_dir() and _SCENE_DIR.match(p.name) and (p / "scene_camera.json").is_file():
                    found[int(p.name)] = BopScene(self, p, int(p.name))
            self._shards = found
        return self._shards

    def _no_shard(self, index: int, known: list[int]) -> str:
        return f"{self.split_dir}: no scene {index} (scenes: {known})"

    def shard(self, index: int) -> BopScene:
        return super().shard(int(index))  # scene folders are named by number: "7" finds scene 7

    def incomplete(self) -> list[Path]:
        """BOP folders record no completeness: always empty."""
        return []


def is_bop_folder(path: str | os.PathLike) -> bool:
    """``path`` is a BOP dataset folder (``camera*.json`` or ``models*/models_info.json``, or BOP-webdataset shards),
    not our dataset."""
    p = Path(path)
    if (p / "dataset.json").is_file() or not p.is_dir():
        return False
    return _find_camera_file(p) is not None or any(p.glob("models*/models_info.json")) or is_webdataset_folder(p)


def bop_splits(root: str | os.PathLike) -> list[str]:
    """The split folders of a BOP dataset folder (those holding at least one scene with ``scene_camera.json``, or
    BOP-webdataset shards). A folder of BOP-webdataset shards is itself one split, named as the folder."""
    if is_webdataset_folder(root):
        return [Path(root).name]
    return _list_splits(Path(root))


TARGETS_BOP19 = "test_targets_bop19.json"


def read_bop19_targets(root: str | os.PathLike) -> list[dict[str, int]]:
    """``ROOT/test_targets_bop19.json`` (BOP 2019+ challenges: the test instances to evaluate): a list of
    ``{"scene_id", "im_id", "obj_id", "inst_count"}`` (ints). Raises ``BopFormatError`` naming the file."""
    path = Path(root) / TARGETS_BOP19
    data = _read_json(path)
    if not isinstance(data, list):
        raise BopFormatError(f"{path}: expected a JSON list of {{scene_id, im_id, obj_id, inst_count}}")
    out = []
    for i, t in enumerate(data):
        try:
            out.append({k: int(t[k]) for k in ("scene_id", "im_id", "obj_id", "inst_count")})
        except (KeyError, TypeError, ValueError) as e:
            raise BopFormatError(f"{path}: entry {i}: {e!r} (need scene_id, im_id, obj_id, inst_count)") from e
    return out


def image_ids(ds: Any, shard: int, frame: int) -> tuple[int, int]:
    """``(scene_id, im_id)`` of a frame as BOP results files address it: a BOP folder's own ids (``im_id`` is the
    image's id, not its rank); for our shards ``scene_id`` = shard index and ``im_id`` = frame index (the mapping of
    ``generator.formats.bop_export``'s export, docs/FORMAT.md)."""
    if isinstance(ds, BopDataset):
        return int(shard), ds.shard(int(shard)).im_id(int(frame))
    if hasattr(ds, "bop_image_ids"):  # bop_tar.BopWebDataset: the ids in the image key
        return ds.bop_image_ids(int(shard), int(frame))
    return int(shard), int(frame)


def open_any(path: str | os.PathLike, split: str | None = None, *,
             models: str = "models") -> Dataset | BopDataset | Any:
    """Open our dataset (``dataset.json`` present: ``generator.formats.shards.open_dataset``) or a BOP folder
    (``camera*.json`` or ``models*/models_info.json`` present: ``BopDataset``). A BOP split folder itself (e.g.
    ``lm/test``) is accepted too. ``split`` defaults to the folder's only split; a folder with several splits needs
    ``split`` (no split is preferred silently: ``train_pbr`` holds synthetic images, ``test`` real ones). A split
    of BOP-webdataset shards (``SPLIT/shard-*.tar``), or such a folder itself, opens as ``bop_tar.BopWebDataset``.
    ``path`` may be a URL: of our dataset (``open_dataset``) or of BOP-webdataset shards (a split or a root with
    split folders of tars; read through ``local_folder``'s cache).
    """
    if is_url(path):
        local = mirror_webdataset(str(path), models=models)
        if local is None:
            if split is not None:
                raise BopFormatError(f"{path}: our dataset, which has no splits (split={split!r})")
            return open_dataset(str(path))
        path = local
    p = Path(path)
    if (p / "dataset.json").is_file():
        return open_dataset(p)
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such folder")
    if is_webdataset_folder(p):
        if split not in (None, p.name):
            raise BopFormatError(f"{p}: a folder of BOP-webdataset shards, one split named {p.name!r}: no split "
                                 f"{split!r}")
        return BopWebDataset(p, models=models)
    root = p
    is_bop = lambda d: _find_camera_file(d) is not None or any(d.glob("models*/models_info.json"))  # noqa: E731
    if not is_bop(p) and is_bop(p.parent) and p.name in _list_splits(p.parent):
        root, split = p.parent, split or p.name
    if not is_bop(root):
        raise BopFormatError(f"{p}: neither our dataset (no dataset.json) nor a BOP dataset (no camera.json or "
                             f"models/models_info.json); see docs/FORMAT.md or {BOP_FORMAT_DOC}")
    if split is None:
        splits = _list_splits(root)
        if len(splits) == 1:
            split = splits[0]
        elif not splits:
            raise BopFormatError(f"{root}: no split folder with scenes (SPLIT/NNNNNN/scene_camera.json)")
        else:
            raise BopFormatError(f"{root}: several splits {splits}: say which one (split=; trainer eval: "
                                 "--support-split / --query-split, trainer fit: --split)")
    if is_webdataset_folder(root / split):
        return BopWebDataset(root / split, models=models)
    return BopDataset(root, split, models=models)
