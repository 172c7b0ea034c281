"""BOP-webdataset shards at a URL (``generator.formats.bop_remote``): ``open_any("memory://...")`` reads the same
arrays as the local tar reader, through ranged reads only (no tar is fetched whole, none lands in the cache), the
cache folder reads the URL itself, a changed tar is scanned again; one moto-S3 round trip (the server of
``tests/test_remote.py``'s fixture); ``trainer fit --data memory://...``."""

from __future__ import annotations

import json
import secrets

import fsspec
import numpy as np
import pytest

from generator.formats.bop_webdataset import export_webdataset
from generator.shards import BopFormatError, BopWebDataset, ShardFormatError, local_folder, open_any
from generator.testing import make_fake_dataset

WEB = "train_pbr_web"
BUCKET = "shapenet6d-test"  # made by the s3 fixture (tests/conftest.py)


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    src = make_fake_dataset(tmp_path_factory.mktemp("wu-src") / "ds", shards=2, width=160, height=120,
                            scenes_per_shard=2, views_per_scene=2, objects_per_scene=(2, 4), seed=5)
    o = tmp_path_factory.mktemp("wu-out") / "bop"
    export_webdataset(src, o, images_per_shard=3, progress=False)
    return o


def _put(export, name=None):
    """The export in the process's memory file system under a fresh prefix -> its URL."""
    fs = fsspec.filesystem("memory")
    name = name or f"wds-{secrets.token_hex(4)}"
    fs.put(str(export) + "/", f"/{name}/bop", recursive=True)
    return fs, f"memory://{name}/bop"


@pytest.fixture
def reads(monkeypatch, tmp_path):
    """Every read of the memory file system: (path, bytes) per ``cat_file`` and the paths ``open``-ed for reading
    (``get_file`` opens; the ranged reads use ``cat_file``)."""
    from fsspec.implementations.memory import MemoryFileSystem

    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    log: dict[str, list] = {"cat": [], "open": []}
    cat, opn = MemoryFileSystem.cat_file, MemoryFileSystem._open

    def cat_file(self, path, start=None, end=None, **kw):
        data = cat(self, path, start, end, **kw)
        log["cat"].append((path, len(data)))
        return data

    def _open(self, path, mode="rb", **kw):
        if "r" in mode:
            log["open"].append(path)
        return opn(self, path, mode, **kw)

    monkeypatch.setattr(MemoryFileSystem, "cat_file", cat_file)
    monkeypatch.setattr(MemoryFileSystem, "_open", _open)
    return log


def _same(a, b):
    for s, f in b.frames():
        x, y = a.read_frame(s, f), b.read_frame(s, f)
        assert sorted(x.images) == sorted(y.images)
        for k in y.images:
            np.testing.assert_array_equal(x.images[k], y.images[k])
        assert [(i.obj_id, i.inst_id) for i in x.annotation.instances] == [
            (i.obj_id, i.inst_id) for i in y.annotation.instances]
        np.testing.assert_array_equal(x.annotation.K, y.annotation.K)
    ta, tb = a.instance_table(), b.instance_table()
    for k in tb:
        np.testing.assert_array_equal(ta[k], tb[k])


def test_memory_url_equals_local_reader_with_ranged_reads_only(export, reads):
    fs, url = _put(export)
    local = open_any(export, WEB)
    ds = open_any(url)  # the root: its only split of tars
    assert isinstance(ds, BopWebDataset) and ds.url == f"{url}/{WEB}" and ds.split == WEB
    assert ds.info["name"] == "bop" and ds.objects == local.objects
    assert ds.shard_indices == local.shard_indices == [0, 1, 2] and ds.num_frames == local.num_frames == 8
    _same(ds, local)
    tars = {p.rsplit("/", 1)[-1]: fs.info(p)["size"] for p in fs.glob(f"{url.split('://')[1]}/{WEB}/*.tar")}
    on_tars = [(p, n) for p, n in reads["cat"] if p.endswith(".tar")]
    assert on_tars and not [p for p in reads["open"] if p.endswith(".tar")]  # no tar downloaded
    assert max(n for _, n in on_tars) < min(tars.values()) / 2  # each read a small part of a tar
    assert not list(ds.root.parent.rglob("*.tar")) and sum(p.stat().st_size for p in ds.root.parent.rglob("*")
                                                          if p.is_file()) < sum(tars.values()) / 2
    assert (ds.root / ".tar_index" / "shard-000000.json").is_file()
    # A fresh reader of the URL: one frame is one ranged read of the tar (its index is cached), a fraction of it.
    reads["cat"].clear()
    again = BopWebDataset(f"{url}/{WEB}")  # the split's URL
    fr = again.read_frame(1, 2)
    assert fr.images["rgb"].shape == (120, 160, 3) and again.remote.requests <= 2
    got = sum(n for p, n in reads["cat"] if p.endswith(".tar"))
    assert got == again.remote.bytes_read < tars["shard-000001.tar"] / 2


def test_cache_folder_reads_the_url_and_keeps_the_index(export, reads, monkeypatch):
    import generator.formats.bop_tar as bt

    fs, url = _put(export)
    first = open_any(url, WEB)
    first.build_index(threads=2)
    root = local_folder(url)
    assert root == first.root.parent and (root / "models" / "models_info.json").is_file()

    def no_scan(*a, **k):
        raise AssertionError("scanned again")

    monkeypatch.setattr(bt, "scan_tar", no_scan)
    reads["open"].clear()
    cached = open_any(first.root)  # the cache folder, as the trainer's DataLoader workers open it
    assert cached.url == first.url and cached.shard(2).num_frames == 2
    _same(cached, open_any(export, WEB))
    assert not reads["open"]  # models and key_to_shard.json were fetched once
    # A tar replaced at the URL (another size / version) is scanned again; the index follows it.
    monkeypatch.undo()
    path = f"{url.split('://')[1]}/{WEB}"
    fs.pipe_file(f"{path}/shard-000002.tar", fs.cat_file(f"{path}/shard-000001.tar"))
    k2s = json.loads(fs.cat_file(f"{path}/key_to_shard.json"))
    fs.pipe_file(f"{path}/key_to_shard.json", json.dumps(
        {**{k: v for k, v in k2s.items() if v != 2}, **{k: 2 for k, v in k2s.items() if v == 1}}).encode())
    fresh = open_any(url, WEB)
    assert fresh.shard(2).keys == first.shard(1).keys
    np.testing.assert_array_equal(fresh.read_frame(2, 0).images["depth"], first.read_frame(1, 0).images["depth"])


def test_url_errors_are_one_line(reads):
    fs = fsspec.filesystem("memory")
    fs.pipe_file("/wds-empty/readme.txt", b"nothing here")
    with pytest.raises(ShardFormatError, match="neither our dataset.json nor BOP-webdataset shards"):
        open_any("memory://wds-empty")
    with pytest.raises(BopFormatError, match="not a readable tar"):
        fs.pipe_file("/wds-bad/models/models_info.json", b"{}")
        fs.pipe_file("/wds-bad/train_pbr_web/shard-000000.tar", b"not a tar" * 300)
        open_any("memory://wds-bad", WEB).shard(0).num_frames  # noqa: B018


def test_s3_url_equals_local_reader(s3, export, tmp_path, monkeypatch):
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    s3.put(str(export) + "/", f"{BUCKET}/web", recursive=True)
    ds = open_any(f"s3://{BUCKET}/web/{WEB}")
    assert ds.url == f"s3://{BUCKET}/web/{WEB}" and not list(ds.root.parent.rglob("*.tar"))
    _same(ds, open_any(export, WEB))
    one = BopWebDataset(ds.url)  # its index cached: a frame is one ranged read (GET with a Range header)
    one.read_frame(0, 1)
    assert one.remote.requests <= 2 and one.remote.bytes_read < s3.info(f"{BUCKET}/web/{WEB}/shard-000000.tar")[
        "size"] / 2


@pytest.mark.torch
def test_trainer_fit_on_a_memory_url(tmp_path, monkeypatch, capsys):
    from trainer.cli import main

    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    src = make_fake_dataset(tmp_path / "ds", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=3,
                            views_per_scene=4, seed=1)
    export_webdataset(src, tmp_path / "web", images_per_shard=10, progress=False)
    _, url = _put(tmp_path / "web")
    fast = ["optim.warmup_steps=1", "train.eval_every=2", "train.eval_episodes=2", "train.log_every=1",
            "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128", "train.workers=0"]
    argv = ["fit", "--data", url, "--config", "tiny", "--steps", "2", "--out", str(tmp_path / "run"),
            "--device", "cpu", "--quiet", *[a for s in fast for a in ("--set", s)]]
    assert main(argv) == 0
    assert f"split '{WEB}'" in capsys.readouterr().err
    assert (tmp_path / "run" / "last.pt").exists() and not list((tmp_path / "cache").rglob("*.tar"))
