"""Executors and crash safety: process pool, claims, concurrent commands, SIGKILL at random moments, resume."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from generator.formats.shards import open_dataset
from generator.run.claims import ShardClaim
from generator.tools.verify import verify_dataset

pytestmark = pytest.mark.pybullet  # the CLI's default mesh source is the embedded pybullet_data library

REPO = Path(__file__).resolve().parents[1]


def _cmd(out, cache, *extra, shards=4):
    return [sys.executable, "-m", "generator", "render", "--config", "fake", "--out", str(out), "--shards",
            str(shards), "--quiet", "--set", f'assets.cache="{cache}"', "--set", "assets.max_objects=6",
            *extra]


def _annotations(root):
    return {s.index: s.annotations.to_npz_dict() for s in open_dataset(root).shards()}


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for i in a:
        for k in a[i]:
            np.testing.assert_array_equal(a[i][k], b[i][k], err_msg=f"shard {i} {k}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    subprocess.run(_cmd(d / "ds", d / "cache", "--workers", "0"), check=True, cwd=REPO)
    return d / "ds", d / "cache"


def test_local_pool_matches_inprocess(reference, tmp_path):
    ref, cache = reference
    r = subprocess.run(_cmd(tmp_path / "ds", cache, "--workers", "2"), cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "4 rendered" in r.stdout
    assert verify_dataset(tmp_path / "ds").ok
    _assert_same(_annotations(ref), _annotations(tmp_path / "ds"))
    # Rerun: nothing to do.
    r = subprocess.run(_cmd(tmp_path / "ds", cache, "--workers", "2"), cwd=REPO, capture_output=True, text=True)
    assert "0 rendered, 4 already complete" in r.stdout


def test_two_commands_at_once_render_each_shard_once(reference, tmp_path):
    ref, cache = reference
    out = tmp_path / "ds"
    procs = [subprocess.Popen(_cmd(out, cache, "--workers", "2", shards=6), cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    rendered = [int(o.strip().splitlines()[-1].split(": ")[1].split()[0]) for o, _ in outs]
    assert sum(rendered) == 6, outs  # each shard rendered by exactly one of the two commands
    assert verify_dataset(out).ok
    ref6 = tmp_path / "ref6"
    subprocess.run(_cmd(ref6, cache, "--workers", "0", shards=6), check=True, cwd=REPO)
    _assert_same(_annotations(ref6), _annotations(out))


def test_sigkill_at_random_moments_then_resume(reference, tmp_path):
    ref, cache = reference
    out = tmp_path / "ds"
    rng = np.random.default_rng(0)
    for _ in range(4):
        p = subprocess.Popen(_cmd(out, cache, "--workers", "2"), cwd=REPO, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(float(rng.uniform(0.5, 4.0)))
        os.killpg(p.pid, signal.SIGKILL)  # the driver and all its workers, mid-write or not
        p.wait()
        ds = open_dataset(out) if (out / "dataset.json").exists() else None
        if ds is not None:
            for s in ds.shards():  # whatever survived a kill is complete and correct
                assert s.num_frames == 4
    r = subprocess.run(_cmd(out, cache, "--workers", "2"), cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = verify_dataset(out)
    assert rep.ok, rep.problems
    assert rep.incomplete == []
    _assert_same(_annotations(ref), _annotations(out))


def test_render_shard_from_array_index_env(reference, tmp_path):
    ref, cache = reference
    out = tmp_path / "ds"
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "2"}
    base = [sys.executable, "-m", "generator", "render-shard", "--out", str(out), "--config", "fake", "--quiet",
            "--set", f'assets.cache="{cache}"', "--set", "assets.max_objects=6"]
    r = subprocess.run(base, cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert open_dataset(out).shard_indices == [2]
    for k, v in _annotations(ref)[2].items():
        np.testing.assert_array_equal(v, _annotations(out)[2][k])
    env = {k: v for k, v in os.environ.items() if k not in ("SHARD_INDEX", "SLURM_ARRAY_TASK_ID",
                                                            "JOB_COMPLETION_INDEX")}
    r = subprocess.run(base, cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "no shard index" in r.stderr


def test_render_shard_exit_codes(reference, tmp_path):
    """0 when the shard is complete (now or before); 75 (EX_TEMPFAIL) while another live worker holds it, so an
    array scheduler retries the task."""
    ref, cache = reference
    out = tmp_path / "ds"
    base = [sys.executable, "-m", "generator", "render-shard", "--out", str(out), "--config", "fake", "--quiet",
            "--set", f'assets.cache="{cache}"', "--set", "assets.max_objects=6", "--index"]
    r = subprocess.run([*base, "0"], cwd=REPO, capture_output=True, text=True)
    assert (r.returncode, r.stdout.strip()) == (0, "shard 0: done"), r.stderr
    held = ShardClaim.try_acquire(out, 1)  # another worker (this test) holds shard 1
    r = subprocess.run([*base, "1"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 75 and "shard 1: busy" in r.stdout, (r.stdout, r.stderr)
    assert open_dataset(out).shard_indices == [0]
    held.release(complete=False)  # e.g. that worker failed: the retried task takes the shard over at once
    r = subprocess.run([*base, "1"], cwd=REPO, capture_output=True, text=True)
    assert (r.returncode, r.stdout.strip()) == (0, "shard 1: done"), r.stderr
    r = subprocess.run([*base, "0"], cwd=REPO, capture_output=True, text=True)
    assert (r.returncode, r.stdout.strip()) == (0, "shard 0: complete"), r.stderr
    _assert_same({i: a for i, a in _annotations(ref).items() if i < 2}, _annotations(out))


def test_ray_executor_matches_local(reference, tmp_path):
    pytest.importorskip("ray")
    ref, cache = reference
    r = subprocess.run(_cmd(tmp_path / "ds", cache, "--executor", "ray"), cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "4 rendered" in r.stdout
    assert verify_dataset(tmp_path / "ds").ok
    _assert_same(_annotations(ref), _annotations(tmp_path / "ds"))
