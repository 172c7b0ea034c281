"""File helpers every writer and reader of the project uses: checksums, atomic JSON, fsync, safe relative paths,
size- and depth-capped JSON reading."""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import stat
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.layout import (
    MAX_JSON_BYTES,
    MAX_JSON_DEPTH,
    ShardFormatError,
    _short,
)


# ------------------------------------------------------------------------------------------------ small helpers
def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder (``.NAME.HEX.tmp``) and ``os.replace``:
    a reader sees the old file or the new one, never a part; with ``fsync`` the bytes are on disk first. The
    project's one temp-file + rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON (indent 1, a final newline) to ``path`` atomically and fsynced (``atomic_write_bytes``)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=False) + "\n").encode())


def fsync_dir(path: Path) -> None:
    """Make a folder's entries (created, renamed files) durable. Skipped where folders cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256_fsync(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file just written, and fsync it (one open: the writer reads each file back anyway)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
        os.fsync(f.fileno())
    return h.hexdigest()


def safe_relpath(base: Path, rel: str, what: Path, *, links: bool = True) -> Path:
    """Resolve ``rel`` under ``base``; raise ``ShardFormatError`` (naming ``what``) if it is absolute or escapes
    (``links=False``: the path's text only, no symlink check: for a list whose files are checked on use)."""
    parts = check_relpath(rel, what)
    if not links or not _link_below(base, parts):  # no symlink under base: the path is where it reads, inside base
        return base / rel
    p = (base / rel).resolve()
    b = base.resolve()
    if p != b and b not in p.parents:
        raise ShardFormatError(f"{what}: path {rel!r} escapes {base}")
    return base / rel


def check_relpath(rel: str, what: Path) -> list[str]:
    """The components of a safe relative path's text (``safe_relpath`` without the file system)."""
    if not isinstance(rel, str) or not rel or rel.startswith(("/", "\\")) or "\\" in rel or "\x00" in rel:
        raise ShardFormatError(f"{what}: unsafe path {rel!r} (must be relative, '/'-separated)")
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise ShardFormatError(f"{what}: unsafe path {rel!r} (no '..', '.' or empty components)")
    if len(rel) > 1024 or any(len(p.encode("utf-8", "surrogateescape")) > 255 for p in parts):
        raise ShardFormatError(f"{what}: unsafe path {_short(rel)} (longer than a file system allows)")
    return parts


def _link_below(base: Path, parts: list[str] | tuple[str, ...]) -> bool:
    """Whether a component of ``base/parts[0]/parts[1]/...`` below ``base`` is a symlink (or cannot be checked).

    Without one the path's real location is ``realpath(base)/parts``, inside ``base``: a ``lstat`` per component
    instead of resolving both paths from ``/`` (two ``realpath`` calls per listed file made opening 30,000 shards
    slow). A missing component ends the walk (nothing below it exists), as ``resolve`` treats it."""
    cur = os.fspath(base)
    for part in parts:
        cur = os.path.join(cur, part)
        try:
            st = os.lstat(cur)
        except (FileNotFoundError, NotADirectoryError):
            return False
        except OSError:
            return True
        if stat.S_ISLNK(st.st_mode):
            return True
    return False


def read_json(path: Path, max_bytes: int | None = None) -> Any:
    """Parse an untrusted JSON file: at most ``max_bytes`` (``MAX_JSON_BYTES``) and ``MAX_JSON_DEPTH`` levels."""
    max_bytes = MAX_JSON_BYTES if max_bytes is None else max_bytes
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise ShardFormatError(f"{path}: {size} B exceeds the {max_bytes} B limit on JSON files")
            raw = f.read(max_bytes + 1)
        if len(raw) > max_bytes:
            raise ShardFormatError(f"{path}: exceeds the {max_bytes} B limit on JSON files")
    except FileNotFoundError as e:
        raise ShardFormatError(f"{path}: missing") from e
    except OSError as e:
        raise ShardFormatError(f"{path}: not valid JSON: {e}") from e
    return parse_json(raw, path)


def parse_json(raw: bytes, path: Path) -> Any:
    """``read_json``'s parsing of the bytes of ``path`` (at most ``MAX_JSON_DEPTH`` levels, UTF-8)."""
    try:
        d = json.loads(raw.decode("utf-8"))
    except RecursionError as e:
        raise ShardFormatError(f"{path}: not valid JSON: nested more than {MAX_JSON_DEPTH} levels") from e
    except (OSError, ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise ShardFormatError(f"{path}: not valid JSON: {e}") from e
    _check_depth(d, path)
    return d


def _check_depth(d: Any, path: Path) -> None:
    stack = [(d, 1)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, dict | list):
            if depth > MAX_JSON_DEPTH:
                raise ShardFormatError(f"{path}: not valid JSON: nested more than {MAX_JSON_DEPTH} levels")
            vals = x.values() if isinstance(x, dict) else x
            stack.extend((v, depth + 1) for v in vals if isinstance(v, dict | list))


def canonical_json_sha256(d: Any) -> str:
    """SHA-256 of the canonical JSON of ``d`` (sorted keys, no whitespace, ASCII): what ``self_sha256`` records."""
    return hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                                     allow_nan=False).encode()).hexdigest()


def software_versions() -> dict[str, str]:
    """Versions of what produced the data (bpy/pybullet are added by the stages that use them)."""
    import platform

    import OpenEXR

    from generator import __version__

    return {
        "project": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "OpenEXR": getattr(OpenEXR, "__version__", "unknown"),
    }


