"""The README's bad-input table, one test per row: the input, and exactly what the user sees.

Every row also checks that nothing already rendered is lost.
"""

import json
import subprocess
from pathlib import Path

import pytest
import trimesh

from generator.cli import library_note, main
from generator.tools.verify import verify_dataset

pytestmark = pytest.mark.pybullet  # the default mesh source is the embedded pybullet_data library


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def run(capsys, out, cache, *extra, shards=1):
    argv = ["render", "--config", "fake", "--out", str(out), "--shards", str(shards), "--workers", "0", "--quiet",
            "--set", f'assets.cache="{cache}"', "--set", "assets.max_objects=4", *extra]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse and the asset-folder checks exit with a message
        rc = e.code if isinstance(e.code, int) else 1
        if not isinstance(e.code, int):
            print(e.code, file=__import__("sys").stderr)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize(
    "override, message",
    [
        ("scene.views_per_scene=-1", "error: config: scene.views_per_scene must be > 0, got -1"),
        ("camera.widht=3", "error: config: unknown config key(s) in camera: ['widht']"),
        ('camera.width="wide"', "error: config: camera.width must be an integer, got 'wide'"),
        ("scene.objects_per_scene=[5, 2]", "error: config: scene.objects_per_scene is a [min, max] range"),
        ("physics.timestep_s=0", "error: config: physics.timestep_s must be > 0, got 0.0"),
        ("physics.bogus=1", "error: config: unknown config key(s) in physics: ['bogus']"),
        ("lighting.temperature_k=[500, 6000]",
         "error: config: lighting.temperature_k must be >= 1000, got [500.0, 6000.0]"),
        ("render.max_bounces=-1", "error: config: render.max_bounces must be in [0, 1024], got -1"),
        ('render.device="tpu"', "error: config: render.device must be one of ['CPU', 'GPU', 'CUDA', 'OPTIX', 'HIP', "
                                "'ONEAPI', 'METAL'], got 'TPU'"),
        ("output.format_version=3",
         "error: config: output.format_version must be a shard format version in [1, 2], got 3"),
    ],
)
def test_invalid_config_values(capsys, tmp_path, cache, override, message):
    rc, out, err = run(capsys, tmp_path / "ds", cache, "--set", override)
    assert rc == 2 and message in err
    assert not (tmp_path / "ds").exists()  # nothing created for a config that cannot run


def test_negative_shard_count(capsys, tmp_path, cache):
    rc, _, err = run(capsys, tmp_path / "ds", cache, shards=-1)
    assert rc == 2 and "--shards, --start and --workers must be >= 0" in err


def test_missing_mesh_folder(capsys, tmp_path, cache):
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--meshes", str(tmp_path / "nope"))
    assert rc == 1 and f"error: --meshes {tmp_path / 'nope'}: no such folder" in err


def test_mesh_folder_without_usable_meshes(capsys, tmp_path, cache):
    bad = tmp_path / "meshes"
    bad.mkdir()
    (bad / "garbage.obj").write_bytes(b"\x00\xff" * 100)
    (bad / "empty.ply").write_bytes(b"")
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--meshes", str(bad))
    assert rc == 1 and "error: no usable meshes in" in err


def test_missing_hdri_folder(capsys, tmp_path, cache):
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--hdris", str(tmp_path / "nope"))
    assert rc == 1 and f"error: --hdris {tmp_path / 'nope'}: no such folder" in err


def test_hdri_folder_without_hdris(capsys, tmp_path, cache):
    d = tmp_path / "hdris"
    d.mkdir()
    (d / "readme.txt").write_text("no maps here")
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--hdris", str(d))
    assert rc == 1 and "error: HDRIs:" in err


def test_missing_pbr_texture_folder(capsys, tmp_path, cache):
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--pbr-textures", str(tmp_path / "nope"))
    assert rc == 1 and f"error: --pbr-textures {tmp_path / 'nope'}: no such folder" in err


def test_pbr_texture_folder_without_sets(capsys, tmp_path, cache):
    """Images, but none named as a set's base-colour map (a roughness map alone, a photo)."""
    from PIL import Image

    d = tmp_path / "pbr"
    (d / "Wood").mkdir(parents=True)
    Image.new("RGB", (4, 4)).save(d / "Wood" / "Wood_Roughness.png")
    Image.new("RGB", (4, 4)).save(d / "holiday.jpg")
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--pbr-textures", str(d))
    assert rc == 1 and f"error: PBR textures: no PBR texture sets under {d} (2 image(s), none a base-colour" in err
    assert "<Name>_Color.jpg" in err and "<name>_diff_1k.jpg" in err


def test_render_shard_on_a_shard_another_worker_holds(capsys, tmp_path, cache):
    from generator.run.claims import ShardClaim

    out = tmp_path / "ds"
    assert run(capsys, out, cache)[0] == 0
    held = ShardClaim.try_acquire(out, 1)  # a live worker (this test) is rendering shard 1
    argv = ["render-shard", "--config", "fake", "--out", str(out), "--quiet", "--set", f'assets.cache="{cache}"',
            "--set", "assets.max_objects=4"]
    rc, out_s = main([*argv, "--index", "1"]), capsys.readouterr().out
    assert rc == 75 and "shard 1: busy (another worker holds its claim); exit 75: retry later" in out_s
    assert main([*argv, "--index", "0"]) == 0 and "shard 0: complete" in capsys.readouterr().out
    held.release()
    assert verify_dataset(out).shards_ok == [0]


def test_dataset_rendered_with_another_config(capsys, tmp_path, cache):
    assert run(capsys, tmp_path / "ds", cache)[0] == 0
    rc, _, err = run(capsys, tmp_path / "ds", cache, "--set", "render.samples=5", shards=2)
    assert rc == 1 and "was rendered with a different config" in err
    assert verify_dataset(tmp_path / "ds").shards_ok == [0]


@pytest.fixture
def tmpfs(tmp_path):
    """A small tmpfs (the CI machine runs as root, like this one); unmounted afterwards."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_full_disk(capsys, tmpfs, cache):
    out = tmpfs / "ds"
    assert run(capsys, out, cache)[0] == 0
    filler = tmpfs / "filler"
    with open(filler, "wb") as f:  # fill the file system to the last byte
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    rc, out_s, err = run(capsys, out, cache, shards=3)
    assert rc == 1
    assert "writing shard 1: disk full" in err and "Complete shards are kept" in err
    rep = verify_dataset(out)
    assert rep.shards_ok == [0] and rep.ok and rep.incomplete == []  # the failed shard left nothing behind
    filler.unlink()
    assert run(capsys, out, cache, shards=3)[0] == 0  # after freeing space, the same command resumes
    assert verify_dataset(out).shards_ok == [0, 1, 2]


def test_read_only_output(capsys, tmpfs, cache):
    out = tmpfs / "ds"
    assert run(capsys, out, cache)[0] == 0
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    try:
        rc, _, err = run(capsys, out, cache, shards=2)
        assert rc == 1 and f"error: output folder {out} is not writable" in err
        assert verify_dataset(out).shards_ok == [0]
    finally:
        subprocess.run(["mount", "-o", "remount,rw", str(tmpfs)], check=True)


def test_corrupt_dataset_json(capsys, tmp_path, cache):
    d = tmp_path / "ds"
    d.mkdir()
    (d / "dataset.json").write_text(json.dumps({"schema": "something-else"}))
    rc, _, err = run(capsys, d, cache)
    assert rc == 1 and "dataset.json: not a shapenet6d-dataset file (schema='something-else')" in err
    assert Path(d / "dataset.json").read_text() == json.dumps({"schema": "something-else"})  # left untouched


def _digest(folder):
    import hashlib

    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_deleted_dataset_json_next_to_shards(capsys, tmp_path, cache):
    out = tmp_path / "ds"
    assert run(capsys, out, cache)[0] == 0
    (out / "dataset.json").unlink()
    models = _digest(out / "models")
    rc, _, err = run(capsys, out, cache, shards=2)
    assert rc == 1
    assert (f"error: {out}/dataset.json is missing but {out}/shards holds 1 shard folder(s) (shard-000000, ...): "
            "refusing to write a new dataset.json and models/ under them; restore dataset.json, or render into a new "
            "--out folder") in err
    assert not (out / "dataset.json").exists() and _digest(out / "models") == models


def test_shard_of_another_config_in_the_folder(capsys, tmp_path, cache):
    import shutil

    out, other = tmp_path / "ds", tmp_path / "other"
    assert run(capsys, out, cache)[0] == 0
    assert run(capsys, other, cache, "--set", "render.samples=5", shards=2)[0] == 0
    shutil.copytree(other / "shards" / "shard-000001", out / "shards" / "shard-000001")  # a stray copy
    rc, _, err = run(capsys, out, cache, shards=2)
    intruder = out / "shards" / "shard-000001"
    assert rc == 1
    assert (f"shard 1 FAILED: DatasetConfigMismatchError: {intruder}: shard 1 was rendered with config ") in err
    assert f"but {out}/dataset.json has config " in err and "a dataset never mixes configs" in err
    assert main(["verify", str(out), "--quiet"]) == 1
    assert f"PROBLEM  {intruder}: shard 1 was rendered with config " in capsys.readouterr().out


def test_full_disk_while_openexr_writes_a_frame(capsys, tmpfs, cache, monkeypatch):
    """The disk fills while a frame is written: OpenEXR raises a RuntimeError without errno; same message. (Shard
    format 1, whose frames OpenEXR writes; format 2's are plain file writes, whose errno says ENOSPC.)"""
    from generator.testing.fake_renderer import FakeRenderer

    out = tmpfs / "ds"
    v1 = ("--set", "output.format_version=1")
    assert run(capsys, out, cache, *v1)[0] == 0
    filler = tmpfs / "filler"
    real_render = FakeRenderer.render

    def render_then_fill(self, spec):
        images = real_render(self, spec)
        if not filler.exists():
            with open(filler, "wb", buffering=0) as f:  # page-sized writes: the file system ends up truly full
                try:
                    while True:
                        f.write(b"\0" * 4096)
                except OSError:
                    pass
        return images

    monkeypatch.setattr(FakeRenderer, "render", render_then_fill)
    rc, _, err = run(capsys, out, cache, *v1, shards=2)
    assert rc == 1
    assert "shard 1 FAILED: OutputError: writing shard 1: disk full (" in err
    assert ".exr). Complete shards are kept; fix it and rerun the same command to resume." in err
    rep = verify_dataset(out)
    assert rep.shards_ok == [0] and rep.ok and rep.incomplete == []
    filler.unlink()
    monkeypatch.setattr(FakeRenderer, "render", real_render)
    assert run(capsys, out, cache, *v1, shards=2)[0] == 0
    assert verify_dataset(out).shards_ok == [0, 1]


def test_dataset_url_without_fsspec(capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "fsspec", None)  # not installed
    assert main(["stats", "s3://bucket/ds"]) == 1
    assert ("error: s3://bucket/ds: reading or writing a dataset by URL needs fsspec (and s3fs for s3://): pip "
            "install 'shapenet6d-factory[remote]'") in capsys.readouterr().err
    assert main(["verify", "s3://bucket/ds", "--quiet"]) == 1
    assert "PROBLEM  s3://bucket/ds: reading or writing a dataset by URL needs fsspec" in capsys.readouterr().out


def test_migrate_a_corrupt_shard(capsys, tmp_path, cache):
    out = tmp_path / "ds"
    assert run(capsys, out, cache, "--set", "output.format_version=1")[0] == 0
    victim = out / "shards" / "shard-000000" / "frames" / "000001.exr"
    data = bytearray(victim.read_bytes())
    data[-5] ^= 0xFF
    victim.write_bytes(bytes(data))
    assert main(["migrate", str(out), "--quiet"]) == 1
    assert f"error: {victim}: checksum mismatch (corrupted)" in capsys.readouterr().err
    assert victim.read_bytes() == bytes(data)  # nothing rewritten, nothing lost
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["shard-000000"]


def test_torn_shard_after_power_loss(capsys, tmp_path, cache):
    out = tmp_path / "ds"
    assert run(capsys, out, cache, shards=2)[0] == 0
    victim = out / "shards" / "shard-000001" / "annotations.npz"
    victim.write_bytes(victim.read_bytes()[:10])  # the manifest made it to disk, this file's data did not
    rc, stdout, _ = run(capsys, out, cache, shards=2)
    assert rc == 0 and "1 rendered, 1 already complete" in stdout
    assert verify_dataset(out).shards_ok == [0, 1]
    assert len(list((out / "shards").glob(".stale-shard-000001-*"))) == 1  # the torn copy is kept aside


@pytest.fixture(scope="module")
def one_shard(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("one") / "ds"
    assert main(["render", "--config", "fake", "--out", str(out), "--shards", "1", "--workers", "0", "--quiet",
                 "--set", f'assets.cache="{cache}"', "--set", "assets.max_objects=4"]) == 0
    return out


@pytest.fixture
def rendered_copy(one_shard, tmp_path):
    import shutil

    shutil.copytree(one_shard, tmp_path / "ds")
    return tmp_path / "ds"


def test_models_changed_after_rendering(capsys, rendered_copy, cache):
    out = rendered_copy
    mesh = out / "models" / "obj_000001.obj"
    mesh.write_text(mesh.read_text().replace("v ", "v 1", 1))
    capsys.readouterr()
    assert main(["verify", str(out), "--quiet"]) == 1
    o = capsys.readouterr().out
    assert f"PROBLEM  {mesh}: size " in o and f"B listed in {out}/dataset.json" in o
    rc, _, err = run(capsys, out, cache, shards=2)  # resume refuses to render against other meshes
    assert rc == 1 and f"error: {out}/dataset.json does not describe {mesh} (" in err
    assert "dataset.json was replaced or models/ changed; restore them, or render into a new --out folder" in err
    assert not (out / "shards" / "shard-000001").exists()


@pytest.mark.parametrize("damage, problem", [
    (lambda d: _set_key(d / "shards/shard-000000/manifest.json", "num_frames", "two"),
     "shards/shard-000000/manifest.json: 'num_frames' must be an integer >= 0, got 'two'"),
    (lambda d: (d / "shards/shard-000000/manifest.json").write_text("[" * 5000 + "]" * 5000),
     "shards/shard-000000/manifest.json: not valid JSON: nested more than 32 levels"),
    (lambda d: _symlink_out(d), "shards/shard-000000: shard folder is a symlink out of the dataset (to "),
])
def test_malformed_or_hostile_dataset(capsys, rendered_copy, damage, problem):
    out = rendered_copy
    damage(out)
    capsys.readouterr()
    assert main(["verify", str(out), "--quiet"]) == 1
    assert f"PROBLEM  {out}/{problem}" in capsys.readouterr().out
    assert main(["stats", str(out)]) == 1  # every reader of the dataset: the same clean error, no traceback
    assert f"error: {out}/{problem}" in capsys.readouterr().err


def _set_key(path, key, value):
    m = json.loads(path.read_text())
    m[key] = value
    path.write_text(json.dumps(m))


def _symlink_out(d):
    import shutil

    outside = d.parent / "elsewhere"
    shutil.move(d / "shards" / "shard-000000", outside)
    (d / "shards" / "shard-000000").symlink_to(outside, target_is_directory=True)


def test_paper_preset_says_the_embedded_library_is_not_shapenet(capsys, tmp_path, cache):
    """A tiny config derived from `paper` (fake renderer, 4 objects): without --meshes, `render` says the embedded
    library is not ShapeNet and how to point it at ShapeNetCore; with a ShapeNet folder, it says nothing of it."""
    from generator.config import load_config

    cfg_file = tmp_path / "paper_tiny.json"
    cfg_file.write_text(json.dumps({
        "base": "paper", "render": {"renderer": "fake"},
        "camera": {"width": 64, "height": 48, "fx": 60.0, "fy": 60.0},
        "scene": {"placement": "floor", "scenes_per_shard": 1, "views_per_scene": 1, "objects_per_scene": [1, 2]},
        "assets": {"max_objects": 4, "num_hdris": 1, "collision": "hull", "cache": str(cache)},
    }))
    assert load_config(str(cfg_file)).assets.meant_for == "shapenet"  # inherited from paper
    argv = ["render", "--config", str(cfg_file), "--shards", "1", "--workers", "0", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "NOT ShapeNet" in err and "assets.meshes = 'default'" in err and "--meshes /path/to/ShapeNetCore.v2" in err
    shapenet = tmp_path / "ShapeNetCore.v2" / "03797390" / "mug1" / "models"
    shapenet.mkdir(parents=True)
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    box.export(shapenet / "model_normalized.obj")
    assert main([*argv, "--out", str(tmp_path / "b"), "--meshes", str(tmp_path / "ShapeNetCore.v2")]) == 0
    assert "ShapeNet" not in capsys.readouterr().err
    assert "NOT ShapeNet" not in "\n".join(  # the other presets are not meant for ShapeNet: no note
        library_note(load_config(name)) or "" for name in ("default", "tiny", "small", "fake"))
