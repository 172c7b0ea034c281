"""Datasets in object storage, against a local S3 server (moto's server mode on 127.0.0.1, started here; never a
remote one): ``open_dataset("s3://...")`` with a read cache, ``verify`` / ``stats`` / ``export-bop`` on a URL,
``render-shard --out s3://...`` uploading with the manifest last, and a cut-off upload being invisible and redone."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from generator.cli import main as cli_main
from generator.shards import open_dataset
from generator.testing import make_fake_dataset

BUCKET = "shapenet6d-test"  # made by the s3 fixture (tests/conftest.py)


@pytest.fixture(scope="module")
def local_ds(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("local") / "ds", shards=2, scenes_per_shard=1, views_per_scene=2)


def _upload(fs, local: Path, prefix: str) -> str:
    fs.put(str(local) + "/", f"{BUCKET}/{prefix}", recursive=True)
    return f"s3://{BUCKET}/{prefix}"


def test_open_verify_stats_export_from_s3(s3, local_ds, tmp_path, capsys, monkeypatch):
    url = _upload(s3, local_ds, "read")
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    ds, ref = open_dataset(url), open_dataset(local_ds)
    assert ds.url == url and ds.root.is_relative_to(tmp_path / "cache")
    assert ds.shard_indices == [0, 1] and not list(ds.root.glob("shards/*/frames/*"))  # nothing fetched yet
    for s, f in ref.frames():
        a, b = ds.read_frame(s, f), ref.read_frame(s, f)
        for k in b.images:
            np.testing.assert_array_equal(a.images[k], b.images[k])
        assert [i.obj_id for i in a.annotation.instances] == [i.obj_id for i in b.annotation.instances]
    assert ds.object_mesh_path(1).read_bytes() == ref.object_mesh_path(1).read_bytes()
    # A shard whose upload was cut off (no manifest object) is invisible to readers, reported as incomplete.
    s3.put(str(local_ds / "shards" / "shard-000001" / "frames") + "/", f"{BUCKET}/read/shards/shard-000007/frames",
           recursive=True)
    assert open_dataset(url).shard_indices == [0, 1]
    assert cli_main(["verify", url, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "2 shard(s) OK, 0 problem(s), 1 incomplete, 4 frame(s) decoded" in out
    assert f"INCOMPLETE  {url}/shards/shard-000007" in out
    assert cli_main(["stats", url, "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["shards_complete"] == 2 and st["frames"] == 4 and st["shard_format_versions"] == {"2": 2}
    assert cli_main(["export-bop", url, str(tmp_path / "bop"), "--quiet"]) == 0
    assert len(list((tmp_path / "bop" / "train_pbr" / "000001" / "rgb").glob("*.png"))) == 2


def test_a_second_open_fetches_only_what_changed(s3, local_ds, tmp_path, monkeypatch):
    """dataset.json (a few KB) on every open; objects.json, models/ and manifests only when they changed."""
    from generator.testing import edit_dataset_info

    url = _upload(s3, local_ds, "reopen")
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    from generator.formats.remote import RemoteStore

    got: list[str] = []
    real = RemoteStore.fetch

    def spy(self, rel, *a, **k):  # a download replaces the cached file (a new inode): count those
        local = self.cache / rel
        before = local.stat().st_ino if local.exists() else None
        out = real(self, rel, *a, **k)
        if out.stat().st_ino != before:
            got.append(rel)
        return out

    monkeypatch.setattr(RemoteStore, "fetch", spy)
    first = open_dataset(url)
    assert first.shard_indices == [0, 1]
    assert {"dataset.json", "objects.json", "shards/shard-000000/manifest.json"} <= set(got)
    assert any(g.startswith("models/") for g in got)
    got.clear()
    assert open_dataset(url).shard_indices == [0, 1] and got == ["dataset.json"]
    # The object table changes (a symmetry set by hand): the next open fetches dataset.json and objects.json.
    edited = tmp_path / "edited"
    shutil.copytree(local_ds, edited)
    edit_dataset_info(edited, lambda d: d["objects"][0].update(symmetry={}))
    s3.put_file(str(edited / "objects.json"), f"{BUCKET}/reopen/objects.json")
    s3.put_file(str(edited / "dataset.json"), f"{BUCKET}/reopen/dataset.json")
    got.clear()
    ds = open_dataset(url)
    assert ds.shard_indices == [0, 1] and sorted(got) == ["dataset.json", "objects.json"]
    assert ds.objects[1]["symmetry"] == {}
    assert len((ds.root / "dataset.json").read_bytes()) < 8192  # small at any object count


def test_an_uploaded_index_spares_the_manifests_and_goes_stale_with_them(s3, local_ds, tmp_path, capsys,
                                                                          monkeypatch):
    """`generator index --data URL` uploads index.npz; a reader of the URL then fetches no manifest or annotations
    to list shards or count instances, and a shard removed from the store makes the index stale."""
    from generator.formats.remote import RemoteStore

    url = _upload(s3, local_ds, "indexed")
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache-a"))
    assert cli_main(["index", "--data", url]) == 0
    assert "written and uploaded" in capsys.readouterr().out
    assert cli_main(["index", "--data", url]) == 0 and "was up to date" in capsys.readouterr().out
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache-b"))  # a fresh reader
    got: list[str] = []
    real = RemoteStore.fetch

    def spy(self, rel, *a, **k):
        got.append(rel)
        return real(self, rel, *a, **k)

    monkeypatch.setattr(RemoteStore, "fetch", spy)
    ds, ref = open_dataset(url), open_dataset(local_ds)
    assert ds.shard_indices == [0, 1] and "index.npz" in got
    assert not [g for g in got if g.startswith("shards/")]  # no manifest fetched to list the shards
    assert cli_main(["stats", "--data", url, "--json"]) == 0
    remote_stats = json.loads(capsys.readouterr().out)
    assert cli_main(["stats", "--data", str(local_ds), "--json"]) == 0
    local_stats = json.loads(capsys.readouterr().out)
    drop = ("bytes_on_disk",)  # a URL counts what the manifests list, a folder what is on disk
    assert {k: v for k, v in remote_stats.items() if k not in drop} == \
        {k: v for k, v in local_stats.items() if k not in drop}
    assert not [g for g in got if g.endswith(("manifest.json", "annotations.npz"))]
    for s, f in ref.frames():  # frames are fetched on first use, checked against the manifest the index holds
        np.testing.assert_array_equal(ds.read_frame(s, f).images["depth"], ref.read_frame(s, f).images["depth"])
    s3.rm(f"{BUCKET}/indexed/shards/shard-000001/manifest.json")
    assert open_dataset(url).shard_indices == [0]  # the listing changed: the index is not used
    assert cli_main(["index", "--data", url]) == 0 and "1 shard(s)" in capsys.readouterr().out


def test_verify_names_corrupt_and_unlisted_objects_by_url(s3, local_ds, tmp_path, capsys, monkeypatch):
    url = _upload(s3, local_ds, "bad")
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    open_dataset(url).read_frame(0, 0)  # cached before the remote copy changes
    victim = f"{BUCKET}/bad/shards/shard-000000/frames/000000.zip"
    data = bytearray(s3.cat_file(victim))
    data[len(data) // 2] ^= 0xFF
    s3.pipe_file(victim, bytes(data))  # same size: only the checksum tells
    s3.pipe_file(f"{BUCKET}/bad/shards/shard-000001/extra.bin", b"x")
    assert cli_main(["verify", url, "--quiet"]) == 1
    out = capsys.readouterr().out
    assert f"PROBLEM  {url}/shards/shard-000000/frames/000000.zip: checksum mismatch" in out
    assert f"PROBLEM  {url}/shards/shard-000001/extra.bin: not listed in its manifest" in out
    # A cached file of another size than the manifest lists (the shard was replaced) is fetched again.
    frame = open_dataset(url).shard(1).file("frames/000001.zip")
    frame.write_bytes(b"stale")
    assert open_dataset(url).shard(1).file("frames/000001.zip").stat().st_size > 5


def test_render_shard_uploads_manifest_last_and_redoes_a_cut_off_upload(s3, tmp_path, capsys, monkeypatch):
    from generator.formats.remote import RemoteStore

    url = f"s3://{BUCKET}/rendered"
    monkeypatch.setenv("SHAPENET6D_SCRATCH", str(tmp_path / "scratch"))
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    puts: list[str] = []
    real_put = RemoteStore.put_file
    monkeypatch.setattr(RemoteStore, "put_file",
                        lambda self, local, rel: puts.append(rel) or real_put(self, local, rel))
    args = ["render-shard", "--out", url, "--config", "fake", "--quiet", "--set", "scene.scenes_per_shard=1",
            "--set", "scene.views_per_scene=2", "--set", "camera.width=32", "--set", "camera.height=24",
            "--set", "camera.fx=30", "--set", "camera.fy=30"]
    assert cli_main([*args, "--index", "0"]) == 0
    assert "shard 0: done" in capsys.readouterr().out
    assert puts.index("dataset.json") > max(i for i, p in enumerate(puts) if p.startswith("models/"))
    shard0 = [p for p in puts if p.startswith("shards/shard-000000/")]
    assert shard0[-1] == "shards/shard-000000/manifest.json" and len(shard0) == 5  # 2 frames, npz, scenes, manifest
    assert cli_main(["render-shard", "--out", url, "--index", "1", "--quiet"]) == 0  # config from dataset.json
    assert open_dataset(url).shard_indices == [0, 1]
    assert cli_main(["verify", url, "--quiet"]) == 0
    capsys.readouterr()
    # Complete shards are not rendered again ...
    puts.clear()
    assert cli_main(["render-shard", "--out", url, "--index", "1", "--quiet"]) == 0
    assert "shard 1: complete" in capsys.readouterr().out and puts == []
    # ... a cut-off upload (no manifest object) is invisible to readers and rendered and uploaded again.
    s3.rm_file(f"{BUCKET}/rendered/shards/shard-000001/manifest.json")
    s3.rm_file(f"{BUCKET}/rendered/shards/shard-000001/scenes.json")
    assert open_dataset(url).shard_indices == [0]
    shutil.rmtree(tmp_path / "scratch")  # a fresh pod: nothing local
    assert cli_main(["render-shard", "--out", url, "--index", "1", "--quiet"]) == 0
    assert "shard 1: done" in capsys.readouterr().out
    assert open_dataset(url).shard_indices == [0, 1]
    assert cli_main(["verify", url, "--quiet"]) == 0
    assert not list((tmp_path / "scratch").glob("*/shards/shard-*"))  # scratch space given back after upload


@pytest.mark.torch
def test_trainer_fit_and_eval_read_from_s3(s3, tmp_path, monkeypatch, capsys):
    pytest.importorskip("torch")
    from trainer.cli import main as trainer_main

    root = make_fake_dataset(tmp_path / "ds", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=3,
                             views_per_scene=4, seed=1)
    url = _upload(s3, root, "train")
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    fast = ["optim.max_steps=2", "optim.warmup_steps=1", "train.eval_every=2", "train.eval_episodes=2",
            "train.log_every=1", "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128"]
    argv = ["fit", "--data", url, "--out", str(tmp_path / "run"), "--config", "tiny", "--device", "cpu", "--quiet"]
    assert trainer_main(argv + [a for o in fast for a in ("--set", o)]) == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text()) is not None
    assert list((tmp_path / "cache").glob("*/shards/shard-*/frames/*.zip"))  # read through the cache
    rc = trainer_main(["eval", "--data", url, "--checkpoint", str(tmp_path / "run" / "best.pt"), "--out",
                       str(tmp_path / "eval"), "--k", "4", "--max-queries", "1", "--device", "cpu", "--quiet"])
    assert rc == 0 and (tmp_path / "eval" / "results.json").is_file()


def test_a_url_without_a_dataset(s3, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    url = f"s3://{BUCKET}/nothing-here"
    assert cli_main(["stats", url]) == 1
    assert f"error: {url}/dataset.json: missing" in capsys.readouterr().err


def test_object_storage_requests_have_deadlines(tmp_path):
    """No request to object storage waits forever: the S3 client carries explicit connect and read timeouts."""
    pytest.importorskip("s3fs")
    from generator.formats.remote import NETWORK_TIMEOUT_S, RemoteStore

    store = RemoteStore("s3://some-bucket/ds", cache_dir=tmp_path / "cache")  # constructing it opens no connection
    assert store.fs.config_kwargs["connect_timeout"] == NETWORK_TIMEOUT_S
    assert store.fs.config_kwargs["read_timeout"] == NETWORK_TIMEOUT_S
