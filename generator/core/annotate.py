"""Annotations from a rendered scene: ``T_cam_obj``, boxes, visible/unoccluded pixel counts, visible fraction."""

from __future__ import annotations

import numpy as np

from generator.core.conventions import invert_T, project_points, transform_points
from generator.core.scene import mesh_vertices
from generator.core.spec import SceneSpec
from generator.formats.shards import FrameAnnotation, InstanceAnnotation

__all__ = ["annotate_scene", "mask_bbox"]


def mask_bbox(mask: np.ndarray) -> np.ndarray:
    """``[x, y, w, h]`` (int32) of the True pixels of an (H, W) mask, ``[-1, -1, 0, 0]`` when empty (BOP layout)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.array([-1, -1, 0, 0], dtype=np.int32)
    x0, y0 = xs.min(), ys.min()
    return np.array([x0, y0, xs.max() - x0 + 1, ys.max() - y0 + 1], dtype=np.int32)


def _proj_bbox(K: np.ndarray, T_cam_obj: np.ndarray, V: np.ndarray) -> np.ndarray:
    p = transform_points(T_cam_obj, V)
    p = p[p[:, 2] > 0]
    if len(p) == 0:
        return np.array([-1, -1, 0, 0], dtype=np.int32)
    uv = project_points(K, p)
    # Pixel (column) u covers [u - 0.5, u + 0.5): the box spans the pixels whose areas the projection touches.
    x0, y0 = np.floor(uv.min(0) + 0.5).astype(int)
    x1, y1 = np.floor(uv.max(0) + 0.5).astype(int)
    return np.array([x0, y0, x1 - x0 + 1, y1 - y0 + 1], dtype=np.int32)


def annotate_scene(spec: SceneSpec, images: dict[str, np.ndarray]) -> list[FrameAnnotation]:
    """One ``FrameAnnotation`` per view of ``spec`` from the renderer's output (see the contract in spec.py)."""
    cam = spec.camera
    frames = []
    verts = [mesh_vertices(o.mesh_path) for o in spec.objects]
    for v in range(spec.num_views):
        T_cam_world = invert_T(cam.T_world_cam[v])
        inst_img = images["instance"][v]
        insts = []
        for k, o in enumerate(spec.objects):
            T_cam_obj = T_cam_world @ o.T_world_obj
            m = inst_img == o.inst_id
            visib = int(m.sum())
            all_px = int(images["px_count_all"][v, k])
            # A few silhouette pixels can differ between the path-traced mask and the rasterised full mask; the
            # fraction is clipped to [0, 1] so it stays a fraction.
            fract = float(min(1.0, visib / all_px)) if all_px > 0 else 0.0
            insts.append(
                InstanceAnnotation(
                    inst_id=o.inst_id,
                    obj_id=o.obj_id,
                    T_cam_obj=T_cam_obj,
                    bbox_obj=_proj_bbox(cam.K, T_cam_obj, verts[k]),
                    bbox_visib=mask_bbox(m),
                    px_count_all=all_px,
                    px_count_visib=visib,
                    visib_fract=fract,
                )
            )
        frames.append(FrameAnnotation(scene_id=spec.scene_id, view_id=v, K=cam.K.copy(),
                                      T_world_cam=cam.T_world_cam[v].copy(), instances=insts))
    return frames
