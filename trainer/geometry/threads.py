"""Torch CPU threads for the pose solver: how many of this process's CPUs are free right now (``free_cpu_threads``),
and a block run with a given count (``torch_threads``: an int, ``"auto"`` or None)."""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator

import torch

__all__ = ["free_cpu_threads", "torch_threads"]


def free_cpu_threads() -> int:
    """How many of this process's CPUs are free right now: a thread count for ``torch.set_num_threads``.

    ``len(os.sched_getaffinity(0))`` CPUs may run this process; the tasks runnable right now, other than the reader
    itself (the numerator of the 4th field of ``/proc/loadavg``, the largest of three reads), are taken to occupy
    their share of them (scaled by ``affinity / os.cpu_count()`` when the count is machine-wide). Where
    ``/proc/loadavg`` is missing, the 1-minute ``os.getloadavg()`` stands in (it lags: it still counts this
    process's own recent work, so it errs towards fewer threads). At least 1.

    Why: torch's default of one intra-op thread per core oversubscribes a machine where another job already runs;
    measured on 2 cores with one CPU-bound neighbour, the batched RANSAC ran ~20x slower with 2 threads than idle
    (issue 16), and only ~2x slower with 1.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    total = max(cpus, os.cpu_count() or cpus)
    try:
        busy = 0.0
        for _ in range(3):
            with open("/proc/loadavg", encoding="ascii") as f:
                running = int(f.read().split()[3].split("/")[0])
            busy = max(busy, float(running - 1))
    except (OSError, ValueError, IndexError):
        try:
            busy = os.getloadavg()[0]
        except (AttributeError, OSError):
            busy = 0.0
    others = busy * cpus / total
    return max(1, min(cpus, cpus - int(math.floor(others + 0.5))))


@contextlib.contextmanager
def torch_threads(threads: int | str | None) -> Iterator[int]:
    """Run a block with ``torch.set_num_threads(threads)`` and restore the previous count afterwards.

    ``threads``: a positive int, ``"auto"`` (``free_cpu_threads()``) or None (leave torch's setting alone). Yields
    the count in effect.
    """
    prev = torch.get_num_threads()
    if threads is None:
        yield prev
        return
    if threads == "auto":
        n = free_cpu_threads()
    elif isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1:
        n = threads
    else:
        raise ValueError(f"threads must be a positive int, 'auto' or None, got {threads!r}")
    if n != prev:
        torch.set_num_threads(n)
    try:
        yield n
    finally:
        if n != prev:
            torch.set_num_threads(prev)
