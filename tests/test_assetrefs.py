"""Portable scenes.json (generator.formats.assetrefs): no absolute path is stored, and every reference resolves back to
the same file, also on "another machine" where the dataset and the pools live elsewhere."""

import dataclasses
import shutil

import numpy as np
import pytest
from PIL import Image

from generator.errors import InputError
from generator.formats.assetrefs import asset_ref, resolve_asset_ref, scene_from_record
from generator.formats.shards import open_dataset
from generator.run.dataset import open_or_create_dataset
from generator.run.shard import render_shard
from generator.testing import fake_config, procedural_objects
from generator.testing.fake_renderer import FakeRenderer


def _png(path, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.random.default_rng(seed).integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(path)
    return str(path)


def _strings(x):
    if isinstance(x, str):
        yield x
    elif isinstance(x, dict):
        for v in x.values():
            yield from _strings(v)
    elif isinstance(x, list):
        for v in x:
            yield from _strings(v)


@pytest.fixture
def dataset(tmp_path):
    """A fake-renderer dataset whose scenes use pool textures, pool HDRIs (world and walls) and own textures."""
    pool = tmp_path / "pool"
    textures = [_png(pool / "textures" / f"tex_{i}.png", i) for i in range(3)]
    hdris = []
    for i in range(2):
        p = pool / "hdris" / f"sky_{i}.exr"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(f"not really an EXR {i}".encode())  # the FakeRenderer does not read HDRIs
        hdris.append(str(p))
    objs = procedural_objects(tmp_path / "src", n=4, seed=2)
    for k, o in enumerate(objs[:2]):
        o.texture_path = _png(tmp_path / "src" / f"own_{k}.png", 10 + k)
    cfg = fake_config(seed=2)
    cfg = dataclasses.replace(cfg, materials=dataclasses.replace(cfg.materials, p_mesh_texture=0.5, p_texture=0.5,
                                                                 p_wall_hdri=1.0))
    root = tmp_path / "ds"
    ctx = open_or_create_dataset(root, cfg, progress=False, prepared=objs, pools=(textures, hdris))
    rendered = []

    class Recording(FakeRenderer):
        def render(self, spec):
            rendered.append(spec.to_dict())
            return super().render(spec)

    r = Recording()
    for i in range(2):
        render_shard(ctx, i, r)
    return root, textures, hdris, rendered


def test_scenes_json_holds_no_absolute_path_and_resolves_to_the_same_files(dataset, tmp_path):
    root, textures, hdris, rendered = dataset
    records = [sc for s in open_dataset(root).shards() for sc in s.scenes()]
    assert len(records) == len(rendered) == 4
    refs = []
    for rec in records:
        for s in _strings(rec):
            assert not s.startswith("/") and str(tmp_path) not in s, s
        refs += [o["mesh_path"] for o in rec["objects"]] + [o["material"]["texture"] for o in rec["objects"]]
        refs += [rec["world"]["hdri"], rec["box"]["wall_material"]["texture"], rec["box"]["floor_material"]["texture"]]
    kinds = {("pool" if r.startswith("sha256:") else r.split("_")[0]) for r in refs if r}
    assert kinds == {"pool", "models/obj"}  # pool textures/HDRIs by content, meshes and own textures relative
    assert any(r.endswith(".png") and r.startswith("models/") for r in refs if r)  # an own texture was used
    assert any(r.startswith("sha256:") and r.endswith(".exr") for r in refs if r)  # an HDRI was used
    for rec, used in zip(records, rendered, strict=True):
        # Resolved on this machine: exactly the scene that was rendered, path for path.
        assert scene_from_record(rec, root, textures + hdris).to_dict() == used


def test_references_resolve_on_another_machine(dataset, tmp_path):
    root, textures, hdris, rendered = dataset
    other = tmp_path / "elsewhere"
    shutil.copytree(root, other / "data" / "ds")
    shutil.copytree(tmp_path / "pool", other / "assets")
    pools = sorted(str(p) for p in (other / "assets").rglob("*") if p.is_file())
    records = [sc for s in open_dataset(other / "data" / "ds").shards() for sc in s.scenes()]
    for rec, used in zip(records, rendered, strict=True):
        spec = scene_from_record(rec, other / "data" / "ds", pools)
        here = spec.to_dict()
        pairs = [(a["mesh_path"], b["mesh_path"]) for a, b in zip(here["objects"], used["objects"], strict=True)]
        pairs += [(a["material"]["texture"], b["material"]["texture"])
                  for a, b in zip(here["objects"], used["objects"], strict=True)]
        pairs += [(here["world"]["hdri"], used["world"]["hdri"])]
        pairs += [(here["box"][k]["texture"], used["box"][k]["texture"]) for k in ("wall_material", "floor_material")]
        for new, old in pairs:
            assert (new is None) == (old is None)
            if new is not None:
                assert new.startswith(str(other)) and open(new, "rb").read() == open(old, "rb").read()
    # Without the pools, a content reference is a clear error naming the asset.
    pool_ref = next(r for rec in records for r in _strings(rec) if r.startswith("sha256:"))
    with pytest.raises(InputError, match=r"asset '.*' \(sha256 [0-9a-f]{12}…\) is in none of the 0"):
        resolve_asset_ref(pool_ref, other / "data" / "ds", [])


def test_asset_ref_forms(tmp_path):
    inside = tmp_path / "ds" / "models" / "obj_000001.png"
    outside = tmp_path / "pool" / "brick.png"
    _png(inside, 0)
    _png(outside, 1)
    assert asset_ref(str(inside), tmp_path / "ds") == "models/obj_000001.png"
    ref = asset_ref(str(outside), tmp_path / "ds")
    assert ref.startswith("sha256:") and ref.endswith("/brick.png") and len(ref) == len("sha256:/brick.png") + 64
    assert asset_ref(None, tmp_path) is None
    renamed = tmp_path / "other" / "renamed.png"  # found by content even under another name
    renamed.parent.mkdir()
    shutil.copyfile(outside, renamed)
    assert resolve_asset_ref(ref, tmp_path / "ds", [str(inside), str(renamed)]) == str(renamed)
    with pytest.raises(InputError, match="leaves the dataset folder"):
        resolve_asset_ref("../secret.png", tmp_path / "ds")
    assert resolve_asset_ref("/legacy/absolute.png", tmp_path / "ds") == "/legacy/absolute.png"
