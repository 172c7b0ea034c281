"""PBR materials in Cycles: the Principled BSDF's node tree (colour / roughness / metallic maps, a tangent-space Normal
Map with DirectX's green flipped, a bump from a height map or from the base colour's luminance, tiled UVs), and that
those maps change the RGB only: depth, instance, UV and normal passes are those of the same scene without them."""

from __future__ import annotations

import copy
import dataclasses
import shutil

import numpy as np
import pytest

from blender_scenes.demo import demo_spec
from generator.assets.pbr import procedural_pbr_sets
from generator.core.spec import MaterialSpec

pytestmark = pytest.mark.bpy


@pytest.fixture(scope="module")
def renderer():
    pytest.importorskip("bpy")
    from blender_scenes.renderer import BlenderRenderer

    r = BlenderRenderer()
    yield r
    r.close()


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    d = tmp_path_factory.mktemp("pbr")
    out = procedural_pbr_sets(d, n=3, size=64)
    dx = d / "dx_NormalDX.png"
    shutil.copyfile(out[0].normal, dx)  # the same pixels read as DirectX
    return out, str(dx)


def _pbr(s, **kw) -> MaterialSpec:
    return MaterialSpec(kind="texture", texture=s.color, roughness_map=s.roughness, normal_map=s.normal, **kw)


def test_node_tree(renderer, sets):
    (tiles, planks, stone), dx = sets
    try:
        mat = renderer._material("m", _pbr(tiles, normal_strength=0.7, uv_scale=(2.0, 3.0),
                                           metallic_map=tiles.roughness, normal_convention="dx"))  # fmt: skip
        nodes = {n.bl_idname: n for n in mat.node_tree.nodes}
        images = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
        spaces = {n.image.filepath.rsplit("_", 1)[-1]: n.image.colorspace_settings.name for n in images}
        assert spaces == {"Color.png": "sRGB", "Roughness.png": "Non-Color", "NormalGL.png": "Non-Color"}
        assert len(images) == 4  # colour, roughness, metallic (its own data node), normal
        nmap = nodes["ShaderNodeNormalMap"]
        assert nmap.space == "TANGENT" and nmap.uv_map == "UVMap"
        assert nmap.inputs["Strength"].default_value == pytest.approx(0.7)
        flip = nodes["ShaderNodeVectorMath"]
        assert flip.operation == "MULTIPLY_ADD" and tuple(flip.inputs[1].default_value) == (1.0, -1.0, 1.0)
        assert tuple(nodes["ShaderNodeMapping"].inputs["Scale"].default_value) == (2.0, 3.0, 1.0)
        bsdf = nodes["ShaderNodeBsdfPrincipled"]
        for socket in ("Base Color", "Roughness", "Metallic", "Normal"):
            assert bsdf.inputs[socket].is_linked, socket
        bump = renderer._material("b", MaterialSpec(kind="texture", texture=stone.color, bump_strength=0.3))
        b = next(n for n in bump.node_tree.nodes if n.bl_idname == "ShaderNodeBump")
        assert b.inputs["Strength"].default_value == pytest.approx(0.3)
        assert b.inputs["Height"].links[0].from_node.image.filepath == stone.color  # the base colour's luminance
        assert "ShaderNodeMapping" not in {n.bl_idname for n in bump.node_tree.nodes}  # uv_scale (1, 1)
    finally:
        renderer._cleanup()


def test_maps_change_shading_not_geometry(renderer, sets, tmp_path):
    (tiles, planks, stone), dx = sets
    plain = demo_spec(tmp_path, n_objects=3, n_views=1, width=48, height=36, samples=2, hdri=False)
    spec = copy.deepcopy(plain)
    spec.box.floor_material = _pbr(tiles, uv_scale=(3.0, 3.0))
    spec.box.wall_material = _pbr(planks, uv_scale=(2.0, 0.8))
    o = spec.objects
    o[0].material = dataclasses.replace(_pbr(stone), normal_map=dx, normal_convention="dx")
    o[1].material = dataclasses.replace(o[1].material, bump_strength=0.8)  # textured: bump from its luminance
    o[2].material = MaterialSpec(kind="texture", texture=planks.color, height_map=planks.height, bump_strength=1.0)
    a, b = renderer.render(plain), renderer.render(spec)
    for key in ("instance", "depth", "uv", "px_count_all"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_allclose(a["normal"], b["normal"], atol=1e-6)
    assert np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).mean() > 2
