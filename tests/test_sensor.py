"""Sensor depth (``generator.core.sensor``): the simulated spread against the published curve it cites, dropout only
where the model puts it, determinism by seed, pixel parameters that follow the image's scale, the config section
(refusals, hash) and the ``depth_sensor`` image through the shard format. Pure numpy, no bpy or torch."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from generator.core.sensor import (
    MODELS,
    axial_sigma,
    depth_normals,
    quantization_step,
    resolve_params,
    simulate_depth,
)

#: LineMOD's Kinect camera (BOP lm camera.json), 640x480.
K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
KINECT = MODELS["kinect"]


def _scaled_K(a: float) -> np.ndarray:
    """K_LM for the image resized by ``a`` (pixel centres at integers: c' = a (c + 0.5) - 0.5)."""
    K = K_LM.copy()
    K[0, 0] *= a
    K[1, 1] *= a
    K[:2, 2] = a * (K[:2, 2] + 0.5) - 0.5
    return K


@pytest.mark.parametrize("model", ["kinect", "xtion"])
@pytest.mark.parametrize("z", [0.5, 1.0, 2.0])
def test_spread_on_a_fronto_parallel_plane_is_the_published_one(model, z):
    """[Nguyen12]: sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 m at normal incidence (1.22, 1.88, 6.06 mm at 0.5, 1, 2 m),
    which is the spread of real, quantised depth: the simulated Gaussian + 1/8 px disparity rounding matches it
    within 10 %, unbiased, and nothing of a plane in range at normal incidence is missing."""
    out = simulate_depth(np.full((480, 640), z, np.float32), K_LM, np.random.default_rng(1), model)
    assert out.dtype == np.float32 and out.shape == (480, 640)
    assert (out > 0).all()
    published = float(axial_sigma(z, 0.0, MODELS[model]))
    assert published == pytest.approx(0.0012 + 0.0019 * (z - 0.4) ** 2)
    spread = float(out.astype(np.float64).std())
    print(f"{model} z={z} m: spread {spread * 1e3:.3f} mm, published {published * 1e3:.3f} mm "
          f"(quantisation step {float(quantization_step(z, MODELS[model])) * 1e3:.2f} mm)")
    assert abs(spread / published - 1) < 0.10
    assert abs(float(out.mean()) - z) < 0.2 * published
    # the depths are disparity steps: f b / z on a 1/8 px grid
    d = KINECT.focal_px * KINECT.baseline_m / out.astype(np.float64)
    assert np.abs(d * 8 - np.rint(d * 8)).max() < 1e-3 * z * z


def test_angle_term_and_lateral_curve_are_the_published_ones():
    from generator.core.sensor import lateral_sigma_px

    assert float(axial_sigma(1.0, math.radians(45), KINECT)) == pytest.approx(0.0012 + 0.0019 * 0.36)
    t = math.radians(70)
    assert float(axial_sigma(1.0, t, KINECT)) == pytest.approx(0.0012 + 0.0019 * 0.36
                                                              + 0.0001 * t**2 / (math.pi / 2 - t) ** 2)
    assert float(lateral_sigma_px(t, KINECT)) == pytest.approx(0.8 + 0.035 * t / (math.pi / 2 - t))
    # [Khoshelham12] at the 5 m end of the range: resolution ~7 cm, random error ~4 cm
    assert float(quantization_step(5.0, KINECT)) == pytest.approx(0.07, abs=0.005)
    assert float(axial_sigma(5.0, 0.0, KINECT)) == pytest.approx(0.04, abs=0.005)


def _step(axis: int, near_first: bool, H: int = 480, W: int = 640, near: float = 0.8, far: float = 1.0):
    z = np.full((H, W), far, np.float32)
    n = (H if axis == 0 else W) // 2
    sl = [slice(None), slice(None)]
    sl[axis] = slice(0, n) if near_first else slice(n, None)
    z[tuple(sl)] = near
    return z, n


@pytest.mark.parametrize("model", ["kinect", "xtion"])
def test_dropout_at_a_step_is_the_projector_shadow_and_the_far_side_band(model):
    """A vertical step, near surface on the right: the far surface left of it is in the projector's shadow (the
    projector is 7.5 cm to the right) for fx b (1/0.8 - 1/1.0) = 10.7 px, which contains the 2 px band. Near surface
    on the left: only the 2 px band on the far side. A horizontal step: the band only. Nothing else is missing.
    (``pixel_scale=1``: image pixels are native pixels, so the band is whole pixels.)"""
    w = K_LM[0, 0] * KINECT.baseline_m * (1 / 0.8 - 1 / 1.0)
    z, n = _step(1, near_first=False)
    out = simulate_depth(z, K_LM, np.random.default_rng(0), model, pixel_scale=1.0)
    cols = {int(c) for c in np.nonzero((out == 0).any(0))[0]}
    assert cols == {n - j for j in range(1, int(math.ceil(w)))} and len(cols) == 10
    assert ((out == 0).sum(0)[sorted(cols)] == 480).all()  # whole columns
    z, n = _step(1, near_first=True)
    out = simulate_depth(z, K_LM, np.random.default_rng(0), model, pixel_scale=1.0)
    assert np.array_equal(np.nonzero((out == 0).any(0))[0], [n, n + 1]) and (out[:, n:n + 2] == 0).all()
    z, n = _step(0, near_first=True)
    out = simulate_depth(z, K_LM, np.random.default_rng(0), model, pixel_scale=1.0)
    assert np.array_equal(np.nonzero((out == 0).any(1))[0], [n, n + 1]) and (out[n:n + 2] == 0).all()


def _tilted_plane(alpha_deg: float, H: int = 480, W: int = 640, d: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the plane through (0, 0, d) whose normal is tilted by alpha about the camera's y axis, and the
    exact incidence angle per pixel."""
    a = math.radians(alpha_deg)
    n = np.array([math.sin(a), 0.0, -math.cos(a)])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    r = np.stack([(u - K_LM[0, 2]) / K_LM[0, 0], (v - K_LM[1, 2]) / K_LM[1, 1], np.ones((H, W))], -1)
    t = (n @ np.array([0, 0, d])) / (r @ n)
    z = np.where(t > 0, t, 0.0)
    theta = np.arccos(np.abs(r @ n) / np.linalg.norm(r, axis=-1))
    return z.astype(np.float32), theta


@pytest.mark.parametrize("alpha", [60.0, 76.0, 84.0])
def test_grazing_dropout_only_beyond_the_angle(alpha):
    """On a tilted plane (in range) depth is missing exactly where the incidence exceeds 80 deg (pixels within
    1 deg of it are not judged: normals come from the discrete depth), and the normals estimated from the depth are
    the plane's."""
    z, theta = _tilted_plane(alpha)
    inside = (z > KINECT.min_depth_m) & (z < KINECT.max_depth_m)
    n = depth_normals(z, K_LM)
    want = np.array([math.sin(math.radians(alpha)), 0.0, -math.cos(math.radians(alpha))])
    assert np.abs(n[inside] @ want).min() > 0.999
    out = simulate_depth(z, K_LM, np.random.default_rng(2))
    far = inside & (theta > math.radians(81))
    ok = inside & (theta < math.radians(79))
    assert (out[far] == 0).all()
    assert (out[ok] > 0).all()
    assert ok.any() and (far.any() or alpha < 80)


def test_range_limits():
    z = np.full((48, 64), 0.45, np.float32)
    z[:, 32:] = 5.5
    z[:24] = 0.0
    K = _scaled_K(0.1)
    assert (simulate_depth(z, K, np.random.default_rng(0)) == 0).all()
    out = simulate_depth(z, K, np.random.default_rng(0), params={"min_depth_m": 0.3, "max_depth_m": 6.0,
                                                                 "edge_band_px": 0})
    assert (out[24:] > 0).all() and (out[:24] == 0).all()


@pytest.mark.parametrize("model", ["kinect", "xtion"])
def test_same_seed_same_output_other_seed_other_output(model):
    z, _ = _tilted_plane(50)
    z[200:260, 300:380] = 0.7
    a = simulate_depth(z, K_LM, np.random.default_rng(7), model, pixel_scale=1.0)
    b = simulate_depth(z, K_LM, np.random.default_rng(7), model, pixel_scale=1.0)
    c = simulate_depth(z, K_LM, np.random.default_rng(8), model, pixel_scale=1.0)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(a == 0, c == 0)  # where depth is missing does not depend on the draws (whole px bands)
    z2 = z.copy()
    assert np.array_equal(simulate_depth(z2, K_LM, np.random.default_rng(7), model, pixel_scale=1.0), a)
    assert np.array_equal(z, z2)  # the input is not modified


def _swapped_per_row(sigma_px: float) -> float:
    """Expected pixels per row of a step edge that take the other side's depth, nearest-pixel resampling with
    N(0, sigma) offsets: pixel j (1, 2, ...) from the edge on either side crosses with P = Phi(-(j - 0.5) / sigma)."""
    return 2 * sum(0.5 * math.erfc((j - 0.5) / sigma_px / math.sqrt(2)) for j in range(1, 40))


@pytest.mark.parametrize("a", [1.0, 0.5])
def test_pixel_parameters_follow_the_image_scale(a):
    """Lateral noise is 0.8 native px (ragged edges: at 640 px wide, 0.8 image px; at 320, 0.4) and the far-side
    band 2 native px (2 image px at 640, 1 at 320, at 128 a 0.41 chance for the adjacent pixel). 2000 rows, so
    that the count of ragged pixels is within a few per cent of its expectation."""
    H, W = 2000, int(640 * a)
    K = _scaled_K(a)
    K[1, 1], K[1, 2] = 20 * K[1, 1], (H - 1) / 2  # every row's ray near the axis: incidence < 3 deg
    z, n = _step(1, near_first=True, H=H, W=W)
    no_drop = {"edge_band_px": 0.0, "projector_shadow": False}
    out = simulate_depth(z, K, np.random.default_rng(3), params=no_drop)
    swapped = float((out[:, :n] > 0.9).sum() + (out[:, n:] < 0.9).sum()) / H
    sigma = 0.8 * K[0, 0] / KINECT.focal_px
    assert swapped == pytest.approx(_swapped_per_row(sigma), rel=0.12)
    out = simulate_depth(z, K, np.random.default_rng(3))
    band = np.nonzero((out == 0).any(0))[0]
    assert np.array_equal(band, np.arange(n, n + round(2 * K[0, 0] / KINECT.focal_px)))


def test_fractional_band_at_low_resolution():
    a = 0.2  # 128 x 96: the band is 2 * 114.5 / 580 = 0.39 px
    K = _scaled_K(a)
    z, n = _step(1, near_first=True, H=96, W=128)
    drops = [(simulate_depth(z, K, np.random.default_rng(s)) == 0) for s in range(40)]
    frac = np.mean([d[:, n].mean() for d in drops])
    assert frac == pytest.approx(2 * K[0, 0] / KINECT.focal_px, abs=0.03)
    assert not any(np.delete(d, n, axis=1).any() for d in drops)


def test_none_stereo_and_parameters():
    z = np.full((4, 5), 1.0, np.float32)
    out = simulate_depth(z, K_LM, np.random.default_rng(0), "none")
    assert np.array_equal(out, z) and out is not z
    with pytest.raises(ValueError, match="stereo.*2x"):
        simulate_depth(z, K_LM, np.random.default_rng(0), "stereo")
    with pytest.raises(ValueError, match="unknown sensor model"):
        simulate_depth(z, K_LM, np.random.default_rng(0), "kinect2")
    with pytest.raises(ValueError, match="unknown sensor parameter"):
        resolve_params("kinect", {"sigma": 1.0})
    assert resolve_params("xtion", {"baseline_m": 0.05, "focal_px": None}).baseline_m == 0.05
    with pytest.raises(ValueError, match="needs rgb"):
        simulate_depth(z, K_LM, np.random.default_rng(0), params={"p_dark_dropout": 0.5})
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[:, :2] = 200
    out = simulate_depth(z, K_LM, np.random.default_rng(0), params={"p_dark_dropout": 1.0}, rgb=rgb)
    assert (out[:, 2:] == 0).all() and (out[:, :2] > 0).all()


def test_cost_of_a_640x480_frame():
    z, _ = _tilted_plane(40)
    z[100:300, 200:400] *= 0.8
    simulate_depth(z, K_LM, np.random.default_rng(0))
    t = time.perf_counter()
    for s in range(3):
        simulate_depth(z, K_LM, np.random.default_rng(s))
    dt = (time.perf_counter() - t) / 3
    print(f"simulate_depth 640x480: {dt * 1e3:.0f} ms")
    assert dt < 3.0


# ------------------------------------------------------------------------------------------------------ config
def test_config_section_models_refusals_and_hash():
    from generator.config import ConfigError, load_config

    tiny = load_config("tiny")
    assert tiny.sensor.model == "none" and "sensor" not in tiny.hashed_dict() and "sensor" in tiny.to_dict()
    assert load_config("tiny", ['sensor.model="none"']).hash() == tiny.hash()
    kin = load_config("tiny", ['sensor.model="kinect"'])
    assert kin.hash() != tiny.hash() and kin.hashed_dict()["sensor"]["model"] == "kinect"
    assert load_config("tiny", ['sensor.model="kinect"', "sensor.edge_band_px=1"]).hash() != kin.hash()
    with pytest.raises(ConfigError, match=r"sensor\.model.*stereo.*2x"):
        load_config("tiny", ['sensor.model="stereo"'])
    with pytest.raises(ConfigError, match=r"sensor\.model must be one of"):
        load_config("tiny", ['sensor.model="tof"'])
    with pytest.raises(ConfigError, match=r"sensor\.min_depth_m must be < sensor\.max_depth_m"):
        load_config("tiny", ['sensor.model="kinect"', "sensor.min_depth_m=6"])
    with pytest.raises(ConfigError, match=r"sensor\.p_dark_dropout"):
        load_config("tiny", ["sensor.p_dark_dropout=2"])
    lm = load_config("lm_kinect")
    assert (lm.camera.width, lm.camera.height, lm.camera.fx, lm.camera.cx, lm.sensor.model) == \
        (640, 480, 572.4114, 325.2611, "kinect")
    yc = load_config("ycbv_xtion")
    assert (yc.camera.fx, yc.camera.fy, yc.camera.cx, yc.camera.cy, yc.sensor.model) == \
        (1066.778, 1067.487, 312.9869, 241.3109, "xtion")
    assert load_config("small", ['sensor.model="kinect"']).sensor.model == "kinect"


# ---------------------------------------------------------------------------------------------- shard format
def test_depth_sensor_round_trips_through_the_shards(tmp_path: Path):
    """Rendered with sensor.model=kinect: every frame has depth_sensor. In format 1 (float32 EXR) it is exactly
    ``sensor_depth`` of the exact depth from the frame's stream; format 2 stores the same within 0.05 mm; the exact
    depth and every other image are what the render without a sensor wrote; verify passes on both."""
    from generator.core.sensor import sensor_depth
    from generator.shards import open_dataset
    from generator.testing import fake_config, make_fake_dataset
    from generator.tools.verify import verify_dataset

    kin = ('sensor.model="kinect"',)
    plain = open_dataset(make_fake_dataset(tmp_path / "plain", shards=1, seed=4))
    roots = {v: make_fake_dataset(tmp_path / f"v{v}", shards=1, seed=4,
                                  overrides=(f"output.format_version={v}", *kin)) for v in (1, 2)}
    v1, v2 = open_dataset(roots[1]), open_dataset(roots[2])
    cfg = fake_config(seed=4, overrides=kin)
    per_shard = cfg.scene.scenes_per_shard
    for f in range(v2.shard(0).num_frames):
        x, y, e = plain.read_frame(0, f), v2.read_frame(0, f), v1.read_frame(0, f)
        assert "depth_sensor" not in x.images and set(y.images) == set(x.images) | {"depth_sensor"}
        for k in x.images:
            assert np.array_equal(x.images[k], y.images[k]), k
        s, exact = y.images["depth_sensor"], e.images["depth_sensor"]
        assert s.dtype == np.float32 and s.shape == x.images["depth"].shape
        fa = e.annotation
        want = sensor_depth(cfg, e.images, fa.K, 0, fa.scene_id % per_shard, fa.view_id)
        assert np.array_equal(exact, want)
        assert np.array_equal(s > 0, exact > 0) and np.abs(s.astype(np.float64) - exact).max() <= 0.5e-4 + 1e-6
        assert not ((s > 0) & (x.images["depth"] == 0)).any()  # no depth where there is no surface
        assert (s > 0).any() and not np.array_equal(s, x.images["depth"])
    for root in roots.values():
        r = verify_dataset(root)
        assert r.problems == [] and r.shards_ok == [0]


def test_frame_member_is_optional_last_and_encoded_as_depth():
    import io
    import zipfile

    from generator.formats.frames_v2 import decode_frame_v2, encode_frame_v2

    rng = np.random.default_rng(0)
    im = {"rgb": rng.integers(0, 256, (6, 7, 3), dtype=np.uint8),
          "depth": rng.uniform(0.3, 2, (6, 7)).astype(np.float32),
          "instance": np.zeros((6, 7), np.uint16), "uv": np.zeros((6, 7, 2), np.float32)}
    plain = encode_frame_v2(im)
    im["depth_sensor"] = np.where(im["depth"] > 1, 0, im["depth"] + 0.01).astype(np.float32)
    data = encode_frame_v2(im)
    assert zipfile.ZipFile(io.BytesIO(data)).namelist()[-1] == "depth_sensor.webp"
    assert data.startswith(plain[:30])  # the other members come first, unchanged
    back = decode_frame_v2(data, Path("x.zip"))
    assert np.abs(back["depth_sensor"].astype(np.float64) - im["depth_sensor"]).max() <= 0.5e-4 + 1e-7
    assert np.array_equal(back["depth_sensor"] == 0, im["depth_sensor"] == 0)
    assert set(decode_frame_v2(data, Path("x.zip"), ("depth_sensor",))) == {"depth_sensor"}
    assert "depth_sensor" not in decode_frame_v2(plain, Path("x.zip"))
    with pytest.raises(ValueError, match="depth_sensor must be finite"):
        encode_frame_v2({**im, "depth_sensor": np.full((6, 7), -1.0)})


def test_preview_shows_exact_and_sensor_depth_side_by_side(tmp_path: Path):
    from PIL import Image

    from generator.testing import make_fake_dataset
    from generator.tools.preview import colorize_depth, write_preview

    plain = make_fake_dataset(tmp_path / "a", shards=1, seed=2, views_per_scene=1)
    kin = make_fake_dataset(tmp_path / "b", shards=1, seed=2, views_per_scene=1, overrides=('sensor.model="kinect"',))
    wa, ha = Image.open(write_preview(plain, max_frames=2, min_tile_width=64)).size
    wb, hb = Image.open(write_preview(kin, max_frames=2, min_tile_width=64)).size
    assert (wa, ha) == (4 * 64, 2 * 48) and (wb, hb) == (5 * 64, 2 * 48)
    d = np.linspace(0.5, 1.5, 12, dtype=np.float32).reshape(3, 4)
    a, b = colorize_depth(d, np.where(d > 1, 0, d))
    assert np.array_equal(a[d <= 1], b[d <= 1]) and (b[d > 1] == 0).all()  # one colour scale; missing is black
    assert np.array_equal(colorize_depth(d), a)
