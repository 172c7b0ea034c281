"""The render-one-shard loop on the FakeRenderer: determinism, resume, crash safety, geometry of annotations."""

import json

import numpy as np
import pytest

from generator.core.conventions import invert_T, is_rotation
from generator.core.meshio import load_obj
from generator.core.raster import rasterize
from generator.formats.shards import ShardFormatError, open_dataset, read_dataset_info
from generator.run.dataset import DatasetConfigMismatchError, open_or_create_dataset
from generator.run.shard import render_shard
from generator.testing import fake_config, make_fake_dataset, procedural_objects
from generator.tools.verify import verify_dataset


def _all_annotations(root):
    ds = open_dataset(root)
    return {s.index: s.annotations.to_npz_dict() for s in ds.shards()}


def test_same_seed_same_dataset(tmp_path):
    a = make_fake_dataset(tmp_path / "a", shards=2, seed=5)
    b = make_fake_dataset(tmp_path / "b", shards=2, seed=5)
    A, B = _all_annotations(a), _all_annotations(b)
    assert A.keys() == B.keys() == {0, 1}
    for i in A:
        for k in A[i]:
            np.testing.assert_array_equal(A[i][k], B[i][k], err_msg=f"shard {i} {k}")
    fa, fb = open_dataset(a).read_frame(1, 3), open_dataset(b).read_frame(1, 3)
    for k in fa.images:
        np.testing.assert_array_equal(fa.images[k], fb.images[k])
    # Different shard index -> different scenes; different seed -> different dataset.
    assert not np.allclose(A[0]["T_world_cam"], A[1]["T_world_cam"])
    c = make_fake_dataset(tmp_path / "c", shards=1, seed=6)
    assert not np.allclose(_all_annotations(c)[0]["T_world_cam"], A[0]["T_world_cam"])


def test_shard_is_function_of_config_and_index(tmp_path):
    # Rendering shard 1 alone gives the same shard as rendering 0 then 1.
    full = make_fake_dataset(tmp_path / "full", shards=2, seed=2)
    cfg = fake_config(seed=2)
    objs = procedural_objects(tmp_path / "solo" / ".procedural", n=6, seed=2)
    ctx = open_or_create_dataset(tmp_path / "solo", cfg, progress=False, prepared=objs, pools=([], []))
    from generator.testing.fake_renderer import FakeRenderer

    render_shard(ctx, 1, FakeRenderer())
    A, B = _all_annotations(full)[1], _all_annotations(tmp_path / "solo")[1]
    for k in A:
        np.testing.assert_array_equal(A[k], B[k])


def test_resume_renders_only_missing(tmp_path):
    import shutil

    root = make_fake_dataset(tmp_path / "ds", shards=3, seed=1)
    before = _all_annotations(root)
    m0 = (root / "shards" / "shard-000000" / "manifest.json").stat().st_mtime_ns
    shutil.rmtree(root / "shards" / "shard-000001")
    make_fake_dataset(root, shards=3, seed=1)  # same config: resumes
    assert (root / "shards" / "shard-000000" / "manifest.json").stat().st_mtime_ns == m0  # never touched again
    after = _all_annotations(root)
    for k in before[1]:
        np.testing.assert_array_equal(before[1][k], after[1][k])
    assert verify_dataset(root).ok


def test_crash_mid_shard_then_resume(tmp_path):
    cfg = fake_config(seed=3)
    objs = procedural_objects(tmp_path / ".procedural", n=6, seed=3)
    ctx = open_or_create_dataset(tmp_path / "ds", cfg, progress=False, prepared=objs, pools=([], []))
    from generator.testing.fake_renderer import FakeRenderer

    class Dies(FakeRenderer):
        calls = 0

        def render(self, spec):
            Dies.calls += 1
            if Dies.calls == 2:
                raise KeyboardInterrupt  # not a scene failure: the whole shard must be abandoned
            return super().render(spec)

    with pytest.raises(KeyboardInterrupt):
        render_shard(ctx, 0, Dies())
    ds = open_dataset(tmp_path / "ds")
    assert ds.shard_indices == [] and ds.incomplete() == []
    render_shard(ctx, 0, FakeRenderer())
    assert open_dataset(tmp_path / "ds").shard_indices == [0]


def test_scene_failure_is_resampled_and_recorded(tmp_path):
    cfg = fake_config(seed=4)
    objs = procedural_objects(tmp_path / ".procedural", n=6, seed=4)
    ctx = open_or_create_dataset(tmp_path / "ds", cfg, progress=False, prepared=objs, pools=([], []))
    from generator.testing.fake_renderer import FakeRenderer

    class Flaky(FakeRenderer):
        calls = 0

        def render(self, spec):
            Flaky.calls += 1
            if Flaky.calls == 1:
                raise RuntimeError("Blender error: out of memory")
            return super().render(spec)

    path = render_shard(ctx, 0, Flaky())
    m = json.loads((path / "manifest.json").read_text())
    assert m["num_scenes"] == cfg.scene.scenes_per_shard
    assert any("out of memory" in s["reason"] for s in m["skipped"])


def test_config_mismatch_refused(tmp_path):
    root = make_fake_dataset(tmp_path / "ds", shards=1, seed=0)
    with pytest.raises(DatasetConfigMismatchError, match="different config"):
        open_or_create_dataset(root, fake_config(seed=1), progress=False, prepared=[], pools=([], []))


def test_annotations_agree_with_geometry(tmp_path):
    """Project each canonical mesh with K and T_cam_obj: it must reproduce the stored mask and depth."""
    root = make_fake_dataset(tmp_path / "ds", shards=1, seed=7, width=96, height=72)
    ds = open_dataset(root)
    checked = 0
    for s, f in ds.frames():
        fr = ds.read_frame(s, f)
        K = fr.annotation.K
        H, W = fr.images["depth"].shape
        for ia in fr.annotation.instances:
            assert is_rotation(ia.T_cam_obj[:3, :3])
            V, F, _ = load_obj(ds.object_mesh_path(ia.obj_id))
            Vc = V @ ia.T_cam_obj[:3, :3].T + ia.T_cam_obj[:3, 3]
            r = rasterize(Vc, F, K, H, W)
            assert r.mask.sum() == ia.px_count_all
            m = fr.images["instance"] == ia.inst_id
            assert m.sum() == ia.px_count_visib
            assert not (m & ~r.mask).any()  # visible pixels lie inside the unoccluded silhouette
            if ia.visib_fract >= 0.9 and m.sum() > 20:
                np.testing.assert_allclose(fr.images["depth"][m], r.depth[m], atol=0.5e-4 + 1e-6)  # 0.1 mm steps
                checked += 1
        # Camera pose and T_cam_obj agree: T_world_obj = T_world_cam @ T_cam_obj is the same for all views.
    assert checked > 3
    a = ds.shard(0).annotations
    T_world_obj = np.einsum("fij,fjk->fik", a.T_world_cam[a.inst_frame], a.T_cam_obj)
    scene_of = a.scene_id[a.inst_frame]
    for sc in np.unique(scene_of):
        for iid in np.unique(a.inst_id[scene_of == sc]):
            rows = np.nonzero((scene_of == sc) & (a.inst_id == iid))[0]
            np.testing.assert_allclose(T_world_obj[rows], np.broadcast_to(T_world_obj[rows[0]], (len(rows), 4, 4)),
                                       atol=1e-9)
    assert np.allclose(invert_T(a.T_world_cam[0]) @ a.T_world_cam[0], np.eye(4))


def test_dataset_lock_wait_has_a_deadline(tmp_path):
    """A worker waiting for another process's dataset-creation lock gives up with a clear error after the deadline
    instead of waiting forever; a free lock is taken at once."""
    import fcntl

    from generator.errors import OutputError
    from generator.run.dataset import _locked

    lock = tmp_path / ".dataset.lock"
    with open(lock, "a+") as holder:  # another open file description: flock conflicts as across processes
        fcntl.flock(holder, fcntl.LOCK_EX)
        with pytest.raises(OutputError, match="held this lock"):
            with _locked(lock, timeout_s=1.0):
                pass
        fcntl.flock(holder, fcntl.LOCK_UN)
    with _locked(lock, timeout_s=1.0):
        pass


def test_retries_after_a_post_render_failure_get_their_own_seeds(tmp_path, monkeypatch):
    """A scene that fails after rendering (here: in annotation) is retried with the seed of (scene k, attempt a):
    two failed scenes of one shard get different retry seeds."""
    import generator.run.shard as pipeline
    from generator.core.conventions import derive_seed
    from generator.run.shard import MAX_SCENE_ATTEMPTS
    from generator.testing.fake_renderer import FakeRenderer

    cfg = fake_config(seed=4, scenes_per_shard=2)
    objs = procedural_objects(tmp_path / ".procedural", n=6, seed=4)
    ctx = open_or_create_dataset(tmp_path / "ds", cfg, progress=False, prepared=objs, pools=([], []))
    real, failed = pipeline.annotate_scene, set()

    def first_attempt_fails(spec, images):
        if spec.scene_id not in failed:
            failed.add(spec.scene_id)
            raise ValueError("annotation failed")
        return real(spec, images)

    monkeypatch.setattr(pipeline, "annotate_scene", first_attempt_fails)
    rendered = []

    class Recording(FakeRenderer):
        def render(self, spec):
            rendered.append((spec.scene_id, spec.seed))
            return super().render(spec)

    path = render_shard(ctx, 0, Recording())
    attempt_of = {derive_seed(4, "shard", 0, "scene", k, "attempt", a): (k, a)
                  for k in (0, 1) for a in range(MAX_SCENE_ATTEMPTS)}
    # Every render is seeded from its own scene's attempts; per scene the first render failed, the second is kept.
    assert [attempt_of.get(seed, (None,))[0] for _, seed in rendered] == [0, 0, 1, 1]
    retried = [rendered[1][1], rendered[3][1]]
    assert retried[0] != retried[1] and min(attempt_of[s][1] for s in retried) >= 1
    scenes = json.loads((path / "scenes.json").read_text())["scenes"]
    assert [s["seed"] for s in scenes] == retried
    skipped = json.loads((path / "manifest.json").read_text())["skipped"]
    for k, seed in zip((0, 1), retried, strict=True):  # the attempt that worked follows the recorded failures
        assert attempt_of[seed][1] == 1 + max(s["attempt"] for s in skipped if s["scene_id"] == k)


@pytest.mark.parametrize("error", ["config", "input"])
def test_configuration_errors_are_not_resampled(tmp_path, error):
    """The retry loop resamples scene failures only: a configuration or input error stops the shard at once."""
    from generator.config import ConfigError
    from generator.errors import InputError
    from generator.testing.fake_renderer import FakeRenderer

    cfg = fake_config(seed=4)
    objs = procedural_objects(tmp_path / ".procedural", n=6, seed=4)
    ctx = open_or_create_dataset(tmp_path / "ds", cfg, progress=False, prepared=objs, pools=([], []))
    calls = []

    class Misconfigured(FakeRenderer):
        def render(self, spec):
            calls.append(spec.scene_id)
            if error == "config":
                raise ConfigError("render.device must be one of ['CPU', 'CUDA', 'OPTIX'], got 'METAL'")
            raise InputError("textures: no .jpg/.png files under /textures")

    with pytest.raises(ConfigError if error == "config" else InputError):
        render_shard(ctx, 0, Misconfigured())
    assert calls == [0]  # not retried with another seed
    ds = open_dataset(tmp_path / "ds")
    assert ds.shard_indices == [] and ds.incomplete() == []


def test_a_bad_config_built_in_code_never_reaches_dataset_json(tmp_path):
    import dataclasses

    from generator.config import ConfigError

    cfg = fake_config(seed=4)
    bad = dataclasses.replace(cfg, lighting=dataclasses.replace(cfg.lighting, temperature_k=(8000.0, 2500.0)))
    with pytest.raises(ConfigError, match="lighting.temperature_k is a"):
        open_or_create_dataset(tmp_path / "ds", bad, progress=False, prepared=[], pools=([], []))
    assert not (tmp_path / "ds").exists()


# --------------------------------------------------------------------------- one config per dataset, durable shards
def _tree_digest(folder):
    import hashlib

    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _small(root, seed, shards):
    return make_fake_dataset(root, shards=shards, seed=seed, scenes_per_shard=1, views_per_scene=2)


def test_shard_of_another_config_is_refused_everywhere(tmp_path):
    """A shard copied in from a dataset of another config: resume, reader and verify refuse it, naming it."""
    import shutil

    from generator.formats.shards import ShardFormatError
    from generator.run.dataset import DatasetConfigMismatchError

    a, b = _small(tmp_path / "a", 0, 2), _small(tmp_path / "b", 1, 3)
    shutil.copytree(b / "shards" / "shard-000002", a / "shards" / "shard-000002")
    intruder = a / "shards" / "shard-000002"
    with pytest.raises(DatasetConfigMismatchError, match=f"{intruder}: shard 2 was rendered with config"):
        _small(a, 0, 3)  # resume with the dataset's own config
    with pytest.raises(ShardFormatError, match=f"{intruder}: shard 2 was rendered with config .* never mixes"):
        open_dataset(a).shards()
    rep = verify_dataset(a)
    assert rep.shards_ok == [0, 1]
    assert any(p.startswith(f"{intruder}: shard 2 was rendered with config") for p in rep.problems), rep.problems


def test_replaced_dataset_json_is_refused(tmp_path):
    """dataset.json swapped for another config's: rendering with that config refuses the old shards, and so does
    the reader."""
    import shutil

    from generator.formats.shards import ShardFormatError
    from generator.run.dataset import DatasetConfigMismatchError

    a = _small(tmp_path / "a", 0, 1)
    cfg1 = fake_config(seed=1, scenes_per_shard=1, views_per_scene=2)  # another config, the same objects
    same_objects = procedural_objects(tmp_path / ".same", n=6, seed=0)
    open_or_create_dataset(tmp_path / "b", cfg1, progress=False, prepared=same_objects, pools=([], []))
    shutil.copyfile(tmp_path / "b" / "dataset.json", a / "dataset.json")
    before = _tree_digest(a / "shards")
    with pytest.raises(DatasetConfigMismatchError, match="shard-000000: shard 0 was rendered with config"):
        _small(a, 1, 1)  # the config the new dataset.json names
    with pytest.raises(ShardFormatError, match="shard-000000: shard 0 was rendered with config"):
        open_dataset(a).shards()
    assert _tree_digest(a / "shards") == before  # nothing rewritten


def test_dataset_json_of_another_object_table_is_refused(tmp_path):
    """Same config, another object table (another run's dataset.json): resume refuses to render against models/."""
    import shutil

    a = _small(tmp_path / "a", 0, 1)
    cfg = fake_config(seed=0, scenes_per_shard=1, views_per_scene=2)
    other_objects = procedural_objects(tmp_path / ".other", n=6, seed=5)
    open_or_create_dataset(tmp_path / "b", cfg, progress=False, prepared=other_objects, pools=([], []))
    shutil.copyfile(tmp_path / "b" / "dataset.json", a / "dataset.json")
    with pytest.raises(ShardFormatError, match=r"objects.json: .*B, not the \d+ B with the SHA-256 .*dataset.json"):
        _small(a, 0, 2)  # dataset.json names another objects.json than the one beside it
    shutil.copyfile(tmp_path / "b" / "objects.json", a / "objects.json")
    with pytest.raises(DatasetConfigMismatchError, match=r"dataset.json does not describe .*models/obj_0000\d\d.obj"):
        _small(a, 0, 2)
    assert open_dataset(a).shard_indices == [0] and not verify_dataset(a).ok


def test_deleted_dataset_json_next_to_shards_is_refused(tmp_path):
    root = _small(tmp_path / "ds", 0, 2)
    (root / "dataset.json").unlink()
    models = _tree_digest(root / "models")
    cfg = fake_config(seed=0, scenes_per_shard=1, views_per_scene=2)
    objs = procedural_objects(tmp_path / ".other", n=3, seed=9)  # another object table would break every obj_id
    with pytest.raises(DatasetConfigMismatchError, match=r"dataset.json is missing but .*shards holds 2 shard folder"):
        open_or_create_dataset(root, cfg, progress=False, prepared=objs, pools=([], []))
    assert not (root / "dataset.json").exists()
    assert _tree_digest(root / "models") == models  # models/ never rewritten under existing shards


def test_dataset_json_v3_keeps_objects_apart_and_v2_v1_still_resume(tmp_path):
    from generator.formats.migrate import migrate_dataset
    from generator.formats.shards import (
        OBJECTS_FILE,
        canonical_json_sha256,
        dataset_info_sha256,
        read_dataset_info,
        sha256_file,
    )

    root = _small(tmp_path / "ds", 0, 1)
    stored = json.loads((root / "dataset.json").read_text())
    assert stored["schema_version"] == 3 and not {"objects", "files", "library"} & set(stored)
    rec = stored["objects_file"]
    assert rec["path"] == OBJECTS_FILE and rec["size"] == (root / OBJECTS_FILE).stat().st_size
    assert rec["sha256"] == sha256_file(root / OBJECTS_FILE) and rec["num_objects"] == 6
    assert stored["self_sha256"] == canonical_json_sha256({k: v for k, v in stored.items() if k != "self_sha256"})
    info = read_dataset_info(root)  # merged: objects, files at the top as version 2 stores them
    assert info["self_sha256"] == dataset_info_sha256(info) and len(info["objects"]) == 6
    listed = {e["path"]: e for e in info["files"]}
    on_disk = {p.relative_to(root).as_posix() for p in (root / "models").rglob("*") if p.is_file()}
    assert set(listed) == on_disk and "models/obj_000001.obj" in listed
    for rel, e in listed.items():
        assert e["size"] == (root / rel).stat().st_size and e["sha256"] == sha256_file(root / rel)
    # Version 2 (everything in dataset.json) is still read, verified and resumed, and left as it is.
    v2 = {k: v for k, v in info.items() if k not in ("objects_file", "self_sha256")} | {"schema_version": 2}
    v2["self_sha256"] = canonical_json_sha256(v2)
    (root / "dataset.json").write_text(json.dumps(v2))
    (root / OBJECTS_FILE).unlink()
    text = (root / "dataset.json").read_text()
    assert open_dataset(root).shard_indices == [0] and verify_dataset(root).ok
    _small(root, 0, 2)  # render --shards 2: num_shards is recorded in the version-2 file, which stays version 2
    assert verify_dataset(root).shards_ok == [0, 1]
    assert json.loads((root / "dataset.json").read_text())["schema_version"] == 2
    assert not (root / OBJECTS_FILE).exists()
    # `migrate` upgrades version 2 to 3: the same record, the table in objects.json.
    before = read_dataset_info(root)
    summary = migrate_dataset(root)
    assert "dataset.json version 2 -> 3" in summary.line()
    after = read_dataset_info(root)
    assert after["schema_version"] == 3 and (root / OBJECTS_FILE).is_file()
    drop = ("schema_version", "self_sha256", "objects_file")
    assert {k: v for k, v in after.items() if k not in drop} == {k: v for k, v in before.items() if k not in drop}
    assert verify_dataset(root).ok and "version 3 kept" in migrate_dataset(root).line()
    # A version-1 dataset.json (no checksums) is still read, verified and resumed, and left as it is.
    v1 = {k: v for k, v in before.items() if k not in ("files", "self_sha256")} | {"schema_version": 1}
    (root / "dataset.json").write_text(json.dumps(v1))
    (root / OBJECTS_FILE).unlink()
    text = (root / "dataset.json").read_text()
    assert open_dataset(root).shard_indices == [0, 1]
    assert verify_dataset(root).ok
    _small(root, 0, 3)
    assert verify_dataset(root).shards_ok == [0, 1, 2] and (root / "dataset.json").read_text() == text
    assert "version 1 kept" in migrate_dataset(root).line()
    # The upgrade in docs/FORMAT.md ("Versioning"), step by step: the result verifies as version 2.
    from generator.formats.shards import atomic_write_json, dataset_files

    info = json.loads((root / "dataset.json").read_text())
    info.pop("self_sha256", None)
    info.update(schema_version=2, files=dataset_files(root))
    info["self_sha256"] = canonical_json_sha256(info)
    atomic_write_json(root / "dataset.json", info)
    rep = verify_dataset(root)
    assert rep.ok and rep.shards_ok == [0, 1, 2] and open_dataset(root).info["schema_version"] == 2


def test_torn_shard_is_rendered_again(tmp_path):
    """A manifest whose files fail the size check (a power loss on a file system that reordered writes) is not a
    complete shard: resume moves it aside and renders it again, identically."""
    from generator.run.shard import is_complete, shard_state

    root = _small(tmp_path / "ds", 2, 2)
    before = _all_annotations(root)
    victim = root / "shards" / "shard-000001" / "frames" / "000001.zip"
    victim.write_bytes(victim.read_bytes()[:50])
    (root / "shards" / "shard-000000" / "manifest.json").write_bytes(b"\0" * 64)  # a torn manifest, same story
    assert shard_state(root, 1) == "torn" and not is_complete(root, 1) and not is_complete(root, 0)
    _small(root, 2, 2)
    assert verify_dataset(root).shards_ok == [0, 1]
    after = _all_annotations(root)
    for i in (0, 1):
        for k in before[i]:
            np.testing.assert_array_equal(before[i][k], after[i][k])
    stale = sorted(p.name for p in (root / "shards").iterdir() if p.name.startswith(".stale-"))
    assert len(stale) == 2 and stale[0].startswith(".stale-shard-000000-")  # kept aside, not deleted
    assert (root / "shards" / stale[1] / "frames" / "000001.zip").stat().st_size == 50


def test_disk_full_without_errno(tmp_path, monkeypatch):
    """OpenEXR reports a full disk as a RuntimeError without errno: the same message as the errno case."""
    import os

    import generator.formats.writer as shards_mod
    from generator.errors import OutputError
    from generator.testing.fake_renderer import FakeRenderer

    cfg = fake_config(seed=0, scenes_per_shard=1, views_per_scene=2)
    ctx = open_or_create_dataset(tmp_path / "ds", cfg, progress=False,
                                 prepared=procedural_objects(tmp_path / ".p", n=3), pools=([], []))
    exr = str(tmp_path / "x.exr")

    def no_space(path, images, version):  # what OpenEXR 3.3 raises on a full tmpfs (seen in a real run)
        raise RuntimeError(f'Failed to write pixel data to image file "{exr}". No space left on device.')

    monkeypatch.setattr(shards_mod, "write_frame", no_space)
    with pytest.raises(OutputError, match=rf"^writing shard 0: disk full \({exr}\)\. Complete shards are kept; fix it"):
        render_shard(ctx, 0, FakeRenderer())

    def opaque(path, images, version):
        raise RuntimeError("Iex: cannot write scanline block")

    monkeypatch.setattr(shards_mod, "write_frame", opaque)
    with pytest.raises(RuntimeError, match="Iex: cannot write") as ei:  # plenty of space: not a disk-full error
        render_shard(ctx, 0, FakeRenderer())
    assert not isinstance(ei.value, OutputError)

    class Full:  # the output file system has no block left: an error without errno is taken as the full disk
        f_bavail = f_bfree = 0
        f_frsize = 4096

    monkeypatch.setattr(os, "statvfs", lambda p: Full())
    with pytest.raises(OutputError, match=r"^writing shard 0: disk full \(.*ds\)\. Complete shards are kept"):
        render_shard(ctx, 0, FakeRenderer())
    assert open_dataset(tmp_path / "ds").incomplete() == []  # nothing half-written left behind


def test_max_objects_draws_every_category_and_dataset_json_records_it(tmp_path):
    """A ShapeNet-like folder whose first synset (airplane, sorted first) has more meshes than max_objects: the
    library holds every category (the first N in sorted order would be airplanes only) and dataset.json says which
    meshes were chosen from how many."""
    import trimesh

    from generator.config import load_config
    from generator.core.meshio import write_obj

    root = tmp_path / "ShapeNetCore.v2"
    synsets = {"02691156": ("airplane", 6), "02876657": ("bottle", 2), "03797390": ("mug", 1)}
    for synset, (_, n) in synsets.items():
        for k in range(n):
            m = trimesh.creation.box(extents=(1.0 + 0.1 * k, 0.5, 0.3))
            p = root / synset / f"model{k}" / "models" / "model_normalized.obj"
            p.parent.mkdir(parents=True)
            write_obj(p, m.vertices, m.faces)
    cfg = load_config("fake", [f'assets.meshes="shapenet:{root}"', "assets.max_objects=4",
                               f'assets.cache="{tmp_path / "cache"}"', 'assets.collision="hull"'])
    open_or_create_dataset(tmp_path / "ds", cfg, progress=False, pools=([], []))
    info = read_dataset_info(tmp_path / "ds")
    cats = sorted(o["category"] for o in info["objects"])
    assert len(cats) == 4 and set(cats) == {"airplane", "bottle", "mug"}
    assert max(cats.count(c) for c in set(cats)) == 2  # one repeat, after every category had one
    lib = info["library"]
    assert lib["selection"] == "category-stratified" and lib["candidates"] == 9 and lib["rejected"] == []
    assert [e["name"] for e in lib["chosen"]] == [o["name"] for o in info["objects"]]
    assert {e["category"] for e in lib["chosen"]} == {"airplane", "bottle", "mug"}
    assert lib["categories"]["airplane"]["candidates"] == 6 and lib["categories"]["mug"] == {"candidates": 1,
                                                                                             "chosen": 1}
    assert sum(c["chosen"] for c in lib["categories"].values()) == 4
    assert verify_dataset(tmp_path / "ds").ok
