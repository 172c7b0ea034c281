"""The shard writer: one shard's frames, annotations and manifest into a temporary folder, published atomically
(``ShardWriter``; ``generator.formats.shards`` re-exports it, and documents the format)."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.annotations import FrameAnnotation, ShardAnnotations
from generator.formats.background import BackgroundWrites
from generator.formats.dataset_info import read_dataset_info
from generator.formats.files import _sha256_fsync, atomic_write_json, fsync_dir, software_versions
from generator.formats.frames_v2 import write_frame
from generator.formats.layout import (
    ANNOTATIONS_FILE,
    DATASET_FILE,
    FRAMES_DIR,
    MANIFEST_FILE,
    SCENES_FILE,
    SCHEMA_VERSION,
    SHARD_SCHEMA,
    SHARD_SCHEMA_VERSION,
    SHARD_SCHEMA_VERSIONS_READ,
    SHARDS_DIR,
    STALE_PREFIX,
    TMP_PREFIX,
    ShardFormatError,
    frame_file,
    shard_name,
)

__all__ = ["ShardWriter"]


# ------------------------------------------------------------------------------------------------------- writer
class ShardWriter:
    """Writes one shard into a temporary folder and publishes it atomically.

    Use as a context manager; an exception inside the block removes the temporary folder::

        with ShardWriter(dataset_dir, index, seed=seed) as w:
            w.add_frame(images, annotation)
            w.finalize(software=..., timings=...)

    ``background=True`` encodes and writes the frame files on ``threads`` threads of its own while the caller
    goes on (the renderer builds and settles the next scene meanwhile: libwebp and OpenEXR release the GIL). At most
    ``max_pending`` frames wait (memory stays bounded; ``add_frame`` then waits for the oldest); a write that failed
    raises in the next ``add_frame`` or in ``finalize``, which waits for every write before anything is checksummed.
    The files are byte for byte those of a foreground writer.
    """

    def __init__(self, dataset_dir: str | Path, shard_index: int, *, seed: int, config_hash: str | None = None,
                 format_version: int = SHARD_SCHEMA_VERSION, background: bool = False,
                 max_pending: int = 8, threads: int = 1) -> None:
        if format_version not in SHARD_SCHEMA_VERSIONS_READ:
            raise ValueError(f"ShardWriter: unknown shard format version {format_version!r} "
                             f"(known: {SHARD_SCHEMA_VERSIONS_READ})")
        # (before any folder exists: a bad max_pending leaves nothing behind)
        self._bg = BackgroundWrites(f"shard-{shard_index}-writer", max_pending, threads) if background else None
        self.format_version = int(format_version)
        self.dataset_dir = Path(dataset_dir)
        self.shard_index = int(shard_index)
        self.seed = int(seed)
        # The shard belongs to the dataset's config: by default the one in dataset.json; checked again at publication.
        self.config_hash = read_dataset_info(self.dataset_dir)["config_hash"] if config_hash is None else config_hash
        shards = self.dataset_dir / SHARDS_DIR
        shards.mkdir(parents=True, exist_ok=True)
        self.final_dir = shards / shard_name(shard_index)
        # Name: .tmp-shard-<index>-<pid>-<random>-<host>: the host and pid let a later run on the same host tell
        # a dead writer's leftovers from a live writer's work in progress (see pipeline.clean_stale_tmp).
        host = "".join(c if c.isalnum() or c in "._" else "_" for c in socket.gethostname())[:64]
        self.tmp_dir = shards / f"{TMP_PREFIX}{shard_index:06d}-{os.getpid()}-{secrets.token_hex(4)}-{host}"
        (self.tmp_dir / FRAMES_DIR).mkdir(parents=True)
        self._frames: list[FrameAnnotation] = []
        self._scenes: list[dict[str, Any]] = []
        self._skipped: list[dict[str, Any]] = []
        self._t0 = time.time()
        self._done = False
        self._size: tuple[int, int] | None = None

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._done:
            self.abort()

    @property
    def num_frames(self) -> int:
        return len(self._frames)

    def add_frame(self, images: dict[str, np.ndarray], annotation: FrameAnnotation) -> int:
        """Write one frame's images now (so memory stays flat) and keep its annotation. Returns its index."""
        f = len(self._frames)
        size = tuple(int(v) for v in np.asarray(images["depth"]).shape[:2])
        if self._size is None:
            self._size = size
        elif size != self._size:
            raise ValueError(f"shard {self.shard_index}: frame {f} is {size}, earlier frames are {self._size}")
        path = self.tmp_dir / frame_file(f, self.format_version)
        if self._bg is None:
            write_frame(path, images, self.format_version)
        else:
            own = {k: np.array(v) for k, v in images.items()}  # a copy: the caller may reuse its buffers
            self._bg.submit(write_frame, path, own, self.format_version)
        self._frames.append(annotation)
        return f

    @property
    def pending_writes(self) -> int:
        """Frames handed to the background writer and not yet known to be on disk."""
        return 0 if self._bg is None else len(self._bg)

    @property
    def background_busy_s(self) -> float:
        """Seconds the background writer's thread has spent encoding and writing frames so far (0 in the foreground)."""
        return 0.0 if self._bg is None else self._bg.busy_s

    def flush(self) -> None:
        """Wait until every frame added so far is on disk (raises a background write's failure)."""
        if self._bg is not None:
            self._bg.flush()

    def add_scene(self, spec_dict: dict[str, Any]) -> None:
        """Record the scene spec a group of frames came from (scenes.json)."""
        self._scenes.append(spec_dict)

    def record_skip(self, what: str, reason: str, **extra: Any) -> None:
        """Record something left out (a resampled scene, a dropped object) and why, for the manifest."""
        self._skipped.append({"what": what, "reason": reason, **extra})

    def abort(self) -> None:
        if self._bg is not None:
            self._bg.close()  # nothing writes into the folder after this returns
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        self._done = True

    def finalize(self, *, software: dict[str, str] | None = None, timings: dict[str, float] | None = None) -> Path:
        """Write annotations, scene specs and the manifest (last), then publish the folder atomically.

        Durability (power loss): every file and the ``frames/`` folder are fsynced before the manifest is written,
        the manifest before the rename, and the ``shards/`` folder after it, so a published manifest never lists
        data that is not on disk. A shard is published only if ``dataset.json`` still has this shard's config hash.

        Returns the final shard folder. If a complete shard with this index already exists (another worker won
        the race), this one is discarded and the existing folder is returned untouched.
        """
        if self._done:
            raise RuntimeError("ShardWriter already finalized or aborted")
        if self._bg is not None:
            self._bg.flush()  # every frame file is on disk (or its error raised) before anything is hashed
            self._bg.close()
        if not self._frames:
            raise ValueError(f"shard {self.shard_index}: no frames to write")
        ann = ShardAnnotations.from_frames(self._frames)
        np.savez_compressed(self.tmp_dir / ANNOTATIONS_FILE, **ann.to_npz_dict())
        with open(self.tmp_dir / SCENES_FILE, "w") as f:
            json.dump({"schema_version": SCHEMA_VERSION, "scenes": self._scenes}, f)
        files = []
        for p in sorted(self.tmp_dir.rglob("*")):
            if p.is_file():
                rel = p.relative_to(self.tmp_dir).as_posix()
                files.append({"path": rel, "size": p.stat().st_size, "sha256": _sha256_fsync(p)})
        fsync_dir(self.tmp_dir / FRAMES_DIR)
        fsync_dir(self.tmp_dir)
        manifest = {
            "schema": SHARD_SCHEMA,
            "schema_version": self.format_version,
            "shard_index": self.shard_index,
            "seed": self.seed,
            "config_hash": self.config_hash,
            "num_frames": len(self._frames),
            "num_scenes": len({fr.scene_id for fr in self._frames}),
            "num_instances": int(len(ann.inst_id)),
            "image_size": list(self._size),
            "files": files,
            "skipped": self._skipped,
            "software": {**software_versions(), **(software or {})},
            "timings": {**(timings or {}), "total_s": round(time.time() - self._t0, 3)},
            "created_unix": time.time(),
        }
        try:
            dataset_hash = read_dataset_info(self.dataset_dir)["config_hash"]
        except ShardFormatError:
            self.abort()
            raise
        if dataset_hash != self.config_hash:
            self.abort()
            raise ShardFormatError(f"{self.dataset_dir / DATASET_FILE}: has config {dataset_hash[:12] or '(none)'}, "
                                   f"shard {self.shard_index} was rendered with {self.config_hash[:12] or '(none)'} "
                                   "(was dataset.json replaced meanwhile?); the shard is discarded, never mixed in")
        atomic_write_json(self.tmp_dir / MANIFEST_FILE, manifest)
        fsync_dir(self.tmp_dir)
        self._done = True
        try:
            os.rename(self.tmp_dir, self.final_dir)
        except OSError:
            if (self.final_dir / MANIFEST_FILE).exists():  # someone else published it first: theirs stands
                shutil.rmtree(self.tmp_dir, ignore_errors=True)
                return self.final_dir
            if self.final_dir.exists() and not (self.final_dir / MANIFEST_FILE).exists():
                # A manifest-less folder under the final name is not a complete shard (e.g. hand-copied debris):
                # move it aside rather than delete someone's files, then publish.
                self.final_dir.rename(self.final_dir.with_name(
                    f"{STALE_PREFIX}{self.final_dir.name}-{secrets.token_hex(3)}"))
                os.rename(self.tmp_dir, self.final_dir)
            else:
                raise
        fsync_dir(self.final_dir.parent)
        return self.final_dir
