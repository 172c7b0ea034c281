"""PBR materials: texture-set discovery (ambientCG and Poly Haven layouts), the procedural sets of the cache, how
``sample_scene`` hands them out (walls, floor, objects, bumps) from its own random stream, and their round trip
through the scene spec and ``scenes.json``'s asset references."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from generator.assets.pbr import PBRSet, _normal_from_height, find_pbr_sets, pbr_pool, procedural_pbr_sets
from generator.config import ConfigError, load_config
from generator.core.scene import DatasetObject, sample_scene
from generator.core.spec import MaterialSpec, SceneSpec
from generator.formats.assetrefs import portable_scene_dict, scene_from_record


def _png(path: Path, value: int = 128) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((4, 4, 3), value, np.uint8)).save(path)
    return path


def _library(root: Path) -> Path:
    """ambientCG (GL and DX normals) and Poly Haven (two resolutions) folders of tiny PNGs, plus noise."""
    for m in ("Color", "Roughness", "NormalGL", "Displacement", "Metalness"):
        _png(root / "Metal012" / f"Metal012_1K-PNG_{m}.png")
    for m in ("Color", "Roughness", "NormalDX"):
        _png(root / "Bricks076C" / f"Bricks076C_1K-PNG_{m}.png")
    for res in ("1k", "2k"):
        for m in ("diff", "rough", "nor_gl", "disp"):
            _png(root / "polyhaven" / "rock_wall_08" / f"rock_wall_08_{m}_{res}.png")
    _png(root / "Orphan" / "Orphan_Roughness.png")  # no base colour: not a set
    _png(root / "notes.png")  # no map token: ignored
    return root


def test_find_pbr_sets_reads_ambientcg_and_polyhaven_layouts(tmp_path: Path):
    sets = {s.name: s for s in find_pbr_sets(_library(tmp_path / "pbr"))}
    assert sorted(sets) == ["Bricks076C_1K-PNG", "Metal012_1K-PNG", "rock_wall_08_1k", "rock_wall_08_2k"]
    metal = sets["Metal012_1K-PNG"]
    assert Path(metal.color).name == "Metal012_1K-PNG_Color.png"
    assert Path(metal.roughness).name.endswith("_Roughness.png") and Path(metal.normal).name.endswith("_NormalGL.png")
    assert metal.normal_convention == "gl" and metal.height.endswith("_Displacement.png")
    assert metal.metallic.endswith("_Metalness.png")
    bricks = sets["Bricks076C_1K-PNG"]
    assert bricks.normal.endswith("_NormalDX.png") and bricks.normal_convention == "dx"
    assert bricks.height is None and bricks.metallic is None
    rock = sets["rock_wall_08_2k"]
    assert Path(rock.color).name == "rock_wall_08_diff_2k.png" and rock.roughness.endswith("_rough_2k.png")
    assert rock.normal.endswith("_nor_gl_2k.png") and rock.normal_convention == "gl"
    assert rock.height.endswith("_disp_2k.png") and len(rock.files) == 4


def test_find_pbr_sets_bad_folders(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="PBR texture folder .* does not exist"):
        find_pbr_sets(tmp_path / "nope")
    _png(tmp_path / "only" / "Wood_Roughness.png")
    _png(tmp_path / "only" / "holiday.png")
    with pytest.raises(FileNotFoundError, match=r"no PBR texture sets under .*only \(2 image\(s\), none a base-colour"):
        find_pbr_sets(tmp_path / "only")


def test_procedural_sets_are_cached_tile_and_read_back_as_ambientcg(tmp_path: Path):
    sets = procedural_pbr_sets(tmp_path, n=4)
    assert [s.name.split("_")[0] for s in sets] == ["tiles", "planks", "stone", "plaster"]
    mtimes = [Path(f).stat().st_mtime_ns for s in sets for f in s.files]
    again = procedural_pbr_sets(tmp_path, n=4)  # cached: not drawn or written again
    assert again == sets and [Path(f).stat().st_mtime_ns for s in again for f in s.files] == mtimes
    assert find_pbr_sets(tmp_path / "pbr") == sorted(sets, key=lambda s: s.name)  # as a user's ambientCG folder
    assert pbr_pool(None, tmp_path, n_procedural=4) == sets
    other = procedural_pbr_sets(tmp_path / "b", n=4)  # same seed elsewhere: the same images
    for s, o in zip(sets, other, strict=True):
        for f, g in zip(s.files, o.files, strict=True):
            assert Path(f).read_bytes() == Path(g).read_bytes()
    for s in sets:
        color = np.asarray(Image.open(s.color), dtype=np.float64)
        # Seamless: the step across the tile's border is no larger than the steps inside it.
        inside = np.abs(np.diff(color, axis=1)).mean()
        assert np.abs(color[:, 0] - color[:, -1]).mean() <= 3 * inside + 1
        n = np.asarray(Image.open(s.normal), dtype=np.float64) / 255 * 2 - 1
        assert n.shape[-1] == 3 and (n[..., 2] > 0).all()
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=0.02)
        assert np.asarray(Image.open(s.roughness)).ndim == 2 and np.asarray(Image.open(s.height)).std() > 1


def test_normal_map_convention():
    """OpenGL tangent space: a surface rising towards +u tilts its normal to -u (red < 0.5); one rising up the image
    (towards +v, i.e. towards row 0) tilts it to -v (green < 0.5)."""
    size = 16
    ramp = np.tile(np.sin(2 * np.pi * np.arange(size) / size), (size, 1))  # periodic, rising at column 0
    n = _normal_from_height(ramp, strength=1.0)[size // 2, 0].astype(int) - 128
    assert n[0] < -10 and abs(n[1]) <= 1 and n[2] > 0
    n = _normal_from_height(ramp.T[::-1], strength=1.0)[0, size // 2].astype(int) - 128  # rising up the image
    assert n[1] < -10 and abs(n[0]) <= 1


def _objects() -> list[DatasetObject]:
    return [DatasetObject(obj_id=i, name=f"o{i}", category="c", source="t", mesh_path=f"/m{i}.obj", diameter_m=0.1,
                          texture_path="/own.png" if i == 0 else None) for i in range(4)]


def _sets(tmp_path: Path) -> list[PBRSet]:
    return find_pbr_sets(_library(tmp_path / "pbr"))


def _scene(cfg, pbr_sets, seed=7):
    return sample_scene(cfg, _objects(), np.random.default_rng(seed), scene_id=0, seed=seed,
                        textures=["/t0.png", "/t1.png"], hdris=["/h.exr"], pbr_sets=pbr_sets)


_PBR_FIELDS = ("kind", "texture", "roughness_map", "metallic_map", "metallic", "normal_map", "normal_convention",
               "normal_strength", "height_map", "bump_strength", "uv_scale")


def _base(m: MaterialSpec) -> dict:
    return {k: v for k, v in dataclasses.asdict(m).items() if k not in _PBR_FIELDS}


def test_pbr_draws_leave_every_other_draw_alone(tmp_path: Path):
    """PBR sets and bumps come from ``make_rng(seed, "pbr", ...)``: the scene's other values are those it gets
    without any PBR set, whatever the shares."""
    sets = _sets(tmp_path)
    cfg = load_config("default", ["materials.p_wall_pbr=1", "materials.p_floor_pbr=1", "materials.p_object_pbr=1",
                                  "materials.p_bump=1", "materials.p_wall_hdri=0"])
    plain = _scene(load_config("default", ["materials.p_wall_hdri=0", "materials.p_bump=0"]), [])
    dressed = _scene(cfg, sets)
    assert [_base(o.material) for o in plain.objects] == [_base(o.material) for o in dressed.objects]
    for k in ("wall_material", "floor_material"):
        assert _base(getattr(plain.box, k)) == _base(getattr(dressed.box, k))
    assert plain.box.size == dressed.box.size and plain.lights == dressed.lights and plain.world == dressed.world
    side, h = dressed.box.size[0], dressed.box.size[2]
    for m, (su, sv) in ((dressed.box.floor_material, (side, side)), (dressed.box.wall_material, (side, h))):
        assert m.kind == "texture" and m.texture in {s.color for s in sets} and m.roughness_map
        tile = su / m.uv_scale[0]
        assert 0.25 <= tile <= 1.0 and m.uv_scale[1] == pytest.approx(sv / tile)  # square tiles of pbr_tile_m
        assert (m.normal_map is not None) or m.bump_strength > 0
    assert dressed.box.floor_material.metallic == 0.0
    for o, p in zip(dressed.objects, plain.objects, strict=True):
        if p.material.kind == "mesh":  # an object keeping its own texture keeps it, with a bump from it
            assert o.material.texture == "/own.png" and o.material.roughness_map is None
            assert 0.1 <= o.material.bump_strength <= 0.5
        else:
            assert o.material.texture in {s.color for s in sets} and o.material.uv_scale == (1.0, 1.0)
    assert _scene(cfg, sets).to_dict() == dressed.to_dict()  # deterministic


def test_pbr_shares(tmp_path: Path):
    sets = _sets(tmp_path)
    walls = floors = bumps = 0
    cfg = load_config("default", ["materials.p_wall_pbr=0.5", "materials.p_floor_pbr=0", "materials.p_bump=0"])
    for seed in range(200):
        s = _scene(cfg, sets, seed)
        hdri_wall = s.box.wall_material.texture == "/h.exr"
        walls += s.box.wall_material.roughness_map is not None
        assert not (hdri_wall and s.box.wall_material.roughness_map)  # HDRI walls stay HDRI walls
        floors += s.box.floor_material.roughness_map is not None
        bumps += sum(o.material.bump_strength > 0 for o in s.objects)
    assert 0.25 * 200 < walls < 0.45 * 200  # (1 - p_wall_hdri) * p_wall_pbr = 0.35
    assert floors == 0 and bumps == 0
    none = _scene(load_config("default"), [])  # no sets at all: plain materials
    assert none.box.floor_material.roughness_map is None


def test_paper_preset_and_bounds():
    m = load_config("paper").materials
    assert m.p_wall_pbr == 1.0 and m.p_floor_pbr == 1.0
    with pytest.raises(ConfigError, match="materials.p_floor_pbr must be a probability in"):
        load_config("default", ["materials.p_floor_pbr=1.5"])
    with pytest.raises(ConfigError, match="materials.pbr_tile_m must be > 0"):
        load_config("default", ["materials.pbr_tile_m=[0, 1]"])


def test_spec_round_trip_and_old_specs(tmp_path: Path):
    sets = _sets(tmp_path)
    cfg = load_config("default", ["materials.p_wall_pbr=1", "materials.p_floor_pbr=1", "materials.p_wall_hdri=0"])
    spec = _scene(cfg, sets)
    assert SceneSpec.from_dict(spec.to_dict()).to_dict() == spec.to_dict()
    old = spec.to_dict()
    for m in [o["material"] for o in old["objects"]] + [old["box"]["wall_material"], old["box"]["floor_material"]]:
        for k in _PBR_FIELDS[2:]:
            if k != "metallic":
                m.pop(k)
    back = SceneSpec.from_dict(old)  # a spec written before PBR materials: plain Principled BSDFs
    assert back.box.floor_material.normal_map is None and back.box.floor_material.uv_scale == (1.0, 1.0)
    assert back.box.floor_material.bump_strength == 0.0


def test_pbr_maps_are_portable_asset_references(tmp_path: Path):
    sets = _sets(tmp_path)
    cfg = load_config("default", ["materials.p_wall_pbr=1", "materials.p_floor_pbr=1", "materials.p_wall_hdri=0"])
    spec = _scene(cfg, sets)
    root = tmp_path / "ds"
    root.mkdir()
    d = spec.to_dict()
    d["objects"], d["world"]["hdri"] = [], None  # (their files do not exist here) the box's materials
    rec = portable_scene_dict(d, root)
    for k in ("texture", "roughness_map", "normal_map"):
        ref = rec["box"]["floor_material"][k]
        assert ref.startswith("sha256:") and str(tmp_path) not in ref
    pool = [f for s in sets for f in s.files]
    back = scene_from_record(rec, root, pool)
    assert back.box.floor_material.normal_map == spec.box.floor_material.normal_map
    assert back.box.wall_material.roughness_map == spec.box.wall_material.roughness_map
