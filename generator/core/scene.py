"""Scene sampling: pure functions from ``(config, rng)`` to a ``SceneSpec`` (no Blender, no PyBullet).

Order of a scene (``generator.run.shard``): ``sample_scene`` (objects, materials, box, world, lights, intrinsics)
-> rest poses (``generator.physics.settle`` or ``place_on_floor``) -> ``sample_cameras`` (views aimed at where the
objects came to rest) -> render.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from generator.config import GeneratorConfig
from generator.core.conventions import (
    look_at,
    make_rng,
    make_T,
    project_points,
    random_rotation,
    transform_points,
)
from generator.core.spec import (
    BoxSpec,
    CameraSpec,
    LightSpec,
    MaterialSpec,
    ObjectInstance,
    RenderSettings,
    SceneSpec,
    WorldSpec,
)

__all__ = [
    "DatasetObject",
    "SceneSamplingError",
    "intrinsics",
    "kelvin_to_linear_rgb",
    "mesh_vertices",
    "place_on_floor",
    "random_rotation",
    "sample_cameras",
    "sample_scene",
]


class SceneSamplingError(RuntimeError):
    """The sampler could not satisfy its constraints (e.g. objects do not fit on the floor); resample the scene."""


@dataclass
class DatasetObject:
    """An entry of the dataset's object table. ``mesh_path`` is the canonical mesh every pose refers to."""

    obj_id: int
    name: str
    category: str
    source: str
    mesh_path: str  # absolute path of the canonical OBJ (metres, object frame)
    diameter_m: float
    collision_path: str | None = None
    texture_path: str | None = None
    symmetry: str | None = None


@lru_cache(maxsize=512)
def _mesh_vertices_cached(path: str, mtime: float) -> np.ndarray:
    from generator.core.meshio import load_obj

    V, _, _ = load_obj(path)
    V.setflags(write=False)
    return V


def mesh_vertices(path: str) -> np.ndarray:
    """Vertices (N, 3) of a canonical mesh (cached by path and modification time)."""
    import os

    return _mesh_vertices_cached(str(path), os.path.getmtime(path))


def kelvin_to_linear_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate black-body colour (linear RGB, max channel 1) of a colour temperature in kelvin.

    Tanner Helland's fit of the CIE 1964 black-body curve in sRGB, decoded to linear; adequate for light tints.
    """
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    lin = lin / max(lin.max(), 1e-6)
    return (float(lin[0]), float(lin[1]), float(lin[2]))


def intrinsics(cfg: GeneratorConfig) -> np.ndarray:
    c = cfg.camera
    cx = (c.width - 1) / 2.0 if c.cx is None else c.cx
    cy = (c.height - 1) / 2.0 if c.cy is None else c.cy
    return np.array([[c.fx, 0.0, cx], [0.0, c.fy, cy], [0.0, 0.0, 1.0]])


def _random_color(rng: np.random.Generator) -> tuple[float, float, float]:
    # HSV with moderate saturation/value keeps colours plausible; decode sRGB to linear for the BSDF.
    h, s, v = rng.random(), rng.uniform(0.2, 0.9), rng.uniform(0.25, 0.95)
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return tuple(float(x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4) for x in rgb)


def _material(cfg: GeneratorConfig, rng: np.random.Generator, textures: list[str], own_texture: str | None,
              ) -> MaterialSpec:
    m = cfg.materials
    u = rng.random()
    kind, tex = "color", None
    if own_texture and u < m.p_mesh_texture:
        kind, tex = "mesh", own_texture
    elif textures and u < m.p_mesh_texture + m.p_texture:
        kind, tex = "texture", textures[int(rng.integers(len(textures)))]
    return MaterialSpec(
        kind=kind,
        base_color=_random_color(rng),
        roughness=float(rng.uniform(*m.roughness)),
        metallic=float(rng.random() < m.p_metallic),
        specular=float(rng.uniform(*m.specular)),
        texture=tex,
    )


def _pbr_material(m: MaterialSpec, pbr: Any, rng: np.random.Generator, cfg: GeneratorConfig,
                  uv_scale: tuple[float, float] = (1.0, 1.0)) -> MaterialSpec:
    """``m`` dressed in the PBR set ``pbr`` (``generator.assets.pbr.PBRSet``): its maps replace the base colour,
    roughness and metallic (the scalar values stay as fallbacks); a normal map, else a bump from its height map."""
    out = dataclasses.replace(m, kind="texture", texture=pbr.color, roughness_map=pbr.roughness,
                              metallic_map=pbr.metallic, metallic=0.0 if pbr.metallic is None else m.metallic,
                              uv_scale=uv_scale)
    if pbr.normal:
        out.normal_map, out.normal_convention = pbr.normal, pbr.normal_convention
        out.normal_strength = float(rng.uniform(*cfg.materials.normal_strength))
    elif pbr.height:
        out.height_map, out.bump_strength = pbr.height, float(rng.uniform(*cfg.materials.bump_strength))
    return out


def _dress(m: MaterialSpec, rng: np.random.Generator, cfg: GeneratorConfig, pbr_sets: list[Any], p_pbr: float,
           tile_uv: tuple[float, float] | None = None) -> MaterialSpec:
    """The PBR half of a material, from its own random stream (so that the base draws of ``_material`` keep their
    values): with ``p_pbr`` a PBR set (textures repeating every ``pbr_tile_m`` over a surface of ``tile_uv``
    metres per UV unit), else a textured surface gets a bump from its luminance with ``materials.p_bump``."""
    M = cfg.materials
    if pbr_sets and m.kind != "mesh" and rng.random() < p_pbr:
        pbr = pbr_sets[int(rng.integers(len(pbr_sets)))]
        scale = (1.0, 1.0)
        if tile_uv is not None:
            tile = float(rng.uniform(*M.pbr_tile_m))
            scale = (tile_uv[0] / tile, tile_uv[1] / tile)
        return _pbr_material(m, pbr, rng, cfg, scale)
    if m.texture and rng.random() < M.p_bump:
        return dataclasses.replace(m, bump_strength=float(rng.uniform(*M.bump_strength)))
    return m


def sample_scene(
    cfg: GeneratorConfig,
    objects: list[DatasetObject],
    rng: np.random.Generator,
    *,
    scene_id: int,
    seed: int,
    textures: list[str] | None = None,
    hdris: list[str] | None = None,
    pbr_sets: list[Any] | None = None,
) -> SceneSpec:
    """Sample everything of a scene except rest poses and cameras (placeholders: identity poses, no views).

    ``pbr_sets`` (``generator.assets.pbr.PBRSet``) and bumps are drawn from ``make_rng(seed, "pbr", ...)``, apart
    from ``rng``: every other draw is what it was before PBR materials existed."""
    if not objects:
        raise ValueError("sample_scene: the object library is empty")
    textures = textures or []
    hdris = hdris or []
    pbr_sets = pbr_sets or []
    s = cfg.scene
    n = int(rng.integers(s.objects_per_scene[0], s.objects_per_scene[1] + 1))
    pick = rng.choice(len(objects), size=n, replace=n > len(objects))
    insts = []
    for k, j in enumerate(pick):
        o = objects[int(j)]
        insts.append(
            ObjectInstance(
                inst_id=k + 1,
                obj_id=o.obj_id,
                mesh_path=o.mesh_path,
                T_world_obj=np.eye(4),
                material=_material(cfg, rng, textures, o.texture_path),
                collision_path=o.collision_path,
                # Mass grows with size (constant density is unrealistic for hollow ShapeNet shells; ~d^2 is a
                # compromise that keeps large objects from being pushed around by small ones).
                mass_kg=float(np.clip(8.0 * o.diameter_m**2, 0.02, 2.0)),
            )
        )
    side = float(rng.uniform(*s.box_size_m))
    wall = _material(cfg, rng, textures, None)
    wall_hdri = bool(hdris) and rng.random() < cfg.materials.p_wall_hdri
    if wall_hdri:
        wall_img = hdris[int(rng.integers(len(hdris)))]
        wall = MaterialSpec(kind="texture", base_color=wall.base_color, roughness=wall.roughness,
                            metallic=0.0, specular=wall.specular, texture=wall_img)
    floor = _material(cfg, rng, textures, None)
    floor.metallic = 0.0
    M = cfg.materials
    for inst in insts:
        inst.material = _dress(inst.material, make_rng(seed, "pbr", "object", inst.inst_id), cfg, pbr_sets,
                               M.p_object_pbr)
    if not wall_hdri:  # an HDRI image on the walls is the paper's other treatment: no bump from its luminance
        # UV u runs along one wall (side metres), v up it (the wall height): box.py's layout
        wall = _dress(wall, make_rng(seed, "pbr", "wall"), cfg, pbr_sets, M.p_wall_pbr, (side, s.box_height_m))
    floor = _dress(floor, make_rng(seed, "pbr", "floor"), cfg, pbr_sets, M.p_floor_pbr, (side, side))
    floor.metallic = 0.0
    box = BoxSpec(size=(side, side, s.box_height_m), wall_material=wall, floor_material=floor,
                  walls_visible=s.walls_visible)
    L = cfg.lighting
    world = WorldSpec(
        hdri=hdris[int(rng.integers(len(hdris)))] if hdris else None,
        rotation_z=float(rng.uniform(0, 2 * np.pi)),
        strength=float(rng.uniform(*L.world_strength)),
        color=(0.3, 0.3, 0.3),
    )
    lights = []
    for _ in range(int(rng.integers(L.extra_lights[0], L.extra_lights[1] + 1))):
        pos = (float(rng.uniform(-0.4, 0.4) * side), float(rng.uniform(-0.4, 0.4) * side),
               float(rng.uniform(0.9, 1.8)))
        target = np.array([rng.uniform(-0.2, 0.2) * side, rng.uniform(-0.2, 0.2) * side, 0.0])
        d = target - np.array(pos)
        lights.append(
            LightSpec(
                kind="area" if rng.random() < L.area_light_fraction else "point",
                position=pos,
                direction=tuple(float(x) for x in d / np.linalg.norm(d)),
                color=kelvin_to_linear_rgb(float(rng.uniform(*L.temperature_k))),
                strength_w=float(rng.uniform(*L.strength_w)),
                size_m=float(rng.uniform(0.05, 0.4)),
            )
        )
    c = cfg.camera
    cam = CameraSpec(K=intrinsics(cfg), width=c.width, height=c.height, T_world_cam=np.zeros((0, 4, 4)))
    render = RenderSettings.from_config(cfg.render, seed=int(seed % (2**31)))
    return SceneSpec(scene_id=scene_id, seed=seed, objects=insts, box=box, world=world, lights=lights, camera=cam,
                     render=render)


def place_on_floor(spec: SceneSpec, rng: np.random.Generator, max_tries: int = 200) -> SceneSpec:
    """Rest poses without physics: random rotation, lowest vertex on the floor, footprints that do not overlap.

    Objects rest on a vertex or edge rather than a stable face, which is fine for tests and the fake renderer;
    ``generator.physics.settle`` gives physically plausible poses.
    """
    spec = copy.deepcopy(spec)
    half = np.array(spec.box.size[:2]) / 2.0
    placed: list[tuple[np.ndarray, float]] = []
    for inst in spec.objects:
        V = mesh_vertices(inst.mesh_path)
        for _ in range(max_tries):
            R = random_rotation(rng)
            Vr = V @ R.T
            r_xy = float(np.max(np.linalg.norm(Vr[:, :2] - Vr[:, :2].mean(0), axis=1)))
            c_xy = Vr[:, :2].mean(0)
            lim = half - r_xy
            if np.any(lim <= 0):
                raise SceneSamplingError(f"object {inst.obj_id} ({r_xy:.3f} m radius) does not fit the floor")
            xy = rng.uniform(-lim, lim)
            if all(np.linalg.norm(xy - p) > r_xy + rp + 0.005 for p, rp in placed):
                break
        else:
            raise SceneSamplingError(f"could not place {len(spec.objects)} objects without overlap")
        placed.append((xy, r_xy))
        t = np.array([xy[0] - c_xy[0], xy[1] - c_xy[1], -Vr[:, 2].min()])
        inst.T_world_obj = make_T(R, t)
    return spec


def _walls_block(eye: np.ndarray, points: np.ndarray, half: np.ndarray, height: float) -> np.ndarray:
    """(N,) True where the segment eye -> point crosses one of the four walls (x = +-half_x, y = +-half_y)."""
    blocked = np.zeros(len(points), dtype=bool)
    d = points - eye
    for axis in (0, 1):
        other = 1 - axis
        for sign in (-1.0, 1.0):
            wall = sign * half[axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (wall - eye[axis]) / d[:, axis]
                hit = eye[None] + t[:, None] * d
            crossing = (t > 1e-6) & (t < 1 - 1e-6) & (np.abs(hit[:, other]) <= half[other])
            blocked |= crossing & (hit[:, 2] >= 0) & (hit[:, 2] <= height)
    return blocked


def sample_cameras(spec: SceneSpec, cfg: GeneratorConfig, rng: np.random.Generator, max_tries: int = 100) -> SceneSpec:
    """Sample ``views_per_scene`` camera poses aimed at the resting objects.

    Distance, elevation and azimuth are drawn from the config's ranges around a target near the objects'
    centroid; a view is rejected when the camera would look through a wall from outside the box or sees fewer
    than ``camera.min_objects_in_view`` object centres.
    """
    spec = copy.deepcopy(spec)
    c = cfg.camera
    K = spec.camera.K
    centres = np.array([transform_points(o.T_world_obj, mesh_vertices(o.mesh_path)).mean(0) for o in spec.objects])
    centroid = centres.mean(0)
    half = np.array(spec.box.size[:2]) / 2.0
    h = spec.box.size[2]
    need = min(c.min_objects_in_view, len(spec.objects))
    poses = []
    for _ in range(cfg.scene.views_per_scene):
        for _ in range(max_tries):
            target = centroid + rng.uniform(-c.target_jitter_m, c.target_jitter_m, 3) * np.array([1, 1, 0.3])
            d = rng.uniform(*c.distance_m)
            el = np.deg2rad(rng.uniform(*c.elevation_deg))
            az = rng.uniform(0, 2 * np.pi)
            eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            if eye[2] <= 0.02:
                continue
            T = look_at(eye, target)
            p_cam = transform_points(np.linalg.inv(T), centres)
            uv = project_points(K, p_cam)
            ok = (p_cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= c.width - 1) & (uv[:, 1] >= 0)
            ok &= uv[:, 1] <= c.height - 1
            if spec.box.walls_visible:
                # An object counts only if no wall stands between it and the camera (cameras outside the box
                # look over the walls, never through them).
                ok &= ~_walls_block(eye, centres, half, h)
            if ok.sum() >= need:
                poses.append(T)
                break
        else:
            raise SceneSamplingError("no camera pose satisfies the view constraints")
    spec.camera.T_world_cam = np.stack(poses)
    return spec
