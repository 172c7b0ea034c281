"""Dataset format v2 (``dataset.json`` v2, shards v2; shards v1 still read): writer, reader and checks. See
``docs/FORMAT.md``.

This module is what dataset consumers import. It needs numpy, OpenEXR, Pillow (OpenCV, when installed, decodes
version-2 frames faster) and the standard library only.

Completeness is recorded, never inferred: a shard is complete iff its folder is ``shards/shard-NNNNNN`` and holds a
``manifest.json``. The writer builds a shard in ``shards/.tmp-shard-NNNNNN-<token>/``, writes the manifest last
and then renames the whole folder into place (one atomic ``rename``; if another worker finished the same shard
first the rename fails because the target exists and is not empty, and the duplicate is discarded). A crash
leaves only a ``.tmp-*`` folder, which readers ignore and the next render removes.

Everything read from disk is untrusted: JSON files are size-capped and checked key by key for type and range,
paths in manifests must stay inside their folder (shard folders may not be symlinks out of the dataset), schema
versions are checked, file sizes are compared with the manifest before any decoder sees the bytes, ``annotations.npz``
members are checked by name, declared size, dtype and shape before anything is decompressed, and decoder failures
are re-raised as ``ShardFormatError`` naming the file. A shard whose ``config_hash`` differs from ``dataset.json``'s
is refused: a dataset never mixes configs.
"""


from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.annotations import (  # noqa: F401
    FrameAnnotation,
    InstanceAnnotation,
    ShardAnnotations,
    load_annotations,
)
from generator.formats.checks import (  # noqa: F401
    check_config_hash,
    check_dataset_info,
    check_inside,
    check_manifest,
    check_scenes,
    check_shard_entry,
    dataset_files,
    read_manifest,
)
from generator.formats.checks import (
    manifest_from_bytes as _manifest_from_bytes,
)
from generator.formats.dataset_info import (  # noqa: F401
    OBJECTS_FILE,
    dataset_core,
    dataset_info_sha256,
    read_dataset_info,
    read_dataset_record,
    write_dataset_info,
)
from generator.formats.exr_frames import (  # noqa: F401
    exr_image_size,
    read_frame_exr,
    write_frame_exr,
)
from generator.formats.files import (  # noqa: F401
    _sha256_fsync,
    atomic_write_json,
    canonical_json_sha256,
    fsync_dir,
    read_json,
    safe_relpath,
    sha256_file,
    software_versions,
)
from generator.formats.frames_v2 import read_frame, write_frame  # noqa: F401
from generator.formats.index import indexed_shards as _indexed_shards
from generator.formats.layout import (  # noqa: F401
    ANNOTATIONS_FILE,
    DATASET_FILE,
    DATASET_SCHEMA,
    DATASET_SCHEMA_VERSION,
    DATASET_SCHEMA_VERSIONS_READ,
    FRAME_KEYS,
    FRAMES_DIR,
    IMAGE_CHANNELS,
    INSTANCE_KEYS,
    MANIFEST_FILE,
    MAX_IMAGE_SIDE,
    MAX_JSON_BYTES,
    MAX_JSON_DEPTH,
    MAX_NPZ_BYTES,
    MAX_NPZ_MEMBER_BYTES,
    REQUIRED_IMAGES,
    SCENES_FILE,
    SCHEMA_VERSION,
    SHARD_SCHEMA,
    SHARD_SCHEMA_VERSION,
    SHARD_SCHEMA_VERSIONS_READ,
    SHARDS_DIR,
    STALE_PREFIX,
    TMP_PREFIX,
    ShardFormatError,
    _short,
    frame_file,
    shard_name,
)
from generator.formats.remote import cached_url, is_url
from generator.formats.writer import ShardWriter  # noqa: F401


# ------------------------------------------------------------------------------------------------------- reader
@dataclass
class Frame:
    shard: int
    index: int
    annotation: FrameAnnotation
    images: dict[str, np.ndarray]


class Shard:
    """A complete shard: its manifest, annotations (loaded on first use) and frame images (read on demand)."""

    def __init__(self, path: Path, manifest: dict[str, Any], known_obj_ids: set[int] | None = None,
                 fetch: Callable[[str, int], Any] | None = None) -> None:
        self.path = path
        self.manifest = manifest
        self._fetch = fetch  # a dataset read by URL: fetch(rel, size) brings a listed file into the local cache
        self.index = int(manifest["shard_index"])
        self._files = {e["path"]: e for e in manifest["files"]}
        self._ann: ShardAnnotations | None = None
        self._known_obj_ids = known_obj_ids

    @property
    def num_frames(self) -> int:
        return int(self.manifest["num_frames"])

    @property
    def image_size(self) -> tuple[int, int]:
        h, w = self.manifest["image_size"]
        return int(h), int(w)

    def file(self, rel: str, *, verify: bool = False) -> Path:
        """Path of a listed file after safety, existence and size checks (and the checksum when ``verify``)."""
        mpath = self.path / MANIFEST_FILE
        if rel not in self._files:
            raise ShardFormatError(f"{mpath}: {rel!r} is not listed in the manifest")
        p = safe_relpath(self.path, rel, mpath)
        entry = self._files[rel]
        if self._fetch is not None:
            self._fetch(rel, entry["size"])
        try:
            size = p.stat().st_size
        except FileNotFoundError as e:
            raise ShardFormatError(f"{p}: missing (listed in {mpath})") from e
        except OSError as e:
            raise ShardFormatError(f"{p}: cannot read: {e.strerror or e}") from e
        if size != entry["size"]:
            raise ShardFormatError(f"{p}: size {size} B differs from the manifest's {entry['size']} B "
                                   "(truncated or overwritten)")
        if verify and sha256_file(p) != entry["sha256"]:
            raise ShardFormatError(f"{p}: checksum mismatch (corrupted)")
        return p

    @property
    def annotations(self) -> ShardAnnotations:
        if self._ann is None:
            ann = load_annotations(self.file(ANNOTATIONS_FILE))
            if ann.num_frames != self.num_frames:
                raise ShardFormatError(f"{self.path / ANNOTATIONS_FILE}: {ann.num_frames} frames, manifest says "
                                       f"{self.num_frames}")
            if self._known_obj_ids is not None:
                unknown = sorted(set(np.unique(ann.obj_id).tolist()) - self._known_obj_ids)
                if unknown:
                    raise ShardFormatError(f"{self.path / ANNOTATIONS_FILE}: obj_id {_short(unknown)} not in "
                                           "dataset.json")
            self._ann = ann
        return self._ann

    def frame_annotation(self, f: int) -> FrameAnnotation:
        return self.annotations.frame(f)

    def read_images(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> dict[str, Any]:
        """One file read: the frame's EXR decoded into arrays (see ``IMAGE_CHANNELS``)."""
        if not 0 <= f < self.num_frames:
            raise IndexError(f"frame {f} out of range (shard {self.index} has {self.num_frames})")
        return read_frame(self.file(frame_file(f, self.format_version), verify=verify), keys,
                          image_size=self.image_size, version=self.format_version)

    @property
    def format_version(self) -> int:
        """The shard format version (the manifest's ``schema_version``), which is its frames' encoding."""
        return int(self.manifest["schema_version"])

    def read_frame(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> Frame:
        return Frame(self.index, f, self.frame_annotation(f), self.read_images(f, keys, verify=verify))

    def scenes(self) -> list[dict[str, Any]]:
        p = self.file(SCENES_FILE)
        return check_scenes(read_json(p), p)


class _IndexedShard(Shard):
    """A shard listed by a fresh dataset index (``generator.formats.index``): its manifest, the bytes the index
    holds, is parsed and checked on first use as ``Dataset._scan`` checks it, so opening a dataset of 30,000 shards
    costs a ``stat`` per shard, not a parse."""

    def __init__(self, path: Path, index: int, raw: bytes, known_obj_ids: set[int] | None, config_hash: str,
                 dataset_json: Path) -> None:
        self.path, self.index, self._raw, self._known_obj_ids = path, int(index), raw, known_obj_ids
        self._m: dict[str, Any] | None = None
        self._fl: dict[str, Any] | None = None
        self._fetch, self._ann, self._config = None, None, (config_hash, dataset_json)

    @property
    def manifest(self) -> dict[str, Any]:  # type: ignore[override]
        if self._m is None:
            m = _manifest_from_bytes(self.path, self._raw)
            if m["shard_index"] != self.index:
                raise ShardFormatError(f"{self.path / MANIFEST_FILE}: shard_index {m['shard_index']} does not match "
                                       f"folder name {self.path.name}")
            check_config_hash(m, self.path, *self._config)
            self._m = m
        return self._m

    def attach_store(self, store: Any, prefix: str) -> None:
        """A shard of a dataset read by URL: its files are fetched into the read cache on first use."""
        self._fetch = _ShardFetch(store, prefix)

    @property
    def _files(self) -> dict[str, Any]:  # type: ignore[override]
        if self._fl is None:
            self._fl = {e["path"]: e for e in self.manifest["files"]}
        return self._fl


class DatasetAccess:
    """Shard- and frame-level access shared by every dataset reader (our shards, ``bop_read.BopDataset``):
    subclasses provide ``_scan()`` (index -> shard, objects with ``index``, ``num_frames``, ``annotations``,
    ``read_frame``, ``frame_annotation``; cached in ``self._shards`` until ``refresh()``) and ``_no_shard(index,
    known)`` (the ``KeyError`` message of a missing shard)."""

    _shards: dict[int, Any] | None = None

    def _scan(self) -> dict[int, Any]:
        raise NotImplementedError

    def _no_shard(self, index: int, known: list[int]) -> str:
        raise NotImplementedError

    def refresh(self) -> None:
        """Forget the scanned shards and the index found fresh (the next access scans and checks again)."""
        self._shards = None
        self._fresh_index = None

    @property
    def shard_indices(self) -> list[int]:
        return sorted(self._scan())

    def shards(self) -> list[Any]:
        return [self._scan()[i] for i in self.shard_indices]

    def shard(self, index: int) -> Any:
        s = self._scan()
        if index not in s:
            raise KeyError(self._no_shard(index, sorted(s)))
        return s[index]

    @property
    def num_frames(self) -> int:
        return sum(s.num_frames for s in self.shards())

    def frames(self) -> Iterator[tuple[int, int]]:
        """All ``(shard_index, frame_index)`` pairs of complete shards, in order."""
        for s in self.shards():
            for f in range(s.num_frames):
                yield s.index, f

    def read_frame(self, shard: int, frame: int, keys: tuple[str, ...] | None = None, *,
                   verify: bool = False) -> Frame:
        return self.shard(shard).read_frame(frame, keys, verify=verify)

    def frame_annotation(self, shard: int, frame: int) -> FrameAnnotation:
        return self.shard(shard).frame_annotation(frame)

    def instance_table(self) -> dict[str, np.ndarray]:
        """All instances of all shards as columns, with ``shard`` and ``frame`` columns added."""
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("shard", "frame", *INSTANCE_KEYS[1:])}
        for s in self.shards():
            a = s.annotations
            cols["shard"].append(np.full(len(a.inst_id), s.index, dtype=np.int32))
            cols["frame"].append(a.inst_frame)
            for k in INSTANCE_KEYS[1:]:
                cols[k].append(getattr(a, k))
        return {k: (np.concatenate(v) if v else np.zeros((0,))) for k, v in cols.items()}


class _ShardFetch:
    """``fetch(rel, size)`` of one shard of a dataset read by URL (a class, not a closure: DataLoader workers
    started with ``spawn`` receive datasets pickled)."""

    def __init__(self, store: Any, prefix: str) -> None:
        self.store, self.prefix = store, prefix

    def __call__(self, rel: str, size: int) -> Path:
        return self.store.fetch(f"{self.prefix}/{rel}", size)


class Dataset(DatasetAccess):
    """A dataset folder: ``dataset.json``, canonical meshes and shards. Only complete shards are visible.

    ``root`` may be a URL (``s3://bucket/ds``, ``gs://``, ``https://``, any fsspec URL; ``generator.formats.remote``):
    then ``dataset.json`` and ``models/`` are fetched into a local cache folder (``cache_dir``, default
    ``$SHAPENET6D_CACHE/<hash>``), which becomes ``root``, shard manifests when the shards are listed, and every other
    file on first use; ``url`` is the URL (None for a folder). Opening that cache folder itself does the same (it
    holds ``.remote.json`` naming the URL), so code that handles paths only can be given ``open_dataset(url).root``."""

    def __init__(self, root: str | Path, *, cache_dir: str | Path | None = None) -> None:
        self.url: str | None = None
        self.store = None
        if is_url(root):
            root = self._open_remote(str(root), cache_dir)
        elif cached_url(root) is not None:  # the read cache of a URL: read that dataset through it
            from generator.formats.remote import RemoteStore

            self.store = RemoteStore(cached_url(root), root)
            self.url = self.store.url
        self.root = Path(root)
        if not self.root.is_dir():
            why = "a file" if self.root.is_file() else "not a folder" if self.root.exists() else "does not exist"
            raise ShardFormatError(f"{self.root}: not a dataset folder ({why})")
        self.info = read_dataset_info(self.root)
        self.objects: dict[int, dict[str, Any]] = {}
        for o in self.info["objects"]:
            self.objects[int(o["obj_id"])] = o
        self._shards: dict[int, Shard] | None = None

    # -- objects
    def object_mesh_path(self, obj_id: int) -> Path:
        o = self.objects[int(obj_id)]
        return safe_relpath(self.root, o["mesh"], self.root / DATASET_FILE)

    def _open_remote(self, url: str, cache_dir: str | Path | None) -> Path:
        from generator.formats.remote import RemoteStore, fetch_dataset_info, model_files

        self.store = store = RemoteStore(url, cache_dir)
        self.url = store.url
        info = fetch_dataset_info(store)
        for rel, size in model_files(info):
            safe_relpath(store.cache, rel, store.cache / DATASET_FILE)
            store.fetch(rel, size)
        return store.cache

    def fetch_all(self) -> None:
        """A dataset read by URL: bring every listed file of every complete shard into the cache (``verify``)."""
        for s in self.shards():
            for e in s.manifest["files"]:
                s.file(e["path"])

    # -- shards
    def _shard_dirs(self) -> list[Path]:
        """Folders of complete shards: ``shards/shard-*`` with a manifest (for a URL: a manifest object, fetched)."""
        sdir = self.root / SHARDS_DIR
        if self.store is None:
            entries = sorted(sdir.glob("shard-*")) if sdir.is_dir() else []
            for p in entries:  # a shard replaced by a file (or a dangling link) is damage, not "no shard"
                check_shard_entry(p)
            return [p for p in entries if (p / MANIFEST_FILE).exists()]
        manifests, _ = self.store.complete_shards()
        for name, size in sorted(manifests.items()):
            self.store.fetch(f"{SHARDS_DIR}/{name}/{MANIFEST_FILE}", size)
        return [sdir / name for name in sorted(manifests)]

    def _scan(self) -> dict[int, Shard]:
        if self._shards is None:  # a fresh index.npz lists them (generator.formats.index; for a URL, the uploaded one)
            self._shards = _indexed_shards(self, set(self.objects), _IndexedShard)
        if self._shards is None:
            found: dict[int, Shard] = {}
            known = set(self.objects)
            for p in self._shard_dirs():
                check_inside(self.root, p)
                m = read_manifest(p)
                if p.name != shard_name(m["shard_index"]):
                    raise ShardFormatError(f"{p / MANIFEST_FILE}: shard_index {m['shard_index']} does not match "
                                           f"folder name {p.name}")
                check_config_hash(m, p, self.info["config_hash"], self.root / DATASET_FILE)
                fetch = None if self.store is None else _ShardFetch(self.store, f"{SHARDS_DIR}/{p.name}")
                found[int(m["shard_index"])] = Shard(p, m, known, fetch)
            self._shards = found
        return self._shards

    def _no_shard(self, index: int, known: list[int]) -> str:
        return f"{self.url or self.root}: no complete shard {index} (complete: {known})"

    def missing_shards(self) -> list[int]:
        """Indices below ``dataset.json``'s ``num_shards`` (what ``render --shards N`` recorded) without a complete
        shard: deleted, never rendered, or still being rendered. [] when no count is recorded."""
        n = self.info.get("num_shards")
        if not isinstance(n, int):
            return []
        have = set(self.shard_indices)
        return [i for i in range(n) if i not in have]

    def incomplete(self) -> list[Path | str]:
        """Folders that are not complete shards: unfinished ``.tmp-*`` writes and ``shard-*`` without manifest (for
        a URL: the URLs of shard prefixes without a manifest object, e.g. a cut-off upload)."""
        if self.store is not None:
            manifests, files = self.store.complete_shards()
            return [f"{self.url}/{SHARDS_DIR}/{n}" for n in sorted(files) if n not in manifests]
        sdir = self.root / SHARDS_DIR
        if not sdir.is_dir():
            return []
        out = [p for p in sorted(sdir.glob(f"{TMP_PREFIX}*")) if p.is_dir()]
        out += [p for p in sorted(sdir.glob("shard-*")) if p.is_dir() and not (p / MANIFEST_FILE).exists()]
        return out



def open_dataset(root: str | Path, *, cache_dir: str | Path | None = None) -> Dataset:
    """Open a dataset folder, or a dataset URL with a local read cache (``Dataset``), for reading (``dataset.json``
    is checked; shards are scanned on first use)."""
    return Dataset(root, cache_dir=cache_dir)
