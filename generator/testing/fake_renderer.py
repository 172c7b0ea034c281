"""``FakeRenderer``: the renderer contract (``generator.core.spec``) implemented with the numpy rasteriser.

Depth, instance ids, UV, normals and unoccluded pixel counts are geometrically exact ray casts through pixel
centres (the same conventions the Blender adapter is tested against); RGB is flat Lambertian shading of each
material's base colour (or its texture looked up at the UV) under a head light. It lets the whole pipeline —
sampling, placement, annotation, shard writing, resume, verify, the trainer's data loading — run in tests
without Blender, in milliseconds.
"""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np

from generator.core.conventions import invert_T, transform_points
from generator.core.raster import interpolate, rasterize_many, unoccluded_pixel_counts
from generator.core.spec import SceneSpec, empty_render_output

__all__ = ["EnvRecordingFactory", "FakeRenderer", "box_mesh"]


def box_mesh(size: tuple[float, float, float], walls: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Floor (z = 0) and four walls of the open box as triangles, (V (N, 3), F (M, 3))."""
    sx, sy, sz = size[0] / 2.0, size[1] / 2.0, size[2]
    quads = [[(-sx, -sy, 0), (sx, -sy, 0), (sx, sy, 0), (-sx, sy, 0)]]
    if walls:
        quads += [
            [(-sx, -sy, 0), (sx, -sy, 0), (sx, -sy, sz), (-sx, -sy, sz)],
            [(sx, -sy, 0), (sx, sy, 0), (sx, sy, sz), (sx, -sy, sz)],
            [(sx, sy, 0), (-sx, sy, 0), (-sx, sy, sz), (sx, sy, sz)],
            [(-sx, sy, 0), (-sx, -sy, 0), (-sx, -sy, sz), (-sx, sy, sz)],
        ]
    V = np.array([p for q in quads for p in q], dtype=np.float64)
    F = np.array([[4 * i, 4 * i + 1, 4 * i + 2] for i in range(len(quads))]
                 + [[4 * i, 4 * i + 2, 4 * i + 3] for i in range(len(quads))])
    return V, F


@lru_cache(maxsize=256)
def _load(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    from generator.core.meshio import load_obj

    return load_obj(path)


@lru_cache(maxsize=64)
def _texture(path: str) -> np.ndarray | None:
    try:
        from PIL import Image

        with Image.open(path) as im:
            return np.asarray(im.convert("RGB").resize((128, 128)))
    except Exception:
        return None


def _srgb(lin: np.ndarray) -> np.ndarray:
    lin = np.clip(lin, 0.0, 1.0)
    return np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)


class FakeRenderer:
    """Renderer contract on the numpy rasteriser. ``render(spec)`` returns the documented dict of arrays."""

    name = "fake"

    def __init__(self) -> None:
        self.last_timings: dict[str, float] = {}

    def versions(self) -> dict[str, str]:
        return {"renderer": "fake (numpy rasteriser)"}

    def close(self) -> None:
        pass

    def render(self, spec: SceneSpec) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        cam = spec.camera
        V_n, H, W = spec.num_views, cam.height, cam.width
        I = len(spec.objects)
        out = empty_render_output(V_n, H, W, I)
        meshes = [_load(o.mesh_path) for o in spec.objects]
        box_V, box_F = box_mesh(spec.box.size, spec.box.walls_visible)
        for v in range(V_n):
            T_cam_world = invert_T(cam.T_world_cam[v])
            parts, uvs = [], []
            for o, (Vm, Fm, UVm) in zip(spec.objects, meshes, strict=True):
                parts.append((transform_points(T_cam_world @ o.T_world_obj, Vm), Fm))
                uvs.append(UVm if UVm is not None else np.zeros((len(Vm), 2)))
            parts.append((transform_points(T_cam_world, box_V), box_F))
            uvs.append(np.zeros((len(box_V), 2)))
            r, owner, offs = rasterize_many(parts, cam.K, H, W, near=cam.clip_near)
            hit = r.tri >= 0
            out["depth"][v][hit] = r.depth[hit].astype(np.float32)
            is_obj = hit & (owner < I)
            ids = np.array([o.inst_id for o in spec.objects] + [0], dtype=np.uint16)
            out["instance"][v][hit] = ids[owner[hit]]
            # Per-vertex attributes of the concatenated meshes, interpolated at the visible surface.
            F_all = np.concatenate([f + sum(len(p[0]) for p in parts[:k]) for k, (_, f) in enumerate(parts)])
            V_all = np.concatenate([p[0] for p in parts])
            uv_img = interpolate(r, F_all, np.concatenate(uvs))
            out["uv"][v][is_obj] = uv_img[is_obj].astype(np.float32)
            # Face normals in the camera frame, flipped to face the camera (meshes may be inconsistently wound).
            tri = r.tri[hit]
            a, b, c = V_all[F_all[tri, 0]], V_all[F_all[tri, 1]], V_all[F_all[tri, 2]]
            n = np.cross(b - a, c - a)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            flip = np.einsum("ij,ij->i", n, a) > 0
            n[flip] *= -1
            out["normal"][v][hit] = n.astype(np.float32)
            # Flat shading under a head light, in linear space, then sRGB-encoded like the Blender adapter.
            shade = 0.25 + 0.75 * np.abs(n[:, 2])
            albedo = np.empty((len(tri), 3))
            mats = [o.material for o in spec.objects] + [spec.box.floor_material]
            own = owner[hit]
            for k, m in enumerate(mats):
                sel = own == k
                if not sel.any():
                    continue
                col = np.broadcast_to(np.asarray(m.base_color), (int(sel.sum()), 3)).copy()
                tex = _texture(m.texture) if (m.texture and k < I) else None
                if tex is not None:
                    uvk = uv_img[hit][sel]
                    th, tw = tex.shape[:2]
                    px = np.clip((uvk[:, 0] % 1.0) * tw, 0, tw - 1).astype(int)
                    py = np.clip((1.0 - uvk[:, 1] % 1.0) * th, 0, th - 1).astype(int)  # OBJ v=0 at the bottom
                    col = (tex[py, px] / 255.0) ** 2.2
                albedo[sel] = col
            lin = albedo * shade[:, None]
            out["rgb"][v][hit] = np.rint(_srgb(lin) * 255).astype(np.uint8)
            out["rgb"][v][~hit] = 20
            # Unoccluded pixel counts: each object alone (what Cycles would need a second render for).
            out["px_count_all"][v] = unoccluded_pixel_counts(parts[:I], cam.K, H, W, near=cam.clip_near)
            del offs
        self.last_timings = {"render_s": time.perf_counter() - t0}
        return out


class EnvRecordingFactory:
    """A picklable ``make_renderer`` for tests of executors: each call (one per worker process) appends the
    process id and its ``CUDA_VISIBLE_DEVICES`` (None when unset) to ``<folder>/<pid>.json`` and returns a
    ``FakeRenderer``."""

    def __init__(self, folder: str) -> None:
        self.folder = str(folder)

    def __call__(self, cfg) -> FakeRenderer:
        import json
        import os

        with open(os.path.join(self.folder, f"{os.getpid()}.json"), "a") as f:
            f.write(json.dumps({"pid": os.getpid(), "CUDA_VISIBLE_DEVICES": os.environ.get("CUDA_VISIBLE_DEVICES")})
                    + "\n")
        return FakeRenderer()
