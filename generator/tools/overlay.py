"""Pose overlays in the manner of bop_toolkit's ``vis_gt_poses``: each model rendered under a pose, its silhouette
contour drawn over the RGB image, and a depth-difference panel (rendered model depth minus measured depth).

The models are rendered by the project's own z-buffer rasteriser (``generator.core.raster``, the conventions of
``generator.core.conventions``: OpenCV camera, pixel centres at integer coordinates, planar depth in metres), each
one alone and only inside its projected box (``render_model``), so an overlay of a 640 x 480 image costs a few
milliseconds per object. The pieces:

* ``render_model`` -> ``RenderedModel``: a model's depth inside its box (``inf`` where it does not cover a pixel).
* ``contour`` / ``draw_contours``: the silhouette's border pixels (the inner border, 1 or 2 px wide) in a colour.
* ``rendered_depth``: the nearest rendered surface of several models (0 where none).
* ``depth_difference`` / ``colorize_difference``: rendered minus measured depth where both exist, on a diverging map
  with a fixed range (``DIFF_RANGE_MM``; blue = the model in front of the measured surface, red = behind it),
  grey where only one of the two exists (mid grey: only the model, dark grey: only the measurement), black where
  neither; ``add_legend`` prints the range under the panel.
* ``pose_overlay``: all of it for one image: ``(contour panel, depth-difference panel with its legend)``.

Users: ``python -m generator preview --poses`` (``generator.tools.preview``) and the trainer's ``predict`` /
``eval --vis`` (``trainer.eval.vis``: the predicted and the ground-truth pose in two colours).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from generator.core.conventions import _check_K, transform_points
from generator.core.raster import rasterize

__all__ = ["DARK_GREY", "DIFF_RANGE_MM", "GREY", "ModelPose", "RenderedModel", "add_legend", "colorize_difference",
           "contour", "depth_difference", "draw_contours", "pose_overlay", "render_model", "rendered_depth"]

DIFF_RANGE_MM = 20.0  # the depth-difference map's fixed range: +-20 mm at full colour
GREY = (128, 128, 128)  # depth-difference panel: rendered depth, no measurement
DARK_GREY = (64, 64, 64)  # depth-difference panel: measured depth, no model
_NEAR = 1e-3


@dataclass
class ModelPose:
    """A model to draw: vertices ``V`` (N, 3) metres in the object frame, faces ``F`` (M, 3), its pose
    ``T_cam_obj`` (4, 4) and an RGB colour."""

    V: np.ndarray
    F: np.ndarray
    T_cam_obj: np.ndarray
    color: tuple[int, int, int] = (0, 255, 0)


@dataclass
class RenderedModel:
    """A model rendered alone inside its projected box: ``depth`` (h, w) planar metres, ``inf`` where the model does
    not cover the pixel centre; the box is image rows ``y0:y0 + h`` and columns ``x0:x0 + w``."""

    x0: int
    y0: int
    depth: np.ndarray

    @property
    def mask_crop(self) -> np.ndarray:
        return np.isfinite(self.depth)

    def full(self, height: int, width: int, fill: float = 0.0) -> np.ndarray:
        """The depth as an (H, W) image, ``fill`` outside the model."""
        out = np.full((height, width), fill, dtype=np.float64)
        h, w = self.depth.shape
        crop = out[self.y0:self.y0 + h, self.x0:self.x0 + w]
        crop[self.mask_crop] = self.depth[self.mask_crop]
        return out

    def mask(self, height: int, width: int) -> np.ndarray:
        """(H, W) bool: the pixels the model covers (its amodal silhouette: nothing occludes it)."""
        return self.full(height, width, 0.0) > 0


def render_model(V: np.ndarray, F: np.ndarray, T_cam_obj: np.ndarray, K: np.ndarray, height: int,
                 width: int) -> RenderedModel:
    """Rasterise the mesh ``(V, F)`` (object frame, metres) under ``T_cam_obj`` with intrinsics ``K`` into an
    ``height`` x ``width`` image, only inside the model's projected box (the pixel-centre rule of
    ``generator.core.raster``: the result equals the full-image ``rasterize`` there). A model entirely behind the
    camera or outside the image gives an empty (0 x 0) crop."""
    K = _check_K(K)
    H, W = int(height), int(width)
    V_cam = transform_points(np.asarray(T_cam_obj, dtype=np.float64), np.asarray(V, dtype=np.float64))
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    front = V_cam[:, 2] >= _NEAR
    if not front.any() or len(F) == 0:
        return RenderedModel(0, 0, np.zeros((0, 0)))
    p = V_cam[front]
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 1] * p[:, 1] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    x0, x1 = max(0, int(np.ceil(u.min()))), min(W - 1, int(np.floor(u.max())))
    y0, y1 = max(0, int(np.ceil(v.min()))), min(H - 1, int(np.floor(v.max())))
    if x1 < x0 or y1 < y0:
        return RenderedModel(0, 0, np.zeros((0, 0)))
    Kc = K.copy()
    Kc[0, 2] -= x0  # the crop's pixel (v, u) is the image's (v + y0, u + x0): the same rays
    Kc[1, 2] -= y0
    with np.errstate(invalid="ignore", divide="ignore"):  # vertices behind the camera: their triangles are dropped
        r = rasterize(V_cam, F, Kc, y1 - y0 + 1, x1 - x0 + 1, near=_NEAR)
    return RenderedModel(x0, y0, r.depth)


def rendered_depth(rendered: Sequence[RenderedModel], height: int, width: int) -> np.ndarray:
    """The nearest surface of several rendered models as an (H, W) depth image (metres, 0 where none)."""
    out = np.full((int(height), int(width)), np.inf)
    for r in rendered:
        h, w = r.depth.shape
        crop = out[r.y0:r.y0 + h, r.x0:r.x0 + w]
        np.minimum(crop, r.depth, out=crop)
    out[~np.isfinite(out)] = 0.0
    return out


def contour(mask: np.ndarray, width: int = 1) -> np.ndarray:
    """The inner border of a mask: its pixels with a 4-neighbour outside it (or on the image edge); ``width`` 2
    adds the ring just inside."""
    m = np.asarray(mask, dtype=bool)
    out = np.zeros_like(m)
    inner = m
    for _ in range(max(1, int(width))):
        p = np.pad(inner, 1, constant_values=False)
        core = inner & p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
        out |= inner & ~core
        inner = core
    return out


def draw_contours(rgb: np.ndarray, rendered: Sequence[RenderedModel], colors: Sequence[tuple[int, int, int]],
                  width: int = 1, scale: int = 1) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3) uint8 with each rendered model's silhouette contour in its colour (later models
    drawn over earlier ones). ``scale`` > 1: the image enlarged that many times (nearest pixel) and the contours
    drawn at the enlarged resolution, still ``width`` px wide."""
    k = max(1, int(scale))
    out = np.array(rgb, dtype=np.uint8, copy=True)
    if k > 1:
        out = out.repeat(k, axis=0).repeat(k, axis=1)
    for r, col in zip(rendered, colors, strict=True):
        h, w = r.depth.shape
        if h == 0 or w == 0:
            continue
        # The crop is the projected box, the silhouette may touch its edge: pad so that edge is not a border.
        y0, x0 = max(r.y0 - 1, 0), max(r.x0 - 1, 0)
        m = np.zeros((min(h + 2, out.shape[0] // k - y0), min(w + 2, out.shape[1] // k - x0)), dtype=bool)
        m[r.y0 - y0:r.y0 - y0 + h, r.x0 - x0:r.x0 - x0 + w] = r.mask_crop
        if k > 1:
            m = m.repeat(k, axis=0).repeat(k, axis=1)
        c = contour(m, width)
        out[k * y0:k * y0 + m.shape[0], k * x0:k * x0 + m.shape[1]][c] = np.asarray(col, dtype=np.uint8)
    return out


def depth_difference(rendered: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(diff, only)``: rendered minus measured depth in metres where both are > 0 (NaN elsewhere), and where only
    one exists: ``only`` (H, W) int8, 1 = only the rendered depth, 2 = only the measured one, 0 = both or neither."""
    r = np.asarray(rendered, dtype=np.float64)
    m = np.nan_to_num(np.asarray(measured, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    has_r, has_m = r > 0, m > 0
    diff = np.where(has_r & has_m, r - m, np.nan)
    only = np.where(has_r & ~has_m, 1, np.where(has_m & ~has_r, 2, 0)).astype(np.int8)
    return diff, only


_COOLWARM = np.array([[59, 76, 192], [144, 178, 254], [221, 221, 221], [245, 156, 125], [180, 4, 38]],
                     dtype=np.float64)


def _diverging(t: np.ndarray) -> np.ndarray:
    """t in [-1, 1] -> (.., 3) uint8 on a blue - light grey - red ramp."""
    x = (np.clip(t, -1, 1) + 1) / 2 * (len(_COOLWARM) - 1)
    i = np.clip(np.floor(x).astype(int), 0, len(_COOLWARM) - 2)
    f = (x - i)[..., None]
    return (_COOLWARM[i] * (1 - f) + _COOLWARM[i + 1] * f).round().astype(np.uint8)


def colorize_difference(diff: np.ndarray, only: np.ndarray, range_mm: float = DIFF_RANGE_MM) -> np.ndarray:
    """(H, W, 3) uint8: ``diff`` (metres) on the diverging map, +-``range_mm`` at full colour (clipped beyond);
    where ``only`` (``depth_difference``) says one depth exists: ``GREY`` (only the model), ``DARK_GREY`` (only the
    measurement); black where neither."""
    out = np.zeros(diff.shape + (3,), np.uint8)
    both = np.isfinite(diff)
    out[both] = _diverging(diff[both] * 1000.0 / float(range_mm))
    out[only == 1] = GREY
    out[only == 2] = DARK_GREY
    return out


def add_legend(panel: np.ndarray, range_mm: float = DIFF_RANGE_MM, title: str = "rendered - measured depth") \
        -> np.ndarray:
    """``panel`` with a legend strip below it: the colour bar from -range to +range and its values in mm."""
    from PIL import Image, ImageDraw

    H, W = panel.shape[:2]
    strip_h = 36
    strip = np.zeros((strip_h, W, 3), np.uint8)
    bar = _diverging(np.linspace(-1, 1, max(W - 8, 1)))
    strip[2:10, 4:4 + len(bar)] = bar[None]
    im = Image.fromarray(strip)
    d = ImageDraw.Draw(im)
    r = f"{float(range_mm):g}"
    d.text((4, 12), f"-{r}", fill=(200, 200, 200))
    d.text((max(W // 2 - 3, 0), 12), "0", fill=(200, 200, 200))
    d.text((max(W - 8 - 6 * (len(r) + 3), 0), 12), f"+{r} mm", fill=(200, 200, 200))
    d.text((4, 23), title if W >= 6 * len(title) + 8 else "render-meas", fill=(160, 160, 160))
    return np.concatenate([np.asarray(panel, np.uint8), np.asarray(im)], axis=0)


def pose_overlay(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, models: Sequence[ModelPose | tuple], *,
                 range_mm: float = DIFF_RANGE_MM, width: int = 1, scale: int = 1, legend: bool = True,
                 diff_models: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The two panels for one image: ``rgb`` (H, W, 3) uint8 with every model's silhouette contour in its colour,
    and the depth difference (the nearest rendered surface of the models, or of ``diff_models``' indices only,
    minus ``depth`` (H, W) metres, 0 = no measurement), with the range legend below it when ``legend``. Both
    enlarged ``scale`` times (``draw_contours``: contours stay ``width`` px wide). ``models``: ``ModelPose`` or
    ``(V, F, T_cam_obj, colour)`` tuples."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    H, W = rgb.shape[:2]
    ms = [m if isinstance(m, ModelPose) else ModelPose(*m) for m in models]
    rendered = [render_model(m.V, m.F, m.T_cam_obj, K, H, W) for m in ms]
    panel = draw_contours(rgb, rendered, [m.color for m in ms], width, scale)
    use = rendered if diff_models is None else [rendered[i] for i in diff_models]
    diff, one = depth_difference(rendered_depth(use, H, W), depth)
    dpanel = colorize_difference(diff, one, range_mm)
    if scale > 1:
        dpanel = dpanel.repeat(scale, axis=0).repeat(scale, axis=1)
    return panel, (add_legend(dpanel, range_mm) if legend else dpanel)
