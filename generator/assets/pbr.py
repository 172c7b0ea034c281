"""PBR texture sets: base colour + roughness + normal (+ height, metalness) images of one material.

``pbr_pool(dir, cache)`` is the pool the box's walls and floor (and, with ``materials.p_object_pbr``, objects) draw
from. With a folder (``--pbr-textures DIR``, ``assets.pbr_textures``) it holds every set found under it
(``find_pbr_sets``), in either download layout:

- ambientCG: a folder per material, ``<Name>_Color.jpg``, ``<Name>_Roughness.jpg``, ``<Name>_NormalGL.jpg`` (or
  ``_NormalDX``: DirectX convention, green flipped), ``<Name>_Displacement.jpg``, ``<Name>_Metalness.jpg``
  (``Bricks076C_1K-JPG_Color.jpg`` and the like);
- Poly Haven: ``<name>_diff_<res>.jpg``, ``<name>_rough_<res>.jpg``, ``<name>_nor_gl_<res>.jpg`` (or ``_nor_dx_``),
  ``<name>_disp_<res>.jpg``, ``<name>_metal_<res>.jpg``.

A set is the files of one folder that share the name around their map token; it needs a base-colour map, every
other map is optional (``.jpg``/``.jpeg``/``.png``). Without a folder the pool is ``procedural_pbr_sets``: tiles,
planks, stone and plaster drawn from ``make_rng(seed, "pbr_texture", i)`` and written once into
``<cache_dir>/pbr/`` in the ambientCG layout (so the same discovery reads them).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from generator.assets.textures import TEXTURE_EXTENSIONS, _hsv_to_rgb, _value_noise
from generator.core.conventions import make_rng

__all__ = ["PBR_KINDS", "PBRSet", "find_pbr_sets", "pbr_pool", "procedural_pbr_set", "procedural_pbr_sets"]

PBR_KINDS = ("tiles", "planks", "stone", "plaster")
_PBR_VERSION = 1  # bump when procedural_pbr_set changes

#: Map tokens (lower case, as they appear between ``_`` / ``-`` / ``.`` in a file name) -> map slot. Poly Haven's
#: two-token normal names (``nor_gl``, ``nor_dx``) are joined before the lookup.
_TOKENS = {
    "color": "color", "basecolor": "color", "albedo": "color", "diff": "color", "diffuse": "color",
    "roughness": "roughness", "rough": "roughness",
    "normalgl": "normal_gl", "nor_gl": "normal_gl", "normal": "normal_gl",
    "normaldx": "normal_dx", "nor_dx": "normal_dx",
    "displacement": "height", "disp": "height", "height": "height",
    "metalness": "metallic", "metallic": "metallic", "metal": "metallic",
}


@dataclass(frozen=True)
class PBRSet:
    """One material's images (absolute paths; None: map absent). ``normal_convention``: ``gl`` (OpenGL, green =
    +v) or ``dx`` (DirectX, green = -v)."""

    name: str
    color: str
    roughness: str | None = None
    normal: str | None = None
    normal_convention: str = "gl"
    height: str | None = None
    metallic: str | None = None

    @property
    def files(self) -> list[str]:
        return [p for p in (self.color, self.roughness, self.normal, self.height, self.metallic) if p]


def _split_map(stem: str) -> tuple[str, str, str] | None:
    """(prefix, slot, suffix) of a file stem whose tokens name a map, else None. The last map token wins
    (``Wood_Color`` in ``Wood_Color_2K``: prefix ``Wood``, suffix ``2K``)."""
    parts = re.split(r"([_\-.])", stem)  # tokens at even indices, separators at odd ones
    toks = [t.lower() for t in parts[0::2]]
    for i in range(len(toks) - 1, -1, -1):
        for width in (2, 1):
            key = "_".join(toks[i : i + width])
            if i + width <= len(toks) and key in _TOKENS:
                prefix = "".join(parts[: 2 * i - 1]) if i > 0 else ""
                suffix = "".join(parts[2 * (i + width) :])
                return prefix, _TOKENS[key], suffix
    return None


def find_pbr_sets(root: str | os.PathLike) -> list[PBRSet]:
    """Every PBR set under ``root`` (recursive), sorted by folder and name. FileNotFoundError when ``root`` is not
    a folder or holds no set with a base-colour map (the message says what was expected)."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"PBR texture folder {root} does not exist")
    groups: dict[tuple[str, str, str], dict[str, str]] = {}
    n_images = 0
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.suffix.lower() not in TEXTURE_EXTENSIONS or p.name.startswith("."):
            continue
        n_images += 1
        hit = _split_map(p.stem)
        if hit is None:
            continue
        prefix, slot, suffix = hit
        groups.setdefault((str(p.parent), prefix, suffix), {}).setdefault(slot, str(p))
    sets = []
    for (folder, prefix, suffix), maps in sorted(groups.items()):
        if "color" not in maps:
            continue
        name = "_".join(x for x in (prefix, suffix) if x) or Path(folder).name
        normal, conv = (maps["normal_gl"], "gl") if "normal_gl" in maps else (maps.get("normal_dx"), "dx")
        sets.append(PBRSet(name=name, color=maps["color"], roughness=maps.get("roughness"), normal=normal,
                           normal_convention=conv if normal else "gl", height=maps.get("height"),
                           metallic=maps.get("metallic")))
    if not sets:
        raise FileNotFoundError(
            f"no PBR texture sets under {root} ({n_images} image(s), none a base-colour map of a set): expected a "
            "folder per material with ambientCG names (<Name>_Color.jpg, _Roughness, _NormalGL/_NormalDX, "
            "_Displacement, _Metalness) or Poly Haven names (<name>_diff_1k.jpg, _rough_, _nor_gl_/_nor_dx_, _disp_)"
        )
    return sets


# ------------------------------------------------------------------------------------------------- procedural
def _normal_from_height(h: np.ndarray, strength: float) -> np.ndarray:
    """Tangent-space normal map (OpenGL convention: red = +u, green = +v = up the image) of a periodic height
    field (rows top to bottom) -> (H, W, 3) uint8."""
    size = h.shape[0]
    dh_du = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) * size / 2  # per texture width
    dh_dv = -(np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)) * size / 2  # v grows up the image
    n = np.stack([-strength * dh_du, -strength * dh_dv, np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return np.clip(np.round((n * 0.5 + 0.5) * 255), 0, 255).astype(np.uint8)


def procedural_pbr_set(kind: str, rng: np.random.Generator, size: int = 256) -> dict[str, np.ndarray]:
    """One random PBR set of ``kind`` (``PBR_KINDS``): ``color`` (size, size, 3) uint8 sRGB, ``roughness`` and
    ``height`` (size, size) uint8, ``normal`` (size, size, 3) uint8 (OpenGL). Every map tiles without seams."""
    if kind not in PBR_KINDS:
        raise ValueError(f"unknown PBR set kind {kind!r} (choose from {PBR_KINDS})")
    c0 = _hsv_to_rgb(np.array([rng.random(), rng.uniform(0.05, 0.6), rng.uniform(0.3, 0.9)]))
    c1 = _hsv_to_rgb(np.array([rng.random(), rng.uniform(0.0, 0.4), rng.uniform(0.1, 0.8)]))
    grain = _value_noise(rng, size)
    v, u = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
    if kind == "tiles":
        n = int(rng.integers(2, 9))
        gap = rng.uniform(0.03, 0.1)
        fu, fv = (u * n / size) % 1.0, (v * n / size) % 1.0
        edge = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv))
        tile = np.clip((edge - gap / 2) / (gap / 2), 0, 1)  # 0 in the grout, 1 on a tile, a bevel between
        height = 0.8 * tile + 0.2 * grain
        t = 1 - tile
        rough = tile * rng.uniform(0.1, 0.5) + (1 - tile) * rng.uniform(0.7, 1.0)
    elif kind == "planks":
        n = int(rng.integers(3, 9))
        f = (v * n / size) % 1.0
        groove = np.clip(np.minimum(f, 1 - f) / 0.04, 0, 1)
        # Grain: wavy lines along the planks (an integer number of cycles across the tile, so it stays periodic).
        m = int(rng.integers(2, 5)) * n
        wood = 0.5 + 0.5 * np.sin(2 * np.pi * (m * v / size + 1.5 * _value_noise(rng, size, octaves=3)))
        shade = rng.random(n)[(v * n / size).astype(int) % n]  # every plank its own shade
        height = 0.8 * groove + 0.2 * wood
        t = np.clip(0.35 * wood + 0.35 * shade + 0.6 * (1 - groove), 0, 1)
        rough = rng.uniform(0.3, 0.7) + 0.25 * (grain - 0.5)
    elif kind == "stone":
        height = grain**1.5
        t = height
        rough = rng.uniform(0.5, 0.9) + 0.3 * (_value_noise(rng, size) - 0.5)
    else:  # plaster: a near-uniform colour with fine relief
        height = _value_noise(rng, size, octaves=6)
        t = 0.15 * height
        rough = rng.uniform(0.6, 1.0) + 0.1 * (height - 0.5)
    color = c0 * (1 - t[..., None]) + c1 * t[..., None]
    to8 = lambda a: np.clip(np.round(a * 255), 0, 255).astype(np.uint8)  # noqa: E731
    return {"color": to8(color), "roughness": to8(np.clip(rough, 0, 1)), "height": to8(height),
            "normal": _normal_from_height(height, strength=rng.uniform(0.02, 0.06))}


def procedural_pbr_sets(cache_dir: str | os.PathLike, n: int = 8, *, seed: int = 0, size: int = 256) -> list[PBRSet]:
    """``n`` procedural sets (kinds cycling), set i from ``make_rng(seed, "pbr_texture", i)``, written once as PNG
    into ``<cache_dir>/pbr/<kind>_v<version>_s<seed>_<i>_<size>/`` with ambientCG names."""
    from PIL import Image

    sets = []
    for i in range(int(n)):
        kind = PBR_KINDS[i % len(PBR_KINDS)]
        name = f"{kind}_v{_PBR_VERSION}_s{int(seed)}_{i:03d}_{size}"
        folder = Path(cache_dir) / "pbr" / name
        files = {slot: folder / f"{name}_{tok}.png" for slot, tok in
                 (("color", "Color"), ("roughness", "Roughness"), ("normal", "NormalGL"), ("height", "Displacement"))}
        if not all(p.is_file() for p in files.values()):
            folder.mkdir(parents=True, exist_ok=True)
            maps = procedural_pbr_set(kind, make_rng(seed, "pbr_texture", i), size)
            for slot, p in files.items():
                tmp = p.with_name(f".{p.stem}.tmp{os.getpid()}.png")
                Image.fromarray(maps[slot]).save(tmp)
                os.replace(tmp, p)
        sets.append(PBRSet(name=name, color=str(files["color"]), roughness=str(files["roughness"]),
                           normal=str(files["normal"]), height=str(files["height"])))
    return sets


def pbr_pool(pbr_dir: str | os.PathLike | None, cache_dir: str | os.PathLike = "data/cache", *, n_procedural: int = 8,
             seed: int = 0) -> list[PBRSet]:
    """The sets of ``pbr_dir`` (``find_pbr_sets``) or, when None, ``n_procedural`` procedural ones."""
    if pbr_dir is not None:
        return find_pbr_sets(pbr_dir)
    return procedural_pbr_sets(cache_dir, n_procedural, seed=seed)
