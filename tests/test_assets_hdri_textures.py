"""Procedural HDRIs, EXR/HDR I/O and HDRI pools (generator.assets.hdri); texture pools (generator.assets.textures).

Order: equirectangular geometry (hand values, round trip), procedural HDRI smoke/shape/determinism/values,
EXR and RGBE round trips, caching and pools; then textures: embedded photos, procedural patterns, folder pools,
``load_texture`` conversions.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from generator.assets.hdri import (
    direction_to_pixel,
    equirect_directions,
    hdri_pool,
    load_hdri,
    procedural_hdri,
    procedural_hdri_path,
    write_exr_rgb,
    write_hdr_rgbe,
)
from generator.assets.textures import (
    PROCEDURAL_TEXTURE_KINDS,
    builtin_photo_paths,
    load_texture,
    procedural_texture,
    procedural_texture_paths,
    texture_pool,
)
from generator.core.conventions import make_rng


# ------------------------------------------------------------------------------------------ equirect geometry
def test_equirect_directions_hand_values():
    H = 8
    D = equirect_directions(H)
    assert D.shape == (H, 2 * H, 3)
    np.testing.assert_allclose(np.linalg.norm(D, axis=-1), 1.0)
    assert D[0, :, 2].min() > 0.9 and D[-1, :, 2].max() < -0.9  # row 0 near the zenith, last row near the nadir
    # the image centre (between columns W/2-1 and W/2, on the horizon) faces +x; the edges face -x
    centre = (D[H // 2 - 1, H - 1] + D[H // 2, H] + D[H // 2 - 1, H] + D[H // 2, H - 1]) / 4
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [1, 0, 0], atol=1e-12)
    assert D[H // 2, 0, 0] < -0.9 and D[H // 2, -1, 0] < -0.9
    # azimuth decreases to the right: a quarter of the width right of centre faces -y
    np.testing.assert_allclose(direction_to_pixel(np.array([[0.0, -1.0, 0.0]]), H), [[1.5 * H - 0.5, H / 2 - 0.5]])


def test_equirect_round_trip():
    H = 16
    D = equirect_directions(H).reshape(-1, 3)
    uv = direction_to_pixel(D * 3.0, H)  # any length
    v, u = np.meshgrid(np.arange(H), np.arange(2 * H), indexing="ij")
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-9)
    with pytest.raises(ValueError):
        direction_to_pixel(np.zeros(3), H)


# --------------------------------------------------------------------------------------------- procedural HDRI
def test_procedural_hdri_smoke_shape_dtype():
    img, params = procedural_hdri(0, height=32)
    assert img.shape == (32, 64, 3) and img.dtype == np.float32
    assert np.all(np.isfinite(img)) and img.min() >= 0
    assert json.loads(json.dumps(params))["seed"] == 0


@pytest.mark.parametrize("height", [16, 64])
def test_procedural_hdri_deterministic_and_seed_dependent(height: int):
    a, pa = procedural_hdri(5, height)
    b, pb = procedural_hdri(5, height)
    c, _ = procedural_hdri(6, height)
    np.testing.assert_array_equal(a, b)
    assert pa == pb
    assert np.abs(a - c).mean() > 0.01


def test_procedural_hdri_sun_is_bright_and_where_recorded():
    img, p = procedural_hdri(11, height=64)
    assert img.max() > 1.0  # an HDR: the sun is far above display white
    u, v = direction_to_pixel(np.array([p["sun_direction"]]), 64)[0]
    sun_px = img[int(round(v)), int(round(u)) % 128].max()
    assert sun_px > 100 * np.median(img)
    assert sun_px == pytest.approx(img.max(), rel=0.5)
    assert p["sun_direction"][2] > np.sin(np.radians(9))  # above the horizon
    # the sky above is brighter than the ground below on average (away from blobs the ground is dark)
    assert np.median(img[:16]) > np.median(img[-16:]) or np.median(img[-16:]) < 0.3


def test_procedural_hdri_sun_irradiance_ratio():
    """Sun disc irradiance / sky irradiance equals the recorded ratio (within discretisation error)."""
    H = 256
    img, p = procedural_hdri(2, height=H)
    D = equirect_directions(H)
    d_omega = (np.pi / H) * (2 * np.pi / (2 * H)) * np.cos(np.arcsin(D[..., 2]))  # solid angle per pixel
    ang = np.arccos(np.clip(D @ np.array(p["sun_direction"]), -1, 1))
    disc = ang < p["sun_radius_rad"] + np.pi / H
    sun_E = (img[disc].max(axis=1) * d_omega[disc]).sum()
    expected = p["sun_radiance"] * 2 * np.pi * (1 - np.cos(p["sun_radius_rad"]))
    assert sun_E == pytest.approx(expected, rel=0.25)


def test_procedural_hdri_rejects_tiny_height():
    with pytest.raises(ValueError):
        procedural_hdri(0, height=4)


# ----------------------------------------------------------------------------------------------------- EXR I/O
def test_procedural_hdri_file_is_float_exr_and_cached(tmp_path: Path):
    p = procedural_hdri_path(3, 32, tmp_path)
    assert p.endswith(".exr") and Path(p).with_suffix(".json").is_file()
    with OpenEXR.File(p) as f:
        ch = f.channels()
        assert list(ch) == ["RGB"] and ch["RGB"].pixels.dtype == np.float32 and ch["RGB"].pixels.shape == (32, 64, 3)
    img = load_hdri(p)
    np.testing.assert_array_equal(img, procedural_hdri(3, 32)[0])  # lossless float round trip
    assert img.max() > 1.0
    mtime = os.stat(p).st_mtime_ns
    assert procedural_hdri_path(3, 32, tmp_path) == p and os.stat(p).st_mtime_ns == mtime  # served from cache
    assert procedural_hdri_path(3, 16, tmp_path) != p  # cached per (seed, resolution)


def test_load_hdri_exr_layouts(tmp_path: Path):
    a = np.random.default_rng(0).random((4, 8, 3)).astype(np.float32) * 10
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    # OpenEXR's Python binding ignores numpy strides: channel planes must be C-contiguous copies
    R, G, B = (np.ascontiguousarray(a[..., k]) for k in range(3))
    layouts = {
        "half": {"R": R.astype(np.float16), "G": G.astype(np.float16), "B": B.astype(np.float16)},
        "rgba": {"RGBA": np.concatenate([a, np.ones_like(a[..., :1])], axis=-1)},
        "layer": {"Image.R": R, "Image.G": G, "Image.B": B},
        "grey": {"Y": R},
    }
    for name, ch in layouts.items():
        with OpenEXR.File(hdr, ch) as f:
            f.write(str(tmp_path / f"{name}.exr"))
        img = load_hdri(tmp_path / f"{name}.exr")
        assert img.shape == (4, 8, 3) and img.dtype == np.float32, name
        ref = np.repeat(a[..., :1], 3, axis=2) if name == "grey" else a
        np.testing.assert_allclose(img, ref, rtol=1e-3 if name == "half" else 0, err_msg=name)
    write_exr_rgb(tmp_path / "w.exr", a)
    np.testing.assert_array_equal(load_hdri(tmp_path / "w.exr"), a)
    with pytest.raises(ValueError):
        write_exr_rgb(tmp_path / "bad.exr", a[..., :2])
    with pytest.raises(ValueError, match="unsupported"):
        load_hdri(tmp_path / "x.png")


def test_rgbe_flat_round_trip(tmp_path: Path):
    a = (np.random.default_rng(1).random((5, 9, 3)) * np.array([1, 10, 1000])).astype(np.float32)
    write_hdr_rgbe(tmp_path / "a.hdr", a)
    b = load_hdri(tmp_path / "a.hdr")
    assert b.shape == a.shape and b.dtype == np.float32
    # RGBE stores an 8-bit mantissa per channel with a shared exponent: the error is up to one step of the
    # pixel's largest channel, max/128 (truncation), whatever the channel's own size
    step = a.max(axis=2, keepdims=True) / 128
    assert np.all(np.abs(b - a) <= step) and np.all(b <= a + 1e-6)


def _rle_scanline(rgbe_row: np.ndarray) -> bytes:
    """New-style RLE of one (W, 4) uint8 scanline: each component as a run for repeated bytes, literals else."""
    W = len(rgbe_row)
    out = bytearray([2, 2, W >> 8, W & 255])
    for c in range(4):
        comp = rgbe_row[:, c]
        x = 0
        while x < W:
            run = 1
            while x + run < W and run < 127 and comp[x + run] == comp[x]:
                run += 1
            if run >= 3:
                out += bytes([128 + run, comp[x]])
                x += run
            else:
                n = min(128, W - x)
                out += bytes([n]) + comp[x : x + n].tobytes()
                x += n
    return bytes(out)


def test_rgbe_rle_decoding(tmp_path: Path):
    H, W = 3, 20
    rgbe = np.zeros((H, W, 4), dtype=np.uint8)
    rgbe[..., 0] = 128  # mantissa 0.5 ...
    rgbe[..., 3] = 129  # ... times 2^(129-128) = 1.0 for red
    rgbe[1, 5:, 1] = 64  # green 0.5 on part of row 1: a run plus literals
    rgbe[2, :, 2] = np.arange(W, dtype=np.uint8)  # literals only
    body = b"".join(_rle_scanline(rgbe[y]) for y in range(H))
    (tmp_path / "r.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 3 +X 20\n" + body)
    img = load_hdri(tmp_path / "r.hdr")
    assert img.shape == (H, W, 3)
    np.testing.assert_allclose(img[..., 0], 1.0)
    np.testing.assert_allclose(img[1, 5:, 1], 0.5)
    np.testing.assert_allclose(img[2, :, 2], np.arange(W) / 128.0)


# ---------------------------------------------------------------------------------------------------- pools
def test_hdri_pool_procedural(tmp_path: Path):
    pool = hdri_pool(None, tmp_path, n=3, seed=1, height=16)
    assert len(pool) == len(set(pool)) == 3 and all(Path(p).is_file() for p in pool)
    imgs = [load_hdri(p) for p in pool]
    assert all(i.shape == (16, 32, 3) for i in imgs) and not np.array_equal(imgs[0], imgs[1])
    assert hdri_pool(None, tmp_path, n=3, seed=1, height=16) == pool
    assert hdri_pool(None, tmp_path, n=3, seed=2, height=16) != pool


def test_hdri_pool_folder(tmp_path: Path):
    d = tmp_path / "hdris"
    (d / "sub").mkdir(parents=True)
    a = np.ones((4, 8, 3), np.float32)
    write_exr_rgb(d / "b.exr", a)
    write_hdr_rgbe(d / "sub" / "a.HDR", a)
    (d / "readme.txt").write_text("x")
    assert hdri_pool(d, tmp_path) == sorted([str(d / "b.exr"), str(d / "sub" / "a.HDR")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no .exr"):
        hdri_pool(tmp_path / "empty", tmp_path)
    with pytest.raises(FileNotFoundError):
        hdri_pool(tmp_path / "nope", tmp_path)


# ------------------------------------------------------------------------------------------------- textures
def test_builtin_photos_found_on_disk():
    paths = builtin_photo_paths()
    names = {Path(p).name for p in paths}
    # scikit-image and scikit-learn are part of the render extra that `make test` installs: no photos is a failure.
    assert paths, "no embedded photographs found (scikit-image / scikit-learn data folders)"
    assert {"astronaut.png", "chelsea.png", "coffee.png", "rocket.jpg", "brick.png", "grass.png"} <= names or {
        "china.jpg", "flower.jpg"} <= names
    for p in paths:
        img = load_texture(p)
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and min(img.shape[:2]) >= 64


@pytest.mark.parametrize("kind", PROCEDURAL_TEXTURE_KINDS)
def test_procedural_texture_shape_determinism(kind: str):
    a = procedural_texture(kind, make_rng(0, kind), 64)
    b = procedural_texture(kind, make_rng(0, kind), 64)
    c = procedural_texture(kind, make_rng(1, kind), 64)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.std() > 0  # not a flat colour


def test_checkers_alternate_two_colours():
    img = procedural_texture("checkers", make_rng(4, "c"), 64)
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) == 2
    # adjacent cells differ: the pixel one cell to the right has the other colour
    row = img[0, :, :]
    changes = np.flatnonzero(np.any(row[1:] != row[:-1], axis=1))
    cell = changes[0] + 1
    assert np.array_equal(img[0, 0], img[cell, cell]) and not np.array_equal(img[0, 0], img[0, cell])


def test_procedural_texture_unknown_kind():
    with pytest.raises(ValueError, match="unknown texture kind"):
        procedural_texture("plaid", make_rng(0), 8)


def test_texture_pool_default_and_cache(tmp_path: Path):
    pool = texture_pool(None, tmp_path, n_procedural=6, seed=0)
    builtin = builtin_photo_paths()
    assert pool[: len(builtin)] == builtin and len(pool) == len(builtin) + 6
    procs = pool[len(builtin) :]
    assert all(p.startswith(str(tmp_path / "textures")) and p.endswith(".png") for p in procs)
    mtimes = [os.stat(p).st_mtime_ns for p in procs]
    assert procedural_texture_paths(tmp_path, 6, seed=0) == procs
    assert [os.stat(p).st_mtime_ns for p in procs] == mtimes
    np.testing.assert_array_equal(load_texture(procs[0]), procedural_texture("checkers", make_rng(0, "texture", 0)))
    assert procedural_texture_paths(tmp_path, 6, seed=1) != procs


def test_texture_pool_folder(tmp_path: Path):
    d = tmp_path / "tex"
    (d / "a").mkdir(parents=True)
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(d / "a" / "x.JPG")
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(d / "y.png")
    (d / "z.gif").write_bytes(b"GIF89a")
    assert texture_pool(d, tmp_path) == [str(d / "a" / "x.JPG"), str(d / "y.png")]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError):
        texture_pool(tmp_path / "empty", tmp_path)


def test_load_texture_conversions(tmp_path: Path):
    grey = np.arange(16, dtype=np.uint8).reshape(4, 4) * 10
    Image.fromarray(grey, mode="L").save(tmp_path / "g.png")
    img = load_texture(tmp_path / "g.png")
    assert img.shape == (4, 4, 3) and np.array_equal(img[..., 0], grey) and np.array_equal(img[..., 2], grey)
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 200, 7
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "a.png")
    assert load_texture(tmp_path / "a.png")[0, 0].tolist() == [200, 0, 0]
    g16 = np.full((3, 3), 65535, dtype=np.uint16)
    g16[0, 0] = 0
    Image.fromarray(g16).save(tmp_path / "g16.png")
    img16 = load_texture(tmp_path / "g16.png")
    assert img16.dtype == np.uint8 and img16[1, 1].tolist() == [255, 255, 255] and img16[0, 0].tolist() == [0, 0, 0]


def test_pool_order_ignores_locations(tmp_path: Path, monkeypatch):
    """The pools a dataset samples from are ordered the same wherever the venv and the asset cache live: two caches
    at different absolute paths (one sorting before site-packages, one after) give the same sequence of file names,
    so workers on machines with other paths draw the same textures for the same (config, shard)."""
    from generator.config import load_config
    from generator.run.dataset import _pools, pool_order

    names = []
    for cache in (tmp_path / "a" / "cache", tmp_path / "zzz" / "cache", Path("rel") / "cache"):
        monkeypatch.chdir(tmp_path)
        cfg = load_config("fake", [f'assets.cache="{cache}"'])
        textures, hdris, pbr_sets = _pools(cfg)
        names.append(([Path(p).name for p in textures], [Path(p).name for p in hdris],
                      [Path(s.color).name for s in pbr_sets]))
    assert names[0] == names[1] == names[2]
    assert len(names[0][0]) > 12 and len(names[0][1]) >= 1 and len(names[0][2]) >= 4
    # a user folder: the nearest parent breaks ties between equal file names (the ambientCG layout).
    paths = ["/mnt/x/wood/Color.jpg", "/data/brick/Color.jpg", "/data/brick/Roughness.jpg"]
    expected = ["/data/brick/Color.jpg", "/mnt/x/wood/Color.jpg", "/data/brick/Roughness.jpg"]
    assert sorted(paths, key=pool_order) == expected
