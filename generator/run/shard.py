"""One shard: sample -> settle -> cameras -> render -> annotate -> write, and the state of a shard on disk.

A shard is a pure function of ``(config, shard_index)``: its seed is ``derive_seed(config.seed, shard_index)`` and
scene k of the shard, attempt a, uses ``make_rng(config.seed, "shard", i, "scene", k, "attempt", a)``, so any
scheduler (process pool, Ray, a Slurm array) produces the same dataset.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from generator.config import ConfigError, GeneratorConfig
from generator.core.annotate import annotate_scene
from generator.core.conventions import derive_seed, make_rng
from generator.core.scene import SceneSamplingError, place_on_floor, sample_cameras, sample_scene
from generator.core.sensor import sensor_depth
from generator.core.spec import SceneSpec
from generator.errors import UserError
from generator.formats.assetrefs import portable_scene_dict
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

# ------------------------------------------------------------------------------------------------------ shards
MAX_SCENE_ATTEMPTS = 8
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


def _settle(spec: SceneSpec, cfg: GeneratorConfig, rng: np.random.Generator) -> tuple[SceneSpec, list, dict]:
    if cfg.scene.placement == "floor":
        return place_on_floor(spec, rng), [], {}
    from generator.physics import sample_drop_poses, settle

    res = settle(sample_drop_poses(spec, rng, cfg.physics), rng, cfg.physics)
    if not res.spec.objects:
        raise SceneSamplingError("every object was dropped by physics")
    return res.spec, list(res.dropped), {"physics_s": getattr(res, "wall_time_s", 0.0)}


def render_shard(ctx: DatasetContext, index: int, renderer, *, progress=None, heartbeat=None,
                 background_writes: bool = True) -> Path:
    """Render shard ``index`` of the dataset (skipped if complete). Returns the shard folder.

    ``background_writes``: frames are encoded and written on the shard writer's thread while the next scene is
    sampled, settled and rendered (``ShardWriter(background=True)``; the same bytes); False writes each scene's
    frames before the next starts (``make bench-render`` times both).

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
    timings = {"sample_s": 0.0, "physics_s": 0.0, "render_s": 0.0, "annotate_s": 0.0, "write_s": 0.0}
    with (output_errors(f"writing shard {index}", root),
          ShardWriter(root, index, seed=seed, config_hash=cfg.hash(), format_version=cfg.output.format_version,
                      background=background_writes) as w):
        # write_s: the time this loop spends handing frames to the writer's thread and waiting for them
        for k in range(cfg.scene.scenes_per_shard):
            scene_id = index * cfg.scene.scenes_per_shard + k
            for attempt in range(MAX_SCENE_ATTEMPTS):
                rng = make_rng(cfg.seed, "shard", index, "scene", k, "attempt", attempt)
                scene_seed = derive_seed(cfg.seed, "shard", index, "scene", k, "attempt", attempt)
                try:
                    t = time.perf_counter()
                    spec = sample_scene(cfg, ctx.objects, rng, scene_id=scene_id, seed=scene_seed,
                                        textures=ctx.textures, hdris=ctx.hdris, pbr_sets=ctx.pbr_sets)
                    timings["sample_s"] += time.perf_counter() - t
                    t = time.perf_counter()
                    spec, dropped, _ = _settle(spec, cfg, rng)
                    timings["physics_s"] += time.perf_counter() - t
                    t = time.perf_counter()
                    spec = sample_cameras(spec, cfg, rng)
                    timings["sample_s"] += time.perf_counter() - t
                    t = time.perf_counter()
                    images = renderer.render(spec)
                    timings["render_s"] += time.perf_counter() - t
                    for name, v in (getattr(renderer, "last_timings", None) or {}).items():
                        # Cycles' own sync / path-tracing time and the renderer's stages, for the benchmark
                        key = f"{name}_s" if name.startswith("cycles_") else f"renderer_{name}_s"
                        if name != "total":
                            timings[key] = timings.get(key, 0.0) + float(v)
                    # Texture coordinates repeat (tiled textures have UVs beyond [0, 1]): store them wrapped, which
                    # is what a repeating texture lookup does, so the UV pass is always in [0, 1).
                    uv = images["uv"]
                    images["uv"] = np.where(images["instance"][..., None] > 0, uv - np.floor(uv), 0.0).astype(
                        np.float32)
                    t = time.perf_counter()
                    frames = annotate_scene(spec, images)
                    timings["annotate_s"] += time.perf_counter() - t
                    break
                except (ConfigError, UserError):
                    raise  # the config or an input is wrong: resampling cannot help, and must not hide it
                except (SceneSamplingError, RuntimeError, ValueError) as e:
                    w.record_skip(f"scene {scene_id} attempt {attempt}", f"{type(e).__name__}: {e}",
                                  scene_id=scene_id, attempt=attempt)
                    if attempt == MAX_SCENE_ATTEMPTS - 1:
                        raise RuntimeError(f"shard {index}: scene {scene_id} failed {MAX_SCENE_ATTEMPTS} times; "
                                           f"last error: {e}") from e
            for inst_id, reason in dropped:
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
            w.add_scene(portable_scene_dict(spec.to_dict(), root))  # paths relative to root or content hashes
            timings["write_s"] += time.perf_counter() - t
            if heartbeat:
                heartbeat()
        t = time.perf_counter()
        w.flush()
        timings["write_s"] += time.perf_counter() - t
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


