"""Shard format (versions 1 and 2): writer/reader round trip, atomic publication, untrusted input, verify."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from generator.cli import main as cli_main
from generator.formats.shards import (
    DATASET_FILE,
    MANIFEST_FILE,
    FrameAnnotation,
    InstanceAnnotation,
    ShardFormatError,
    ShardWriter,
    open_dataset,
    read_frame_exr,
    write_frame_exr,
)
from generator.testing import edit_dataset_info, make_fake_dataset
from generator.tools.verify import verify_dataset


def _images(rng, H=6, W=8):
    return {
        "rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "depth": rng.uniform(0.2, 2.0, (H, W)).astype(np.float32),
        "instance": rng.integers(0, 3, (H, W)).astype(np.uint16),
        "uv": rng.uniform(0, 1, (H, W, 2)).astype(np.float32),
        "normal": rng.normal(size=(H, W, 3)).astype(np.float32),
    }


def _ann(rng, n_inst, scene_id=0, view_id=0):
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    insts = []
    for i in range(n_inst):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = rng.normal(size=3)
        insts.append(InstanceAnnotation(i + 1, 10 + i, T, rng.integers(0, 8, 4).astype(np.int32),
                                        rng.integers(0, 8, 4).astype(np.int32), 40 + i, 20 + i, 0.5))
    K = np.array([[50.0, 0, 3.5], [0, 51.0, 2.5], [0, 0, 1]])
    return FrameAnnotation(scene_id, view_id, K, np.eye(4), insts)


@pytest.fixture
def dataset_dir(tmp_path):
    # A minimal version-1 dataset.json (no dataset-level checksums): the reader still reads version 1.
    (tmp_path / DATASET_FILE).write_text(json.dumps({"schema": "shapenet6d-dataset", "schema_version": 1,
                                                     "config": {}, "config_hash": "abc", "objects": [
        {"obj_id": k, "name": f"o{k}", "mesh": f"models/obj_{k:06d}.obj", "diameter_m": 0.1} for k in range(10, 15)
    ]}))
    return tmp_path


def test_exr_round_trip_exact(tmp_path):
    rng = np.random.default_rng(0)
    im = _images(rng, 13, 17)
    im["rgb"][0, :3] = [[0, 0, 0], [255, 255, 255], [1, 128, 254]]  # extremes survive the half encoding
    write_frame_exr(tmp_path / "f.exr", im)
    back = read_frame_exr(tmp_path / "f.exr")
    for k in ("rgb", "depth", "instance", "uv"):
        assert back[k].dtype == im[k].dtype, k
        np.testing.assert_array_equal(back[k], im[k], err_msg=k)
    np.testing.assert_allclose(back["normal"], im["normal"], atol=2e-3)  # stored as half, by design
    # Every uint8 value survives rgb -> half -> rgb.
    allv = {"rgb": np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, 2), "depth": np.zeros((16, 16)),
            "instance": np.zeros((16, 16), np.uint16), "uv": np.zeros((16, 16, 2))}
    write_frame_exr(tmp_path / "g.exr", allv)
    np.testing.assert_array_equal(read_frame_exr(tmp_path / "g.exr")["rgb"], allv["rgb"])


def _assert_images_match(got: dict, want: dict, version: int) -> None:
    """Version 1 returns what was written; version 2 exact RGB and ids, depth within 0.05 mm, UV within 1/8192."""
    for k in ("rgb", "instance"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    if version == 1:
        for k in ("depth", "uv"):
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        return
    assert got["depth"].dtype == np.float32 and got["uv"].dtype == np.float32
    assert np.abs(got["depth"].astype(np.float64) - want["depth"]).max() <= 0.5e-4 + 1e-7
    d = np.abs(got["uv"].astype(np.float64) - want["uv"])
    assert np.minimum(d, 1 - d).max() <= 0.5 / 4096 + 1e-7


@pytest.mark.parametrize("version", [1, 2])
def test_write_read_round_trip_every_field(dataset_dir, version):
    rng = np.random.default_rng(1)
    frames = [(_images(rng), _ann(rng, n, scene_id=3, view_id=v)) for v, n in enumerate([2, 0, 3])]
    with ShardWriter(dataset_dir, 4, seed=99, config_hash="abc", format_version=version) as w:
        for im, a in frames:
            w.add_frame(im, a)
        w.add_scene({"scene_id": 3})
        w.record_skip("scene 3 attempt 0", "test reason")
        path = w.finalize(software={"renderer": "test"}, timings={"render_s": 1.0})
    assert path.name == "shard-000004"
    ds = open_dataset(dataset_dir)
    assert ds.shard_indices == [4]
    s = ds.shard(4)
    assert s.num_frames == 3 and s.image_size == (6, 8) and s.format_version == version
    assert s.manifest["schema_version"] == version
    assert s.manifest["seed"] == 99 and s.manifest["skipped"][0]["reason"] == "test reason"
    assert s.manifest["software"]["renderer"] == "test" and "numpy" in s.manifest["software"]
    assert s.scenes() == [{"scene_id": 3}]
    for f, (im, a) in enumerate(frames):
        fr = ds.read_frame(4, f)
        _assert_images_match(fr.images, im, version)
        b = fr.annotation
        assert (b.scene_id, b.view_id) == (a.scene_id, a.view_id)
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.T_world_cam, a.T_world_cam)
        assert len(b.instances) == len(a.instances)
        for x, y in zip(a.instances, b.instances, strict=True):
            assert (x.inst_id, x.obj_id, x.px_count_all, x.px_count_visib) == (y.inst_id, y.obj_id, y.px_count_all,
                                                                                 y.px_count_visib)
            np.testing.assert_array_equal(x.T_cam_obj, y.T_cam_obj)
            np.testing.assert_array_equal(x.bbox_obj, y.bbox_obj)
            np.testing.assert_array_equal(x.bbox_visib, y.bbox_visib)
            assert x.visib_fract == pytest.approx(y.visib_fract)
    assert list(ds.frames()) == [(4, 0), (4, 1), (4, 2)]
    assert len(ds.instance_table()["obj_id"]) == 5


@pytest.mark.parametrize("version", [1, 2])
def test_background_writer_writes_the_same_bytes_and_waits_for_them(dataset_dir, tmp_path, version):
    """``background=True`` (what ``render_shard`` uses): frames encoded on the writer's thread, in order, at most
    ``max_pending`` waiting; the published files are byte for byte the foreground writer's."""
    rng = np.random.default_rng(3)
    frames = [(_images(rng, 24, 32), _ann(rng, 2, view_id=v)) for v in range(5)]
    other = tmp_path / "fg"
    shutil.copytree(dataset_dir, other)
    paths = []
    for root, bg in ((dataset_dir, True), (other, False)):
        with ShardWriter(root, 0, seed=0, config_hash="abc", format_version=version, background=bg,
                         max_pending=2) as w:
            for im, a in frames:
                mine = {k: v.copy() for k, v in im.items()}
                w.add_frame(mine, a)
                for v in mine.values():  # the caller may reuse its buffers at once: the writer has its own copy
                    v[...] = 0
                assert w.pending_writes <= 2
            w.flush()
            assert w.pending_writes == 0
            paths.append(w.finalize())
    a, b = (json.loads((p / MANIFEST_FILE).read_text())["files"] for p in paths)
    assert a == b and len(a) == 5 + 2  # frames, annotations, scenes
    for f, (im, _) in enumerate(frames):
        _assert_images_match(open_dataset(dataset_dir).read_frame(0, f).images, im, version)


def test_a_failed_background_write_raises_and_publishes_nothing(dataset_dir, monkeypatch):
    import generator.formats.writer as shards

    rng = np.random.default_rng(4)

    def broken(path, images, version):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(shards, "write_frame", broken)
    with pytest.raises(OSError, match="No space left"):
        with ShardWriter(dataset_dir, 0, seed=0, background=True) as w:
            w.add_frame(_images(rng), _ann(rng, 1))
            w.finalize()
    assert not (dataset_dir / "shards" / "shard-000000").exists()
    assert not list((dataset_dir / "shards").glob(".tmp-*"))  # the temporary folder is gone too
    with pytest.raises(ValueError, match="max_pending"):
        ShardWriter(dataset_dir, 1, seed=0, background=True, max_pending=0)
    assert not (dataset_dir / "shards").exists() or not list((dataset_dir / "shards").glob(".tmp-*"))
    assert not list((dataset_dir / "shards").glob(".tmp-*"))


def test_annotations_without_images(dataset_dir):
    rng = np.random.default_rng(2)
    with ShardWriter(dataset_dir, 0, seed=0) as w:
        w.add_frame(_images(rng), _ann(rng, 2))
        w.finalize()
    os.remove(dataset_dir / "shards" / "shard-000000" / "frames" / "000000.zip")
    ds = open_dataset(dataset_dir)
    assert len(ds.frame_annotation(0, 0).instances) == 2  # annotations never touch the images
    with pytest.raises(ShardFormatError, match="000000.zip: missing"):
        ds.read_frame(0, 0)


def test_crash_leaves_no_complete_shard(dataset_dir):
    rng = np.random.default_rng(3)
    with pytest.raises(RuntimeError):
        with ShardWriter(dataset_dir, 0, seed=0) as w:
            w.add_frame(_images(rng), _ann(rng, 1))
            raise RuntimeError("renderer died")
    assert open_dataset(dataset_dir).shard_indices == []
    assert not any((dataset_dir / "shards").iterdir())  # temporary folder removed
    # A writer killed before finalize leaves only a .tmp-* folder: invisible to readers, reported as incomplete.
    w = ShardWriter(dataset_dir, 1, seed=0)
    w.add_frame(_images(rng), _ann(rng, 1))
    ds = open_dataset(dataset_dir)
    assert ds.shard_indices == [] and len(ds.incomplete()) == 1
    w.abort()


def test_second_writer_does_not_overwrite(dataset_dir):
    rng = np.random.default_rng(4)
    a, b = ShardWriter(dataset_dir, 0, seed=1), ShardWriter(dataset_dir, 0, seed=2)
    a.add_frame(_images(rng), _ann(rng, 1))
    b.add_frame(_images(rng), _ann(rng, 1))
    a.finalize()
    b.finalize()  # loses the race: discarded, the first shard stands
    ds = open_dataset(dataset_dir)
    assert ds.shard(0).manifest["seed"] == 1
    assert ds.incomplete() == []


def test_wrong_schema_version(dataset_dir):
    rng = np.random.default_rng(5)
    with ShardWriter(dataset_dir, 0, seed=0) as w:
        w.add_frame(_images(rng), _ann(rng, 1))
        p = w.finalize()
    m = json.loads((p / MANIFEST_FILE).read_text())
    m["schema_version"] = 99
    (p / MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(ShardFormatError, match=r"manifest.json: schema version 99 is not supported"):
        open_dataset(dataset_dir).shards()
    d = json.loads((dataset_dir / DATASET_FILE).read_text())
    d["schema_version"] = 99
    (dataset_dir / DATASET_FILE).write_text(json.dumps(d))
    with pytest.raises(ShardFormatError, match="dataset.json: schema version 99"):
        open_dataset(dataset_dir)


@pytest.mark.parametrize("bad", ["../x", "/etc/passwd", "frames/../../x", "a\\b", ""])
def test_reader_rejects_escaping_paths(dataset_dir, bad):
    rng = np.random.default_rng(6)
    with ShardWriter(dataset_dir, 0, seed=0) as w:
        w.add_frame(_images(rng), _ann(rng, 1))
        p = w.finalize()
    m = json.loads((p / MANIFEST_FILE).read_text())
    m["files"][0]["path"] = bad
    (p / MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(ShardFormatError, match="manifest.json: unsafe path"):
        open_dataset(dataset_dir).shards()


def test_pickled_annotations_refused(dataset_dir):
    rng = np.random.default_rng(7)
    with ShardWriter(dataset_dir, 0, seed=0) as w:
        w.add_frame(_images(rng), _ann(rng, 1))
        p = w.finalize()
    from generator.formats.shards import load_annotations

    arrays = load_annotations(p / "annotations.npz").to_npz_dict()
    arrays["scene_id"] = np.array([object()], dtype=object)  # a pickle: refused from its header, never unpickled
    np.savez(p / "annotations.npz", **arrays)
    s = open_dataset(dataset_dir).shard(0)
    s._files["annotations.npz"]["size"] = (p / "annotations.npz").stat().st_size  # pretend the size matches
    with pytest.raises(ShardFormatError, match="annotations.npz: annotation 'scene_id' has dtype object"):
        _ = s.annotations


# ------------------------------------------------------------------------------------------------------- verify
@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake") / "ds", shards=2, scenes_per_shard=1, views_per_scene=2)


@pytest.fixture
def copy_of(rendered, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(rendered, dst)
    return dst


def test_verify_clean_dataset(rendered, capsys):
    rep = verify_dataset(rendered)
    assert rep.ok, rep.problems
    assert rep.shards_ok == [0, 1] and rep.frames_checked == 4
    assert cli_main(["verify", str(rendered), "--quiet"]) == 0
    assert "2 shard(s) OK, 0 problem(s)" in capsys.readouterr().out


def _shard_files(root: Path):
    return sorted(p for p in (root / "shards" / "shard-000000").rglob("*") if p.is_file() and p.name != MANIFEST_FILE)


def test_verify_catches_flipped_byte_in_every_file(rendered, tmp_path):
    for k, victim in enumerate(_shard_files(rendered)):
        dst = tmp_path / f"c{k}"
        shutil.copytree(rendered, dst)
        f = dst / victim.relative_to(rendered)
        data = bytearray(f.read_bytes())
        data[len(data) // 2] ^= 0x01
        f.write_bytes(bytes(data))
        rep = verify_dataset(dst)
        assert not rep.ok, victim
        assert any(str(f) in p and "checksum mismatch" in p for p in rep.problems), rep.problems


def test_verify_catches_missing_file(copy_of, capsys):
    victim = copy_of / "shards" / "shard-000001" / "frames" / "000001.zip"
    victim.unlink()
    assert cli_main(["verify", str(copy_of), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert f"{victim}: missing" in out


def test_verify_catches_truncated_frame(copy_of):
    victim = copy_of / "shards" / "shard-000000" / "frames" / "000000.zip"
    victim.write_bytes(victim.read_bytes()[:100])
    rep = verify_dataset(copy_of)
    assert any(str(victim) in p and "truncated" in p for p in rep.problems), rep.problems
    # The reader refuses it too, naming the file, before any decoder sees it.
    with pytest.raises(ShardFormatError, match="000000.zip: size 100 B"):
        open_dataset(copy_of).read_frame(0, 0)


def test_verify_catches_escaping_manifest_path(copy_of):
    mpath = copy_of / "shards" / "shard-000000" / MANIFEST_FILE
    m = json.loads(mpath.read_text())
    m["files"][0]["path"] = "../x"
    mpath.write_text(json.dumps(m))
    rep = verify_dataset(copy_of)
    assert any(str(mpath) in p and "'../x'" in p for p in rep.problems), rep.problems


def test_verify_catches_inconsistent_annotation(copy_of):
    # A self-consistent manifest (checksums recomputed) whose annotations disagree with the mask: deep checks.
    from generator.formats.shards import load_annotations, sha256_file

    sdir = copy_of / "shards" / "shard-000000"
    a = load_annotations(sdir / "annotations.npz")
    a.px_count_visib[0] += 5
    a.T_cam_obj[1][:3, :3] *= -1  # a reflection: det -1
    np.savez_compressed(sdir / "annotations.npz", **a.to_npz_dict())
    mpath = sdir / MANIFEST_FILE
    m = json.loads(mpath.read_text())
    for e in m["files"]:
        if e["path"] == "annotations.npz":
            e["size"] = (sdir / "annotations.npz").stat().st_size
            e["sha256"] = sha256_file(sdir / "annotations.npz")
    mpath.write_text(json.dumps(m))
    rep = verify_dataset(copy_of)
    assert any("px_count_visib" in p for p in rep.problems), rep.problems
    assert any("not a rigid transform" in p for p in rep.problems), rep.problems


def test_verify_reports_incomplete_and_unlisted(copy_of, capsys):
    (copy_of / "shards" / ".tmp-shard-000002-1-abcd").mkdir()
    (copy_of / "shards" / "shard-000000" / "extra.bin").write_bytes(b"x")
    rep = verify_dataset(copy_of)
    assert len(rep.incomplete) == 1
    assert any("extra.bin: not listed" in p for p in rep.problems)


# ---------------------------------------------------------------------------------------------------- durability
def test_fsync_order_files_then_manifest_then_parent(dataset_dir, monkeypatch):
    """Power loss: every file and frames/ are durable before the manifest, the manifest before the rename, and the
    shards/ folder (which holds the renamed entry) after it."""
    calls = []
    real = os.fsync
    final = dataset_dir / "shards" / "shard-000000"

    def recording_fsync(fd):
        calls.append((Path(os.readlink(f"/proc/self/fd/{fd}")), final.exists()))
        return real(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    rng = np.random.default_rng(8)
    with ShardWriter(dataset_dir, 0, seed=0) as w:
        for _ in range(3):
            w.add_frame(_images(rng), _ann(rng, 1))
        w.add_scene({"scene_id": 0})
        w.finalize()
    paths = [p for p, _ in calls]
    manifest_at = next(i for i, p in enumerate(paths) if p.name.startswith(f".{MANIFEST_FILE}."))
    tmp = paths[manifest_at].parent
    assert tmp.name.startswith(".tmp-shard-000000-")
    shard_files = [tmp / "frames" / f"{f:06d}.zip" for f in range(3)] + [tmp / "annotations.npz", tmp / "scenes.json"]
    for p in [*shard_files, tmp / "frames", tmp]:
        assert p in paths[:manifest_at], f"{p} not fsynced before the manifest: {paths}"
    assert tmp in paths[manifest_at + 1:]  # the manifest's entry in the shard folder
    assert calls[-1] == (dataset_dir / "shards", True)  # last: the parent folder, after the rename
    assert not any(done for _, done in calls[:-1])  # everything else before the rename


# ---------------------------------------------------------------------------------------------- untrusted input
def _resign(shard_dir, rel):
    """Make the manifest agree with a modified file, so the reader's decoders (not the size check) see it."""
    from generator.formats.shards import sha256_file

    mpath = shard_dir / MANIFEST_FILE
    m = json.loads(mpath.read_text())
    for e in m["files"]:
        if e["path"] == rel:
            e["size"], e["sha256"] = (shard_dir / rel).stat().st_size, sha256_file(shard_dir / rel)
    mpath.write_text(json.dumps(m))


@pytest.mark.parametrize("text", ["[" * 100_000 + "]" * 100_000, '{"a": ' * 40 + "0" + "}" * 40],
                         ids=["past-the-parser's-recursion-limit", "past-MAX_JSON_DEPTH"])
def test_deeply_nested_json_is_a_clean_error(copy_of, text):
    mpath = copy_of / "shards" / "shard-000000" / MANIFEST_FILE
    mpath.write_text(text)
    with pytest.raises(ShardFormatError, match=f"{mpath}: not valid JSON: nested more than 32 levels"):
        open_dataset(copy_of).shards()
    assert any(p.startswith(f"{mpath}: not valid JSON: nested") for p in verify_dataset(copy_of).problems)


@pytest.mark.parametrize("file, mutate, message", [
    ("dataset.json", lambda d: d.update(objects=5), "'objects' must be a list, got 5"),
    ("dataset.json", lambda d: d["objects"][0].update(obj_id="1"), "'objects[0].obj_id' must be an integer >= 1"),
    ("dataset.json", lambda d: d["objects"][1].update(obj_id=1), "obj_id 1 appears twice"),
    ("dataset.json", lambda d: d["objects"][0].update(diameter_m=float("nan")), "'objects[0].diameter_m' must be"),
    ("dataset.json", lambda d: d["objects"][0].update(mesh=["models/x.obj"]), "'objects[0].mesh' must be a string"),
    ("dataset.json", lambda d: d.update(config_hash=None), "'config_hash' must be a string, got None"),
    ("dataset.json", lambda d: d["files"].append({"path": "models/x", "size": "1", "sha256": "0" * 64}),
     "'files[%d].size' must be an integer >= 0"),
    ("manifest.json", lambda m: m.update(num_frames="2"), "'num_frames' must be an integer >= 0, got '2'"),
    ("manifest.json", lambda m: m.update(num_frames=10**12), "num_frames 1000000000000 but only"),
    ("manifest.json", lambda m: m.update(image_size=[48]), "'image_size' must be [H, W]"),
    ("manifest.json", lambda m: m.update(image_size=[10**6, 10**6]), "'image_size' must be [H, W]"),
    ("manifest.json", lambda m: m.update(shard_index=True), "'shard_index' must be an integer"),
    ("manifest.json", lambda m: m["files"][0].update(size=-1), "'files[0].size' must be an integer >= 0"),
    ("manifest.json", lambda m: m["files"][0].update(sha256=7), "'files[0].sha256' must be 64 lowercase hex"),
    ("manifest.json", lambda m: m["files"].append(dict(m["files"][0])), "is listed twice in 'files'"),
    ("manifest.json", lambda m: m.update(files={"a": 1}), "'files' must be a list"),
    ("manifest.json", lambda m: m.update(config_hash=5), "'config_hash' must be a string"),
    ("scenes.json", lambda d: d.update(scenes={}), "'scenes' must be a list, got {}"),
    ("scenes.json", lambda d: d["scenes"][0].update(scene_id=None), "'scenes[0].scene_id' must be an integer"),
    ("scenes.json", lambda d: d["scenes"][0]["camera"].update(clip_near="0.1"), "'scenes[0].camera.clip_near' must"),
    ("scenes.json", lambda d: d.update(schema_version="1"), "schema version '1' is not supported"),
])
def test_wrong_types_are_clean_errors(copy_of, file, mutate, message):
    sdir = copy_of / "shards" / "shard-000000"
    if file == DATASET_FILE:  # re-signed, so that the reader's type checks (not the checksums) speak
        d = edit_dataset_info(copy_of, mutate)
        moved = message.startswith(("'objects", "obj_id", "'files"))  # version 3 keeps them in objects.json
        path = copy_of / ("objects.json" if moved else DATASET_FILE)
    else:
        path = sdir / file
        d = json.loads(path.read_text())
        mutate(d)
        path.write_text(json.dumps(d))
    if "%d" in message:
        message = message % (len(d["files"]) - 1)
    if file == "scenes.json":
        _resign(sdir, file)
    with pytest.raises(ShardFormatError, match=f"{path}: .*" + __import__("re").escape(message)):
        ds = open_dataset(copy_of)
        for s in ds.shards():
            s.scenes()
    rep = verify_dataset(copy_of)  # never raises: reports it, naming the file
    assert any(p.startswith(f"{path}: ") and message in p for p in rep.problems), rep.problems


def _npz_bytes(arrays):
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def test_npz_with_undocumented_member_refused_before_decompressing(copy_of, monkeypatch):
    import zipfile

    from generator.formats.shards import load_annotations

    sdir = copy_of / "shards" / "shard-000000"
    arrays = load_annotations(sdir / "annotations.npz").to_npz_dict()
    (sdir / "annotations.npz").write_bytes(_npz_bytes({**arrays, "payload": np.zeros(1000)}))
    _resign(sdir, "annotations.npz")
    opened = []
    real_open = zipfile.ZipFile.open
    monkeypatch.setattr(zipfile.ZipFile, "open", lambda self, name, *a, **k: opened.append(name) or
                        real_open(self, name, *a, **k))
    with pytest.raises(ShardFormatError, match=r"annotations.npz: undocumented members \['payload.npy'\]"):
        _ = open_dataset(copy_of).shard(0).annotations
    assert opened == []  # refused from the archive's directory: no member was decompressed
    assert any("undocumented members" in p for p in verify_dataset(copy_of).problems)


def test_npz_size_caps_and_lying_headers(copy_of, monkeypatch):
    import io

    import generator.formats.annotations as annotations_mod
    from generator.formats.shards import load_annotations

    sdir = copy_of / "shards" / "shard-000000"
    npz = sdir / "annotations.npz"
    good = npz.read_bytes()
    arrays = load_annotations(npz).to_npz_dict()
    monkeypatch.setattr(annotations_mod, "MAX_NPZ_MEMBER_BYTES", 100)
    with pytest.raises(ShardFormatError, match=r"annotations.npz: member \w+\.npy declares \d+ B, more than the 100 B"):
        load_annotations(npz)
    monkeypatch.setattr(annotations_mod, "MAX_NPZ_MEMBER_BYTES", 256 << 20)
    monkeypatch.setattr(annotations_mod, "MAX_NPZ_BYTES", len(good) - 1)
    with pytest.raises(ShardFormatError, match=rf"annotations.npz: {len(good)} B exceeds the"):
        load_annotations(npz)
    monkeypatch.setattr(annotations_mod, "MAX_NPZ_BYTES", 1 << 30)
    # A header that claims 10^12 rows for a few bytes of data: refused before any allocation.
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<i8", "fortran_order": False, "shape": (10**12,)})
    import zipfile

    with zipfile.ZipFile(npz, "w") as z:
        for k, a in arrays.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, a)
            z.writestr(f"{k}.npy", hdr.getvalue() + b"\0" * 8 if k == "scene_id" else b.getvalue())
    with pytest.raises(ShardFormatError, match=r"member scene_id.npy: header declares shape \(1000000000000,\)"):
        load_annotations(npz)
    npz.write_bytes(good[: len(good) // 2])  # truncated: clean error too
    with pytest.raises(ShardFormatError, match="annotations.npz: cannot read annotations"):
        load_annotations(npz)
    # A JSON file over the cap.
    import generator.formats.files as files_mod

    monkeypatch.setattr(files_mod, "MAX_JSON_BYTES", 200)
    with pytest.raises(ShardFormatError, match=r"dataset.json: \d+ B exceeds the 200 B limit on JSON files"):
        open_dataset(copy_of).shards()


def test_shard_folder_symlinked_out_of_the_dataset(copy_of, tmp_path):
    outside = tmp_path / "elsewhere"
    shutil.move(copy_of / "shards" / "shard-000001", outside)
    link = copy_of / "shards" / "shard-000001"
    link.symlink_to(outside, target_is_directory=True)
    with pytest.raises(ShardFormatError, match=f"{link}: shard folder is a symlink out of the dataset"):
        open_dataset(copy_of).shards()
    rep = verify_dataset(copy_of)
    assert rep.shards_ok == [0] and any(p.startswith(f"{link}: shard folder is a symlink out") for p in rep.problems)


def test_exr_of_another_size_refused_before_decoding(tmp_path, monkeypatch):
    copy_of = make_fake_dataset(tmp_path / "v1", shards=1, scenes_per_shard=1, views_per_scene=1,
                                overrides=("output.format_version=1",))
    sdir = copy_of / "shards" / "shard-000000"
    rng = np.random.default_rng(9)
    write_frame_exr(sdir / "frames" / "000000.exr", _images(rng, 5, 7))
    _resign(sdir, "frames/000000.exr")
    import OpenEXR

    decoded = []
    real = OpenEXR.File
    monkeypatch.setattr(OpenEXR, "File", lambda *a, **k: decoded.append(a) or real(*a, **k))
    with pytest.raises(ShardFormatError, match=r"000000.exr: EXR is 5x7 \(H x W\), the manifest's image_size is 48x64"):
        open_dataset(copy_of).read_frame(0, 0)
    assert decoded == []
    assert any("EXR is 5x7" in p for p in verify_dataset(copy_of).problems)


# ------------------------------------------------------------------------------------- dataset-level checksums
def test_verify_checks_dataset_json_and_models(rendered, tmp_path):
    cases = {
        "flip": lambda d: (d / "models" / "obj_000001.obj").write_bytes(
            (d / "models" / "obj_000001.obj").read_bytes().replace(b"v ", b"v  ", 1)),
        "edit": lambda d: (d / "dataset.json").write_text(
            (d / "dataset.json").read_text().replace('"units": "', '"units": "milli', 1)),
        "table": lambda d: (d / "objects.json").write_text(
            (d / "objects.json").read_text().replace('"diameter_m": ', '"diameter_m": 1', 1)),
        "extra": lambda d: (d / "models" / "stray.obj").write_text("v 0 0 0\n"),
        "gone": lambda d: (d / "models" / "obj_000002.obj").unlink(),
    }
    expect = {
        "flip": "models/obj_000001.obj: size",
        "edit": "dataset.json: checksum mismatch (self_sha256)",
        "table": "objects.json: more than",  # one byte more than dataset.json names
        "extra": "models/stray.obj: not listed in",
        "gone": "models/obj_000002.obj: missing (listed in",
    }
    for name, damage in cases.items():
        d = tmp_path / name
        shutil.copytree(rendered, d)
        damage(d)
        rep = verify_dataset(d)
        assert any(expect[name] in p for p in rep.problems), (name, rep.problems)
    # Same size, other bytes: the checksum catches it.
    d = tmp_path / "same-size"
    shutil.copytree(rendered, d)
    f = d / "models" / "obj_000003.obj"
    b = bytearray(f.read_bytes())
    b[-2] ^= 0x01
    f.write_bytes(bytes(b))
    assert any(f"{f}: checksum mismatch (listed in" in p for p in verify_dataset(d).problems)
