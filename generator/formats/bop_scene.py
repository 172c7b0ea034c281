"""One BOP scene folder (``SPLIT/NNNNNN``) as a pseudo-shard: its JSON files (cameras, ground truth, per-instance
info) converted to our annotations, and its images (rgb / gray, depth in metres, the instance mask composed from
``mask_visib/``). The conversions are listed in ``generator.formats.bop_read``'s docstring; ``BopDataset`` there
opens the folder that holds the scenes.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from generator.core.conventions import invert_T
from generator.formats.files import read_json
from generator.formats.ply import BopFormatError
from generator.formats.shards import (
    INSTANCE_KEYS,
    Frame,
    FrameAnnotation,
    ShardAnnotations,
    ShardFormatError,
)

__all__ = ["IMAGE_KEYS", "BopScene", "bbox_from_bop", "bop_annotations", "compose_instance"]

IMAGE_KEYS = ("rgb", "depth", "instance")  # what BOP frames provide; "uv" / "normal" are absent


def bbox_from_bop(b: Any) -> np.ndarray:
    """BOP box ``[x, y, w, h]`` (``w = x_max - x_min``) -> ours (pixel counts): ``[x, y, w + 1, h + 1]`` int32;
    an empty BOP box (``w < 0`` or ``h < 0``, written ``[-1, -1, -1, -1]``) -> ``[-1, -1, 0, 0]``."""
    x, y, w, h = (int(round(float(v))) for v in np.asarray(b, dtype=np.float64).reshape(4))
    if w < 0 or h < 0:
        return np.array([-1, -1, 0, 0], dtype=np.int32)
    return np.array([x, y, w + 1, h + 1], dtype=np.int32)


def _read_json(path: Path) -> Any:
    """``generator.formats.files.read_json`` (size- and depth-capped), its errors as ``BopFormatError``."""
    try:
        return read_json(path)
    except BopFormatError:
        raise
    except ShardFormatError as e:
        raise BopFormatError(str(e)) from e


# --------------------------------------------------------------------------------------------------------- scenes
def _image_file(folder: Path, stem: str, exts: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".tif")) -> Path | None:
    for e in exts:
        p = folder / f"{stem}{e}"
        if p.exists():
            return p
    return None


def _load_array(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im)
    except Exception as e:
        raise BopFormatError(f"{path}: cannot decode image: {type(e).__name__}: {e}") from e


def bop_annotations(cams: list[dict[str, Any]], gts: list[list[dict[str, Any]]], infos: list[list[dict[str, Any]]],
                    scene_id: np.ndarray, view_id: np.ndarray, where_cam: list[str],
                    where_gt: list[str]) -> ShardAnnotations:
    """Our annotations of BOP frames (conversions: ``generator.formats.bop_read``'s docstring): per frame its camera
    entry (``cam_K``, optional ``cam_R_w2c`` / ``cam_t_w2c`` mm), GT list (``cam_R_m2c``, ``cam_t_m2c`` mm,
    ``obj_id``) and GT-info list (boxes, pixel counts; shorter or empty -> zeros and empty boxes); inst_id = GT index
    + 1. ``where_cam`` / ``where_gt``: per frame, where its camera / GT came from (for ``BopFormatError``)."""
    F = len(cams)
    K = np.zeros((F, 3, 3))
    T_wc = np.tile(np.eye(4), (F, 1, 1))
    rows: dict[str, list[Any]] = {k: [] for k in INSTANCE_KEYS}
    for f, cam in enumerate(cams):
        try:
            K[f] = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
            if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
                T_cw = np.eye(4)
                T_cw[:3, :3] = np.asarray(cam["cam_R_w2c"], dtype=np.float64).reshape(3, 3)
                T_cw[:3, 3] = np.asarray(cam["cam_t_w2c"], dtype=np.float64).reshape(3) / 1000.0  # mm -> m
                T_wc[f] = invert_T(T_cw)
        except (KeyError, ValueError, TypeError) as e:
            raise BopFormatError(f"{where_cam[f]}: {e!r}") from e
        for gt_id, gt in enumerate(gts[f]):
            try:
                T = np.eye(4)
                T[:3, :3] = np.asarray(gt["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                T[:3, 3] = np.asarray(gt["cam_t_m2c"], dtype=np.float64).reshape(3) / 1000.0  # mm -> m
                obj_id = int(gt["obj_id"])
            except (KeyError, ValueError, TypeError) as e:
                raise BopFormatError(f"{where_gt[f]} gt {gt_id}: {e!r}") from e
            info = infos[f][gt_id] if gt_id < len(infos[f]) else {}
            rows["inst_frame"].append(f)
            rows["inst_id"].append(gt_id + 1)
            rows["obj_id"].append(obj_id)
            rows["T_cam_obj"].append(T)
            rows["bbox_obj"].append(bbox_from_bop(info.get("bbox_obj", [-1, -1, -1, -1])))
            rows["bbox_visib"].append(bbox_from_bop(info.get("bbox_visib", [-1, -1, -1, -1])))
            rows["px_count_all"].append(int(info.get("px_count_all", 0)))
            rows["px_count_visib"].append(int(info.get("px_count_visib", 0)))
            rows["visib_fract"].append(float(info.get("visib_fract", 0.0)))
    dt = {"inst_frame": np.int32, "inst_id": np.int32, "obj_id": np.int32, "T_cam_obj": np.float64,
          "bbox_obj": np.int32, "bbox_visib": np.int32, "px_count_all": np.int32, "px_count_visib": np.int32,
          "visib_fract": np.float32}
    shapes = {"T_cam_obj": (-1, 4, 4), "bbox_obj": (-1, 4), "bbox_visib": (-1, 4)}
    cols = {k: np.array(v, dtype=dt[k]).reshape(shapes.get(k, (-1,))) for k, v in rows.items()}
    return ShardAnnotations(scene_id=scene_id, view_id=view_id, K=K, T_world_cam=T_wc, **cols)


def compose_instance(masks: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """The instance mask (H, W) uint16 of the visible masks of a frame's GTs in GT order: ``GTID + 1`` where a mask
    is set, 0 elsewhere; where masks overlap (real data) the pixel goes to the lower GT index."""
    inst = np.zeros(shape, dtype=np.uint16)
    for gt_id, m in enumerate(masks):
        inst[m & (inst == 0)] = gt_id + 1
    return inst


class BopScene:
    """One BOP scene folder (``SPLIT/NNNNNN``) of ``dataset`` (a ``bop_read.BopDataset``) as a pseudo-shard with
    the interface of ``generator.formats.shards.Shard``.

    ``index`` is the BOP scene_id; frame ``f`` is ``im_ids[f]`` (im_ids in sorted order). Annotations are read
    from the scene's JSON files on first use; images are read per frame.
    """

    def __init__(self, dataset: Any, path: Path, scene_id: int) -> None:
        self.dataset = dataset
        self.path = path
        self.index = int(scene_id)
        self._ann: ShardAnnotations | None = None

    def __repr__(self) -> str:
        return f"BopScene({self.path})"

    # -- JSON files
    @cached_property
    def scene_camera(self) -> dict[int, dict[str, Any]]:
        d = _read_json(self.path / "scene_camera.json")
        if not isinstance(d, dict):
            raise BopFormatError(f"{self.path / 'scene_camera.json'}: expected a JSON object keyed by im_id")
        return {int(k): v for k, v in d.items()}

    @cached_property
    def im_ids(self) -> np.ndarray:
        """(F,) int64: the BOP im_id of each frame index (sorted)."""
        return np.array(sorted(self.scene_camera), dtype=np.int64)

    def im_id(self, f: int) -> int:
        return int(self.im_ids[f])

    def frame_of(self, im_id: int) -> int:
        """Frame index of a BOP im_id (raises ``KeyError`` when the scene has no such image)."""
        i = int(np.searchsorted(self.im_ids, int(im_id)))
        if i >= len(self.im_ids) or self.im_ids[i] != int(im_id):
            raise KeyError(f"{self.path}: no image with im_id {im_id}")
        return i

    @property
    def num_frames(self) -> int:
        return int(len(self.im_ids))

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(H, W), from the first image's header (or camera.json when the scene has no images)."""
        from PIL import Image

        if self.num_frames:
            stem = f"{self.im_id(0):06d}"
            for sub in ("rgb", "gray", "depth"):
                p = _image_file(self.path / sub, stem)
                if p is not None:
                    with Image.open(p) as im:
                        w, h = im.size
                    return int(h), int(w)
        cam = self.dataset.camera
        if cam is None:
            raise BopFormatError(f"{self.path}: no images and no camera.json to tell the image size")
        return int(cam["height"]), int(cam["width"])

    @property
    def manifest(self) -> dict[str, Any]:
        """A stand-in for our shard manifest (BOP has none): index, frame count and image size."""
        return {"shard_index": self.index, "num_frames": self.num_frames, "image_size": list(self.image_size),
                "files": [], "source": "bop"}

    def scenes(self) -> list[dict[str, Any]]:
        """Scene specs (``generator.core.spec``): BOP has none."""
        return []

    # -- annotations
    def _depth_scale(self, im_id: int) -> float:
        c = self.scene_camera.get(im_id, {})
        if "depth_scale" in c:
            return float(c["depth_scale"])
        cam = self.dataset.camera or {}
        return float(cam.get("depth_scale", 1.0))

    @property
    def annotations(self) -> ShardAnnotations:
        if self._ann is None:
            self._ann = self._load_annotations()
        return self._ann

    def _load_annotations(self) -> ShardAnnotations:
        gt_path, info_path = self.path / "scene_gt.json", self.path / "scene_gt_info.json"
        gt_all = {int(k): v for k, v in _read_json(gt_path).items()} if gt_path.exists() else {}
        info_all = {int(k): v for k, v in _read_json(info_path).items()} if info_path.exists() else {}
        ids = self.im_ids.tolist()
        scene_id, view_id = self._our_ids()
        return bop_annotations([self.scene_camera[i] for i in ids], [gt_all.get(i, []) for i in ids],
                               [info_all.get(i, []) for i in ids], scene_id, view_id,
                               [f"{self.path / 'scene_camera.json'}: im_id {i}" for i in ids],
                               [f"{gt_path}: im_id {i}" for i in ids])

    def _our_ids(self) -> tuple[np.ndarray, np.ndarray]:
        """(scene_id (F,) int64, view_id (F,) int32): our own ids for our exports, else (BOP scene_id, frame)."""
        F = self.num_frames
        rec = self.dataset._export_scene_record(self.path.name)
        if rec and self.im_ids.tolist() == list(range(F)):
            s, v = rec.get("scene_id"), rec.get("view_id")
            if isinstance(s, list) and isinstance(v, list) and len(s) == len(v) == F:
                return np.array(s, dtype=np.int64), np.array(v, dtype=np.int32)
        return np.full(F, self.index, dtype=np.int64), np.arange(F, dtype=np.int32)

    def frame_annotation(self, f: int) -> FrameAnnotation:
        return self.annotations.frame(f)

    # -- images
    def read_images(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> dict[str, Any]:
        """The frame's images: ``rgb`` (H, W, 3) uint8 (grey images repeated to 3 channels), ``depth`` (H, W)
        float32 metres (0 = none), ``instance`` (H, W) uint16 (``GTID + 1``, 0 = no annotated object). Keys other
        than these (``uv``, ``normal``) are absent. ``verify`` is ignored (BOP has no checksums)."""
        del verify
        if not 0 <= f < self.num_frames:
            raise IndexError(f"frame {f} out of range (scene {self.index} has {self.num_frames})")
        want = IMAGE_KEYS if keys is None else tuple(k for k in IMAGE_KEYS if k in keys)
        im_id = self.im_id(f)
        stem = f"{im_id:06d}"
        out: dict[str, np.ndarray] = {}
        if "rgb" in want:
            p = _image_file(self.path / "rgb", stem) or _image_file(self.path / "gray", stem)
            if p is None:
                raise BopFormatError(f"{self.path}: no rgb/{stem}.png|jpg (or gray/) image")
            a = _load_array(p)
            if a.ndim == 2:
                a = np.repeat(a[:, :, None], 3, axis=2)
            if a.dtype != np.uint8:
                a = np.clip(a, 0, 255).astype(np.uint8)
            out["rgb"] = np.ascontiguousarray(a[:, :, :3])
        if "depth" in want:
            p = _image_file(self.path / "depth", stem, (".png", ".tif"))
            if p is None:
                raise BopFormatError(f"{self.path}: no depth/{stem}.png image")
            d = _load_array(p).astype(np.float64)
            out["depth"] = (d * (self._depth_scale(im_id) / 1000.0)).astype(np.float32)  # stored * scale = mm
        if "instance" in want:
            out["instance"] = self._instance(f, stem)
        return out

    def _instance(self, f: int, stem: str) -> np.ndarray:
        a = self.annotations
        n_gt = int(np.count_nonzero(a.inst_frame == f))
        H, W = self.image_size
        masks = []
        for gt_id in range(n_gt):
            p = self.path / "mask_visib" / f"{stem}_{gt_id:06d}.png"
            if not p.exists():
                raise BopFormatError(f"{p}: missing (the instance mask is composed from mask_visib/)")
            m = _load_array(p)
            m = (m[..., 0] if m.ndim == 3 else m) > 127
            if m.shape != (H, W):
                raise BopFormatError(f"{p}: shape {m.shape} differs from the image's {(H, W)}")
            masks.append(m)
        return compose_instance(masks, (H, W))

    def read_frame(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> Frame:
        return Frame(self.index, f, self.frame_annotation(f), self.read_images(f, keys, verify=verify))
