"""Bad input for every subcommand of ``python -m generator``: one ``error: ...`` line (or a ``PROBLEM`` line of
``verify``), the documented exit status (``generator.errors``), never a traceback.

Rows run in-process (``generator.cli.main``): an exception escaping ``main`` is the traceback a user would see, so
the test fails on it; one row per CLI also runs as a subprocess and checks stderr for "Traceback" literally.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from generator.cli import main
from generator.errors import EXIT_CODES, EXIT_INPUT, EXIT_OK, EXIT_PROBLEMS, EXIT_TEMPFAIL, EXIT_USAGE

REPO = Path(__file__).resolve().parents[1]
FAKE = ["--config", "fake", "--workers", "0", "--quiet"]


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from generator.testing import make_fake_dataset

    return make_fake_dataset(tmp_path_factory.mktemp("robust") / "ds", shards=2, width=32, height=24,
                             num_objects=3, scenes_per_shard=1, views_per_scene=2, seed=3)


def _copy(ds, tmp_path, damage=None):
    d = tmp_path / "copy"
    shutil.copytree(ds, d)
    if damage:
        damage(d)
    return d


def _shard_is_a_file(d):
    shutil.rmtree(d / "shards/shard-000001")
    (d / "shards/shard-000001").write_text("not a shard")


def _shard_deleted(d):
    shutil.rmtree(d / "shards/shard-000001")


def _truncated_annotations(d):
    p = d / "shards/shard-000001/annotations.npz"
    p.write_bytes(p.read_bytes()[:20])


def call(capsys, argv):
    """``(exit status, stdout, stderr)`` of ``generator.cli.main(argv)``; argparse's exits are statuses too."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse (2) and the asset-folder checks (a message: 1)
        rc = e.code if isinstance(e.code, int) else EXIT_INPUT
        if not isinstance(e.code, int):
            print(e.code, file=sys.stderr)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# (id, argv given the dataset folder ds, a damaged copy dmg and tmp, expected status, text that must appear)
ROWS = [
    # render
    ("render --shards -1", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", -1], EXIT_USAGE,
     "--shards, --start and --workers must be >= 0"),
    ("render --shards abc", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", "abc"], EXIT_USAGE,
     "invalid int value"),
    ("render --workers 100000", lambda ds, dmg, t: ["render", "--config", "fake", "--out", t / "o", "--shards", 1,
                                                    "--workers", 100000], EXIT_USAGE, "--workers <= 1024"),
    ("render --timeout 0", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1, "--timeout", 0],
     EXIT_USAGE, "--timeout must be > 0"),
    ("render --wait -1", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1, "--wait", -1],
     EXIT_USAGE, "--wait must be in [0, "),
    ("render camera.width=10000000", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1, "--set",
                                                         "camera.width=10000000"], EXIT_USAGE,
     "error: config: camera.width must be an image side in pixels in (0, 16384], got 10000000"),
    ("render camera.height=0", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1, "--set",
                                                   "camera.height=0"], EXIT_USAGE,
     "error: config: camera.height must be > 0, got 0 (and at most 16384)"),
    ("render render.samples=100000000", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1,
                                                            "--set", "render.samples=100000000"], EXIT_USAGE,
     "error: config: render.samples must be a sample count in (0, 65536], got 100000000"),
    ("render render.samples=1e8", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1, "--set",
                                                      "render.samples=1e8"], EXIT_USAGE,
     "error: config: render.samples must be an integer"),
    ("render scene.scenes_per_shard=100000000", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1,
                                                                    "--set", "scene.scenes_per_shard=100000000"],
     EXIT_USAGE, "error: config: scene.scenes_per_shard must be a count in (0, 10000], got 100000000"),
    ("render scene.views_per_scene=20000", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1,
                                                               "--set", "scene.views_per_scene=20000"], EXIT_USAGE,
     "scene.views_per_scene must be a count in (0, 10000]"),
    ("render --meshes /no/such", lambda ds, dmg, t: ["render", *FAKE, "--out", t / "o", "--shards", 1, "--meshes",
                                                     "/no/such"], EXIT_INPUT,
     "error: --meshes /no/such: no such folder"),
    # render-shard
    ("render-shard without an index", lambda ds, dmg, t: ["render-shard", "--out", t / "o", "--quiet"], EXIT_USAGE,
     "error: no shard index"),
    ("render-shard --index -3", lambda ds, dmg, t: ["render-shard", "--out", t / "o", "--index", -3], EXIT_USAGE,
     "error: shard index -3 is negative"),
    ("render-shard camera.width=0", lambda ds, dmg, t: ["render-shard", "--out", t / "o", "--index", 0, "--config",
                                                        "fake", "--set", "camera.width=0"], EXIT_USAGE,
     "error: config: camera.width must be > 0"),
    # verify
    ("verify /no/such", lambda ds, dmg, t: ["verify", t / "nope", "--quiet"], EXIT_INPUT, "not a dataset folder"),
    ("verify a shard replaced by a file", lambda ds, dmg, t: ["verify", dmg(_shard_is_a_file), "--quiet"],
     EXIT_INPUT, "shards/shard-000001: shard path is a file, not a shard folder"),
    ("verify --expect-shards 2, a shard deleted", lambda ds, dmg, t: ["verify", dmg(_shard_deleted), "--quiet",
                                                                      "--expect-shards", 2, "--strict"],
     EXIT_PROBLEMS, "MISSING  shard 1 (shards/shard-000001): no shard folder, --expect-shards is 2"),
    ("verify --expect-shards 5", lambda ds, dmg, t: ["verify", ds, "--quiet", "--shallow", "--expect-shards", 5],
     EXIT_OK, "2 shard(s) OK, 0 problem(s), 0 incomplete, 3 missing of 5"),
    ("verify --strict --expect-shards 5", lambda ds, dmg, t: ["verify", ds, "--quiet", "--shallow", "--strict",
                                                              "--expect-shards", 5], EXIT_PROBLEMS,
     "MISSING  shard 4 (shards/shard-000004): no shard folder, --expect-shards is 5"),
    ("verify --workers 0", lambda ds, dmg, t: ["verify", ds, "--quiet", "--workers", 0], EXIT_USAGE,
     "error: --workers must be in [1, 256], got 0"),
    ("verify --expect-shards -1", lambda ds, dmg, t: ["verify", ds, "--quiet", "--expect-shards", -1], EXIT_USAGE,
     "--expect-shards must be in [0, "),
    ("verify truncated annotations", lambda ds, dmg, t: ["verify", dmg(_truncated_annotations), "--quiet",
                                                         "--shallow"], EXIT_INPUT,
     "annotations.npz: size 20 B differs from the manifest's"),
    # stats
    ("stats /no/such", lambda ds, dmg, t: ["stats", t / "nope"], EXIT_INPUT, "error: "),
    ("stats a shard replaced by a file", lambda ds, dmg, t: ["stats", dmg(_shard_is_a_file)], EXIT_INPUT,
     "shard path is a file"),
    # index
    ("index /no/such", lambda ds, dmg, t: ["index", t / "nope"], EXIT_INPUT, "not a dataset folder"),
    ("index a shard replaced by a file", lambda ds, dmg, t: ["index", dmg(_shard_is_a_file)], EXIT_INPUT,
     "shard path is a file"),
    # preview
    ("preview --frames -1", lambda ds, dmg, t: ["preview", ds, "--frames", -1, "--out", t / "p.png"], EXIT_USAGE,
     "error: --frames must be in [1, 256], got -1"),
    ("preview --frames 0", lambda ds, dmg, t: ["preview", ds, "--frames", 0, "--out", t / "p.png"], EXIT_USAGE,
     "error: --frames must be in [1, "),
    ("preview --out /proc/nope/x.png", lambda ds, dmg, t: ["preview", ds, "--out", "/proc/nope/x.png"], EXIT_INPUT,
     "error: cannot write the preview /proc/nope/x.png"),
    ("preview --shard 99", lambda ds, dmg, t: ["preview", ds, "--shard", 99, "--out", t / "p.png"], EXIT_INPUT,
     "no complete shard 99 (complete: [0, 1]) to preview"),
    ("preview --shard -1", lambda ds, dmg, t: ["preview", ds, "--shard", -1, "--out", t / "p.png"], EXIT_USAGE,
     "--shard must be >= 0"),
    ("preview /no/such", lambda ds, dmg, t: ["preview", t / "nope"], EXIT_INPUT, "not a dataset folder"),
    # export-bop
    ("export-bop /no/such", lambda ds, dmg, t: ["export-bop", t / "nope", t / "bop", "--quiet"], EXIT_INPUT,
     "error: "),
    ("export-bop --depth-scale -1", lambda ds, dmg, t: ["export-bop", ds, t / "bop", "--depth-scale", -1],
     EXIT_USAGE, "--depth-scale must be in (0, 1000]"),
    # migrate
    ("migrate /no/such", lambda ds, dmg, t: ["migrate", t / "nope", "--quiet"], EXIT_INPUT, "error: "),
    # assets
    ("assets list --meshes /no/such", lambda ds, dmg, t: ["assets", "list", "--meshes", "/no/such"], EXIT_INPUT,
     "error: mesh source '/no/such' does not exist"),
    ("assets list --max-objects 0", lambda ds, dmg, t: ["assets", "list", "--max-objects", 0], EXIT_USAGE,
     "error: --max-objects must be >= 1, got 0"),
    ("assets prepare --workers -1", lambda ds, dmg, t: ["assets", "prepare", "--workers", -1, "--cache", t / "c"],
     EXIT_USAGE, "error: --workers must be in [0, 256]"),
    ("assets stats --size-jitter 3", lambda ds, dmg, t: ["assets", "stats", "--size-jitter", 3, "--cache", t / "c"],
     EXIT_USAGE, "error: --size-jitter must be in [0, 0.5]"),
    ("assets fetch-hdris --manifest /no/such.json", lambda ds, dmg, t: ["assets", "fetch-hdris", "--manifest",
                                                                        "/no/such.json", "--dest", t / "h"],
     EXIT_INPUT, "error: "),
    # config
    ("config show --set camera.bogus=1", lambda ds, dmg, t: ["config", "show", "--set", "camera.bogus=1"],
     EXIT_USAGE, "error: config: unknown config key(s) in camera: ['bogus']"),
    ("config presets x", lambda ds, dmg, t: ["config", "presets", "x"], EXIT_USAGE, "unrecognized arguments: x"),
    ("no subcommand", lambda ds, dmg, t: [], EXIT_USAGE, "required"),
]


@pytest.mark.parametrize("row", ROWS, ids=[r[0] for r in ROWS])
def test_bad_input_table(row, ds, tmp_path, capsys):
    _, argv, code, text = row
    rc, out, err = call(capsys, argv(ds, lambda damage: _copy(ds, tmp_path, damage), tmp_path))
    assert rc == code, (rc, out, err)
    assert text in out + err, (out, err)
    assert "Traceback" not in out + err
    error_lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(error_lines) <= 1, err  # one line per error


def test_every_subcommand_has_a_row():
    from generator.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    covered = {r[0].split()[0] for r in ROWS} | {" ".join(r[0].split()[:2]) for r in ROWS}
    for name, p in sub.choices.items():
        nested = [a for a in p._actions if a.__class__.__name__ == "_SubParsersAction"]
        names = [f"{name} {n}" for n in nested[0].choices] if nested else [name]
        assert all(n in covered for n in names), sorted(set(names) - covered)


def test_exit_code_table_is_complete():
    codes = [c for c, _, _ in EXIT_CODES]
    assert codes == [0, 1, 2, 3, 75, 124, 130] and len(set(codes)) == len(codes)
    from generator.run.claims import EX_STALLED, EX_TEMPFAIL

    assert (EX_TEMPFAIL, EX_STALLED) == (EXIT_TEMPFAIL, 124)


def test_verify_reports_the_recorded_shard_count(ds, tmp_path, capsys):
    """``render --shards N`` records N in dataset.json (``num_shards``); verify lists missing shards against it
    (exit 3 with --strict) and still verifies."""
    from generator.run.dataset import record_num_shards
    from generator.tools.verify import verify_dataset

    d = _copy(ds, tmp_path)
    assert record_num_shards(d, 3) == 3 and record_num_shards(d, 2) == 3  # never lowered
    assert json.loads((d / "dataset.json").read_text())["num_shards"] == 3
    rep = verify_dataset(d, deep=False)
    assert rep.ok and rep.expected_shards == 3 and rep.missing == [2]
    rc, out, _ = call(capsys, ["verify", d, "--quiet", "--shallow"])
    assert rc == EXIT_OK and "MISSING  shard 2 (shards/shard-000002): no shard folder, dataset.json num_shards is 3" \
        in out
    assert call(capsys, ["verify", d, "--quiet", "--shallow", "--strict"])[0] == EXIT_PROBLEMS
    from generator.shards import open_dataset

    assert open_dataset(d).missing_shards() == [2] and open_dataset(ds).missing_shards() == []
    assert call(capsys, ["verify", d, "--quiet", "--shallow", "--expect-shards", 2])[0] == EXIT_OK


def test_readers_refuse_a_shard_replaced_by_a_file(ds, tmp_path):
    from generator.shards import ShardFormatError, open_dataset

    d = _copy(ds, tmp_path, _shard_is_a_file)
    with pytest.raises(ShardFormatError, match="shard-000001: shard path is a file"):
        open_dataset(d).shard_indices  # noqa: B018


def test_render_exits_75_while_another_worker_holds_a_shard(tmp_path, capsys, monkeypatch):
    """A shard of the range held by a live claim: render waits ``--wait`` seconds, then exits 75 (not 0)."""
    import generator.run.executors as ex
    from generator.run.executors import RunSummary

    def fake_render_dataset(root, cfg, shards, **kw):
        assert kw["wait_s"] == 0.0
        return RunSummary(done=[0], busy=[1])

    monkeypatch.setattr(ex, "render_dataset", fake_render_dataset)
    rc, out, err = call(capsys, ["render", *FAKE, "--out", tmp_path / "o", "--shards", 2, "--wait", 0])
    assert rc == EXIT_TEMPFAIL and "1 rendered, 0 already complete, 1 being rendered by another worker" in out
    assert "error: shard(s) 1 of" in err and "exit 75" in err


def test_wait_for_busy_takes_over_released_and_finished_shards(tmp_path):
    from generator.run.claims import ShardClaim
    from generator.run.executors import RunSummary, wait_for_busy

    root = tmp_path / "ds"
    (root / "shards").mkdir(parents=True)
    held = ShardClaim.try_acquire(root, 1)
    released = ShardClaim.try_acquire(root, 2)
    released.release()
    seen = []

    def rerender(indices):
        seen.append(list(indices))
        return RunSummary(done=list(indices))

    s = wait_for_busy(root, RunSummary(busy=[1, 2]), 0.3, rerender, progress=False, poll_s=0.05)
    assert seen == [[2]] and s.done == [2] and s.busy == [1]  # 1 still held at the deadline
    held.release()


def test_orphaned_worker_stops_and_releases_its_claim(tmp_path, monkeypatch):
    """A worker whose parent died (``parent_pid`` no longer its parent) stops at the next scene boundary and
    releases the claim; nothing is published."""
    import os

    import generator.run.claims as claims
    from generator.run.claims import ShardClaim, claim_and_render, parent_gone

    assert not parent_gone(None) and not parent_gone(os.getppid()) and parent_gone(os.getppid() + 1)
    root = tmp_path / "ds"
    (root / "shards").mkdir(parents=True)
    scenes = []

    def render_shard(ctx, index, renderer, progress=None, heartbeat=None):
        for k in range(3):
            scenes.append(k)
            heartbeat()

    monkeypatch.setattr(claims, "render_shard", render_shard)
    ctx = type("Ctx", (), {"root": root})()
    parent = os.getppid()
    assert claim_and_render(ctx, 0, None, parent_pid=parent) == "done" and scenes == [0, 1, 2]
    scenes.clear()
    calls = iter([parent])  # alive at the start, dies during the first scene
    monkeypatch.setattr(claims.os, "getppid", lambda: next(calls, 1))
    assert claim_and_render(ctx, 1, None, parent_pid=parent) == "orphaned"
    assert scenes == [0]  # stopped before the second scene
    assert not ShardClaim.is_held(root, 1)  # released: the next render takes the shard at once


def test_remote_errors_name_the_url_and_the_setting():
    from generator.formats.remote import remote_error

    class NoCredentialsError(Exception):
        pass

    class EndpointConnectionError(Exception):
        pass

    e = remote_error("s3://b/ds/dataset.json", "download", NoCredentialsError("Unable to locate credentials"))
    assert str(e) == ("s3://b/ds/dataset.json: cannot download: no credentials for s3:// (Unable to locate "
                      "credentials); set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE, "
                      "~/.aws/credentials)")
    e = remote_error("s3://b/ds", "list", EndpointConnectionError('Could not connect to the endpoint URL: "x"'))
    assert "cannot reach the storage endpoint" in str(e) and "AWS_ENDPOINT_URL" in str(e)
    e = remote_error("gs://b/ds/x", "upload", PermissionError("Forbidden"))
    assert "permission denied" in str(e) and "GOOGLE_APPLICATION_CREDENTIALS" in str(e) and "read/write" in str(e)
    assert "\n" not in str(e)


def test_verify_s3_without_credentials_is_one_line(tmp_path, monkeypatch, capsys):
    s3fs = pytest.importorskip("s3fs")
    s3fs.S3FileSystem.clear_instance_cache()  # fsspec reuses a file system built with other settings (test_remote)
    for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE", "AWS_ENDPOINT_URL",
              "AWS_ENDPOINT_URL_S3", "FSSPEC_S3_ENDPOINT_URL"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    monkeypatch.setenv("SHAPENET6D_CACHE", str(tmp_path / "cache"))
    try:
        rc, out, err = call(capsys, ["verify", "s3://bucket/ds", "--quiet"])
    finally:  # nor may a later test get this one, built without credentials
        s3fs.S3FileSystem.clear_instance_cache()
    assert rc == EXIT_INPUT and "Traceback" not in out + err
    problems = [ln for ln in out.splitlines() if ln.startswith("PROBLEM")]
    assert problems == ["PROBLEM  s3://bucket/ds/dataset.json: cannot download: no credentials for s3:// (Unable to "
                        "locate credentials); set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE, "
                        "~/.aws/credentials)"]


def test_subprocess_prints_no_traceback(ds, tmp_path):
    d = _copy(ds, tmp_path, _shard_is_a_file)
    r = subprocess.run([sys.executable, "-m", "generator", "stats", str(d)], capture_output=True, text=True,
                       cwd=REPO, timeout=120)
    assert r.returncode == EXIT_INPUT and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"error: {d}/shards/shard-000001: shard path is a file, not a shard "
                                             "folder (shard-NNNNNN/ with a manifest.json); move it out and render "
                                             "the shard again"]


_SLOW_RENDERER = '''
import time
from generator.testing.fake_renderer import FakeRenderer


class SlowRenderer(FakeRenderer):
    def render(self, spec):
        time.sleep(0.5)
        return super().render(spec)


def make_renderer(cfg):
    return SlowRenderer()
'''

_PARENT = '''
import sys
sys.path.insert(0, sys.argv[3])
from slowfake import make_renderer
from generator.config import load_config
from generator.run.executors import render_dataset

if __name__ == "__main__":
    cfg = load_config("fake", ["camera.width=32", "camera.height=24", "camera.fx=30", "camera.fy=30",
                               "scene.scenes_per_shard=20", "scene.views_per_scene=1", "scene.objects_per_scene=[1, 2]",
                               "assets.max_objects=3", 'assets.meshes="procedural:3"', f'assets.cache="{sys.argv[2]}"'])
    render_dataset(sys.argv[1], cfg, 1, workers=1, progress=False, make_renderer=make_renderer)
'''


def test_a_worker_whose_parent_is_killed_stops_and_releases_its_claim(tmp_path):
    """``render``'s parent killed with SIGKILL (it cannot stop its workers): the worker stops before its next scene
    (0.5 s each here, 20 in the shard) and releases its claim, so no orphan keeps rendering."""
    import os
    import signal
    import time

    from generator.run.claims import ShardClaim, pid_alive

    (tmp_path / "slowfake.py").write_text(_SLOW_RENDERER)
    (tmp_path / "parent.py").write_text(_PARENT)
    out = tmp_path / "ds"
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py"), str(out), str(tmp_path / "cache"),
                               str(tmp_path)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while ShardClaim.current(out, 0) is None and time.monotonic() < deadline:
            time.sleep(0.1)
        cur = ShardClaim.current(out, 0)
        assert cur is not None, "the worker never claimed the shard"
        worker = int(cur[1]["pid"])
        assert worker != parent.pid and pid_alive(worker)
        time.sleep(0.3)
    finally:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
    t0 = time.monotonic()
    while pid_alive(worker) and time.monotonic() - t0 < 30:
        time.sleep(0.1)
    assert not pid_alive(worker), "the orphaned worker kept rendering"
    assert time.monotonic() - t0 < 10  # one scene, not the remaining ~9 s of the shard
    assert not ShardClaim.is_held(out, 0) and ShardClaim.current(out, 0)[1].get("released") is True
    assert not (out / "shards" / "shard-000000").exists()  # nothing half-published


@pytest.mark.parametrize("tool", ["generator", "trainer"])
def test_a_reader_that_goes_away_is_no_error(ds, tool):
    """`python -m generator stats DS | head -1`: the pipe's reader is gone before the report is written; the
    command stops quietly with exit 0 (no `error: Broken pipe`, no traceback)."""
    argv = ["stats", "--data", str(ds), "--json"] if tool == "generator" else ["config", "show"]
    p = subprocess.Popen([sys.executable, "-m", tool, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # no reader: every write to the pipe fails with EPIPE
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == EXIT_OK and err == "", err
