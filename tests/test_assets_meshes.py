"""Mesh sources (generator.assets.meshes) and the assets CLI's list/prepare/stats commands.

Order: tables, smoke, each source on a tiny fake tree in tmp_path, spec parsing and errors, determinism of the
procedural shapes, the embedded default, the CLI.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from generator.assets.meshes import (
    MESH_EXTENSIONS,
    PROCEDURAL_KINDS,
    SHAPENET_SYNSETS,
    DefaultSource,
    FolderSource,
    MeshRecord,
    ProceduralSource,
    ShapeNetSource,
    balanced_subset,
    is_shapenet_root,
    list_meshes,
    make_procedural_mesh,
    normalise_category,
    open_source,
)
from generator.core.conventions import make_rng
from generator.core.meshio import load_obj, write_obj

CUBE_OBJ = """# unit cube
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 2 3 7
f 2 7 6
f 3 4 8
f 3 8 7
f 4 1 5
f 4 5 8
"""


def _write_cube(path: Path, size: float = 1.0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    m = trimesh.creation.box(extents=(size, size * 0.5, size * 0.25))
    write_obj(path, m.vertices, m.faces)
    return path


@pytest.fixture
def shapenet_v1(tmp_path: Path) -> Path:
    root = tmp_path / "ShapeNetCore.v1"
    _write_cube(root / "02876657" / "bottle_a" / "model.obj")
    _write_cube(root / "02876657" / "bottle_b" / "model.obj")
    _write_cube(root / "03797390" / "mug_a" / "model.obj")
    (root / "03797390" / "broken_model").mkdir(parents=True)  # no mesh inside: skipped with a reason
    (root / "taxonomy.json").write_text("[]")
    return root


@pytest.fixture
def shapenet_v2(tmp_path: Path) -> Path:
    root = tmp_path / "ShapeNetCore.v2"
    _write_cube(root / "02946921" / "can_a" / "models" / "model_normalized.obj")
    (root / "02946921" / "can_a" / "images").mkdir()
    _write_cube(root / "99999999" / "thing_a" / "models" / "model_normalized.obj")  # synset not in the table
    return root


@pytest.fixture
def mixed_folder(tmp_path: Path) -> Path:
    root = tmp_path / "my_meshes"
    box = trimesh.creation.box(extents=(1, 2, 3))
    (root / "Coffee Mug").mkdir(parents=True)
    write_obj(root / "Coffee Mug" / "a.obj", box.vertices, box.faces)
    (root / "bottle").mkdir()
    box.export(root / "bottle" / "b.glb")
    (root / "can").mkdir()
    box.export(root / "can" / "c.PLY")
    (root / "bowl").mkdir()
    box.export(root / "bowl" / "d.stl")
    (root / "laptop").mkdir()
    gltf = trimesh.exchange.gltf.export_gltf(trimesh.Scene([box]), embed_buffers=True)
    (root / "laptop" / "e.gltf").write_bytes(gltf["model.gltf"])
    (root / "dup").mkdir()
    write_obj(root / "dup" / "x.obj", box.vertices, box.faces)
    box.export(root / "dup" / "x.stl")
    (root / "notes.txt").write_text("not a mesh")
    (root / ".hidden").mkdir()
    write_obj(root / ".hidden" / "h.obj", box.vertices, box.faces)
    write_obj(root / "root_level.obj", box.vertices, box.faces)
    return root


# ------------------------------------------------------------------------------------------------------- tables
def test_synset_table_has_the_55_shapenetcore_categories():
    assert len(SHAPENET_SYNSETS) == 55
    assert all(re.fullmatch(r"\d{8}", k) for k in SHAPENET_SYNSETS)
    assert len(set(SHAPENET_SYNSETS.values())) == 55
    for synset, name in {
        "02876657": "bottle", "03797390": "mug", "02946921": "can", "02880940": "bowl", "03642806": "laptop",
        "02691156": "airplane", "03001627": "chair", "04379243": "table",
    }.items():
        assert SHAPENET_SYNSETS[synset] == name


def test_normalise_category():
    assert normalise_category("Coffee Mug") == "coffee_mug"
    assert normalise_category("water-bottle") == "water_bottle"
    assert normalise_category("03797390") == "mug"  # a synset-named folder maps to its name
    assert normalise_category("  ") == "unknown"


def test_mesh_record_smoke():
    r = MeshRecord("a/b", "mug", "/x.obj", "folder", {"k": 1})
    assert r.to_dict() == {"object_id": "a/b", "category": "mug", "mesh_path": "/x.obj", "source": "folder",
                           "meta": {"k": 1}}


# ----------------------------------------------------------------------------------------------------- ShapeNet
def test_shapenet_v1_layout(shapenet_v1: Path):
    src = ShapeNetSource(shapenet_v1)
    recs = src.records()
    assert [r.object_id for r in recs] == ["02876657/bottle_a", "02876657/bottle_b", "03797390/mug_a"]
    assert [r.category for r in recs] == ["bottle", "bottle", "mug"]
    assert all(r.source == "shapenet_v1" and Path(r.mesh_path).name == "model.obj" for r in recs)
    assert recs[2].meta == {"synset": "03797390", "model_id": "mug_a", "version": 1, "up_axis": "y"}
    assert len(src.skipped) == 1 and "broken_model" in src.skipped[0][0]


def test_shapenet_v2_layout_and_unknown_synset(shapenet_v2: Path):
    recs = ShapeNetSource(shapenet_v2).records()
    assert [(r.object_id, r.category, r.source) for r in recs] == [
        ("02946921/can_a", "can", "shapenet_v2"),
        ("99999999/thing_a", "99999999", "shapenet_v2"),
    ]
    assert recs[0].mesh_path.endswith("can_a/models/model_normalized.obj")
    assert all(Path(r.mesh_path).is_file() for r in recs)


def test_single_synset_folder_is_a_shapenet_root(shapenet_v1: Path):
    recs = ShapeNetSource(shapenet_v1 / "03797390").records()
    assert [r.object_id for r in recs] == ["03797390/mug_a"]


def test_is_shapenet_root(shapenet_v1: Path, shapenet_v2: Path, mixed_folder: Path):
    assert is_shapenet_root(shapenet_v1) and is_shapenet_root(shapenet_v2)
    assert is_shapenet_root(shapenet_v1 / "02876657")
    assert not is_shapenet_root(mixed_folder)
    assert not is_shapenet_root(shapenet_v1 / "does_not_exist")


# ------------------------------------------------------------------------------------------------------- folder
def test_folder_source_mixed_formats(mixed_folder: Path):
    src = FolderSource(mixed_folder)
    recs = {r.object_id: r for r in src.records()}
    assert set(recs) == {
        "Coffee Mug/a", "bottle/b", "can/c", "bowl/d", "laptop/e", "dup/x.obj", "dup/x.stl", "root_level",
    }
    assert recs["Coffee Mug/a"].category == "coffee_mug"
    assert recs["bottle/b"].category == "bottle" and recs["bottle/b"].meta["format"] == "glb"
    assert recs["can/c"].meta["format"] == "ply"  # upper-case suffix still found
    assert recs["root_level"].category == "my_meshes"  # parent folder of a root-level file is the root
    assert all(r.source == "folder" for r in recs.values())
    assert {Path(r.mesh_path).suffix.lower() for r in recs.values()} <= set(MESH_EXTENSIONS)


def test_folder_source_every_format_loads(mixed_folder: Path):
    """Each listed file is a real mesh trimesh can read (the fixture exercises OBJ, GLB, GLTF, PLY, STL)."""
    for r in FolderSource(mixed_folder).records():
        m = trimesh.load(r.mesh_path, force="mesh")
        assert len(m.faces) == 12, r.object_id


# ------------------------------------------------------------------------------------------------- spec parsing
def test_open_source_specs(shapenet_v1: Path, mixed_folder: Path, tmp_path: Path):
    assert isinstance(open_source(str(shapenet_v1)), ShapeNetSource)  # auto-detected
    assert isinstance(open_source(f"shapenet:{shapenet_v1}"), ShapeNetSource)
    assert isinstance(open_source(str(mixed_folder)), FolderSource)
    assert isinstance(open_source(f"folder:{shapenet_v1}"), FolderSource)  # explicit prefix wins
    assert isinstance(open_source("default", tmp_path), DefaultSource)
    assert isinstance(open_source(None, tmp_path), DefaultSource)
    assert isinstance(open_source("procedural:3", tmp_path), ProceduralSource)
    # a folder source over a ShapeNet tree still finds the same files, with folder-style ids
    recs = open_source(f"folder:{shapenet_v1}").records()
    assert {r.object_id for r in recs} == {"02876657/bottle_a/model", "02876657/bottle_b/model", "03797390/mug_a/model"}
    assert {r.category for r in recs} == {"bottle_a", "bottle_b", "mug_a"}


def test_open_source_errors(tmp_path: Path):
    with pytest.raises(FileNotFoundError):
        open_source(str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError):
        open_source(f"shapenet:{tmp_path / 'nope'}")
    with pytest.raises(ValueError, match="unknown mesh source"):
        open_source("bogus:thing")


def test_list_meshes_max_objects(shapenet_v1: Path):
    """Two of the three meshes: a bottle and the mug (every category before a second bottle), in sorted order."""
    two = [r.object_id for r in list_meshes(str(shapenet_v1), max_objects=2)]
    assert len(two) == 2 and two[1] == "03797390/mug_a" and two[0] in ("02876657/bottle_a", "02876657/bottle_b")
    assert list_meshes(str(shapenet_v1), max_objects=0) == []
    assert len(list_meshes(str(shapenet_v1), max_objects=5)) == 3


def _records(counts: dict[str, int]) -> list[MeshRecord]:
    return [MeshRecord(f"{c}/{k:02d}", c, f"/x/{c}/{k:02d}.obj", "folder") for c, n in counts.items() for k in range(n)]


def test_balanced_subset_covers_every_category_before_repeats():
    """A first category (in sorted order) larger than the subset: the first N would be all of it."""
    recs = _records({"airplane": 12, "bottle": 3, "mug": 1, "can": 2})
    for n, expected in [(1, None), (4, [1, 1, 1, 1]), (6, [2, 2, 1, 1]), (7, [2, 2, 2, 1]), (9, [3, 3, 2, 1])]:
        counts = {c: 0 for c in ("airplane", "bottle", "can", "mug")}
        sub = balanced_subset(recs, n, seed=5)
        for r in sub:
            counts[r.category] += 1
        assert len(sub) == n and len({r.object_id for r in sub}) == n
        if expected is not None:
            assert sorted(counts.values(), reverse=True) == expected, (n, counts)
        assert [r.object_id for r in sub] == [r.object_id for r in recs if r in sub]  # the source's order
    assert balanced_subset(recs, 100, seed=5) == recs and balanced_subset(recs, None) == recs
    assert balanced_subset(recs, 0) == []


def test_balanced_subset_is_seeded():
    recs = _records({"airplane": 30, "bottle": 30})
    picks = {s: tuple(r.object_id for r in balanced_subset(recs, 4, seed=s)) for s in range(6)}
    assert picks[3] == tuple(r.object_id for r in balanced_subset(recs, 4, seed=3))  # same seed, same subset
    assert len(set(picks.values())) > 1  # a seeded draw, not the first meshes of each category
    one = {s: balanced_subset(recs, 1, seed=s)[0].category for s in range(20)}
    assert set(one.values()) == {"airplane", "bottle"}  # the categories' order is seeded too


# --------------------------------------------------------------------------------------------------- procedural
@pytest.mark.parametrize("kind", PROCEDURAL_KINDS)
def test_procedural_mesh_is_watertight_and_bounded(kind: str):
    V, F, params = make_procedural_mesh(kind, make_rng(0, kind))
    assert V.dtype == np.float64 and V.shape[1] == 3 and F.dtype == np.int64 and F.shape[1] == 3
    assert np.all(np.isfinite(V)) and F.min() >= 0 and F.max() < len(V)
    m = trimesh.Trimesh(V, F, process=True)
    assert m.is_watertight and m.volume > 0
    assert 0.1 < np.ptp(V, axis=0).max() < 4.0
    assert params


def test_superquadric_vertices_lie_on_the_superquadric_surface():
    """Inside-outside function (Barr 1981) evaluated by hand with the returned parameters is 1 at every vertex."""
    V, _, p = make_procedural_mesh("superquadric", make_rng(3, "sq"))
    xy = np.abs(V[:, 0] / p["a"]) ** (2 / p["e2"]) + np.abs(V[:, 1] / p["b"]) ** (2 / p["e2"])
    F_val = xy ** (p["e2"] / p["e1"]) + np.abs(V[:, 2] / p["c"]) ** (2 / p["e1"])
    np.testing.assert_allclose(F_val, 1.0, rtol=1e-9)
    assert np.ptp(V[:, 0]) == pytest.approx(2 * p["a"], rel=0.05)  # the x semi-axis is reached (sphere vertex)


def test_procedural_source_deterministic_per_seed(tmp_path: Path):
    a = ProceduralSource(tmp_path / "a", n=4, seed=7).records()
    b = ProceduralSource(tmp_path / "b", n=4, seed=7).records()
    c = ProceduralSource(tmp_path / "c", n=4, seed=8).records()
    assert [r.category for r in a] == list(PROCEDURAL_KINDS)
    assert [r.object_id for r in a] == [r.object_id for r in b]
    for ra, rb, rc in zip(a, b, c, strict=True):
        assert Path(ra.mesh_path).read_bytes() == Path(rb.mesh_path).read_bytes()
        assert not np.allclose(load_obj(ra.mesh_path)[0].max(0), load_obj(rc.mesh_path)[0].max(0))
    # second listing reuses the files (no rewrite)
    mtimes = [Path(r.mesh_path).stat().st_mtime_ns for r in a]
    ProceduralSource(tmp_path / "a", n=4, seed=7).records()
    assert mtimes == [Path(r.mesh_path).stat().st_mtime_ns for r in a]


# ------------------------------------------------------------------------------------------------------ default
@pytest.mark.pybullet
def test_default_source_lists_pybullet_data_and_procedural(tmp_path: Path):
    pytest.importorskip("pybullet_data")
    recs = list_meshes("default", tmp_path)
    ids = [r.object_id for r in recs]
    assert len(ids) == len(set(ids))
    assert ids[0] == "pybullet/duck"
    by_source: dict[str, int] = {}
    for r in recs:
        by_source[r.source] = by_source.get(r.source, 0) + 1
    assert by_source["procedural"] == 32
    assert by_source["pybullet_data"] >= 1000 + 4  # the 1000 random_urdfs and the textured models
    assert {"pybullet/mug", "pybullet/teddy", "pybullet/soccerball", "pybullet/random_urdfs/999"} <= set(ids)
    assert all(Path(r.mesh_path).is_file() for r in recs)
    # models first, then procedural, then random_urdfs
    kinds = [r.meta.get("kind") if r.source == "pybullet_data" else "procedural" for r in recs]
    first_proc, first_rand = kinds.index("procedural"), kinds.index("random_urdf")
    assert set(kinds[:first_proc]) == {"model"} and first_proc < first_rand


# ---------------------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    from generator.assets.cli import add_assets_parser

    p = argparse.ArgumentParser(prog="generator")
    add_assets_parser(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_parser_defaults():
    args = _parser().parse_args(["assets", "prepare"])
    assert (args.meshes, args.cache, args.max_objects, args.workers, args.collision) == (
        "default", "data/cache", None, 1, "vhacd",
    )
    args = _parser().parse_args(["assets", "fetch-hdris"])
    assert args.manifest == "hdri_manifest/polyhaven.json" and args.dest == "data/hdris"
    with pytest.raises(SystemExit):
        _parser().parse_args(["assets"])  # a sub-command is required


def test_cli_list(shapenet_v1: Path, tmp_path: Path, capsys: pytest.CaptureFixture):
    args = _parser().parse_args(["assets", "list", "--meshes", str(shapenet_v1), "--cache", str(tmp_path)])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "02876657/bottle_a\tbottle\tshapenet_v1" in out
    assert "# 3 meshes in 2 categories" in out and "skipped" in out
    args = _parser().parse_args(["assets", "list", "--meshes", str(shapenet_v1), "--json", "--max-objects", "2"])
    args.func(args)
    listed = [r["object_id"] for r in json.loads(capsys.readouterr().out)]
    assert listed == [r.object_id for r in list_meshes(str(shapenet_v1), tmp_path, max_objects=2)]  # what render uses
    assert "03797390/mug_a" in listed  # both categories


def test_cli_prepare_and_stats(mixed_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture):
    (mixed_folder / "bad").mkdir()
    (mixed_folder / "bad" / "empty.obj").write_text("")
    out_json = tmp_path / "lib.json"
    argv = ["--meshes", f"folder:{mixed_folder}", "--cache", str(tmp_path / "cache"), "--collision", "hull", "--quiet"]
    args = _parser().parse_args(["assets", "prepare", *argv, "--out", str(out_json)])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "8/9 objects prepared" in out and "rejected bad/empty: empty_file" in out
    table = json.loads(out_json.read_text())
    assert len(table["objects"]) == 8 and table["report"]["rejected"][0]["reason"] == "empty_file"
    args = _parser().parse_args(["assets", "stats", *argv])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "(9 from cache)" in out and "diameter m:" in out and "collision:  hull 8" in out
