"""Depth-sensor models: a real structured-light RGB-D camera's depth simulated from the exact rendered depth.

``simulate_depth(depth, K, rng, model)`` returns what a Kinect v1 / Asus Xtion would have measured of the exact
planar depth ``depth`` (metres, float32, 0 = no surface; the project's conventions), as float32 with 0 where the
sensor returns nothing. It is pure numpy, a function of its inputs and of ``rng`` only (the same seed gives the
same output), and is used both at render time (the shards' ``depth_sensor`` image, ``sensor.*`` config) and
online as an augmentation.

Models (``MODELS``):

``none``
    The exact depth, unchanged (a float32 copy).
``kinect`` (Microsoft Kinect v1, PrimeSense PS1080 structured light; LineMOD's sensor)
    In this order, each step from the exact depth and the normals (estimated from the depth when not given):

    1. Lateral noise: every pixel takes the depth of a pixel displaced by ``N(0, sigma_L)`` in u and in v
       (nearest pixel), ``sigma_L(theta) = 0.8 + 0.035 theta / (pi/2 - theta)`` px at 640x480 (``lateral_*``) --
       [Nguyen12] (fitted lateral noise, px, for 10 deg < theta < 60-70 deg). ``theta`` is the angle between the
       surface normal and the viewing ray. Depth edges become ragged; flat fronto-parallel surfaces are untouched.
    2. Axial noise: ``z + N(0, sigma)`` with the published total spread ``sigma_z(z, theta) = 0.0012 + 0.0019
       (z - 0.4)^2`` m for theta <= 60 deg, plus ``0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2`` m above 60 deg
       (``axial_*``) -- [Nguyen12]. Their fit is of real, already quantised depth, so the Gaussian part is
       ``sigma^2 = sigma_z^2 - q^2 / 12`` (``q``: the quantisation step at z, below): the simulated spread after
       step 3 is the measured one.
    3. Disparity quantisation: the sensor measures disparity ``d = f b / z`` in steps of 1/8 px (``focal_px``
       580, ``baseline_m`` 0.075, ``disparity_step_px`` 1/8) -- [Konolige11] (the PS1080's disparity is an
       integer of 1/8 px; b = 7.5 cm, f = 580 px) and [Khoshelham12] (depth resolution ``q = z^2 dd / (f b)``,
       growing with z^2: they report ~7 cm at the 5 m end of the range, what these constants give, and a random
       error reaching ~4 cm there, what the curve of step 2 gives: 4.1 cm). ``z`` becomes
       ``f b / (round(d / dd) dd)``. These are sensor constants: they do not scale with the rendered image.
    4. Dropout (0 = no depth), evaluated on the exact depth, so *where* depth is missing does not depend on the
       random draws (except the fractional band pixels below):
       * the projector's shadow: surface points the IR projector (``baseline_m`` to the camera's right, +x, as on
         the Kinect v1) cannot see. Per image row a pixel is shadowed when a pixel to its right maps to its left in
         the projector's image (``u - fx b / z`` smaller), which is exact for a pinhole projector on the camera's
         x axis: a band of ``fx b (1/z_near - 1/z_far)`` px on the far surface left of every foreground edge;
       * a band of ``edge_band_px`` (2 px at 640x480) on the far side of every depth step larger than
         ``max(edge_step_m, k z tan(max_angle_deg) / fx)`` between a pixel and its k-th 4-neighbour (the block
         matcher's window straddling the edge). A pixel partly covered (low-resolution images) is dropped with
         probability equal to the covered fraction. The width is our choice: [Khoshelham12] and [Nguyen12] report
         missing and unreliable depth at edges, not its width;
       * grazing angles: theta > ``max_angle_deg`` (80 deg; [Nguyen12] fit their model up to ~70-80 deg, where
         the pattern is no longer seen: the threshold is ours);
       * out of range: z outside [``min_depth_m``, ``max_depth_m``] = [0.5, 5] m, the operating range
         [Khoshelham12] give;
       * dark surfaces (off by default, not grounded in a measurement we can cite): a pixel whose RGB luminance
         (sRGB, 0..1) is below ``dark_luminance`` is dropped with probability ``p_dark_dropout``.
``xtion`` (Asus Xtion PRO Live; YCB-Video's sensor)
    Built on the same PrimeSense PS1080 chip (1/8 px disparity, VGA depth); its baseline and IR focal length are
    taken to be the Kinect's (we have no citable Xtion-specific values). [GonzalezJorge13] compared it with the
    Kinect v1 and found their accuracy and precision alike; we do not know a published per-distance fit of the
    Xtion's noise that we can cite with confidence, so it uses the Kinect curve above. Give measured values with
    ``params`` (or ``sensor.*`` in the render config) when you have them.
``stereo``
    Not implemented: active stereo would need two extra Cycles renders of the projected pattern per frame (about 2x
    a frame's path tracing) plus OpenCV SGM (~50-100 ms at 640x480), above the 2x budget; ``docs/assets.md``.

Pixel sizes. The ``*_px`` parameters (``lateral_*``, ``edge_band_px``) are in pixels of the sensor's native
640x480 IR image, whose focal length is ``focal_px``. An image pixel covers ``pixel_scale = focal_px / fx`` native
pixels (``fx`` from ``K``): 640 / W for the sensor's field of view rendered at width W (the 128x96 demo: ~5), and
crops and resized crops follow through their own ``K`` (a crop keeps fx; a crop resized by a factor a has a * fx).
``K`` must be the intrinsics of the image given (a crop's own principal point); the projector shadow and the
normals use it too. ``pixel_scale`` may be given to override the default.

Not modelled: the IR-to-RGB registration shift (the benchmarks' depth is registered to the RGB camera; the
rendered camera stands for the IR camera here), depth-dependent bias, the Kinect's temporal noise structure,
shiny and transparent surfaces.

References:
    [Nguyen12] C. V. Nguyen, S. Izadi, D. Lovell, "Modeling Kinect Sensor Noise for Improved 3D Reconstruction
        and Tracking", 3DIMPVT 2012.
    [Khoshelham12] K. Khoshelham, S. O. Elberink, "Accuracy and Resolution of Kinect Depth Data for Indoor
        Mapping Applications", Sensors 12(2), 2012.
    [Konolige11] K. Konolige, P. Mihelich, "Technical description of Kinect calibration", ROS wiki
        (wiki.ros.org/kinect_calibration/technical), 2011.
    [GonzalezJorge13] H. Gonzalez-Jorge et al., "Metrological evaluation of Microsoft Kinect and Asus Xtion
        sensors", Measurement 46(6), 2013.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["MODELS", "SENSOR_MODELS", "SensorParams", "axial_sigma", "depth_normals", "lateral_sigma_px",
           "quantization_step", "resolve_params", "sensor_depth", "simulate_depth"]

#: Why ``stereo`` is refused (config and ``simulate_depth``).
STEREO_REFUSED = (
    "sensor model 'stereo' (active stereo: Cycles renders of the projected pattern + OpenCV SGM) is not "
    "implemented: two extra Cycles renders per frame (~2x a frame's path tracing) plus SGM (~50-100 ms at "
    "640x480) exceed the 2x render-time budget (docs/assets.md, 'Sensor depth'); use kinect or xtion"
)


@dataclass(frozen=True)
class SensorParams:
    """A structured-light sensor's parameters (module docstring: what each does and where its value comes from)."""

    axial_base_m: float = 0.0012  # sigma_z = base + quad (z - ref)^2 (+ angle term above 60 deg)   [Nguyen12]
    axial_quad_m: float = 0.0019  # per m^2
    axial_ref_m: float = 0.4
    axial_angle_m: float = 0.0001  # times theta^2 / (pi/2 - theta)^2 / sqrt(z), theta > 60 deg
    lateral_base_px: float = 0.8  # sigma_L = base + angle * theta / (pi/2 - theta), native px   [Nguyen12]
    lateral_angle_px: float = 0.035
    baseline_m: float = 0.075  # projector to IR camera, projector at +x   [Konolige11]
    focal_px: float = 580.0  # the IR camera's focal length at 640x480, for disparity   [Konolige11]
    disparity_step_px: float = 0.125  # 1/8 px; 0 = no quantisation   [Konolige11, Khoshelham12]
    max_angle_deg: float = 80.0  # grazing angle beyond which no depth is returned (ours)
    edge_band_px: float = 2.0  # far-side band at depth steps, native px (ours)
    edge_step_m: float = 0.02  # smallest depth step with a band (ours)
    projector_shadow: bool = True
    min_depth_m: float = 0.5  # operating range   [Khoshelham12]
    max_depth_m: float = 5.0
    p_dark_dropout: float = 0.0  # off: not grounded in a measurement we cite
    dark_luminance: float = 0.03


#: The models' parameters. Xtion: the Kinect curve (module docstring, ``xtion``).
MODELS: dict[str, SensorParams] = {"kinect": SensorParams(), "xtion": SensorParams()}
SENSOR_MODELS = ("none", *MODELS)
PARAM_NAMES = tuple(f.name for f in dataclasses.fields(SensorParams))


def resolve_params(model: str, params: SensorParams | dict[str, Any] | None = None) -> SensorParams | None:
    """The parameters of ``model`` (None for ``none``) with ``params`` on top: a ``SensorParams`` replaces them, a
    dict overrides some (``None`` values keep the model's)."""
    if model == "stereo":
        raise ValueError(STEREO_REFUSED)
    if model == "none":
        return None
    if model not in MODELS:
        raise ValueError(f"unknown sensor model {model!r} (known: {list(SENSOR_MODELS)})")
    if isinstance(params, SensorParams):
        return params
    over = {k: v for k, v in (params or {}).items() if v is not None}
    unknown = sorted(set(over) - set(PARAM_NAMES))
    if unknown:
        raise ValueError(f"unknown sensor parameter(s) {unknown} (known: {list(PARAM_NAMES)})")
    return dataclasses.replace(MODELS[model], **over)


# --------------------------------------------------------------------------------------------------- the curves
def axial_sigma(z: np.ndarray, theta: np.ndarray | float, p: SensorParams) -> np.ndarray:
    """[Nguyen12]'s axial spread (m) at depth ``z`` (m) and incidence ``theta`` (rad): the measured total spread."""
    z = np.asarray(z, dtype=np.float64)
    theta = np.minimum(np.asarray(theta, dtype=np.float64), math.pi / 2 - 1e-3)
    s = p.axial_base_m + p.axial_quad_m * (z - p.axial_ref_m) ** 2
    angle = p.axial_angle_m / np.sqrt(np.maximum(z, 1e-6)) * theta**2 / (math.pi / 2 - theta) ** 2
    return s + np.where(theta > math.radians(60.0), angle, 0.0)


def lateral_sigma_px(theta: np.ndarray | float, p: SensorParams) -> np.ndarray:
    """[Nguyen12]'s lateral spread in native pixels at incidence ``theta`` (rad)."""
    theta = np.minimum(np.asarray(theta, dtype=np.float64), math.pi / 2 - 1e-3)
    return p.lateral_base_px + p.lateral_angle_px * theta / (math.pi / 2 - theta)


def quantization_step(z: np.ndarray | float, p: SensorParams) -> np.ndarray:
    """The depth step (m) of one disparity step at depth ``z``: ``z^2 dd / (f b)`` [Khoshelham12]."""
    return np.asarray(z, dtype=np.float64) ** 2 * p.disparity_step_px / (p.focal_px * p.baseline_m)


# ------------------------------------------------------------------------------------------------- geometry
def _ray_xy(K: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel centres' rays ``((u - cx) / fx, (v - cy) / fy, 1)``: x as (1, W), y as (H, 1)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return ((np.arange(W) - cx) / fx)[None, :], ((np.arange(H) - cy) / fy)[:, None]


def _normal_components(z: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unnormalised camera-frame normals (nx, ny, nz) of the depth map and where they exist: the cross product of
    one-sided differences along u and v, each towards the neighbour with the smaller depth change (so a pixel beside
    a depth step uses its own surface)."""
    rx, ry = _ray_xy(K, *z.shape)
    X, Y = z * rx, z * ry
    t = []
    ok = z > 0
    for dv, du in ((0, 1), (1, 0)):
        zf, zb = _shifted(z, dv, du), _shifted(z, -dv, -du)
        ok_f, ok_b = zf > 0, zb > 0
        use_f = ok_f & (~ok_b | (np.abs(zf - z) <= np.abs(z - zb)))
        ok &= ok_f | ok_b
        t.append([np.where(use_f, _shifted(a, dv, du) - a, a - _shifted(a, -dv, -du)) for a in (X, Y, z)])
    (ax, ay, az), (bx, by, bz) = t
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    ok &= (nx * nx + ny * ny + nz * nz) > 0
    return nx, ny, nz, ok


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals in the camera frame, facing the camera, from the depth map alone (one-sided
    differences across the continuous side of each pixel); zeros where no neighbour has depth."""
    z = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    nx, ny, nz, ok = _normal_components(z, K)
    rx, ry = _ray_xy(K, *z.shape)
    n = np.stack([nx, ny, nz], axis=-1)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(ok[..., None], n / np.where(norm > 0, norm, 1.0), 0.0)
    n[(n[..., 0] * rx + n[..., 1] * ry + n[..., 2]) > 0] *= -1
    return n


def _incidence(z: np.ndarray, K: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """Angle (rad) between each pixel's normal (given, or from the depth) and its viewing ray; 0 where the normal is
    unknown (zero)."""
    rx, ry = _ray_xy(K, *z.shape)
    if normals is None:
        nx, ny, nz, ok = _normal_components(z, K)
    else:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != z.shape + (3,):
            raise ValueError(f"simulate_depth: normals must be {z.shape + (3,)}, got {n.shape}")
        nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
        ok = (nx * nx + ny * ny + nz * nz) > 0
    dot = np.abs(nx * rx + ny * ry + nz)
    norm = np.sqrt((nx * nx + ny * ny + nz * nz) * (rx * rx + ry * ry + 1.0))
    cos = np.where(ok, dot / np.where(ok, norm, 1.0), 1.0)
    return np.arccos(np.clip(cos, 0.0, 1.0))


def _shifted(a: np.ndarray, dv: int, du: int) -> np.ndarray:
    """``a[v + dv, u + du]`` with 0 outside the image."""
    H, W = a.shape
    out = np.zeros_like(a)
    out[max(0, -dv):H - max(0, dv), max(0, -du):W - max(0, du)] = \
        a[max(0, dv):H - max(0, -dv), max(0, du):W - max(0, -du)]
    return out


def projector_shadow(depth: np.ndarray, fx_b: float) -> np.ndarray:
    """Pixels the projector (at +x, ``fx_b = fx * baseline`` px m) cannot see: per row, a pixel with a pixel to its
    right that lands left of it in the projector image, ``u - fx_b / z``."""
    z = np.asarray(depth, dtype=np.float64)
    valid = z > 0
    xp = np.where(valid, np.arange(z.shape[1])[None, :] - fx_b / np.where(valid, z, 1.0), np.inf)
    right = np.minimum.accumulate(xp[:, ::-1], axis=1)[:, ::-1]  # min over u' >= u
    right = np.concatenate([right[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)  # u' > u
    return valid & (xp > right)


def edge_band(depth: np.ndarray, band_px: float, step_m: float, slope_per_px: np.ndarray | float) -> np.ndarray:
    """The fraction (0..1) of each pixel within ``band_px`` image pixels of a depth step on its far side: a pixel
    whose k-th 4-neighbour is nearer by more than ``max(step_m, k * slope_per_px)`` lies k-1..k px from the step."""
    z = np.asarray(depth, dtype=np.float64)
    frac = np.zeros_like(z)
    valid = z > 0
    for k in range(1, int(math.ceil(band_px)) + 1):
        cover = min(1.0, band_px - (k - 1))
        if cover <= 0:
            break
        thr = np.maximum(step_m, k * slope_per_px)
        for dv, du in ((0, k), (0, -k), (k, 0), (-k, 0)):
            zk = _shifted(z, dv, du)
            hit = valid & (zk > 0) & (z - zk > thr)
            frac = np.where(hit & (frac < cover), cover, frac)
    return frac


# --------------------------------------------------------------------------------------------------- the model
def simulate_depth(depth: np.ndarray, K: np.ndarray, rng: np.random.Generator, model: str = "kinect",
                   params: SensorParams | dict[str, Any] | None = None, *, normals: np.ndarray | None = None,
                   rgb: np.ndarray | None = None, pixel_scale: float | None = None) -> np.ndarray:
    """The depth a real sensor would measure of the exact planar ``depth`` (H, W) m (0 = no surface).

    Args:
        depth: exact planar depth (H, W), metres; 0 where there is no surface.
        K: (3, 3) intrinsics of this image (a crop's own; pixel centres at integers, the project's convention).
        rng: the only source of randomness: the same generator state gives the same output.
        model: ``none`` | ``kinect`` | ``xtion`` (``MODELS``; ``stereo`` raises ``ValueError``).
        params: a ``SensorParams`` or a dict overriding some of the model's parameters.
        normals: (H, W, 3) camera-frame normals (any length; zero = unknown); default: from ``depth``.
        rgb: (H, W, 3) uint8 sRGB, needed only when ``p_dark_dropout > 0``.
        pixel_scale: native sensor pixels per image pixel; default ``focal_px / K[0, 0]`` (module docstring).

    Returns float32 (H, W) metres, 0 where the sensor returns no depth. ``none`` returns a copy of ``depth``.
    Costs ~0.1 s for 640x480 on one core (``tests/test_sensor.py`` prints it).
    """
    z = np.asarray(depth, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"simulate_depth: depth must be (H, W), got {z.shape}")
    p = resolve_params(model, params)
    if p is None:
        return np.asarray(depth, dtype=np.float32).copy()
    K = np.asarray(K, dtype=np.float64)
    H, W = z.shape
    if not np.all(np.isfinite(z)) or z.min(initial=0) < 0:
        raise ValueError("simulate_depth: depth must be finite and >= 0")
    s = p.focal_px / K[0, 0] if pixel_scale is None else float(pixel_scale)
    if not s > 0:
        raise ValueError(f"simulate_depth: pixel_scale must be > 0, got {pixel_scale!r}")
    valid = z > 0
    theta = _incidence(z, K, normals)
    noise = rng.standard_normal((3, H, W))  # every draw, always, in one order: the output is a function of the seed
    uniform = rng.random((2, H, W))

    # 1. lateral: resample each pixel from a jittered position (nearest pixel)
    sig_l = lateral_sigma_px(theta, p) / s
    src_u = np.clip(np.rint(np.arange(W)[None, :] + noise[0] * sig_l), 0, W - 1).astype(np.intp)
    src_v = np.clip(np.rint(np.arange(H)[:, None] + noise[1] * sig_l), 0, H - 1).astype(np.intp)
    zj, thj = z[src_v, src_u], theta[src_v, src_u]
    # 2. axial: the published total spread, less what quantisation adds
    sigma = axial_sigma(zj, thj, p)
    if p.disparity_step_px > 0:
        sigma = np.sqrt(np.maximum(sigma**2 - quantization_step(zj, p) ** 2 / 12.0, 0.0))
    zn = zj + noise[2] * sigma
    # 3. disparity quantisation
    fb = p.focal_px * p.baseline_m
    ok = (zj > 0) & (zn > 0)
    if p.disparity_step_px > 0:
        d = np.rint(fb / np.where(ok, zn, 1.0) / p.disparity_step_px) * p.disparity_step_px
        ok &= d > 0
        zn = fb / np.where(ok, d, 1.0)
    # 4. dropout, from the exact depth
    drop = ~valid | ~ok | (theta > math.radians(p.max_angle_deg))
    drop |= (z < p.min_depth_m) | (z > p.max_depth_m)
    if p.projector_shadow and p.baseline_m > 0:
        drop |= projector_shadow(z, K[0, 0] * p.baseline_m)
    if p.edge_band_px > 0:
        slope = z * math.tan(math.radians(min(p.max_angle_deg, 89.0))) / K[0, 0]
        drop |= uniform[0] < edge_band(z, p.edge_band_px / s, p.edge_step_m, slope)
    if p.p_dark_dropout > 0:
        if rgb is None:
            raise ValueError("simulate_depth: p_dark_dropout > 0 needs rgb")
        lum = np.asarray(rgb, dtype=np.float64) @ np.array([0.2126, 0.7152, 0.0722]) / 255.0
        drop |= (lum < p.dark_luminance) & (uniform[1] < p.p_dark_dropout)
    return np.where(drop, 0.0, zn).astype(np.float32)


def sensor_depth(cfg: Any, images: dict[str, np.ndarray], K: np.ndarray, shard: int, scene: int,
                 view: int) -> np.ndarray:
    """A rendered frame's ``depth_sensor`` image: ``simulate_depth`` with the render config's ``sensor`` section,
    from the frame's own stream ``make_rng(cfg.seed, "shard", shard, "scene", scene, "view", view, "sensor")`` (so
    it depends on nothing else of the shard and every other output is what the config gives without a sensor)."""
    from generator.core.conventions import make_rng

    rng = make_rng(cfg.seed, "shard", shard, "scene", scene, "view", view, "sensor")
    return simulate_depth(images["depth"], K, rng, cfg.sensor.model, cfg.sensor.overrides(), rgb=images.get("rgb"))
