"""A shard's scenes planned ahead: scene k+1's sampling, physics and cameras in a helper process while scene k renders.

``plan_scene(ctx, index, k)`` is the part of a scene that needs no renderer: ``sample_scene`` -> rest poses
(PyBullet's ``settle`` or ``place_on_floor``) -> ``sample_cameras``, retried from a fresh seeded stream per attempt
(``make_rng(seed, "shard", i, "scene", k, "attempt", a)``) until one succeeds. It is a pure function of the config,
the dataset's object table and pools, and ``(index, k, attempt)``: the same scene wherever it runs (PyBullet starts a
fresh engine per attempt), so planning ahead changes no byte of a shard (``tests/test_prefetch.py``).

``ScenePrefetcher`` runs ``plan_scene`` for the next scene in one helper process (``python -m
generator.run.prefetch``, a child of the render process: it works inside the local executor's daemonic workers,
where ``multiprocessing`` may not start children, and never imports Blender) while the render process renders the
current one; ``take(k)`` returns scene k's plan, waiting for the helper if it is not done yet (``wait_s`` counts
that wait: it is render-process time outside path tracing). The helper talks over its stdin / a private copy of its
stdout (length-prefixed pickles); Python's prints go to stderr, native code's stdout to /dev/null. A helper that
dies (a crash in native code, the OOM killer) or does not answer within ``timeout_s`` (``render.scene_timeout_s``)
fails the shard with ``PrefetchError``: one line, no traceback, nothing waits for ever; the shard is rendered again
by a retry or a rerun.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from generator.config import ConfigError, GeneratorConfig
from generator.core.conventions import derive_seed, make_rng
from generator.core.scene import SceneSamplingError, place_on_floor, sample_cameras, sample_scene
from generator.core.spec import SceneSpec
from generator.errors import UserError

__all__ = ["MAX_SCENE_ATTEMPTS", "PrefetchError", "ScenePlan", "ScenePrefetcher", "plan_scene", "settle_scene"]

MAX_SCENE_ATTEMPTS = 8
#: The helper's command (tests replace it with one that crashes or hangs).
HELPER_ARGS = ("-m", "generator.run.prefetch")
_HEADER = struct.Struct("<Q")


class PrefetchError(UserError):
    """The helper process that plans scenes ahead died or stopped answering: the shard fails (and is retried)."""


@dataclass
class ScenePlan:
    """Scene ``k`` ready to render: its spec (rest poses, cameras), the attempt that produced it, the objects
    physics dropped, the failed attempts before it (``skips``: ``(what, reason, extra)`` for the manifest), its
    ``scenes.json`` record, the seconds its stages took, and whether the helper made it."""

    k: int
    attempt: int
    spec: SceneSpec
    dropped: list[tuple[int, str]]
    skips: list[tuple[str, str, dict[str, Any]]]
    record: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    helper: bool = False


def settle_scene(spec: SceneSpec, cfg: GeneratorConfig, rng) -> tuple[SceneSpec, list, dict]:
    """Rest poses: PyBullet's settling (``scene.placement = "physics"``) or ``place_on_floor``."""
    if cfg.scene.placement == "floor":
        return place_on_floor(spec, rng), [], {}
    from generator.physics import sample_drop_poses, settle

    res = settle(sample_drop_poses(spec, rng, cfg.physics), rng, cfg.physics)
    if not res.spec.objects:
        raise SceneSamplingError("every object was dropped by physics")
    return res.spec, list(res.dropped), {"physics_s": getattr(res, "wall_time_s", 0.0)}


def plan_scene(ctx, index: int, k: int, first_attempt: int = 0) -> ScenePlan:
    """Scene ``k`` of shard ``index``, trying attempts ``first_attempt, ...`` until sampling, settling and the
    cameras succeed (see the module docstring). Raises ``RuntimeError`` after ``MAX_SCENE_ATTEMPTS``."""
    from generator.formats.assetrefs import portable_scene_dict

    cfg = ctx.config
    scene_id = index * cfg.scene.scenes_per_shard + k
    skips: list[tuple[str, str, dict[str, Any]]] = []
    timings = {"sample_s": 0.0, "physics_s": 0.0}
    for attempt in range(first_attempt, MAX_SCENE_ATTEMPTS):
        rng = make_rng(cfg.seed, "shard", index, "scene", k, "attempt", attempt)
        scene_seed = derive_seed(cfg.seed, "shard", index, "scene", k, "attempt", attempt)
        try:
            t = time.perf_counter()
            spec = sample_scene(cfg, ctx.objects, rng, scene_id=scene_id, seed=scene_seed, textures=ctx.textures,
                                hdris=ctx.hdris, pbr_sets=ctx.pbr_sets)
            timings["sample_s"] += time.perf_counter() - t
            t = time.perf_counter()
            spec, dropped, _ = settle_scene(spec, cfg, rng)
            timings["physics_s"] += time.perf_counter() - t
            t = time.perf_counter()
            spec = sample_cameras(spec, cfg, rng)
            record = portable_scene_dict(spec.to_dict(), ctx.root)  # paths relative to root or content hashes
            timings["sample_s"] += time.perf_counter() - t
            return ScenePlan(k, attempt, spec, dropped, skips, record, timings)
        except (ConfigError, UserError):
            raise  # the config or an input is wrong: resampling cannot help, and must not hide it
        except (SceneSamplingError, RuntimeError, ValueError) as e:
            skips.append((f"scene {scene_id} attempt {attempt}", f"{type(e).__name__}: {e}",
                          {"scene_id": scene_id, "attempt": attempt}))
            if attempt == MAX_SCENE_ATTEMPTS - 1:
                raise RuntimeError(f"shard {index}: scene {scene_id} failed {MAX_SCENE_ATTEMPTS} times; "
                                   f"last error: {e}") from e
    raise RuntimeError(f"shard {index}: scene {scene_id}: no attempt left after attempt {first_attempt - 1}")


# ------------------------------------------------------------------------------------------------- the helper
class ScenePrefetcher:
    """Plans scenes of shard ``index`` ahead in one helper process (module docstring). ``request(k)`` hands scene
    k to the helper (one at a time; the first call starts it); ``take(k)`` returns its plan, from the helper when it
    was requested, else planned here. ``enabled=False``: everything is planned here, when taken (no process)."""

    def __init__(self, ctx, index: int, *, enabled: bool = True, timeout_s: float | None = None) -> None:
        self.ctx, self.index, self.enabled = ctx, int(index), bool(enabled)
        self.timeout_s = float(ctx.config.render.scene_timeout_s if timeout_s is None else timeout_s)
        self.wait_s = 0.0  # time take() spent waiting for the helper
        self._proc: subprocess.Popen | None = None
        self._pending: int | None = None

    def __enter__(self) -> ScenePrefetcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, k: int) -> None:
        if not self.enabled or k >= self.ctx.config.scene.scenes_per_shard or self._pending is not None:
            return
        if self._proc is None:
            self._start()
        self._send((k, 0))
        self._pending = k

    def take(self, k: int) -> ScenePlan:
        if self._pending != k:
            return plan_scene(self.ctx, self.index, k)
        self._pending = None
        t = time.perf_counter()
        try:
            status, payload = self._recv(k)
        finally:
            self.wait_s += time.perf_counter() - t
        if status == "error":
            raise payload
        return payload

    def close(self) -> None:
        """Stop the helper (it exits when its input closes; killed if it has not after 5 s)."""
        p, self._proc = self._proc, None
        if p is None:
            return
        try:
            p.stdin.close()
            p.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            p.kill()
            p.wait(timeout=5)
        finally:
            p.stdout.close()

    # ---------------------------------------------------------------------------------------------- plumbing
    def _start(self) -> None:
        import generator

        env = dict(os.environ)  # the same generator package as this process, wherever the working directory is
        src = str(Path(generator.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
        self._proc = subprocess.Popen([sys.executable, *HELPER_ARGS], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      env=env)
        self._send((self.ctx, self.index))

    def _send(self, obj: Any) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._proc.stdin.write(_HEADER.pack(len(data)) + data)
            self._proc.stdin.flush()
        except OSError:  # BrokenPipe: it died; _recv says how
            pass

    def _recv(self, k: int) -> tuple[str, Any]:
        deadline = time.monotonic() + self.timeout_s
        head = self._read(_HEADER.size, k, deadline)
        return pickle.loads(self._read(_HEADER.unpack(head)[0], k, deadline))

    def _read(self, n: int, k: int, deadline: float) -> bytes:
        fd, buf = self._proc.stdout.fileno(), b""
        while len(buf) < n:
            ready, _, _ = select.select([fd], [], [], 0.25)
            if ready:
                chunk = os.read(fd, n - len(buf))
                if chunk:
                    buf += chunk
                    continue
            if ready or self._proc.poll() is not None:  # end of file: it exited
                raise PrefetchError(self._died(k))
            if time.monotonic() > deadline:
                pid = self._proc.pid
                self.close()
                raise PrefetchError(f"shard {self.index}: the helper process planning scene {k} (pid {pid}) did "
                                    f"not answer within {self.timeout_s:g} s (render.scene_timeout_s): stopped; "
                                    "rerun the same command to render the shard again")
        return buf

    def _died(self, k: int) -> str:
        p = self._proc
        try:
            code = p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            code = None
        how = (f"killed by {signal.Signals(-code).name}" if code is not None and code < 0 and -code in
               signal.valid_signals() else f"exit code {code}")
        self.close()
        return (f"shard {self.index}: the helper process planning scene {k} (sampling and physics, pid {p.pid}) "
                f"died ({how}); rerun the same command to render the shard again")


def _read_msg(f) -> Any:
    head = f.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    return pickle.loads(f.read(_HEADER.unpack(head)[0]))


def _helper_main() -> None:
    """The helper: read the dataset context, then plan each requested scene and send its plan (or its error)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the render process, which closes our input
    out = os.fdopen(os.dup(1), "wb")
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # what native code prints to stdout (pybullet's "argv[0]=") never enters the channel
    sys.stdout = sys.stderr  # Python's prints go to stderr
    inp = sys.stdin.buffer
    first = _read_msg(inp)
    if first is None:
        return
    ctx, index = first
    while (job := _read_msg(inp)) is not None:
        k, attempt = job
        try:
            plan = plan_scene(ctx, index, k, attempt)
            plan.helper = True
            msg: tuple[str, Any] = ("ok", plan)
        except Exception as e:  # sent back and raised in the render process, as if it had planned the scene
            msg = ("error", e)
        try:
            data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:
            e = msg[1]
            data = pickle.dumps(("error", RuntimeError(f"{type(e).__name__}: {e}")))
        try:
            out.write(_HEADER.pack(len(data)) + data)
            out.flush()
        except OSError:  # the render process is gone
            return


if __name__ == "__main__":  # run as a script: use the package's module, whose classes the render process unpickles
    from generator.run.prefetch import _helper_main as main

    main()
