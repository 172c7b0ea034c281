"""One view of one object instance: relaxed-box crop, resampling to S x S, back-projection and point sampling.

This is the processing FS6D (He et al., CVPR 2022, §3.1/§4) applies to the query and to every support view: crop the
RGB-D frame around a relaxed box of the object, resize it to a fixed size for the CNN, and sample a point cloud
from the depth for the point network; the model gathers each point's CNN feature at the point's pixel
(FFB6D-style pixel-to-point fusion).

Crop and intrinsics (a choice made once here and tested in ``tests/test_trainer_data_views.py``)
    Pixel convention of ``generator.core.conventions``: the centre of pixel (row v, column u) has image coordinates
    (u, v), so an image spans ``[-0.5, W - 0.5]``. A crop box is a square of side ``side`` pixels whose left/top
    *edges* are at ``(left, top)`` in image coordinates; output pixel (r, c) of the S x S crop has its centre at
    ``u = left + (c + 0.5) * a``, ``v = top + (r + 0.5) * a`` with ``a = side / S`` (an exact affine map).

    * RGB is resampled bilinearly at those coordinates (appearance for the CNN).
    * Depth, instance mask, UV and normals are resampled by *nearest neighbour*: output pixel (r, c) copies source
      pixel ``(round(v), round(u))``; depth is never blended across silhouettes.
    * Points: each output pixel's 3D point is the exact back-projection, with the ORIGINAL K, of the full-resolution
      source pixel it copies (``generator.core.conventions.backproject_depth`` at that pixel). So points are exact
      surface samples whatever the crop/resize.
    * ``K_crop`` describes the crop's pixel grid exactly (``fx' = fx / a``, ``cx' = (cx - left) / a - 0.5``, ...):
      projecting a point with ``K_crop`` lands within ``0.5 / a`` crop pixels (half a *source* pixel) of the
      centre of the crop pixel that holds it (nearest-neighbour offset); when downsampling (``a >= 1``) rounding
      the projection gives back the same crop pixel.

    Pixels whose source lies outside the image get depth 0, mask False, RGB 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from generator.core.conventions import backproject_pixels
from trainer.geometry.normals import estimate_normals_at

__all__ = [
    "CropBox",
    "EpisodeError",
    "ViewCrop",
    "backproject_pixels",
    "crop_view",
    "relaxed_box",
    "sample_points",
]


class EpisodeError(RuntimeError):
    """A view cannot give a usable sample (no valid depth in the crop, empty mask...)."""


@dataclass(frozen=True)
class CropBox:
    """Square crop: left/top edges in image coordinates (pixel centres at integers) and side in source pixels."""

    left: float
    top: float
    side: float

    def affine(self, size: int) -> tuple[float, float, float]:
        """``(a, bu, bv)``: output pixel (r, c) centre is at ``u = a c + bu``, ``v = a r + bv``."""
        a = self.side / size
        return a, self.left + 0.5 * a, self.top + 0.5 * a

    def crop_K(self, K: np.ndarray, size: int) -> np.ndarray:
        """Intrinsics (3, 3) of the S x S crop: ``c = (u - bu) / a`` applied to the rows of K."""
        a, bu, bv = self.affine(size)
        K = np.asarray(K, dtype=np.float64)
        A = np.array([[1.0 / a, 0.0, -bu / a], [0.0, 1.0 / a, -bv / a], [0.0, 0.0, 1.0]])
        return A @ K


def relaxed_box(
    bbox_visib: np.ndarray,
    enlarge: float,
    *,
    jitter: float = 0.0,
    rng: np.random.Generator | None = None,
) -> CropBox:
    """Square relaxed box around a BOP ``[x, y, w, h]`` box (pixels x..x+w-1, y..y+h-1).

    The side is ``enlarge * max(w, h)``, centred on the box centre; with ``jitter > 0`` (training) the centre moves
    by up to ``jitter * side`` along each axis and the side scales by ``1 + U(-jitter, jitter)``.
    """
    x, y, w, h = (float(v) for v in np.asarray(bbox_visib).reshape(4))
    if w <= 0 or h <= 0:
        raise EpisodeError(f"relaxed_box: empty box {[x, y, w, h]}")
    cu, cv = x + (w - 1) / 2.0, y + (h - 1) / 2.0
    side = enlarge * max(w, h)
    if jitter > 0:
        if rng is None:
            raise ValueError("relaxed_box: jitter needs an rng")
        du, dv, ds = rng.uniform(-jitter, jitter, size=3)
        cu, cv = cu + du * side, cv + dv * side
        side *= 1.0 + ds
    side = max(side, 1.0)
    return CropBox(cu - side / 2.0, cv - side / 2.0, side)


@dataclass
class ViewCrop:
    """An S x S crop of one frame around one instance (numpy, see the module docstring for the resampling).

    rgb: (S, S, 3) uint8, bilinear. depth: (S, S) float32 metres, 0 = invalid. mask: (S, S) bool, the instance.
    uv: (S, S, 2) float32 (OBJ convention, v up).
    unique: (S, S) bool, one crop pixel per source pixel (when upsampling, nearest-neighbour resampling repeats a
    source pixel over several crop pixels; ``unique`` keeps the one whose centre is nearest to the source pixel
    centre, so sampled points are distinct surface points).
    src_v, src_u: (S, S) int64 the source pixel each crop pixel copies (clipped to the image).
    K: (3, 3) crop intrinsics. K_src: (3, 3) the frame's intrinsics. box: the crop box in source pixels.

    Points and normals are computed only where asked (``points_at`` / ``normals_at``; the full maps ``points`` /
    ``normal`` exist for inspection): back-projecting S x S pixels per view to keep N of them is wasted work.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    uv: np.ndarray
    unique: np.ndarray
    src_v: np.ndarray
    src_u: np.ndarray
    K: np.ndarray
    K_src: np.ndarray
    box: CropBox
    normal_src: np.ndarray | None = None  # (H, W, 3) the frame's normal pass, if any
    # (H, W) the frame's depth (metres, invalid = 0): without a normal pass, normals are estimated from it
    # (``trainer.geometry.normals``); None = no normals (zeros)
    depth_src: np.ndarray | None = None

    @property
    def has_normals(self) -> bool:
        return self.normal_src is not None or self.depth_src is not None

    def points_at(self, pix: np.ndarray) -> np.ndarray:
        """(n,) flat crop indices -> (n, 3) float64 camera-frame points (exact back-projection, 0 where invalid)."""
        d = self.depth.reshape(-1)[pix]
        p = backproject_pixels(d, self.K_src, self.src_v.reshape(-1)[pix], self.src_u.reshape(-1)[pix])
        p[d == 0] = 0.0
        return p

    def normals_at(self, pix: np.ndarray) -> np.ndarray:
        """(n,) flat crop indices -> (n, 3) float64 camera-frame normals: the frame's normal pass, else estimated
        from its depth (``trainer.geometry.normals.estimate_normals_at``), else 0; 0 outside the depth."""
        sv, su = self.src_v.reshape(-1)[pix], self.src_u.reshape(-1)[pix]
        if self.normal_src is not None:
            n = self.normal_src[sv, su].astype(np.float64)
        elif self.depth_src is not None:
            n = estimate_normals_at(self.depth_src, self.K_src, sv, su)
        else:
            return np.zeros((len(pix), 3))
        n[self.depth.reshape(-1)[pix] == 0] = 0.0
        return n

    @property
    def points(self) -> np.ndarray:
        """(S, S, 3) float64, the full point map."""
        S = self.depth.shape[0]
        return self.points_at(np.arange(S * S)).reshape(S, S, 3)

    @property
    def normal(self) -> np.ndarray:
        """(S, S, 3) float64, the full normal map."""
        S = self.depth.shape[0]
        return self.normals_at(np.arange(S * S)).reshape(S, S, 3)


def _first_of_each_source(src: np.ndarray, coord: np.ndarray) -> np.ndarray:
    """(S,) bool: for each source index in ``src`` (non-decreasing), the output position nearest to it."""
    err = np.abs(coord - src)
    order = np.lexsort((err, src))
    keep = np.zeros(len(src), dtype=bool)
    first = np.ones(len(order), dtype=bool)
    first[1:] = src[order][1:] != src[order][:-1]
    keep[order[first]] = True
    return keep


def _bilinear_rgb(rgb: np.ndarray, u: np.ndarray, v: np.ndarray, inside_u: np.ndarray,
                  inside_v: np.ndarray) -> np.ndarray:
    """Separable bilinear resampling of (H, W, 3) uint8 at column coords u (S,) and row coords v (S,)."""
    H, W = rgb.shape[:2]
    uc = np.clip(u, 0.0, W - 1.0)
    vc = np.clip(v, 0.0, H - 1.0)
    u0 = np.floor(uc).astype(np.int64)
    v0 = np.floor(vc).astype(np.int64)
    u1 = np.minimum(u0 + 1, W - 1)
    v1 = np.minimum(v0 + 1, H - 1)
    wu = (uc - u0).astype(np.float32)[None, :, None]
    wv = (vc - v0).astype(np.float32)[:, None, None]
    # Separable: interpolate the needed rows first (S, W, 3), then the needed columns (S, S, 3).
    rows = rgb[v0].astype(np.float32) * (1 - wv) + rgb[v1].astype(np.float32) * wv
    out = rows[:, u0] * (1 - wu) + rows[:, u1] * wu
    out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    out[~inside_v] = 0
    out[:, ~inside_u] = 0
    return out


def crop_view(
    images: dict[str, np.ndarray],
    K: np.ndarray,
    inst_id: int,
    box: CropBox,
    size: int,
    *,
    depth_max_m: float = np.inf,
    estimate_normals: bool = True,
) -> ViewCrop:
    """Crop and resample one frame's images around a box (see the module docstring for the conventions).

    Args:
        images: a frame's arrays from ``generator.formats.shards`` (``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32,
            ``instance`` (H, W) uint16, ``uv`` (H, W, 2) float32, optional ``normal`` (H, W, 3) float32).
        K: (3, 3) the frame's intrinsics. inst_id: the instance's id in the mask. box: the crop box.
        size: S, the output side. depth_max_m: depths beyond it count as invalid (0).
        estimate_normals: without a ``normal`` image, estimate normals from the depth (``ViewCrop.normals_at``);
            False: zeros.
    """
    depth = images["depth"]
    H, W = depth.shape
    S = int(size)
    a, bu, bv = box.affine(S)
    u = a * np.arange(S) + bu  # (S,) source column coordinate of each output column centre
    v = a * np.arange(S) + bv  # (S,) source row coordinate of each output row centre
    su = np.floor(u + 0.5).astype(np.int64)  # nearest source pixel
    sv = np.floor(v + 0.5).astype(np.int64)
    in_u = (su >= 0) & (su < W)
    in_v = (sv >= 0) & (sv < H)
    suc = np.clip(su, 0, W - 1)
    svc = np.clip(sv, 0, H - 1)
    inside = in_v[:, None] & in_u[None, :]  # (S, S)
    flat = svc[:, None] * W + suc[None, :]  # (S, S) flat source index

    d = np.take(depth.reshape(-1), flat).astype(np.float32)
    d[~inside | ~(d > 0) | ~(d <= depth_max_m) | ~np.isfinite(d)] = 0.0
    mask = (np.take(images["instance"].reshape(-1), flat) == inst_id) & inside & (d > 0)
    if "uv" in images:
        uv = np.take(images["uv"].reshape(-1, 2), flat, axis=0).astype(np.float32)
        uv[~inside] = 0.0
    else:  # datasets without a UV pass (BOP folders): zeros, and texture blending has nothing to look up
        uv = np.zeros((S, S, 2), dtype=np.float32)
    rgb = _bilinear_rgb(images["rgb"], u, v, in_u, in_v)
    unique = _first_of_each_source(sv, v)[:, None] & _first_of_each_source(su, u)[None, :]
    src_v, src_u = np.broadcast_to(svc[:, None], (S, S)), np.broadcast_to(suc[None, :], (S, S))
    return ViewCrop(rgb=rgb, depth=d, mask=mask, uv=uv, unique=unique, src_v=src_v, src_u=src_u,
                    K=box.crop_K(K, S), K_src=np.asarray(K, dtype=np.float64), box=box,
                    normal_src=images.get("normal"),
                    depth_src=_valid_depth(depth, depth_max_m) if estimate_normals and "normal" not in images else None)


def _valid_depth(depth: np.ndarray, depth_max_m: float) -> np.ndarray:
    """The frame's depth with what counts as invalid (non-finite, <= 0, beyond ``depth_max_m``) set to 0."""
    ok = np.isfinite(depth) & (depth > 0) & (depth <= depth_max_m)
    return depth if ok.all() else np.where(ok, depth, 0.0).astype(depth.dtype)


def sample_points(
    candidates: np.ndarray,
    num_points: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Choose ``num_points`` pixels among a boolean (S, S) candidate map, uniformly at random.

    Returns:
        pix: (N,) int64 flat indices ``r * S + c`` into the crop (what the model's pixel->point fusion gathers at).
        valid: (N,) bool. With fewer candidates than N, all candidates are taken once and the rest are random
        repeats marked ``valid = False`` (padding, to be ignored by losses).

    Raises:
        EpisodeError: no candidate pixel at all.
    """
    flat = np.flatnonzero(np.asarray(candidates).reshape(-1))
    n = int(num_points)
    if len(flat) == 0:
        raise EpisodeError("sample_points: no valid pixel in the crop")
    if len(flat) >= n:
        return rng.choice(flat, size=n, replace=False).astype(np.int64), np.ones(n, dtype=bool)
    pad = rng.choice(flat, size=n - len(flat), replace=True)
    pix = np.concatenate([rng.permutation(flat), pad]).astype(np.int64)
    valid = np.zeros(n, dtype=bool)
    valid[: len(flat)] = True
    return pix, valid
