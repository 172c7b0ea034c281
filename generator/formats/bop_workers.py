"""Shards of ``export-bop`` in parallel processes (``export_bop(workers=K)``, ``export-bop --workers K``).

``map_shards(fn, src, shards, workers, shared, *args, bar=bar)`` yields ``(shard, fn(shard, shared, *args, bar))``
for every shard: with one worker in this process, in order, ``bar`` updated by ``fn`` frame by frame; with more, in
a pool of that many spawned processes (never forked: the parent may hold tqdm's or a remote filesystem's threads),
in completion order, ``bar`` updated by a shard's frame count when it finishes. Each process opens the dataset
``src`` once and receives ``shared`` (the export's meshes) once; ``fn`` must be a module-level function (it is
pickled by name). A worker's exception is raised here; the shards not yet started are cancelled, the running ones
finish.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

__all__ = ["map_shards"]

_STATE: dict[str, Any] = {}


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass


def _init(src: Any, shared: Any) -> None:
    from generator.formats.shards import open_dataset

    _STATE["ds"] = open_dataset(src)
    _STATE["shared"] = shared


def _call(fn: Callable[..., Any], index: int, args: tuple[Any, ...]) -> Any:
    return fn(_STATE["ds"].shard(index), _STATE["shared"], *args, _NoBar())


def map_shards(fn: Callable[..., Any], src: Any, shards: list[Any], workers: int, shared: Any, *args: Any,
               bar: Any) -> Iterator[tuple[Any, Any]]:
    """Yield ``(shard, fn(shard, shared, *args, bar))`` for every shard (see the module docstring)."""
    if int(workers) <= 1 or len(shards) <= 1:
        for s in shards:
            yield s, fn(s, shared, *args, bar)
        return
    with ProcessPoolExecutor(max_workers=min(int(workers), len(shards)), mp_context=mp.get_context("spawn"),
                             initializer=_init, initargs=(src, shared)) as ex:
        pending: dict[Future[Any], Any] = {ex.submit(_call, fn, s.index, args): s for s in shards}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=lambda f: pending[f].index):
                    s = pending.pop(fut)
                    result = fut.result()
                    bar.update(s.num_frames)
                    yield s, result
        finally:
            for fut in pending:
                fut.cancel()
