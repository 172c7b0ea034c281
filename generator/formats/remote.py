"""Datasets in object storage (``s3://``, ``gs://``, ``http(s)://``, any fsspec URL): a read cache and shard upload.

Reading (``open_dataset(url)`` -> ``RemoteDataset``): ``dataset.json`` (a few KB) is fetched on every open, the
``objects.json`` it names when the cached one is not that file (version 3), the files under ``models/`` once,
and a shard's ``manifest.json`` when the shard is listed; frames, ``annotations.npz`` and ``scenes.json`` are
fetched on first use. Fetched files live in a local cache folder that mirrors the dataset's
layout (``$SHAPENET6D_CACHE/<hash of the URL>/``, default ``~/.cache/shapenet6d/``), so everything else -- the
checks, the decoders, ``verify``, ``export-bop``, the trainer -- reads local files as for a local dataset. A cached
file whose size differs from what the manifest lists (the shard was migrated, a download was cut) is fetched again;
downloads go to a temporary name and are renamed, so concurrent readers (DataLoader workers) never see half a file.

Completeness is the same rule as on disk: a shard is complete iff ``shards/shard-NNNNNN/manifest.json`` exists.
``upload_shard`` uploads every other file of a finished local shard first and the manifest last, so a shard whose
upload was cut off has no manifest, is invisible to readers and is rendered and uploaded again.

Needs ``fsspec`` (and ``s3fs`` for ``s3://``, ``gcsfs`` for ``gs://``): ``pip install 'shapenet6d-factory[remote]'``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
from pathlib import Path
from typing import Any

from generator.formats.layout import DATASET_FILE, MANIFEST_FILE, SHARDS_DIR, ShardFormatError

__all__ = ["RemoteAccessError", "RemoteStore", "cached_url", "default_cache_dir", "fetch_dataset_info", "is_url",
           "model_files", "remote_error", "upload_dataset_files", "upload_shard"]

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_MANIFEST = re.compile(rf"^{SHARDS_DIR}/(shard-\d{{6}})/{re.escape(MANIFEST_FILE)}$")
CACHE_ENV = "SHAPENET6D_CACHE"
#: In a cache folder: ``{"url": ...}``, so that opening the folder itself (``open_dataset(cache)``, e.g. by code that
#: only handles paths) reads the dataset at that URL through it, as ``open_dataset(url)`` does.
REMOTE_MARKER = ".remote.json"


def cached_url(folder: Any) -> str | None:
    """The URL a local folder is the read cache of (its ``REMOTE_MARKER``), else None."""
    try:
        return str(json.loads((Path(folder) / REMOTE_MARKER).read_text())["url"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


#: Seconds a connection attempt or a read of object storage may wait before the client retries or fails (no
#: request waits forever; s3fs / botocore retry a few times on top of this).
NETWORK_TIMEOUT_S = 60


def _timeouts(url: str) -> dict[str, Any]:
    """Explicit per-request deadlines for the backends that take them (s3fs via botocore; aiohttp for http(s))."""
    scheme = url.split("://", 1)[0].lower()
    if scheme in ("s3", "s3a"):
        return {"config_kwargs": {"connect_timeout": NETWORK_TIMEOUT_S, "read_timeout": NETWORK_TIMEOUT_S}}
    if scheme in ("http", "https"):
        import aiohttp

        return {"client_kwargs": {"timeout": aiohttp.ClientTimeout(total=None, connect=NETWORK_TIMEOUT_S,
                                                                   sock_read=NETWORK_TIMEOUT_S)}}
    return {}


#: What to set for a backend's credentials, by URL scheme (the one-line errors name it).
_CREDENTIALS = {
    "s3": "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE, ~/.aws/credentials)",
    "gs": "GOOGLE_APPLICATION_CREDENTIALS (a service-account key file) or `gcloud auth application-default login`",
    "gcs": "GOOGLE_APPLICATION_CREDENTIALS (a service-account key file) or `gcloud auth application-default login`",
    "az": "AZURE_STORAGE_ACCOUNT_NAME and AZURE_STORAGE_ACCOUNT_KEY (or AZURE_STORAGE_CONNECTION_STRING)",
    "abfs": "AZURE_STORAGE_ACCOUNT_NAME and AZURE_STORAGE_ACCOUNT_KEY (or AZURE_STORAGE_CONNECTION_STRING)",
}
_ENDPOINT = {"s3": "AWS_ENDPOINT_URL (or FSSPEC_S3_ENDPOINT_URL) and AWS_DEFAULT_REGION"}


class RemoteAccessError(ShardFormatError):
    """A dataset URL cannot be reached: missing credentials, an unknown endpoint, no permission, a network error.
    One line naming the URL and the setting to fix (a ``ShardFormatError``: every reader already reports those)."""


def remote_error(where: str, verb: str, e: BaseException) -> RemoteAccessError:
    """The one-line error for an exception of an object-storage client (botocore, google-auth, aiohttp, fsspec)
    while ``verb``-ing ``where`` (a URL)."""
    scheme = where.split("://", 1)[0].lower().replace("s3a", "s3")
    name = type(e).__name__
    names = {c.__name__ for c in type(e).__mro__}
    first = (str(e).strip().splitlines() or [name])[0]
    if names & {"NoCredentialsError", "PartialCredentialsError", "DefaultCredentialsError", "CredentialRetrievalError",
                "NoAuthTokenError", "ClientAuthenticationError"} or ("credentials" in first.lower() and not isinstance(
                    e, PermissionError)):
        setting = _CREDENTIALS.get(scheme, "the credentials of this URL's file system")
        return RemoteAccessError(f"{where}: cannot {verb}: no credentials for {scheme}:// ({first}); set {setting}")
    if names & {"EndpointConnectionError", "ConnectTimeoutError", "ConnectionClosedError", "ClientConnectorError",
                "ServerTimeoutError", "ConnectionError", "TimeoutError", "ProxyConnectionError", "InvalidRegionError",
                "NoRegionError"}:
        setting = _ENDPOINT.get(scheme, "the endpoint of this URL's file system")
        return RemoteAccessError(f"{where}: cannot {verb}: cannot reach the storage endpoint ({first}); check the "
                                 f"network and {setting}")
    if isinstance(e, PermissionError) or names & {"AccessDenied", "Forbidden"} or "AccessDenied" in first:
        setting = _CREDENTIALS.get(scheme, "the credentials of this URL's file system")
        return RemoteAccessError(f"{where}: cannot {verb}: permission denied ({first}); the credentials in "
                                 f"{setting.split(' (')[0]} need read{'/write' if verb == 'upload' else ''} access "
                                 "to this bucket and prefix")
    if isinstance(e, FileNotFoundError):
        return RemoteAccessError(f"{where}: missing")
    return RemoteAccessError(f"{where}: cannot {verb}: {name}: {first}")


def _client_error(e: BaseException) -> bool:
    """An exception of an object-storage client that ``RemoteStore`` turns into a one-line ``RemoteAccessError``:
    OSError and whatever a backend raises that is not one (botocore's NoCredentialsError, google-auth's errors,
    ...); not KeyboardInterrupt / SystemExit, not the project's own errors."""
    return isinstance(e, Exception) and not isinstance(e, ShardFormatError)


def is_url(root: Any) -> bool:
    """``root`` names a dataset by URL (``s3://...``, ``gs://...``, ``https://...``, ``memory://...``), not a folder."""
    return isinstance(root, str) and _URL.match(root) is not None and not root.startswith("file://")


def default_cache_dir(url: str) -> Path:
    base = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "shapenet6d")
    return base / hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:16]


def _stamp(info: dict[str, Any]) -> str:
    """What a listing says of an object's version besides its size: S3's ETag, else a modification time (GCS,
    HTTP, local and memory file systems name it differently); "" when the backend says nothing."""
    for k in ("ETag", "etag", "md5Hash", "LastModified", "last_modified", "mtime", "updated", "created"):
        if info.get(k) not in (None, ""):
            return f"{k}={info[k]}"
    return ""


class RemoteStore:
    """A dataset URL, its fsspec file system and a local mirror folder (``cache``)."""

    def __init__(self, url: str, cache_dir: str | os.PathLike | None = None) -> None:
        try:
            import fsspec
        except ImportError as e:
            raise ShardFormatError(f"{url}: reading or writing a dataset by URL needs fsspec (and s3fs for s3://): "
                                   "pip install 'shapenet6d-factory[remote]'") from e
        self.url = url.rstrip("/")
        try:
            self.fs, self.path = fsspec.core.url_to_fs(self.url, **_timeouts(self.url))
        except (ImportError, ValueError) as e:
            raise ShardFormatError(f"{url}: no file system for this URL: {e}") from e
        except Exception as e:  # a backend that checks its settings when it is built (a malformed endpoint, ...)
            raise remote_error(url, "open", e) from e
        self.path = self.path.rstrip("/")
        self.cache = Path(cache_dir) if cache_dir is not None else default_cache_dir(self.url)
        self.cache.mkdir(parents=True, exist_ok=True)
        marker = self.cache / REMOTE_MARKER
        if not marker.is_file():
            tmp = marker.with_name(f"{marker.name}.{secrets.token_hex(4)}.tmp")
            tmp.write_text(json.dumps({"url": self.url}))
            os.replace(tmp, marker)

        self.stamps: dict[str, str] = {}  # rel -> what the last listing said of its version (ETag, mtime)

    def remote(self, rel: str) -> str:
        return f"{self.path}/{rel}"

    def exists(self, rel: str) -> bool:
        try:
            self.fs.invalidate_cache(self.remote(rel))  # another worker may have written it since
            return bool(self.fs.exists(self.remote(rel)))
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{rel}", "reach", e) from e

    def fetch(self, rel: str, size: int | None = None, *, refresh: bool = False) -> Path:
        """The local copy of ``rel`` (a path already checked as safe), downloaded unless cached with ``size``."""
        local = self.cache / rel
        if not refresh and local.is_file() and (size is None or local.stat().st_size == size):
            return local
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(f".{local.name}.part-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            self.fs.get_file(self.remote(rel), str(tmp))
            os.replace(tmp, local)
        except FileNotFoundError as e:
            raise ShardFormatError(f"{self.url}/{rel}: missing") from e
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{rel}", "download", e) from e
        finally:
            tmp.unlink(missing_ok=True)
        return local

    def listing(self, prefix: str) -> dict[str, int]:
        """Every object under ``prefix`` (relative path -> size in bytes)."""
        try:
            self.fs.invalidate_cache(self.remote(prefix))
            found = self.fs.find(self.remote(prefix), detail=True)
        except FileNotFoundError:
            return {}
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{prefix}", "list", e) from e
        out = {}
        n = len(self.path) + 1
        for p, info in found.items():
            p = p.lstrip("/") if not self.path.startswith("/") else p
            if info.get("type", "file") == "file" and p.startswith(self.path + "/"):
                out[p[n:]] = int(info.get("size") or 0)
                self.stamps[p[n:]] = _stamp(info)
        return out

    def size(self, rel: str) -> int | None:
        """The size of ``rel`` in the store, None when it is not there (its stamp goes to ``stamps``)."""
        try:
            self.fs.invalidate_cache(self.remote(rel))
            info = self.fs.info(self.remote(rel))
        except FileNotFoundError:
            return None
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{rel}", "reach", e) from e
        self.stamps[rel] = _stamp(info)
        return int(info.get("size") or 0)

    def complete_shards(self) -> tuple[dict[str, int], dict[str, dict[str, int]]]:
        """``({shard folder name: manifest size}, {shard folder name: {file: size}})`` of every shard prefix."""
        manifests: dict[str, int] = {}
        files: dict[str, dict[str, int]] = {}
        for rel, size in self.listing(SHARDS_DIR).items():
            parts = rel.split("/")
            if len(parts) >= 3 and parts[1].startswith("shard-"):
                files.setdefault(parts[1], {})["/".join(parts[2:])] = size
            m = _MANIFEST.match(rel)
            if m:
                manifests[m.group(1)] = size
        return manifests, files

    def put_file(self, local: Path, rel: str) -> None:
        try:
            self.fs.put_file(str(local), self.remote(rel))
        except Exception as e:
            if not _client_error(e):
                raise
            raise remote_error(f"{self.url}/{rel}", "upload", e) from e


def fetch_dataset_info(store: RemoteStore) -> dict[str, Any]:
    """``dataset.json`` fetched (always: it is small and says what changed) and, for version 3, the
    ``objects.json`` it names fetched only when the cached copy is not the named one (its size, then its SHA-256);
    returns the checked, merged record (``generator.formats.dataset_info.read_dataset_info``)."""
    import hashlib

    from generator.formats.dataset_info import OBJECTS_FILE, read_dataset_info, read_dataset_record

    store.fetch(DATASET_FILE, refresh=True)
    rec = read_dataset_record(store.cache)
    if isinstance(rec, dict) and isinstance(rec.get("objects_file"), dict):
        want = rec["objects_file"]
        local = store.fetch(OBJECTS_FILE, want["size"])
        if hashlib.sha256(local.read_bytes()).hexdigest() != want["sha256"]:  # same size, other bytes
            store.fetch(OBJECTS_FILE, want["size"], refresh=True)
    return read_dataset_info(store.cache)


def model_files(info: dict[str, Any]) -> list[tuple[str, int | None]]:
    """Files under ``models/`` a dataset needs: all listed ones (``dataset.json`` version 2), else each object's
    mesh, collision shape and texture (sizes unknown)."""
    if "files" in info:
        return [(e["path"], int(e["size"])) for e in info["files"]]
    rels = {o[k] for o in info["objects"] for k in ("mesh", "collision", "texture") if o.get(k)}
    return [(r, None) for r in sorted(rels)]


def upload_shard(store: RemoteStore, shard_dir: Path) -> None:
    """Upload a complete local shard folder: every file but the manifest first, then the manifest."""
    rel_dir = f"{SHARDS_DIR}/{shard_dir.name}"
    files = sorted(p for p in shard_dir.rglob("*") if p.is_file() and p != shard_dir / MANIFEST_FILE)
    for p in files:
        store.put_file(p, f"{rel_dir}/{p.relative_to(shard_dir).as_posix()}")
    store.put_file(shard_dir / MANIFEST_FILE, f"{rel_dir}/{MANIFEST_FILE}")


def upload_dataset_files(store: RemoteStore, root: Path, info: dict[str, Any]) -> None:
    """Upload ``models/``, ``objects.json`` (version 3) and then ``dataset.json`` (last: a dataset is there once its
    ``dataset.json`` is)."""
    from generator.formats.dataset_info import OBJECTS_FILE

    for rel, _ in model_files(info):
        store.put_file(root / rel, rel)
    if "objects_file" in info:
        store.put_file(root / OBJECTS_FILE, OBJECTS_FILE)
    store.put_file(root / DATASET_FILE, DATASET_FILE)
