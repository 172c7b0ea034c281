"""The dataset index ``index.npz`` (``generator.formats.index``, docs/FORMAT.md "Dataset index"): the same columns
as reading every shard, detected and rebuilt when missing, truncated, corrupt or outdated, and the trainer's
episodes the same with and without it."""

import json
import os
import shutil

import numpy as np
import pytest

from generator.formats import index as gindex
from generator.formats.index import INDEX_FILE, ensure_index, load_index, write_index
from generator.formats.shards import ShardFormatError, atomic_write_json, open_dataset, read_dataset_info
from generator.testing import make_fake_dataset


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("index") / "ds", shards=3, width=64, height=48, num_objects=6,
                             scenes_per_shard=2, views_per_scene=3, seed=5)


@pytest.fixture
def root(src, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(src, d)
    (d / INDEX_FILE).unlink(missing_ok=True)
    return d


def _per_shard(ds):
    """The columns read shard by shard (what the index must equal)."""
    cols = {k: [] for g in gindex.GROUPS for k in g}
    for s in ds.shards():
        a = s.annotations
        for k in ("scene_id", "view_id", "K"):
            cols[k].append(getattr(a, k))
        for k in ("inst_frame", "inst_id", "obj_id", "T_cam_obj", "bbox_obj", "bbox_visib", "px_count_all",
                  "px_count_visib", "visib_fract"):
            cols[k].append(getattr(a, k))
        cols["shard"].append(np.full(len(a.inst_id), s.index))
        cols["frame_shard"].append(np.full(len(a.scene_id), s.index))
    return {k: np.concatenate(v) for k, v in cols.items() if v}


def test_index_equals_the_shards_column_by_column(root):
    ds = open_dataset(root)
    cols = ensure_index(ds)
    assert (root / INDEX_FILE).is_file()
    ref = _per_shard(ds)
    for k, v in ref.items():
        assert np.array_equal(cols[k], v), k
        assert cols[k].dtype == np.dtype(gindex.INSTANCE_KEYS.get(k, gindex.FRAME_KEYS.get(k, ("x",)))[0]), k
    assert np.array_equal(cols["scene_id"][cols["frame_row"]],
                          np.concatenate([s.annotations.scene_id[s.annotations.inst_frame] for s in ds.shards()]))
    assert cols["shard_index"].tolist() == ds.shard_indices
    assert load_index(root, open_dataset(root)) is not None  # fresh
    # the scan through the index sees the same shards and manifests
    again = open_dataset(root)
    assert again.shard_indices == ds.shard_indices
    for s in again.shards():
        assert type(s).__name__ == "_IndexedShard"
        assert s.manifest == json.loads((s.path / "manifest.json").read_text())
        assert s.num_frames == ds.shard(s.index).num_frames


def _rewrite_manifest(root, i, **change):
    p = root / "shards" / f"shard-{i:06d}" / "manifest.json"
    m = json.loads(p.read_text())
    m.update(change)
    atomic_write_json(p, m)


@pytest.mark.parametrize("damage", ["removed", "truncated", "garbage", "other config", "shard re-rendered",
                                    "shard added", "shard removed", "annotations replaced"])
def test_a_stale_or_missing_index_is_detected_and_rebuilt(root, damage):
    ds = open_dataset(root)
    good = {k: v.copy() for k, v in ensure_index(ds).items()}
    f = root / INDEX_FILE
    if damage == "removed":
        f.unlink()
    elif damage == "truncated":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    elif damage == "garbage":
        f.write_bytes(b"not an npz")
    elif damage == "other config":
        cols = gindex._read(root, ds)
        meta = {**gindex._meta(ds), "config_hash": "0" * 64}
        import io
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **cols)
        f.write_bytes(buf.getvalue())
    elif damage == "shard re-rendered":
        _rewrite_manifest(root, 1, created_unix=123.0)
    elif damage == "shard added":
        shutil.copytree(root / "shards" / "shard-000002", root / "shards" / "shard-000003")
        cfg_seed = ds.info["config"]["seed"]
        from generator.core.conventions import derive_seed

        _rewrite_manifest(root, 3, shard_index=3, seed=derive_seed(cfg_seed, 3))
    elif damage == "shard removed":
        shutil.rmtree(root / "shards" / "shard-000001")
    elif damage == "annotations replaced":
        a = root / "shards" / "shard-000000" / "annotations.npz"
        data = a.read_bytes()
        os.unlink(a)
        a.write_bytes(data)
        os.utime(a, ns=(a.stat().st_atime_ns, a.stat().st_mtime_ns + 10**9))
    fresh = open_dataset(root)
    assert load_index(root, fresh) is None, damage
    cols = ensure_index(fresh)  # rebuilt and written back
    assert load_index(root, open_dataset(root)) is not None
    ref = _per_shard(open_dataset(root))
    for k, v in ref.items():
        assert np.array_equal(cols[k], v), (damage, k)
    if damage in ("removed", "truncated", "garbage", "other config", "annotations replaced", "shard re-rendered"):
        for k in ref:
            assert np.array_equal(cols[k], good[k]), (damage, k)
    n = {"shard added": 4, "shard removed": 2}.get(damage, 3)
    assert len(cols["shard_index"]) == n


def test_only_changed_shards_are_read_again(root, monkeypatch):
    ds = open_dataset(root)
    ensure_index(ds)
    _rewrite_manifest(root, 2, created_unix=5.0)
    read = []
    orig = gindex._shard_rows
    monkeypatch.setattr(gindex, "_shard_rows", lambda s, st: read.append(s.index) or orig(s, st))
    write_index(open_dataset(root))
    assert read == [2]


def test_the_index_does_not_hide_damage(root):
    ds = open_dataset(root)
    ensure_index(ds)
    # a shard folder replaced by a file: the reader's own scan refuses it, index or not
    shutil.rmtree(root / "shards" / "shard-000001")
    (root / "shards" / "shard-000001").write_text("x")
    with pytest.raises(ShardFormatError, match="shard path is a file"):
        open_dataset(root).shards()
    # a manifest that does not parse any more: stale index, the scan names the file
    (root / "shards" / "shard-000001").unlink()
    (root / "shards" / "shard-000002" / "manifest.json").write_text("{")
    with pytest.raises(ShardFormatError, match="manifest.json: not valid JSON"):
        ensure_index(open_dataset(root))


def test_dataset_json_with_fewer_objects_is_refused_as_without_index(root):
    ds = open_dataset(root)
    cols = ensure_index(ds)
    used = int(cols["obj_id"][0])
    info = read_dataset_info(root)  # written as version 1 (no checksums): the object table is all that changed
    info = {k: v for k, v in info.items() if k not in ("self_sha256", "files", "objects_file")}
    info["objects"] = [o for o in info["objects"] if o["obj_id"] != used]
    info["schema_version"] = 1
    atomic_write_json(root / "dataset.json", info)
    with pytest.raises(ShardFormatError, match="not in dataset.json"):
        ensure_index(open_dataset(root))


def test_read_only_dataset_builds_in_memory(root, monkeypatch):
    def refuse(*a, **k):
        raise PermissionError("read-only")

    monkeypatch.setattr(gindex, "atomic_write_bytes", refuse)
    cols = ensure_index(open_dataset(root))
    assert not (root / INDEX_FILE).exists() and len(cols["shard_index"]) == 3


def test_generator_index_command(root, capsys):
    from generator.cli import main

    assert main(["index", str(root)]) == 0
    assert "3 shard(s)" in capsys.readouterr().out and (root / INDEX_FILE).is_file()
    assert main(["index", str(root)]) == 0
    assert "was up to date" in capsys.readouterr().out


def test_episodes_are_the_same_with_and_without_the_index(root, monkeypatch):
    pytest.importorskip("torch")
    from trainer.config import load_config
    from trainer.data.batch import EpisodeDataset
    from trainer.data.episodes import InstanceIndex

    cfg = load_config("tiny")
    ids = sorted(open_dataset(root).objects)

    def episodes():
        ds = EpisodeDataset(root, cfg.data, ids, augment=True, seed=3)
        out = []
        for i in range(min(4, len(ds))):
            ep = ds.episode_np(i, 0)
            out.append((ep.obj_id, ep.query_ref.tolist(), ep.support_ref.tolist(), ep.query.points.tolist(),
                        ep.match_s2q.tolist()))
        return len(ds), ds.builder.query_rows.tolist(), out

    with_index = episodes()
    assert (root / INDEX_FILE).is_file()
    orig = InstanceIndex.from_dataset
    monkeypatch.setattr(InstanceIndex, "from_dataset", staticmethod(lambda ds: orig(ds, use_index=False)))
    monkeypatch.setattr("generator.formats.shards._indexed_shards", lambda ds, known, make: None)
    (root / INDEX_FILE).unlink()
    without = episodes()
    assert not (root / INDEX_FILE).exists()
    assert with_index == without


def test_stats_report_is_the_same_with_and_without_the_index(root):
    from generator.tools.stats import dataset_stats, format_stats

    ds = open_dataset(root)
    per_frame, visible, scenes = [], [], set()
    for s in ds.shards():  # the report's per-frame counts, read shard by shard
        a = s.annotations
        per_frame += np.bincount(a.inst_frame, minlength=s.num_frames).tolist()
        visible += np.bincount(a.inst_frame[a.px_count_visib > 0], minlength=s.num_frames).tolist()
        scenes.update((s.index, int(x)) for x in a.scene_id)
    t = ds.instance_table()
    without = dataset_stats(root)  # no index yet: stats writes it
    assert (root / INDEX_FILE).is_file()
    with_index = dataset_stats(root)
    assert with_index == without and format_stats(with_index) == format_stats(without)
    assert with_index["scenes"] == len(scenes) and with_index["frames"] == len(per_frame)
    assert with_index["instances_per_frame"] == {"mean": float(np.mean(per_frame)), "min": min(per_frame),
                                                 "max": max(per_frame), "visible_mean": float(np.mean(visible))}
    hist = np.histogram(np.asarray(t["visib_fract"], float), bins=10, range=(0.0, 1.0))[0].tolist()
    assert with_index["visib_fract_hist"]["counts"] == hist
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and p.name != INDEX_FILE)
    assert with_index["bytes_on_disk"] == size


def test_verify_with_workers_reports_the_same(root):
    from generator.tools.verify import verify_dataset

    (root / "shards" / "shard-000001" / "scenes.json").write_text("{}")  # a problem in the middle
    ensure_index(open_dataset(root))
    one = verify_dataset(root, deep=True)
    two = verify_dataset(root, deep=True, workers=2)
    assert one.problems and one.shards_ok == [0, 2]
    assert (one.shards_ok, one.problems, one.frames_checked, one.incomplete, one.missing) == \
        (two.shards_ok, two.problems, two.frames_checked, two.incomplete, two.missing)


def test_stats_with_workers_builds_the_same_index_and_report(root, capsys):
    """stats --workers K (one rule with verify and export-bop): where the index is missing, the shards are read in
    K processes; the index's columns and the report are those of one process."""
    from generator.cli import main as cli_main

    assert cli_main(["stats", "--data", str(root), "--json"]) == 0
    one = json.loads(capsys.readouterr().out)
    first = {k: v.copy() for k, v in np.load(root / INDEX_FILE).items()}
    (root / INDEX_FILE).unlink()
    assert cli_main(["stats", "--data", str(root), "--json", "--workers", "2"]) == 0
    two = json.loads(capsys.readouterr().out)
    assert two == one
    again = dict(np.load(root / INDEX_FILE).items())
    for k in first:
        if not k.endswith("mtime_ns"):
            np.testing.assert_array_equal(again[k], first[k], err_msg=k)
    assert cli_main(["stats", "--data", str(root), "--workers", "0"]) == 2
