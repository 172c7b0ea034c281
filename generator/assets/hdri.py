"""Environment maps: procedural equirectangular HDRIs (the embedded default), EXR/HDR I/O, and HDRI pools.

Equirectangular convention (the same as Blender's Environment Texture node with no rotation, so a world
rotation of 0 means the same thing in the fake renderer and in Cycles):

- an image is (H, W = 2H, 3) float32, linear RGB radiance, row 0 at the top;
- the centre of pixel (row v, column u) looks along elevation ``el = pi/2 - pi (v + 0.5) / H`` (row 0 near the
  zenith, world +z) and azimuth ``phi = atan2(y, x) = 2 pi (0.5 - (u + 0.5) / W)``: the image centre faces +x,
  azimuth decreases to the right, the left/right edges face -x.

``equirect_directions`` / ``direction_to_pixel`` implement it and are tested as a round trip.

A procedural HDRI (``procedural_hdri``) is drawn from ``make_rng(seed, "hdri")``: a sky gradient from a zenith
colour to a horizon colour, a ground colour below the horizon, a sun disc of high radiance (its irradiance a
random 1-8x the sky's, so values far above 1), a soft glow around it, and 2-5 soft Gaussian "area light" blobs.
Files are cached by (seed, resolution, generator version) under ``<cache_dir>/hdri/`` with a JSON sidecar of the
sampled parameters (sun direction etc.).
"""

from __future__ import annotations

import colorsys
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from generator.core.conventions import derive_seed, make_rng

__all__ = [
    "HDRI_EXTENSIONS",
    "direction_to_pixel",
    "equirect_directions",
    "hdri_pool",
    "load_hdri",
    "procedural_hdri",
    "procedural_hdri_path",
    "write_exr_rgb",
    "write_hdr_rgbe",
]

HDRI_EXTENSIONS = (".exr", ".hdr")
_HDRI_VERSION = 1  # bump when procedural_hdri changes: new file names, old cache entries are never reused


# ------------------------------------------------------------------------------------------------------ geometry
def equirect_directions(height: int) -> np.ndarray:
    """Unit world directions (H, 2H, 3) float64 of the pixel centres of an equirectangular image (module
    docstring convention)."""
    H, W = int(height), 2 * int(height)
    el = np.pi / 2 - np.pi * (np.arange(H) + 0.5) / H  # (H,)
    phi = 2 * np.pi * (0.5 - (np.arange(W) + 0.5) / W)  # (W,)
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    return np.stack(
        [ce * np.cos(phi)[None, :], ce * np.sin(phi)[None, :], np.broadcast_to(se, (H, W))], axis=-1
    )


def direction_to_pixel(d: np.ndarray, height: int) -> np.ndarray:
    """World directions (N, 3) (any length > 0) -> continuous pixel coordinates (N, 2) as (u, v) = (column, row),
    pixel centres at integers, in an equirectangular image of the given height (width 2H)."""
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"direction_to_pixel: need (N,3), got {d.shape}")
    H, W = int(height), 2 * int(height)
    n = np.linalg.norm(d, axis=1)
    el = np.arcsin(np.clip(d[:, 2] / n, -1.0, 1.0))
    phi = np.arctan2(d[:, 1], d[:, 0])
    u = (0.5 - phi / (2 * np.pi)) * W - 0.5
    v = (np.pi / 2 - el) / np.pi * H - 0.5
    return np.stack([u, v], axis=1)


# ----------------------------------------------------------------------------------------------------- procedural
def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v), dtype=np.float64)


def _unit(el: float, az: float) -> np.ndarray:
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def procedural_hdri(seed: int, height: int = 256) -> tuple[np.ndarray, dict[str, Any]]:
    """A random outdoor-ish environment map, deterministic in ``seed``.

    Returns:
        image (H, 2H, 3) float32 linear radiance (>= 0; the sun is far above 1), and the sampled parameters
        (``sun_direction`` unit (3,) world vector, colours, blob list) as JSON-ready values.
    """
    if height < 8:
        raise ValueError(f"height must be >= 8, got {height}")
    rng = make_rng(seed, "hdri")
    D = equirect_directions(height)  # (H, W, 3)
    z = D[..., 2]

    sky_v = rng.uniform(0.25, 1.2)
    zenith = _hsv(rng.uniform(0.53, 0.66), rng.uniform(0.3, 0.8), sky_v)
    horizon = _hsv(rng.uniform(0.0, 0.15) if rng.random() < 0.3 else rng.uniform(0.5, 0.6), rng.uniform(0.05, 0.4),
                   sky_v * rng.uniform(1.0, 1.6))
    ground = _hsv(rng.uniform(0.05, 0.15), rng.uniform(0.1, 0.5), rng.uniform(0.04, 0.3))

    t = np.sqrt(np.clip(z, 0.0, 1.0))[..., None]  # sqrt: the gradient changes fastest near the horizon, as in skies
    sky = horizon * (1 - t) + zenith * t
    gnd = ground * (0.7 + 0.3 * np.clip(-z, 0.0, 1.0))[..., None]
    w = np.clip(z / 0.02 + 0.5, 0.0, 1.0)[..., None]  # ~1 degree soft horizon line, no aliasing
    img = gnd * (1 - w) + sky * w

    # Area-light blobs: soft Gaussian lobes in angle, mostly above the horizon.
    blobs = []
    for _ in range(int(rng.integers(2, 6))):
        el, az = rng.uniform(np.radians(-5), np.radians(80)), rng.uniform(0, 2 * np.pi)
        sigma = rng.uniform(np.radians(5), np.radians(25))
        col = _hsv(rng.uniform(0.05, 0.15) if rng.random() < 0.6 else rng.uniform(0.5, 0.65), rng.uniform(0, 0.3), 1)
        strength = rng.uniform(0.5, 6.0)
        ang = np.arccos(np.clip(D @ _unit(el, az), -1.0, 1.0))
        img = img + strength * col * np.exp(-0.5 * (ang / sigma) ** 2)[..., None]
        blobs.append({"direction": _unit(el, az).tolist(), "sigma_rad": sigma, "color": col.tolist(),
                      "strength": strength})

    # Sun: a disc whose irradiance is `ratio` times the sky's (pi * mean sky radiance over the upper hemisphere).
    sun_el, sun_az = rng.uniform(np.radians(10), np.radians(70)), rng.uniform(0, 2 * np.pi)
    sun_dir = _unit(sun_el, sun_az)
    pixel = np.pi / height
    radius = max(rng.uniform(np.radians(1.0), np.radians(2.5)), 1.5 * pixel)  # >= 1.5 px so it is never missed
    sun_col = _hsv(rng.uniform(0.07, 0.14), rng.uniform(0.0, 0.35), 1.0)
    ratio = rng.uniform(1.0, 8.0)
    solid_angle = 2 * np.pi * (1 - np.cos(radius))
    sky_mean = float(img[z > 0].mean())
    sun_L = ratio * np.pi * sky_mean / solid_angle
    ang = np.arccos(np.clip(D @ sun_dir, -1.0, 1.0))
    disc = np.clip((radius - ang) / pixel + 0.5, 0.0, 1.0)  # one-pixel anti-aliased edge
    glow = rng.uniform(1.0, 4.0) * np.exp(-((ang / np.radians(8)) ** 2))
    img = img + sun_col * (sun_L * disc + glow)[..., None]

    params = {
        "seed": int(seed), "height": int(height), "version": _HDRI_VERSION,
        "sun_direction": sun_dir.tolist(), "sun_radius_rad": radius, "sun_radiance": sun_L,
        "sun_color": sun_col.tolist(),
        "sun_to_sky_irradiance": ratio, "zenith": zenith.tolist(), "horizon": horizon.tolist(),
        "ground": ground.tolist(), "blobs": blobs,
    }
    return np.ascontiguousarray(img, dtype=np.float32), params


# ---------------------------------------------------------------------------------------------------------- I/O
def write_exr_rgb(path: str | os.PathLike, image: np.ndarray, *, comments: str | None = None) -> None:
    """Write (H, W, 3) float32 linear RGB as a ZIP-compressed scanline EXR (full float), atomically."""
    import OpenEXR

    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"write_exr_rgb: need (H,W,3), got {img.shape}")
    header: dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if comments:
        header["comments"] = comments
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.exr")
    with OpenEXR.File(header, {"RGB": img}) as f:
        f.write(str(tmp))
    os.replace(tmp, path)


def write_hdr_rgbe(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write (H, W, 3) linear RGB as an uncompressed Radiance RGBE ``.hdr`` (flat scanlines)."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"write_hdr_rgbe: need (H,W,3), got {img.shape}")
    H, W, _ = img.shape
    m = img.max(axis=2)
    mant, exp = np.frexp(m)  # m = mant * 2**exp, mant in [0.5, 1)
    rgbe = np.zeros((H, W, 4), dtype=np.uint8)
    ok = m > 1e-32
    scale = np.where(ok, mant * 256.0 / np.where(ok, m, 1.0), 0.0)
    rgbe[..., :3] = np.clip(img * scale[..., None], 0, 255).astype(np.uint8)
    rgbe[..., 3] = np.where(ok, exp + 128, 0).astype(np.uint8)
    head = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {H} +X {W}\n".encode()
    Path(path).write_bytes(head + rgbe.tobytes())


def _read_rgbe(path: Path) -> np.ndarray:
    """Radiance RGBE reader (flat and new-style run-length-encoded scanlines, ``-Y H +X W`` orientation)."""
    data = path.read_bytes()
    pos = 0
    header = []
    while True:  # header lines until a blank line
        end = data.index(b"\n", pos)
        line = data[pos:end]
        pos = end + 1
        if not line:
            break
        header.append(line)
    if not header or not header[0].startswith(b"#?"):
        raise ValueError(f"{path}: not a Radiance HDR file")
    end = data.index(b"\n", pos)
    m = re.match(rb"-Y (\d+) \+X (\d+)", data[pos:end])
    if not m:
        raise ValueError(f"{path}: unsupported orientation {data[pos:end]!r} (only '-Y H +X W')")
    H, W = int(m.group(1)), int(m.group(2))
    pos = end + 1
    buf = np.frombuffer(data, dtype=np.uint8, offset=pos)
    out = np.empty((H, W, 4), dtype=np.uint8)
    i = 0
    for y in range(H):
        if 8 <= W < 32768 and buf[i] == 2 and buf[i + 1] == 2 and (int(buf[i + 2]) << 8 | int(buf[i + 3])) == W:
            i += 4
            for c in range(4):  # each component stored separately as runs / literals
                x = 0
                while x < W:
                    n = int(buf[i])
                    i += 1
                    if n > 128:
                        out[y, x : x + n - 128, c] = buf[i]
                        x += n - 128
                        i += 1
                    else:
                        out[y, x : x + n, c] = buf[i : i + n]
                        x += n
                        i += n
        else:
            out[y] = buf[i : i + 4 * W].reshape(W, 4)
            i += 4 * W
    e = out[..., 3].astype(np.int32)
    f = np.where(e > 0, np.ldexp(1.0, e - 136), 0.0)  # 2**(e - 128) / 256
    return (out[..., :3] * f[..., None]).astype(np.float32)


def load_hdri(path: str | os.PathLike) -> np.ndarray:
    """Read an environment map (.exr any float/half RGB(A) layout, or Radiance .hdr) -> (H, W, 3) float32."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".hdr":
        return _read_rgbe(path)
    if suffix != ".exr":
        raise ValueError(f"load_hdri: unsupported file type {suffix!r} (need .exr or .hdr)")
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = {k: v.pixels for k, v in f.channels().items()}
    for key in ("RGB", "RGBA"):
        if key in ch:
            return np.ascontiguousarray(ch[key][..., :3], dtype=np.float32)
    for v in ch.values():  # layered files group "Layer.R/G/B" under "Layer"
        if v.ndim == 3 and v.shape[2] in (3, 4):
            return np.ascontiguousarray(v[..., :3], dtype=np.float32)
    if all(k in ch for k in "RGB"):
        return np.stack([ch["R"], ch["G"], ch["B"]], axis=-1).astype(np.float32)
    if len(ch) == 1:
        (v,) = ch.values()
        return np.repeat(np.asarray(v, dtype=np.float32)[..., None], 3, axis=2)
    raise ValueError(f"{path}: no RGB channels (found {sorted(ch)})")


# ---------------------------------------------------------------------------------------------------------- pools
def procedural_hdri_path(seed: int, height: int, cache_dir: str | os.PathLike) -> str:
    """Path of the cached procedural HDRI for (seed, height), generated on first use (+ ``.json`` parameters)."""
    out_dir = Path(cache_dir) / "hdri"
    path = out_dir / f"procedural_v{_HDRI_VERSION}_s{int(seed)}_h{int(height)}.exr"
    if not path.is_file():
        out_dir.mkdir(parents=True, exist_ok=True)
        img, params = procedural_hdri(seed, height)
        meta = path.with_suffix(".json")
        tmp = meta.with_name(f".{meta.name}.tmp{os.getpid()}")
        tmp.write_text(json.dumps(params, indent=1))
        os.replace(tmp, meta)
        write_exr_rgb(path, img, comments=f"shapenet6d procedural HDRI seed={seed} v{_HDRI_VERSION}")
    return str(path)


def hdri_pool(
    hdris_dir: str | os.PathLike | None,
    cache_dir: str | os.PathLike = "data/cache",
    n: int = 8,
    *,
    seed: int = 0,
    height: int = 256,
) -> list[str]:
    """Environment maps to sample scenes from.

    ``hdris_dir`` given: every .exr/.hdr file under it (recursive, sorted; raises FileNotFoundError when there is
    none). Otherwise ``n`` procedural HDRIs with seeds ``derive_seed(seed, "hdri", i)`` at ``height`` (width 2H),
    generated once into ``<cache_dir>/hdri/``.
    """
    if hdris_dir is not None:
        root = Path(hdris_dir).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"HDRI folder {root} does not exist")
        files = sorted(str(p) for p in root.rglob("*") if p.is_file() and p.suffix.lower() in HDRI_EXTENSIONS)
        if not files:
            raise FileNotFoundError(f"no .exr/.hdr files under {root}")
        return files
    return [procedural_hdri_path(derive_seed(seed, "hdri", i), height, cache_dir) for i in range(int(n))]
