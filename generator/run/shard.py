"""One shard: sample -> settle -> cameras -> render -> annotate -> write, and the state of a shard on disk.

A shard is a pure function of ``(config, shard_index)``: its seed is ``derive_seed(config.seed, shard_index)`` and
scene k of the shard, attempt a, uses ``make_rng(config.seed, "shard", i, "scene", k, "attempt", a)``, so any
scheduler (process pool, Ray, a Slurm array) produces the same dataset.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from generator.config import ConfigError
from generator.core.annotate import annotate_scene
from generator.core.conventions import derive_seed
from generator.core.scene import SceneSamplingError
from generator.core.sensor import sensor_depth
from generator.core.spec import SceneSpec
from generator.errors import UserError
from generator.formats.shards import (
    DATASET_FILE,
    MANIFEST_FILE,
    SHARDS_DIR,
    STALE_PREFIX,
    ShardFormatError,
    ShardWriter,
    check_inside,
    check_manifest,
    read_dataset_info,
    read_json,
    shard_name,
)
from generator.run.dataset import DatasetConfigMismatchError, DatasetContext, output_errors
from generator.run.prefetch import MAX_SCENE_ATTEMPTS, ScenePrefetcher, plan_scene

# ------------------------------------------------------------------------------------------------------ shards
# dataset.json's config hash by (inode, size, mtime): resume checks it once per shard, and a big object table takes a
# while to parse. A replaced file (new inode) or any edit that changes size or mtime is read again.
_HASH_CACHE: dict[Path, tuple[tuple[int, int, int], str]] = {}


def _dataset_config_hash(root: Path) -> str:
    """``config_hash`` of ``root/dataset.json`` (checked), cached while the file is unchanged."""
    dpath = Path(root).resolve() / DATASET_FILE
    try:
        st = dpath.stat()
    except FileNotFoundError as e:
        raise ShardFormatError(f"{dpath}: missing (a shard folder exists without its dataset.json)") from e
    key = (st.st_ino, st.st_size, st.st_mtime_ns)
    hit = _HASH_CACHE.get(dpath)
    if hit is None or hit[0] != key:
        hit = (key, read_dataset_info(dpath.parent)["config_hash"])
        _HASH_CACHE[dpath] = hit
    return hit[1]


def shard_state(root: Path, index: int) -> str:
    """``"complete"``, ``"missing"`` (no manifest) or ``"torn"`` for shard ``index`` of the dataset at ``root``.

    A shard is complete when its manifest parses and every file it lists has the listed size. A manifest that does
    not parse, or lists a missing or resized file (a write torn by a power loss, or a damaged copy), is ``"torn"``:
    rendered again. A manifest of another config than ``dataset.json`` (or of a schema this code does not know, or a
    shard folder that links out of the dataset) is refused: ``DatasetConfigMismatchError`` / ``ShardFormatError``.
    """
    root = Path(root)
    d = root / SHARDS_DIR / shard_name(index)
    if not (d / MANIFEST_FILE).exists():
        return "missing"
    check_inside(root, d)
    try:
        raw = read_json(d / MANIFEST_FILE)
    except ShardFormatError:
        return "torn"
    m = check_manifest(raw, d)
    dataset_hash = _dataset_config_hash(root)
    if m["config_hash"] != dataset_hash:
        raise DatasetConfigMismatchError(
            f"{d}: shard {index} was rendered with config {m['config_hash'][:12] or '(none)'}, but "
            f"{root / DATASET_FILE} has config {dataset_hash[:12]}: a dataset never mixes configs (move the shard out, "
            "or render into a new --out folder)"
        )
    for e in m["files"]:
        try:
            if (d / e["path"]).stat().st_size != e["size"]:
                return "torn"
        except OSError:
            return "torn"
    return "complete"


def is_complete(root: Path, index: int) -> bool:
    """Shard ``index`` is complete (see ``shard_state``); raises for a shard of another config."""
    return shard_state(root, index) == "complete"


def _set_aside(shard_dir: Path) -> Path:
    """Move a torn shard folder out of the way (``shards/.stale-shard-NNNNNN-<hex>``), keeping its files."""
    import secrets

    dst = shard_dir.with_name(f"{STALE_PREFIX}{shard_dir.name}-{secrets.token_hex(3)}")
    shard_dir.rename(dst)
    return dst


def render_shard(ctx: DatasetContext, index: int, renderer, *, progress=None, heartbeat=None,
                 background_writes: bool = True, prefetch: bool | None = None) -> Path:
    """Render shard ``index`` of the dataset (skipped if complete). Returns the shard folder.

    ``background_writes``: frames are encoded and written on the shard writer's thread while the next scene is
    sampled, settled and rendered (``ShardWriter(background=True)``, ``writer_threads()`` threads: the frames of the
    last scene, which nothing hides, are encoded side by side; the same bytes); False writes each scene's
    frames before the next starts. ``prefetch``: scene k+1 is sampled, settled and given its cameras in a helper
    process while scene k renders (``generator.run.prefetch``; the same bytes); None (default) does it where it
    pays, with physics placement and more than one scene per shard; False plans each scene in this process right
    before it renders (``make bench-render`` times both ways).

    The manifest's ``timings`` (seconds, summed over the shard's scenes): ``sample_s`` / ``physics_s`` wherever they
    ran, ``prefetched_s`` the part of them the helper did, ``prefetch_wait_s`` this process waiting for the helper,
    ``render_s`` the renderer's calls (``renderer_*_s`` its stages, ``cycles_*_s`` Cycles' own sync and path
    tracing), ``annotate_s``, ``write_s`` this process handing frames to the writer and waiting for it,
    ``writer_busy_s`` the writer's thread encoding and writing (with ``background_writes``).

    ``progress`` (optional) is called with the number of frames just written, for progress bars; ``heartbeat``
    (optional) after every scene, to keep a claim alive (``generator.run.executors``).
    """
    root, cfg = ctx.root, ctx.config
    state = shard_state(root, index)
    if state == "complete":
        return root / SHARDS_DIR / shard_name(index)
    if state == "torn":
        with output_errors(f"setting torn shard {index} aside", root):
            _set_aside(root / SHARDS_DIR / shard_name(index))
    seed = derive_seed(cfg.seed, index)
    S = cfg.scene.scenes_per_shard
    if prefetch is None:
        prefetch = cfg.scene.placement == "physics" and S > 1
    timings = dict.fromkeys(("sample_s", "physics_s", "prefetched_s", "prefetch_wait_s", "render_s", "annotate_s",
                             "write_s"), 0.0)
    with (output_errors(f"writing shard {index}", root),
          ShardWriter(root, index, seed=seed, config_hash=cfg.hash(), format_version=cfg.output.format_version,
                      background=background_writes, threads=writer_threads()) as w,
          ScenePrefetcher(ctx, index, enabled=prefetch) as plans):
        plans.request(1)  # the helper starts and plans scene 1 while this process plans and renders scene 0
        for k in range(S):
            scene_id = index * S + k
            plan = plans.take(k)
            plans.request(k + 1)
            while True:
                for name, v in plan.timings.items():
                    timings[name] += v
                    timings["prefetched_s"] += v if plan.helper else 0.0
                for what, reason, extra in plan.skips:
                    w.record_skip(what, reason, **extra)
                try:
                    images, frames = _render_scene(renderer, plan.spec, timings)
                    break
                except (ConfigError, UserError):
                    raise  # the config or an input is wrong: resampling cannot help, and must not hide it
                except (SceneSamplingError, RuntimeError, ValueError) as e:
                    w.record_skip(f"scene {scene_id} attempt {plan.attempt}", f"{type(e).__name__}: {e}",
                                  scene_id=scene_id, attempt=plan.attempt)
                    if plan.attempt == MAX_SCENE_ATTEMPTS - 1:
                        raise RuntimeError(f"shard {index}: scene {scene_id} failed {MAX_SCENE_ATTEMPTS} times; "
                                           f"last error: {e}") from e
                    plan = plan_scene(ctx, index, k, plan.attempt + 1)  # the next attempt, here
            for inst_id, reason in plan.dropped:
                w.record_skip(f"scene {scene_id} instance {inst_id}", str(reason), scene_id=scene_id)
            t = time.perf_counter()
            for v, fr in enumerate(frames):
                stored = ("rgb", "depth", "instance", "uv", "normal") if cfg.output.normals else (
                    "rgb", "depth", "instance", "uv")
                imgs = {key: images[key][v] for key in stored if key in images}
                if cfg.sensor.model != "none":  # the simulated sensor's depth beside the exact one (core.sensor)
                    imgs["depth_sensor"] = sensor_depth(cfg, imgs, fr.K, index, k, v)
                w.add_frame(imgs, fr)
                if progress:
                    progress(1)
            w.add_scene(plan.record)  # paths relative to root or content hashes
            timings["write_s"] += time.perf_counter() - t
            if heartbeat:
                heartbeat()
        t = time.perf_counter()
        w.flush()
        timings["write_s"] += time.perf_counter() - t
        timings["prefetch_wait_s"] = plans.wait_s
        if background_writes:
            timings["writer_busy_s"] = w.background_busy_s
        software = {}
        if hasattr(renderer, "versions"):
            software.update(renderer.versions())
        if cfg.scene.placement == "physics":
            try:
                import pybullet

                software["pybullet"] = str(pybullet.getAPIVersion())
            except ImportError:
                pass
        return w.finalize(software=software, timings={k: round(v, 4) for k, v in timings.items()})


def writer_threads() -> int:
    """Threads that encode a shard's frames: the usable CPUs (affinity / cgroup cpuset), at most 4."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(4, cpus))


def _render_scene(renderer, spec: SceneSpec, timings: dict[str, float]) -> tuple[dict[str, np.ndarray], list]:
    """Render every view of ``spec`` and annotate them: (images, frame annotations); adds to ``timings``."""
    t = time.perf_counter()
    images = renderer.render(spec)
    timings["render_s"] += time.perf_counter() - t
    for name, v in (getattr(renderer, "last_timings", None) or {}).items():
        # Cycles' own sync / path-tracing time and the renderer's stages, for the benchmark
        key = f"{name}_s" if name.startswith("cycles_") else f"renderer_{name}_s"
        if name != "total":
            timings[key] = timings.get(key, 0.0) + float(v)
    # Texture coordinates repeat (tiled textures have UVs beyond [0, 1]): store them wrapped, which is what a
    # repeating texture lookup does, so the UV pass is always in [0, 1).
    uv = images["uv"]
    images["uv"] = np.where(images["instance"][..., None] > 0, uv - np.floor(uv), 0.0).astype(np.float32)
    t = time.perf_counter()
    frames = annotate_scene(spec, images)
    timings["annotate_s"] += time.perf_counter() - t
    return images, frames


