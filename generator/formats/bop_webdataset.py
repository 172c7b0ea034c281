"""Export a dataset as BOP-webdataset shards (``python -m generator export-bop --layout webdataset``): the layout
of BOP's large synthetic training sets (MegaPose-GSO, MegaPose-ShapeNetCore), written and read by bop_toolkit's
``bop_toolkit_lib/dataset/bop_webdataset.py`` and ``bop_imagewise.py`` ([BOP-wds] below)::

    OUT/bop_export.json                  ours: what was exported from where (BOP tools ignore it)
    OUT/models/obj_NNNNNN.ply            models in mm, models_info.json (as the scenewise export's)
    OUT/SPLIT/shard-000000.tar           <= images_per_shard images each (default 1000, [BOP-wds])
    OUT/SPLIT/key_to_shard.json          image key -> shard number ({"000003_000017": 0, ...})

``SPLIT`` defaults to ``train_pbr_web`` (bop_toolkit's name for the webdataset of ``train_pbr``). The image key is
``SSSSSS_IIIIII``: BOP's ``{scene_id:06d}_{im_id:06d}`` with scene_id = our shard index and im_id = the frame index
(the scenewise export's mapping, so a key names the same image in both layouts). The images are shuffled with
``numpy.random.RandomState(seed)`` ([BOP-wds] shuffles before sharding: a sequential reader sees a random sample).
Each image is the members ``KEY.rgb.png`` (or ``.rgb.jpg``), ``KEY.depth.png`` (uint16; ``* depth_scale`` = mm),
``KEY.camera.json`` (``cam_K``, ``cam_R_w2c``, ``cam_t_w2c`` mm, ``depth_scale``), ``KEY.gt.json`` (list of
``cam_R_m2c``, ``cam_t_m2c`` mm, ``obj_id``), ``KEY.gt_info.json`` (list: boxes, pixel counts, ``visib_fract``),
``KEY.mask.json`` and ``KEY.mask_visib.json`` ({"GTID": COCO RLE ``{"counts", "size": [H, W]}``}, column-major
uncompressed counts starting with a background run, bop_toolkit's ``pycoco_utils.binary_mask_to_rle``). The values
are those of the scenewise export (``generator.formats.bop_frames``).

Crash safety: a tar is written under a temporary name (``SPLIT/.tmp-shard-NNNNNN.tar-...``) and renamed when
complete; ``bop_export.json`` records each finished tar; a rerun of the same export skips the tars it recorded and
writes the rest; ``key_to_shard.json`` is written last. Reading the tars back without unpacking:
``generator.formats.bop_tar``.
"""

from __future__ import annotations

import io
import json
import os
import secrets
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.errors import UserError
from generator.formats.bop_export import (
    BOP_FORMAT_DOC,
    EXPORT_MARKER,
    EXPORT_SCHEMA,
    EXPORT_SCHEMA_VERSION,
    IMAGE_FORMATS,
    SYMMETRY_SOURCES,
    _dataset_identity,
    _prepare_out,
    _shard_token,
    _write_bop_json,
    bop_json_text,
)
from generator.formats.bop_frames import AMODAL, bop_frame, clip_near, depth_scale_pass, encode_image
from generator.formats.bop_models import write_models
from generator.formats.bop_workers import map_jobs
from generator.formats.files import atomic_write_bytes
from generator.formats.remote import is_url
from generator.formats.shards import open_dataset

__all__ = ["DEFAULT_IMAGES_PER_SHARD", "KEY_TO_SHARD", "WEBDATASET_SPLIT", "WebdatasetSummary", "export_webdataset",
           "image_key", "mask_to_rle", "plan_tars", "tar_name"]

BOP_WDS_DOC = "https://github.com/thodan/bop_toolkit/blob/master/bop_toolkit_lib/dataset/bop_webdataset.py"
WEBDATASET_SPLIT = "train_pbr_web"
KEY_TO_SHARD = "key_to_shard.json"
DEFAULT_IMAGES_PER_SHARD = 1000
TAR_MTIME = 946684800  # 2000-01-01: fixed member times, so the same export gives the same bytes


def image_key(shard: int, frame: int) -> str:
    """BOP's image key ``{scene_id:06d}_{im_id:06d}`` of our frame (scene_id = shard index, im_id = frame)."""
    return f"{int(shard):06d}_{int(frame):06d}"


def tar_name(i: int) -> str:
    return f"shard-{int(i):06d}.tar"


def plan_tars(frames: list[tuple[int, int]], seed: int, per_tar: int) -> list[list[tuple[int, int]]]:
    """``frames`` (shard, frame) shuffled by ``RandomState(seed)`` and cut into tars of ``per_tar`` images (the
    last may be smaller)."""
    order = list(frames)
    np.random.RandomState(int(seed)).shuffle(order)
    return [order[i:i + per_tar] for i in range(0, len(order), per_tar)]


def mask_to_rle(mask: np.ndarray) -> dict[str, Any]:
    """A binary mask (H, W) as bop_toolkit's ``pycoco_utils.binary_mask_to_rle``: ``{"counts": [...], "size": [H,
    W]}``, runs of the column-major pixels, the first a background run (0 when the first pixel is set)."""
    m = np.asarray(mask, dtype=bool).ravel(order="F")
    counts: list[int] = []
    if m.size:
        change = np.flatnonzero(m[1:] != m[:-1]) + 1
        counts = np.diff(np.concatenate(([0], change, [m.size]))).tolist()
        if m[0]:
            counts.insert(0, 0)
    return {"counts": counts, "size": [int(v) for v in np.shape(mask)]}


def _masks_json(masks: list[np.ndarray]) -> bytes:
    return bop_json_text({str(i): mask_to_rle(m) for i, m in enumerate(masks)}).encode()


@dataclass
class WebdatasetSummary:
    """What ``export_webdataset`` wrote. ``depth_scale`` in mm per uint16 step; ``max_depth_m`` the largest."""

    out_dir: Path
    split: str
    tars: int = 0
    tars_skipped: int = 0
    images: int = 0
    instances: int = 0
    objects: int = 0
    depth_scale: float = 0.0
    max_depth_m: float = 0.0
    image_format: str = "png"
    seconds: float = 0.0
    tars_seconds: float = 0.0  # writing the tars alone
    notes: list[str] = field(default_factory=list)

    def line(self) -> str:
        return (f"BOP-webdataset {self.split}: {self.tars} tar(s) written ({self.tars_skipped} unchanged, skipped), "
                f"{self.images} image(s), {self.instances} GT instance(s), {self.objects} model(s); depth_scale "
                f"{self.depth_scale:g} mm (max depth {self.max_depth_m:.3f} m), rgb {self.image_format}, "
                f"{self.seconds:.1f} s")


def _plan_hash(keys: list[str], tokens: list[str], params: dict[str, Any]) -> str:
    import hashlib

    return hashlib.sha256(json.dumps([keys, tokens, params], sort_keys=True).encode()).hexdigest()


def export_webdataset(
    src_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    split: str = WEBDATASET_SPLIT,
    images_per_shard: int = DEFAULT_IMAGES_PER_SHARD,
    seed: int = 0,
    image_format: str = "png",
    ply_format: str = "ascii",
    depth_scale: float | None = None,
    overwrite: bool = False,
    progress: bool = True,
    symmetries: str = "detect",
    workers: int = 1,
    amodal: str = "coverage",
    png_level: int = 3,
) -> WebdatasetSummary:
    """Export every complete shard of the dataset ``src_dir`` as BOP-webdataset shards in ``out_dir/split``.

    Args as ``bop_export.export_bop`` (the same folder rules: another dataset's export or other files are refused
    unless ``overwrite``, an export of the same dataset is resumed / updated; one folder may hold both layouts
    under different split names), and:
        images_per_shard: images per tar (BOP: at most 1000).
        seed: the shuffle's seed (``plan_tars``).
        workers: processes writing tars in parallel (the same bytes as one).

    Returns a ``WebdatasetSummary``; raises ``UserError`` for unusable input/output folders or arguments.
    """
    from generator.progress import tqdm

    t0 = time.time()
    if image_format not in IMAGE_FORMATS or ply_format not in ("ascii", "binary"):
        raise UserError(f"export_webdataset: image_format {image_format!r} ({sorted(IMAGE_FORMATS)}), ply_format "
                        f"{ply_format!r} ('ascii', 'binary')")
    if symmetries not in SYMMETRY_SOURCES:
        raise UserError(f"export_webdataset: symmetries must be one of {list(SYMMETRY_SOURCES)}, got {symmetries!r}")
    if amodal not in AMODAL or png_level not in range(10) or not int(workers) >= 1:
        raise UserError(f"export_webdataset: amodal {amodal!r} ({sorted(AMODAL)}), png_level {png_level!r}, "
                        f"workers {workers}")
    if not int(images_per_shard) >= 1:
        raise UserError(f"export_webdataset: images_per_shard must be >= 1, got {images_per_shard}")
    if not split or "/" in split or "\\" in split or split.startswith(".") or split.startswith("models"):
        raise UserError(f"export_webdataset: invalid split name {split!r}")
    remote = is_url(src_dir)
    src = str(src_dir) if remote else Path(src_dir)
    out = Path(out_dir)
    if not remote and (src.resolve() == out.resolve() or src.resolve() in out.resolve().parents):
        raise UserError(f"export_webdataset: the output folder {out} must not be inside the dataset folder {src}")
    ds = open_dataset(src)
    shards = ds.shards()
    if not shards:
        raise UserError(f"{src}: no complete shards to export")
    ident = _dataset_identity(ds)
    previous = _prepare_out(out, ident, overwrite)
    split_dir = out / split
    if split_dir.is_dir() and any(p.is_dir() and (p / "scene_camera.json").exists() for p in split_dir.iterdir()):
        raise UserError(f"{split_dir}: holds BOP-scenewise scenes; give the webdataset another --split")
    split_dir.mkdir(parents=True, exist_ok=True)
    for p in split_dir.glob(".tmp-*"):  # leftovers of an interrupted export (never under a final name)
        p.unlink(missing_ok=True)

    summary = WebdatasetSummary(out_dir=out, split=split, image_format=image_format)
    prev = ((previous or {}).get("splits") or {}).get(split) or {}
    if prev.get("layout") != "webdataset":
        prev = {}
    marker: dict[str, Any] = {
        "schema": EXPORT_SCHEMA, "schema_version": EXPORT_SCHEMA_VERSION,
        "note": "written by python -m generator export-bop; not part of the BOP format (BOP tools ignore it)",
        "format_doc": BOP_FORMAT_DOC, "source": {"path": src if remote else str(src.resolve()), **ident},
        "mapping": {"scene_id": "shard index", "im_id": "frame index within the shard",
                    "key": "{scene_id:06d}_{im_id:06d} (BOP-webdataset image key)",
                    "gt_id": "rank of inst_id in the frame (inst_id = gt_id + 1)",
                    "units": "mm (BOP); the source dataset is in metres"},
        "objects": {str(k): {"name": o.get("name"), "category": o.get("category"), "source": o.get("source")}
                    for k, o in sorted(ds.objects.items())},
        "splits": dict((previous or {}).get("splits") or {}),
    }
    rec: dict[str, Any] = {"layout": "webdataset", "format_doc": BOP_WDS_DOC, "image_format": image_format,
                           "depth_scale": None, "images_per_shard": int(images_per_shard), "seed": int(seed),
                           "complete": False, "sources": {}, "tars": dict(prev.get("tars") or {})}
    marker["splits"][split] = rec
    _write_bop_json(out / EXPORT_MARKER, marker)

    # 1. Models (mm), models_info.json.
    meshes, models_info, sym_from = write_models(ds, out / "models", ply_format=ply_format, symmetries=symmetries,
                                                 notes=summary.notes)
    for k, v in sym_from.items():
        marker["objects"][k]["symmetry"] = v
    _write_bop_json(out / "models" / "models_info.json", models_info)
    summary.objects = len(models_info)

    # 2. Depth scale (as the scenewise export: the dataset's largest depth, cached per shard).
    tokens = {s.index: _shard_token(s) for s in shards}
    max_depth, summary.max_depth_m, scale = depth_scale_pass(shards, tokens, prev.get("sources") or {}, depth_scale,
                                                             progress=progress, who="export_webdataset")
    summary.depth_scale = rec["depth_scale"] = scale
    for s in shards:
        ann = s.annotations
        rec["sources"][f"{s.index:06d}"] = {
            "shard_index": s.index, "shard_manifest_sha256": tokens[s.index], "num_images": s.num_frames,
            "max_depth_m": max_depth[s.index],
            # Our scene_id / view_id per frame (BOP has no place for them): generator.formats.bop_tar restores them.
            "scene_id": ann.scene_id.astype(int).tolist(), "view_id": ann.view_id.astype(int).tolist()}

    # 3. The tars.
    plan = plan_tars([(s.index, f) for s in shards for f in range(s.num_frames)], seed, int(images_per_shard))
    params = {"depth_scale": scale, "image_format": image_format, "amodal": amodal, "png_level": png_level}
    jobs, hashes = [], {}
    for i, frames in enumerate(plan):
        keys = [image_key(*sf) for sf in frames]
        h = hashes[i] = _plan_hash(keys, [tokens[s] for s, _ in frames], params)
        pe, final = rec["tars"].get(tar_name(i)) or {}, split_dir / tar_name(i)
        if pe.get("plan_sha256") == h and final.is_file() and final.stat().st_size == pe.get("bytes"):
            summary.tars_skipped += 1
            summary.images += len(frames)
            summary.instances += int(pe.get("instances", 0))
            continue
        jobs.append((i, frames))
    for name in list(rec["tars"]):  # tars of an earlier plan that this one does not have or rewrites
        if name not in {tar_name(i) for i in range(len(plan))} or name in {tar_name(j) for j, _ in jobs}:
            rec["tars"].pop(name)
    if jobs:
        (split_dir / KEY_TO_SHARD).unlink(missing_ok=True)  # written again once every tar is there
    _write_bop_json(out / EXPORT_MARKER, marker)
    bar = tqdm(total=sum(len(fr) for _, fr in jobs), desc=f"bop-webdataset: {split}", unit="img",
               disable=not progress)
    t_tars = time.time()
    for (i, frames), (n_inst, n_bytes) in map_jobs(_write_tar, src, ds, jobs, workers, meshes, split_dir, scale,
                                                   image_format, amodal, png_level, bar=bar, size=lambda j: len(j[1])):
        summary.tars += 1
        summary.images += len(frames)
        summary.instances += n_inst
        rec["tars"][tar_name(i)] = {"plan_sha256": hashes[i], "bytes": n_bytes, "num_images": len(frames),
                                    "instances": n_inst}
        _write_bop_json(out / EXPORT_MARKER, marker)  # progress record: a rerun skips this tar
    bar.close()
    summary.tars_seconds = time.time() - t_tars
    for p in split_dir.glob("shard-*.tar"):  # tars beyond this plan (an earlier export with more)
        if p.name not in rec["tars"]:
            p.unlink()

    # 4. key_to_shard.json ([BOP-wds]: image key -> shard number), last: the export is complete.
    key_to_shard = {image_key(*sf): i for i, frames in enumerate(plan) for sf in frames}
    atomic_write_bytes(split_dir / KEY_TO_SHARD, json.dumps(key_to_shard, sort_keys=True).encode())
    rec["complete"] = True
    summary.seconds = time.time() - t0
    rec["summary"] = summary.line()
    _write_bop_json(out / EXPORT_MARKER, marker)
    return summary


def _write_tar(ds: Any, job: tuple[int, list[tuple[int, int]]], meshes: dict[int, tuple[np.ndarray, np.ndarray]],
               split_dir: Path, scale: float, image_format: str, amodal: str, png_level: int,
               bar: Any) -> tuple[int, int]:
    """Write tar ``job[0]`` holding the frames ``job[1]`` (as ``map_jobs`` calls it): under a temporary name,
    fsynced, renamed into place. Returns ``(GT instances, bytes)``."""
    i, frames = job
    final = split_dir / tar_name(i)
    tmp = split_dir / f".tmp-{final.name}-{os.getpid()}-{secrets.token_hex(3)}"
    near: dict[int, dict[int, float]] = {}
    n_inst = 0
    try:
        with open(tmp, "wb") as fh:
            with tarfile.open(fileobj=fh, mode="w", format=tarfile.USTAR_FORMAT) as tf:
                for shard, f in frames:
                    s = ds.shard(shard)
                    if shard not in near:
                        near[shard] = clip_near(s)
                    fr = bop_frame(s, f, meshes, scale, amodal=amodal, near=near[shard])
                    key = image_key(shard, f)
                    members = (
                        (f"rgb.{image_format}", encode_image(fr.rgb, image_format, level=png_level)),
                        ("depth.png", encode_image(fr.depth, "png", level=png_level)),
                        ("camera.json", bop_json_text(fr.camera).encode()),
                        ("gt.json", bop_json_text(fr.gt).encode()),
                        ("gt_info.json", bop_json_text(fr.gt_info).encode()),
                        ("mask.json", _masks_json(fr.mask)),
                        ("mask_visib.json", _masks_json(fr.mask_visib)),
                    )
                    for ext, data in members:
                        ti = tarfile.TarInfo(f"{key}.{ext}")
                        ti.size, ti.mtime, ti.mode = len(data), TAR_MTIME, 0o444
                        tf.addfile(ti, io.BytesIO(data))
                    n_inst += len(fr.gt)
                    bar.update(1)
            fh.flush()
            os.fsync(fh.fileno())
        n_bytes = tmp.stat().st_size
        os.replace(tmp, final)
        return n_inst, n_bytes
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
