"""Typed render configuration: presets (``generator/configs/*.json``) + a JSON file + ``--set`` overrides.

A config file is JSON: ``{"base": "tiny", "camera": {"width": 128}}`` starts from the ``tiny`` preset and overrides
one value. Unknown keys, wrong types and out-of-range values are rejected with a message that names the key, when
the config is loaded, before any work: every number of every section (``physics`` included) has its allowed values
in ``BOUNDS``, and every ``[min, max]`` range must have min <= max within them. The resolved config is saved in
``dataset.json`` with its hash; a dataset folder only accepts shards rendered with the same config hash (so
resuming can never mix two configs).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from generator import typed_config

PRESET_DIR = Path(__file__).parent / "configs"


class ConfigError(typed_config.ConfigError):
    """A config value is unknown, of the wrong type or out of range. The message names the key."""


# The render config's wording and path rules (``generator.typed_config``): relative paths are relative to the working
# directory, no close-match hint; a top-level "comment" explains a preset and is dropped.
_LOADER = typed_config.ConfigLoader(
    PRESET_DIR,
    ConfigError,
    override_form="key.sub=value",
    unknown_where=" in {prefix}",
    close_match_hint=False,
    resolve_paths=False,
)
# The shared machinery under this module's names.
_range, _choice = _LOADER.check_range, _LOADER.check_choice
#: ``render.device`` values (any case), those of ``blender_scenes.devices.DEVICES`` (which the generator may not
#: import): the CPU, the first GPU found, or one GPU backend.
RENDER_DEVICES = ("CPU", "GPU", "CUDA", "OPTIX", "HIP", "ONEAPI", "METAL")
preset_names, parse_override, apply_overrides = _LOADER.preset_names, _LOADER.parse_override, _LOADER.apply_overrides
deep_merge = typed_config.deep_merge


@dataclass(frozen=True)
class Bound:
    """The allowed values of a number: ``lo <= v`` (``lo < v`` when ``lo_open``) and ``v <= hi`` where given. For a
    ``[min, max]`` range both ends must lie within them (and min <= max). ``what`` names the kind in messages."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    what: str = ""


_POSITIVE, _NON_NEGATIVE, _AT_LEAST_1, _UNIT = Bound(0, lo_open=True), Bound(0), Bound(1), Bound(0, 1)
_PROBABILITY = Bound(0, 1, what="a probability")

#: The allowed values of every number of every section, by key. A section's number that is missing here is a bug
#: (``tests/test_config.py`` checks every field against this table); ``_ELSEWHERE`` are checked with others.
def _keys(section: str, bound: Bound, *names: str) -> dict[str, Bound]:
    """``{"section.name": bound}`` for each name: one row of ``BOUNDS`` for keys that share a bound."""
    return {f"{section}.{n}": bound for n in names}


#: Counts and sizes that could exhaust a machine have an upper bound, checked when the config is read:
#: ``camera.width`` / ``camera.height`` <= ``MAX_IMAGE_SIDE`` (16384, what the shard reader accepts),
#: ``render.samples`` <= 65536, ``scene.scenes_per_shard`` and ``scene.views_per_scene`` <= 10000,
#: ``lighting.extra_lights`` <= 64 (``scene.objects_per_scene`` <= 250 as before).
MAX_IMAGE_SIDE = 16384  # generator.formats.layout.MAX_IMAGE_SIDE: the readers refuse larger images
MAX_SAMPLES = 65536
MAX_SCENES_PER_SHARD = 10000
MAX_VIEWS_PER_SCENE = 10000
MAX_EXTRA_LIGHTS = 64
_SIDE = Bound(0, MAX_IMAGE_SIDE, lo_open=True, what="an image side in pixels")

BOUNDS: dict[str, Bound] = {
    "camera.width": _SIDE, "camera.height": _SIDE, "camera.fx": _POSITIVE, "camera.fy": _POSITIVE,
    "camera.distance_m": Bound(0.05),
    "camera.elevation_deg": Bound(0, 90, lo_open=True),  # cameras look down at the floor (z up, elevation > 0)
    "camera.target_jitter_m": _NON_NEGATIVE, "camera.min_objects_in_view": _NON_NEGATIVE,
    "scene.scenes_per_shard": Bound(0, MAX_SCENES_PER_SHARD, lo_open=True, what="a count"),
    "scene.views_per_scene": Bound(0, MAX_VIEWS_PER_SCENE, lo_open=True, what="a count"),
    "scene.objects_per_scene": Bound(1, 250), "scene.box_size_m": Bound(0.05), "scene.box_height_m": _POSITIVE,
    "materials.p_texture": _PROBABILITY, "materials.p_mesh_texture": _PROBABILITY,
    "materials.p_metallic": _PROBABILITY, "materials.p_wall_hdri": _PROBABILITY,
    "materials.roughness": _UNIT, "materials.specular": _UNIT,  # principled BSDF roughness, IOR level: [0, 1]
    "materials.p_wall_pbr": _PROBABILITY, "materials.p_floor_pbr": _PROBABILITY,
    "materials.p_object_pbr": _PROBABILITY, "materials.p_bump": _PROBABILITY,
    "materials.bump_strength": _UNIT, "materials.normal_strength": Bound(0, 10),  # Blender's Bump / Normal Map
    "materials.pbr_tile_m": _POSITIVE,
    "lighting.extra_lights": Bound(0, MAX_EXTRA_LIGHTS, what="a count"),
    "lighting.temperature_k": Bound(1000, 40000),  # the black-body fit's range (scene.kelvin_to_linear_rgb)
    "lighting.strength_w": _NON_NEGATIVE, "lighting.world_strength": _NON_NEGATIVE,
    "lighting.area_light_fraction": _PROBABILITY,
    "render.samples": Bound(0, MAX_SAMPLES, lo_open=True, what="a sample count"), "render.adaptive_threshold": _UNIT,
    "render.max_bounces": Bound(0, 1024),  # Cycles' own limits
    "render.filter_width": Bound(0, 10, what="a width in pixels"),  # Cycles' range is 0.01..10; 0 = 0.01
    "render.scene_timeout_s": _POSITIVE,
    "assets.max_objects": _POSITIVE, "assets.num_hdris": _NON_NEGATIVE, "assets.max_faces": _POSITIVE,
    "assets.prepare_timeout_s": _POSITIVE, "assets.vhacd_timeout_s": _POSITIVE,
    "assets.size_jitter": Bound(0, 0.5, what="a fraction"),  # < 1 keeps every diameter > 0
    **_keys("physics", _POSITIVE, "gravity_mps2", "timestep_s", "max_sim_time_s", "rest_lin_vel_mps",
            "rest_ang_vel_radps", "wall_thickness_m", "explode_lin_vel_mps", "explode_ang_vel_radps",
            "ceiling_margin_m"),
    **_keys("physics", _AT_LEAST_1, "substeps", "solver_iterations", "rest_steps", "rest_drift_steps",
            "max_drop_attempts", "max_object_failures"),
    **_keys("physics", _NON_NEGATIVE, "rest_drift_m", "rest_drift_rad", "lateral_friction", "rolling_friction",
            "spinning_friction", "collision_margin_m", "contact_processing_threshold_m", "resettle_time_s",
            "drop_height_m", "drop_gap_m", "leave_tolerance_m"),
    # restitution; damping: fractions of velocity lost per second
    **_keys("physics", _UNIT, "restitution", "linear_damping", "angular_damping"),
    "output.format_version": Bound(1, 2, what="a shard format version"),
    # sensor (generator.core.sensor): noise coefficients, sensor constants, dropout rules; null = the model's value
    **_keys("sensor", _NON_NEGATIVE, "axial_base_m", "axial_quad_m", "axial_ref_m", "axial_angle_m",
            "lateral_base_px", "lateral_angle_px", "min_depth_m"),
    **_keys("sensor", _POSITIVE, "baseline_m", "focal_px", "edge_step_m", "max_depth_m"),
    "sensor.disparity_step_px": Bound(0, 8, what="a disparity step in pixels"),  # 0: no quantisation
    "sensor.max_angle_deg": Bound(0, 90, lo_open=True),
    "sensor.edge_band_px": Bound(0, 64, what="a width in pixels"),
    "sensor.p_dark_dropout": _PROBABILITY, "sensor.dark_luminance": _UNIT,
}
_ELSEWHERE = frozenset({"camera.cx", "camera.cy", "assets.min_diameter_m", "assets.max_diameter_m"})


def _check_number(key: str, v: float, b: Bound) -> None:
    ok_lo = b.lo is None or (v > b.lo if b.lo_open else v >= b.lo)
    if ok_lo and (b.hi is None or v <= b.hi):
        return
    if not ok_lo and b.lo_open and b.hi is not None:  # a positive count with a ceiling: say "> 0" first
        raise ConfigError(f"{key} must be > {b.lo}, got {v!r} (and at most {b.hi})")
    if b.lo is not None and b.hi is not None:
        what = f"{b.what} " if b.what else ""
        raise ConfigError(f"{key} must be {what}in {'(' if b.lo_open else '['}{b.lo}, {b.hi}], got {v!r}")
    if not ok_lo:
        raise ConfigError(f"{key} must be {'>' if b.lo_open else '>='} {b.lo}, got {v!r}")
    raise ConfigError(f"{key} must be <= {b.hi}, got {v!r}")


def _check_range(key: str, r: tuple[float, float], b: Bound) -> None:
    _range(key, r, lo=b.lo, hi=b.hi)
    if b.lo_open and r[0] <= b.lo:
        raise ConfigError(f"{key} must be > {b.lo}, got {list(r)}")


def _check_section(name: str, section: Any) -> None:
    """Every number of a config section: finite, within ``BOUNDS`` (a ``[min, max]`` pair: min <= max too)."""
    for f in dataclasses.fields(section):
        key, v = f"{name}.{f.name}", getattr(section, f.name)
        if v is None or isinstance(v, bool | str):
            continue
        values = v if isinstance(v, tuple) else (v,)
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in values):
            continue
        bad = [x for x in values if not math.isfinite(x)]
        if bad:
            raise ConfigError(f"{key} must be a finite number, got {v!r}")
        b = BOUNDS.get(key)
        if b is None:
            continue  # _ELSEWHERE
        if isinstance(v, tuple):
            _check_range(key, v, b)
        else:
            _check_number(key, v, b)


@dataclass
class CameraConfig:
    width: int = 640  # image width, pixels
    height: int = 480  # image height, pixels
    fx: float = 572.4  # LineMOD/YCB-like intrinsics for 640x480 (~58 degrees horizontal field of view)
    fy: float = 573.6  # vertical focal length, pixels (fx: horizontal)
    cx: float | None = None  # None: centred, (W - 1) / 2 under generator.core.conventions' pixel convention
    cy: float | None = None  # None: centred, (H - 1) / 2 (as cx)
    distance_m: tuple[float, float] = (0.45, 0.9)  # camera to look-at target
    elevation_deg: tuple[float, float] = (30.0, 85.0)  # above the floor plane, degrees (90: straight down)
    target_jitter_m: float = 0.05  # look-at target: the objects' centroid shifted by up to this (z by 0.3 of it)
    min_objects_in_view: int = 2  # views are resampled until this many object centres are in the image, unoccluded
    # by the walls (or all of them, in scenes with fewer objects)


@dataclass
class SceneConfig:
    scenes_per_shard: int = 5  # scenes (object piles) per shard
    views_per_scene: int = 5  # camera views rendered per scene
    objects_per_scene: tuple[int, int] = (3, 8)  # inclusive range
    box_size_m: tuple[float, float] = (0.5, 0.8)  # floor side length range (square floor)
    box_height_m: float = 0.25  # wall height of the box
    walls_visible: bool = True  # false: only the floor is rendered (physics always has walls)
    placement: str = "physics"  # physics (PyBullet drop + settle) | floor (random non-overlapping rest poses)


@dataclass
class MaterialConfig:
    p_texture: float = 0.5  # object gets a random image texture from the pool
    p_mesh_texture: float = 0.3  # object keeps its own texture (if the mesh has one)
    roughness: tuple[float, float] = (0.1, 0.9)  # object surfaces' BSDF roughness range
    p_metallic: float = 0.15  # object gets a metallic surface
    specular: tuple[float, float] = (0.2, 0.8)  # object surfaces' specular (IOR level) range
    p_wall_hdri: float = 0.3  # walls textured with an environment-map image instead of a pool texture
    # PBR texture sets (``generator.assets.pbr``: base colour + roughness + normal/height maps). The walls that did
    # not get an HDRI image get a PBR set with p_wall_pbr, the floor with p_floor_pbr, an object (not keeping its own
    # texture) with p_object_pbr. FS6D puts "physically-based rendering material from the HDRI Haven" on the box's
    # walls (the `paper` preset: 1.0 for walls and floor); the paper gives no shares, and says nothing of the floor
    # or of PBR sets on objects ("random material and texture"): these defaults are ours.
    p_wall_pbr: float = 0.5  # a wall without an HDRI image gets a PBR texture set
    p_floor_pbr: float = 0.5  # the floor gets a PBR texture set
    p_object_pbr: float = 0.0  # an object (not keeping its own texture) gets a PBR texture set
    pbr_tile_m: tuple[float, float] = (0.25, 1.0)  # side of one PBR texture tile on the walls and floor, metres
    normal_strength: tuple[float, float] = (0.5, 1.0)  # a PBR set's normal map (Blender's Normal Map strength)
    # A textured surface without a normal or height map gets a bump from its base colour's luminance with p_bump,
    # of bump_strength (Blender's Bump strength; the paper is silent on both).
    p_bump: float = 0.5
    bump_strength: tuple[float, float] = (0.1, 0.5)  # that bump's strength range (Blender's Bump node)


@dataclass
class LightingConfig:
    extra_lights: tuple[int, int] = (0, 3)  # point/area lights beside the environment light, inclusive range
    temperature_k: tuple[float, float] = (2500.0, 8000.0)  # lights' colour temperature range, kelvin
    # Blender watts. Lights sit 0.9-1.8 m above the floor; above ~60 W the floor saturates under the sRGB curve
    # (measured on tiny renders), so the range stays below that while still casting visible shadows.
    strength_w: tuple[float, float] = (5.0, 50.0)
    world_strength: tuple[float, float] = (0.25, 1.0)  # environment map (HDRI) strength range
    area_light_fraction: float = 0.5  # probability that an extra light is an area light (else a point light)


@dataclass
class RenderConfig:
    renderer: str = "blender"  # blender | fake (numpy rasteriser, for tests)
    samples: int = 16  # Cycles samples per pixel (at most)
    adaptive_threshold: float = 0.05  # Cycles adaptive sampling noise threshold (0: off)
    denoise: bool = True  # denoise the RGB (Cycles' denoiser)
    # CPU | GPU (OptiX, then CUDA, HIP, Metal, oneAPI: blender_scenes.devices) | one backend; any case. A GPU
    # request without a GPU renders on the CPU and prints one line; the manifest's software names the device.
    device: str = "CPU"
    max_bounces: int = 4  # Cycles light path bounces
    # Cycles' Blackman-Harris pixel filter width for the RGB (px): 1.5 (Blender's default) gives anti-aliased,
    # camera-like edges; 0 point-samples (every RGB sample through the pixel centre). Depth, instance, UV and normal
    # are exact pixel-centre values either way (the renderer's aux layer, rendered in its own call when > 0.01).
    filter_width: float = 1.5
    # A worker in which no scene finished for this long (a hung Blender, a deadlocked native call) exits so that
    # its shard is retried (``executors.ShardClaim.start_heartbeat``); a 640x480 scene takes ~1-2 min on 2 cores.
    scene_timeout_s: float = 1800.0


@dataclass
class AssetConfig:
    meshes: str = "default"  # default | shapenet:/path | folder:/path | /path
    hdris: str | None = None  # folder of .exr/.hdr; None: procedural
    textures: str | None = None  # folder of images; None: scikit-image/scikit-learn photographs + procedural
    pbr_textures: str | None = None  # folder of PBR texture sets (ambientCG / Poly Haven layout); None: procedural
    max_objects: int = 100  # objects in the library: a seeded sample, every category before any repeats
    # The mesh source a preset is meant for: "shapenet" (the paper preset: ShapeNet6D renders ShapeNetCore) makes
    # `render` with the embedded library say that it is not ShapeNet and how to point it at ShapeNetCore.
    meant_for: str | None = None
    cache: str = "data/cache"  # folder of prepared meshes and downloads
    num_hdris: int = 16  # environment maps in the pool
    min_diameter_m: float = 0.05  # object sizes (scale table) are drawn in [min_diameter_m, max_diameter_m]
    max_diameter_m: float = 0.30  # (see min_diameter_m)
    # How raw units become metres: table (the category's diameter, CATEGORY_DIAMETER_M, else uniform in
    # [min_diameter_m, max_diameter_m]) | keep (raw units are metres) | auto (metres or millimetres, detected: BOP
    # models are mm) | null: the source's default (folder: auto; ShapeNet and the embedded library: table).
    scale: str | None = None
    # The stored mesh's frame, which every pose refers to: canonical (centred at its bounding-box centre) | source
    # (the mesh's own origin and axes, in metres: T_cam_obj refers to the user's model) | null: the source's default
    # (folder: source; ShapeNet and the embedded library: canonical).
    frame: str | None = None
    size_jitter: float = 0.1  # table sizes vary by +- this fraction per object (every mug 12 cm +- 10 %)
    collision: str = "vhacd"  # vhacd (convex decomposition, cached) | hull (one convex hull: fast, coarser)
    max_faces: int = 100_000  # larger meshes are decimated
    prepare_timeout_s: float = 120.0  # one mesh's preparation deadline: past it the mesh is rejected as 'timeout'
    vhacd_timeout_s: float = 60.0  # one V-HACD run's deadline: past it the collision shape is the convex hull


@dataclass
class OutputConfig:
    """How shards are stored (``docs/FORMAT.md``): the shard format version new shards are written in (2: the
    compact frame encoding; 1: the first one, still read) and whether frames keep the ``normal`` image."""

    format_version: int = 2  # shard format version of new shards: 2 (compact frames) | 1
    normals: bool = False  # frames keep the normal image


@dataclass
class SensorConfig:
    """A simulated depth sensor (``generator.core.sensor``, ``docs/assets.md`` "Sensor depth"): with ``model``
    kinect | xtion every frame also gets a ``depth_sensor`` image (the exact ``depth`` stays), drawn from the frame's
    own seeded stream. ``none`` (the default) writes nothing more. The other keys override the model's published
    parameters (``generator.core.sensor.SensorParams``); null keeps the model's value. While the whole section is at
    its defaults it is left out of the config hash, so datasets rendered before it existed still resume."""

    model: str = "none"  # none | kinect | xtion ("stereo" is refused: generator.core.sensor.STEREO_REFUSED)
    axial_base_m: float | None = None  # sigma_z = base + quad (z - ref)^2 (+ angle term), m; null: the model's
    axial_quad_m: float | None = None  # its quadratic coefficient, per m^2; null: the model's
    axial_ref_m: float | None = None  # its reference depth, m; null: the model's
    axial_angle_m: float | None = None  # its grazing-angle term (above 60 deg); null: the model's
    lateral_base_px: float | None = None  # sigma_L = base + angle * theta / (pi/2 - theta), px; null: the model's
    lateral_angle_px: float | None = None  # its angle coefficient, px; null: the model's
    baseline_m: float | None = None  # projector to IR camera baseline, m; null: the model's
    focal_px: float | None = None  # the IR camera's focal length at 640x480, for disparity; null: the model's
    disparity_step_px: float | None = None  # disparity quantisation step, px (0: none); null: the model's
    max_angle_deg: float | None = None  # grazing angle beyond which no depth is returned; null: the model's
    edge_band_px: float | None = None  # dropout band on the far side of depth steps, px; null: the model's
    edge_step_m: float | None = None  # smallest depth step with such a band, m; null: the model's
    projector_shadow: bool | None = None  # pixels the projector cannot see get no depth; null: the model's
    min_depth_m: float | None = None  # operating range, near end, m; null: the model's
    max_depth_m: float | None = None  # operating range, far end, m; null: the model's
    p_dark_dropout: float | None = None  # probability that a dark pixel gets no depth; null: the model's
    dark_luminance: float | None = None  # luminance below which a pixel is dark; null: the model's

    def overrides(self) -> dict[str, Any]:
        """The parameters given (not null), for ``generator.core.sensor.resolve_params``."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name != "model" and getattr(self, f.name) is not None}


@dataclass(frozen=True)
class PhysicsConfig:
    """Settings of the physics stage (SI units): the config's ``physics`` section, used by ``generator.physics``.
    The defaults are chosen so piles settle quickly without sticking, jitter or tunnelling; measured on 5-10
    objects of 5-15 cm (see ``tests/test_physics.py``).

    Integration
        ``timestep_s`` = 1/240 s is PyBullet's default step and the unit of the rest counter; ``substeps`` = 4
        splits it into 1/960 s solver steps. Bullet detects collisions discretely and its CCD does not help mesh
        shapes (measured: a swept-sphere radius did not stop a plate), so the small step is what keeps thin parts
        from passing through each other. Measured with two 2 mm convex plates: at 2 m/s (a 0.2 m fall) one substep
        lets 13/13 drops through, two substeps 0/13; at 3 m/s (a 0.45 m fall) two substeps still let 10/13 through,
        four 0/13. Four substeps cost ~1.5x two (0.35 s vs 0.23 s per 10-object scene, 2 cores). The floor is an
        infinite half-space and the walls are ``wall_thickness_m`` = 10 cm thick, so those cannot be tunnelled.
        ``solver_iterations`` = 50 is PyBullet's default.

    Contact
        Bullet combines the two bodies' coefficients of a contact: friction and restitution by *product*, rolling and
        spinning friction as ``r_a f_b + r_b f_a``. All values below are per body and the floor and walls get the same
        ones, so the effective friction is ``lateral_friction**2`` (0.8**2 = 0.64, a dry wood/plastic value: objects
        stop sliding instead of creeping across the floor). ``restitution`` 0.1 gives 0.01 per contact: objects barely
        bounce, so none hops over a wall and piles do not keep hopping (settling was not sensitive to it: 0.6 per body
        also settled every test scene). ``rolling_friction`` / ``spinning_friction`` 0.002 (an effective lever arm of
        2 * 0.002 * 0.8 ~ 3 mm) stop spheres and cylinders rolling and spinning: measured on six 8-object piles of
        boxes, spheres and cylinders, they rest after 1.0-1.8 s of simulated time; without them after 2.7-3.8 s, and
        3 of the 6 hit the 4 s cap and were redone. Much larger values stop round objects on
        slopes unnaturally. ``collision_margin_m``: Bullet inflates every convex shape by a margin; PyBullet's default
        of 1 mm makes objects float 1 mm above the floor and 2 mm apart. 0.2 mm leaves the lowest vertex of a resting
        object 0.18 mm above the floor (measured) while keeping a positive margin, which the Bullet manual advises
        for the reliability of its convex-convex (GJK) tests. ``contact_processing_threshold_m`` None keeps Bullet's
        default of processing every contact point in the manifold, including speculative ones that have not closed
        yet (0 would process only penetrating ones; on the test piles that made no measurable difference, so the
        default stays and the knob exists for meshes that jitter).

    Damping
        ``linear_damping`` 0.04 (PyBullet's default) and ``angular_damping`` 0.1 (fractions of velocity lost per
        second, negligible during a 0.3 s fall) drain the residual energy of a pile's micro-oscillations; the
        free-fall test sets both to 0. Measured: after the rest test passes, 2 s more simulation moves no object by
        more than 0.13 mm / 0.11 degrees.

    Rest and failure detection
        An object is at rest when ``|v| < rest_lin_vel_mps`` and ``|w| < rest_ang_vel_radps`` for ``rest_steps``
        consecutive steps (0.1 s: longer than a bounce's turning point, so an object at the top of a hop is not
        taken as resting), or when it jitters in place: its centre of mass stays within ``rest_drift_m`` and its
        orientation within ``rest_drift_rad`` of where they were ``rest_drift_steps`` steps (0.5 s) ago. The second
        test exists because a compound (V-HACD) object can settle into a contact limit cycle: measured on a
        random_urdfs blob, speed 1.3-3.5 mm/s and spin 0.02-0.13 rad/s with a 9-step period for 4 s while its pose
        stayed put, which the velocity test alone never accepts (the scene ran into the time cap and was redone).
        The simulation stops when every object is at rest, or after ``max_sim_time_s``.
        An object *explodes* when its speed exceeds ``explode_lin_vel_mps`` (a 0.5 m drop reaches 3 m/s; 10 m/s
        only comes from a solver blow-up, e.g. deep initial interpenetration) or ``explode_ang_vel_radps``, or its
        pose becomes non-finite. It *leaves the box* when its centre of mass is more than ``leave_tolerance_m``
        outside the inner footprint, below the floor, or above ``ceiling_margin_m`` over the highest drop point.

    Retries
        A failed attempt is rerun from freshly sampled drop poses (``sample_drop_poses`` with the caller's rng), up
        to ``max_drop_attempts`` simulations. An object that failed in ``max_object_failures`` attempts is removed
        from the scene and recorded in ``SettleResult.dropped``; on the last attempt failing objects are removed as
        they fail and the rest simulate on. With ``drop_unsettled`` objects still moving at the last attempt's time
        cap are removed too (then the others get ``resettle_time_s`` more to settle without them).

    Drop sampling
        Objects start ``drop_height_m`` (lowest point of the bounding sphere above the floor, sampled uniformly) over
        the floor, at least ``drop_gap_m`` from the walls and from each other's bounding spheres; where random
        placement would overlap, an object is lifted until its sphere clears the ones below (stacking).
    """

    gravity_mps2: float = 9.81  # gravity, m/s^2
    timestep_s: float = 1.0 / 240.0  # simulation step (PyBullet's default 1/240 s; the rest counter's unit)
    substeps: int = 4  # solver substeps per step (thin parts do not tunnel)
    solver_iterations: int = 50  # constraint solver iterations (PyBullet's default)
    max_sim_time_s: float = 4.0  # simulated time cap of one drop attempt
    rest_lin_vel_mps: float = 0.005  # at rest: speed below this ...
    rest_ang_vel_radps: float = 0.05  # ... and spin below this ...
    rest_steps: int = 24  # ... for this many consecutive steps
    rest_drift_m: float = 0.0005  # or at rest: centre within this of where it was rest_drift_steps ago ...
    rest_drift_rad: float = 0.01  # ... and orientation within this
    rest_drift_steps: int = 120  # the drift test's window, steps
    lateral_friction: float = 0.8  # per body; the contact's is its square
    rolling_friction: float = 0.002  # per body: stops spheres and cylinders rolling
    spinning_friction: float = 0.002  # per body: stops objects spinning in place
    restitution: float = 0.1  # per body (the contact's: the product): objects barely bounce
    linear_damping: float = 0.04  # fraction of linear velocity lost per second
    angular_damping: float = 0.1  # fraction of angular velocity lost per second
    collision_margin_m: float = 0.0002  # Bullet's convex margin (its default 1 mm makes objects float)
    contact_processing_threshold_m: float | None = None  # None: Bullet's default (process all contacts)
    wall_thickness_m: float = 0.1  # box walls' thickness (cannot be tunnelled)
    max_drop_attempts: int = 3  # simulations of a scene before failing objects are removed
    max_object_failures: int = 2  # attempts an object may fail before it is removed
    drop_unsettled: bool = True  # remove objects still moving at the last attempt's time cap
    resettle_time_s: float = 1.0  # more simulated time for the others after such a removal
    drop_height_m: tuple[float, float] = (0.02, 0.25)  # start height: the bounding sphere's lowest point over the floor
    drop_gap_m: float = 0.01  # start gap to the walls and between bounding spheres
    explode_lin_vel_mps: float = 10.0  # an object faster than this exploded (solver blow-up)
    explode_ang_vel_radps: float = 300.0  # an object spinning faster than this exploded
    leave_tolerance_m: float = 0.02  # an object whose centre is this far outside the footprint left the box
    ceiling_margin_m: float = 1.0  # ... or this far above the highest drop point

    def __post_init__(self) -> None:
        _check_section("physics", self)  # also when built in code (tests, tools), not only when loaded


@dataclass
class GeneratorConfig(typed_config.ConfigRoot):
    seed: int = 0
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    materials: MaterialConfig = field(default_factory=MaterialConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    assets: AssetConfig = field(default_factory=AssetConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def hashed_dict(self) -> dict[str, Any]:
        """What the hash covers: ``to_dict()`` without the ``sensor`` section while it is at its defaults (it came
        after datasets existed; leaving it out keeps their hash, so they resume)."""
        d = self.to_dict()
        if self.sensor == SensorConfig():
            d.pop("sensor")
        return d

    def check_section(self, name: str, section: Any) -> None:
        _check_section(name, section)  # every section's numbers against BOUNDS

    def validate(self) -> GeneratorConfig:
        """Check every value (``BOUNDS``, choices, cross-field rules); raise ``ConfigError`` naming the key."""
        self.validate_sections()
        c, s, a = self.camera, self.scene, self.assets
        for key, v, size in (("camera.cx", c.cx, c.width), ("camera.cy", c.cy, c.height)):
            if v is not None and not -0.5 <= v <= size - 0.5:
                raise ConfigError(f"{key} must lie in the image, [-0.5, {size - 0.5}] px, got {v!r}")
        _choice("scene.placement", s.placement, ("physics", "floor"))
        _choice("render.renderer", self.render.renderer, ("blender", "fake"))
        _choice("render.device", str(self.render.device).upper(), RENDER_DEVICES)
        _choice("assets.collision", a.collision, ("vhacd", "hull"))
        if a.meant_for is not None:
            _choice("assets.meant_for", a.meant_for, ("shapenet",))
        if a.scale is not None:
            _choice("assets.scale", a.scale, ("table", "keep", "auto"))
        if a.frame is not None:
            _choice("assets.frame", a.frame, ("canonical", "source"))
        _range("assets diameter", (a.min_diameter_m, a.max_diameter_m), lo=1e-3)
        self._validate_sensor()
        for key, v in (("assets.meshes", a.meshes), ("assets.cache", a.cache)):
            if not v.strip():
                raise ConfigError(f"{key} must not be empty")
        return self

    def _validate_sensor(self) -> None:
        from generator.core import sensor

        m = self.sensor.model
        if m == "stereo":
            raise ConfigError(f"sensor.model: {sensor.STEREO_REFUSED}")
        _choice("sensor.model", m, sensor.SENSOR_MODELS)
        if m != "none":
            p = sensor.resolve_params(m, self.sensor.overrides())
            if p.min_depth_m >= p.max_depth_m:
                raise ConfigError(f"sensor.min_depth_m must be < sensor.max_depth_m, got {p.min_depth_m} and "
                                  f"{p.max_depth_m}")


def load_config(name_or_file: str = "default", overrides: list[str] | None = None) -> GeneratorConfig:
    """Resolve a preset name or JSON file (with ``base`` chains) plus ``key=value`` overrides; validate."""
    return config_from_dict(_LOADER.resolve(name_or_file, overrides))


def config_from_dict(d: dict[str, Any]) -> GeneratorConfig:
    return _LOADER.build(GeneratorConfig, d).validate()
