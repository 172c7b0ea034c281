"""Preprocessing to canonical objects (generator.assets.prepare) and the OBJ subset (generator.core.meshio).

Order: meshio round trips and the subset's edges, geometry helpers against brute force / hand values, repair and
rejection rules one by one, the bad-mesh corpus through ``prepare_library``, canonical-object properties
(centred, recorded diameter, scale, vertex-aligned UVs, texture), caching, collision shapes, the embedded default.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial.distance import pdist

from generator.assets.meshes import MeshRecord, ProceduralSource, list_meshes
from generator.assets.prepare import (
    CATEGORY_DIAMETER_M,
    MeshRejectedError,
    PrepareParams,
    clean_mesh,
    content_hash,
    decimate_vertex_clustering,
    make_collision,
    max_pairwise_distance,
    mesh_diameter,
    prepare_library,
    prepare_object,
    target_diameter,
    uv_coverage,
)
from generator.assets.prepare import library as pp
from generator.core.meshio import load_obj, write_obj

HULL = PrepareParams(collision="hull")


def _rec(path: Path, category: str = "mug", oid: str | None = None) -> MeshRecord:
    return MeshRecord(oid or path.stem, category, str(path), "folder", {})


def _box_obj(path: Path, extents=(2.0, 1.0, 0.5), offset=(0.0, 0.0, 0.0)) -> Path:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(offset)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_obj(path, m.vertices, m.faces)
    return path


# ------------------------------------------------------------------------------------------------------- meshio
@pytest.mark.parametrize("with_uv", [False, True])
def test_meshio_round_trip(tmp_path: Path, with_uv: bool):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(50, 3)) * 0.1
    F = rng.integers(0, 50, size=(80, 3))
    uv = rng.random((50, 2)) if with_uv else None
    write_obj(tmp_path / "m.obj", V, F, uv, mtllib="m.mtl", material="mat", object_name="obj", header="a\nb")
    V2, F2, uv2 = load_obj(tmp_path / "m.obj")
    assert V2.dtype == np.float64 and F2.dtype == np.int64 and V2.shape == (50, 3) and F2.shape == (80, 3)
    np.testing.assert_allclose(V2, V, rtol=1e-8, atol=1e-12)
    np.testing.assert_array_equal(F2, F)
    if with_uv:
        assert uv2.dtype == np.float64 and uv2.shape == (50, 2)
        np.testing.assert_allclose(uv2, uv, atol=1e-6)
        f_lines = [ln for ln in (tmp_path / "m.obj").read_text().splitlines() if ln.startswith("f ")]
        assert len(f_lines) == 80 and all(t.count("/") == 1 for ln in f_lines for t in ln.split()[1:])
    else:
        assert uv2 is None


def test_meshio_reads_vhacd_style_multi_part_file(tmp_path: Path):
    """V-HACD writes several 'o' parts with global indices and trailing spaces: one merged mesh."""
    (tmp_path / "c.obj").write_text("o convex_0\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 \no convex_1\nv 0 0 1\nf 1 2 4 \n")
    V, F, uv = load_obj(tmp_path / "c.obj")
    assert V.shape == (4, 3) and F.tolist() == [[0, 1, 2], [0, 1, 3]] and uv is None


@pytest.mark.parametrize(
    "text, match",
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3 4\n", "triangles"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/2 2/1 3/3\n", "not vertex-aligned"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1 2 3\n", "not vertex-aligned"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 5\n", "out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -3\n", "out of range"),
        ("v 0 0\n", "exactly 3"),
    ],
)
def test_meshio_rejects_outside_the_subset(tmp_path: Path, text: str, match: str):
    (tmp_path / "x.obj").write_text(text)
    with pytest.raises(ValueError, match=match):
        load_obj(tmp_path / "x.obj")


def test_meshio_write_validates(tmp_path: Path):
    V = np.zeros((3, 3))
    with pytest.raises(ValueError, match="out of range"):
        write_obj(tmp_path / "a.obj", V, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="vertex-aligned"):
        write_obj(tmp_path / "a.obj", V, np.array([[0, 1, 2]]), uv=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        write_obj(tmp_path / "a.obj", np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    assert not (tmp_path / "a.obj").exists()


# ---------------------------------------------------------------------------------------------------- geometry
def test_max_pairwise_distance_matches_brute_force():
    P = np.random.default_rng(1).normal(size=(700, 3))
    assert max_pairwise_distance(P, block=64) == pytest.approx(pdist(P).max(), rel=1e-12)
    assert max_pairwise_distance(P[:1]) == 0.0


def test_mesh_diameter_hand_values():
    cube = trimesh.creation.box(extents=(1, 1, 1))
    assert mesh_diameter(cube.vertices) == pytest.approx(np.sqrt(3))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    assert mesh_diameter(sphere.vertices) == pytest.approx(1.0, abs=1e-9)  # icosphere has antipodal vertices
    flat = np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [3, 4, 0], [1, 1, 0], [2, 2, 0]], float)
    assert mesh_diameter(flat) == pytest.approx(5.0)  # flat point set: qhull joggled, still exact


def test_uv_coverage():
    m = trimesh.creation.box()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    assert uv_coverage(V, F, None) == 0.0
    assert uv_coverage(V, F, np.zeros((len(V), 2))) == 0.0  # all-zero UVs (trimesh's filler)
    assert uv_coverage(V, F, np.random.default_rng(0).random((len(V), 2))) == pytest.approx(1.0)
    assert uv_coverage(V, F, np.full((len(V), 2), np.nan)) == 0.0


def test_decimate_vertex_clustering_keeps_shape():
    s = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    V, F = decimate_vertex_clustering(np.asarray(s.vertices), np.asarray(s.faces), max_faces=2000)
    assert 0 < len(F) <= 2000 and F.max() < len(V)
    assert mesh_diameter(V) == pytest.approx(2.0, rel=0.05)


# ---------------------------------------------------------------------------------------------- repair / reject
def _tet(scale=1.0):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * scale
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return V, F


def test_clean_mesh_repairs_with_notes():
    V, F = _tet()
    V = np.vstack([V, [[np.nan, 0, 0], [5, 5, 5]]])  # a NaN vertex and an unreferenced one
    F = np.vstack([F, [[0, 1, 4]], [[0, 0, 1]], [[0, 1, 9]]])  # touches NaN, degenerate, out of range
    V2, F2, uv2, notes = clean_mesh(V, F)
    assert V2.shape == (4, 3) and F2.shape == (4, 3) and uv2 is None
    text = " | ".join(notes)
    assert "out-of-range" in text and "NaN/inf" in text and "zero-area" in text


@pytest.mark.parametrize(
    "V, F, reason",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "no_geometry"),
        (np.eye(3), np.zeros((0, 3), int), "no_faces"),
        (np.full((3, 3), np.nan), np.array([[0, 1, 2]]), "non_finite_vertices"),
        (np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]), np.array([[0, 1, 2]]), "zero_area"),
        (_tet(1e4)[0], _tet()[1], "too_large"),
        (_tet(1e-8)[0], _tet()[1], "too_small"),
    ],
)
def test_clean_mesh_rejects(V, F, reason):
    with pytest.raises(MeshRejectedError) as e:
        clean_mesh(V, F)
    assert e.value.reason == reason and e.value.detail


def test_clean_mesh_size_check_is_on_raw_units():
    """A 999-unit object passes (it is only rescaled later); 1001 units is rejected before any scaling."""
    V, F = _tet(999.0)
    clean_mesh(V, F)
    with pytest.raises(MeshRejectedError, match="too_large"):
        clean_mesh(*_tet(1001.0))
    with pytest.raises(MeshRejectedError, match="too_large"):
        clean_mesh(*_tet(50.0), params=PrepareParams(max_raw_extent=10.0))


def test_clean_mesh_decimates_above_max_faces():
    s = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    V, F, uv, notes = clean_mesh(s.vertices, s.faces, np.zeros((len(s.vertices), 2)), PrepareParams(max_faces=1000))
    assert len(F) <= 1000 and uv is None and any("decimated" in n for n in notes)


# ------------------------------------------------------------------------------------------------- bad corpus
@pytest.fixture
def bad_corpus(tmp_path: Path) -> Path:
    d = tmp_path / "bad" / "mug"
    d.mkdir(parents=True)
    (d / "empty.obj").write_bytes(b"")
    (d / "nan.obj").write_text("v nan 0 0\nv 1 nan 0\nv 0 0 inf\nf 1 2 3\n")
    (d / "garbage.obj").write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    (d / "degenerate.obj").write_text("v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n")
    (d / "ten_km.obj").write_text(
        "v 0 0 0\nv 10000 0 0\nv 0 10000 0\nv 0 0 10000\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    (d / "no_faces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (d / "only_comments.obj").write_text("# nothing here\n")
    (d / "not_a_glb.glb").write_bytes(b"this is not a glb file at all")
    (d / "junk.stl").write_bytes(b"\x00" * 10 + b"\xff" * 200)
    _box_obj(d / "good.obj")
    return tmp_path / "bad"


EXPECTED_REASONS = {
    "mug/empty": "empty_file",
    "mug/nan": "non_finite_vertices",
    "mug/garbage": "not_text",
    "mug/degenerate": "zero_area",
    "mug/ten_km": "too_large",
    "mug/no_faces": "no_faces",
    "mug/only_comments": "no_geometry",
}


def test_bad_corpus_each_rejected_with_reason(bad_corpus: Path, tmp_path: Path):
    objects, report = prepare_library(f"folder:{bad_corpus}", tmp_path / "cache", progress=False, params=HULL)
    reasons = {r.object_id: r.reason for r in report.rejected}
    for oid, reason in EXPECTED_REASONS.items():
        assert reasons[oid] == reason, (oid, reasons[oid])
    assert reasons["mug/not_a_glb"] == "load_error"
    assert reasons["mug/junk"] in ("load_error", "no_geometry", "no_faces", "zero_area")
    assert all(r.detail for r in report.rejected)
    assert [o.object_id for o in objects] == ["mug/good"]  # the run went on past every bad mesh
    assert report.n_records == 10 and report.n_prepared == 1 and len(report.rejected) == 9
    assert "rejected empty_file: 1" in report.summary()
    # the deterministic rejections are cached too: the second run processes nothing
    _, report2 = prepare_library(f"folder:{bad_corpus}", tmp_path / "cache", progress=False, params=HULL)
    assert report2.n_cached == 10 and {r.object_id: r.reason for r in report2.rejected} == reasons


def test_unexpected_exception_is_recorded_not_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    good = _box_obj(tmp_path / "m" / "a.obj")

    def boom(*a, **k):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(pp, "_build_canonical", boom)
    objects, report = prepare_library([_rec(good)], tmp_path / "cache", progress=False, params=HULL, workers=0)
    assert objects == [] and report.rejected[0].reason == "prepare_error"
    assert "simulated bug" in report.rejected[0].detail


def test_missing_file_is_rejected(tmp_path: Path):
    _, report = prepare_library([_rec(tmp_path / "gone.obj")], tmp_path / "c", progress=False, params=HULL)
    assert report.rejected[0].reason == "missing_file"


# ------------------------------------------------------------------------------------------- canonical object
def test_target_diameter_table_and_random_range():
    assert target_diameter("mug", "x") == CATEGORY_DIAMETER_M["mug"] == 0.12
    assert CATEGORY_DIAMETER_M["bottle"] == 0.25 and CATEGORY_DIAMETER_M["laptop"] == 0.35
    d = [target_diameter("weird_thing", f"obj{i}", seed=3) for i in range(200)]
    assert min(d) >= 0.05 and max(d) <= 0.30 and np.std(d) > 0.03
    assert target_diameter("weird_thing", "obj1", seed=3) == d[1]  # deterministic per (seed, object_id)
    assert target_diameter("weird_thing", "obj1", seed=4) != d[1]
    p = PrepareParams(size_range_m=(0.1, 0.1))
    assert target_diameter("weird_thing", "z", params=p) == pytest.approx(0.1)
    j = PrepareParams(size_jitter=0.2)
    assert 0.096 <= target_diameter("mug", "q", params=j) <= 0.144


def test_canonical_mesh_is_centred_scaled_and_has_recorded_diameter(tmp_path: Path):
    raw_ext = np.array([2.0, 1.0, 0.5])
    src = _box_obj(tmp_path / "src" / "box.obj", extents=raw_ext, offset=(10.0, -3.0, 7.0))
    obj, cached = prepare_object(_rec(src, "mug"), tmp_path / "cache", params=HULL)
    assert not cached
    V, F, uv = load_obj(obj.mesh_path)
    # centred at the bounding-box centre
    np.testing.assert_allclose((V.min(0) + V.max(0)) / 2, 0.0, atol=1e-9)
    # scaled to the mug's metric diameter; the recorded diameter is the mesh's
    assert obj.diameter_m == pytest.approx(0.12, rel=1e-9)
    assert max_pairwise_distance(V) == pytest.approx(obj.diameter_m, rel=1e-7)
    assert obj.scale == pytest.approx(0.12 / np.linalg.norm(raw_ext), rel=1e-9)
    np.testing.assert_allclose(obj.bbox_max, raw_ext / 2 * obj.scale, rtol=1e-7)
    np.testing.assert_allclose(obj.bbox_min, -np.array(obj.bbox_max), rtol=1e-9)
    assert obj.n_faces == len(F) == 12
    assert obj.area_m2 == pytest.approx(2 * (2 * 1 + 2 * 0.5 + 1 * 0.5) * obj.scale**2, rel=1e-7)
    # vertex-aligned UVs from xatlas (the box had none): one vt per v, faces a/a, triangles only
    assert uv is not None and uv.shape == (len(V), 2) and obj.meta["uv_source"] == "xatlas"
    text = Path(obj.mesh_path).read_text()
    assert text.count("\nv ") == text.count("\nvt ") == len(V)
    assert all(len(ln.split()) == 4 and all(a == b for a, b in (t.split("/") for t in ln.split()[1:]))
               for ln in text.splitlines() if ln.startswith("f "))
    assert uv_coverage(V, F, uv) == pytest.approx(1.0)
    assert obj.texture_path is None and obj.content_hash and obj.source_path == str(src)


def test_textured_obj_keeps_uvs_and_copies_texture(tmp_path: Path):
    d = tmp_path / "src" / "mug"
    d.mkdir(parents=True)
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)).save(d / "tex.png")
    (d / "m.mtl").write_text("newmtl a\nKd 1 1 1\nmap_Kd tex.png\n")
    (d / "m.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nusemtl a\n"
        "f 1/1 3/3 2/2\nf 1/1 2/2 4/4\nf 1/1 4/4 3/3\nf 2/2 3/3 4/4\n"
    )
    obj, _ = prepare_object(_rec(d / "m.obj", "mug"), tmp_path / "cache", params=HULL)
    assert obj.meta["uv_source"] == "source"
    assert Path(obj.texture_path).read_bytes() == (d / "tex.png").read_bytes()  # copied verbatim
    assert Path(obj.texture_path).parent == Path(obj.mesh_path).parent
    assert "map_Kd texture.png" in (Path(obj.mesh_path).parent / "model.mtl").read_text()
    V, F, uv = load_obj(obj.mesh_path)
    assert len(V) == 4 and sorted(map(tuple, np.round(uv, 6).tolist())) == [(0, 0), (0, 1), (1, 0), (1, 1)]


def test_textured_glb_texture_written_as_png(tmp_path: Path):
    m = trimesh.creation.box()
    uv = np.random.default_rng(0).random((len(m.vertices), 2))
    img = Image.fromarray(np.full((8, 8, 3), (200, 10, 30), dtype=np.uint8))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=img)
    (tmp_path / "src").mkdir()
    m.export(tmp_path / "src" / "b.glb")
    obj, _ = prepare_object(_rec(tmp_path / "src" / "b.glb", "bowl"), tmp_path / "cache", params=HULL)
    assert obj.texture_path.endswith("texture.png") and obj.meta["uv_source"] == "source"
    assert np.asarray(Image.open(obj.texture_path).convert("RGB"))[0, 0].tolist() == [200, 10, 30]
    assert obj.diameter_m == pytest.approx(0.16)


def _sample_at_face_centroids(obj) -> np.ndarray:
    """Texture colour (F, 3) at each canonical face's UV centroid (row 0 of the image at v = 1)."""
    V, F, uv = load_obj(obj.mesh_path)
    tex = np.asarray(Image.open(obj.texture_path).convert("RGB"))
    c = uv[F].mean(axis=1)
    h, w = tex.shape[:2]
    return tex[np.clip(((1 - c[:, 1]) * h).astype(int), 0, h - 1), np.clip((c[:, 0] * w).astype(int), 0, w - 1)]


def test_multi_material_colours_are_baked(tmp_path: Path):
    """ShapeNet-style OBJ with colour-only materials: trimesh packs them into an atlas with degenerate UVs; the
    canonical mesh gets xatlas UVs and a baked texture showing each face's material colour."""
    d = tmp_path / "src" / "mug"
    d.mkdir(parents=True)
    (d / "m.mtl").write_text("newmtl g\nKd 0.1 0.8 0.1\nnewmtl b\nKd 0.1 0.1 0.8\n")
    (d / "m.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nusemtl g\nf 1 3 2\nf 1 2 4\nusemtl b\nf 1 4 3\nf 2 3 4\n"
    )
    obj, _ = prepare_object(_rec(d / "m.obj", "mug"), tmp_path / "cache", params=HULL)
    assert obj.meta["uv_source"] == "xatlas+baked" and obj.texture_path.endswith("texture.png")
    cols = _sample_at_face_centroids(obj)
    green, blue = np.array([26, 204, 26]), np.array([26, 26, 204])
    assert all(np.abs(c - green).max() <= 2 or np.abs(c - blue).max() <= 2 for c in cols)
    assert sum(np.abs(c - green).max() <= 2 for c in cols) == 2


def test_vertex_and_face_colours_are_baked(tmp_path: Path):
    (tmp_path / "src").mkdir()
    m = trimesh.creation.box(extents=(1, 1, 1))
    face_rgb = np.random.default_rng(0).integers(0, 256, (len(m.faces), 3), dtype=np.uint8)
    fm = trimesh.Trimesh(m.vertices, m.faces, face_colors=np.c_[face_rgb, np.full(12, 255, np.uint8)], process=False)
    fm.export(tmp_path / "src" / "faces.ply")
    obj, _ = prepare_object(_rec(tmp_path / "src" / "faces.ply", "can"), tmp_path / "cache", params=HULL)
    assert obj.meta["uv_source"] == "xatlas+baked"
    # faces keep their order through cleaning and unwrapping: face i shows colour i
    np.testing.assert_allclose(_sample_at_face_centroids(obj), face_rgb, atol=1)

    vert_rgb = np.zeros((len(m.vertices), 4), np.uint8)
    vert_rgb[:, 3] = 255
    vert_rgb[:, 0] = np.where(m.vertices[:, 0] > 0, 255, 0)  # red on the +x half, black on the -x half
    vm = trimesh.Trimesh(m.vertices, m.faces, vertex_colors=vert_rgb, process=False)
    vm.export(tmp_path / "src" / "verts.ply")
    obj, _ = prepare_object(_rec(tmp_path / "src" / "verts.ply", "can"), tmp_path / "cache", params=HULL)
    V, F, _ = load_obj(obj.mesh_path)
    cols = _sample_at_face_centroids(obj)
    cx = V[F].mean(axis=1)[:, 0]
    red_expected = 255 * np.mean(V[F][:, :, 0] > 0, axis=1)  # barycentric mean of the corner colours
    np.testing.assert_allclose(cols[:, 0], red_expected, atol=2)
    assert np.all(cols[cx > 0.49 * obj.bbox_max[0], 0] >= 253)


# ----------------------------------------------------------------------------------------------------- caching
def test_content_hash_depends_on_bytes_sidecars_and_params(tmp_path: Path):
    src = _box_obj(tmp_path / "a.obj")
    r = _rec(src)
    h = content_hash(r, 0.12, HULL)
    assert h == content_hash(r, 0.12, HULL) and len(h) == 64
    assert h == content_hash(r, 0.12, PrepareParams(collision="vhacd"))  # collision has its own cache key
    assert h != content_hash(r, 0.13, HULL)
    assert h != content_hash(r, 0.12, PrepareParams(max_faces=10, collision="hull"))
    src.write_text(src.read_text() + "mtllib a.mtl\n")
    h2 = content_hash(r, 0.12, HULL)
    (tmp_path / "a.mtl").write_text("newmtl x\n")
    assert h2 != h and content_hash(r, 0.12, HULL) != h2  # a sidecar MTL's bytes count too


def test_second_run_does_no_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    recs = ProceduralSource(tmp_path / "src", n=3, seed=0).records()
    objs1, rep1 = prepare_library(recs, tmp_path / "cache", progress=False, params=HULL)
    assert rep1.n_prepared == 3 and rep1.n_cached == 0
    mtimes = {p: os.stat(p).st_mtime_ns for o in objs1 for p in (o.mesh_path, o.collision_path)}

    def no_work(*a, **k):
        raise AssertionError("cache miss: preprocessing ran again")

    monkeypatch.setattr(pp, "_build_canonical", no_work)
    monkeypatch.setattr(pp, "make_collision", no_work)
    objs2, rep2 = prepare_library(recs, tmp_path / "cache", progress=False, params=HULL, workers=0)
    assert rep2.n_cached == 3 and not rep2.rejected
    assert [o.to_dict() for o in objs2] == [o.to_dict() for o in objs1]
    assert mtimes == {p: os.stat(p).st_mtime_ns for p in mtimes}


def test_changed_collision_params_reuse_the_canonical_mesh(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    src = _box_obj(tmp_path / "a.obj")
    o1, _ = prepare_object(_rec(src), tmp_path / "cache", params=HULL)
    monkeypatch.setattr(pp, "_build_canonical", lambda *a, **k: pytest.fail("canonical mesh rebuilt"))
    calls = []
    real = pp.make_collision
    monkeypatch.setattr(pp, "make_collision", lambda *a, **k: calls.append(1) or real(*a, **k))
    o2, cached = prepare_object(_rec(src), tmp_path / "cache", params=PrepareParams(collision="vhacd",
                                                                                   vhacd_resolution=1000))
    assert not cached and calls == [1] and o2.mesh_path == o1.mesh_path and o2.collision_path != o1.collision_path


def test_moved_cache_stays_valid(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    src = _box_obj(tmp_path / "a.obj")
    o1, _ = prepare_object(_rec(src), tmp_path / "cache", params=HULL)
    os.rename(tmp_path / "cache", tmp_path / "moved")
    monkeypatch.setattr(pp, "_build_canonical", lambda *a, **k: pytest.fail("rebuilt after a move"))
    o2, cached = prepare_object(_rec(src), tmp_path / "moved", params=HULL)
    assert cached and Path(o2.mesh_path).is_file() and o2.mesh_path.startswith(str(tmp_path / "moved"))


def test_incomplete_cache_entry_is_redone(tmp_path: Path):
    src = _box_obj(tmp_path / "a.obj")
    o1, _ = prepare_object(_rec(src), tmp_path / "cache", params=HULL)
    (Path(o1.mesh_path).parent / "prepared.json").unlink()  # as if killed before the marker was written
    o2, cached = prepare_object(_rec(src), tmp_path / "cache", params=HULL)
    assert not cached and o2.to_dict() == o1.to_dict()


def test_workers_give_the_same_result(tmp_path: Path):
    recs = ProceduralSource(tmp_path / "src", n=4, seed=1).records()
    a, _ = prepare_library(recs, tmp_path / "c1", progress=False, params=HULL, workers=0)
    b, rep = prepare_library(recs, tmp_path / "c2", progress=False, params=HULL, workers=2)
    assert [o.object_id for o in b] == [r.object_id for r in recs] and rep.n_prepared == 4
    assert [o.content_hash for o in a] == [o.content_hash for o in b]
    assert [o.diameter_m for o in a] == pytest.approx([o.diameter_m for o in b], rel=1e-12)


# --------------------------------------------------------------------------------------------------- collision
def test_hull_collision_contains_the_mesh(tmp_path: Path):
    src = ProceduralSource(tmp_path / "src", n=1, seed=2).records()[0]  # a superquadric
    obj, _ = prepare_object(src, tmp_path / "cache", params=HULL)
    assert obj.meta["collision_method"] == "hull"
    Vc, Fc, _ = load_obj(obj.collision_path)
    hull = trimesh.Trimesh(Vc, Fc)
    assert hull.is_watertight and hull.is_convex
    V, _, _ = load_obj(obj.mesh_path)
    # every canonical vertex is inside every half-space of the (outward-oriented) hull faces
    n = hull.face_normals
    signed = V @ n.T - np.einsum("ij,ij->i", n, Vc[Fc[:, 0]])[None, :]
    assert signed.max() <= 1e-9


def test_flat_mesh_gets_an_inflated_box(tmp_path: Path):
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    obj, _ = prepare_object(_rec(tmp_path / "flat.obj", "book"), tmp_path / "cache", params=HULL)
    assert obj.meta["collision_method"] == "bbox"
    Vc, _, _ = load_obj(obj.collision_path)
    assert np.ptp(Vc[:, 2]) == pytest.approx(1e-3)  # 1 mm thick so physics has a volume


@pytest.mark.pybullet
def test_vhacd_collision(tmp_path: Path):
    pytest.importorskip("pybullet")
    src = ProceduralSource(tmp_path / "src", n=2, seed=0).records()[1]  # a box: quick to decompose
    obj, _ = prepare_object(src, tmp_path / "cache", params=PrepareParams(collision="vhacd", vhacd_resolution=10_000))
    assert obj.meta["collision_method"] == "vhacd"
    text = Path(obj.collision_path).read_text()
    assert text.count("\no ") + text.startswith("o ") >= 1
    Vc, Fc, _ = load_obj(obj.collision_path)
    lo, hi = np.array(obj.bbox_min), np.array(obj.bbox_max)
    tol = 0.05 * obj.diameter_m
    assert len(Fc) >= 4 and np.all(Vc >= lo - tol) and np.all(Vc <= hi + tol)


# ------------------------------------------------------------------------------------------- embedded default
@pytest.mark.pybullet
def test_prepare_embedded_default_subset_offline_and_cached(tmp_path: Path):
    pytest.importorskip("pybullet_data")
    objs, rep = prepare_library("default", tmp_path / "cache", max_objects=5, progress=False, params=HULL)
    assert rep.n_prepared == 5 and not rep.rejected
    # The seeded, category-stratified subset (seed 0 draws five pybullet_data models, the duck among them).
    assert [o.object_id for o in objs] == [r.object_id for r in list_meshes("default", tmp_path / "cache",
                                                                          max_objects=5)]
    duck = objs[0]
    assert duck.object_id == "pybullet/duck" and duck.texture_path and Path(duck.texture_path).is_file()
    for o in objs:
        V, F, uv = load_obj(o.mesh_path)
        assert uv is not None and uv.shape == (len(V), 2) and len(F) == o.n_faces
        np.testing.assert_allclose((V.min(0) + V.max(0)) / 2, 0.0, atol=1e-7)
        assert mesh_diameter(V) == pytest.approx(o.diameter_m, rel=1e-6)
        assert o.diameter_m == pytest.approx(CATEGORY_DIAMETER_M[o.category], rel=1e-6)
        assert Path(o.collision_path).is_file()
    _, rep2 = prepare_library("default", tmp_path / "cache", max_objects=5, progress=False, params=HULL)
    assert rep2.n_cached == 5


# ------------------------------------------------------------------------------------------------- deadlines
@pytest.mark.parametrize("mode,reason", [("hang", "timeout"), ("segfault", "worker_crashed"),
                                         ("exit", "worker_crashed")])
def test_a_hanging_or_crashing_mesh_costs_that_mesh_only(tmp_path: Path, mode: str, reason: str):
    """A native hang (xatlas' thread pool seen deadlocked) or crash in one mesh's preparation: the library run ends
    in bounded time, that mesh rejected with a reason, every other one prepared (also by the worker that replaced
    the killed one)."""
    from generator.testing import MisbehavingPreparer

    recs = ProceduralSource(tmp_path / "src", n=5, seed=0).records()
    bad = recs[1].object_id
    params = dataclasses.replace(HULL, prepare_timeout_s=10.0)
    t0 = time.monotonic()
    objs, rep = prepare_library(recs, tmp_path / "cache", progress=False, params=params, workers=2,
                                preparer=MisbehavingPreparer(bad, mode))
    assert time.monotonic() - t0 < 120  # bounded: the hang is cut at 10 s (the rest is spawn + preparation)
    assert [r.object_id for r in rep.rejected] == [bad] and rep.rejected[0].reason == reason
    assert [o.object_id for o in objs] == [r.object_id for r in recs if r.object_id != bad]
    # a timeout is cached like other rejections (the next run does not wait again); a crash is not (may be the host)
    _, rep2 = prepare_library(recs, tmp_path / "cache", progress=False, params=params, workers=1)
    assert [(r.object_id, r.reason) for r in rep2.rejected] == ([(bad, "timeout")] if mode == "hang" else [])


def test_map_with_deadline_outcomes_and_order():
    from generator.run.deadlines import map_with_deadline

    out = dict(map_with_deadline(_square_or_fail, [1, 2, -1, 3], workers=2, timeout_s=30))
    assert [out[i].status for i in range(4)] == ["ok", "ok", "error", "ok"]
    assert [out[i].value for i in (0, 1, 3)] == [1, 4, 9] and "negative" in out[2].detail


def _square_or_fail(x: int) -> int:
    if x < 0:
        raise ValueError("negative input")
    return x * x


def test_vhacd_past_its_deadline_falls_back_to_the_hull(tmp_path: Path):
    """V-HACD runs in a child process with ``vhacd_timeout_s``: a run cut short (here by a deadline it cannot meet)
    is killed and the collision shape is the convex hull."""
    src = _box_obj(tmp_path / "a.obj")
    o, _ = prepare_object(_rec(src), tmp_path / "cache", params=HULL)
    out = tmp_path / "col.obj"
    slow = PrepareParams(collision="vhacd", vhacd_timeout_s=1e-3)
    assert make_collision(o.mesh_path, out, slow) == "hull" and out.is_file()
    assert not list(tmp_path.glob(".col.obj.vhacd*"))  # the child's temporary files are gone
