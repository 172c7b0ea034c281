"""Planning scenes ahead in a helper process (``generator.run.prefetch``): the same shards with and without it, and a
helper that dies, hangs or fails is one clear error, never a hang."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
from pathlib import Path

import pytest

import generator.run.prefetch as prefetch
from generator.run.dataset import open_or_create_dataset
from generator.run.prefetch import PrefetchError, ScenePrefetcher
from generator.run.shard import render_shard
from generator.testing import fake_config, procedural_objects
from generator.testing.fake_renderer import FakeRenderer


def _ctx(root: Path, *overrides: str, scenes: int = 3, **kw):
    cfg = fake_config(seed=3, scenes_per_shard=scenes, overrides=overrides, **kw)
    objs = procedural_objects(root.parent / ".procedural", n=6, seed=3)
    return open_or_create_dataset(root, cfg, progress=False, prepared=objs, pools=([], []))


def _shard_files(path: Path) -> tuple[dict[str, str], list]:
    """Every file's digest but the manifest's (timings, dates), and the manifest's skipped list."""
    files = {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(path.rglob("*")) if p.is_file() and p.name != "manifest.json"}
    return files, json.loads((path / "manifest.json").read_text())["skipped"]


class FailsFirst(FakeRenderer):
    """Fails the first render of every scene (a resampled attempt follows, planned in the render process)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[int] = set()

    def render(self, spec):
        if spec.scene_id not in self.seen:
            self.seen.add(spec.scene_id)
            raise RuntimeError("render failed")
        return super().render(spec)


@pytest.mark.parametrize("renderer", [FakeRenderer, FailsFirst])
def test_prefetch_on_and_off_write_the_same_shard(tmp_path, renderer):
    out = {}
    for on in (False, True):
        ctx = _ctx(tmp_path / f"ds-{on}")
        path = render_shard(ctx, 0, renderer(), prefetch=on)
        out[on] = _shard_files(path)
        t = json.loads((path / "manifest.json").read_text())["timings"]
        assert (t["prefetched_s"] > 0) == on and t["prefetch_wait_s"] >= 0 and t["writer_busy_s"] > 0
    assert out[True] == out[False]
    assert len(out[True][0]) == 3 * 4 + 2  # 12 frames, annotations.npz, scenes.json
    if renderer is FailsFirst:
        assert [s["attempt"] for s in out[True][1]] == [0, 0, 0]


@pytest.mark.pybullet
def test_prefetch_keeps_the_settled_poses(tmp_path):
    """With PyBullet settling (where prefetching is on by default) the helper's rest poses are this process's."""
    pytest.importorskip("pybullet")
    over = ('scene.placement="physics"', 'assets.collision="hull"')
    auto = render_shard(_ctx(tmp_path / "auto", *over, scenes=2), 0, FakeRenderer())
    off = render_shard(_ctx(tmp_path / "off", *over, scenes=2), 0, FakeRenderer(), prefetch=False)
    assert json.loads((auto / "manifest.json").read_text())["timings"]["prefetched_s"] > 0
    assert _shard_files(auto) == _shard_files(off)


def test_an_error_in_the_helper_is_raised_as_here(tmp_path):
    ctx = _ctx(tmp_path / "ds")
    ctx = dataclasses.replace(ctx, objects=[])  # every attempt fails: "the object library is empty"
    errors = []
    for on in (False, True):
        with ScenePrefetcher(ctx, 0, enabled=on) as pf:
            pf.request(1)
            with pytest.raises(RuntimeError) as e:
                pf.take(1)
            errors.append(str(e.value))
    assert errors[0] == errors[1] and "failed 8 times" in errors[0] and "library is empty" in errors[0]


def test_a_helper_that_dies_fails_the_shard_with_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(prefetch, "HELPER_ARGS", ("-c", "import os, sys; sys.stdin.buffer.read(8); os._exit(7)"))
    ctx = _ctx(tmp_path / "ds")
    with pytest.raises(PrefetchError, match=r"planning scene 1 .*died \(exit code 7\); rerun the same command"):
        render_shard(ctx, 0, FakeRenderer(), prefetch=True)
    assert not list((tmp_path / "ds" / "shards").glob("shard-*"))  # nothing published, the temporary folder gone


def test_a_killed_helper_is_named_by_its_signal(tmp_path):
    with ScenePrefetcher(_ctx(tmp_path / "ds"), 0) as pf:
        pf.request(1)
        os.kill(pf._proc.pid, signal.SIGKILL)
        with pytest.raises(PrefetchError, match="killed by SIGKILL"):
            pf.take(1)
        assert pf._proc is None  # stopped and reaped


def test_a_hung_helper_is_stopped_at_its_deadline(tmp_path, monkeypatch):
    monkeypatch.setattr(prefetch, "HELPER_ARGS", ("-c", "import time; time.sleep(600)"))
    with ScenePrefetcher(_ctx(tmp_path / "ds"), 0, timeout_s=1.0) as pf:
        pf.request(1)
        proc = pf._proc
        with pytest.raises(PrefetchError, match=r"did not answer within 1 s \(render.scene_timeout_s\)"):
            pf.take(1)
        assert proc.poll() is not None  # killed, not left behind


def test_the_cli_reports_a_dead_helper_without_a_traceback(tmp_path, monkeypatch, capsys):
    """render-shard in this process (the monkeypatched helper command reaches it): exit 1, one error line."""
    from generator.cli import main

    monkeypatch.setattr(prefetch, "HELPER_ARGS", ("-c", "import os; os._exit(3)"))
    monkeypatch.setattr("generator.run.shard.render_shard.__kwdefaults__", {
        **render_shard.__kwdefaults__, "prefetch": True})
    _ctx(tmp_path / "ds")  # the dataset: render-shard reads its config from dataset.json
    rc = main(["render-shard", "--out", str(tmp_path / "ds"), "--index", "0", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert "Traceback" not in err and len(errors) == 1 and "helper process planning scene 1" in errors[0]


@pytest.mark.bpy
def test_prefetch_on_and_off_give_the_same_cycles_renders(tmp_path):
    """One tiny real render per mode (1 sample, 32x24): the same bytes either way."""
    pytest.importorskip("bpy")
    from blender_scenes.renderer import BlenderRenderer

    out = {}
    with BlenderRenderer() as r:
        for on in (False, True):
            ctx = _ctx(tmp_path / f"ds-{on}", "render.samples=1", scenes=2, width=32, height=24, views_per_scene=2)
            out[on] = _shard_files(render_shard(ctx, 0, r, prefetch=on))
    assert out[True] == out[False]


def test_frames_encoded_on_several_threads_are_the_foreground_bytes(tmp_path, monkeypatch):
    monkeypatch.setattr("generator.run.shard.writer_threads", lambda: 3)
    fg = render_shard(_ctx(tmp_path / "fg"), 0, FakeRenderer(), background_writes=False)
    bg = render_shard(_ctx(tmp_path / "bg"), 0, FakeRenderer(), background_writes=True)
    assert _shard_files(fg) == _shard_files(bg)
