"""Online augmentations: texture blending through the UV pass (FS6D §3.2) and box-cage shape deformation (FS-Net).

Texture blending
    FS6D (He et al., CVPR 2022, §3.2) replaces object appearances online with real images, to stop the network
    from memorising the few textures of the synthetic objects: each rendered frame carries the per-pixel texture
    coordinates of the visible surface (``uv`` pass), so a new texture is one lookup per pixel — no re-rendering.
    Pixels outside the object mask are left exactly as rendered.

    UV convention (the canonical meshes' OBJ convention, also the fake renderer's and Blender's): ``(u, v)`` in
    [0, 1], u = 0 at the LEFT edge of the texture image, v = 0 at its BOTTOM edge; texel (row i, column j) of an
    (Ht, Wt) image covers ``u in [j / Wt, (j + 1) / Wt)``, ``v in (1 - (i + 1) / Ht, 1 - i / Ht]``. That is
    ``torch.nn.functional.grid_sample`` with ``align_corners=False`` and grid ``x = 2u - 1``, ``y = 1 - 2v``
    (y = -1 is the top edge). Coordinates outside [0, 1] wrap (tiling); lookups are bilinear.

    All views of one episode (query and supports) get the same texture: the network must still find the same
    surface in every view. ``trainer.data.batch`` blends per episode in the loader workers (``data.texture_blend_prob``);
    ``trainer.data.batch.blend_batch_textures`` does the same on a collated batch on its device (GPU) instead.

Shape deformation
    FS-Net (Chen et al., CVPR 2021, §3.4) deforms the object's points inside its bounding box cage to enlarge the
    shape distribution. We use its simplest form, per-axis scaling of the object-frame points ``p' = S p`` with
    ``S = diag(s)``, ``s_i ~ U[1 - r, 1 + r]``, applied with the *same* ``s`` to the support points (object frame),
    the query points (camera frame, through the pose: ``p' = T S inv(T) p``) and normals (``n' ~ S^-1 n``), so
    ground-truth correspondences stay pairs (distances change by at most a factor ``max(s)``) and ``T_cam_obj``
    stays the pose of the deformed object.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the universal torch idiom)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "TextureBank",
    "apply_uv_texture",
    "blend_episode_textures",
    "deform_camera_points",
    "deform_normals",
    "deform_object_points",
    "denormalize_rgb",
    "normalize_rgb",
    "sample_axis_scales",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------------------------- normalisation
def normalize_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """(*, 3, H, W) float RGB in [0, 1] -> ImageNet-normalised (``(x - mean) / std`` per channel)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=rgb.dtype, device=rgb.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=rgb.dtype, device=rgb.device).view(3, 1, 1)
    return (rgb - mean) / std


def denormalize_rgb(x: torch.Tensor) -> torch.Tensor:
    """Inverse of ``normalize_rgb``: (*, 3, H, W) -> RGB in [0, 1] (not clipped)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(3, 1, 1)
    return x * std + mean


# ------------------------------------------------------------------------------------------- texture blending
def apply_uv_texture(
    rgb: torch.Tensor,
    uv: torch.Tensor,
    mask: torch.Tensor,
    textures: torch.Tensor,
) -> torch.Tensor:
    """Replace the masked pixels of ``rgb`` by ``textures`` looked up at ``uv`` (see the module docstring).

    Args:
        rgb: (B, 3, H, W) float images (any range; returned unchanged outside the mask, bit for bit).
        uv: (B, H, W, 2) float texture coordinates (u, v), OBJ convention (v = 0 at the bottom).
        mask: (B, H, W) bool, where to write.
        textures: (B, 3, Ht, Wt) float, one texture per image, same dtype/device as ``rgb``.

    Returns:
        (B, 3, H, W) tensor.
    """
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"apply_uv_texture: rgb must be (B,3,H,W), got {tuple(rgb.shape)}")
    B, _, H, W = rgb.shape
    if uv.shape != (B, H, W, 2) or mask.shape != (B, H, W) or textures.ndim != 4 or textures.shape[:2] != (B, 3):
        raise ValueError(f"apply_uv_texture: uv {tuple(uv.shape)}, mask {tuple(mask.shape)}, textures "
                         f"{tuple(textures.shape)} do not fit rgb {tuple(rgb.shape)}")  # fmt: skip
    uv = uv.to(dtype=textures.dtype)
    # Wrap coordinates outside [0, 1] (tiling); keep exactly 0 and 1 as they are (edges of the image).
    uv = torch.where((uv >= 0) & (uv <= 1), uv, uv - torch.floor(uv))
    grid = torch.stack([2.0 * uv[..., 0] - 1.0, 1.0 - 2.0 * uv[..., 1]], dim=-1)  # (B, H, W, 2): x right, y down
    tex = F.grid_sample(textures, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return torch.where(mask.unsqueeze(1), tex.to(rgb.dtype), rgb)


class TextureBank:
    """A pool of textures resampled to one square size, as a (T, 3, s, s) float tensor in [0, 1].

    Build it from arrays (``TextureBank(list_of_uint8_HxWx3)``) or from the project's texture pool
    (``TextureBank.from_pool``, which uses ``generator.assets.textures``); anything yielding (H, W, 3) uint8 arrays
    plugs in.
    """

    def __init__(self, textures: Sequence[np.ndarray] | torch.Tensor, size: int = 256) -> None:
        if isinstance(textures, torch.Tensor):
            t = textures.float()
            if t.ndim != 4 or t.shape[1] != 3:
                raise ValueError(f"TextureBank: tensor must be (T,3,H,W), got {tuple(t.shape)}")
            if t.shape[-2:] != (size, size):
                t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
            self.textures = t.contiguous()
        else:
            out = []
            for i, a in enumerate(textures):
                a = np.asarray(a)
                if a.ndim != 3 or a.shape[2] < 3 or a.dtype != np.uint8:
                    raise ValueError(f"TextureBank: texture {i} must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
                t = torch.from_numpy(np.ascontiguousarray(a[..., :3])).permute(2, 0, 1)[None].float() / 255.0
                t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
                out.append(t[0])
            if not out:
                raise ValueError("TextureBank: no textures")
            self.textures = torch.stack(out).clamp_(0.0, 1.0).contiguous()
        self.size = int(size)
        self._normalized: TextureBank | None = None

    def __len__(self) -> int:
        return int(self.textures.shape[0])

    def normalized(self) -> TextureBank:
        """The same textures ImageNet-normalised (``normalize_rgb``), cached: for blending into normalised crops."""
        if getattr(self, "_normalized", None) is None:
            nb = TextureBank.__new__(TextureBank)
            nb.textures = normalize_rgb(self.textures).contiguous()
            nb.size = self.size
            nb._normalized = None
            self._normalized = nb
        return self._normalized

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_normalized": None}  # recomputed where needed, not shipped to workers twice

    @staticmethod
    def from_pool(cache_dir: str | Path | None = None, size: int = 256, max_textures: int | None = None,
                  source: str | Path | None = None) -> TextureBank:  # fmt: skip
        """Textures of ``generator.assets.textures.texture_pool(source, cache_dir)`` (paths or arrays)."""
        from generator.assets import textures as tx  # written by the asset engineer; optional at import time

        pool = tx.texture_pool(source, cache_dir)
        items = list(pool)[: max_textures or None]
        arrays = [np.asarray(tx.load_texture(p)) if isinstance(p, str | Path) else np.asarray(p) for p in items]
        return TextureBank(arrays, size)


def blend_episode_textures(
    rgb: torch.Tensor,
    uv: torch.Tensor,
    mask: torch.Tensor,
    bank: TextureBank,
    tex_ids: torch.Tensor,
    apply: torch.Tensor,
) -> torch.Tensor:
    """Texture blending on a batch of episodes: every view of episode e gets texture ``tex_ids[e]`` if ``apply[e]``.

    Args:
        rgb: (E, V, 3, H, W) float in [0, 1] (V = 1 query + k supports, or any views of one object).
        uv: (E, V, H, W, 2). mask: (E, V, H, W) bool (the episode object's mask in each view).
        bank: the texture pool. tex_ids: (E,) int64 indices into it. apply: (E,) bool.

    Returns:
        (E, V, 3, H, W); episodes with ``apply = False`` are returned unchanged.
    """
    E, V = rgb.shape[:2]
    if not bool(apply.any()):
        return rgb
    tex = bank.textures.to(device=rgb.device, dtype=rgb.dtype)[tex_ids.to(rgb.device)]  # (E, 3, s, s)
    tex = tex[:, None].expand(E, V, *tex.shape[1:]).reshape(E * V, *tex.shape[1:])
    m = mask & apply.to(mask.device).view(E, 1, 1, 1)
    out = apply_uv_texture(rgb.reshape(E * V, *rgb.shape[2:]), uv.reshape(E * V, *uv.shape[2:]),
                           m.reshape(E * V, *mask.shape[2:]), tex)  # fmt: skip
    return out.view(E, V, *rgb.shape[2:])


# ------------------------------------------------------------------------------------------ shape deformation
def sample_axis_scales(rng: np.random.Generator, deform_range: float) -> np.ndarray:
    """(3,) float64 per-axis scale factors ``U[1 - r, 1 + r]`` (FS-Net box-cage scaling)."""
    return rng.uniform(1.0 - deform_range, 1.0 + deform_range, size=3)


def deform_object_points(p_obj: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(..., 3) object-frame points -> ``S p`` with ``S = diag(scales)``."""
    return np.asarray(p_obj, dtype=np.float64) * np.asarray(scales, dtype=np.float64)


def deform_normals(n_obj: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(..., 3) object-frame normals under ``p -> S p``: ``n' = S^-1 n / ||S^-1 n||`` (0 stays 0)."""
    n = np.asarray(n_obj, dtype=np.float64) / np.asarray(scales, dtype=np.float64)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0)


def deform_camera_points(p_cam: np.ndarray, T_cam_obj: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> ``T S inv(T) p``: the object deformed in place, its pose unchanged."""
    T = np.asarray(T_cam_obj, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    p_obj = (np.asarray(p_cam, dtype=np.float64) - t) @ R  # R^T (p - t), row-vector form
    return deform_object_points(p_obj, scales) @ R.T + t
