"""``python -m generator migrate DIR``: rewrite version-1 shards as version-2 shards, shard by shard
(``docs/FORMAT.md``, "Migrating shards").

Each shard is rebuilt next to the old one in ``shards/.tmp-migrate-NNNNNN-<hex>/`` (frames decoded from the old
files after their checksums matched, re-encoded, checked against the old arrays; ``annotations.npz``,
``scenes.json`` and any other file copied), with its manifest written last, all fsynced. Then two renames swap it
in: ``shard-NNNNNN`` -> ``.migrate-old-shard-NNNNNN-<hex>`` and the new folder -> ``shard-NNNNNN``; the old folder is
deleted. A crash leaves at most one shard missing under its name with its old copy aside: the next ``migrate`` puts
that copy back (or, when the new shard is already in place, deletes it) and goes on, so migration is resumable and
a shard is always either its complete old self or its complete new self. Run one ``migrate`` per dataset at a time.
"""

from __future__ import annotations

import secrets
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generator.formats.files import _sha256_fsync, atomic_write_json, fsync_dir
from generator.formats.frames_v2 import read_frame, write_frame
from generator.formats.layout import (
    DEPTH_STEP_M,
    FRAMES_DIR,
    MANIFEST_FILE,
    SHARD_SCHEMA_VERSION,
    SHARDS_DIR,
    ShardFormatError,
    frame_file,
    shard_name,
)

__all__ = ["MigrateSummary", "migrate_dataset"]

TMP_MIGRATE_PREFIX = ".tmp-migrate-"
OLD_PREFIX = ".migrate-old-"


@dataclass
class MigrateSummary:
    """What one ``migrate`` run did: bytes of the shards it rewrote, before and after; shard indices by outcome."""

    bytes_before: int = 0
    bytes_after: int = 0
    migrated: list[int] = field(default_factory=list)
    already: list[int] = field(default_factory=list)  # already format 2
    restored: list[int] = field(default_factory=list)  # shards a killed run had set aside, renamed back
    dataset_json: str = ""  # what happened to dataset.json (version 2 -> 3: the object table to objects.json)

    def line(self) -> str:
        ratio = f", frames+files {self.bytes_before / 2**20:.1f} -> {self.bytes_after / 2**20:.1f} MiB" \
            if self.migrated else ""
        back = f", {len(self.restored)} interrupted migration(s) recovered" if self.restored else ""
        return (f"{len(self.migrated)} shard(s) migrated to version {SHARD_SCHEMA_VERSION}, {len(self.already)} "
                f"already version {SHARD_SCHEMA_VERSION}{back}{ratio}; {self.dataset_json}")


def migrate_dataset_info(root: Path) -> str:
    """``dataset.json`` version 2 -> 3 (the object table, model checksums and library record move to
    ``objects.json``; ``objects.json`` is written first, then ``dataset.json`` naming it, each atomically, under the
    dataset's lock): what a reader at 12K objects fetches on every open shrinks to a few KB. Nothing else changes,
    the config hash included. A version-1 file (no checksums) is left as it is: docs/FORMAT.md says how to upgrade
    it to version 2 first."""
    from generator.formats.dataset_info import read_dataset_info, write_dataset_info
    from generator.formats.layout import DATASET_SCHEMA_VERSION
    from generator.run.dataset import _locked

    with _locked(root / ".dataset.lock"):
        info = read_dataset_info(root)
        v = info["schema_version"]
        if v != 2:
            return f"dataset.json version {v} kept" + (" (upgrade it to version 2 first: docs/FORMAT.md)" if v < 2
                                                       else "")
        write_dataset_info(root, {**info, "schema_version": DATASET_SCHEMA_VERSION})
    read_dataset_info(root)  # what was written reads back
    return f"dataset.json version 2 -> {DATASET_SCHEMA_VERSION} (objects in objects.json)"


def _recover(sdir: Path, summary: MigrateSummary) -> None:
    """Finish what a killed ``migrate`` left: unpublished builds are deleted; an old copy set aside is deleted when
    the new shard is in place, else renamed back."""
    for p in sorted(sdir.glob(f"{TMP_MIGRATE_PREFIX}*")):
        shutil.rmtree(p, ignore_errors=True)
    for p in sorted(sdir.glob(f"{OLD_PREFIX}shard-*")):
        name = p.name[len(OLD_PREFIX):].rsplit("-", 1)[0]  # shard-NNNNNN
        final = sdir / name
        if (final / MANIFEST_FILE).exists():
            shutil.rmtree(p, ignore_errors=True)
        elif not final.exists():
            p.rename(final)
            summary.restored.append(int(name.split("-")[1]))
    fsync_dir(sdir)


def _check_same(old: dict[str, np.ndarray], new: dict[str, np.ndarray], where: str) -> None:
    """The version-2 arrays are the version-1 ones within the documented precision: exact RGB and instance ids,
    depth (and sensor depth) within half a step (0.05 mm), UV within 1/8192 (wrapped), normals within 1/32767 of
    version 1's HALF."""
    for k in old:
        a, b = old[k], new.get(k)
        if b is None or a.shape != b.shape or a.dtype != b.dtype:
            raise ShardFormatError(f"{where}: {k} does not survive the migration")
        if k in ("rgb", "instance"):
            ok = np.array_equal(a, b)
        elif k == "normal":
            ok = float(np.abs(a.astype(np.float64) - b).max(initial=0)) <= 0.5 / 32767 + 1e-6
        elif k in ("depth", "depth_sensor"):
            ok = float(np.abs(a.astype(np.float64) - b).max(initial=0)) <= DEPTH_STEP_M / 2 + 1e-6
        else:
            d = np.abs(a.astype(np.float64) - b)
            ok = float(np.minimum(d, 1 - d).max(initial=0)) <= 0.5 / 4096 + 1e-6
        if not ok:
            raise ShardFormatError(f"{where}: {k} differs after re-encoding (out of range for version 2?)")


def _migrate_shard(shard, sdir: Path, drop_normals: bool, summary: MigrateSummary) -> None:
    old_dir = shard.path
    tmp = sdir / f"{TMP_MIGRATE_PREFIX}{shard.index:06d}-{secrets.token_hex(4)}"
    (tmp / FRAMES_DIR).mkdir(parents=True)
    try:
        frames = {frame_file(f, shard.format_version): f for f in range(shard.num_frames)}
        files = []
        for e in shard.manifest["files"]:
            rel = e["path"]
            src = shard.file(rel, verify=True)  # nothing corrupt is carried over
            summary.bytes_before += e["size"]
            if rel in frames:
                f = frames[rel]
                rel = frame_file(f, SHARD_SCHEMA_VERSION)
                dst = tmp / rel
                old = shard.read_images(f)
                if drop_normals:
                    old.pop("normal", None)
                write_frame(dst, old, SHARD_SCHEMA_VERSION)
                _check_same(old, read_frame(dst, version=SHARD_SCHEMA_VERSION), str(src))
            else:
                dst = tmp / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, dst)
            size = dst.stat().st_size
            summary.bytes_after += size
            files.append({"path": rel, "size": size, "sha256": _sha256_fsync(dst)})
        for d in sorted({(tmp / e["path"]).parent for e in files}, key=lambda p: -len(p.parts)):
            fsync_dir(d)
        fsync_dir(tmp)
        m = dict(shard.manifest)
        m.update(schema_version=SHARD_SCHEMA_VERSION, files=files,
                 migrated={"from_schema_version": int(shard.manifest["schema_version"]), "unix": time.time(),
                           "normals_dropped": bool(drop_normals)})
        atomic_write_json(tmp / MANIFEST_FILE, m)
        fsync_dir(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    aside = sdir / f"{OLD_PREFIX}{shard_name(shard.index)}-{secrets.token_hex(3)}"
    old_dir.rename(aside)
    tmp.rename(old_dir)
    fsync_dir(sdir)
    shutil.rmtree(aside, ignore_errors=True)
    summary.migrated.append(shard.index)


def migrate_dataset(root: str | Path, *, drop_normals: bool = False, progress: bool = False) -> MigrateSummary:
    """Rewrite every complete version-1 shard of the dataset at ``root`` in version 2 (resumable; see module doc),
    then ``dataset.json`` version 2 in version 3 (``migrate_dataset_info``).
    ``drop_normals`` leaves the ``normal`` image out (version 2's default for new renders)."""
    from generator.formats.shards import Dataset
    from generator.progress import tqdm  # tqdm where installed, else no bar (core install)

    root = Path(root)
    summary = MigrateSummary()
    sdir = root / SHARDS_DIR
    Dataset(root)  # dataset.json must be readable before anything is touched
    if sdir.is_dir():
        _recover(sdir, summary)
    ds = Dataset(root)
    for s in tqdm(ds.shards(), desc="migrate", unit="shard", disable=not progress):
        if s.format_version == SHARD_SCHEMA_VERSION:
            summary.already.append(s.index)
            continue
        _migrate_shard(s, sdir, drop_normals, summary)
    summary.dataset_json = migrate_dataset_info(root)
    return summary
