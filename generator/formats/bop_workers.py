"""Shards of ``export-bop`` in parallel processes (``export_bop(workers=K)``, ``export-bop --workers K``).

``map_shards(fn, src, shards, workers, shared, *args, bar=bar)`` yields ``(shard, fn(shard, shared, *args, bar))``
for every shard: with one worker in this process, in order, ``bar`` updated by ``fn`` frame by frame; with more, in
a pool of that many spawned processes (never forked: the parent may hold tqdm's or a remote filesystem's threads),
in completion order, ``bar`` updated by a shard's frame count when it finishes. Each process opens the dataset
``src`` once and receives ``shared`` (the export's meshes) once; ``fn`` must be a module-level function (it is
pickled by name). A worker's exception is raised here; the shards not yet started are cancelled, the running ones
finish.

``map_jobs(fn, src, ds, jobs, workers, shared, *args, bar=bar, size=size)`` is the same for work that is not one
shard each (the tars of ``bop_webdataset``): it yields ``(job, fn(ds, job, shared, *args, bar))``, ``ds`` the
opened dataset (in a worker: the worker's own), ``size(job)`` the frames a finished job adds to ``bar``.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

__all__ = ["map_jobs", "map_shards"]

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


def _call_job(fn: Callable[..., Any], job: Any, args: tuple[Any, ...]) -> Any:
    return fn(_STATE["ds"], job, _STATE["shared"], *args, _NoBar())


def map_shards(fn: Callable[..., Any], src: Any, shards: list[Any], workers: int, shared: Any, *args: Any,
               bar: Any) -> Iterator[tuple[Any, Any]]:
    """Yield ``(shard, fn(shard, shared, *args, bar))`` for every shard (see the module docstring)."""
    local = lambda s: fn(s, shared, *args, bar)  # noqa: E731
    yield from _run(shards, workers, src, shared, local, lambda s: (_call, fn, s.index, args),
                    lambda s: s.num_frames, bar)


def map_jobs(fn: Callable[..., Any], src: Any, ds: Any, jobs: list[Any], workers: int, shared: Any, *args: Any,
             bar: Any, size: Callable[[Any], int]) -> Iterator[tuple[Any, Any]]:
    """Yield ``(job, fn(ds, job, shared, *args, bar))`` for every job (see the module docstring)."""
    local = lambda j: fn(ds, j, shared, *args, bar)  # noqa: E731
    yield from _run(jobs, workers, src, shared, local, lambda j: (_call_job, fn, j, args), size, bar)


def _run(items: list[Any], workers: int, src: Any, shared: Any, local: Callable[[Any], Any],
         remote: Callable[[Any], tuple[Any, ...]], size: Callable[[Any], int], bar: Any) -> Iterator[tuple[Any, Any]]:
    if int(workers) <= 1 or len(items) <= 1:
        for it in items:
            yield it, local(it)
        return
    with ProcessPoolExecutor(max_workers=min(int(workers), len(items)), mp_context=mp.get_context("spawn"),
                             initializer=_init, initargs=(src, shared)) as ex:
        pending: dict[Future[Any], tuple[int, Any]] = {ex.submit(*remote(it)): (k, it) for k, it in enumerate(items)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=lambda f: pending[f][0]):
                    _, it = pending.pop(fut)
                    result = fut.result()
                    bar.update(size(it))
                    yield it, result
        finally:
            for fut in pending:
                fut.cancel()
