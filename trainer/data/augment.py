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
    surface in every view. Textures come from a ``TextureBank`` held in memory (the built-in pool, the offline
    default) or a ``FolderTextureBank`` streamed from any image folder (``data.texture_dir``: COCO, ImageNet, ...),
    decoded on demand into a byte-bounded cache per worker process. ``trainer.data.batch`` blends per episode in the
    loader workers (``data.texture_blend_prob``).

Shape deformation
    FS-Net (Chen et al., CVPR 2021, §3.4) deforms the object's points inside its bounding box cage to enlarge the
    shape distribution. We use its simplest form, per-axis scaling of the object-frame points ``p' = S p`` with
    ``S = diag(s)``, ``s_i ~ U[1 - r, 1 + r]``, applied with the *same* ``s`` to the support points (object frame),
    the query points (camera frame, through the pose: ``p' = T S inv(T) p``) and normals (``n' ~ S^-1 n``), so
    ground-truth correspondences stay pairs (distances change by at most a factor ``max(s)``) and ``T_cam_obj``
    stays the pose of the deformed object.
"""

from __future__ import annotations

import os
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the universal torch idiom)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "TEXTURE_IMAGE_SUFFIXES",
    "FolderTextureBank",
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
                         f"{tuple(textures.shape)} do not fit rgb {tuple(rgb.shape)}")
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

    def take(self, ids: torch.Tensor) -> torch.Tensor:
        """(n, 3, s, s) textures ``ids`` ((n,) int64)."""
        return self.textures[ids.to(self.textures.device)]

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
                  source: str | Path | None = None) -> TextureBank:
        """Textures of ``generator.assets.textures.texture_pool(source, cache_dir)`` (paths or arrays)."""
        from generator.assets import textures as tx  # written by the asset engineer; optional at import time

        pool = tx.texture_pool(source, cache_dir)
        items = list(pool)[: max_textures or None]
        arrays = [np.asarray(tx.load_texture(p)) if isinstance(p, str | Path) else np.asarray(p) for p in items]
        return TextureBank(arrays, size)


#: Image files a ``FolderTextureBank`` picks up (lower-case suffixes).
TEXTURE_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class _ByteLRU:
    """Least-recently-used map of tensors whose total ``nbytes`` stays <= ``max_bytes`` (a tensor larger than the
    bound is never kept)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self.items: OrderedDict[int, torch.Tensor] = OrderedDict()
        self.nbytes = 0
        self.misses = 0  # gets that found nothing (the caller then decodes)

    def get(self, key: int) -> torch.Tensor | None:
        t = self.items.get(key)
        if t is not None:
            self.items.move_to_end(key)
        else:
            self.misses += 1
        return t

    def put(self, key: int, t: torch.Tensor) -> None:
        n = t.element_size() * t.nelement()
        if n > self.max_bytes or key in self.items:
            return
        while self.items and self.nbytes + n > self.max_bytes:
            _, old = self.items.popitem(last=False)
            self.nbytes -= old.element_size() * old.nelement()
        self.items[key] = t
        self.nbytes += n


class FolderTextureBank:
    """Textures streamed from an image folder (jpg / png, recursive, hidden files and folders skipped): texture ``i``
    is the ``i``-th file in sorted order, decoded when first used, resampled to ``size`` x ``size`` and kept as uint8
    in a least-recently-used cache of at most ``cache_bytes`` (a ``size`` = 256 texture is 192 KiB; 64 MiB holds
    ~340). Only the file list is pickled: every DataLoader worker fills its own cache. Same interface as
    ``TextureBank`` for blending (``len``, ``take``, ``normalized``); a texture depends only on its file, never on
    the cache. A file that cannot be decoded is skipped with a warning (the next file is used in its place).

    Raises:
        FileNotFoundError: ``root`` is not a folder, or holds no jpg / png file.
    """

    def __init__(self, root: str | Path, size: int = 256, cache_bytes: int = 64 << 20) -> None:
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise FileNotFoundError(f"data.texture_dir: {self.root} is not a folder")
        files = []
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            rel = os.path.relpath(dirpath, self.root)
            files += [os.path.normpath(os.path.join(rel, f)) for f in filenames
                      if not f.startswith(".") and f.lower().endswith(TEXTURE_IMAGE_SUFFIXES)]
        if not files:
            raise FileNotFoundError(f"data.texture_dir: no {'/'.join(TEXTURE_IMAGE_SUFFIXES)} image under {self.root}")
        self.files = sorted(files)
        self.size = int(size)
        self.cache_bytes = int(cache_bytes)
        self._cache = _ByteLRU(self.cache_bytes)
        self._norm = False
        self._normalized: FolderTextureBank | None = None

    def __len__(self) -> int:
        return len(self.files)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cache": _ByteLRU(self.cache_bytes), "_normalized": None}

    @property
    def cache(self) -> _ByteLRU:
        """This process's cache (shared with the ``normalized()`` view)."""
        return self._cache

    @property
    def decoded(self) -> int:
        """Textures this process decoded (cache misses)."""
        return self._cache.misses

    def _decode(self, i: int) -> torch.Tensor:
        """(3, s, s) uint8 of file ``i`` (or of the next decodable one, with a warning)."""
        from PIL import Image

        bad = []
        for k in range(min(len(self.files), 16)):
            path = self.root / self.files[(i + k) % len(self.files)]
            try:
                with Image.open(path) as im:
                    im.draft("RGB", (self.size, self.size))  # JPEG: decode at a reduced scale when it is large
                    im = im.convert("RGB").resize((self.size, self.size), Image.Resampling.BILINEAR)
                    a = np.asarray(im, dtype=np.uint8)
            except (OSError, ValueError, Image.DecompressionBombError) as e:
                bad.append(f"{path}: {e}")
                continue
            if bad:
                warnings.warn(f"data.texture_dir: skipped unreadable image(s) {'; '.join(bad)}", stacklevel=3)
            return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))
        raise FileNotFoundError(f"data.texture_dir: no readable image at or after {self.root / self.files[i]}: "
                                + "; ".join(bad))

    def take(self, ids: torch.Tensor) -> torch.Tensor:
        """(n, 3, s, s) float32 textures ``ids`` ((n,) int64) in [0, 1], ImageNet-normalised for ``normalized()``."""
        out = []
        for i in ids.reshape(-1).tolist():
            if not 0 <= i < len(self.files):
                raise IndexError(f"texture {i} out of range ({len(self.files)} images in {self.root})")
            t = self._cache.get(i)
            if t is None:
                t = self._decode(i)
                self._cache.put(i, t)
            out.append(t)
        x = torch.stack(out).float() / 255.0
        return normalize_rgb(x) if self._norm else x

    def normalized(self) -> FolderTextureBank:
        """A view of the same files and cache whose ``take`` is ImageNet-normalised."""
        if self._normalized is None:
            nb = FolderTextureBank.__new__(FolderTextureBank)
            nb.__dict__.update(self.__dict__)  # (not copy.copy: that goes through __getstate__, a fresh cache)
            nb._norm, nb._normalized = True, None
            self._normalized = nb
        return self._normalized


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
        bank: the texture pool (``TextureBank`` or ``FolderTextureBank``). tex_ids: (E,) int64 indices into it.
            apply: (E,) bool.

    Returns:
        (E, V, 3, H, W); episodes with ``apply = False`` are returned unchanged.
    """
    E, V = rgb.shape[:2]
    if not bool(apply.any()):
        return rgb
    sel = apply.to(tex_ids.device)
    picked = bank.take(tex_ids[sel]).to(device=rgb.device, dtype=rgb.dtype)  # only the textures used
    tex = picked.new_zeros((E, *picked.shape[1:]))  # (E, 3, s, s); rows of unblended episodes are never read
    tex[sel.to(rgb.device)] = picked
    tex = tex[:, None].expand(E, V, *tex.shape[1:]).reshape(E * V, *tex.shape[1:])
    m = mask & apply.to(mask.device).view(E, 1, 1, 1)
    out = apply_uv_texture(rgb.reshape(E * V, *rgb.shape[2:]), uv.reshape(E * V, *uv.shape[2:]),
                           m.reshape(E * V, *mask.shape[2:]), tex)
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
