"""``dataset.json`` and, from version 3, ``objects.json``: reading, checking and writing the dataset-level record.

Version 3 keeps what grows with the object count -- ``objects`` (the object table), ``files`` (every file under
``models/`` with its size and SHA-256) and ``library`` (which meshes were chosen) -- in ``objects.json``, and
``dataset.json`` names that file by size and SHA-256 (``objects_file``), so ``dataset.json`` is a few KB at any
object count and a reader that already holds the ``objects.json`` it names fetches nothing more
(``docs/FORMAT.md``). In memory every version reads as one dict with ``objects``, ``files`` and ``library`` at the
top, as version 2 stores them: code that reads ``Dataset.info`` does not see the split.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from generator.formats.checks import _check_schema, _is_sha, _want, check_dataset_info
from generator.formats.files import atomic_write_bytes, canonical_json_sha256, fsync_dir, parse_json, read_json
from generator.formats.layout import (
    DATASET_FILE,
    DATASET_SCHEMA,
    DATASET_SCHEMA_VERSIONS_READ,
    MAX_JSON_BYTES,
    ShardFormatError,
    _is_int,
)

__all__ = ["OBJECTS_FILE", "OBJECTS_SCHEMA", "OBJECTS_SCHEMA_VERSION", "MOVED_KEYS", "dataset_core",
           "dataset_info_sha256", "read_dataset_info", "read_dataset_record", "write_dataset_info"]

OBJECTS_FILE = "objects.json"
OBJECTS_SCHEMA = "shapenet6d-objects"
OBJECTS_SCHEMA_VERSION = 1
#: What version 3 keeps in ``objects.json`` instead of ``dataset.json``.
MOVED_KEYS = ("objects", "files", "library")


def dataset_core(info: dict[str, Any]) -> dict[str, Any]:
    """What ``dataset.json`` itself holds of ``info`` (a dict as ``read_dataset_info`` returns it): everything for
    versions 1 and 2; for version 3, everything but ``MOVED_KEYS`` (those are in ``objects.json``)."""
    if int(info.get("schema_version", 0)) < 3:
        return dict(info)
    return {k: v for k, v in info.items() if k not in MOVED_KEYS}


def dataset_info_sha256(info: dict[str, Any]) -> str:
    """The ``self_sha256`` ``dataset.json`` should hold: the canonical JSON's SHA-256 of what the file itself holds
    (``dataset_core``) without ``self_sha256``. Version 3's covers ``objects.json`` through ``objects_file``."""
    return canonical_json_sha256({k: v for k, v in dataset_core(info).items() if k != "self_sha256"})


def _check_objects_record(d: dict[str, Any], path: Path) -> dict[str, Any]:
    rec = _want(d, "objects_file", lambda x: isinstance(x, dict), "an object", path)
    _want(rec, "path", lambda x: x == OBJECTS_FILE, repr(OBJECTS_FILE), path, "objects_file.")
    _want(rec, "size", lambda x: _is_int(x) and 0 < x <= MAX_JSON_BYTES, f"an integer in (0, {MAX_JSON_BYTES}]",
          path, "objects_file.")
    _want(rec, "sha256", _is_sha, "64 lowercase hex digits", path, "objects_file.")
    _want(rec, "num_objects", lambda x: _is_int(x) and x >= 0, "an integer >= 0", path, "objects_file.")
    for k in MOVED_KEYS:
        if k in d:
            raise ShardFormatError(f"{path}: version 3 keeps {k!r} in {OBJECTS_FILE}, not here")
    return rec


def read_dataset_record(root: str | Path) -> dict[str, Any]:
    """``root/dataset.json`` as stored (parsed; for version 3 its ``objects_file`` record checked), without reading
    ``objects.json``: what a remote open fetches on every open."""
    path = Path(root) / DATASET_FILE
    d = read_json(path)
    _check_schema(d, path, DATASET_SCHEMA, DATASET_SCHEMA_VERSIONS_READ)  # an unknown version is refused first
    if d["schema_version"] >= 3:
        _check_objects_record(d, path)
    return d


def read_dataset_info(root: str | Path) -> dict[str, Any]:
    """Read and check ``root/dataset.json`` (and, version 3, the ``objects.json`` it names: its size and SHA-256
    must be the recorded ones); returns the merged dict (``objects``, ``files``, ``library`` at the top)."""
    root = Path(root)
    path = root / DATASET_FILE
    d = read_dataset_record(root)
    if d["schema_version"] >= 3:
        rec, opath = d["objects_file"], root / OBJECTS_FILE
        try:
            with open(opath, "rb") as f:
                raw = f.read(rec["size"] + 1)
        except FileNotFoundError as e:
            raise ShardFormatError(f"{opath}: missing (named by {path})") from e
        except OSError as e:
            raise ShardFormatError(f"{opath}: cannot read: {e.strerror or e}") from e
        if len(raw) != rec["size"] or hashlib.sha256(raw).hexdigest() != rec["sha256"]:
            got = f"{len(raw)} B" if len(raw) <= rec["size"] else f"more than {rec['size']} B"
            raise ShardFormatError(f"{opath}: {got}, not the {rec['size']} B with the SHA-256 {path} names: "
                                   "replaced, edited or cut off since dataset.json was written")
        o = parse_json(raw, opath)
        if not isinstance(o, dict) or o.get("schema") != OBJECTS_SCHEMA or o.get("schema_version") != \
                OBJECTS_SCHEMA_VERSION:
            raise ShardFormatError(f"{opath}: not a {OBJECTS_SCHEMA} file of schema_version {OBJECTS_SCHEMA_VERSION}")
        d = {**d, **{k: o[k] for k in MOVED_KEYS if k in o}}
        if isinstance(d.get("objects"), list) and len(d["objects"]) != rec["num_objects"]:
            raise ShardFormatError(f"{opath}: {len(d['objects'])} objects, {path} says {rec['num_objects']}")
    return check_dataset_info(d, path)


def write_dataset_info(root: str | Path, info: dict[str, Any]) -> dict[str, Any]:
    """Write ``info`` (merged form) as the files of its ``schema_version``, atomically and fsynced: for version 3
    ``objects.json`` first (skipped when it already holds these bytes), then ``dataset.json`` with ``objects_file``
    and ``self_sha256`` recomputed; for version 2, ``dataset.json`` with ``self_sha256`` recomputed; a version-1
    record is written as it is. Returns ``info`` as written. Callers hold the dataset's lock."""
    root = Path(root)
    info = {k: v for k, v in info.items() if k != "self_sha256"}
    version = int(info.get("schema_version", 0))
    if version >= 3:
        body = {"schema": OBJECTS_SCHEMA, "schema_version": OBJECTS_SCHEMA_VERSION,
                **{k: info[k] for k in MOVED_KEYS if k in info}}
        raw = (json.dumps(body, indent=1) + "\n").encode()
        sha = hashlib.sha256(raw).hexdigest()
        opath = root / OBJECTS_FILE
        try:
            same = opath.stat().st_size == len(raw) and hashlib.sha256(opath.read_bytes()).hexdigest() == sha
        except OSError:
            same = False
        if not same:
            atomic_write_bytes(opath, raw)
        info.pop("objects_file", None)
        core = {k: v for k, v in info.items() if k not in MOVED_KEYS}
        core["objects_file"] = {"path": OBJECTS_FILE, "size": len(raw), "sha256": sha,
                                "num_objects": len(info["objects"]) if isinstance(info.get("objects"), list) else 0}
        info = {**core, **{k: info[k] for k in MOVED_KEYS if k in info}}
    if version >= 2:
        info["self_sha256"] = dataset_info_sha256(info)
    atomic_write_bytes(root / DATASET_FILE, (json.dumps(dataset_core(info), indent=1) + "\n").encode())
    fsync_dir(root)
    return info
