"""Hand-made scene specs for the renderer's tests, benchmark and memory check (numpy + trimesh, no bpy).

``demo_spec`` writes a few primitive meshes (boxes, spheres, cylinders of 5-15 cm, as OBJ in the project's subset
with vertex-aligned UVs), a tiny procedural HDRI (EXR) and a checker texture (PNG) into a folder, and returns a
``SceneSpec`` with the objects resting on the box floor and cameras looking at them from several elevations.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR
import trimesh
from PIL import Image

from generator.core.conventions import look_at, make_T
from generator.core.meshio import write_obj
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

__all__ = ["default_K", "demo_meshes", "demo_spec", "view_poses", "write_checker_png", "write_sky_exr"]


def default_K(width: int, height: int, f_scale: float = 1.1, fy_ratio: float = 1.0, c_offset=(0.0, 0.0)
              ) -> np.ndarray:
    """Pinhole K with ``fx = f_scale * width``, ``fy = fx * fy_ratio``, principal point ``(W-1)/2 + dx, ...``."""
    fx = f_scale * width
    return np.array([[fx, 0.0, (width - 1) / 2 + c_offset[0]], [0.0, fx * fy_ratio, (height - 1) / 2 + c_offset[1]],
                     [0.0, 0.0, 1.0]])


def _with_uv(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and a vertex-aligned cylindrical UV map in [0, 1]^2."""
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    z = V[:, 2]
    u = np.arctan2(V[:, 1], V[:, 0]) / (2 * np.pi) + 0.5
    v = (z - z.min()) / max(np.ptp(z), 1e-9)
    return V, F, np.clip(np.stack([u, v], axis=1), 0.0, 1.0)


def demo_meshes(folder: str | os.PathLike, count: int = 3, seed: int = 0) -> list[tuple[str, float]]:
    """Write ``count`` primitive OBJs (cycling box / sphere / cylinder, 5-15 cm) -> [(path, z_min), ...]."""
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(count):
        kind = ("box", "sphere", "cylinder")[i % 3]
        if kind == "box":
            m = trimesh.creation.box(extents=rng.uniform(0.05, 0.12, size=3))
        elif kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=3, radius=float(rng.uniform(0.03, 0.06)))
        else:
            m = trimesh.creation.cylinder(radius=float(rng.uniform(0.025, 0.05)), height=float(rng.uniform(0.06, 0.15)),
                                          sections=32)
        V, F, uv = _with_uv(m)
        path = folder / f"{kind}{i}.obj"
        write_obj(path, V, F, uv)
        out.append((str(path), float(V[:, 2].min())))
    return out


def write_sky_exr(path: str | os.PathLike, width: int = 64, height: int = 32) -> str:
    """A small equirectangular environment (EXR, linear): bright blue-ish sky, a warm 'sun' patch, grey ground."""
    v = (np.arange(height) + 0.5) / height  # 0 = zenith, 1 = nadir
    u = (np.arange(width) + 0.5) / width
    sky = np.zeros((height, width, 3), np.float32)
    up = (v < 0.5)[:, None]
    sky[:] = np.where(up[..., None], [0.6, 0.75, 1.0], [0.25, 0.22, 0.2])
    sun = (np.abs(v[:, None] - 0.25) < 0.06) & (np.abs(u[None, :] - 0.3) < 0.04)
    sky[sun] = [8.0, 7.2, 6.0]
    channels = {c: np.ascontiguousarray(sky[..., k]) for k, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))
    return str(path)


def write_checker_png(path: str | os.PathLike, size: int = 64, squares: int = 8) -> str:
    """An RGB checkerboard texture (PNG)."""
    idx = (np.arange(size) * squares // size)
    c = (idx[:, None] + idx[None, :]) % 2
    img = np.where(c[..., None] == 1, [230, 60, 40], [40, 90, 220]).astype(np.uint8)
    Image.fromarray(img).save(path)
    return str(path)


def view_poses(n_views: int, target=(0.0, 0.0, 0.03), distance: float = 0.45, elevations_deg=(50.0, 75.0),
               azimuth0_deg: float = 20.0) -> np.ndarray:
    """``T_world_cam`` (V, 4, 4) of cameras around ``target``, elevations cycling through ``elevations_deg``."""
    poses = []
    for v in range(n_views):
        el = np.radians(elevations_deg[v % len(elevations_deg)])
        az = np.radians(azimuth0_deg + 360.0 * v / max(n_views, 1))
        eye = np.asarray(target) + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def demo_spec(
    folder: str | os.PathLike,
    *,
    n_objects: int = 3,
    n_views: int = 2,
    width: int = 64,
    height: int = 48,
    samples: int = 8,
    denoise: bool = False,
    K: np.ndarray | None = None,
    hdri: bool = True,
    textured: bool = True,
    seed: int = 0,
    scene_id: int = 0,
    filter_width: float = 0.01,
    device: str = "CPU",
) -> SceneSpec:
    """A complete ``SceneSpec`` (see module docstring); objects sit on a ring of radius ~12 cm, not touching."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    meshes = demo_meshes(folder, n_objects, seed)
    tex = write_checker_png(folder / "checker.png") if textured else None
    objects = []
    for i, (path, zmin) in enumerate(meshes):
        ang = 2 * np.pi * i / max(n_objects, 1) + rng.uniform(-0.2, 0.2)
        radius = 0.0 if n_objects == 1 else 0.12
        yaw = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        t = np.array([radius * np.cos(ang), radius * np.sin(ang), -zmin])  # resting on the floor
        mat = MaterialSpec(kind="color", base_color=tuple(rng.uniform(0.1, 0.9, 3)),
                           roughness=float(rng.uniform(0.2, 0.8)))
        if textured and i % 2 == 1:
            mat = MaterialSpec(kind="texture", texture=tex, roughness=0.5)
        objects.append(ObjectInstance(inst_id=i + 1, obj_id=i, mesh_path=path, T_world_obj=make_T(R, t), material=mat))
    box = BoxSpec(size=(0.7, 0.7, 0.25), floor_material=MaterialSpec(base_color=(0.5, 0.45, 0.4)),
                  wall_material=MaterialSpec(base_color=(0.7, 0.7, 0.75)))
    world = WorldSpec(hdri=write_sky_exr(folder / "sky.exr") if hdri else None, rotation_z=0.4, strength=1.0)
    lights = [LightSpec(kind="point", position=(0.2, -0.2, 0.6), strength_w=3.0, size_m=0.05),
              LightSpec(kind="area", position=(-0.2, 0.1, 0.5), direction=(0.3, -0.1, -1.0), strength_w=1.5,
                        size_m=0.2)]
    camera = CameraSpec(K=default_K(width, height) if K is None else np.asarray(K, dtype=np.float64), width=width,
                        height=height, T_world_cam=view_poses(n_views))
    render = RenderSettings(samples=samples, denoise=denoise, seed=seed, filter_width=filter_width, device=device)
    return SceneSpec(scene_id=scene_id, seed=seed, objects=objects, box=box, world=world, lights=lights, camera=camera,
                     render=render)
