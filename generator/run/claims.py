"""Shard claims: which worker renders which shard, exclusive takeover of stale claims, liveness, the heartbeat
and watchdog thread, ``claim_and_render`` (the body every executor runs) and the clean-up of dead writers.

Claims
    A claim is a sequence of generation files ``shards/.claim-NNNNNN.GGGGGG`` (shard NNNNNN, generation GGGGGG);
    the highest generation is the claim. A worker claims a free shard by creating generation 0, and takes over a
    stale claim of generation g by creating g + 1; a file is created only if it does not exist (hard link of a
    fully written, fsynced file: atomic also on NFS, and never seen half-written), so of any number of workers
    that race for the same generation exactly one creates it. The creator then re-reads (its file holds its token
    and no newer generation exists), removes the older generations and renders; the losers see a live claim.
    Generations of an unfinished shard never repeat (a released claim is marked, not deleted), so a worker acting
    on an old view of the folder can only create a generation that is then checked again.

    Each claim records its owner: token, host name, boot id (``/proc/sys/kernel/random/boot_id``), PID namespace,
    pid, TTL and a heartbeat timestamp by the owner's clock. It is stale when released, when its pid is dead —
    checked only when host, boot and PID namespace are this process's own, since pids mean nothing across
    machines, reboots or containers — or when its heartbeat is older than its TTL (``claim_ttl_s``, default
    15 min: hosts' clocks must agree to well within it, as NTP gives). File modification times are not used (on
    shared file systems they come from the server's clock). While it renders the owner beats from a thread every
    TTL / 4 (at most every minute), so a scene slower than the TTL keeps its claim, and it checks after every
    scene that nobody took the claim over (a worker paused past its TTL then stops: ``ClaimLostError``, reported
    as busy).
"""

from __future__ import annotations

import errno
import functools
import json
import os
import secrets
import shutil
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from generator.formats.shards import SHARDS_DIR, TMP_PREFIX
from generator.run.dataset import output_errors
from generator.run.shard import is_complete, render_shard

CLAIM_PREFIX = ".claim-"
CLAIM_TMP_PREFIX = ".claimtmp-"
DEFAULT_CLAIM_TTL_S = 900.0
EX_STALLED = 124  # as timeout(1): a worker stopped by its watchdog (no scene finished in render.scene_timeout_s)
EX_TEMPFAIL = 75  # sysexits.h: "temporary failure, retry later": render-shard on a shard another worker holds


# ------------------------------------------------------------------------------------------------------- claims
def pid_alive(pid: int) -> bool:
    """True when process ``pid`` exists in this PID namespace and is not a zombie (a killed, unreaped process is
    dead). Meaningful only for a pid recorded in this namespace since the last boot (``same_process_space``)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except (OSError, IndexError):
        return True


def _read_first_line(path: str) -> str:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return ""


@functools.lru_cache(maxsize=1)
def process_space() -> dict[str, str]:
    """Where this process's pids mean something: host name, boot id (changes at every reboot) and PID namespace
    (differs between containers on one host). Empty strings where the system does not tell (then no pid of a
    claim is trusted and liveness rests on heartbeats alone)."""
    try:
        pid_ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        pid_ns = ""
    return {"host": socket.gethostname(), "boot_id": _read_first_line("/proc/sys/kernel/random/boot_id"),
            "pid_ns": pid_ns}


def same_process_space(info: dict[str, Any]) -> bool:
    """A claim's ``pid`` can be checked here: same host, same boot, same PID namespace (all known)."""
    here = process_space()
    return bool(here["boot_id"] and here["pid_ns"]) and all(info.get(k) == v for k, v in here.items())


class ClaimLostError(Exception):
    """Another worker took this worker's claim over (it was judged dead): the shard is abandoned."""


def _write_new_file(path: Path, body: str) -> Path:
    """``body`` in a new, uniquely named, fsynced file next to ``path`` (so no one ever sees it half-written)."""
    tmp = path.with_name(f"{CLAIM_TMP_PREFIX}{secrets.token_hex(8)}")
    fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    try:
        os.write(fd, body.encode())
        os.fsync(fd)
    except OSError:
        os.close(fd)
        tmp.unlink(missing_ok=True)  # e.g. disk full: leave nothing half-written behind
        raise
    os.close(fd)
    return tmp


def _create_exclusive(path: Path, body: str) -> bool:
    """Create ``path`` holding ``body`` unless it exists; True when this call created it.

    The body is written to a unique file first and hard-linked into place: ``link`` fails when the name exists
    (atomic on local file systems and NFS), so of several creators exactly one succeeds, and readers see the
    complete body or no file. Success is judged by the link count (NFS may report an error for a link that was
    made when its reply was lost). File systems without hard links fall back to ``O_EXCL`` + write.
    """
    tmp = _write_new_file(path, body)
    try:
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        except OSError as e:
            if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS):
                if os.stat(tmp).st_nlink != 2:
                    raise
            else:
                return _create_exclusive_open(path, body)
        return os.stat(tmp).st_nlink == 2
    finally:
        tmp.unlink(missing_ok=True)


def _create_exclusive_open(path: Path, body: str) -> bool:
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, body.encode())
        os.fsync(fd)
    except OSError:
        os.close(fd)
        path.unlink(missing_ok=True)
        raise
    os.close(fd)
    return True


def _read_claim(path: Path) -> dict[str, Any] | None:
    """A claim file's body; None when it does not exist; ``{}`` when it is not a claim body (still unreadable
    after a few short retries, which only an ``O_EXCL`` writer between create and write would need)."""
    for attempt in range(3):
        try:
            with open(path) as f:
                info = json.loads(f.read())
            if isinstance(info, dict) and isinstance(info.get("token"), str):
                return info
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            pass
        if attempt < 2:
            time.sleep(0.05)
    return {}


def claim_is_stale(info: dict[str, Any], ttl_s: float = DEFAULT_CLAIM_TTL_S, now: float | None = None) -> bool:
    """Whether a claim body's owner is gone: it released the claim, its process is dead (checked only in the same
    host, boot and PID namespace: ``same_process_space``; a pid from elsewhere, or from before a reboot, may name
    any process here), or its heartbeat, a timestamp the owner writes into the claim by its own clock, is older
    than the claim's ``ttl_s`` (``ttl_s`` when the claim does not say). File modification times are never used: on
    shared file systems they come from the server's clock and caches. A body that is not a claim (``{}``) is
    stale. A different boot id alone proves nothing (two machines may share a host name), so it only stops the
    pid from being trusted."""
    if not info or info.get("released"):
        return True
    pid = info.get("pid")
    if same_process_space(info) and isinstance(pid, int) and not pid_alive(pid):
        return True
    beat, ttl = info.get("heartbeat_unix"), info.get("ttl_s")
    if not isinstance(ttl, int | float) or isinstance(ttl, bool) or not ttl > 0:
        ttl = ttl_s
    if not isinstance(beat, int | float) or isinstance(beat, bool):
        return True
    return (time.time() if now is None else now) - float(beat) > float(ttl)


class ShardClaim:
    """An exclusive, expiring claim on one shard index: the highest *generation* of its claim files
    ``shards/.claim-NNNNNN.GGGGGG`` (see the module docstring for the protocol).

    ``try_acquire`` returns a held claim or None. The owner keeps it alive with ``heartbeat`` (a thread started by
    ``start_heartbeat`` beats every ``ttl_s / 4``, at most every 60 s), learns that it lost it (``lost``,
    ``check``) and gives it up with ``release``.
    """

    def __init__(self, root: Path, index: int, generation: int, token: str, ttl_s: float) -> None:
        self.root, self.index, self.generation = Path(root), int(index), int(generation)
        self.token, self.ttl_s = token, float(ttl_s)
        self.path = self.path_for(root, index, generation)
        self.since = time.time()
        self.lost = False
        self._released = False
        self._stop = threading.Event()
        self._last_progress = time.monotonic()  # last scene boundary (``check``): the watchdog measures from here
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @staticmethod
    def path_for(root: Path, index: int, generation: int = 0) -> Path:
        return Path(root) / SHARDS_DIR / f"{CLAIM_PREFIX}{int(index):06d}.{int(generation):06d}"

    @staticmethod
    def generations(root: Path, index: int) -> list[tuple[int, Path]]:
        """The claim files of shard ``index``, lowest generation first."""
        sdir = Path(root) / SHARDS_DIR
        head = f"{CLAIM_PREFIX}{int(index):06d}."
        out = []
        try:
            names = os.listdir(sdir)
        except FileNotFoundError:
            return []
        for name in names:
            if name.startswith(head) and name[len(head):].isdigit():
                out.append((int(name[len(head):]), sdir / name))
        return sorted(out)

    @classmethod
    def current(cls, root: Path, index: int) -> tuple[int, dict[str, Any]] | None:
        """The generation and body of shard ``index``'s claim (its highest generation), or None when unclaimed."""
        for _ in range(5):
            gens = cls.generations(root, index)
            if not gens:
                return None
            gen, path = gens[-1]
            info = _read_claim(path)
            if info is not None:
                return gen, info
        return None  # claim files keep vanishing under us: released as we look

    @classmethod
    def is_held(cls, root: Path, index: int, ttl_s: float = DEFAULT_CLAIM_TTL_S) -> bool:
        """Whether a live worker holds shard ``index``."""
        cur = cls.current(root, index)
        return cur is not None and not claim_is_stale(cur[1], ttl_s)

    def _body(self, **extra: Any) -> str:
        return json.dumps({"token": self.token, "generation": self.generation, **process_space(), "pid": os.getpid(),
                           "since_unix": self.since, "heartbeat_unix": time.time(), "ttl_s": self.ttl_s,
                           **extra})

    @classmethod
    def try_acquire(cls, root: Path, index: int, ttl_s: float = DEFAULT_CLAIM_TTL_S) -> ShardClaim | None:
        """The claim, or None when a live worker holds it (or won a race for it just now)."""
        (Path(root) / SHARDS_DIR).mkdir(parents=True, exist_ok=True)
        token = secrets.token_hex(8)
        for _ in range(8):
            cur = cls.current(root, index)
            if cur is not None and not claim_is_stale(cur[1], ttl_s):
                return None
            gen = 0 if cur is None else cur[0] + 1
            claim = cls(root, index, gen, token, ttl_s)
            if not _create_exclusive(claim.path, claim._body()):
                continue  # another worker created this generation first: look again (it is live, normally)
            if claim.holds(list_all=True):  # re-read: still the newest generation, with our token
                for g, p in cls.generations(root, index):
                    if g < gen:
                        p.unlink(missing_ok=True)  # the dead owners' files
                return claim
            claim.path.unlink(missing_ok=True)
            return None
        return None

    def holds(self, *, list_all: bool = False) -> bool:
        """Whether this claim is still the shard's claim: its file has our token and no newer generation exists
        (the next one, which every takeover creates first; ``list_all``: any, by listing the folder)."""
        info = _read_claim(self.path)
        if info is None or info.get("token") != self.token:
            return False
        if list_all:
            gens = self.generations(self.root, self.index)
            return bool(gens) and gens[-1][0] == self.generation
        return not self.path_for(self.root, self.index, self.generation + 1).exists()

    def heartbeat(self) -> bool:
        """Write a fresh heartbeat into the claim; False (and ``lost`` set) when another worker took it over."""
        with self._lock:
            if self.lost or self._released:
                return not self.lost
            if not self.holds():
                self.lost = True
                return False
            try:
                tmp = _write_new_file(self.path, self._body())
                os.replace(tmp, self.path)  # only the owner ever writes this generation's file
            except OSError:
                pass  # e.g. a full disk for a moment: the next beat tries again
            return True

    def check(self) -> None:
        """Raise ``ClaimLostError`` when another worker took the claim over (``render_shard``'s per-scene hook)."""
        self._last_progress = time.monotonic()
        if self.lost or not self.heartbeat():
            raise ClaimLostError(f"shard {self.index}: another worker took over the claim")

    def start_heartbeat(self, interval_s: float | None = None, watchdog_s: float | None = None) -> None:
        """Beat from a daemon thread every ``interval_s`` (default ``min(ttl_s / 4, 60)``) until ``release``, so a
        scene that renders longer than the TTL never loses the claim (Blender releases the GIL while rendering).

        Because the beat keeps a claim alive however long a scene takes, it is also the watchdog: when no scene
        boundary (``check``) came for ``watchdog_s`` seconds (``render.scene_timeout_s``: a hung Blender, a
        deadlocked native call), the process exits with ``EX_STALLED`` at once. Its executor (local pool, Ray, an
        array scheduler) sees a failed worker and retries; the claim of a dead process is taken over."""
        interval = min(self.ttl_s / 4.0, 60.0) if interval_s is None else interval_s
        if watchdog_s is not None:
            interval = min(interval, max(0.05, watchdog_s / 4.0))

        def beat() -> None:
            while not self._stop.wait(interval):
                if watchdog_s is not None and time.monotonic() - self._last_progress > watchdog_s:
                    print(f"shard {self.index}: no scene finished in {watchdog_s:g} s (render.scene_timeout_s): "
                          f"stopping this worker (exit {EX_STALLED}) so that the shard is retried", file=sys.stderr,
                          flush=True)
                    os._exit(EX_STALLED)
                if not self.heartbeat():
                    return

        self._thread = threading.Thread(target=beat, name=f"claim-heartbeat-{self.index}", daemon=True)
        self._thread.start()

    def release(self, complete: bool = False) -> None:
        """Give the claim up. A complete shard's claim file is removed; otherwise it is marked released, so the
        next worker takes the next generation at once (generation numbers of an unfinished shard never repeat)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        with self._lock:
            self._released = True
            if self.lost or not self.holds():
                return
            try:
                if complete:
                    self.path.unlink(missing_ok=True)
                else:
                    tmp = _write_new_file(self.path, self._body(released=True))
                    os.replace(tmp, self.path)
            except OSError:
                # No room to write the marker (a full disk: the usual reason a render failed): remove the claim,
                # which needs no space, so that the rerun after the disk is freed is not refused as "busy" by a
                # claim of this very (live) process.
                try:
                    self.path.unlink(missing_ok=True)
                except OSError:
                    pass  # it expires after its TTL anyway


class ParentGoneError(Exception):
    """The process that started this worker died (``parent_pid`` is no longer its parent): stop rendering."""


def parent_gone(parent_pid: int | None) -> bool:
    """True when ``parent_pid`` is given and is no longer this process's parent (it died: the worker was
    re-parented to init or a subreaper)."""
    return parent_pid is not None and os.getppid() != parent_pid


def claim_and_render(ctx, index: int, renderer, *, progress=None, ttl_s: float = DEFAULT_CLAIM_TTL_S,
                     watchdog_s: float | None = None, parent_pid: int | None = None) -> str:
    """Render shard ``index`` if it is neither complete nor claimed by a live worker.

    Returns ``"done"``, ``"complete"`` (nothing to do), ``"busy"`` (another worker holds the claim, or took it
    over while this one rendered) or ``"orphaned"``: ``parent_pid`` (a local executor's process) died, so this
    worker stopped before its next scene and released the claim (nobody would collect its result; the next
    ``render`` renders the shard again).
    """

    if is_complete(ctx.root, index):
        return "complete"
    with output_errors(f"writing shard {index}"):
        claim = ShardClaim.try_acquire(ctx.root, index, ttl_s)
    if claim is None:
        return "busy"
    claim.start_heartbeat(watchdog_s=watchdog_s)

    def scene_done() -> None:  # after every scene: the claim is still ours, and our parent still waits for us
        claim.check()
        if parent_gone(parent_pid):
            raise ParentGoneError(f"shard {index}: the parent process {parent_pid} died")

    try:
        if is_complete(ctx.root, index):  # finished by someone else between our check and our claim
            return "complete"
        if parent_gone(parent_pid):
            return "orphaned"
        render_shard(ctx, index, renderer, progress=progress, heartbeat=scene_done)
        return "done"
    except ClaimLostError:
        return "busy"
    except ParentGoneError:
        return "orphaned"
    finally:
        claim.release(complete=is_complete(ctx.root, index))



def render_claimed(ctx, index: int, make_renderer) -> str:
    """What ``render-shard`` does in a dataset folder: remove dead writers' leftovers, then render shard ``index``
    under a claim (``claim_and_render``) with a renderer made for it and closed after. Returns its status."""
    clean_stale_tmp(ctx.root)
    renderer = make_renderer(ctx.config)
    try:
        return claim_and_render(ctx, index, renderer, watchdog_s=ctx.config.render.scene_timeout_s)
    finally:
        renderer.close()


def clean_stale_tmp(root: Path) -> list[Path]:
    """Remove ``.tmp-shard-*`` folders left by dead writers on this host (their process is gone or a zombie).

    Folders of writers on other hosts sharing the file system are left alone (their pid means nothing here);
    they are invisible to readers and cost only disk space. A folder whose shard a live worker claims is left
    alone too: its pid may belong to another PID namespace (a container on this host with the same host name).
    """
    from generator.run.claims import ShardClaim, pid_alive

    removed = []
    sdir = Path(root) / SHARDS_DIR
    for p in sdir.glob(f"{TMP_PREFIX}*") if sdir.is_dir() else []:
        try:
            index_s, pid_s, _token, host = p.name[len(TMP_PREFIX):].split("-", 3)
            index, pid = int(index_s), int(pid_s)
        except ValueError:
            continue
        here = "".join(c if c.isalnum() or c in "._" else "_" for c in socket.gethostname())[:64]
        if host != here:
            continue
        if not pid_alive(pid) and not ShardClaim.is_held(root, index):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


