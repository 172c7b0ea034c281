"""Key-by-key checks of ``dataset.json``, ``manifest.json`` and ``scenes.json`` (untrusted input), and the
dataset-level file list."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from generator.formats.files import (
    _link_below,
    check_relpath,
    parse_json,
    read_json,
    safe_relpath,
    sha256_file,
)
from generator.formats.layout import (
    _SHA256,
    DATASET_SCHEMA,
    DATASET_SCHEMA_VERSIONS_READ,
    MANIFEST_FILE,
    MAX_IMAGE_SIDE,
    MAX_JSON_BYTES,
    SCHEMA_VERSION,
    SHARD_SCHEMA,
    SHARD_SCHEMA_VERSIONS_READ,
    ShardFormatError,
    _is_int,
    _is_num,
    _short,
)


def _check_schema(d: Any, path: Path, schema: str, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> None:
    if not isinstance(d, dict):
        raise ShardFormatError(f"{path}: expected a JSON object")
    if d.get("schema") != schema:
        raise ShardFormatError(f"{path}: not a {schema} file (schema={_short(d.get('schema'))})")
    v = d.get("schema_version")
    if not _is_int(v) or v not in versions:
        readable = " or ".join(str(x) for x in versions)
        raise ShardFormatError(f"{path}: schema version {_short(v)} is not supported (this reader reads version "
                               f"{readable})")


def _want(d: dict[str, Any], key: str, ok, what: str, path: Path, where: str = "", *, required: bool = True) -> Any:
    """``d[key]`` if ``ok(value)``; otherwise a ``ShardFormatError`` naming the file, the key and the value."""
    if key not in d:
        if required:
            raise ShardFormatError(f"{path}: missing key '{where}{key}'")
        return None
    v = d[key]
    if not ok(v):
        raise ShardFormatError(f"{path}: '{where}{key}' must be {what}, got {_short(v)}")
    return v


def _is_sha(x: Any) -> bool:
    return isinstance(x, str) and _SHA256.fullmatch(x) is not None


def _is_vec3(x: Any) -> bool:
    return isinstance(x, list) and len(x) == 3 and all(_is_num(v) for v in x)


def _check_file_list(files: Any, base: Path, path: Path, key: str = "files", *, links: bool = True) -> None:
    if not isinstance(files, list):
        raise ShardFormatError(f"{path}: {key!r} must be a list of {{path, size, sha256}}")
    seen = set()
    for i, e in enumerate(files):
        where = f"{key}[{i}]."
        if not isinstance(e, dict):
            raise ShardFormatError(f"{path}: '{key}' must be a list of {{path, size, sha256}}, item {i} is "
                                   f"{_short(e)}")
        rel = _want(e, "path", lambda x: isinstance(x, str), "a string", path, where)
        _want(e, "size", lambda x: _is_int(x) and x >= 0, "an integer >= 0", path, where)
        _want(e, "sha256", _is_sha, "64 lowercase hex digits", path, where)
        if links:
            safe_relpath(base, rel, path)
        else:
            check_relpath(rel, path)
        if rel in seen:
            raise ShardFormatError(f"{path}: {rel!r} is listed twice in {key!r}")
        seen.add(rel)


def check_dataset_info(d: Any, path: Path) -> dict[str, Any]:
    """Check a parsed ``dataset.json`` (version 1, 2 or 3, merged with its ``objects.json``:
    ``generator.formats.dataset_info``) key by key; returns it. Raises ``ShardFormatError``."""
    path = Path(path)
    root = path.parent
    _check_schema(d, path, DATASET_SCHEMA, DATASET_SCHEMA_VERSIONS_READ)
    _want(d, "config", lambda x: isinstance(x, dict), "an object", path)
    _want(d, "config_hash", lambda x: isinstance(x, str), "a string", path)
    for k in ("name", "units", "camera_convention", "pose_convention"):
        _want(d, k, lambda x: isinstance(x, str), "a string", path, required=False)
    _want(d, "created_unix", _is_num, "a number", path, required=False)
    tpath = root / "objects.json" if d["schema_version"] >= 3 else path  # where version 3 keeps the table
    objs = _want(d, "objects", lambda x: isinstance(x, list), "a list", tpath)
    seen: set[int] = set()
    for i, o in enumerate(objs):
        where = f"objects[{i}]."
        if not isinstance(o, dict):
            raise ShardFormatError(f"{tpath}: objects[{i}] must be an object, got {_short(o)}")
        oid = _want(o, "obj_id", lambda x: _is_int(x) and 1 <= x < 2**31, "an integer >= 1", tpath, where)
        if oid in seen:
            raise ShardFormatError(f"{tpath}: obj_id {oid} appears twice")
        seen.add(oid)
        _want(o, "name", lambda x: isinstance(x, str), "a string", tpath, where)
        for k in ("category", "source", "content_hash"):
            _want(o, k, lambda x: isinstance(x, str), "a string", tpath, where, required=False)
        safe_relpath(root, _want(o, "mesh", lambda x: isinstance(x, str), "a string", tpath, where), tpath)
        for k in ("collision", "texture"):
            rel = _want(o, k, lambda x: x is None or isinstance(x, str), "a string or null", tpath, where,
                        required=False)
            if rel is not None:
                safe_relpath(root, rel, tpath)
        _want(o, "diameter_m", lambda x: _is_num(x) and x > 0, "a number > 0", tpath, where)
        _want(o, "scale", lambda x: _is_num(x) and x > 0, "a number > 0", tpath, where, required=False)
        _want(o, "frame", lambda x: x in ("canonical", "source"), '"canonical" or "source"', tpath, where,
              required=False)
        for k in ("bbox_min", "bbox_max"):
            _want(o, k, _is_vec3, "a list of 3 numbers", tpath, where, required=False)
        _want(o, "n_faces", lambda x: _is_int(x) and x >= 0, "an integer >= 0", tpath, where, required=False)
        _want(o, "symmetry", lambda x: x is None or isinstance(x, dict), "an object or null", tpath, where,
              required=False)
    _want(d, "num_shards", lambda x: _is_int(x) and 0 <= x < 10**7, "an integer >= 0", path, required=False)
    lib = _want(d, "library", lambda x: isinstance(x, dict), "an object", tpath, required=False)
    if lib is not None:
        chosen = _want(lib, "chosen", lambda x: isinstance(x, list) and all(isinstance(e, dict) for e in x),
                       "a list of objects", tpath, "library.", required=False)
        for i, e in enumerate(chosen or []):
            for k in ("name", "category"):
                _want(e, k, lambda x: isinstance(x, str), "a string", tpath, f"library.chosen[{i}].")
    if d["schema_version"] >= 2:
        if "files" not in d:
            raise ShardFormatError(f"{tpath}: missing key 'files'")
        _check_file_list(d["files"], root, tpath)
        _want(d, "self_sha256", _is_sha, "64 lowercase hex digits", path)
    return d


def check_manifest(m: Any, shard_dir: Path, *, links: bool = True) -> dict[str, Any]:
    """Check a parsed ``manifest.json`` key by key (types, ranges, safe unique paths); returns it. ``links=False``
    checks the listed paths' text only (``Shard.file`` checks each path again when it is used)."""
    mpath = shard_dir / MANIFEST_FILE
    _check_schema(m, mpath, SHARD_SCHEMA, SHARD_SCHEMA_VERSIONS_READ)
    nonneg = (lambda x: _is_int(x) and x >= 0), "an integer >= 0"
    _want(m, "shard_index", lambda x: _is_int(x) and 0 <= x < 10**9, "an integer in [0, 1e9)", mpath)
    _want(m, "seed", _is_int, "an integer", mpath)
    _want(m, "config_hash", lambda x: isinstance(x, str), "a string", mpath)
    _want(m, "num_frames", *nonneg, mpath)
    for k in ("num_scenes", "num_instances"):
        _want(m, k, *nonneg, mpath, required=False)
    _want(m, "image_size", lambda x: isinstance(x, list) and len(x) == 2 and
          all(_is_int(v) and 1 <= v <= MAX_IMAGE_SIDE for v in x),
          f"[H, W] with integers in [1, {MAX_IMAGE_SIDE}]", mpath)
    if "files" not in m:
        raise ShardFormatError(f"{mpath}: missing key 'files'")
    _check_file_list(m["files"], shard_dir, mpath, links=links)
    if m["num_frames"] > len(m["files"]):  # every frame is a listed file: keeps loops over frames bounded
        raise ShardFormatError(f"{mpath}: num_frames {m['num_frames']} but only {len(m['files'])} files listed")
    _want(m, "skipped", lambda x: isinstance(x, list) and all(isinstance(e, dict) for e in x), "a list of objects",
          mpath, required=False)
    for k in ("software", "timings"):
        _want(m, k, lambda x: isinstance(x, dict), "an object", mpath, required=False)
    _want(m, "created_unix", _is_num, "a number", mpath, required=False)
    return m


_MANIFESTS: dict[tuple[str, bool, bytes], dict[str, Any]] = {}  # (folder, links, BLAKE2 of the bytes) -> manifest
_MANIFESTS_MAX = 200_000


def read_manifest(shard_dir: Path) -> dict[str, Any]:
    """Read and check ``shard_dir/manifest.json``. Each manifest is parsed and checked once per process: a
    manifest whose bytes were seen before in that folder returns the same (checked) dict, which callers must not
    modify (every reader of a dataset reads each manifest once instead of once per ``open_dataset``)."""
    path = Path(shard_dir) / MANIFEST_FILE
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_JSON_BYTES + 1)
    except OSError:
        raw = None  # read_json says what is wrong
    if raw is None or len(raw) > MAX_JSON_BYTES:
        return check_manifest(read_json(path), shard_dir)
    return manifest_from_bytes(shard_dir, raw)


def manifest_from_bytes(shard_dir: Path, raw: bytes, *, links: bool = True) -> dict[str, Any]:
    """``read_manifest`` of the bytes ``raw`` of ``shard_dir/manifest.json`` (once per process and content)."""
    key = (os.fspath(shard_dir), links, hashlib.blake2b(raw, digest_size=16).digest())
    m = _MANIFESTS.get(key)
    if m is None:
        m = check_manifest(parse_json(raw, Path(shard_dir) / MANIFEST_FILE), shard_dir, links=links)
        if len(_MANIFESTS) >= _MANIFESTS_MAX:
            _MANIFESTS.clear()
        _MANIFESTS[key] = m
    return m


def check_scenes(d: Any, path: Path) -> list[dict[str, Any]]:
    """Check a parsed ``scenes.json`` (the structure readers rely on) and return its scene list."""
    if not isinstance(d, dict):
        raise ShardFormatError(f"{path}: expected a JSON object")
    v = d.get("schema_version")
    if not _is_int(v) or v != SCHEMA_VERSION:
        raise ShardFormatError(f"{path}: schema version {_short(v)} is not supported (this reader reads version "
                               f"{SCHEMA_VERSION})")
    scenes = _want(d, "scenes", lambda x: isinstance(x, list), "a list", path)
    for i, sc in enumerate(scenes):
        where = f"scenes[{i}]."
        if not isinstance(sc, dict):
            raise ShardFormatError(f"{path}: scenes[{i}] must be an object, got {_short(sc)}")
        _want(sc, "scene_id", lambda x: _is_int(x) and x >= 0, "an integer >= 0", path, where)
        objs = _want(sc, "objects", lambda x: isinstance(x, list), "a list", path, where, required=False) or []
        for j, o in enumerate(objs):
            if not isinstance(o, dict):
                raise ShardFormatError(f"{path}: {where}objects[{j}] must be an object, got {_short(o)}")
            for k in ("inst_id", "obj_id"):
                _want(o, k, _is_int, "an integer", path, f"{where}objects[{j}].", required=False)
        cam = _want(sc, "camera", lambda x: isinstance(x, dict), "an object", path, where, required=False)
        for k in ("clip_near", "clip_far"):
            if cam is not None:
                _want(cam, k, _is_num, "a number", path, f"{where}camera.", required=False)
    return scenes


def dataset_files(root: str | Path) -> list[dict[str, Any]]:
    """``{path, size, sha256}`` of every file under ``root/models`` (sorted): the list ``dataset.json`` records."""
    root = Path(root)
    out = []
    for p in sorted((root / "models").rglob("*")):
        if p.is_file():
            out.append({"path": p.relative_to(root).as_posix(), "size": p.stat().st_size, "sha256": sha256_file(p)})
    return out


def check_shard_entry(p: Path) -> None:
    """Refuse a ``shards/shard-*`` entry that is not a folder (a regular file, a dangling symlink): a shard that
    was there is gone, which readers must not take for a shard that was never rendered."""
    if not Path(p).is_dir():
        what = "a dangling symlink" if Path(p).is_symlink() else "a file" if Path(p).is_file() else "not a folder"
        raise ShardFormatError(f"{p}: shard path is {what}, not a shard folder (shard-NNNNNN/ with a manifest.json); "
                               "move it out and render the shard again")


def check_inside(root: Path, p: Path, what: str = "shard folder") -> None:
    """Refuse ``p`` (e.g. a shard folder) if it resolves outside ``root`` (a symlink out of the dataset)."""
    try:
        parts = Path(p).relative_to(root).parts
    except ValueError:
        parts = ()
    if parts and ".." not in parts and not _link_below(Path(root), parts):
        return  # lexically below root with no symlink on the way: inside (no resolve per shard)
    r, q = Path(root).resolve(), Path(p).resolve()
    if r not in q.parents:
        raise ShardFormatError(f"{p}: {what} is a symlink out of the dataset (to {q}); copy it in instead")


def check_config_hash(m: dict[str, Any], shard_dir: Path, dataset_hash: str, dataset_json: Path) -> None:
    """Refuse a shard rendered with another config than the dataset's (a dataset never mixes configs)."""
    if m["config_hash"] != dataset_hash:
        raise ShardFormatError(
            f"{shard_dir}: shard {m['shard_index']} was rendered with config {m['config_hash'][:12] or '(none)'}, "
            f"but {dataset_json} has config {dataset_hash[:12] or '(none)'}: a dataset never mixes configs (move the "
            "shard out, or restore the dataset.json it was rendered with)"
        )


