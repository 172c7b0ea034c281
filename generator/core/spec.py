"""Scene specification: the plain, serialisable description of one scene, and the renderer contract.

A ``SceneSpec`` is produced by pure code from ``(config, rng)`` (``generator.core.scene``), physics fills in the rest
poses (``generator.physics``), and a renderer (``blender_scenes.BlenderRenderer`` or
``generator.testing.fake_renderer.FakeRenderer``) turns it into arrays. It holds only numbers, strings and numpy arrays,
round-trips through JSON (``to_dict`` / ``from_dict``) and never refers to Blender or PyBullet state.

Frames and units follow ``generator.core.conventions``: metres, world z up with the box floor at z = 0, OpenCV cameras,
``T_world_obj`` maps canonical-mesh points to world points.

Renderer contract
-----------------
``render(spec: SceneSpec) -> dict[str, np.ndarray]`` with V = ``len(spec.camera.T_world_cam)`` views, H x W =
``spec.camera.height`` x ``spec.camera.width`` and I = ``len(spec.objects)`` instances:

==================  ==================  ========  ===========================================================
key                 shape               dtype     meaning
==================  ==================  ========  ===========================================================
``rgb``             (V, H, W, 3)        uint8     display-referred sRGB colour
``depth``           (V, H, W)           float32   planar z in metres (camera frame), 0 where nothing is hit
``instance``        (V, H, W)           uint16    ``ObjectInstance.inst_id`` of the visible surface, 0 = none
``uv``              (V, H, W, 2)        float32   the visible object surface's texture coordinates (u, v) in
                                                  the canonical mesh's UV map, 0 off objects
``normal``          (V, H, W, 3)        float32   unit surface normal in the camera frame, 0 where no surface
``px_count_all``    (V, I)              int32     pixels instance i would cover if nothing occluded it
==================  ==================  ========  ===========================================================

The box walls and floor are part of the scene (they have depth and normals) but have instance id 0.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

SPEC_VERSION = 1


@dataclass
class MaterialSpec:
    """A principled-BSDF material. ``kind``: ``"color"`` (base_color only), ``"texture"`` (image ``texture`` mapped
    through the mesh's UV map, tinted by nothing) or ``"mesh"`` (the source mesh's own texture, if any)."""

    kind: str = "color"
    base_color: tuple[float, float, float] = (0.8, 0.8, 0.8)  # linear RGB in [0, 1]
    roughness: float = 0.5
    metallic: float = 0.0
    specular: float = 0.5  # IOR level of Blender's principled BSDF
    texture: str | None = None  # absolute path of an image file (PNG/JPG/EXR)
    # PBR maps (``generator.assets.pbr``), looked up through the same UVs as ``texture``; shading only: the aux
    # passes (depth, instance, UV, normal) never see them.
    roughness_map: str | None = None  # greyscale image replacing ``roughness``
    metallic_map: str | None = None  # greyscale image replacing ``metallic``
    normal_map: str | None = None  # tangent-space normal map
    normal_convention: str = "gl"  # gl (OpenGL: green = +v) | dx (DirectX: green = -v, flipped when rendered)
    normal_strength: float = 1.0
    height_map: str | None = None  # bump height image used when there is no normal map
    bump_strength: float = 0.0  # > 0 and no normal map: bump from height_map, else from the base colour's luminance
    uv_scale: tuple[float, float] = (1.0, 1.0)  # texture repeats per UV unit along u and v (every map)


#: The ``MaterialSpec`` fields that name files (asset references in ``scenes.json``).
MATERIAL_FILE_FIELDS = ("texture", "roughness_map", "metallic_map", "normal_map", "height_map")


@dataclass
class ObjectInstance:
    """One object placed in the scene. ``inst_id`` is its value in the instance mask (1..255+, unique per scene)."""

    inst_id: int
    obj_id: int  # id in the dataset's object table (dataset.json)
    mesh_path: str  # canonical mesh (metres, object frame), what every pose refers to
    T_world_obj: np.ndarray  # (4, 4) float64: drop pose before physics, rest pose after
    material: MaterialSpec = field(default_factory=MaterialSpec)
    collision_path: str | None = None  # convex decomposition for physics (OBJ with one part per shape), if cached
    mass_kg: float = 0.2


@dataclass
class BoxSpec:
    """The open box the objects fall into: inner size (x, y) of the floor and wall height z, in metres."""

    size: tuple[float, float, float] = (0.6, 0.6, 0.3)
    wall_material: MaterialSpec = field(default_factory=MaterialSpec)
    floor_material: MaterialSpec = field(default_factory=MaterialSpec)
    walls_visible: bool = True  # False: only the floor is rendered (physics always has walls)


@dataclass
class WorldSpec:
    """Environment lighting: an equirectangular HDRI (or a uniform colour when ``hdri`` is None)."""

    hdri: str | None = None
    rotation_z: float = 0.0  # radians, about world z
    strength: float = 1.0
    color: tuple[float, float, float] = (0.05, 0.05, 0.05)  # used when hdri is None


@dataclass
class LightSpec:
    """An extra light. ``kind``: ``"point"`` or ``"area"`` (square, facing ``direction``)."""

    kind: str = "point"
    position: tuple[float, float, float] = (0.0, 0.0, 1.0)
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)  # linear RGB (from a colour temperature)
    strength_w: float = 50.0
    size_m: float = 0.1


@dataclass
class CameraSpec:
    """Pinhole camera shared by all views of a scene. ``K`` uses ``generator.core.conventions``' pixel convention."""

    K: np.ndarray  # (3, 3) float64
    width: int
    height: int
    T_world_cam: np.ndarray  # (V, 4, 4) float64, OpenCV camera poses
    clip_near: float = 0.01
    clip_far: float = 20.0


@dataclass
class RenderSettings:
    """Every Cycles setting of a scene: the one route from the config's ``render`` section to the renderer
    (``from_config``). A new setting is a field here and in ``generator.config.RenderConfig`` (same name) and what
    the renderer does with it; nothing in between changes."""

    samples: int = 16
    adaptive_threshold: float = 0.05
    denoise: bool = True
    device: str = "CPU"  # generator.config.RENDER_DEVICES: CPU | GPU (the first backend found) | CUDA | OPTIX | ...
    max_bounces: int = 4
    seed: int = 0  # Cycles' own seed, derived from the scene seed
    # The RGB's pixel filter width (px); 0: point-sampled (specs recorded before the field came had the config's 1.5)
    filter_width: float = 1.5

    @classmethod
    def from_config(cls, section: Any, seed: int) -> RenderSettings:
        """The settings of a scene with Cycles seed ``seed``: every other field from the config section of the same
        name (``GeneratorConfig.render``)."""
        return cls(seed=int(seed), **{f.name: getattr(section, f.name) for f in dataclasses.fields(cls)
                                      if f.name != "seed"})


@dataclass
class SceneSpec:
    scene_id: int  # global scene index in the dataset
    seed: int  # the seed the spec was sampled from
    objects: list[ObjectInstance]
    box: BoxSpec
    world: WorldSpec
    lights: list[LightSpec]
    camera: CameraSpec
    render: RenderSettings = field(default_factory=RenderSettings)

    @property
    def num_views(self) -> int:
        return int(np.asarray(self.camera.T_world_cam).shape[0])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (numpy arrays become nested lists)."""
        return {"spec_version": SPEC_VERSION, **_to_jsonable(dataclasses.asdict(self))}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SceneSpec:
        if d.get("spec_version") != SPEC_VERSION:
            raise ValueError(f"unsupported scene spec version {d.get('spec_version')!r} (expected {SPEC_VERSION})")
        objs = [
            ObjectInstance(
                inst_id=int(o["inst_id"]),
                obj_id=int(o["obj_id"]),
                mesh_path=o["mesh_path"],
                T_world_obj=np.asarray(o["T_world_obj"], dtype=np.float64),
                material=_material(o["material"]),
                collision_path=o.get("collision_path"),
                mass_kg=float(o.get("mass_kg", 0.2)),
            )
            for o in d["objects"]
        ]
        b = d["box"]
        box = BoxSpec(
            size=tuple(b["size"]),
            wall_material=_material(b["wall_material"]),
            floor_material=_material(b["floor_material"]),
            walls_visible=bool(b.get("walls_visible", True)),
        )
        w = d["world"]
        world = WorldSpec(hdri=w["hdri"], rotation_z=w["rotation_z"], strength=w["strength"], color=tuple(w["color"]))
        lights = [
            LightSpec(
                kind=lt["kind"],
                position=tuple(lt["position"]),
                direction=tuple(lt["direction"]),
                color=tuple(lt["color"]),
                strength_w=lt["strength_w"],
                size_m=lt["size_m"],
            )
            for lt in d["lights"]
        ]
        c = d["camera"]
        cam = CameraSpec(
            K=np.asarray(c["K"], dtype=np.float64),
            width=int(c["width"]),
            height=int(c["height"]),
            T_world_cam=np.asarray(c["T_world_cam"], dtype=np.float64).reshape(-1, 4, 4),
            clip_near=c["clip_near"],
            clip_far=c["clip_far"],
        )
        render = RenderSettings(**d["render"])
        return SceneSpec(scene_id=int(d["scene_id"]), seed=int(d["seed"]), objects=objs, box=box, world=world,
                         lights=lights, camera=cam, render=render)


def _material(m: dict[str, Any]) -> MaterialSpec:
    return MaterialSpec(
        kind=m["kind"],
        base_color=tuple(m["base_color"]),
        roughness=m["roughness"],
        metallic=m["metallic"],
        specular=m["specular"],
        texture=m["texture"],
        # Fields added with PBR materials: specs written before them are plain Principled BSDFs.
        roughness_map=m.get("roughness_map"),
        metallic_map=m.get("metallic_map"),
        normal_map=m.get("normal_map"),
        normal_convention=m.get("normal_convention", "gl"),
        normal_strength=float(m.get("normal_strength", 1.0)),
        height_map=m.get("height_map"),
        bump_strength=float(m.get("bump_strength", 0.0)),
        uv_scale=tuple(float(x) for x in m.get("uv_scale", (1.0, 1.0))),
    )


def _to_jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


# ------------------------------------------------------------------------------------------------------ renderer
class Renderer(Protocol):
    """What the pipeline needs of a renderer (``blender_scenes.BlenderRenderer``, ``generator.testing.fake_renderer``).

    ``render(spec)`` returns, for the V cameras and I objects of a finished spec, the arrays of the module
    docstring's table (``empty_render_output`` allocates them): ``rgb`` (V, H, W, 3) uint8 (display sRGB),
    ``depth`` (V, H, W) float32 planar metres (0: no surface), ``instance`` (V, H, W) uint16 (``inst_id``, 0:
    background), ``uv`` (V, H, W, 2) float32, ``normal`` (V, H, W, 3) float32 (camera frame), ``px_count_all``
    (V, I) int32 (pixels each object covers rendered alone). ``last_timings`` holds the seconds
    of the last ``render`` by stage, ``versions()`` the software that rendered (for the manifest), ``close()``
    frees everything (the process may go on)."""

    last_timings: dict[str, float]

    def render(self, spec: SceneSpec) -> dict[str, np.ndarray]: ...

    def versions(self) -> dict[str, str]: ...

    def close(self) -> None: ...


def empty_render_output(num_views: int, height: int, width: int, num_objects: int) -> dict[str, np.ndarray]:
    """The zero-filled arrays a ``Renderer.render`` returns (the module docstring's table), for the renderer to fill."""
    V, H, W = num_views, height, width
    return {
        "rgb": np.zeros((V, H, W, 3), np.uint8),
        "depth": np.zeros((V, H, W), np.float32),
        "instance": np.zeros((V, H, W), np.uint16),
        "uv": np.zeros((V, H, W, 2), np.float32),
        "normal": np.zeros((V, H, W, 3), np.float32),
        "px_count_all": np.zeros((V, num_objects), np.int32),
    }


#: ``make_renderer(cfg) -> Renderer``: how executors get a renderer without knowing which (picklable: it travels to
#: spawned workers and Ray tasks). The command line's is ``generator.cli.make_renderer``.
RendererFactory = Callable[[Any], Renderer]
