"""End to end with the real stack: PyBullet settling + Blender/Cycles rendering through the CLI, tiny images.

The geometry test is the one that catches OpenGL/OpenCV, Z/distance and scale/origin mistakes: every visible
instance's canonical mesh, placed with its stored ``T_cam_obj`` and projected with the stored K, must reproduce the
rendered instance mask and depth map.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from blender_scenes.box import box_mesh
from generator.core.conventions import invert_T
from generator.core.meshio import load_obj
from generator.core.raster import rasterize, rasterize_many
from generator.core.spec import SceneSpec
from generator.formats.shards import open_dataset
from generator.tools.verify import verify_dataset

pytestmark = [pytest.mark.bpy, pytest.mark.pybullet, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]


def _render(out: Path, cache: Path, shards: int = 1, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "generator", "render", "--config", "tiny", "--out", str(out), "--shards", str(shards),
           "--quiet", "--set", f'assets.cache="{cache}"', "--set", "camera.width=96", "--set", "camera.height=72",
           "--set", "camera.fx=90.0", "--set", "camera.fy=92.0", "--set", "camera.cx=47.0", "--set", "camera.cy=36.5",
           *extra]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    r = _render(d / "ds", d / "cache", 2)
    assert r.returncode == 0, r.stderr[-3000:]
    return d


def test_verify_stats_preview(rendered):
    root = rendered / "ds"
    rep = verify_dataset(root)
    assert rep.ok, rep.problems
    assert rep.shards_ok == [0, 1]
    m = open_dataset(root).shard(0).manifest
    assert m["software"]["bpy"].startswith("5.0") and "pybullet" in m["software"]
    assert m["software"]["filter_width"] == "1.5"  # the config's default reaches the renderer: anti-aliased RGB
    assert m["timings"]["render_s"] > 0 and m["timings"]["physics_s"] > 0
    for cmd in (["stats", str(root)], ["preview", str(root), "--frames", "4"]):
        r = subprocess.run([sys.executable, "-m", "generator", *cmd], cwd=REPO, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    assert (root / "preview.png").stat().st_size > 1000


def test_geometry_agrees_with_pixels(rendered):
    ds = open_dataset(rendered / "ds")
    checked = 0
    for s, f in ds.frames():
        fr = ds.read_frame(s, f)
        K = fr.annotation.K
        H, W = fr.images["depth"].shape
        meshes, ids = [], []
        for ia in fr.annotation.instances:
            V, F, _ = load_obj(ds.object_mesh_path(ia.obj_id))
            meshes.append((V @ ia.T_cam_obj[:3, :3].T + ia.T_cam_obj[:3, 3], F))
            ids.append(ia.inst_id)
        # All objects together with the box's floor and walls (they hide parts of objects near a wall: an object
        # 90 % visible may be 10 % behind a wall), every surface in the camera frame.
        scene = next(sc for sc in ds.shard(s).scenes() if sc["scene_id"] == fr.annotation.scene_id)
        bm = box_mesh(SceneSpec.from_dict(scene).box)
        T_cam_world = invert_T(fr.annotation.T_world_cam)
        meshes.append((bm.vertices @ T_cam_world[:3, :3].T + T_cam_world[:3, 3], bm.faces))
        r, owner, _ = rasterize_many(meshes, K, H, W)
        for k, ia in enumerate(fr.annotation.instances):
            alone = rasterize(*meshes[k], K, H, W)
            assert alone.mask.sum() == ia.px_count_all
            rendered_mask = fr.images["instance"] == ia.inst_id
            assert rendered_mask.sum() == ia.px_count_visib
            if ia.px_count_visib < 30:  # with the box in the raster, partly hidden objects are checked too
                continue
            proj = owner == k
            iou = (proj & rendered_mask).sum() / (proj | rendered_mask).sum()
            assert iou >= 0.95, (s, f, ia.obj_id, iou)
            interior = rendered_mask & proj
            dz = np.abs(fr.images["depth"][interior] - r.depth[interior])
            assert np.median(dz) < 1e-3, (s, f, ia.obj_id, np.median(dz))
            checked += 1
    assert checked >= 4, checked


def test_same_seed_same_annotations_other_index_other_scene(rendered):
    d = rendered
    r = _render(d / "again", d / "cache", 1)
    assert r.returncode == 0, r.stderr[-2000:]
    a = open_dataset(d / "ds").shard(0).annotations.to_npz_dict()
    b = open_dataset(d / "again").shard(0).annotations.to_npz_dict()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    fa, fb = open_dataset(d / "ds").read_frame(0, 0), open_dataset(d / "again").read_frame(0, 0)
    for k in ("depth", "instance", "uv", "rgb"):
        np.testing.assert_array_equal(fa.images[k], fb.images[k], err_msg=k)
    other = open_dataset(d / "ds").shard(1).annotations
    assert not np.allclose(other.T_world_cam, a["T_world_cam"])


def test_objects_rest_inside_the_box(rendered):
    import json

    ds = open_dataset(rendered / "ds")
    for s in ds.shards():
        for sc in s.scenes():
            half = np.array(sc["box"]["size"][:2]) / 2
            for o in sc["objects"]:
                V, _, _ = load_obj(rendered / "ds" / o["mesh_path"])
                T = np.asarray(o["T_world_obj"])
                P = V @ T[:3, :3].T + T[:3, 3]
                assert P[:, 2].min() > -0.003, json.dumps(o["obj_id"])  # on or above the floor
                assert (np.abs(P[:, :2]) <= half + 0.003).all()  # inside the walls
