"""Shard claims (generator.run.executors): exclusive takeover, liveness across hosts / boots / PID namespaces,
heartbeats while a scene renders."""

import json
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from generator.formats.shards import open_dataset
from generator.run.claims import ShardClaim, claim_and_render, claim_is_stale, clean_stale_tmp, process_space
from generator.run.dataset import open_or_create_dataset
from generator.testing import fake_config, procedural_objects
from generator.testing.fake_renderer import FakeRenderer


def _dead_pid() -> int:
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True, check=True).stdout)


def _plant(root: Path, index: int, generation: int = 0, **body) -> Path:
    """A claim file as another worker would have left it."""
    info = {"token": "other", "generation": generation, **process_space(), "pid": 1, "since_unix": time.time(),
            "heartbeat_unix": time.time(), "ttl_s": 60.0, **body}
    p = ShardClaim.path_for(root, index, generation)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(info))
    return p


def test_acquire_busy_release(tmp_path):
    a = ShardClaim.try_acquire(tmp_path, 3)
    assert a is not None and a.holds()
    assert ShardClaim.try_acquire(tmp_path, 3) is None  # held by a live worker (us)
    a.release(complete=False)  # unfinished: marked released, so the next worker takes the next generation at once
    assert json.loads(a.path.read_text())["released"] is True
    b = ShardClaim.try_acquire(tmp_path, 3)
    assert b is not None and b.generation == 1
    assert [g for g, _ in ShardClaim.generations(tmp_path, 3)] == [1]  # the old generation is cleaned up
    assert not a.holds()
    b.release(complete=True)  # complete: nothing left behind
    assert ShardClaim.generations(tmp_path, 3) == []


def test_liveness_does_not_trust_pids_or_mtimes_across_hosts_boots_namespaces(tmp_path):
    here, dead, now = process_space(), _dead_pid(), time.time()
    # Same host, boot and PID namespace, owner process gone: stale at once, whatever its heartbeat says.
    _plant(tmp_path, 0, pid=dead)
    c = ShardClaim.try_acquire(tmp_path, 0, ttl_s=60)
    assert c is not None and c.generation == 1
    # Same host name and boot, but another PID namespace (a container): its pid means nothing here.
    _plant(tmp_path, 1, pid=dead, pid_ns="pid:[1]")
    assert ShardClaim.try_acquire(tmp_path, 1, ttl_s=60) is None
    # Another host: neither its pid nor the file's modification time counts, only the heartbeat in the claim.
    p = _plant(tmp_path, 2, host="elsewhere", pid=dead)
    os.utime(p, (now - 3600, now - 3600))
    assert ShardClaim.try_acquire(tmp_path, 2, ttl_s=60) is None
    p = _plant(tmp_path, 3, host="elsewhere", heartbeat_unix=now - 120)
    os.utime(p, (now + 3600, now + 3600))  # "fresh" by the file system's clock: irrelevant
    assert ShardClaim.try_acquire(tmp_path, 3, ttl_s=60) is not None
    # Another boot id (this host rebooted, or another machine has the same name): the pid is not trusted either
    # way, the heartbeat decides.
    _plant(tmp_path, 4, boot_id="an-earlier-boot", pid=dead)
    assert ShardClaim.try_acquire(tmp_path, 4, ttl_s=60) is None
    _plant(tmp_path, 4, boot_id="an-earlier-boot", pid=dead, heartbeat_unix=now - 61)
    assert ShardClaim.try_acquire(tmp_path, 4, ttl_s=60) is not None
    # The claim's own TTL rules: a worker with a shorter TTL does not take over a claim that promised longer.
    info = {"token": "x", **here, "host": "elsewhere", "heartbeat_unix": now - 100, "ttl_s": 300.0}
    assert not claim_is_stale(info, ttl_s=10)
    assert claim_is_stale({**info, "ttl_s": None}, ttl_s=10)
    assert claim_is_stale({}) and claim_is_stale({**info, "released": True})
    # Not a claim body (garbage in the newest generation): taken over.
    ShardClaim.path_for(tmp_path, 5).write_text("\0\0garbage")
    assert ShardClaim.try_acquire(tmp_path, 5).generation == 1


def test_stale_tmp_folder_of_a_claimed_shard_is_kept(tmp_path):
    """A writer's temporary folder is removed only when its pid is dead here and no live worker claims the shard
    (a writer in another PID namespace on this host has a pid that looks dead)."""
    import socket

    host = "".join(c if c.isalnum() or c in "._" else "_" for c in socket.gethostname())[:64]
    sdir = tmp_path / "shards"
    dead = _dead_pid()
    kept, gone = sdir / f".tmp-shard-000001-{dead}-ab-{host}", sdir / f".tmp-shard-000002-{dead}-cd-{host}"
    kept.mkdir(parents=True)
    gone.mkdir()
    _plant(tmp_path, 1, pid_ns="pid:[1]")  # live by its heartbeat, pid not checkable
    assert clean_stale_tmp(tmp_path) == [gone]
    assert kept.is_dir()


# ------------------------------------------------------------------------------------------ concurrent takeover
class _LoggingRenderer(FakeRenderer):
    """Appends "shard pid" to a log for every scene it renders."""

    def __init__(self, log: str, delay_s: float = 0.0) -> None:
        super().__init__()
        self.log, self.delay_s = log, delay_s

    def render(self, spec):
        with open(self.log, "a") as f:
            f.write(f"{spec.scene_id} {os.getpid()}\n")
        time.sleep(self.delay_s)
        return super().render(spec)


def _racer(root: str, cfg_dict: dict, rounds: int, barrier, q, log: str) -> None:
    from generator.config import config_from_dict

    ctx = open_or_create_dataset(root, config_from_dict(cfg_dict), progress=False, pools=([], []))
    r = _LoggingRenderer(log, delay_s=0.02)
    for i in range(rounds):
        barrier.wait(timeout=120)
        q.put((i, claim_and_render(ctx, i, r, ttl_s=60)))


def _fake_ctx(root: Path, **cfg_kw):
    cfg = fake_config(seed=1, **cfg_kw)
    objs = procedural_objects(root / ".procedural", n=4, seed=1)
    return open_or_create_dataset(root, cfg, progress=False, prepared=objs, pools=([], []))


def test_concurrent_takeover_exactly_one_renders(tmp_path):
    """Many processes find the same dead owner's claim at the same moment: exactly one takes it over and renders."""
    rounds, n = 12, 6
    ctx = _fake_ctx(tmp_path / "ds", scenes_per_shard=1, views_per_scene=1)
    for i in range(rounds):  # a dead owner on another host: stale by its heartbeat
        _plant(ctx.root, i, host="elsewhere", heartbeat_unix=time.time() - 3600)
    log = tmp_path / "renders.log"
    spawn = mp.get_context("spawn")
    barrier, q = spawn.Barrier(n), spawn.Queue()
    procs = [spawn.Process(target=_racer, args=(str(ctx.root), ctx.config.to_dict(), rounds, barrier, q, str(log)))
             for _ in range(n)]
    for p in procs:
        p.start()
    results = [q.get(timeout=240) for _ in range(rounds * n)]
    for p in procs:
        p.join(timeout=60)
    assert all(p.exitcode == 0 for p in procs)
    for i in range(rounds):
        statuses = sorted(st for j, st in results if j == i)
        assert statuses.count("done") == 1, (i, statuses)
        assert set(statuses) <= {"done", "busy", "complete"}
    renders = [line.split() for line in log.read_text().splitlines()]
    per_shard = {}
    for scene, pid in renders:
        per_shard.setdefault(int(scene), set()).add(pid)
    assert sorted(per_shard) == list(range(rounds)) and all(len(v) == 1 for v in per_shard.values()), per_shard
    assert open_dataset(ctx.root).shard_indices == list(range(rounds))
    assert all(ShardClaim.generations(ctx.root, i) == [] for i in range(rounds))  # complete: no claim left


# ------------------------------------------------------------------------------------------------- heartbeats
def test_heartbeat_keeps_the_claim_during_a_scene_longer_than_the_ttl(tmp_path):
    ttl = 1.0
    ctx = _fake_ctx(tmp_path / "ds", scenes_per_shard=1, views_per_scene=1)
    seen = []

    class Slow(FakeRenderer):
        def render(self, spec):
            for _ in range(4):  # 4 x 0.75 s = 3 TTLs in one scene; another worker tries to take over meanwhile
                time.sleep(0.75)
                seen.append(ShardClaim.try_acquire(ctx.root, 0, ttl_s=ttl))
                seen.append(ShardClaim.is_held(ctx.root, 0, ttl_s=ttl))
            return super().render(spec)

    assert claim_and_render(ctx, 0, Slow(), ttl_s=ttl) == "done"
    assert seen == [None, True] * 4
    assert open_dataset(ctx.root).shard_indices == [0]


def test_a_worker_whose_claim_was_taken_over_stops(tmp_path):
    """A worker paused past its TTL (its claim taken over meanwhile) abandons the shard at the next scene."""
    ctx = _fake_ctx(tmp_path / "ds", scenes_per_shard=3, views_per_scene=1)
    calls = []

    class TakenOver(FakeRenderer):
        def render(self, spec):
            calls.append(spec.scene_id)
            if len(calls) == 1:
                g, _ = ShardClaim.current(ctx.root, 0)
                # Another worker judged us dead and took generation g + 1.
                _plant(ctx.root, 0, generation=g + 1, host="elsewhere")
            return super().render(spec)

    assert claim_and_render(ctx, 0, TakenOver(), ttl_s=60) == "busy"
    assert calls == [0]  # stopped after the scene during which it lost the claim
    assert open_dataset(ctx.root).shard_indices == []
    assert json.loads(ShardClaim.path_for(ctx.root, 0, 1).read_text())["token"] == "other"  # left to its owner


def test_heartbeat_thread_beats_by_the_claims_clock(tmp_path):
    c = ShardClaim.try_acquire(tmp_path, 0, ttl_s=0.4)
    t0 = json.loads(c.path.read_text())["heartbeat_unix"]
    c.start_heartbeat()
    try:
        time.sleep(0.5)
        info = json.loads(c.path.read_text())
        assert info["heartbeat_unix"] > t0 and info["ttl_s"] == 0.4
        assert {k: info[k] for k in ("host", "boot_id", "pid_ns")} == process_space() and info["pid"] == os.getpid()
        assert threading.active_count() >= 2
    finally:
        c.release(complete=True)
    assert not c.path.exists()


# --------------------------------------------------------------------------------------------------- watchdog
class _HangingRenderer(FakeRenderer):
    """A render call that never returns (a hung Blender, a deadlocked native call)."""

    def render(self, spec):
        while True:
            time.sleep(3600)


def _hang_worker(root: str, cfg_dict: dict, watchdog_s: float) -> None:
    from generator.config import config_from_dict

    ctx = open_or_create_dataset(root, config_from_dict(cfg_dict), progress=False, pools=([], []))
    claim_and_render(ctx, 0, _HangingRenderer(), ttl_s=3600, watchdog_s=watchdog_s)


def test_watchdog_stops_a_worker_whose_scene_never_finishes(tmp_path):
    """The heartbeat keeps a claim alive however long a scene takes, so it is also the watchdog: no scene boundary
    for ``watchdog_s`` and the worker exits with EX_STALLED (its executor retries); its claim, held by a dead
    process on this host, is taken over at once, although its TTL is an hour."""
    from generator.run.claims import EX_STALLED

    ctx = _fake_ctx(tmp_path / "ds", scenes_per_shard=1, views_per_scene=1)
    p = mp.get_context("spawn").Process(target=_hang_worker, args=(str(ctx.root), ctx.config.to_dict(), 1.0))
    t0 = time.monotonic()
    p.start()
    p.join(timeout=120)
    assert p.exitcode == EX_STALLED and time.monotonic() - t0 < 120
    assert ShardClaim.is_held(ctx.root, 0, ttl_s=3600) is False
    assert claim_and_render(ctx, 0, FakeRenderer(), ttl_s=3600) == "done"
