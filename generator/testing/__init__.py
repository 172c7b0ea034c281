"""Test and demo helpers: procedural objects and a complete dataset rendered with the ``FakeRenderer``.

``make_fake_dataset`` goes through the real pipeline (sampling, placement, annotation, shard writer) — only the
renderer is the numpy rasteriser and the placement is ``floor`` (no PyBullet) — so the shards it writes are real
shards with geometrically exact depth, masks, UV and poses.
"""

from __future__ import annotations

import hashlib
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from generator.config import GeneratorConfig, load_config
from generator.core.meshio import write_obj

__all__ = ["MisbehavingPreparer", "edit_dataset_info", "make_fake_dataset", "procedural_objects"]


def _spherical_uv(V: np.ndarray) -> np.ndarray:
    d = V - V.mean(0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    u = 0.5 + np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi)
    v = 0.5 + np.arcsin(np.clip(d[:, 2], -1, 1)) / np.pi
    return np.stack([u, v], axis=1)


def procedural_objects(cache: Path, n: int = 6, seed: int = 0) -> list[SimpleNamespace]:
    """``n`` small canonical meshes (boxes, cylinders, capsules, ellipsoids; 6-16 cm), written as OBJ into ``cache``.

    Returns objects with the fields of ``generator.assets.prepare.PreparedObject`` that the pipeline uses.
    """
    import trimesh

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        kind = ["box", "cylinder", "capsule", "ellipsoid"][k % 4]
        a, b, c = rng.uniform(0.03, 0.08, 3)
        if kind == "box":
            m = trimesh.creation.box(extents=(2 * a, 2 * b, 2 * c))
            m = m.subdivide().subdivide()
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=a, height=2 * c, sections=24)
        elif kind == "capsule":
            m = trimesh.creation.capsule(radius=min(a, b), height=2 * c, count=[12, 12])
        else:
            m = trimesh.creation.icosphere(subdivisions=2)
            m.apply_scale((a, b, c))
        V = np.asarray(m.vertices) - (m.bounds[0] + m.bounds[1]) / 2
        F = np.asarray(m.faces)
        name = f"proc_{kind}_{k:03d}"
        path = cache / f"{name}.obj"
        write_obj(path, V, F, _spherical_uv(V))
        hull = trimesh.Trimesh(V, F).convex_hull
        d = float(np.max(np.linalg.norm(hull.vertices[:, None] - hull.vertices[None], axis=-1)))
        out.append(SimpleNamespace(
            object_id=name, category=kind, source="procedural", mesh_path=str(path), collision_path=None,
            texture_path=None, scale=1.0, diameter_m=d, bbox_min=V.min(0), bbox_max=V.max(0), n_faces=len(F),
            content_hash=hashlib.sha256(path.read_bytes()).hexdigest(),
        ))
    return out


def fake_config(*, seed: int = 0, width: int = 64, height: int = 48, scenes_per_shard: int = 2,
                views_per_scene: int = 4, objects_per_scene: tuple[int, int] = (2, 4),
                overrides: tuple[str, ...] = ()) -> GeneratorConfig:
    fx = 60.0 * width / 64
    return load_config("fake", [
        f"seed={seed}", f"camera.width={width}", f"camera.height={height}", f"camera.fx={fx}", f"camera.fy={fx}",
        f"scene.scenes_per_shard={scenes_per_shard}", f"scene.views_per_scene={views_per_scene}",
        f"scene.objects_per_scene=[{objects_per_scene[0]}, {objects_per_scene[1]}]", *overrides,
    ])


def make_fake_dataset(
    root: Path,
    *,
    shards: int = 2,
    seed: int = 0,
    width: int = 64,
    height: int = 48,
    num_objects: int = 6,
    scenes_per_shard: int = 2,
    views_per_scene: int = 4,
    objects_per_scene: tuple[int, int] = (2, 4),
    progress: bool = False,
    overrides: tuple[str, ...] = (),
) -> Path:
    """Render a complete dataset with the FakeRenderer into ``root`` and return ``root`` (``overrides``: more
    ``key=value`` config settings, e.g. ``("output.format_version=1",)``)."""
    from generator.run.dataset import open_or_create_dataset
    from generator.run.shard import render_shard
    from generator.testing.fake_renderer import FakeRenderer

    root = Path(root)
    cfg = fake_config(seed=seed, width=width, height=height, scenes_per_shard=scenes_per_shard,
                      views_per_scene=views_per_scene, objects_per_scene=objects_per_scene,
                      overrides=overrides)
    objs = procedural_objects(root / ".procedural", n=num_objects, seed=seed)
    ctx = open_or_create_dataset(root, cfg, progress=progress, prepared=objs, pools=([], []))
    r = FakeRenderer()
    for i in range(shards):
        render_shard(ctx, i, r)
    return root


@dataclass(frozen=True)
class MisbehavingPreparer:
    """A ``prepare_library(preparer=...)`` hook that misbehaves on the meshes whose object id contains ``match``, as
    native code does: ``mode="hang"`` sleeps forever (a deadlocked thread join), ``"segfault"`` kills its own
    process with SIGSEGV, ``"exit"`` leaves with ``os._exit(3)``. Every other mesh is prepared normally.
    Picklable, so it reaches spawned workers."""

    match: str
    mode: str = "hang"

    def __call__(self, record, cache_dir, seed, params):
        if self.match in record.object_id:
            if self.mode == "hang":
                while True:
                    time.sleep(3600)
            if self.mode == "segfault":
                os.kill(os.getpid(), signal.SIGSEGV)
            if self.mode == "exit":
                os._exit(3)
            raise ValueError(f"unknown mode {self.mode!r}")
        from generator.assets.prepare.library import _prepare_safe

        return _prepare_safe(record, cache_dir, seed, params)


def edit_dataset_info(root: Path, edit) -> dict:
    """Apply ``edit`` (a function of the merged ``dataset.json`` dict, as ``read_dataset_info`` returns it, but read
    unchecked) and write it back re-signed, in its own version's files (``write_dataset_info``): how a test or a
    user changes ``dataset.json`` / ``objects.json`` on purpose (e.g. to add symmetries). Returns what was written."""
    import json

    from generator.formats.dataset_info import MOVED_KEYS, OBJECTS_FILE, write_dataset_info

    root = Path(root)
    info = json.loads((root / "dataset.json").read_text())
    if (root / OBJECTS_FILE).is_file() and "objects_file" in info:
        table = json.loads((root / OBJECTS_FILE).read_text())
        info.update({k: table[k] for k in MOVED_KEYS if k in table})
    edit(info)
    return write_dataset_info(root, info)
