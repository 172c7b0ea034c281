"""Writes that run on threads of their own, collected in order, with a bounded backlog (``ShardWriter``)."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

__all__ = ["BackgroundWrites"]


class BackgroundWrites:
    """Calls ``fn(*args)`` on ``threads`` worker threads (one: one after another) while the caller goes on; the
    calls must be independent of each other (``ShardWriter``'s: one frame file each).

    At most ``max_pending`` calls wait: ``submit`` first waits for the oldest (memory stays bounded). Calls are
    collected in submission order: a call that raised re-raises its exception in the next ``submit`` or ``flush``;
    ``close`` cancels what has not started and returns once nothing runs any more. ``busy_s``: the seconds the
    threads spent in the calls, summed.
    """

    def __init__(self, name: str, max_pending: int = 8, threads: int = 1) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.max_pending = int(max_pending)
        self._pool: ThreadPoolExecutor | None = ThreadPoolExecutor(int(threads), thread_name_prefix=name)
        self._pending: deque[Future] = deque()
        self.busy_s = 0.0
        self._lock = threading.Lock()

    def _timed(self, fn: Callable[..., Any], *args: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*args)
        finally:
            with self._lock:
                self.busy_s += time.perf_counter() - t

    def __len__(self) -> int:
        """Calls submitted and not yet collected."""
        return len(self._pending)

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        if self._pool is None:
            raise RuntimeError("BackgroundWrites: closed")
        self._reap(keep=self.max_pending - 1)
        self._pending.append(self._pool.submit(self._timed, fn, *args))

    def flush(self) -> None:
        """Wait for every call submitted so far (raises the first failure)."""
        self._reap(keep=0)

    def _reap(self, keep: int) -> None:
        while self._pending and (self._pending[0].done() or len(self._pending) > keep):
            self._pending.popleft().result()  # waits for the oldest, re-raises its failure

    def close(self) -> None:
        if self._pool is not None:
            for fut in self._pending:
                fut.cancel()
            self._pool.shutdown(wait=True)
            self._pending.clear()
            self._pool = None
