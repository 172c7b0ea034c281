"""Typed render configuration: presets (``generator/configs/*.json``) + a JSON file + ``--set`` overrides.

A config file is JSON: ``{"base": "tiny", "camera": {"width": 128}}`` starts from the ``tiny`` preset and overrides
one value. Unknown keys, wrong types and out-of-range values are rejected with a message that names the key.
The resolved config is saved in ``dataset.json`` with its hash; a dataset folder only accepts shards rendered
with the same config hash (so resuming can never mix two configs).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import typed_config

PRESET_DIR = Path(__file__).parent / "configs"


class ConfigError(typed_config.ConfigError):
    """A config value is unknown, of the wrong type or out of range. The message names the key."""


# The render config's rules (``generator.typed_config``): a nested section is laid over its defaults, ``physics`` is
# a free-form dict merged one level deep, relative paths are relative to the working directory, no close-match hint;
# a top-level "comment" explains a preset and is dropped.
_LOADER = typed_config.ConfigLoader(
    PRESET_DIR,
    ConfigError,
    override_form="key.sub=value",
    unknown_where=" in {prefix}",
    close_match_hint=False,
    resolve_paths=False,
    shallow_merge_keys=frozenset({"physics"}),
    overlay_defaults=True,
)
# The shared machinery under this module's names.
_pos, _range, _choice = _LOADER.check_positive, _LOADER.check_range, _LOADER.check_choice
_build, _deep_merge = _LOADER.build, _LOADER.merge
preset_names, parse_override = _LOADER.preset_names, _LOADER.parse_override


@dataclass
class CameraConfig:
    width: int = 640
    height: int = 480
    fx: float = 572.4  # LineMOD/YCB-like intrinsics for 640x480 (~58 degrees horizontal field of view)
    fy: float = 573.6
    cx: float | None = None  # None: centred, (W - 1) / 2 under generator.conventions' pixel convention
    cy: float | None = None
    distance_m: tuple[float, float] = (0.45, 0.9)  # camera to look-at target
    elevation_deg: tuple[float, float] = (30.0, 85.0)
    target_jitter_m: float = 0.05
    min_objects_in_view: int = 2  # views are resampled until this many object centres are in the image, unoccluded
    # by the walls (or all of them, in scenes with fewer objects)


@dataclass
class SceneConfig:
    scenes_per_shard: int = 5
    views_per_scene: int = 5
    objects_per_scene: tuple[int, int] = (3, 8)  # inclusive range
    box_size_m: tuple[float, float] = (0.5, 0.8)  # floor side length range (square floor)
    box_height_m: float = 0.25
    walls_visible: bool = True
    placement: str = "physics"  # physics (PyBullet drop + settle) | floor (random non-overlapping rest poses)


@dataclass
class MaterialConfig:
    p_texture: float = 0.5  # object gets a random image texture from the pool
    p_mesh_texture: float = 0.3  # object keeps its own texture (if the mesh has one)
    roughness: tuple[float, float] = (0.1, 0.9)
    p_metallic: float = 0.15
    specular: tuple[float, float] = (0.2, 0.8)
    p_wall_hdri: float = 0.3  # walls textured with an environment-map image instead of a pool texture


@dataclass
class LightingConfig:
    extra_lights: tuple[int, int] = (0, 3)
    temperature_k: tuple[float, float] = (2500.0, 8000.0)
    # Blender watts. Lights sit 0.9-1.8 m above the floor; above ~60 W the floor saturates under the sRGB curve
    # (measured on tiny renders), so the range stays below that while still casting visible shadows.
    strength_w: tuple[float, float] = (5.0, 50.0)
    world_strength: tuple[float, float] = (0.25, 1.0)
    area_light_fraction: float = 0.5


@dataclass
class RenderConfig:
    renderer: str = "blender"  # blender | fake (numpy rasteriser, for tests)
    samples: int = 16
    adaptive_threshold: float = 0.05
    denoise: bool = True
    device: str = "CPU"  # CPU | CUDA | OPTIX
    max_bounces: int = 4


@dataclass
class AssetConfig:
    meshes: str = "default"  # default | shapenet:/path | folder:/path | /path
    hdris: str | None = None  # folder of .exr/.hdr; None: procedural
    textures: str | None = None  # folder of images; None: scikit-image/scikit-learn photographs + procedural
    max_objects: int = 100  # objects in the dataset's library (the embedded default mixes all its kinds)
    cache: str = "data/cache"
    num_hdris: int = 16
    min_diameter_m: float = 0.05
    max_diameter_m: float = 0.30
    collision: str = "vhacd"  # vhacd (convex decomposition, cached) | hull (one convex hull: fast, coarser)
    max_faces: int = 100_000  # larger meshes are decimated
    prepare_timeout_s: float = 120.0  # one mesh's preparation deadline: past it the mesh is rejected as 'timeout'
    vhacd_timeout_s: float = 60.0  # one V-HACD run's deadline: past it the collision shape is the convex hull


@dataclass
class GeneratorConfig(typed_config.ConfigRoot):
    seed: int = 0
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    materials: MaterialConfig = field(default_factory=MaterialConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    assets: AssetConfig = field(default_factory=AssetConfig)
    physics: dict[str, Any] = field(default_factory=dict)  # overrides of generator.physics.PhysicsConfig

    def validate(self) -> GeneratorConfig:
        c, s = self.camera, self.scene
        _pos("camera.width", c.width)
        _pos("camera.height", c.height)
        _pos("camera.fx", c.fx)
        _pos("camera.fy", c.fy)
        _range("camera.distance_m", c.distance_m, lo=0.05)
        _range("camera.elevation_deg", c.elevation_deg, lo=-90, hi=90)
        _pos("scene.scenes_per_shard", s.scenes_per_shard)
        _pos("scene.views_per_scene", s.views_per_scene)
        _range("scene.objects_per_scene", s.objects_per_scene, lo=1, hi=250)
        _range("scene.box_size_m", s.box_size_m, lo=0.05)
        _pos("scene.box_height_m", s.box_height_m)
        _choice("scene.placement", s.placement, ("physics", "floor"))
        _choice("render.renderer", self.render.renderer, ("blender", "fake"))
        _choice("render.device", self.render.device, ("CPU", "CUDA", "OPTIX"))
        _pos("render.samples", self.render.samples)
        for name in ("p_texture", "p_mesh_texture", "p_metallic", "p_wall_hdri"):
            v = getattr(self.materials, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"materials.{name} must be a probability in [0, 1], got {v}")
        _range("lighting.extra_lights", self.lighting.extra_lights, lo=0)
        _pos("assets.max_objects", self.assets.max_objects)
        _choice("assets.collision", self.assets.collision, ("vhacd", "hull"))
        _pos("assets.max_faces", self.assets.max_faces)
        _pos("assets.prepare_timeout_s", self.assets.prepare_timeout_s)
        _pos("assets.vhacd_timeout_s", self.assets.vhacd_timeout_s)
        _range("assets diameter", (self.assets.min_diameter_m, self.assets.max_diameter_m), lo=1e-3)
        if s.objects_per_scene[1] > self.assets.max_objects and self.assets.meshes != "default":
            pass  # objects may repeat within a scene; fine
        return self


def load_config(name_or_file: str = "default", overrides: list[str] | None = None) -> GeneratorConfig:
    """Resolve a preset name or JSON file (with ``base`` chains) plus ``key=value`` overrides; validate."""
    return config_from_dict(_LOADER.resolve(name_or_file, overrides))


def config_from_dict(d: dict[str, Any]) -> GeneratorConfig:
    return _build(GeneratorConfig, d).validate()
