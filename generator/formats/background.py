"""Writes that run on a thread of their own, in order, with bounded backlog (``ShardWriter(background=True)``)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

__all__ = ["BackgroundWrites"]


class BackgroundWrites:
    """Calls ``fn(*args)`` one after another on one worker thread while the caller goes on.

    At most ``max_pending`` calls wait: ``submit`` first waits for the oldest (memory stays bounded). A call that
    raised re-raises its exception in the next ``submit`` or ``flush``; ``close`` cancels what has not started and
    returns once nothing runs any more.
    """

    def __init__(self, name: str, max_pending: int = 8) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.max_pending = int(max_pending)
        self._pool: ThreadPoolExecutor | None = ThreadPoolExecutor(1, thread_name_prefix=name)
        self._pending: deque[Future] = deque()
        self.busy_s = 0.0  # seconds the worker thread spent in the calls

    def _timed(self, fn: Callable[..., Any], *args: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*args)
        finally:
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
