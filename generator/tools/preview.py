"""``python -m generator preview DIR``: a PNG contact sheet a person can look at to judge the data.

One row per frame: RGB | depth (colour-mapped, near = warm) | [the sensor depth, when the frames have a
``depth_sensor`` image: on the exact depth's colour scale, missing depth black] | instance mask over RGB | RGB
with each instance's projected object axes (x red, y green, z blue, 0.5 x diameter long), its projected mesh box
(``bbox_obj``, thin) and its visible box (``bbox_visib``, thick) and ``obj_id:visib_fract`` labels. If the axes do
not sit on the objects, a pose or intrinsics convention is wrong.

With ``poses`` (``--poses``), two more tiles per row, as bop_toolkit's ``vis_gt_poses`` draws them
(``generator.tools.overlay``): every instance's canonical mesh rendered under its ground-truth pose, its silhouette
contour over the RGB in the instance's colour (the mask tile's), and the depth difference, rendered minus measured
(the frames' ``depth``), on a fixed +-``DIFF_RANGE_MM`` diverging map (legend under the column; mid grey: only the
model has depth there, dark grey: only the measurement). Both read the same way on our shards and on a BOP folder
(``open_any``; ``split`` picks one of its splits).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from generator.core.conventions import project_points, transform_points
from generator.errors import InputError, OutputError, UsageError
from generator.formats.bop_read import BopDataset, bop_splits, image_ids, is_bop_folder, open_any
from generator.formats.shards import Dataset

__all__ = ["MAX_PREVIEW_FRAMES", "colorize_depth", "write_preview"]

MAX_PREVIEW_FRAMES = 256  # rows of the contact sheet (--frames): a few hundred MB of pixels at most


def colorize_depth(depth: np.ndarray, *more: np.ndarray) -> np.ndarray | list[np.ndarray]:
    """(H, W) metres -> (H, W, 3) uint8; 0 (no surface) is black. A perceptual-ish blue->yellow->red ramp. With
    ``more`` depth maps: a list of all of them coloured on the first one's scale (exact and sensor depth alike)."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    lo, hi = np.percentile(d[valid], [1, 99]) if valid.any() else (0.0, 1.0)
    out = [_ramp(np.asarray(x, dtype=np.float64), lo, hi) for x in (depth, *more)]
    return out if more else out[0]


def _ramp(d: np.ndarray, lo: float, hi: float) -> np.ndarray:
    valid = d > 0
    out = np.zeros(d.shape + (3,), np.uint8)
    if not valid.any():
        return out
    t = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
    t = 1.0 - t  # near = warm
    stops = np.array([[48, 18, 59], [70, 130, 250], [30, 220, 180], [180, 240, 50], [250, 180, 40], [200, 30, 10]],
                     dtype=np.float64)
    x = t * (len(stops) - 1)
    i = np.clip(np.floor(x).astype(int), 0, len(stops) - 2)
    f = (x - i)[..., None]
    rgb = stops[i] * (1 - f) + stops[i + 1] * f
    out[valid] = rgb[valid].astype(np.uint8)
    return out


def _palette(n: int) -> np.ndarray:
    rng = np.random.default_rng(12345)
    p = rng.integers(60, 256, size=(max(n, 1) + 1, 3))
    p[0] = 0
    return p.astype(np.uint8)


def _open(root: str | Path, split: str | None):
    """Our dataset (a folder or URL: ``Dataset``, its own errors) or a BOP folder or one of its split folders
    (``open_any``; ``split``: one of its splits, needed when it has several)."""
    bop_split_folder = not is_bop_folder(root) and is_bop_folder(Path(root).parent)
    if not is_bop_folder(root) and not bop_split_folder:
        if split is not None:
            raise UsageError(f"--split {split}: {root} is not a BOP dataset folder (our shards have no splits)")
        return Dataset(root)
    if is_bop_folder(root):
        splits = bop_splits(root)
        if split is None and len(splits) > 1:
            raise UsageError(f"{root}: several splits {splits}: say which one (--split NAME)")
        if split is not None and split not in splits:
            raise UsageError(f"--split {split}: {root} has no such split (splits: {splits})")
    return open_any(root, split)


def _mesh(ds, obj_id: int, cache: dict[int, tuple[np.ndarray, np.ndarray] | None]):
    """``(V metres, F)`` of an object's canonical mesh (the one its poses refer to), None if it cannot be read."""
    if obj_id not in cache:
        from generator.core.meshio import load_obj

        try:
            V, F = (ds.load_object_mesh(obj_id) if hasattr(ds, "load_object_mesh")
                    else load_obj(ds.object_mesh_path(obj_id)))[:2]
            cache[obj_id] = (np.asarray(V, np.float64), np.asarray(F, np.int64).reshape(-1, 3))
        except Exception:  # noqa: BLE001 - a missing or unreadable mesh: that instance is not drawn
            cache[obj_id] = None
    return cache[obj_id]


def write_preview(root: str | Path, out: str | Path | None = None, *, max_frames: int = 8, shard: int | None = None,
                  min_tile_width: int = 256, poses: bool = False, split: str | None = None) -> Path:
    from PIL import Image, ImageDraw

    from generator.tools.overlay import DIFF_RANGE_MM, ModelPose, add_legend, pose_overlay

    if not 1 <= int(max_frames) <= MAX_PREVIEW_FRAMES:
        raise InputError(f"preview: max_frames must be in [1, {MAX_PREVIEW_FRAMES}], got {max_frames}")
    ds = _open(root, split)
    out = Path(out) if out else Path(root) / "preview.png"
    pairs = [(s, f) for s, f in ds.frames() if shard is None or s == shard]
    if not pairs:
        which = f"no complete shard {shard} (complete: {ds.shard_indices})" if shard is not None else \
            "no complete shards"
        raise InputError(f"{root}: {which} to preview")
    step = max(1, len(pairs) // max_frames)
    pairs = pairs[::step][:max_frames]
    H, W = ds.shard(pairs[0][0]).image_size
    scale = max(1, int(np.ceil(min_tile_width / W)))
    tw, th = W * scale, H * scale
    sensor = "depth_sensor" in ds.read_frame(*pairs[0]).images  # a sensor model: exact | sensor depth side by side
    axes_col = 4 if sensor else 3
    cols = axes_col + 1 + (2 if poses else 0)
    legend = add_legend(np.zeros((0, tw, 3), np.uint8), DIFF_RANGE_MM) if poses else None
    sheet = Image.new("RGB", (cols * tw, len(pairs) * th + (len(legend) if poses else 0)), (0, 0, 0))
    meshes: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
    for row, (s, f) in enumerate(pairs):
        fr = ds.read_frame(s, f)
        rgb = fr.images["rgb"]
        inst = fr.images["instance"].astype(int)
        pal = _palette(int(inst.max()))
        overlay = rgb.copy()
        m = inst > 0
        overlay[m] = (0.35 * rgb[m] + 0.65 * pal[inst[m]]).astype(np.uint8)
        depths = colorize_depth(fr.images["depth"], fr.images["depth_sensor"]) if sensor else \
            [colorize_depth(fr.images["depth"])]
        tiles = [rgb, *depths, overlay, rgb]
        if poses:  # contours drawn at the tile's resolution (1 px), the depth difference upscaled
            models = [ModelPose(*mesh, ia.T_cam_obj, tuple(int(c) for c in pal[ia.inst_id % len(pal)]))
                      for ia in fr.annotation.instances if (mesh := _mesh(ds, ia.obj_id, meshes)) is not None]
            tiles += list(pose_overlay(rgb, fr.images["depth"], fr.annotation.K, models, scale=scale, width=2,
                                            legend=False))
        for c, t in enumerate(tiles):
            im = Image.fromarray(t)
            sheet.paste(im if im.size == (tw, th) else im.resize((tw, th), Image.NEAREST), (c * tw, row * th))
        draw = ImageDraw.Draw(sheet)
        ox, oy = axes_col * tw, row * th
        K = fr.annotation.K

        def to_px(uv: np.ndarray, ox: int = ox, oy: int = oy) -> list[tuple[float, float]]:
            # Continuous image coordinates (pixel centres at integers) -> sheet pixels.
            return [(ox + (u + 0.5) * scale, oy + (v + 0.5) * scale) for u, v in uv]

        for ia in fr.annotation.instances:
            if ia.px_count_visib == 0:
                continue
            o = ds.objects.get(ia.obj_id, {})
            L = 0.5 * float(o.get("diameter_m", 0.1))
            pts = np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]], dtype=np.float64)
            p = transform_points(ia.T_cam_obj, pts)
            if (p[:, 2] <= 0).any():
                continue
            uv = to_px(project_points(K, p))
            for k, col in zip((1, 2, 3), ((255, 40, 40), (40, 255, 40), (60, 120, 255)), strict=True):
                draw.line([uv[0], uv[k]], fill=col, width=max(1, scale // 2))
            x, y, w, h = (int(v) for v in ia.bbox_obj)
            draw.rectangle([ox + x * scale, oy + y * scale, ox + (x + w) * scale - 1, oy + (y + h) * scale - 1],
                           outline=tuple(int(c) for c in pal[ia.inst_id % len(pal)]), width=1)
            x, y, w, h = (int(v) for v in ia.bbox_visib)
            draw.rectangle([ox + x * scale, oy + y * scale, ox + (x + w) * scale - 1, oy + (y + h) * scale - 1],
                           outline=(255, 255, 255), width=2)
            draw.text((ox + x * scale + 2, oy + y * scale + 2), f"{ia.obj_id}:{ia.visib_fract:.2f}", fill=(255, 255, 0))
        bop = isinstance(ds, BopDataset)
        where = "scene {} image {}".format(*image_ids(ds, s, f)) if bop else f"shard {s} frame {f}"
        draw.text((4, row * th + 4), where, fill=(255, 255, 255))
    if legend is not None:
        sheet.paste(Image.fromarray(legend), ((cols - 1) * tw, len(pairs) * th))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        sheet.save(out)
    except (OSError, ValueError) as e:  # no such folder, read-only, full disk; an unknown image extension
        raise OutputError(f"cannot write the preview {out}: {getattr(e, 'strerror', None) or e}") from e
    return out
