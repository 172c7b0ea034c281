"""Downloads (generator.assets.fetch) against a local HTTP server on 127.0.0.1 — never the internet.

The server is a tiny ``http.server`` handler that supports ``Range: bytes=N-`` (206 / 416), and can be told to
cut a response in half once, to ignore ranges, or to serve corrupted bytes. Order: manifest schema (the shipped
Poly Haven manifest included), a plain download, skip when verified, corruption, resume of a ``.part``, a broken
connection retried with a range, a server without range support, trust-on-first-use checksums, errors, the CLI.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import socket
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from generator.assets.fetch import (
    ChecksumMismatchError,
    DownloadError,
    ManifestEntry,
    default_manifest_path,
    download,
    fetch_manifest,
    load_manifest,
    sha256_file,
)

PAYLOAD = np.random.default_rng(0).integers(0, 256, 200_000, dtype=np.uint8).tobytes()
SHA = hashlib.sha256(PAYLOAD).hexdigest()
FAST = {"timeout": 5.0, "retry_wait_s": 0.0}


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        srv = self.server
        rng_header = self.headers.get("Range")
        srv.log.append((self.path, rng_header))
        name = self.path.lstrip("/")
        mode = srv.modes.get(name, "normal")
        data = srv.files.get(name)
        if data is None:
            self.send_error(404, "not found")
            return
        if mode == "corrupt":
            data = bytes(b ^ 0xFF for b in data[:10]) + data[10:]
        start, status = 0, 200
        if rng_header and mode != "norange":
            m = re.fullmatch(r"bytes=(\d+)-", rng_header)
            start = int(m.group(1))
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            status = 206
        body = data[start:]
        self.send_response(status)
        if status == 206:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        if mode == "truncate_once" and name not in srv.truncated:
            srv.truncated.add(name)
            self.wfile.write(body[: len(body) // 2])  # then the connection closes: the client sees a short body
            return
        self.wfile.write(body)

    def log_message(self, *args) -> None:  # keep test output clean
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.files: dict[str, bytes] = {}
        self.modes: dict[str, str] = {}
        self.log: list[tuple[str, str | None]] = []
        self.truncated: set[str] = set()

    def url(self, name: str) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/{name}"


@pytest.fixture
def server() -> Iterator[_Server]:
    srv = _Server()
    srv.files["a_1k.exr"] = PAYLOAD
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    srv.server_close()
    t.join(timeout=5)


# ------------------------------------------------------------------------------------------------------ manifest
def test_shipped_polyhaven_manifest_is_valid():
    path = Path(__file__).resolve().parents[1] / "hdri_manifest" / "polyhaven.json"
    assert default_manifest_path() == path
    entries = load_manifest(path)
    assert len(entries) >= 20 and len({e.id for e in entries}) == len(entries)
    for e in entries:
        assert e.url == f"https://dl.polyhaven.org/file/ph-assets/HDRIs/exr/1k/{e.id}_1k.exr"
        assert e.filename == f"{e.id}_1k.exr"
        assert e.license == "CC0-1.0" and e.resolution == "1k" and e.format == "exr"
        assert e.sha256 is None or re.fullmatch(r"[0-9a-f]{64}", e.sha256)
    assert {"studio_small_09", "kloofendal_48d_partly_cloudy"} <= {e.id for e in entries}


@pytest.mark.parametrize(
    "entry, match",
    [
        ({"url": "https://x/a.exr", "sha256": None, "resolution": "1k", "license": "CC0-1.0"}, "missing field"),
        ({"id": "a", "url": "ftp://x/a.exr", "sha256": None, "resolution": "1k", "license": "CC0-1.0"}, "http"),
        ({"id": "a", "url": "https://x/a.exr", "sha256": "abc", "resolution": "1k", "license": "CC0-1.0"}, "hex"),
    ],
)
def test_manifest_validation(tmp_path: Path, entry: dict, match: str):
    (tmp_path / "m.json").write_text(json.dumps({"hdris": [entry]}))
    with pytest.raises(ValueError, match=match):
        load_manifest(tmp_path / "m.json")


def test_manifest_duplicate_ids(tmp_path: Path):
    e = {"id": "a", "url": "https://x/a.exr", "sha256": None, "resolution": "1k", "license": "CC0-1.0"}
    (tmp_path / "m.json").write_text(json.dumps({"hdris": [e, e]}))
    with pytest.raises(ValueError, match="duplicate"):
        load_manifest(tmp_path / "m.json")


# ------------------------------------------------------------------------------------------------------ download
def test_download_verifies_and_then_skips(server: _Server, tmp_path: Path):
    dest = tmp_path / "a_1k.exr"
    res = download(server.url("a_1k.exr"), dest, sha256=SHA, **FAST)
    assert (res.status, res.sha256, res.bytes_fetched) == ("downloaded", SHA, len(PAYLOAD))
    assert dest.read_bytes() == PAYLOAD and not (tmp_path / "a_1k.exr.part").exists()
    n = len(server.log)
    res2 = download(server.url("a_1k.exr"), dest, sha256=SHA, **FAST)
    assert res2.status == "cached" and res2.bytes_fetched == 0 and len(server.log) == n  # no request at all


def test_corrupted_download_is_refused_and_deleted(server: _Server, tmp_path: Path):
    server.modes["a_1k.exr"] = "corrupt"
    dest = tmp_path / "a_1k.exr"
    with pytest.raises(ChecksumMismatchError, match="sha256 mismatch"):
        download(server.url("a_1k.exr"), dest, sha256=SHA, **FAST)
    assert not dest.exists() and not (tmp_path / "a_1k.exr.part").exists()


def test_corrupted_file_on_disk_is_fetched_again(server: _Server, tmp_path: Path):
    dest = tmp_path / "a_1k.exr"
    dest.write_bytes(b"bit rot")
    res = download(server.url("a_1k.exr"), dest, sha256=SHA, **FAST)
    assert res.status == "downloaded" and dest.read_bytes() == PAYLOAD


def test_partial_download_is_resumed_with_range(server: _Server, tmp_path: Path):
    dest = tmp_path / "a_1k.exr"
    k = 76_543
    (tmp_path / "a_1k.exr.part").write_bytes(PAYLOAD[:k])
    res = download(server.url("a_1k.exr"), dest, sha256=SHA, **FAST)
    assert res.status == "resumed" and res.bytes_fetched == len(PAYLOAD) - k
    assert server.log == [("/a_1k.exr", f"bytes={k}-")]
    assert dest.read_bytes() == PAYLOAD


def test_broken_connection_is_retried_from_where_it_stopped(server: _Server, tmp_path: Path):
    server.modes["a_1k.exr"] = "truncate_once"
    dest = tmp_path / "a_1k.exr"
    res = download(server.url("a_1k.exr"), dest, sha256=SHA, **FAST)
    assert dest.read_bytes() == PAYLOAD and res.bytes_fetched == len(PAYLOAD)
    assert len(server.log) == 2 and server.log[0][1] is None
    assert server.log[1][1] == f"bytes={len(PAYLOAD) // 2}-"  # second request asks for the rest only


def test_server_ignoring_range_restarts_cleanly(server: _Server, tmp_path: Path):
    server.modes["a_1k.exr"] = "norange"
    (tmp_path / "a_1k.exr.part").write_bytes(b"stale bytes from another version")
    res = download(server.url("a_1k.exr"), tmp_path / "a_1k.exr", sha256=SHA, **FAST)
    assert res.bytes_fetched == len(PAYLOAD) and (tmp_path / "a_1k.exr").read_bytes() == PAYLOAD


def test_complete_part_file_answered_416(server: _Server, tmp_path: Path):
    (tmp_path / "a_1k.exr.part").write_bytes(PAYLOAD)
    res = download(server.url("a_1k.exr"), tmp_path / "a_1k.exr", sha256=SHA, **FAST)
    assert res.status == "resumed" and res.bytes_fetched == 0 and server.log[0][1] == f"bytes={len(PAYLOAD)}-"
    assert (tmp_path / "a_1k.exr").read_bytes() == PAYLOAD


def test_corrupted_partial_file_fails_verification(server: _Server, tmp_path: Path):
    (tmp_path / "a_1k.exr.part").write_bytes(b"\x00" * 1000)  # wrong prefix: the resumed whole cannot match
    with pytest.raises(ChecksumMismatchError):
        download(server.url("a_1k.exr"), tmp_path / "a_1k.exr", sha256=SHA, **FAST)
    assert not (tmp_path / "a_1k.exr.part").exists() and not (tmp_path / "a_1k.exr").exists()


def test_http_errors(server: _Server, tmp_path: Path):
    with pytest.raises(DownloadError, match="HTTP 404"):
        download(server.url("missing.exr"), tmp_path / "m.exr", **FAST)
    with pytest.raises(DownloadError, match="non-http"):
        download("file:///etc/passwd", tmp_path / "p", **FAST)
    with socket.socket() as s:  # a port nobody listens on: bind, note it, close
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DownloadError, match="failed after 2 attempts"):
        download(f"http://127.0.0.1:{port}/x.exr", tmp_path / "x.exr", retries=1, **FAST)


# ------------------------------------------------------------------------------------------------ fetch_manifest
def _entry(server: _Server, name: str, sha: str | None) -> ManifestEntry:
    return ManifestEntry(name.split("_1k")[0], server.url(name), sha, "1k", "CC0-1.0")


def test_unknown_checksum_recorded_on_first_download(server: _Server, tmp_path: Path):
    entries = [_entry(server, "a_1k.exr", None)]
    rep = fetch_manifest(entries, tmp_path, progress=False, **FAST)
    res = rep.results["a"]
    assert rep.ok and res.status == "downloaded" and "recorded" in res.note and SHA in res.note
    assert json.loads((tmp_path / "checksums.json").read_text()) == {"a_1k.exr": SHA}
    # later runs verify against the record: a tampered file is fetched again
    (tmp_path / "a_1k.exr").write_bytes(b"tampered")
    rep2 = fetch_manifest(entries, tmp_path, progress=False, **FAST)
    assert rep2.results["a"].status == "downloaded" and "verified against" in rep2.results["a"].note
    assert (tmp_path / "a_1k.exr").read_bytes() == PAYLOAD
    rep3 = fetch_manifest(entries, tmp_path, progress=False, **FAST)
    assert rep3.results["a"].status == "cached"


def test_one_failure_does_not_stop_the_others(server: _Server, tmp_path: Path):
    server.files["b_1k.exr"] = b"b" * 100
    entries = [_entry(server, "missing_1k.exr", None), _entry(server, "a_1k.exr", SHA),
               _entry(server, "b_1k.exr", "0" * 64)]
    rep = fetch_manifest(entries, tmp_path, progress=False, **FAST)
    assert set(rep.results) == {"a"} and set(rep.failures) == {"missing", "b"} and not rep.ok
    assert "HTTP 404" in rep.failures["missing"] and "mismatch" in rep.failures["b"]
    rep = fetch_manifest(entries, tmp_path, ids=["a"], progress=False, **FAST)
    assert rep.ok and rep.results["a"].status == "cached"
    with pytest.raises(ValueError, match="not in the manifest"):
        fetch_manifest(entries, tmp_path, ids=["zzz"], progress=False)


def test_sha256_file(tmp_path: Path):
    (tmp_path / "f").write_bytes(PAYLOAD)
    assert sha256_file(tmp_path / "f", chunk_size=4096) == SHA


# ----------------------------------------------------------------------------------------------------------- CLI
def test_cli_fetch_hdris(server: _Server, tmp_path: Path, capsys: pytest.CaptureFixture):
    from generator.assets.cli import add_assets_parser

    manifest = {"schema_version": 1, "hdris": [
        {"id": "a", "url": server.url("a_1k.exr"), "sha256": SHA, "resolution": "1k", "license": "CC0-1.0"},
    ]}
    (tmp_path / "m.json").write_text(json.dumps(manifest))
    parser = argparse.ArgumentParser()
    add_assets_parser(parser.add_subparsers(dest="command"))
    argv = ["assets", "fetch-hdris", "--manifest", str(tmp_path / "m.json"), "--dest", str(tmp_path / "h"), "--quiet"]
    args = parser.parse_args(argv)
    assert args.func(args) == 0
    assert (tmp_path / "h" / "a_1k.exr").read_bytes() == PAYLOAD
    assert "downloaded" in capsys.readouterr().out
    args = parser.parse_args(argv)
    assert args.func(args) == 0 and "cached" in capsys.readouterr().out
    server.files.clear()
    (tmp_path / "h" / "a_1k.exr").unlink()
    args = parser.parse_args(argv)
    assert args.func(args) == 1 and "FAILED" in capsys.readouterr().err
