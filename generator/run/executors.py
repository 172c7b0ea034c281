"""Executors: where shards run. One shard per task; a shard is a pure function of ``(config, index)``.

* ``local`` — a pool of spawned worker processes, **one process per shard**: a crash, a hang (per-shard timeout,
  then SIGKILL) or Blender's memory growth is confined to one shard's process and ends with it; failed shards are
  retried. ``gpus=["0", "1"]`` (``render --gpus 0,1``): one worker slot per listed GPU, each worker started with
  ``CUDA_VISIBLE_DEVICES`` set to its slot's entry (list a GPU twice for two workers on it).
* ``ray`` — one Ray task per shard (``--ray-address auto`` joins a cluster), with the same timeouts and retries.
* array jobs — ``python -m generator render-shard --index I`` (Slurm, Kubernetes Indexed Jobs): no executor at all.

Every path goes through ``generator.run.claims.claim_and_render``: a shard is rendered only by the worker holding its
claim (the claims' rules are in that module). Executors never choose a renderer: the caller passes
``make_renderer(cfg) -> Renderer`` (picklable, e.g. a module-level function: it is sent to spawned workers and Ray
tasks), so this layer never imports Blender; ``generator.cli.make_renderer`` is the command line's choice.

Publication is atomic anyway (see ``generator.formats.shards``), so even two workers racing past the claim could never
both publish a shard.
"""

from __future__ import annotations

import os
import queue
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from generator.config import GeneratorConfig, config_from_dict
from generator.core.spec import RendererFactory
from generator.errors import OutputError, UsageError
from generator.run.claims import DEFAULT_CLAIM_TTL_S, ShardClaim, claim_and_render, clean_stale_tmp
from generator.run.dataset import open_or_create_dataset, record_num_shards
from generator.run.shard import is_complete


# ------------------------------------------------------------------------------------------------------ summary
@dataclass
class RunSummary:
    done: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)  # already complete
    busy: list[int] = field(default_factory=list)  # claimed by another live worker
    failed: list[tuple[int, str]] = field(default_factory=list)
    attempts: dict[int, int] = field(default_factory=dict)

    def line(self) -> str:
        return (f"{len(self.done)} rendered, {len(self.skipped)} already complete, {len(self.busy)} being rendered "
                f"by another worker, {len(self.failed)} failed")


# ------------------------------------------------------------------------------------------------ local executor
def parse_gpus(text: str, workers: int = 1) -> list[str]:
    """``render --gpus 0,1`` -> ``["0", "1"]``: one worker per entry (a CUDA index, ``GPU-<uuid>`` or ``MIG-<uuid>``;
    an entry twice: two workers on that GPU). ``workers`` is ``--workers``: it must be left at 1."""
    gpus = [g.strip() for g in str(text).split(",")]
    if not gpus or any(not g or not all(c.isalnum() or c in "-_:" for c in g) for g in gpus):
        raise UsageError(f"--gpus {text!r}: a comma-separated list of GPU ids, e.g. 0,1 (0,0,1,1: two workers per GPU)")
    if workers != 1:
        raise UsageError(f"--gpus sets the workers (one per listed GPU: {len(gpus)}); leave --workers out")
    return gpus


def _shard_process(root: str, cfg_dict: dict[str, Any], index: int, q: Any, ttl_s: float,
                   make_renderer: RendererFactory, gpu: str | None = None) -> None:
    """Body of one worker process: render one shard, report frames and the outcome on ``q``. When the parent
    (``run_local``) dies -- killed with SIGKILL, so it could not stop its workers -- the worker stops before its next
    scene and releases its claim (``claim_and_render``'s ``parent_pid``): no orphan keeps rendering. ``gpu``: this
    worker's ``CUDA_VISIBLE_DEVICES``, set before the renderer (and so CUDA) starts."""
    parent = os.getppid()
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    try:
        cfg = config_from_dict(cfg_dict)
        ctx = open_or_create_dataset(root, cfg, progress=False)
        renderer = make_renderer(cfg)
        try:
            status = claim_and_render(ctx, index, renderer, progress=lambda n: q.put(("frames", index, n)),
                                      ttl_s=ttl_s, watchdog_s=cfg.render.scene_timeout_s, parent_pid=parent)
        finally:
            renderer.close()
        if status == "orphaned":
            return  # nobody reads the queue any more
        q.put((status, index, ""))
    except BaseException as e:  # report everything, including KeyboardInterrupt, then die
        q.put(("failed", index, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}"))


def run_local(
    root: Path,
    cfg,
    indices: list[int],
    *,
    workers: int = 1,
    timeout_s: float | None = None,
    retries: int = 1,
    progress: bool = True,
    claim_ttl_s: float = DEFAULT_CLAIM_TTL_S,
    make_renderer: RendererFactory,
    gpus: list[str] | None = None,
) -> RunSummary:
    """Render ``indices`` with up to ``workers`` spawned processes, one per shard, with timeout and retries.
    ``gpus``: one worker per entry (``workers`` is then ``len(gpus)``), with ``CUDA_VISIBLE_DEVICES`` = its entry."""
    import multiprocessing as mp

    from generator.progress import tqdm  # a bar on a terminal, else periodic lines


    summary = RunSummary()
    todo = []
    for i in indices:
        (summary.skipped if is_complete(root, i) else todo).append(i)
    fps = cfg.scene.scenes_per_shard * cfg.scene.views_per_scene
    bar = tqdm(total=len(todo) * fps, unit="frame", desc=f"render {len(todo)} shard(s)", file=sys.stderr,
               disable=not progress or not todo, smoothing=0.05)
    ctx = mp.get_context("spawn")  # never fork: Blender/OpenMP state must not be shared
    q = ctx.Queue()
    pending = list(todo)
    running: dict[int, tuple[Any, float]] = {}
    slots = list(gpus) if gpus else [None] * max(1, workers)  # a GPU per worker slot, or none
    slot_of: dict[int, int] = {}
    frames_done: dict[int, int] = {}
    cfg_dict = cfg.to_dict()

    def finish(i: int, status: str, msg: str) -> None:
        proc, _ = running.pop(i)
        slot_of.pop(i, None)
        proc.join(timeout=30)
        if status in ("done", "complete"):
            (summary.done if status == "done" else summary.skipped).append(i)
            bar.update(fps - frames_done.get(i, 0))
        elif status == "busy":
            summary.busy.append(i)
            bar.update(fps - frames_done.get(i, 0))
        else:
            summary.attempts[i] = summary.attempts.get(i, 0) + 1
            bar.update(-frames_done.get(i, 0))
            frames_done[i] = 0
            if summary.attempts[i] <= retries:
                bar.write(f"shard {i}: attempt {summary.attempts[i]} failed ({msg.splitlines()[0] if msg else ''}); "
                          "retrying")
                pending.append(i)
            else:
                summary.failed.append((i, msg))

    try:
        while pending or running:
            while pending and len(running) < len(slots):
                i = pending.pop(0)
                slot_of[i] = slot = min(set(range(len(slots))) - set(slot_of.values()))
                p = ctx.Process(target=_shard_process, args=(str(root), cfg_dict, i, q, claim_ttl_s, make_renderer,
                                                             slots[slot]), daemon=True)
                p.start()
                running[i] = (p, time.monotonic())
            try:
                kind, i, payload = q.get(timeout=0.5)
                if kind == "frames":
                    frames_done[i] = frames_done.get(i, 0) + payload
                    bar.update(payload)
                elif i in running:
                    finish(i, kind, payload)
            except queue.Empty:
                pass
            now = time.monotonic()
            for i, (p, t0) in list(running.items()):
                if timeout_s is not None and now - t0 > timeout_s:
                    p.kill()
                    finish(i, "failed", f"timeout: shard took longer than {timeout_s:.0f} s (worker killed)")
                elif not p.is_alive() and q.empty():
                    time.sleep(0.2)  # its last message may still be in flight
                    if q.empty() and i in running:
                        finish(i, "failed", f"worker process died (exit code {p.exitcode})")
    finally:
        for p, _ in running.values():
            p.kill()
        bar.close()
    return summary


def run_inprocess(root: Path, cfg, indices: list[int], *, progress: bool = True,
                  claim_ttl_s: float = DEFAULT_CLAIM_TTL_S, make_renderer: RendererFactory) -> RunSummary:
    """Render in this process (``--workers 0``): simplest to debug, no isolation, no timeout."""
    from generator.progress import tqdm  # a bar on a terminal, else periodic lines


    summary = RunSummary()
    ctx = open_or_create_dataset(root, cfg, progress=progress)
    fps = cfg.scene.scenes_per_shard * cfg.scene.views_per_scene
    bar = tqdm(total=len(indices) * fps, unit="frame", file=sys.stderr, disable=not progress)
    renderer = make_renderer(cfg)
    try:
        for i in indices:
            try:
                st = claim_and_render(ctx, i, renderer, progress=bar.update, ttl_s=claim_ttl_s)
            except Exception as e:
                summary.failed.append((i, f"{type(e).__name__}: {e}"))
                continue
            {"done": summary.done, "complete": summary.skipped, "busy": summary.busy}[st].append(i)
            if st != "done":
                bar.update(fps)
    finally:
        renderer.close()
        bar.close()
    return summary


# -------------------------------------------------------------------------------------------------- ray executor
def _ray_task(root: str, cfg_dict: dict[str, Any], index: int, ttl_s: float,
              make_renderer: RendererFactory) -> tuple[str, int, str]:

    cfg = config_from_dict(cfg_dict)
    ctx = open_or_create_dataset(root, cfg, progress=False)
    renderer = make_renderer(cfg)
    try:
        status = claim_and_render(ctx, index, renderer, ttl_s=ttl_s, watchdog_s=cfg.render.scene_timeout_s)
        return status, index, socket.gethostname()
    finally:
        renderer.close()


def run_ray(root: Path, cfg, indices: list[int], *, address: str | None = None, timeout_s: float | None = None,
            retries: int = 1, progress: bool = True, num_cpus_per_task: float = 1.0,
            claim_ttl_s: float = DEFAULT_CLAIM_TTL_S, make_renderer: RendererFactory) -> RunSummary:
    """One Ray task per shard. ``address=None`` starts a local Ray instance; ``"auto"`` joins a running cluster.

    Every node must see the dataset folder at the same path (a shared file system), as with any array job.
    """
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--executor ray needs Ray: pip install 'ray[default]'") from e
    from generator.progress import tqdm  # a bar on a terminal, else periodic lines


    summary = RunSummary()
    todo = []
    for i in indices:
        (summary.skipped if is_complete(root, i) else todo).append(i)
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    task = ray.remote(num_cpus=num_cpus_per_task, max_retries=0)(_ray_task)
    bar = tqdm(total=len(todo), unit="shard", desc="ray", file=sys.stderr, disable=not progress or not todo)
    cfg_dict = cfg.to_dict()
    refs: dict[Any, tuple[int, float]] = {}

    def submit(i: int) -> None:
        refs[task.remote(str(root), cfg_dict, i, claim_ttl_s, make_renderer)] = (i, time.monotonic())

    try:
        for i in todo:
            submit(i)
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            for ref in ready:
                i, _ = refs.pop(ref)
                try:
                    status, _, _host = ray.get(ref)
                    {"done": summary.done, "complete": summary.skipped, "busy": summary.busy}[status].append(i)
                    bar.update(1)
                except Exception as e:  # RayTaskError wraps the worker's exception; WorkerCrashedError on death
                    _retry_or_fail(summary, i, f"{type(e).__name__}: {e}", retries, submit, bar)
            now = time.monotonic()
            for ref, (i, t0) in list(refs.items()):
                if timeout_s is not None and now - t0 > timeout_s:
                    ray.cancel(ref, force=True)
                    refs.pop(ref)
                    _retry_or_fail(summary, i, f"timeout after {timeout_s:.0f} s (task cancelled)", retries, submit,
                                   bar)
    finally:
        bar.close()
        if started_here:
            ray.shutdown()
    return summary


def _retry_or_fail(summary: RunSummary, i: int, msg: str, retries: int, submit, bar) -> None:
    summary.attempts[i] = summary.attempts.get(i, 0) + 1
    if summary.attempts[i] <= retries:
        bar.write(f"shard {i}: attempt {summary.attempts[i]} failed ({msg.splitlines()[0]}); retrying")
        submit(i)
    else:
        summary.failed.append((i, msg))
        bar.update(1)

# ------------------------------------------------------------------------------------------------------ driver
def wait_for_busy(root: Path, summary: RunSummary, wait_s: float, rerender, *, progress: bool = True,
                  poll_s: float = 1.0) -> RunSummary:
    """Shards of ``summary.busy`` (held by another live worker) are waited for, up to ``wait_s`` seconds: one that
    becomes complete moves to ``skipped``, one whose claim is released or goes stale (its worker died) is rendered
    by ``rerender(indices) -> RunSummary``. What is still held at the deadline stays in ``busy``."""
    deadline = time.monotonic() + wait_s
    told = False
    while summary.busy and time.monotonic() < deadline:
        if progress and not told:
            print(f"waiting up to {wait_s:g} s for shard(s) {sorted(summary.busy)[:10]} that another worker is "
                  "rendering (render --wait)", file=sys.stderr)
            told = True
        time.sleep(max(0.0, min(poll_s, deadline - time.monotonic())))
        held, free = [], []
        for i in summary.busy:
            if is_complete(root, i):
                summary.skipped.append(i)
            elif ShardClaim.is_held(root, i):
                held.append(i)
            else:
                free.append(i)
        summary.busy = held
        if free:
            sub = rerender(free)
            summary.done += sub.done
            summary.skipped += sub.skipped
            summary.busy += sub.busy
            summary.failed += sub.failed
            for i, n in sub.attempts.items():
                summary.attempts[i] = summary.attempts.get(i, 0) + n
    return summary


def render_dataset(root: str | Path, cfg: GeneratorConfig, shards: int, *, make_renderer: RendererFactory,
                   workers: int = 1, progress: bool = True, start: int = 0, executor: str = "local",
                   timeout_s: float | None = None, retries: int = 1, ray_address: str | None = None,
                   wait_s: float = 0.0, gpus: list[str] | None = None) -> RunSummary:
    """Render shards ``start .. start+shards-1`` that are not complete yet, each with a renderer from
    ``make_renderer(cfg)``; returns a ``RunSummary``.

    The dataset folder (object table, canonical meshes) is prepared here once, before any worker starts.
    ``workers == 0`` renders in this process; otherwise each shard runs in its own spawned process (``local``) or
    Ray task (``ray``), with ``timeout_s`` per shard and ``retries`` further attempts. Shards another live worker
    holds are waited for up to ``wait_s`` seconds (``wait_for_busy``); those still held after it are ``busy``.
    ``gpus`` (local executor, ``workers`` > 0): one worker per listed GPU (``run_local``).
    """
    if gpus and (executor != "local" or workers <= 0):
        raise UsageError("--gpus: one worker process per listed GPU is the local executor's (--executor local, "
                         "not --workers 0); under Ray or an array job set CUDA_VISIBLE_DEVICES per task")

    root = Path(root)
    open_or_create_dataset(root, cfg, progress=progress)
    try:  # what `verify` checks against: no shard goes missing unnoticed
        record_num_shards(root, start + shards)
    except OutputError as e:  # a full disk: the shards' own writes will say so; the next run records it
        print(f"note: {e}", file=sys.stderr)
    clean_stale_tmp(root)
    indices = list(range(start, start + shards))

    def run(indices: list[int]) -> RunSummary:
        if executor == "ray":
            return run_ray(root, cfg, indices, address=ray_address, timeout_s=timeout_s, retries=retries,
                           progress=progress, make_renderer=make_renderer)
        if workers <= 0:
            return run_inprocess(root, cfg, indices, progress=progress, make_renderer=make_renderer)
        return run_local(root, cfg, indices, workers=workers, timeout_s=timeout_s, retries=retries,
                         progress=progress, make_renderer=make_renderer, gpus=gpus)

    summary = run(indices)
    summary = wait_for_busy(root, summary, wait_s, run, progress=progress) if wait_s > 0 else summary
    from generator.tools.index import update_index_after_render

    update_index_after_render(root)  # index.npz: the shards as this run leaves them (readers rebuild a stale one)
    return summary
