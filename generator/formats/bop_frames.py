"""One frame of our shards in BOP's terms, shared by both export layouts (``bop_export``: BOP-scenewise,
``bop_webdataset``: BOP-webdataset): the rgb image, the depth map as stored uint16 at the export's depth scale, the
camera entry (``scene_camera.json`` / ``KEY.camera.json``), the GT and GT-info entries and the amodal / visible
masks per GT. Units and conventions: ``docs/FORMAT.md`` ("BOP export").
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from generator.core.conventions import invert_T, transform_points
from generator.core.coverage import coverage_mask
from generator.core.raster import rasterize

__all__ = ["AMODAL", "DEFAULT_NEAR_M", "NICE_DEPTH_SCALES", "UINT16_MAX", "BopFrame", "bbox_to_bop", "bop_frame",
           "choose_depth_scale", "clip_near", "depth_scale_pass", "depth_to_bop", "encode_image"]

UINT16_MAX = 65535
#: Candidate depth scales in mm per uint16 step, smallest first; 0.1 is the scale of BOP's PBR training images.
NICE_DEPTH_SCALES = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 50.0, 100.0)
DEFAULT_NEAR_M = 1e-3
AMODAL = {"coverage": coverage_mask, "rasterize": lambda *a, **k: rasterize(*a, **k).mask}  # bit-identical masks
JPG_QUALITY = 95  # bop_toolkit's save_im default


def bbox_to_bop(b: np.ndarray) -> list[int]:
    """Our box ``[x, y, w, h]`` (w = pixel count) -> BOP's ``[x, y, w - 1, h - 1]`` (bop_toolkit ``calc_2d_bbox``:
    ``w = x_max - x_min``). Our empty box ``[-1, -1, 0, 0]`` maps to BOP's ``[-1, -1, -1, -1]``."""
    x, y, w, h = (int(v) for v in np.asarray(b).reshape(4))
    if w <= 0 or h <= 0:
        return [-1, -1, -1, -1]
    return [x, y, w - 1, h - 1]


def choose_depth_scale(max_depth_m: float) -> float:
    """Smallest scale of ``NICE_DEPTH_SCALES`` (mm per step) at which ``max_depth_m`` fits a uint16 after rounding.

    ``round(max_depth_mm / scale) <= 65535``; raises ``ValueError`` when even the largest scale clips.
    """
    d_mm = float(max_depth_m) * 1000.0
    if not np.isfinite(d_mm) or d_mm < 0:
        raise ValueError(f"choose_depth_scale: invalid maximum depth {max_depth_m!r} m")
    for s in NICE_DEPTH_SCALES:
        if np.rint(d_mm / s) <= UINT16_MAX:
            return float(s)
    raise ValueError(f"choose_depth_scale: {max_depth_m} m does not fit uint16 even at {NICE_DEPTH_SCALES[-1]} mm")


def depth_scale_pass(shards: list[Any], tokens: dict[int, str], previous: dict[str, Any], depth_scale: float | None,
                     *, progress: bool, who: str) -> tuple[dict[int, float], float, float]:
    """The export's depth scale: ``(max depth per shard index (m), the largest, scale (mm per step))``.

    A shard's largest depth comes from ``previous`` (name ``NNNNNN`` -> a record with ``shard_manifest_sha256`` and
    ``max_depth_m``, from an earlier export) where the shard is unchanged (``tokens``: index -> manifest hash), else
    from a pass over its depth maps. ``depth_scale`` None: ``choose_depth_scale``; a given scale that clips is a
    ``UserError`` (``who`` names the caller)."""
    from generator.errors import UserError
    from generator.progress import tqdm

    max_depth: dict[int, float] = {}
    todo = []
    for s in shards:
        pe = previous.get(f"{s.index:06d}") or {}
        if pe.get("shard_manifest_sha256") == tokens[s.index] and "max_depth_m" in pe:
            max_depth[s.index] = float(pe["max_depth_m"])
        else:
            todo.append(s)
    if todo:
        bar = tqdm(total=sum(s.num_frames for s in todo), desc="bop: depth range", unit="img",
                   disable=not progress, leave=False)
        for s in todo:
            m = 0.0
            for f in range(s.num_frames):
                d = s.read_images(f, ("depth",))["depth"]
                m = max(m, float(np.max(d, initial=0.0)))
                bar.update(1)
            max_depth[s.index] = m
        bar.close()
    max_m = max(max_depth.values(), default=0.0)
    if depth_scale is None:
        return max_depth, max_m, choose_depth_scale(max_m)
    scale = float(depth_scale)
    if not scale > 0 or np.rint(max_m * 1000.0 / scale) > UINT16_MAX:
        raise UserError(f"{who}: depth_scale {depth_scale} mm clips the largest depth "
                        f"{max_m:.3f} m (needs >= {max_m * 1000.0 / UINT16_MAX:.4g})")
    return max_depth, max_m, scale


def clip_near(s: Any) -> dict[int, float]:
    """scene_id -> the camera's near clip of that scene (what the renderer rasterised with), from scenes.json."""
    try:
        return {int(sc["scene_id"]): float(sc["camera"]["clip_near"]) for sc in s.scenes()}
    except Exception:
        return {}


def depth_to_bop(depth_m: np.ndarray, scale: float) -> np.ndarray:
    """Depth in metres -> BOP's stored uint16 (``stored * scale = mm``): rounded; a surface never becomes "no depth"
    (0) by rounding; 0 / non-finite stays 0. Raises ``ValueError`` where a value clips."""
    depth_mm = np.asarray(depth_m).astype(np.float64) * 1000.0
    stored = np.rint(depth_mm / scale)
    stored[(depth_mm > 0) & (stored < 1)] = 1
    stored[~(depth_mm > 0)] = 0
    if stored.max(initial=0) > UINT16_MAX:
        raise ValueError(f"depth clips at depth_scale {scale}")
    return stored.astype(np.uint16)


def encode_image(a: np.ndarray, fmt: str, *, quality: int = JPG_QUALITY, level: int = 3) -> bytes:
    """PNG (``fmt`` ``"png"``, zlib ``level``) or JPG (``"jpg"``, ``quality``) bytes with Pillow. uint16 (H, W) ->
    16-bit greyscale PNG; uint8 (H, W[, 3])."""
    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(a))
    buf = io.BytesIO()
    if fmt in ("jpg", "jpeg"):
        im.save(buf, format="JPEG", quality=quality)
    else:
        im.save(buf, format="PNG", compress_level=level)  # bop_toolkit's save_im uses compression level 3
    return buf.getvalue()


@dataclass
class BopFrame:
    """A frame in BOP's terms: ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) uint16 (stored; ``* depth_scale`` = mm);
    ``camera`` the camera entry; ``gt`` / ``gt_info`` one entry per GT (gt_id = rank of inst_id); ``mask`` /
    ``mask_visib`` (H, W) bool per GT (amodal, visible)."""

    rgb: np.ndarray
    depth: np.ndarray
    camera: dict[str, Any]
    gt: list[dict[str, Any]]
    gt_info: list[dict[str, Any]]
    mask: list[np.ndarray]
    mask_visib: list[np.ndarray]


def bop_frame(s: Any, f: int, meshes: dict[int, tuple[np.ndarray, np.ndarray]], scale: float, *,
              amodal: str = "coverage", near: dict[int, float] | None = None) -> BopFrame:
    """Frame ``f`` of the shard ``s`` in BOP's terms (``meshes``: obj_id -> (V metres, F) for the amodal masks;
    ``near``: ``clip_near(s)``)."""
    fa = s.annotations.frame(f)
    H, W = s.image_size
    im = s.read_images(f, ("rgb", "depth", "instance"))
    try:
        depth_u16 = depth_to_bop(im["depth"], scale)  # cannot clip with the scale from the export's depth pass
    except ValueError as e:
        raise ValueError(f"shard {s.index} frame {f}: {e}") from e
    valid = depth_u16 > 0
    T_cam_world = invert_T(fa.T_world_cam)
    # Our K already uses BOP's (OpenCV's) pixel-centre convention: written as is, no half-pixel shift.
    camera = {
        "cam_K": fa.K.reshape(-1).tolist(),  # row-major ("saved row-wise")
        "cam_R_w2c": T_cam_world[:3, :3].reshape(-1).tolist(),
        "cam_t_w2c": (T_cam_world[:3, 3] * 1000.0).tolist(),  # mm
        "depth_scale": scale,
    }
    out = BopFrame(im["rgb"], depth_u16, camera, [], [], [], [])
    z_near = (near or {}).get(fa.scene_id, DEFAULT_NEAR_M)
    for inst in sorted(fa.instances, key=lambda i: i.inst_id):
        V, F = meshes[inst.obj_id]
        visib = im["instance"] == inst.inst_id
        full = AMODAL[amodal](transform_points(inst.T_cam_obj, V), F, fa.K, H, W, near=z_near) | visib
        out.mask.append(full)
        out.mask_visib.append(visib)
        out.gt.append({
            "cam_R_m2c": inst.T_cam_obj[:3, :3].reshape(-1).tolist(),  # row-major
            "cam_t_m2c": (inst.T_cam_obj[:3, 3] * 1000.0).tolist(),  # mm
            "obj_id": int(inst.obj_id),
        })
        out.gt_info.append({
            "bbox_obj": bbox_to_bop(inst.bbox_obj),
            "bbox_visib": bbox_to_bop(inst.bbox_visib),
            "px_count_all": int(inst.px_count_all),
            "px_count_valid": int((full & valid).sum()),
            "px_count_visib": int(inst.px_count_visib),
            "visib_fract": float(inst.visib_fract),
        })
    return out
