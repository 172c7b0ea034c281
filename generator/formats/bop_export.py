"""Export a dataset to the BOP format (``python -m generator export-bop``): the layout, the id mapping, units, depth
scale, ``scene_gt_info`` differences and crash safety are specified in ``docs/FORMAT.md`` ("BOP export"); [BOP-fmt]
below is the BOP toolkit's ``docs/bop_datasets_format.md``, [inout] its ``bop_toolkit_lib/inout.py``.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.core.mesh import mesh_diameter, vertex_normals
from generator.errors import UserError
from generator.formats.bop_frames import (  # noqa: F401 (NICE_DEPTH_SCALES, choose_depth_scale: re-exported)
    AMODAL,
    NICE_DEPTH_SCALES,
    bbox_to_bop,
    bop_frame,
    choose_depth_scale,
    clip_near,
    depth_scale_pass,
)
from generator.formats.bop_models import (  # noqa: F401 (models_info_entry: re-exported)
    SYMMETRY_SOURCES,
    models_info_entry,
    object_symmetry,
    write_models,
)
from generator.formats.bop_workers import map_shards
from generator.formats.files import atomic_write_bytes
from generator.formats.ply import write_ply
from generator.formats.remote import is_url
from generator.formats.shards import Dataset, Shard, open_dataset

__all__ = [
    "BOP_FORMAT_DOC",
    "EXPORT_MARKER",
    "NICE_DEPTH_SCALES",
    "SYMMETRY_SOURCES",
    "BopExportSummary",
    "bbox_to_bop",
    "bop_json_text",
    "choose_depth_scale",
    "export_bop",
    "mesh_diameter",
    "object_symmetry",
    "vertex_normals",
    "write_ply",
]

BOP_FORMAT_DOC = "https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md"
EXPORT_MARKER = "bop_export.json"
EXPORT_SCHEMA = "shapenet6d-bop-export"
EXPORT_SCHEMA_VERSION = 1
IMAGE_FORMATS = {"png": ".png", "jpg": ".jpg"}
JPG_QUALITY = 95  # bop_toolkit's save_im default


# ------------------------------------------------------------------------------------------------ small helpers
def bop_json_text(content: Any) -> str:
    """JSON text laid out like bop_toolkit's ``inout.save_json``: a dict has one top-level entry per line with keys
    in order (numeric keys numerically: im_ids, obj_ids), each value compact with sorted keys."""
    if isinstance(content, dict):
        def order(k: Any) -> tuple[int, Any]:
            s = str(k)
            return (0, int(s)) if s.lstrip("-").isdigit() else (1, s)

        items = sorted(content.items(), key=lambda kv: order(kv[0]))
        body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in items)
        return "{\n" + body + ("\n" if items else "") + "}"
    if isinstance(content, list):
        body = ",\n".join(f"  {json.dumps(e, sort_keys=True)}" for e in content)
        return "[\n" + body + ("\n" if content else "") + "]"
    return json.dumps(content, sort_keys=True)


def _write_bop_json(path: Path, content: Any, *, atomic: bool = True) -> None:
    data = bop_json_text(content).encode()
    if atomic:
        atomic_write_bytes(path, data)
    else:
        path.write_bytes(data)


def _save_image(path: Path, a: np.ndarray, *, quality: int = JPG_QUALITY, level: int = 3) -> None:
    """PNG or JPG (from the suffix) with Pillow. uint16 (H, W) -> 16-bit greyscale PNG; uint8 (H, W[, 3])."""
    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(a))
    if path.suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, format="JPEG", quality=quality)
    else:
        im.save(path, format="PNG", compress_level=level)  # bop_toolkit's save_im uses compression level 3


# -------------------------------------------------------------------------------------------------------- export
@dataclass
class BopExportSummary:
    """What ``export_bop`` wrote. ``depth_scale`` in mm per uint16 step; ``max_depth_m`` the dataset's largest."""

    out_dir: Path
    split: str
    scenes: int = 0
    scenes_skipped: int = 0
    images: int = 0
    instances: int = 0
    objects: int = 0
    depth_scale: float = 0.0
    max_depth_m: float = 0.0
    image_format: str = "png"
    seconds: float = 0.0
    scenes_seconds: float = 0.0  # step 3 (the scenes) alone
    notes: list[str] = field(default_factory=list)

    def line(self) -> str:
        s = (f"BOP {self.split}: {self.scenes} scene(s) ({self.scenes_skipped} unchanged, skipped), {self.images} "
             f"image(s), {self.instances} GT instance(s), {self.objects} model(s); depth_scale {self.depth_scale:g} mm "
             f"(max depth {self.max_depth_m:.3f} m), rgb {self.image_format}, {self.seconds:.1f} s")
        return s


def _dataset_identity(ds: Dataset) -> dict[str, Any]:
    objs = sorted((int(o["obj_id"]), str(o.get("content_hash", ""))) for o in ds.objects.values())
    h = hashlib.sha256(json.dumps(objs).encode()).hexdigest()
    return {"name": ds.info.get("name"), "config_hash": ds.info.get("config_hash"), "objects_hash": h}


def _same_dataset(marker: dict[str, Any], ident: dict[str, Any]) -> bool:
    src = marker.get("source") if isinstance(marker.get("source"), dict) else {}
    return (marker.get("schema") == EXPORT_SCHEMA and src.get("config_hash") == ident["config_hash"]
            and src.get("objects_hash") == ident["objects_hash"])


def _read_marker(out: Path) -> dict[str, Any] | None:
    p = out / EXPORT_MARKER
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{p}: unreadable export record ({e}); remove it or pass --overwrite") from e
    if not isinstance(d, dict):
        raise UserError(f"{p}: not an export record (expected a JSON object); remove it or pass --overwrite")
    return d


def _prepare_out(out: Path, ident: dict[str, Any], overwrite: bool) -> dict[str, Any] | None:
    """Check (and with ``overwrite`` clear) the output folder. Returns the previous export record to resume from."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return None
    try:
        marker = _read_marker(out)
    except UserError:
        if not overwrite:
            raise
        marker = {}  # a damaged record of ours: the folder is an export, --overwrite replaces it
    if marker is not None and _same_dataset(marker, ident) and not overwrite:
        return marker
    looks_bop = marker is not None or (out / "camera.json").exists() or (out / "models" / "models_info.json").exists()
    if not overwrite:
        what = "a BOP export of a different dataset" if marker is not None else (
            "a BOP dataset we did not write" if looks_bop else "other files")
        raise UserError(f"{out}: already holds {what}; choose an empty folder or pass --overwrite to replace it")
    if not looks_bop:
        raise UserError(f"{out}: not empty and not a BOP dataset folder; refusing to delete it even with --overwrite")
    for p in sorted(out.iterdir()):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    return None


def _shard_token(s: Shard) -> str:
    return hashlib.sha256((s.path / "manifest.json").read_bytes()).hexdigest()


def export_bop(
    src_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    split: str = "train_pbr",
    image_format: str = "png",
    ply_format: str = "ascii",
    depth_scale: float | None = None,
    overwrite: bool = False,
    progress: bool = True,
    symmetries: str = "detect",
    workers: int = 1,
    amodal: str = "coverage",
    png_level: int = 3,
) -> BopExportSummary:
    """Export every complete shard of the dataset ``src_dir`` into the BOP dataset folder ``out_dir``.

    Args:
        src_dir: a dataset folder (``dataset.json`` + shards).
        out_dir: the BOP dataset folder (created). A folder holding an export of another dataset, or anything
            else, is refused unless ``overwrite``; an export of the same dataset is updated (unchanged scenes are
            skipped, so an interrupted export resumes).
        split: the split folder name, e.g. ``train_pbr`` (BOP's name for photorealistic training images), ``val``,
            ``test``.
        image_format: ``"png"`` (lossless) or ``"jpg"`` (quality 95, as BOP's PBR images) for ``rgb/``.
        ply_format: ``"ascii"`` (as BOP's models) or ``"binary"`` (little endian) for ``models/*.ply``.
        depth_scale: mm per uint16 step; default: the smallest of ``NICE_DEPTH_SCALES`` that does not clip the
            dataset's largest depth (found by a first pass over the depth maps). A given scale that would clip is
            refused.
        progress: tqdm progress bars.
        symmetries: ``models_info.json``'s ``symmetries_discrete`` / ``symmetries_continuous`` (mm): ``"detect"``
            (default) = the object's dataset.json ``symmetry`` where set, else detected from its model
            (``object_symmetry``); ``"dataset"`` = dataset.json's only (objects without get no symmetry keys).
            ``bop_export.json`` records per object where they came from.
        workers: processes exporting shards in parallel (``generator.formats.bop_workers``); the files are the same.
        amodal: ``mask/`` by ``"coverage"`` (``generator.core.coverage``) or ``"rasterize"`` (slower, bit-identical).
        png_level: zlib level of every PNG (lossless at any level: the decoded pixels are the same).

    Returns:
        a ``BopExportSummary``. Raises ``UserError`` for unusable input/output folders, ``ShardFormatError`` for a
        corrupt dataset.
    """
    from generator.progress import tqdm  # tqdm where installed, else no bar (core install)

    t0 = time.time()
    if image_format not in IMAGE_FORMATS:
        raise UserError(f"export_bop: image_format must be one of {sorted(IMAGE_FORMATS)}, got {image_format!r}")
    if symmetries not in SYMMETRY_SOURCES:
        raise UserError(f"export_bop: symmetries must be one of {list(SYMMETRY_SOURCES)}, got {symmetries!r}")
    if ply_format not in ("ascii", "binary"):
        raise UserError(f"export_bop: ply_format must be 'ascii' or 'binary', got {ply_format!r}")
    if amodal not in AMODAL or png_level not in range(10) or not int(workers) >= 1:
        raise UserError(f"export_bop: amodal {amodal!r} ({sorted(AMODAL)}), png_level {png_level!r}, workers {workers}")
    if not split or "/" in split or "\\" in split or split.startswith(".") or split in ("models", "models_eval"):
        raise UserError(f"export_bop: invalid split name {split!r}")
    remote = is_url(src_dir)  # a dataset URL (s3://...): read through the local cache
    src = str(src_dir) if remote else Path(src_dir)
    out = Path(out_dir)
    if not remote and (src.resolve() == out.resolve() or src.resolve() in out.resolve().parents):
        raise UserError(f"export_bop: the output folder {out} must not be inside the dataset folder {src}")
    ds = open_dataset(src)
    shards = ds.shards()
    if not shards:
        raise UserError(f"{src}: no complete shards to export")
    ident = _dataset_identity(ds)
    previous = _prepare_out(out, ident, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    split_dir = out / split
    split_dir.mkdir(exist_ok=True)
    for p in split_dir.glob(".tmp-*"):  # leftovers of a crashed export of this dataset
        shutil.rmtree(p, ignore_errors=True)
    for p in split_dir.glob(".old-*"):
        shutil.rmtree(p, ignore_errors=True)

    summary = BopExportSummary(out_dir=out, split=split, image_format=image_format)
    prev_split = ((previous or {}).get("splits") or {}).get(split) or {}
    prev_scenes: dict[str, Any] = prev_split.get("scenes") or {}
    marker: dict[str, Any] = {
        "schema": EXPORT_SCHEMA,
        "schema_version": EXPORT_SCHEMA_VERSION,
        "note": "written by python -m generator export-bop; not part of the BOP format (BOP tools ignore it)",
        "format_doc": BOP_FORMAT_DOC,
        "source": {"path": src if remote else str(src.resolve()), **ident},
        "mapping": {"scene_id": "shard index", "im_id": "frame index within the shard",
                    "gt_id": "rank of inst_id in the frame (inst_id = gt_id + 1)",
                    "units": "mm (BOP); the source dataset is in metres"},
        "objects": {str(k): {"name": o.get("name"), "category": o.get("category"), "source": o.get("source")}
                    for k, o in sorted(ds.objects.items())},
        "splits": dict((previous or {}).get("splits") or {}),
    }
    ext = IMAGE_FORMATS[image_format]
    split_rec: dict[str, Any] = {"image_format": image_format, "depth_scale": None, "complete": False,
                                 "scenes": dict(prev_scenes)}
    marker["splits"][split] = split_rec
    _write_bop_json(out / EXPORT_MARKER, marker)  # first: it claims the folder for this dataset (resume, overwrite)

    # 1. Models (mm), models_info.json.
    models_dir = out / "models"
    meshes, models_info, sym_from = write_models(ds, models_dir, ply_format=ply_format, symmetries=symmetries,
                                                 notes=summary.notes)
    for k, v in sym_from.items():
        marker["objects"][k]["symmetry"] = v
    _write_bop_json(models_dir / "models_info.json", models_info)
    summary.objects = len(models_info)

    # 2. Depth scale: the dataset's largest depth (first pass over depth maps; cached per shard for re-exports).
    tokens = {s.index: _shard_token(s) for s in shards}
    max_depth, summary.max_depth_m, scale = depth_scale_pass(shards, tokens, prev_scenes, depth_scale,
                                                             progress=progress, who="export_bop")
    summary.depth_scale = scale

    # 3. Scenes.
    split_rec["depth_scale"] = scale
    _write_bop_json(out / EXPORT_MARKER, marker)
    K0 = None
    bar = tqdm(total=sum(s.num_frames for s in shards), desc=f"bop: {split}", unit="img", disable=not progress)
    todo_scenes, t_scenes = [], time.time()
    for s in shards:
        name = f"{s.index:06d}"
        ann = s.annotations
        if K0 is None and ann.num_frames:
            K0 = ann.K[0]
        pe = prev_scenes.get(name) or {}
        if ((split_dir / name).is_dir() and pe.get("shard_manifest_sha256") == tokens[s.index]
                and pe.get("depth_scale") == scale and pe.get("image_format") == image_format):
            summary.scenes_skipped += 1
            summary.images += s.num_frames
            summary.instances += len(ann.inst_id)
            bar.update(s.num_frames)
            continue
        todo_scenes.append(s)
    jobs = map_shards(_scene_job, src, todo_scenes, workers, meshes, split_dir, scale, ext, amodal, png_level, bar=bar)
    for s, n_inst in jobs:  # in shard order with one worker, else as they finish
        name, ann = f"{s.index:06d}", s.annotations
        summary.scenes += 1
        summary.images += s.num_frames
        summary.instances += n_inst
        split_rec["scenes"][name] = {
            "shard_index": s.index, "shard_manifest_sha256": tokens[s.index], "num_images": s.num_frames,
            "depth_scale": scale, "image_format": image_format, "max_depth_m": max_depth[s.index],
            # Our scene_id / view_id per im_id (BOP has no place for them): generator.formats.bop_read restores them.
            "scene_id": ann.scene_id.astype(int).tolist(), "view_id": ann.view_id.astype(int).tolist(),
        }
        _write_bop_json(out / EXPORT_MARKER, marker)  # progress record: a crash resumes after this scene
    bar.close()
    summary.scenes_seconds = time.time() - t_scenes
    # Scenes of the split that no longer exist in the source (cannot happen for complete shards, but be exact).
    for name in list(split_rec["scenes"]):
        if int(name) not in tokens:
            split_rec["scenes"].pop(name)

    # 4. camera.json ([inout] load_cam_params: cx, cy, fx, fy, width, height, optional depth_scale). Per-image
    # intrinsics are in scene_camera.json; this file is for sensor simulation only ([BOP-fmt]).
    H, W = shards[0].image_size
    K0 = np.eye(3) if K0 is None else K0
    Ks = np.concatenate([s.annotations.K for s in shards])
    if not np.allclose(Ks, K0[None], atol=1e-9):
        summary.notes.append("K differs between images: camera.json holds the first image's K (per-image K is in "
                             "scene_camera.json)")
    if any(s.image_size != (H, W) for s in shards):
        summary.notes.append("image sizes differ between shards: camera.json holds shard 0's")
    camera = {"cx": float(K0[0, 2]), "cy": float(K0[1, 2]), "depth_scale": scale, "fx": float(K0[0, 0]),
              "fy": float(K0[1, 1]), "height": int(H), "width": int(W)}
    _write_bop_json(out / "camera.json", camera)
    split_rec["complete"] = True
    summary.seconds = time.time() - t0
    split_rec["summary"] = summary.line()
    _write_bop_json(out / EXPORT_MARKER, marker)
    return summary


def _scene_job(s: Shard, meshes: dict[int, tuple[np.ndarray, np.ndarray]], split_dir: Path, scale: float, ext: str,
               amodal: str, png_level: int, bar: Any) -> int:
    """``_export_scene`` as ``map_shards`` calls it (in this process or a worker)."""
    return _export_scene(s, split_dir, f"{s.index:06d}", meshes, scale, ext, bar, amodal=amodal, level=png_level)


def _export_scene(s: Shard, split_dir: Path, name: str, meshes: dict[int, tuple[np.ndarray, np.ndarray]],
                  scale: float, ext: str, bar: Any, *, amodal: str = "coverage", level: int = 3) -> int:
    """Write one shard as BOP scene ``split_dir/name`` (built in a temporary folder, renamed into place)."""
    tmp = split_dir / f".tmp-{name}-{os.getpid()}-{secrets.token_hex(3)}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (tmp / sub).mkdir(parents=True)
    try:
        near = clip_near(s)
        scene_camera: dict[str, Any] = {}
        scene_gt: dict[str, Any] = {}
        scene_gt_info: dict[str, Any] = {}
        n_inst = 0
        for f in range(s.num_frames):
            fr = bop_frame(s, f, meshes, scale, amodal=amodal, near=near)
            _save_image(tmp / "rgb" / f"{f:06d}{ext}", fr.rgb, level=level)
            _save_image(tmp / "depth" / f"{f:06d}.png", fr.depth, level=level)
            for gt_id, (full, visib) in enumerate(zip(fr.mask, fr.mask_visib, strict=True)):
                _save_image(tmp / "mask" / f"{f:06d}_{gt_id:06d}.png", full.astype(np.uint8) * 255, level=level)
                _save_image(tmp / "mask_visib" / f"{f:06d}_{gt_id:06d}.png", visib.astype(np.uint8) * 255, level=level)
            scene_camera[str(f)] = fr.camera
            scene_gt[str(f)] = fr.gt
            scene_gt_info[str(f)] = fr.gt_info
            n_inst += len(fr.gt)
            bar.update(1)
        _write_bop_json(tmp / "scene_camera.json", scene_camera, atomic=False)
        _write_bop_json(tmp / "scene_gt.json", scene_gt, atomic=False)
        _write_bop_json(tmp / "scene_gt_info.json", scene_gt_info, atomic=False)
        _publish_dir(tmp, split_dir / name)
        return n_inst
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _publish_dir(tmp: Path, final: Path) -> None:
    """Move the finished folder ``tmp`` to ``final`` (replacing an older copy), so ``final`` is never half-written."""
    if final.exists():
        old = final.with_name(f".old-{final.name}-{secrets.token_hex(3)}")
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)
