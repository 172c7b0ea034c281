"""Real Cycles renders (tiny images, few samples) checked against the numpy z-buffer ``generator.core.raster``.

One ``BlenderRenderer`` serves the whole module (bpy is one global state; Blender starts in about a second).
"""

from __future__ import annotations

import copy
import dataclasses
import shutil

import numpy as np
import pytest

from blender_scenes.box import box_mesh
from blender_scenes.demo import default_K, demo_spec
from generator.assets.pbr import procedural_pbr_sets
from generator.core.conventions import invert_T, look_at, make_T, project_points, transform_points
from generator.core.meshio import load_obj, write_obj
from generator.core.raster import interpolate, rasterize, rasterize_many
from generator.core.spec import MaterialSpec, ObjectInstance, SceneSpec

pytestmark = pytest.mark.bpy

W, H = 80, 60
CONTRACT = {  # key -> (shape given V views and I instances, dtype)
    "rgb": (lambda V, I: (V, H, W, 3), np.uint8),
    "depth": (lambda V, I: (V, H, W), np.float32),
    "instance": (lambda V, I: (V, H, W), np.uint16),
    "uv": (lambda V, I: (V, H, W, 2), np.float32),
    "normal": (lambda V, I: (V, H, W, 3), np.float32),
    "px_count_all": (lambda V, I: (V, I), np.int32),
}


@pytest.fixture(scope="module")
def renderer():
    pytest.importorskip("bpy")
    from blender_scenes.renderer import BlenderRenderer

    r = BlenderRenderer()
    yield r
    r.close()


# Scene A: centred principal point, square pixels. Scene B: off-centre principal point and fx != fy.
K_A = default_K(W, H)
K_B = default_K(W, H, f_scale=1.0, fy_ratio=1.15, c_offset=(6.3, -4.6))
K_C = default_K(W, H, f_scale=1.1, fy_ratio=0.85, c_offset=(-5.2, 3.7))  # fx > fy: the other pixel-aspect branch


@pytest.fixture(scope="module", params=["A", "B"])
def rendered(request, renderer, tmp_path_factory):
    K = K_A if request.param == "A" else K_B
    spec = demo_spec(tmp_path_factory.mktemp(f"scene{request.param}"), n_objects=3, n_views=2, width=W, height=H,
                     samples=8, K=K, seed=3 if request.param == "A" else 4)
    return spec, renderer.render(spec), dict(renderer.last_timings)


def reference(spec: SceneSpec, v: int) -> dict[str, np.ndarray]:
    """The z-buffer's answer for view v: instance, depth, uv (objects and box together) and unoccluded counts."""
    K = spec.camera.K
    T_cam_world = invert_T(spec.camera.T_world_cam[v])
    bm = box_mesh(spec.box)
    meshes, uvs = [(transform_points(T_cam_world, bm.vertices), bm.faces)], [np.zeros((len(bm.vertices), 2))]
    counts = []
    for o in spec.objects:
        V, F, uv = load_obj(o.mesh_path)
        Vc = transform_points(T_cam_world @ o.T_world_obj, V)
        meshes.append((Vc, F))
        uvs.append(uv)
        counts.append(int(rasterize(Vc, F, K, H, W).mask.sum()))
    r, owner, _ = rasterize_many(meshes, K, H, W)
    inst_of_mesh = np.array([0] + [o.inst_id for o in spec.objects])
    F_all = np.concatenate([m[1] + off for m, off in zip(meshes, np.cumsum([0] + [len(m[0]) for m in meshes[:-1]]),
                                                               strict=True)])
    uv = interpolate(r, F_all, np.concatenate(uvs))
    return {
        "instance": np.where(owner >= 0, inst_of_mesh[np.maximum(owner, 0)], 0),
        "depth": np.where(np.isfinite(r.depth), r.depth, 0.0),
        "uv": uv,
        "count": np.asarray(counts),
    }


def erode(mask: np.ndarray) -> np.ndarray:
    """4-neighbour binary erosion by one pixel (image borders count as outside)."""
    m = np.pad(mask, 1, constant_values=False)
    return m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]


# ------------------------------------------------------------------------------------------- 1. geometry = pixels
def test_geometry_agrees_with_pixels(rendered):
    spec, out, _ = rendered
    checked = 0
    for v in range(spec.num_views):
        ref = reference(spec, v)
        np.testing.assert_array_equal(out["px_count_all"][v], ref["count"])
        # Overall: the instance maps (box = 0) agree almost everywhere.
        assert (out["instance"][v] == ref["instance"]).mean() >= 0.99
        for k, o in enumerate(spec.objects):
            a, b = ref["instance"] == o.inst_id, out["instance"][v] == o.inst_id
            if ref["count"][k] == 0 or a.sum() / ref["count"][k] < 0.9:
                continue  # mostly occluded / outside: IoU is ill-conditioned
            iou = (a & b).sum() / (a | b).sum()
            assert iou >= 0.95, f"view {v} inst {o.inst_id}: IoU {iou:.3f}"
            inner = erode(a & b)
            assert inner.sum() > 10
            dz = np.abs(out["depth"][v][inner] - ref["depth"][inner])
            assert np.median(dz) < 1e-3, f"view {v} inst {o.inst_id}: median |dz| {np.median(dz):.2e} m"
            # The UV pass is the mesh's own UV map (v up, as in the OBJ), interpolated at the pixel centre.
            duv = np.abs(out["uv"][v][inner] - ref["uv"][inner]).max(axis=1)
            assert np.median(duv) < 1e-2, f"view {v} inst {o.inst_id}: median |duv| {np.median(duv):.2e}"
            checked += 1
        # Background (floor and walls) depth agrees too, and so does "is anything hit".
        bg = erode((ref["instance"] == 0) & (out["instance"][v] == 0) & (ref["depth"] > 0))
        assert bg.sum() > 100
        assert np.median(np.abs(out["depth"][v][bg] - ref["depth"][bg])) < 1e-3
        assert ((out["depth"][v] > 0) == (ref["depth"] > 0)).mean() >= 0.99
    assert checked >= 3


# ------------------------------------------------------------------------------- 2. a known point's pixel (K)
@pytest.mark.parametrize("K", [K_A, K_B, K_C], ids=["centred", "offcentre_fy_gt_fx", "offcentre_fx_gt_fy"])
def test_known_points_land_in_expected_pixels(renderer, tmp_path, K):
    """A camera-facing card whose edges project to x.75 (left/top) and x.25 (right/bottom): any half-pixel error
    in the principal-point convention, a flipped shift_y or a wrong fy changes the covered rows/columns."""
    spec = demo_spec(tmp_path, n_objects=1, n_views=1, width=W, height=H, samples=4, K=K, hdri=False)
    T_world_cam = look_at(np.array([0.05, -0.03, 0.5]), np.array([0.0, 0.0, 0.0]))
    z = 0.3  # card plane in the camera frame (the floor is ~0.5 m away)
    u_l, u_r, v_t, v_b = 12.75, 41.25, 9.75, 30.25
    corners_px = np.array([[u_l, v_t], [u_r, v_t], [u_r, v_b], [u_l, v_b]])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    V = np.stack([(corners_px[:, 0] - cx) / fx * z, (corners_px[:, 1] - cy) / fy * z, np.full(4, z)], axis=1)
    np.testing.assert_allclose(project_points(K, V), corners_px)
    card = tmp_path / "card.obj"
    write_obj(card, V, np.array([[0, 2, 1], [0, 3, 2]]))  # object frame = camera frame
    spec.objects = [ObjectInstance(inst_id=7, obj_id=0, mesh_path=str(card), T_world_obj=T_world_cam,
                                   material=MaterialSpec(base_color=(0.9, 0.1, 0.1)))]
    spec.camera.T_world_cam = T_world_cam[None]
    out = renderer.render(spec)
    rows, cols = np.nonzero(out["instance"][0] == 7)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (10, 30, 13, 41)
    assert len(rows) == 21 * 29  # a full rectangle
    # Planar depth, not ray length: the same z at the centre and the corners of the card.
    np.testing.assert_allclose(out["depth"][0][rows, cols], z, atol=2e-6)
    # And a known 3D point (the card's centre) lands in the pixel project_points predicts.
    p_world = transform_points(T_world_cam, V.mean(0, keepdims=True))
    u, v = project_points(K, transform_points(invert_T(T_world_cam), p_world))[0]
    assert out["instance"][0][int(round(v)), int(round(u))] == 7


# ---------------------------------------------------------------------------------------- 3. contract + misses
def test_output_contract(rendered):
    spec, out, timings = rendered
    V, I = spec.num_views, len(spec.objects)
    assert set(out) == set(CONTRACT)
    for key, (shape, dtype) in CONTRACT.items():
        assert out[key].shape == shape(V, I), key
        assert out[key].dtype == dtype, key
    ids = {o.inst_id for o in spec.objects}
    assert set(np.unique(out["instance"]).tolist()) <= ids | {0}
    on = out["instance"] > 0
    assert on.any()
    assert out["uv"][on].min() >= 0.0 and out["uv"][on].max() <= 1.0
    assert np.all(out["uv"][~on] == 0)
    assert np.all(out["depth"][on] > 0)
    assert set(timings) >= {"build", "render", "extract", "cleanup", "total"}
    assert all(t >= 0 for t in timings.values())


def test_versions(renderer):
    import bpy

    v = renderer.versions()
    assert v["bpy"] == bpy.app.version_string and v["cycles_device"] in ("CPU", "CUDA", "OPTIX", "HIP", "ONEAPI")
    assert v["cycles_device_names"]  # the CPU's model, or the GPUs' names


def test_depth_zero_where_nothing_is_hit(renderer, tmp_path):
    spec = demo_spec(tmp_path, n_objects=2, n_views=1, width=W, height=H, samples=4)
    # From 10 cm above the floor centre straight up: the walls (35 cm away, 25 cm high) are outside the view.
    spec.camera.T_world_cam = look_at(np.array([0.0, 0.0, 0.1]), np.array([0.0, 0.0, 1.0]), up=(0.0, 1.0, 0.0))[None]
    out = renderer.render(spec)
    assert np.all(out["depth"] == 0)
    assert np.all(out["instance"] == 0)
    assert np.all(out["normal"] == 0) and np.all(out["uv"] == 0)
    assert out["rgb"].max() > 0  # the sky is visible in the colour image


# ------------------------------------------------------------------------------------------- 4. reproducibility
def test_same_spec_same_seed_same_output(renderer, tmp_path):
    spec = demo_spec(tmp_path, n_objects=3, n_views=2, width=W, height=H, samples=8, denoise=True, seed=11)
    a = renderer.render(spec)
    b = renderer.render(spec)
    for key in ("instance", "depth", "uv", "normal", "px_count_all"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # Cycles' CPU path tracing and OpenImageDenoise are deterministic for a fixed seed (measured: bit-identical).
    np.testing.assert_array_equal(a["rgb"], b["rgb"])
    # A different Cycles seed changes the noise, not the geometry.
    spec.render.seed = 12
    c = renderer.render(spec)
    np.testing.assert_array_equal(a["instance"], c["instance"])
    assert not np.array_equal(a["rgb"], c["rgb"])


# ------------------------------------------------------------------------------------------------- 5. normals
def test_normals_unit_in_camera_frame(rendered):
    spec, out, _ = rendered
    for v in range(spec.num_views):
        n, d = out["normal"][v], out["depth"][v]
        hit = d > 0
        np.testing.assert_allclose(np.linalg.norm(n[hit], axis=-1), 1.0, atol=1e-5)
        assert np.all(n[~hit] == 0)
        # Visible surfaces face the camera: n . (ray direction) < 0.
        K = spec.camera.K
        rows, cols = np.nonzero(hit)
        rays = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(len(rows))], axis=1)
        assert (np.einsum("ij,ij->i", n[hit], rays) < 0).mean() > 0.99
        # The floor's normal is the world z axis seen from the camera: R_cam_world @ (0, 0, 1). Floor pixels are
        # those whose back-projected depth lands at world z ~ 0 (not on an object).
        T = spec.camera.T_world_cam[v]
        P_cam = np.stack([(cols - K[0, 2]) / K[0, 0] * d[hit], (rows - K[1, 2]) / K[1, 1] * d[hit], d[hit]], axis=1)
        z_world = transform_points(T, P_cam)[:, 2]
        floor = np.zeros_like(hit)
        floor[rows, cols] = np.abs(z_world) < 1e-3
        floor &= (out["instance"][v] == 0) & erode(floor)
        assert floor.sum() > 100
        expected = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        np.testing.assert_allclose(n[floor], np.broadcast_to(expected, n[floor].shape), atol=1e-4)


# ------------------------------------------------------------------------------ anti-aliased RGB, GPU fallback
def test_antialiased_rgb_keeps_exact_aux_passes(renderer, rendered):
    """filter_width > 0.01: RGB gets a wide pixel filter, the aux passes a second 1-sample, pixel-centre call."""
    spec, out, _ = rendered
    assert spec.render.filter_width == 0.01  # demo_spec's default: point-sampled
    aa = renderer.render(dataclasses.replace(spec, render=dataclasses.replace(spec.render, filter_width=1.5)))
    assert renderer.versions()["filter_width"] == "1.5"  # the spec's setting reached Cycles
    for key in ("instance", "depth", "uv", "px_count_all"):
        np.testing.assert_array_equal(aa[key], out[key], err_msg=key)
    np.testing.assert_allclose(aa["normal"], out["normal"], atol=1e-6)
    assert not np.array_equal(aa["rgb"], out["rgb"])


def test_antialiased_rgb_blends_silhouettes_mask_stays_exact(renderer, tmp_path):
    """A white object on a near-black box: with the 1.5 px Blackman-Harris filter, pixels just outside the exact
    silhouette take up some of the object's colour (brighter than any background pixel far from the object, darker
    than the object); point-sampled (width 0), none does. The instance mask is identical in both."""
    from scipy import ndimage

    spec = demo_spec(tmp_path, n_objects=1, n_views=1, width=64, height=48, samples=4, hdri=False, textured=False)
    spec.objects[0].material = MaterialSpec(base_color=(0.9, 0.9, 0.9), roughness=1.0)
    spec.box.floor_material = spec.box.wall_material = MaterialSpec(base_color=(0.02, 0.02, 0.02))
    point = renderer.render(dataclasses.replace(spec, render=dataclasses.replace(spec.render, filter_width=0)))
    assert renderer.filter_width == 0.01  # what filter_width=0 becomes
    aa = renderer.render(dataclasses.replace(spec, render=dataclasses.replace(spec.render, filter_width=1.5)))
    np.testing.assert_array_equal(aa["instance"], point["instance"])
    np.testing.assert_array_equal(aa["depth"], point["depth"])
    mask = point["instance"][0] == spec.objects[0].inst_id
    ring = ndimage.binary_dilation(mask) & ~mask  # background pixels touching the silhouette
    far = ~ndimage.binary_dilation(mask, iterations=3)
    assert mask.sum() > 100 and ring.sum() > 30
    bright = {}
    for name, out in (("point", point), ("aa", aa)):
        lum = out["rgb"][0].astype(np.float64).mean(axis=-1)
        bg_max, obj_median = lum[far].max(), np.median(lum[mask])
        assert obj_median > bg_max + 50  # a high-contrast silhouette
        bright[name] = int(((lum[ring] > bg_max + 10) & (lum[ring] < obj_median)).sum())
    assert bright["point"] == 0, bright
    assert bright["aa"] >= 0.1 * ring.sum(), (bright, int(ring.sum()))


def test_gpu_request_falls_back_to_cpu(renderer, tmp_path, capsys):
    spec = demo_spec(tmp_path, n_objects=1, n_views=1, width=32, height=24, samples=2, hdri=False)
    spec.render = dataclasses.replace(spec.render, device="CUDA")
    capsys.readouterr()
    out = renderer.render(spec)
    assert out["rgb"].shape == (1, 24, 32, 3)
    err = capsys.readouterr().err
    if renderer.last_device == "CPU":  # no CUDA device on this machine: one line says so, once
        assert "render.device CUDA: no Cycles GPU device found (CUDA: " in err and "rendering on the CPU" in err
        renderer.render(spec)
        assert "no Cycles GPU device" not in capsys.readouterr().err
    spec.render = dataclasses.replace(spec.render, device="CPU")
    renderer.render(spec)
    assert renderer.last_device == "CPU" and renderer.versions()["cycles_device"] == "CPU"


def _gpu_backend() -> str:
    """The backend ``render.device = "GPU"`` would use here, "CPU" without one (probes Cycles' preferences)."""
    import bpy

    from blender_scenes.devices import choose_device

    return choose_device(bpy.context.preferences.addons["cycles"].preferences, "GPU").backend


def test_gpu_render_where_a_gpu_exists(renderer, tmp_path):
    """A real GPU render: the same geometry passes as the CPU's (path-traced RGB differs in noise only)."""
    if _gpu_backend() == "CPU":
        pytest.skip("no Cycles GPU device (OptiX, CUDA, HIP, Metal, oneAPI) on this machine")
    spec = demo_spec(tmp_path, n_objects=2, n_views=1, width=W, height=H, samples=4, hdri=False)
    spec.render = dataclasses.replace(spec.render, device="CPU")
    cpu = renderer.render(spec)
    spec.render = dataclasses.replace(spec.render, device="GPU")
    gpu = renderer.render(spec)
    assert renderer.last_device != "CPU" and renderer.versions()["cycles_device_names"]
    same = cpu["instance"] == gpu["instance"]
    assert same.mean() > 0.99  # silhouettes: a few edge pixels may flip with the GPU's float rounding
    both = same & (cpu["depth"] > 0)
    np.testing.assert_allclose(gpu["depth"][both], cpu["depth"][both], atol=1e-4)
    assert np.abs(gpu["rgb"].astype(float).mean() - cpu["rgb"].astype(float).mean()) < 10


def test_scene_data_is_cleaned_up(renderer, tmp_path):
    import bpy

    before = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "materials", "images", "lights", "worlds")}
    spec = demo_spec(tmp_path, n_objects=3, n_views=1, width=32, height=24, samples=2)
    renderer.render(spec)
    after = {k: len(getattr(bpy.data, k)) for k in before}
    assert after == before
    assert after["objects"] == 1 and after["meshes"] == 0  # only the camera persists


def test_make_T_pose_is_respected(renderer, tmp_path):
    """Moving an object by a known translation moves its mask by the projected amount (T_world_obj is used)."""
    spec = demo_spec(tmp_path, n_objects=1, n_views=1, width=W, height=H, samples=2, hdri=False, textured=False)
    spec.camera.T_world_cam = look_at(np.array([0.0, -0.001, 0.5]), np.zeros(3))[None]
    o = spec.objects[0]
    a = renderer.render(spec)["instance"][0] == o.inst_id
    o.T_world_obj = make_T(np.eye(3), [0.05, 0.0, 0.0]) @ o.T_world_obj
    b = renderer.render(spec)["instance"][0] == o.inst_id
    shift = np.nonzero(b)[1].mean() - np.nonzero(a)[1].mean()
    # World +x is image +u here (camera above, image up = world +y); 5 cm at ~0.45 m depth.
    z = 0.5 - o.T_world_obj[2, 3]
    assert shift == pytest.approx(spec.camera.K[0, 0] * 0.05 / z, rel=0.1)


# ------------------------------------------------------------------------------------------------ PBR materials
# The Principled BSDF's node tree (colour / roughness / metallic maps, a tangent-space Normal Map with DirectX's green
# flipped, a bump from a height map or from the base colour's luminance, tiled UVs); the maps change the RGB only.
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
                                           metallic_map=tiles.roughness, normal_convention="dx"))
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
