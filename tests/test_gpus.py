"""Sizing a node: ``render --gpus 0,1`` runs one local worker per listed GPU, each with its ``CUDA_VISIBLE_DEVICES``
(a fake renderer records the environment it was made in); ``--threads N`` reaches each worker's renderer; misuses
are usage errors (exit 2)."""

from __future__ import annotations

import json

import pytest

from generator.errors import EXIT_USAGE
from generator.run.dataset import open_or_create_dataset
from generator.run.executors import parse_gpus, render_dataset
from generator.testing import fake_config, procedural_objects
from generator.testing.fake_renderer import EnvRecordingFactory


def test_one_worker_per_listed_gpu_with_its_cuda_visible_devices(tmp_path, monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "7")  # the parent's own value never reaches a worker
    cfg = fake_config(seed=2, scenes_per_shard=1, views_per_scene=1)
    root = tmp_path / "ds"
    open_or_create_dataset(root, cfg, progress=False, prepared=procedural_objects(tmp_path / ".p", n=4, seed=2),
                           pools=([], []))
    rec = tmp_path / "env"
    rec.mkdir()
    summary = render_dataset(root, cfg, 4, make_renderer=EnvRecordingFactory(str(rec)), gpus=["0", "1"],
                             progress=False, workers=2)
    assert sorted(summary.done) == [0, 1, 2, 3] and not summary.failed
    seen = [json.loads(line) for p in rec.glob("*.json") for line in p.read_text().splitlines()]
    assert len(seen) == 4 and len({s["pid"] for s in seen}) == 4  # one process per shard
    assert {s["CUDA_VISIBLE_DEVICES"] for s in seen} == {"0", "1"}  # each worker slot its own GPU, never "7"


def test_gpu_lists():
    assert parse_gpus("0,1") == ["0", "1"] and parse_gpus(" 0, 0 ,1") == ["0", "0", "1"]
    assert parse_gpus("GPU-5f3a,MIG-1c2d") == ["GPU-5f3a", "MIG-1c2d"]
    for bad in ("", "0,,1", "0;1", "0 1"):
        with pytest.raises(Exception, match="comma-separated list of GPU ids"):
            parse_gpus(bad)


@pytest.mark.parametrize("extra,text", [
    (["--gpus", "0,1", "--workers", "3"], "--gpus sets the workers (one per listed GPU: 2); leave --workers out"),
    (["--gpus", "0,1", "--executor", "ray"], "--gpus: one worker process per listed GPU is the local executor's"),
    (["--gpus", "0;1"], "a comma-separated list of GPU ids"),
    (["--threads", "-1"], "--threads must be in [0, 1024] (0: all cores), got -1"),
])
def test_misused_gpus_is_a_usage_error(tmp_path, capsys, extra, text):
    from generator.cli import main

    rc = main(["render", "--config", "fake", "--out", str(tmp_path / "ds"), "--shards", "0", "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc == EXIT_USAGE and text in err and "Traceback" not in err


def test_threads_reach_each_workers_renderer_factory():
    import pickle

    from generator.cli import _factory, build_parser, make_renderer

    f = pickle.loads(pickle.dumps(_factory(build_parser().parse_args(["render", "--shards", "1", "--threads", "4"]))))
    assert f.func is make_renderer and f.keywords == {"threads": 4}  # picklable: it travels to spawned workers
    assert _factory(build_parser().parse_args(["render-shard", "--index", "0"])) is make_renderer  # 0: all cores
