"""The Blender adapter's pure-numpy parts (no bpy): camera conversion, box geometry, EXR reading, sRGB."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from blender_scenes.box import FLOOR, WALL, box_mesh
from blender_scenes.camera import K_from_blender, blender_intrinsics, blender_matrix_world
from blender_scenes.exr import linear_to_srgb8, read_multilayer_exr
from generator.core.conventions import T_CV_FROM_GL, look_at
from generator.core.spec import BoxSpec


def test_import_blender_scenes_does_not_import_bpy():
    code = "import sys, blender_scenes, blender_scenes.box, blender_scenes.camera, blender_scenes.exr; " \
           "assert 'bpy' not in sys.modules, 'bpy imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize(
    "K, W, H",
    [
        (np.array([[572.4, 0, 319.5], [0, 573.6, 239.5], [0, 0, 1]]), 640, 480),
        (np.array([[70.0, 0, 30.2], [0, 90.0, 20.7], [0, 0, 1]]), 64, 48),  # fy > fx, off-centre
        (np.array([[90.0, 0, 35.0], [0, 70.0, 26.0], [0, 0, 1]]), 64, 48),  # fx > fy
    ],
)
def test_intrinsics_round_trip(K, W, H):
    b = blender_intrinsics(K, W, H)
    assert b.sensor_fit == "HORIZONTAL"
    assert b.pixel_aspect_x >= 1.0 and b.pixel_aspect_y >= 1.0
    assert min(b.pixel_aspect_x, b.pixel_aspect_y) == 1.0
    np.testing.assert_allclose(K_from_blender(b), K, atol=1e-9)


def test_intrinsics_hand_values():
    # Centred principal point under the integer-centre convention -> zero shift; lens = fx * 36 / W.
    b = blender_intrinsics(np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), 64, 48)
    assert b.shift_x == 0.0 and b.shift_y == 0.0
    assert b.lens_mm == pytest.approx(100.0 * 36.0 / 64)
    # Principal point one pixel right / down of centre: the view plane moves left / up.
    b = blender_intrinsics(np.array([[100.0, 0, 32.5], [0, 100.0, 24.5], [0, 0, 1]]), 64, 48)
    assert b.shift_x == pytest.approx(-1 / 64) and b.shift_y == pytest.approx(1 / 64)


def test_intrinsics_reject_skew():
    with pytest.raises(ValueError, match="skew"):
        blender_intrinsics(np.array([[100.0, 1.0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), 64, 48)


def test_matrix_world_axes():
    T = look_at(np.array([0.3, -0.2, 0.5]), np.zeros(3))
    M = blender_matrix_world(T)
    np.testing.assert_allclose(M, T @ T_CV_FROM_GL)
    # Blender's camera looks down its local -z with local +y up: -z_gl = z_cv (forward), +y_gl = -y_cv (up).
    np.testing.assert_allclose(-M[:3, 2], T[:3, 2])
    np.testing.assert_allclose(M[:3, 1], -T[:3, 1])
    np.testing.assert_allclose(M[:3, 3], T[:3, 3])


@pytest.mark.parametrize("walls", [True, False])
def test_box_mesh_normals_point_inwards(walls):
    b = box_mesh(BoxSpec(size=(0.6, 0.4, 0.3), walls_visible=walls))
    V, F = b.vertices, b.faces
    assert len(F) == (10 if walls else 2)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    centroid = V[F].mean(1)
    inside = np.array([0.0, 0.0, 0.15])
    to_inside = inside - centroid
    assert np.all(np.einsum("ij,ij->i", n, to_inside) > 0)
    assert np.all(n[b.material_index == FLOOR][:, 2] > 0)
    np.testing.assert_allclose(np.abs(V[:, 0]).max(), 0.3)
    np.testing.assert_allclose(np.abs(V[:, 1]).max(), 0.2)
    assert (b.material_index == WALL).sum() == (8 if walls else 0)
    assert b.corner_uv.shape == (len(F), 3, 2) and b.corner_uv.min() >= 0 and b.corner_uv.max() <= 1


def test_read_multilayer_exr_multi_part(tmp_path):
    H, W = 5, 7
    rng = np.random.default_rng(0)
    parts, truth = [], {}
    for pass_name, chans in (("Combined", "RGBA"), ("Depth", "Z"), ("UV", "UVA"), ("Normal", "XYZ")):
        data = rng.random((H, W, len(chans)), dtype=np.float32)
        truth[f"aux.{pass_name}"] = data
        channels = {f"aux.{pass_name}.{c}": np.ascontiguousarray(data[..., k]) for k, c in enumerate(chans)}
        header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage, "name": f"aux.{pass_name}"}
        parts.append(OpenEXR.Part(header, channels))
    path = tmp_path / "m.exr"
    with OpenEXR.File(parts) as f:
        f.write(str(path))
    got = read_multilayer_exr(path)
    assert set(got) == set(truth)
    for k, v in truth.items():
        np.testing.assert_array_equal(got[k], v)


def test_linear_to_srgb8():
    x = np.array([[0.0, 0.0031308, 0.18], [0.5, 1.0, 4.0]], dtype=np.float32)[..., None].repeat(3, -1)
    y = linear_to_srgb8(x)  # 0.0031308 * 12.92 * 255 = 10.3; 0.18 -> 0.4614 -> 117.7
    assert y.dtype == np.uint8 and y.shape == x.shape
    np.testing.assert_array_equal(y[..., 0], [[0, 10, 118], [188, 255, 255]])
    assert linear_to_srgb8(np.full(3, -1.0)).tolist() == [0, 0, 0]
