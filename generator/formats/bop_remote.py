"""BOP-webdataset shards at a URL (``s3://bucket/megapose-gso``, ``gs://``, ``https://``, ``memory://``, any fsspec
URL), read by ``generator.formats.bop_tar.BopWebDataset`` without downloading a tar.

``mirror_webdataset(url)`` makes a local read cache folder that mirrors the dataset's small files
(``$SHAPENET6D_CACHE/<hash of the URL>/<name>/``, as ``generator.formats.remote.default_cache_dir``): ``models/``
(the model folder's files), ``bop_export.json``, each split's ``key_to_shard.json``, fetched once and again only
when the listing shows another size or version (ETag / mtime); each split folder there holds ``.remote.json``
(``{"url", "layout": "bop-webdataset"}``), so that opening the cache folder itself (``open_any(path)``, the
trainer's DataLoader workers) reads the tars at that URL. No tar is copied: ``RemoteTars`` lists a split's tars
(one listing per open), ``scan_tar`` builds a tar's member offset index from its headers alone, read through
``RangedFile`` (ranged reads of ``SCAN_BLOCK`` bytes from each header; the data of large members is skipped), and
keeps the small JSON members (``camera.json``, ``gt.json``, ``gt_info.json``: the annotations) it meets; the index
and those JSON texts are cached in the split's ``.tar_index/`` as for local tars. A frame is then one ranged read
spanning its members (``RangedFile.prefetch``). ``RemoteTars.bytes_read`` / ``requests`` count what was read.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import tarfile
from pathlib import Path
from typing import Any

from generator.formats.layout import ShardFormatError
from generator.formats.remote import (
    REMOTE_MARKER,
    RemoteStore,
    _client_error,
    _stamp,
    _timeouts,
    default_cache_dir,
    remote_error,
)

__all__ = ["INLINE_MEMBERS", "SCAN_BLOCK", "WEB_LAYOUT", "RangedFile", "RemoteTars", "mirror_webdataset",
           "remote_webdataset_url", "scan_tar"]

WEB_LAYOUT = "bop-webdataset"
_ROOT_LAYOUT = "bop"
INLINE_MEMBERS = ("camera.json", "gt.json", "gt_info.json")  # kept in the cached index (the annotations)
INLINE_MAX = 1 << 16  # bytes: larger JSON members are read when needed
SCAN_BLOCK = 1 << 13  # bytes per ranged read of a header scan
COALESCE_GAP = 1 << 16  # members of one frame read in one request when the bytes between them are at most this
STAMPS_FILE = ".remote_stamps.json"
_TAR = re.compile(r"^shard-(\d+)\.tar$")


def remote_webdataset_url(folder: str | os.PathLike) -> str | None:
    """The URL of the folder of tars that ``folder`` is the read cache of (its ``.remote.json``), else None."""
    try:
        d = json.loads((Path(folder) / REMOTE_MARKER).read_text())
        return str(d["url"]) if d.get("layout") == WEB_LAYOUT else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def _url_to_fs(url: str) -> tuple[Any, str]:
    try:
        import fsspec
    except ImportError as e:
        raise ShardFormatError(f"{url}: reading BOP-webdataset shards by URL needs fsspec (and s3fs for s3://): "
                               "pip install 'shapenet6d-factory[remote]'") from e
    try:
        fs, path = fsspec.core.url_to_fs(url, **_timeouts(url))
    except (ImportError, ValueError) as e:
        raise ShardFormatError(f"{url}: no file system for this URL: {e}") from e
    except Exception as e:  # a backend that checks its settings when it is built
        raise remote_error(url, "open", e) from e
    return fs, path.rstrip("/")


class RemoteTars:
    """One folder at a URL (a split of tars, or the dataset's root): its listing and ranged reads of its files.
    Pickles as its URL (the file system is made again in the process that unpickles it)."""

    def __init__(self, url: str) -> None:
        self.url = url.rstrip("/")
        self.fs, self.path = _url_to_fs(self.url)
        self.bytes_read = 0
        self.requests = 0

    def __getstate__(self) -> dict[str, Any]:
        return {"url": self.url}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["url"])

    def entries(self, sub: str = "") -> dict[str, dict[str, Any]]:
        """Name -> ``{"type": "file"|"directory", "size", "stamp"}`` of what is directly in the folder (or its
        subfolder ``sub``); {} when there is nothing."""
        where = f"{self.path}/{sub}" if sub else self.path
        try:
            self.fs.invalidate_cache(where)
            found = self.fs.ls(where, detail=True)
        except FileNotFoundError:
            return {}
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{sub}" if sub else self.url, "list", e) from e
        out = {}
        for info in found:
            name = str(info.get("name", "")).rstrip("/").rsplit("/", 1)[-1]
            if name and name not in (".", ".."):
                kind = "directory" if info.get("type") == "directory" else "file"
                out[name] = {"type": kind, "size": int(info.get("size") or 0), "stamp": _stamp(info)}
        return out

    def tars(self) -> dict[str, tuple[int, str]]:
        """``shard-NNNNNN.tar`` -> (size, stamp) of the tars in the folder."""
        return {n: (e["size"], e["stamp"]) for n, e in sorted(self.entries().items())
                if e["type"] == "file" and _TAR.match(n)}

    def cat(self, name: str, start: int, end: int) -> bytes:
        """Bytes ``[start, end)`` of the file ``name``: one ranged read."""
        try:
            data = self.fs.cat_file(f"{self.path}/{name}", start=start, end=end)
        except FileNotFoundError as e:
            raise ShardFormatError(f"{self.url}/{name}: missing") from e
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{name}", "read", e) from e
        self.bytes_read += len(data)
        self.requests += 1
        return bytes(data)

    def open(self, name: str, size: int, block: int = 0) -> RangedFile:
        return RangedFile(self, name, size, block)


class RangedFile:
    """A read-only, seekable file over ``RemoteTars.cat``: a read outside the buffer fetches ``[pos, pos +
    max(n, block))`` (``block`` 0: exactly what is read); ``prefetch`` fills the buffer with one request."""

    def __init__(self, tars: RemoteTars, name: str, size: int, block: int = 0) -> None:
        self.tars, self.name, self.size, self.block = tars, name, int(size), int(block)
        self.pos = 0
        self._start, self._buf = 0, b""

    def __enter__(self) -> RangedFile:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._buf = b""

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.pos

    def seek(self, offset: int, whence: int = 0) -> int:
        base = {0: 0, 1: self.pos, 2: self.size}[whence]
        self.pos = max(0, base + int(offset))
        return self.pos

    def read(self, n: int | None = -1) -> bytes:
        n = self.size - self.pos if n is None or n < 0 else min(int(n), self.size - self.pos)
        if n <= 0:
            return b""
        s, e = self.pos, self.pos + n
        end = self._start + len(self._buf)
        if self._start <= s < end < e:  # the buffer's tail: fetch only what follows it
            more = self.tars.cat(self.name, end, min(self.size, max(e, end + self.block)))
            self._start, self._buf = s, self._buf[s - self._start:] + more
        elif not (self._start <= s and e <= end):
            self._start, self._buf = s, self.tars.cat(self.name, s, min(self.size, max(e, s + self.block)))
        out = self._buf[s - self._start: e - self._start]
        self.pos += len(out)
        return out

    def prefetch(self, spans: list[tuple[int, int]]) -> None:
        """Fetch the members ``(offset, size)`` in one request when little lies between them (``COALESCE_GAP``);
        else leave them to be read one by one."""
        spans = [(int(o), int(s)) for o, s in spans if s > 0]
        if len(spans) < 2:
            return
        lo, hi = min(o for o, _ in spans), min(self.size, max(o + s for o, s in spans))
        if hi - lo - sum(s for _, s in spans) <= COALESCE_GAP:
            self._start, self._buf = lo, self.tars.cat(self.name, lo, hi)


def scan_tar(f: RangedFile, where: str) -> tuple[dict[str, tuple[int, int]], dict[str, str]]:
    """(``member name -> (data offset, size)`` of the regular files, ``{name: text}`` of the ``INLINE_MEMBERS``
    up to ``INLINE_MAX`` bytes) of a tar read through ``f`` (blocks of ``SCAN_BLOCK``: the headers, and the small
    members right after them)."""
    out: dict[str, tuple[int, int]] = {}
    texts: dict[str, str] = {}
    try:
        with tarfile.open(fileobj=f, mode="r:") as tf:  # type: ignore[arg-type]
            for m in tf:
                if not m.isfile():
                    continue
                out[m.name] = (int(m.offset_data), int(m.size))
                if m.name.endswith(INLINE_MEMBERS) and m.size <= INLINE_MAX:
                    f.seek(m.offset_data)
                    data = f.read(m.size)
                    if len(data) == m.size:
                        try:
                            texts[m.name] = data.decode("utf-8")
                        except UnicodeDecodeError:
                            pass  # read again (and reported) when needed
    except (tarfile.TarError, OSError) as e:
        from generator.formats.ply import BopFormatError

        raise BopFormatError(f"{where}: not a readable tar ({type(e).__name__}: {e})") from e
    return out, texts


# ----------------------------------------------------------------------------------------------- the mirror
def _files(entries: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {n: e for n, e in entries.items() if e["type"] == "file"}


def _fetch(store: RemoteStore, rel: str, e: dict[str, Any], stamps: dict[str, str]) -> None:
    local = store.cache / rel
    if local.is_file() and local.stat().st_size == e["size"] and stamps.get(rel) == e["stamp"]:
        return
    store.fetch(rel, e["size"], refresh=True)
    stamps[rel] = e["stamp"]


def mirror_webdataset(url: str, *, models: str = "models", cache_dir: str | os.PathLike | None = None) -> Path | None:
    """The local read cache folder of the BOP-webdataset shards at ``url`` (module docstring), brought up to date:
    for the URL of a split (``.../train_pbr_web``, its models beside it) ``<cache>/<root name>/<split>``, for a
    dataset root with split folders of tars ``<cache>/<root name>``, for a folder of tars holding its own
    ``models/`` ``<cache>/<its name>``. None when the URL holds our dataset (``dataset.json``) instead. Raises
    ``ShardFormatError`` (one line naming the URL) when it holds neither."""
    url = url.rstrip("/")
    here = RemoteTars(url)
    top = here.entries()
    if "dataset.json" in _files(top):
        return None
    dirs = {n for n, e in top.items() if e["type"] == "directory"}
    has_tars = any(_TAR.match(n) for n in _files(top))
    if has_tars and models not in dirs and "/" in url.split("://", 1)[-1]:
        root_url, split_names = url.rsplit("/", 1)[0], [url.rsplit("/", 1)[1]]
        root = RemoteTars(root_url)
        top = root.entries()
    elif has_tars:
        root_url, split_names, root = url, [], here
    else:
        root_url, root = url, here
        split_names = [d for d in sorted(dirs) if not d.startswith((".", models))
                       and any(_TAR.match(n) for n in _files(root.entries(d)))]
        if not split_names:
            raise ShardFormatError(f"{url}: no dataset here: neither our dataset.json nor BOP-webdataset shards "
                                   "(shard-NNNNNN.tar here or in its split folders)")
    name = root_url.rsplit("/", 1)[-1] or "bop"
    base = Path(cache_dir) if cache_dir is not None else default_cache_dir(root_url)
    store = RemoteStore(root_url, base / name)
    stamps_path = store.cache / STAMPS_FILE
    try:
        stamps = json.loads(stamps_path.read_text())
        stamps = stamps if isinstance(stamps, dict) else {}
    except (OSError, ValueError):
        stamps = {}
    files = _files(top)
    if "bop_export.json" in files:
        _fetch(store, "bop_export.json", files["bop_export.json"], stamps)
    for n, e in sorted(_files(root.entries(models)).items()):
        if not n.startswith("."):
            _fetch(store, f"{models}/{n}", e, stamps)
    for s in split_names or [""]:
        sdir = store.cache / s if s else store.cache
        sdir.mkdir(parents=True, exist_ok=True)
        sf = _files(root.entries(s)) if s else files
        rel = f"{s}/key_to_shard.json" if s else "key_to_shard.json"
        if "key_to_shard.json" in sf:
            _fetch(store, rel, sf["key_to_shard.json"], stamps)
        else:
            (store.cache / rel).unlink(missing_ok=True)
        _write_json(sdir / REMOTE_MARKER, {"url": f"{root_url}/{s}" if s else root_url, "layout": WEB_LAYOUT})
    if split_names:
        _write_json(store.cache / REMOTE_MARKER, {"url": root_url, "layout": _ROOT_LAYOUT})
    _write_json(stamps_path, stamps)
    return store.cache / split_names[0] if has_tars and split_names else store.cache
