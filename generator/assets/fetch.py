"""Checksum-verified, resumable downloads of the HDRI manifest (``hdri_manifest/*.json``), stdlib only.

``download(url, dest, sha256=...)``:

- an existing ``dest`` whose sha256 matches is skipped (``status="cached"``, no request made); one that does not
  match is deleted and fetched again;
- data goes to ``dest + ".part"``; a ``.part`` left by an interrupted run is resumed with an HTTP
  ``Range: bytes=N-`` request (a server answering 200 instead of 206 restarts it from zero); a connection that
  breaks mid-transfer is retried the same way, up to ``retries`` times;
- the finished file is hashed; on a mismatch the ``.part`` is deleted and ``ChecksumMismatchError`` raised: a file
  that fails verification never reaches ``dest``.

Manifest entries with ``"sha256": null`` are verified trust-on-first-use: the first download records the
checksum in ``<dest_dir>/checksums.json`` (and says so in the result's ``note``); later runs verify against that
record. Put the recorded value into the manifest to pin it.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import re
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ChecksumMismatchError",
    "DownloadError",
    "DownloadResult",
    "FetchReport",
    "ManifestEntry",
    "default_manifest_path",
    "download",
    "fetch_manifest",
    "load_manifest",
    "sha256_file",
]

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_RETRY_HTTP = (408, 425, 429, 500, 502, 503, 504)
USER_AGENT = "shapenet6d-factory/0.1 (+asset fetcher; urllib)"


class DownloadError(RuntimeError):
    """A download failed for good (HTTP error, network down after all retries, bad URL)."""


class ChecksumMismatchError(DownloadError):
    """The downloaded bytes do not have the expected sha256; the partial file has been deleted."""


@dataclass(frozen=True)
class ManifestEntry:
    """One downloadable asset. ``sha256`` is None when not known yet (see module docstring)."""

    id: str
    url: str
    sha256: str | None
    resolution: str
    license: str
    format: str = "exr"
    page: str | None = None

    @property
    def filename(self) -> str:
        return self.url.rstrip("/").rsplit("/", 1)[-1]


@dataclass(frozen=True)
class DownloadResult:
    """``status``: ``downloaded`` (from zero), ``resumed`` (continued a ``.part``) or ``cached`` (already there
    and verified, nothing fetched). ``bytes_fetched``: body bytes received in this call."""

    path: str
    sha256: str
    status: str
    bytes_fetched: int
    note: str = ""


@dataclass
class FetchReport:
    results: dict[str, DownloadResult] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failures


def default_manifest_path() -> Path:
    """``hdri_manifest/polyhaven.json`` of the installed project."""
    import hdri_manifest

    return Path(hdri_manifest.__file__).resolve().parent / "polyhaven.json"


def load_manifest(path: str | os.PathLike) -> list[ManifestEntry]:
    """Parse and validate a manifest (schema in ``hdri_manifest/README.md``).

    Raises:
        ValueError: missing fields, duplicate ids, non-http(s) URLs, malformed sha256.
    """
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    items = doc.get("hdris") if isinstance(doc, dict) else doc
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a list under 'hdris'")
    out: list[ManifestEntry] = []
    seen: set[str] = set()
    for i, it in enumerate(items):
        where = f"{path}: entry {i}"
        try:
            e = ManifestEntry(
                id=str(it["id"]), url=str(it["url"]), sha256=it.get("sha256"), resolution=str(it["resolution"]),
                license=str(it["license"]), format=str(it.get("format", "exr")), page=it.get("page"),
            )
        except (KeyError, TypeError) as err:
            raise ValueError(f"{where}: missing field {err}") from err
        if e.id in seen:
            raise ValueError(f"{where}: duplicate id {e.id!r}")
        seen.add(e.id)
        if not e.url.startswith(("https://", "http://")):
            raise ValueError(f"{where} ({e.id}): url must be http(s), got {e.url!r}")
        if e.sha256 is not None and not _HEX64.match(str(e.sha256)):
            raise ValueError(f"{where} ({e.id}): sha256 must be 64 lower-case hex digits or null")
        out.append(e)
    return out


def sha256_file(path: str | os.PathLike, chunk_size: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(chunk_size), b""):
            h.update(chunk)
    return h.hexdigest()


def _content_range_start(value: str | None) -> int | None:
    m = re.match(r"bytes (\d+)-\d+/(\d+|\*)", value or "")
    return int(m.group(1)) if m else None


def download(
    url: str,
    dest: str | os.PathLike,
    *,
    sha256: str | None = None,
    timeout: float = 30.0,
    retries: int = 3,
    retry_wait_s: float = 1.0,
    chunk_size: int = 1 << 16,
    on_progress: Callable[[int, int | None], None] | None = None,
) -> DownloadResult:
    """Download ``url`` to ``dest`` (see module docstring for caching, resume and verification).

    Args:
        sha256: expected lower-case hex digest, or None to accept any content (the digest is returned).
        retries: extra attempts after a broken connection / retryable HTTP status, each resuming the ``.part``.
        on_progress: called as ``(bytes_so_far, total_or_None)`` after each chunk.

    Raises:
        ChecksumMismatchError: the finished download's digest differs (its ``.part`` is deleted).
        DownloadError: non-retryable HTTP error, or still failing after ``retries``.
    """
    if not url.startswith(("https://", "http://")):
        raise DownloadError(f"refusing non-http(s) url {url!r}")
    dest = Path(dest)
    part = dest.with_name(dest.name + ".part")
    if dest.is_file():
        digest = sha256_file(dest)
        if sha256 is None or digest == sha256:
            return DownloadResult(str(dest), digest, "cached", 0, "" if sha256 else "not verified: no checksum known")
        dest.unlink()  # corrupted or stale copy on disk: fetch again

    dest.parent.mkdir(parents=True, exist_ok=True)
    start_offset = part.stat().st_size if part.is_file() else 0
    fetched = 0
    last_error = ""
    for attempt in range(retries + 1):
        if attempt:
            time.sleep(retry_wait_s * attempt)
        offset = part.stat().st_size if part.is_file() else 0
        headers = {"User-Agent": USER_AGENT}
        if offset:
            headers["Range"] = f"bytes={offset}-"
        req = urllib.request.Request(url, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                if offset and resp.status == 206 and _content_range_start(resp.headers.get("Content-Range")) == offset:
                    mode = "ab"
                else:  # 200: the server ignored the range, start over
                    mode, offset = "wb", 0
                length = resp.headers.get("Content-Length")
                expected_total = offset + int(length) if length is not None else None
                got = 0
                with open(part, mode) as f:
                    while True:
                        chunk = resp.read(chunk_size)
                        if not chunk:
                            break
                        f.write(chunk)
                        got += len(chunk)
                        fetched += len(chunk)
                        if on_progress:
                            on_progress(offset + got, expected_total)
                if expected_total is not None and offset + got < expected_total:
                    raise http.client.IncompleteRead(b"", expected_total - offset - got)
            break
        except urllib.error.HTTPError as e:
            if e.code == 416 and offset:
                # Range not satisfiable: the .part is already complete (or longer than the file). Verify below;
                # without a checksum we cannot tell, so start over.
                if sha256 is not None and sha256_file(part) == sha256:
                    break
                part.unlink(missing_ok=True)
                last_error = "HTTP 416 for a stale partial file"
                continue
            if e.code in _RETRY_HTTP:
                last_error = f"HTTP {e.code} {e.reason}"
                continue
            raise DownloadError(f"{url}: HTTP {e.code} {e.reason}") from e
        except (urllib.error.URLError, http.client.HTTPException, ConnectionError, TimeoutError, OSError) as e:
            last_error = f"{type(e).__name__}: {e}"  # keep the .part: the next attempt resumes it
            continue
    else:
        raise DownloadError(f"{url}: failed after {retries + 1} attempts ({last_error}); partial data kept in {part}")

    digest = sha256_file(part)
    if sha256 is not None and digest != sha256:
        part.unlink(missing_ok=True)
        raise ChecksumMismatchError(
            f"{url}: sha256 mismatch (expected {sha256}, got {digest}); the download was deleted. The file changed "
            "upstream or the transfer was corrupted: re-run, and update the manifest only if upstream changed."
        )
    os.replace(part, dest)
    return DownloadResult(str(dest), digest, "resumed" if start_offset else "downloaded", fetched)


def _progress_bar(desc: str, enabled: bool) -> tuple[Any, Callable[[int, int | None], None] | None]:
    if not enabled:
        return None, None
    try:
        from generator.progress import tqdm  # a bar on a terminal, else periodic lines
    except ImportError:
        return None, None
    bar = tqdm(desc=desc, unit="B", unit_scale=True, leave=False)

    def update(done: int, total: int | None) -> None:
        if total is not None and bar.total != total:
            bar.total = total
        bar.n = done
        bar.refresh()

    return bar, update


def fetch_manifest(
    manifest: str | os.PathLike | Sequence[ManifestEntry],
    dest_dir: str | os.PathLike,
    *,
    ids: Sequence[str] | None = None,
    progress: bool = True,
    **download_kwargs: Any,
) -> FetchReport:
    """Download every entry (or those in ``ids``) into ``dest_dir`` as ``<filename from url>``.

    One failing entry never stops the others; failures are in the report. Unknown checksums are recorded in
    ``<dest_dir>/checksums.json`` on first download and verified against that record afterwards.
    """
    entries = load_manifest(manifest) if isinstance(manifest, str | os.PathLike) else list(manifest)
    if ids:
        unknown = set(ids) - {e.id for e in entries}
        if unknown:
            raise ValueError(f"ids not in the manifest: {sorted(unknown)}")
        entries = [e for e in entries if e.id in set(ids)]
    dest_dir = Path(dest_dir)
    dest_dir.mkdir(parents=True, exist_ok=True)
    record_path = dest_dir / "checksums.json"
    recorded: dict[str, str] = json.loads(record_path.read_text()) if record_path.is_file() else {}

    report = FetchReport()
    for e in entries:
        expected = e.sha256 or recorded.get(e.filename)
        bar, cb = _progress_bar(e.id, progress)
        try:
            res = download(e.url, dest_dir / e.filename, sha256=expected, on_progress=cb, **download_kwargs)
        except DownloadError as err:
            report.failures[e.id] = str(err)
            continue
        finally:
            if bar is not None:
                bar.close()
        if e.sha256 is None and e.filename not in recorded:
            recorded[e.filename] = res.sha256
            tmp = record_path.with_name(f".{record_path.name}.tmp{os.getpid()}")
            tmp.write_text(json.dumps(recorded, indent=1, sort_keys=True))
            os.replace(tmp, record_path)
            res = DownloadResult(
                res.path, res.sha256, res.status, res.bytes_fetched,
                f"sha256 not in the manifest: recorded {res.sha256} in {record_path} on first download "
                "(add it to the manifest to pin it)",
            )
        elif e.sha256 is None:
            res = DownloadResult(res.path, res.sha256, res.status, res.bytes_fetched,
                                 f"verified against the checksum recorded in {record_path}")
        report.results[e.id] = res
    return report
