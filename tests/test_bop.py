"""BOP interoperability: export (generator.formats.bop_export) -> read back (trainer.data.bop), checked against the BOP
format document.

Reference: https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md ([BOP-fmt]) and how
bop_toolkit_lib/inout.py and misc.calc_2d_bbox read/compute the files.
"""

import json
import shutil
import struct

import numpy as np
import pytest
from PIL import Image

from generator.cli import main as cli_main
from generator.core.conventions import make_T, project_points, transform_points
from generator.core.meshio import load_obj
from generator.errors import UserError
from generator.formats import bop_export as gbop
from generator.formats.bop_export import (
    EXPORT_MARKER,
    bbox_to_bop,
    choose_depth_scale,
    export_bop,
    mesh_diameter,
    vertex_normals,
    write_ply,
)
from generator.formats.shards import Dataset, open_dataset
from generator.testing import edit_dataset_info, make_fake_dataset
from trainer.data.bop import BopDataset, BopFormatError, bbox_from_bop, load_ply, open_any, read_ply

ANN_COLUMNS = ("scene_id", "view_id", "K", "T_world_cam", "inst_frame", "inst_id", "obj_id", "T_cam_obj",
               "bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    # Two shards of two scenes x two views: BOP scene = shard, so each BOP scene holds two of our scenes.
    return make_fake_dataset(tmp_path_factory.mktemp("bop-src") / "ds", shards=2, width=64, height=48,
                             scenes_per_shard=2, views_per_scene=2, objects_per_scene=(2, 4), seed=3)


@pytest.fixture(scope="module")
def out(src, tmp_path_factory):
    o = tmp_path_factory.mktemp("bop-out") / "bop"
    summary = export_bop(src, o, progress=False)
    assert summary.scenes == 2 and summary.images == open_dataset(src).num_frames
    return o


def _png(path):
    with Image.open(path) as im:
        return np.asarray(im)


def _calc_2d_bbox(mask):
    """bop_toolkit misc.calc_2d_bbox on a mask's pixels: [x_min, y_min, x_max - x_min, y_max - y_min]."""
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


# -------------------------------------------------------------------------------------------------- round trip
def test_round_trip_annotations(src, out):
    ours, theirs = open_dataset(src), BopDataset(out, "train_pbr")
    assert theirs.shard_indices == ours.shard_indices  # BOP scene_id = shard index
    for s in ours.shards():
        b = theirs.shard(s.index)
        assert b.num_frames == s.num_frames and b.image_size == s.image_size
        assert b.im_ids.tolist() == list(range(s.num_frames))  # im_id = frame index
        a1, a2 = s.annotations, b.annotations
        for k in ANN_COLUMNS:
            x, y = getattr(a1, k), getattr(a2, k)
            assert x.dtype == y.dtype and x.shape == y.shape, k
            if k in ("T_world_cam", "T_cam_obj"):
                np.testing.assert_allclose(y, x, rtol=0, atol=1e-12, err_msg=k)  # mm floats, back to metres
            else:
                np.testing.assert_array_equal(y, x, err_msg=k)
    # our scene_id / view_id come back too (two scenes per BOP scene folder)
    assert len(set(theirs.shard(0).annotations.scene_id.tolist())) == 2


def test_round_trip_images(src, out):
    ours, theirs = open_dataset(src), BopDataset(out)
    for shard, f in ours.frames():
        a = ours.shard(shard).read_images(f)
        b = theirs.shard(shard).read_images(f)
        assert set(b) == {"rgb", "depth", "instance"}  # no uv / normal from BOP data
        assert b["rgb"].dtype == np.uint8 and b["instance"].dtype == np.uint16 and b["depth"].dtype == np.float32
        np.testing.assert_array_equal(b["rgb"], a["rgb"])  # PNG is lossless
        np.testing.assert_array_equal(b["instance"], a["instance"])  # mask_visib composed == our instance mask
        scene = out / "train_pbr" / f"{shard:06d}"
        scale = json.loads((scene / "scene_camera.json").read_text())[str(f)]["depth_scale"]
        stored = _png(scene / "depth" / f"{f:06d}.png").astype(np.float64)
        d_mm = a["depth"].astype(np.float64) * 1000.0
        assert np.all(np.abs(stored * scale - d_mm) <= scale / 2 + 1e-9)  # depth_mm = stored * depth_scale
        np.testing.assert_array_equal(stored > 0, a["depth"] > 0)
        # the reader's float32 metres: the same, up to float32 rounding of the result
        assert np.all(np.abs(b["depth"].astype(np.float64) * 1000.0 - d_mm) <= scale / 2 + 1e-4)
    fr = theirs.read_frame(1, 0)
    assert fr.shard == 1 and fr.index == 0 and len(fr.annotation.instances) > 0


def test_masks_full_contains_visible_and_counts(src, out):
    ours = open_dataset(src)
    for s in ours.shards():
        scene = out / "train_pbr" / f"{s.index:06d}"
        info = json.loads((scene / "scene_gt_info.json").read_text())
        for f in range(s.num_frames):
            fa = s.frame_annotation(f)
            depth = _png(scene / "depth" / f"{f:06d}.png")
            for gt_id, inst in enumerate(sorted(fa.instances, key=lambda i: i.inst_id)):
                full = _png(scene / "mask" / f"{f:06d}_{gt_id:06d}.png")
                vis = _png(scene / "mask_visib" / f"{f:06d}_{gt_id:06d}.png")
                assert full.dtype == np.uint8 and set(np.unique(full)) <= {0, 255} and set(np.unique(vis)) <= {0, 255}
                assert not np.any((vis > 0) & (full == 0))  # mask contains mask_visib
                assert int((full > 0).sum()) == inst.px_count_all  # the rasterised silhouette our counts come from
                assert int((vis > 0).sum()) == inst.px_count_visib
                e = info[str(f)][gt_id]
                assert e["px_count_valid"] == int(((full > 0) & (depth > 0)).sum())
            assert not (scene / "mask" / f"{f:06d}_{len(fa.instances):06d}.png").exists()


# ------------------------------------------------------------------------------------ the BOP format, key by key
def test_exported_files_follow_bop_format_document(src, out):
    ds = open_dataset(src)
    # camera.json: what bop_toolkit's inout.load_cam_params reads
    cam = json.loads((out / "camera.json").read_text())
    assert set(cam) == {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"}
    K0 = ds.shard(0).annotations.K[0]
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == (K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
    assert (cam["height"], cam["width"]) == ds.shard(0).image_size

    # A known instance: shard 1, frame 1, the first GT.
    scene = out / "train_pbr" / "000001"
    gt_text = (scene / "scene_gt.json").read_text()
    assert gt_text.startswith('{\n  "0": [')  # bop_toolkit save_json layout: one im_id per line
    scene_gt = json.loads(gt_text)
    scene_camera = json.loads((scene / "scene_camera.json").read_text())
    scene_gt_info = json.loads((scene / "scene_gt_info.json").read_text())
    n = ds.shard(1).num_frames
    assert set(scene_gt) == set(scene_camera) == set(scene_gt_info) == {str(i) for i in range(n)}
    fa = ds.frame_annotation(1, 1)
    inst = sorted(fa.instances, key=lambda i: i.inst_id)[0]
    gt = scene_gt["1"][0]
    assert set(gt) == {"cam_R_m2c", "cam_t_m2c", "obj_id"} and gt["obj_id"] == inst.obj_id
    assert len(gt["cam_R_m2c"]) == 9 and len(gt["cam_t_m2c"]) == 3
    np.testing.assert_allclose(np.reshape(gt["cam_R_m2c"], (3, 3)), inst.T_cam_obj[:3, :3], atol=0)  # row-major
    np.testing.assert_allclose(gt["cam_t_m2c"], 1000.0 * inst.T_cam_obj[:3, 3], rtol=1e-15)  # mm

    c = scene_camera["1"]
    assert set(c) == {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"}
    assert len(c["cam_K"]) == 9 and len(c["cam_R_w2c"]) == 9 and len(c["cam_t_w2c"]) == 3
    np.testing.assert_array_equal(np.reshape(c["cam_K"], (3, 3)), fa.K)  # same pixel convention: no shift
    T_cam_world = make_T(np.reshape(c["cam_R_w2c"], (3, 3)), np.asarray(c["cam_t_w2c"]) / 1000.0)
    np.testing.assert_allclose(T_cam_world @ fa.T_world_cam, np.eye(4), atol=1e-12)
    assert c["depth_scale"] == cam["depth_scale"] == choose_depth_scale(gbop_max_depth(ds))

    info = scene_gt_info["1"][0]
    assert set(info) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"}
    vis = _png(scene / "mask_visib" / "000001_000000.png") > 0
    if vis.any():
        assert info["bbox_visib"] == _calc_2d_bbox(vis)  # bop_toolkit's box convention
    else:
        assert info["bbox_visib"] == [-1, -1, -1, -1]
    assert info["px_count_visib"] == int(vis.sum())
    assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])

    # P_m2i = K [R_m2c, t_m2c] on the PLY model (mm) gives our projected-mesh box: models and t agree in mm.
    V_mm, _, _ = load_ply(out / "models" / f"obj_{inst.obj_id:06d}.ply")
    uv = project_points(np.reshape(c["cam_K"], (3, 3)),
                        V_mm @ np.reshape(gt["cam_R_m2c"], (3, 3)).T + np.asarray(gt["cam_t_m2c"]))
    x0, y0 = np.floor(uv.min(0) + 0.5).astype(int)
    x1, y1 = np.floor(uv.max(0) + 0.5).astype(int)
    assert info["bbox_obj"] == [x0, y0, x1 - x0, y1 - y0]

    # Depth: uint16 PNG, stored * depth_scale = mm (read as bop_toolkit reads it, with imageio when installed)
    depth_png = scene / "depth" / "000001.png"
    imageio = pytest.importorskip("imageio.v2")
    raw = imageio.imread(depth_png)
    assert raw.dtype == np.uint16 and raw.shape == ds.shard(1).image_size
    d_m = ds.shard(1).read_images(1, ("depth",))["depth"]
    px = np.argwhere(d_m > 0)[0]
    assert abs(raw[tuple(px)] * c["depth_scale"] - 1000.0 * d_m[tuple(px)]) <= c["depth_scale"] / 2 + 1e-6

    # models_info.json and the PLYs: millimetres, normals, per-vertex texture coordinates
    models_info = json.loads((out / "models" / "models_info.json").read_text())
    assert set(models_info) == {str(k) for k in ds.objects}
    for k, o in ds.objects.items():
        mi = models_info[str(k)]
        # symmetry is null in our dataset.json: detected from the model (test_models_info_symmetries_detected)
        assert set(mi) - {"symmetries_discrete", "symmetries_continuous"} == {
            "diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}
        assert mi["diameter"] == pytest.approx(1000.0 * o["diameter_m"], rel=1e-5)
        m = read_ply(out / "models" / f"obj_{k:06d}.ply")
        assert mesh_diameter(m.vertices) == pytest.approx(1000.0 * o["diameter_m"], rel=1e-5)
        np.testing.assert_allclose([mi["min_x"], mi["min_y"], mi["min_z"]], 1000.0 * np.asarray(o["bbox_min"]),
                                   atol=1e-3)
        np.testing.assert_allclose(mi["size_x"], 1000.0 * (o["bbox_max"][0] - o["bbox_min"][0]), atol=1e-3)
        assert m.normals is not None and np.allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-5)
        assert m.uv is not None
    header = (out / "models" / "obj_000001.ply").read_bytes().split(b"end_header")[0].decode()
    assert "format ascii 1.0" in header and "property list uchar int vertex_indices" in header
    for prop in ("x", "y", "z", "nx", "ny", "nz", "texture_u", "texture_v"):
        assert f"property float {prop}\n" in header


def gbop_max_depth(ds):
    return max(float(s.read_images(f, ("depth",))["depth"].max()) for s in ds.shards() for f in range(s.num_frames))


def test_depth_scale_rule():
    assert choose_depth_scale(0.0) == 0.1
    assert choose_depth_scale(0.5) == 0.1  # BOP's PBR convention when it fits
    assert choose_depth_scale(6.5535) == 0.1  # 65535 * 0.1 mm, the largest that fits
    assert choose_depth_scale(6.56) == 0.25
    assert choose_depth_scale(16.0) == 0.25
    assert choose_depth_scale(17.0) == 0.5
    assert choose_depth_scale(60.0) == 1.0
    with pytest.raises(ValueError):
        choose_depth_scale(1e5)
    with pytest.raises(ValueError):
        choose_depth_scale(float("nan"))


def test_symmetries_mm_out_metres_back():
    from generator.formats.bop_read import _symmetry_m

    T = np.eye(4)
    T[:3, :3] = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]
    T[:3, 3] = [0.0, 0.0, 0.02]  # metres, project units
    sym = {"symmetries_discrete": [T.tolist()], "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0.01]}]}
    info = gbop.models_info_entry(np.array([[0.0, 0, 0], [10, 20, 30]]), sym)
    assert info["symmetries_discrete"][0][11] == pytest.approx(20.0) and len(info["symmetries_discrete"][0]) == 16
    assert info["symmetries_continuous"][0]["offset"] == pytest.approx([0, 0, 10.0])  # mm
    back = _symmetry_m(info)
    np.testing.assert_allclose(back["symmetries_discrete"][0], T)
    assert back["symmetries_continuous"][0]["offset"] == pytest.approx([0, 0, 0.01])
    assert "symmetries_discrete" not in gbop.models_info_entry(np.zeros((2, 3)), None)


def test_models_info_symmetries_detected(src, out):
    """dataset.json's symmetry is null for every object: export-bop detects them from the models (the fixture's
    procedural boxes, cylinders, capsules, ellipsoids), writes them in mm, and the BOP reader gives them back in m."""
    ds = open_dataset(src)
    mi = json.loads((out / "models" / "models_info.json").read_text())
    marker = json.loads((out / EXPORT_MARKER).read_text())
    back = BopDataset(out).objects
    kinds = set()
    for k, o in ds.objects.items():
        e = mi[str(k)]
        assert marker["objects"][str(k)]["symmetry"] == "detected"
        for T in e.get("symmetries_discrete", []):
            assert len(T) == 16 and T[12:] == [0.0, 0.0, 0.0, 1.0]  # flattened row-major 4x4
        if "cylinder" in o["name"]:  # trimesh's cylinder: about z, 24 sections (continuous at 1 % of the diameter)
            kinds.add("cylinder")
            (c,) = e["symmetries_continuous"]
            assert c["axis"] == [0.0, 0.0, 1.0] and c["offset"] == pytest.approx([0, 0, 0], abs=1e-6)  # mm
            (flip,) = e["symmetries_discrete"]  # end over end
            assert np.reshape(flip, (4, 4))[2, 2] == pytest.approx(-1.0)
            assert back[k]["symmetry"]["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
        if "box" in o["name"]:  # three different sides: the three flips, no axis
            kinds.add("box")
            assert "symmetries_continuous" not in e and len(e["symmetries_discrete"]) == 3
            for T in e["symmetries_discrete"]:
                T = np.reshape(T, (4, 4))
                assert np.allclose(np.abs(T[:3, :3]), np.eye(3)) and np.isclose(np.trace(T[:3, :3]), -1.0)
                assert np.allclose(T[:3, 3], 0, atol=1e-6)
            assert len(back[k]["symmetry"]["symmetries_discrete"]) == 3
    assert kinds == {"cylinder", "box"}


def test_dataset_symmetry_wins_and_detection_can_be_off(src, tmp_path):
    t = tmp_path / "sym"
    shutil.copytree(src, t, ignore=shutil.ignore_patterns(".procedural"))
    given = {"symmetries_continuous": [{"axis": [1.0, 0.0, 0.0], "offset": [0.0, 0.001, 0.0]}]}  # metres
    info = edit_dataset_info(t, lambda d: d["objects"][0].update(symmetry=given))
    first = info["objects"][0]["obj_id"]
    o = tmp_path / "sym-out"
    export_bop(t, o, progress=False)
    mi = json.loads((o / "models" / "models_info.json").read_text())
    assert mi[str(first)]["symmetries_continuous"] == [{"axis": [1.0, 0.0, 0.0], "offset": [0.0, 1.0, 0.0]}]  # mm
    assert "symmetries_discrete" not in mi[str(first)]  # dataset.json's, not the detected flips
    assert json.loads((o / EXPORT_MARKER).read_text())["objects"][str(first)]["symmetry"] == "dataset.json"
    o2 = tmp_path / "sym-off"
    export_bop(t, o2, progress=False, symmetries="dataset")
    mi2 = json.loads((o2 / "models" / "models_info.json").read_text())
    assert mi2[str(first)] == mi[str(first)]
    others = [v for k, v in mi2.items() if k != str(first)]
    assert not any("symmetries_discrete" in v or "symmetries_continuous" in v for v in others)
    with pytest.raises(UserError, match="symmetries"):
        export_bop(t, tmp_path / "x", progress=False, symmetries="paper")


def test_bbox_conversion_round_trip():
    for b in ([3, 4, 10, 7], [0, 0, 1, 1], [-1, -1, 0, 0], [-5, 2, 30, 40]):
        assert bbox_from_bop(bbox_to_bop(np.array(b))).tolist() == b
    assert bbox_to_bop(np.array([-1, -1, 0, 0])) == [-1, -1, -1, -1]  # BOP's empty box
    assert bbox_to_bop(np.array([3, 4, 1, 1])) == [3, 4, 0, 0]  # one pixel: x_max - x_min = 0


# ----------------------------------------------------------------------------------------------------- the PLY
def _tiny_mesh():
    V = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30]], dtype=np.float64)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [0, 1], [0.5, 0.5]])
    return V, F, uv


@pytest.mark.parametrize("binary", [False, True])
def test_ply_writer_reader_round_trip(tmp_path, binary):
    V, F, uv = _tiny_mesh()
    N = vertex_normals(V, F)
    p = tmp_path / "m.ply"
    write_ply(p, V, F, normals=N, uv=uv, texture_file="m.png", binary=binary, comments=("hello",))
    m = read_ply(p)
    np.testing.assert_array_equal(m.vertices, V.astype(np.float32))
    np.testing.assert_array_equal(m.faces, F)
    np.testing.assert_allclose(m.normals, N, atol=1e-6)
    np.testing.assert_allclose(m.uv, uv, atol=1e-7)
    assert m.texture_file == "m.png" and "hello" in m.comments
    assert not list(tmp_path.glob(".*tmp"))  # written via a temporary file, renamed


def test_ply_reader_reads_exported_models_both_formats(src, out, tmp_path):
    ds = open_dataset(src)
    o2 = tmp_path / "bin"
    export_bop(src, o2, ply_format="binary", progress=False)
    assert b"binary_little_endian" in (o2 / "models" / "obj_000002.ply").read_bytes()[:200]
    for k in ds.objects:
        V, F, uv = load_obj(ds.object_mesh_path(k))
        for root in (out, o2):
            b = BopDataset(root)
            Vm, Fm, uvm = b.load_object_mesh(k)  # metres
            np.testing.assert_allclose(Vm, V, atol=1e-7)
            np.testing.assert_array_equal(Fm, F)
            np.testing.assert_allclose(uvm, uv, atol=1e-6)
            assert b.object_mesh_path(k).suffix == ".ply"
            assert b.objects[k]["diameter_m"] == pytest.approx(ds.objects[k]["diameter_m"], rel=1e-5)
            assert b.objects[k]["name"] == ds.objects[k]["name"]


def test_ply_reader_hand_written(tmp_path):
    # ASCII: a quad and a triangle, u/v names, an extra element and an unused property, CRLF line ends.
    text = ("ply\r\nformat ascii 1.0\r\ncomment TextureFile tex.png\r\nelement vertex 5\r\n"
            "property float x\r\nproperty float y\r\nproperty float z\r\nproperty uchar red\r\n"
            "property float u\r\nproperty float v\r\nelement face 2\r\nproperty list uchar int vertex_indices\r\n"
            "element edge 1\r\nproperty int vertex1\r\nproperty int vertex2\r\nend_header\r\n"
            "0 0 0 255 0 0\r\n1 0 0 255 1 0\r\n1 1 0 255 1 1\r\n0 1 0 255 0 1\r\n0.5 0.5 1 255 0.5 0.5\r\n"
            "4 0 1 2 3\r\n3 0 1 4\r\n0 1\r\n")
    p = tmp_path / "a.ply"
    p.write_bytes(text.encode())
    m = read_ply(p)
    assert m.vertices.shape == (5, 3) and m.texture_file == "tex.png"
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4]])  # quad fan-triangulated
    np.testing.assert_allclose(m.uv[4], [0.5, 0.5])
    assert m.normals is None

    # Binary big endian with doubles and a per-face texcoord (no per-vertex UV): un-welded to per-vertex.
    head = (b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
            b"property double z\nelement face 1\nproperty list uchar uint vertex_indices\n"
            b"property list uchar float texcoord\nend_header\n")
    body = struct.pack(">9d", 0, 0, 0, 2, 0, 0, 0, 3, 0)
    body += struct.pack(">B3I", 3, 0, 1, 2) + struct.pack(">B6f", 6, 0, 0, 1, 0, 0, 1)
    q = tmp_path / "b.ply"
    q.write_bytes(head + body)
    m = read_ply(q)
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [2, 0, 0], [0, 3, 0]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2]])
    np.testing.assert_allclose(m.uv, [[0, 0], [1, 0], [0, 1]])

    bad = tmp_path / "c.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                    b"property float z\nend_header\n0 0 0\n")
    with pytest.raises(BopFormatError, match="ends inside"):
        read_ply(bad)
    with pytest.raises(BopFormatError, match="not a PLY"):
        (tmp_path / "d.ply").write_bytes(b"solid x\n")
        read_ply(tmp_path / "d.ply")


def test_vertex_normals_and_diameter_reference():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    N = vertex_normals(m.vertices, m.faces)
    radial = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", N, radial) > 0.99)  # outward, close to radial on a sphere
    rng = np.random.default_rng(0)
    V = rng.normal(size=(300, 3))
    brute = np.max(np.linalg.norm(V[:, None] - V[None], axis=-1))
    assert mesh_diameter(V) == pytest.approx(brute, rel=1e-12)
    # all 3000 points on the hull (an ellipsoid's surface): the pruned path, against all pairs
    E = rng.normal(size=(3000, 3))
    E = E / np.linalg.norm(E, axis=1, keepdims=True) * [30.0, 20.0, 10.0]
    brute = max(np.max(np.linalg.norm(E[i:i + 500, None] - E[None], axis=-1)) for i in range(0, 3000, 500))
    assert mesh_diameter(E) == pytest.approx(brute, rel=1e-12)


# ------------------------------------------------------------------------------ a LineMOD-like BOP folder, open_any
def _lm_like(root):
    """A minimal folder laid out like BOP's ``lm``: camera.json, models/ (+ symmetries), test/000001/, no
    cam_R_w2c, depth_scale 1.0, PNG images, boxes as bop_toolkit writes them."""
    (root / "models").mkdir(parents=True)
    V, F, uv = _tiny_mesh()
    write_ply(root / "models" / "obj_000003.ply", V, F, normals=vertex_normals(V, F))
    (root / "camera.json").write_text(json.dumps({"cx": 3.5, "cy": 2.5, "depth_scale": 1.0, "fx": 500.0,
                                                  "fy": 500.0, "height": 6, "width": 8}))
    sym = {"axis": [0, 0, 1], "offset": [0, 0, 10]}
    (root / "models" / "models_info.json").write_text(json.dumps({"3": {
        "diameter": 37.4, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 10, "size_y": 20, "size_z": 30,
        "symmetries_continuous": [sym]}}))
    sc = root / "test" / "000001"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (sc / sub).mkdir(parents=True)
    K = [500.0, 0, 3.5, 0, 500.0, 2.5, 0, 0, 1]
    R = np.eye(3).reshape(-1).tolist()
    # im_ids 4 and 9 (not 0..n-1): frame 0 -> im 4, frame 1 -> im 9.
    (sc / "scene_camera.json").write_text(json.dumps({"4": {"cam_K": K, "depth_scale": 1.0},
                                                      "9": {"cam_K": K, "depth_scale": 1.0}}))
    (sc / "scene_gt.json").write_text(json.dumps({
        "4": [{"cam_R_m2c": R, "cam_t_m2c": [1.0, 2.0, 800.0], "obj_id": 3}],
        "9": [{"cam_R_m2c": R, "cam_t_m2c": [0.0, 0.0, 900.0], "obj_id": 3}]}))
    (sc / "scene_gt_info.json").write_text(json.dumps({
        "4": [{"bbox_obj": [1, 1, 2, 1], "bbox_visib": [1, 1, 2, 1], "px_count_all": 6, "px_count_valid": 6,
               "px_count_visib": 6, "visib_fract": 1.0}],
        "9": [{"bbox_obj": [2, 2, 1, 1], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 4, "px_count_valid": 4,
               "px_count_visib": 0, "visib_fract": 0.0}]}))
    for im_id, vis in ((4, (slice(1, 3), slice(1, 4))), (9, (slice(0, 0), slice(0, 0)))):
        Image.fromarray(np.full((6, 8, 3), 40 + im_id, np.uint8)).save(sc / "rgb" / f"{im_id:06d}.png")
        Image.fromarray(np.full((6, 8), 812, np.uint16)).save(sc / "depth" / f"{im_id:06d}.png")
        m = np.zeros((6, 8), np.uint8)
        m[vis] = 255
        Image.fromarray(m).save(sc / "mask_visib" / f"{im_id:06d}_000000.png")
        Image.fromarray(m).save(sc / "mask" / f"{im_id:06d}_000000.png")
    return root


def test_reads_lm_like_bop_folder(tmp_path):
    ds = open_any(_lm_like(tmp_path / "lm"))  # its only split, "test"
    assert isinstance(ds, BopDataset) and ds.split == "test" and ds.shard_indices == [1]
    o = ds.objects[3]
    assert o["name"] == "bowl" and o["diameter_m"] == pytest.approx(0.0374)  # LM's obj 3 (BOP name table), metres
    assert o["mesh"] == "models/obj_000003.ply" and o["bbox_max"] == pytest.approx([0.01, 0.02, 0.03])
    assert o["symmetry"]["symmetries_continuous"][0]["offset"] == pytest.approx([0, 0, 0.01])
    s = ds.shard(1)
    assert s.im_ids.tolist() == [4, 9] and s.frame_of(9) == 1 and s.image_size == (6, 8)
    with pytest.raises(KeyError):
        s.frame_of(5)
    a = s.annotations
    np.testing.assert_array_equal(a.T_world_cam, np.tile(np.eye(4), (2, 1, 1)))  # no cam_R_w2c: identity
    np.testing.assert_allclose(a.T_cam_obj[0, :3, 3], [0.001, 0.002, 0.8])
    assert a.bbox_visib.tolist() == [[1, 1, 3, 2], [-1, -1, 0, 0]] and a.bbox_obj[1].tolist() == [2, 2, 2, 2]
    assert a.scene_id.tolist() == [1, 1] and a.view_id.tolist() == [0, 1]
    im = ds.read_frame(1, 0).images
    assert im["rgb"][0, 0].tolist() == [44, 44, 44]
    assert im["depth"][0, 0] == pytest.approx(0.812)  # 812 * 1.0 mm
    assert im["instance"][1:3, 1:4].tolist() == [[1] * 3] * 2 and int(im["instance"].sum()) == 6
    assert ds.read_frame(1, 1).images["instance"].max() == 0
    assert list(ds.frames()) == [(1, 0), (1, 1)] and ds.num_frames == 2 and ds.incomplete() == []
    t = ds.instance_table()
    assert t["shard"].tolist() == [1, 1] and t["obj_id"].tolist() == [3, 3]
    V, F, _ = ds.load_object_mesh(3)
    assert V.max() == pytest.approx(0.03) and F.shape == (4, 3)


def test_open_any_dispatch(src, out, tmp_path):
    assert isinstance(open_any(src), Dataset)
    assert isinstance(open_any(out), BopDataset) and open_any(out).split == "train_pbr"
    lm = _lm_like(tmp_path / "lm")
    d = open_any(lm / "test")  # a split folder: root is its parent
    assert isinstance(d, BopDataset) and d.root == lm and d.split == "test"
    (lm / "train_pbr" / "000000").mkdir(parents=True)
    (lm / "train_pbr" / "000000" / "scene_camera.json").write_text("{}")
    with pytest.raises(BopFormatError, match=r"several splits \['test', 'train_pbr'\]"):
        open_any(lm)  # never a silent preference (train_pbr is synthetic, test real)
    assert open_any(lm, split="test").split == "test"
    assert open_any(lm, split="train_pbr").split == "train_pbr"
    with pytest.raises(BopFormatError, match="no split"):
        BopDataset(lm, "train_real")
    with pytest.raises(BopFormatError, match="models_eval"):
        BopDataset(lm, "test", models="models_eval")
    (tmp_path / "junk").mkdir()
    with pytest.raises(BopFormatError, match="neither"):
        open_any(tmp_path / "junk")
    with pytest.raises(FileNotFoundError):
        open_any(tmp_path / "missing")


def test_same_interface_as_dataset(src, out):
    ours, theirs = open_dataset(src), BopDataset(out)
    for name in ("root", "info", "objects", "object_mesh_path", "shard_indices", "shards", "shard", "incomplete",
                 "num_frames", "frames", "read_frame", "frame_annotation", "instance_table", "refresh"):
        assert hasattr(theirs, name), name
    for name in ("index", "num_frames", "image_size", "annotations", "frame_annotation", "read_images", "read_frame",
                 "manifest", "scenes"):
        assert hasattr(theirs.shard(0), name), name
    assert list(theirs.frames()) == list(ours.frames()) and theirs.num_frames == ours.num_frames
    t1, t2 = ours.instance_table(), theirs.instance_table()
    assert set(t1) == set(t2)
    for k in t1:
        np.testing.assert_allclose(t2[k], t1[k], atol=1e-12, err_msg=k)
    f1, f2 = ours.frame_annotation(0, 1), theirs.frame_annotation(0, 1)
    assert [i.inst_id for i in f1.instances] == [i.inst_id for i in f2.instances]
    np.testing.assert_array_equal(theirs.read_frame(0, 1, ("instance",)).images["instance"],
                                  ours.read_frame(0, 1, ("instance",)).images["instance"])


def test_trainer_instance_index_reads_bop(src, out):
    pytest.importorskip("torch")
    from trainer.data.episodes import InstanceIndex

    a, b = InstanceIndex.from_dataset(open_dataset(src)), InstanceIndex.from_dataset(BopDataset(out))
    for k in a.__dataclass_fields__:
        np.testing.assert_allclose(getattr(b, k), getattr(a, k), atol=1e-12, err_msg=k)


# --------------------------------------------------------------------------------- the CLI, refusal, resume, crash
def test_cli_export_bop(src, tmp_path, capsys):
    o = tmp_path / "cli"
    rc = cli_main(["export-bop", str(src), str(o), "--quiet", "--image-format", "jpg", "--ply-format", "binary"])
    assert rc == 0
    txt = capsys.readouterr().out
    assert "BOP train_pbr: 2 scene(s)" in txt and "depth_scale 0.1 mm" in txt
    assert (o / "train_pbr" / "000000" / "rgb" / "000000.jpg").exists()
    ours = open_dataset(src).read_frame(0, 0).images["rgb"].astype(int)
    jpg = BopDataset(o).read_frame(0, 0).images["rgb"].astype(int)
    assert jpg.shape == ours.shape and np.abs(jpg - ours).mean() < 12  # lossy, but the same image
    rc = cli_main(["export-bop", str(src), str(tmp_path / "x"), "--quiet", "--depth-scale", "0.001"])
    assert rc == 1 and "clips" in capsys.readouterr().err


def test_refuses_other_dataset_and_resumes_same(src, tmp_path):
    o = tmp_path / "o"
    export_bop(src, o, progress=False)
    again = export_bop(src, o, progress=False)  # the same dataset: unchanged scenes are skipped
    assert again.scenes == 0 and again.scenes_skipped == 2 and again.images == open_dataset(src).num_frames
    other = make_fake_dataset(tmp_path / "other", shards=1, width=32, height=24, scenes_per_shard=1,
                              views_per_scene=1, seed=11)
    with pytest.raises(UserError, match="different dataset"):
        export_bop(other, o, progress=False)
    s = export_bop(other, o, overwrite=True, progress=False)
    assert s.scenes == 1 and not (o / "train_pbr" / "000001").exists()  # the old export is gone
    assert json.loads((o / EXPORT_MARKER).read_text())["source"]["config_hash"] == open_dataset(other).info[
        "config_hash"]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="other files"):
        export_bop(src, foreign, progress=False)
    with pytest.raises(UserError, match="refusing"):
        export_bop(src, foreign, overwrite=True, progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"
    with pytest.raises(UserError, match="inside"):
        export_bop(src, src / "bop", progress=False)
    (o / EXPORT_MARKER).write_text("{not json")  # a damaged record: refused, --overwrite replaces the export
    with pytest.raises(UserError, match="unreadable"):
        export_bop(src, o, progress=False)
    assert export_bop(src, o, overwrite=True, progress=False).scenes == 2


def test_crash_leaves_complete_scenes_only_and_resumes(src, tmp_path, monkeypatch):
    o = tmp_path / "crash"
    real = gbop._save_image
    calls = {"n": 0}
    n_first_scene = None

    def flaky(path, a, **kw):
        calls["n"] += 1
        if "000001" in path.parent.parent.name and calls["n"] > n_first_scene + 3:
            raise OSError("disk full (simulated)")
        real(path, a, **kw)

    ds = open_dataset(src)
    s0 = ds.shard(0)
    n_first_scene = s0.num_frames * 2 + 2 * len(s0.annotations.inst_id)  # rgb + depth + 2 masks per GT
    monkeypatch.setattr(gbop, "_save_image", flaky)
    with pytest.raises(OSError, match="simulated"):
        export_bop(src, o, progress=False)
    split = o / "train_pbr"
    assert (split / "000000" / "scene_gt.json").exists()  # the finished scene is complete
    assert not (split / "000001").exists() and not list(split.glob(".tmp-*"))  # the broken one left nothing
    marker = json.loads((o / EXPORT_MARKER).read_text())
    assert marker["splits"]["train_pbr"]["complete"] is False and not (o / "camera.json").exists()
    monkeypatch.setattr(gbop, "_save_image", real)
    s = export_bop(src, o, progress=False)  # resumes: scene 0 is kept
    assert s.scenes == 1 and s.scenes_skipped == 1
    assert json.loads((o / EXPORT_MARKER).read_text())["splits"]["train_pbr"]["complete"] is True
    assert BopDataset(o).num_frames == ds.num_frames


def test_texture_is_copied_and_named(src, tmp_path):
    t = tmp_path / "tex"
    shutil.copytree(src, t, ignore=shutil.ignore_patterns(".procedural"))
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(t / "models" / "obj_000001.png")
    edit_dataset_info(t, lambda d: d["objects"][0].update(texture="models/obj_000001.png"))
    o = tmp_path / "tex-out"
    export_bop(t, o, progress=False)
    assert (o / "models" / "obj_000001.png").exists()
    assert read_ply(o / "models" / "obj_000001.ply").texture_file == "obj_000001.png"
    assert read_ply(o / "models" / "obj_000002.ply").texture_file is None


def test_poses_in_mm_project_like_ours(src, out):
    """Independent units check: a model vertex through BOP's P_m2i (mm) and through our T_cam_obj (m) lands on the
    same pixel."""
    ds, b = open_dataset(src), BopDataset(out)
    fa = ds.frame_annotation(0, 0)
    inst = fa.instances[0]
    V_m, _, _ = load_obj(ds.object_mesh_path(inst.obj_id))
    gt = json.loads((out / "train_pbr" / "000000" / "scene_gt.json").read_text())["0"][0]
    V_mm, _, _ = load_ply(b.object_mesh_path(inst.obj_id))
    uv_bop = project_points(fa.K, V_mm @ np.reshape(gt["cam_R_m2c"], (3, 3)).T + np.asarray(gt["cam_t_m2c"]))
    uv_ours = project_points(fa.K, transform_points(inst.T_cam_obj, V_m))
    np.testing.assert_allclose(uv_bop, uv_ours, atol=1e-4)
