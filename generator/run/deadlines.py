"""Run functions in worker processes with a deadline per call: a hang or a crash in native code (xatlas,
V-HACD, a mesh loader) costs that one call, never the run.

Why fresh interpreters: a ``fork``-ed child inherits the parent's threads' locks in whatever state they were in;
xatlas' thread pool was seen deadlocked in its destructor (``TaskScheduler::~TaskScheduler`` joining threads) in
such a child (``make render`` waited forever at "preparing meshes 99/100"). Each worker is a clean interpreter.
Why not ``concurrent.futures``: a ``ProcessPoolExecutor`` cannot kill one stuck task; here every call's worker is
killed (SIGKILL) once the call is past its deadline and replaced by a fresh one, and the pool goes on.

``map_with_deadline(fn, items, workers=, timeout_s=)`` yields ``(index, Outcome)`` as calls finish. ``fn`` and
the items must be picklable (a module-level function, ``functools.partial`` of one): the workers import ``fn``'s
module afresh.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

__all__ = ["Outcome", "map_with_deadline"]

#: Seconds a worker gets to exit after being told to stop before it is killed.
_STOP_GRACE_S = 5.0
#: Seconds a fresh worker may take to start (a new interpreter importing ``fn``'s module, on a busy machine) before
#: its first call's own deadline starts counting.
STARTUP_ALLOWANCE_S = 60.0


@dataclass
class Outcome:
    """What one call came to: ``status`` is ``"ok"`` (``value`` holds the return value), ``"error"`` (the function
    raised: ``detail`` holds the traceback's last line), ``"timeout"`` (killed after ``timeout_s``) or
    ``"crashed"`` (the worker died: a segfault, ``os._exit``, the OOM killer; ``detail`` gives the exit code)."""

    status: str
    value: Any = None
    detail: str = ""
    elapsed_s: float = 0.0


def _worker_main(conn: Connection, fn: Callable[..., Any]) -> None:
    """Worker loop: receive ``(index, item)``, send back ``(index, ok, value_or_error)``; ``None`` stops it."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg is None:
            return
        index, item = msg
        conn.send(("begin", index))  # the call's deadline counts from here, not from the interpreter's start
        try:
            conn.send((index, True, fn(item)))
        except BaseException as e:  # noqa: BLE001 - everything goes back to the parent as data
            tb = traceback.format_exception_only(type(e), e)[-1].strip()
            try:
                conn.send((index, False, tb))
            except Exception:  # the result itself could not be pickled: report that instead
                conn.send((index, False, f"{type(e).__name__} (unpicklable error)"))


def child_env() -> dict[str, str]:
    """This process's environment with the folder holding ``generator`` and then this process's ``sys.path`` on
    ``PYTHONPATH`` (as ``multiprocessing``'s spawn passes it), so that a worker runs this very code and can import
    whatever module ``fn`` comes from."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys([root] + [p for p in sys.path if p and os.path.isdir(p)]))
    return env


class _Worker:
    """One worker: a fresh interpreter (``python -m generator.run.deadlines FD``) talking over a socket pair. Not
    ``multiprocessing``'s spawn: that re-runs the caller's main script in every child, so a script without an
    ``if __name__ == "__main__"`` guard would crash every worker."""

    def __init__(self, fn: Callable[..., Any]):
        ours, theirs = socket.socketpair()
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "generator.run.deadlines", str(theirs.fileno())],
                                         pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=child_env())
        finally:
            theirs.close()
        self.conn = Connection(ours.detach())
        self.conn.send(fn)
        self.index: int | None = None  # the call it is running
        self.started = 0.0  # when the call began (or was handed over, until the worker says it began)
        self.fresh = True  # no call has begun in this worker yet: allow for its start-up

    def alive(self) -> bool:
        return self.proc.poll() is None

    def exitcode(self) -> int | None:
        try:
            return self.proc.wait(timeout=_STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            return None

    def give(self, index: int, item: Any) -> None:
        self.index, self.started = index, time.monotonic()
        self.conn.send((index, item))

    def deadline(self, timeout_s: float) -> float:
        return self.started + timeout_s + (STARTUP_ALLOWANCE_S if self.fresh else 0.0)

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()
        self.exitcode()
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.exitcode()
        self.kill()


def map_with_deadline(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    *,
    workers: int = 1,
    timeout_s: float | None = None,
) -> Iterator[tuple[int, Outcome]]:
    """Call ``fn(item)`` for every item in up to ``workers`` worker processes; yield ``(index, Outcome)`` in the
    order calls finish. A call running longer than ``timeout_s`` seconds (None: no limit) is killed with its
    worker, reported as ``"timeout"``, and a fresh worker takes the next item. Every worker is gone when the
    iterator is exhausted or closed (also on KeyboardInterrupt)."""
    todo = list(enumerate(items))
    todo.reverse()  # pop() from the end keeps the items' order
    if not todo:
        return
    n = max(1, min(int(workers), len(todo)))
    pool: list[_Worker] = []
    try:
        pool = [_Worker(fn) for _ in range(n)]
        for w in pool:
            w.give(*todo.pop())
        while any(w.index is not None for w in pool):
            busy = [w for w in pool if w.index is not None]
            wait_s = None
            if timeout_s is not None:
                now = time.monotonic()
                wait_s = max(0.0, min(w.deadline(timeout_s) - now for w in busy)) + 0.01
            wait([w.conn for w in busy], timeout=wait_s)  # a worker's death makes its socket readable (EOF)
            for k, w in enumerate(pool):
                if w.index is None:
                    continue
                index = w.index
                outcome: Outcome | None = None
                replace = False
                try:
                    while outcome is None and w.conn.poll():
                        got, *rest = w.conn.recv()
                        if got == "begin":
                            w.started, w.fresh = time.monotonic(), False
                            continue
                        ok, value = rest
                        elapsed = time.monotonic() - w.started
                        outcome = Outcome("ok", value, "", elapsed) if ok else Outcome("error", None, value, elapsed)
                except (EOFError, OSError):
                    outcome, replace = None, True
                elapsed = time.monotonic() - w.started
                if outcome is None and (replace or not w.alive()):
                    code = w.exitcode()
                    how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                    outcome, replace = Outcome("crashed", None, f"worker process died ({how})", elapsed), True
                if outcome is None and timeout_s is not None and time.monotonic() > w.deadline(timeout_s):
                    detail = f"no result after {timeout_s:g} s (killed)"
                    outcome, replace = Outcome("timeout", None, detail, elapsed), True
                if outcome is None:
                    continue
                w.index = None
                if replace:
                    w.kill()
                    if todo:
                        w = pool[k] = _Worker(fn)
                if todo and w.alive():
                    w.give(*todo.pop())
                yield index, outcome
    finally:
        for w in pool:
            if w.index is not None:
                w.kill()
            else:
                w.stop()


if __name__ == "__main__":  # a worker: python -m generator.run.deadlines FD
    _conn = Connection(int(sys.argv[1]))
    _worker_main(_conn, _conn.recv())
