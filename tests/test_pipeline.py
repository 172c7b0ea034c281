"""The render-one-shard loop on the FakeRenderer: determinism, resume, crash safety, geometry of annotations."""

import json

import numpy as np
import pytest

from generator.conventions import invert_T, is_rotation
from generator.meshio import load_obj
from generator.pipeline import DatasetConfigMismatchError, open_or_create_dataset, render_shard
from generator.raster import rasterize
from generator.shards import open_dataset
from generator.testing import fake_config, make_fake_dataset, procedural_objects
from generator.verify import verify_dataset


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
    from generator.fake_renderer import FakeRenderer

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
    from generator.fake_renderer import FakeRenderer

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
    from generator.fake_renderer import FakeRenderer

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
                np.testing.assert_allclose(fr.images["depth"][m], r.depth[m], atol=1e-5)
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
                                       atol=1e-9)  # fmt: skip
    assert np.allclose(invert_T(a.T_world_cam[0]) @ a.T_world_cam[0], np.eye(4))


def test_dataset_lock_wait_has_a_deadline(tmp_path):
    """A worker waiting for another process's dataset-creation lock gives up with a clear error after the deadline
    instead of waiting forever; a free lock is taken at once."""
    import fcntl

    from generator.errors import OutputError
    from generator.pipeline import _locked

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
    import generator.pipeline as pipeline
    from generator.conventions import derive_seed
    from generator.fake_renderer import FakeRenderer
    from generator.pipeline import MAX_SCENE_ATTEMPTS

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
                  for k in (0, 1) for a in range(MAX_SCENE_ATTEMPTS)}  # fmt: skip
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
    from generator.fake_renderer import FakeRenderer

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
