"""The one ``--workers K`` mechanism of the read tools (``verify``, ``stats`` through the dataset index, BOP
``verify``): items split into contiguous chunks, each chunk handled in one of K spawned processes (never forked: the
parent may hold tqdm's or a remote file system's threads), the results joined in the items' order, so the output is
the one a single process gives. ``export-bop --workers K`` has its own pool (``bop_workers``: it yields results as
they finish and keeps per-worker state)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["map_chunks"]


def map_chunks(fn: Callable[[list[Any]], list[Any]], items: list[Any], workers: int, *, max_chunk: int = 64,
               bar: Any = None) -> list[Any]:
    """``fn(chunk)`` (picklable: a module-level function or a ``functools.partial`` of one; one result per item)
    over contiguous chunks of ``items`` in ``workers`` processes; the results in the items' order. Chunks hold
    ``len(items) // (4 * workers)`` items (1 to ``max_chunk``), so the processes stay busy to the end; ``bar`` is
    advanced by each chunk's size as it is joined."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    size = max(1, min(int(max_chunk), len(items) // (int(workers) * 4)))
    chunks = [items[i:i + size] for i in range(0, len(items), size)]
    out: list[Any] = []
    with ProcessPoolExecutor(int(workers), mp_context=mp.get_context("spawn")) as pool:
        for chunk, res in zip(chunks, pool.map(fn, chunks), strict=True):
            out += res
            if bar is not None:
                bar.update(len(chunk))
    return out
