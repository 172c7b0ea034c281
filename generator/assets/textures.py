"""Texture pools: images for object materials, box walls/floor and the trainer's online texture blending.

A pool is a sorted list of image paths (``texture_pool``). With no folder given it is the embedded default:

- photographs shipped inside scikit-image's package data (``skimage/data``: astronaut, chelsea, coffee, rocket,
  brick, grass, gravel, ...) and scikit-learn's (``sklearn/datasets/images``: china, flower), found on disk
  through the packages' locations (no import of their data modules, no network); missing packages are skipped;
- procedural textures (checkers, stripes, smooth value noise) drawn from ``make_rng(seed, "texture", i)`` and
  written once as PNG into ``<cache_dir>/textures/``.

``load_texture`` reads any of them as (H, W, 3) uint8 sRGB.
"""

from __future__ import annotations

import colorsys
import importlib.util
import os
from pathlib import Path

import numpy as np

from generator.core.conventions import make_rng

__all__ = [
    "PROCEDURAL_TEXTURE_KINDS",
    "SKIMAGE_TEXTURES",
    "SKLEARN_TEXTURES",
    "TEXTURE_EXTENSIONS",
    "builtin_photo_paths",
    "load_texture",
    "procedural_texture",
    "procedural_texture_paths",
    "texture_pool",
]

TEXTURE_EXTENSIONS = (".jpg", ".jpeg", ".png")
#: Photographs and natural textures in skimage/data (greyscale ones are expanded to RGB by load_texture).
SKIMAGE_TEXTURES = (
    "astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png", "color.png",
    "grass.png", "gravel.png", "hubble_deep_field.jpg", "ihc.png", "moon.png", "motorcycle_left.png",
    "motorcycle_right.png", "retina.jpg", "rocket.jpg",
)
SKLEARN_TEXTURES = ("china.jpg", "flower.jpg")
PROCEDURAL_TEXTURE_KINDS = ("checkers", "stripes", "noise")
_TEXTURE_VERSION = 1  # bump when procedural_texture changes


def _package_dir(name: str) -> Path | None:
    """Folder of an installed package without importing it (None when absent)."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def builtin_photo_paths() -> list[str]:
    """Existing files among ``SKIMAGE_TEXTURES`` (skimage/data) and ``SKLEARN_TEXTURES``
    (sklearn/datasets/images), skimage first, in table order."""
    out = []
    sk = _package_dir("skimage")
    if sk is not None:
        out += [str(sk / "data" / n) for n in SKIMAGE_TEXTURES if (sk / "data" / n).is_file()]
    sl = _package_dir("sklearn")
    if sl is not None:
        img_dir = sl / "datasets" / "images"
        out += [str(img_dir / n) for n in SKLEARN_TEXTURES if (img_dir / n).is_file()]
    return out


def _hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(*np.clip(hsv, 0, 1).tolist()), dtype=np.float64)


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 5) -> np.ndarray:
    """Smooth fractal value noise (size, size) in [0, 1]: bilinearly upsampled random grids, halving amplitude
    per octave. Periodic, so the texture tiles without seams."""
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        g = 2 ** (o + 2)
        grid = rng.random((g, g))
        x = np.arange(size) * g / size
        i0 = np.floor(x).astype(int)
        f = x - i0
        f = f * f * (3 - 2 * f)  # smoothstep interpolation: no grid-aligned creases
        i1 = (i0 + 1) % g
        rows = grid[i0][:, i0] * (1 - f)[None, :] + grid[i0][:, i1] * f[None, :]
        rows1 = grid[i1][:, i0] * (1 - f)[None, :] + grid[i1][:, i1] * f[None, :]
        out += amp * (rows * (1 - f)[:, None] + rows1 * f[:, None])
        total += amp
        amp *= 0.5
    return out / total


def procedural_texture(kind: str, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """One random texture of ``kind`` (``PROCEDURAL_TEXTURE_KINDS``) -> (size, size, 3) uint8."""
    c0 = _hsv_to_rgb(np.array([rng.random(), rng.uniform(0.2, 0.9), rng.uniform(0.2, 1.0)]))
    c1 = _hsv_to_rgb(np.array([rng.random(), rng.uniform(0.0, 0.9), rng.uniform(0.2, 1.0)]))
    v, u = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
    if kind == "checkers":
        n = int(rng.integers(2, 17))
        t = ((np.floor(u * n / size) + np.floor(v * n / size)) % 2)[..., None]
    elif kind == "stripes":
        n = int(rng.integers(2, 25))
        ang = rng.uniform(0, np.pi)
        # integer cycles along x and y so the pattern stays periodic over the tile
        kx, ky = np.round(n * np.cos(ang)), np.round(n * np.sin(ang))
        phase = 2 * np.pi * (kx * u + ky * v) / size
        duty = rng.uniform(0.2, 0.8)
        t = ((np.sin(phase) * 0.5 + 0.5) < duty).astype(np.float64)[..., None]
    elif kind == "noise":
        t = _value_noise(rng, size)[..., None]
    else:
        raise ValueError(f"unknown texture kind {kind!r} (choose from {PROCEDURAL_TEXTURE_KINDS})")
    img = c0 * (1 - t) + c1 * t
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def procedural_texture_paths(cache_dir: str | os.PathLike, n: int = 12, *, seed: int = 0, size: int = 256) -> list[str]:
    """``n`` procedural textures (kinds cycling), texture i from ``make_rng(seed, "texture", i)``, cached as PNG."""
    from PIL import Image

    out_dir = Path(cache_dir) / "textures"
    paths = []
    for i in range(int(n)):
        kind = PROCEDURAL_TEXTURE_KINDS[i % len(PROCEDURAL_TEXTURE_KINDS)]
        p = out_dir / f"{kind}_v{_TEXTURE_VERSION}_s{int(seed)}_{i:03d}_{size}.png"
        if not p.is_file():
            out_dir.mkdir(parents=True, exist_ok=True)
            img = procedural_texture(kind, make_rng(seed, "texture", i), size)
            tmp = p.with_name(f".{p.stem}.tmp{os.getpid()}.png")
            Image.fromarray(img).save(tmp)
            os.replace(tmp, p)
        paths.append(str(p))
    return paths


def texture_pool(
    textures_dir: str | os.PathLike | None,
    cache_dir: str | os.PathLike = "data/cache",
    *,
    n_procedural: int = 12,
    seed: int = 0,
) -> list[str]:
    """Image paths for materials and texture blending.

    ``textures_dir`` given: every .jpg/.jpeg/.png under it (recursive, sorted; FileNotFoundError when none).
    Otherwise the embedded default: ``builtin_photo_paths()`` + ``n_procedural`` procedural textures.
    """
    if textures_dir is not None:
        root = Path(textures_dir).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"texture folder {root} does not exist")
        files = sorted(
            str(p) for p in root.rglob("*")
            if p.is_file() and p.suffix.lower() in TEXTURE_EXTENSIONS and not p.name.startswith(".")
        )
        if not files:
            raise FileNotFoundError(f"no .jpg/.png files under {root}")
        return files
    return builtin_photo_paths() + procedural_texture_paths(cache_dir, n_procedural, seed=seed)


def load_texture(path: str | os.PathLike) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 RGB: greyscale expanded, alpha dropped, 16-bit scaled to 8-bit."""
    from PIL import Image

    with Image.open(path) as im:
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):
            a = np.asarray(im, dtype=np.float64)
            hi = 65535.0 if a.max() > 255 else 255.0
            g = np.clip(np.round(a / hi * 255), 0, 255).astype(np.uint8)
            return np.repeat(g[..., None], 3, axis=2)
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
