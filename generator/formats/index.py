"""The dataset index ``DATASET/index.npz``: every instance of every complete shard as columns, and every shard's
manifest digest, so that consumers build their views without opening a shard (docs/FORMAT.md, "Dataset index").

``ensure_index(ds)`` is what readers call: it loads the index when it is fresh (the complete shard folders are
exactly the ones it lists and each ``manifest.json`` has the size and modification time it recorded: one
``listdir`` and one ``stat`` per shard, no file read), else brings it up to date (only the shards that changed or
were added are read; it keeps the rows of the others) and writes it back atomically where the folder is writable.
A missing, truncated, corrupt, outdated or foreign index is never used as it is. ``write_index(root)`` (``python -m
generator index DS``, the end of ``render``) does the same unconditionally. Concurrent writers each write a complete
file (temporary file + ``os.replace``): the last one wins, and an index that misses a shard a slower writer
finished is stale, so the next reader brings it up to date.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.files import atomic_write_bytes
from generator.formats.layout import ANNOTATIONS_FILE, MANIFEST_FILE, SHARDS_DIR, shard_name

__all__ = ["INDEX_FILE", "INDEX_SCHEMA_VERSION", "build_index", "ensure_index", "indexed_shards", "load_index",
           "load_remote_index", "write_index", "write_remote_index"]

INDEX_FILE = "index.npz"
INDEX_SCHEMA = "shapenet6d-index"
INDEX_SCHEMA_VERSION = 1

#: key -> (dtype, trailing shape); the leading axis is S (shards), F (frames) or I (instances)
SHARD_KEYS = {"shard_index": ("int64", ()), "num_frames": ("int64", ()), "num_instances": ("int64", ()),
              "manifest_size": ("int64", ()), "manifest_mtime_ns": ("int64", ()),
              "annotations_size": ("int64", ()), "annotations_mtime_ns": ("int64", ()),
              "manifest_sha256": ("uint8", (32,)), "annotations_sha256": ("uint8", (32,))}
FRAME_KEYS = {"frame_shard": ("int64", ()), "frame": ("int64", ()), "scene_id": ("int64", ()),
              "view_id": ("int32", ()), "K": ("float64", (3, 3))}
INSTANCE_KEYS = {"shard": ("int64", ()), "inst_frame": ("int64", ()), "frame_row": ("int64", ()),
                 "inst_id": ("int32", ()), "obj_id": ("int32", ()), "T_cam_obj": ("float64", (4, 4)),
                 "bbox_obj": ("int32", (4,)), "bbox_visib": ("int32", (4,)), "px_count_all": ("int32", ()),
                 "px_count_visib": ("int32", ()), "visib_fract": ("float32", ())}
GROUPS = (SHARD_KEYS, FRAME_KEYS, INSTANCE_KEYS)


def _complete_shards(root: Path) -> dict[int, Any]:
    """Complete shard folders -> ``(stat of manifest.json, stat of annotations.npz or None)``: one ``scandir`` and
    two ``stat`` per shard."""
    out: dict[int, Any] = {}
    try:
        entries = list(os.scandir(root / SHARDS_DIR))
        fd = os.open(root / SHARDS_DIR, os.O_RDONLY)
    except (FileNotFoundError, NotADirectoryError):
        return out
    try:
        for e in entries:
            _stat_entry(e, fd, out)
    finally:
        os.close(fd)
    return out


def _stat_entry(e: os.DirEntry, fd: int, out: dict[int, Any]) -> None:
    n = e.name
    if n.startswith("shard-"):
        odd = not (n[6:].isdigit() and shard_name(int(n[6:])) == n and e.is_dir(follow_symlinks=False))
        try:  # relative to the open shards/ folder: no path walk from / per file
            st = os.stat(f"{n}/{MANIFEST_FILE}", dir_fd=fd)
            try:
                st = (st, os.stat(f"{n}/{ANNOTATIONS_FILE}", dir_fd=fd))
            except OSError:
                st = (st, None)
        except FileNotFoundError:
            if not odd:
                return  # being written (or left by a crash): not a complete shard
            st = None
        except OSError:
            odd, st = True, None
        # an entry the reader refuses or must resolve (a file, a symlink, another name) is no index row: the index
        # is stale and the reader's own scan says what is wrong
        out[-1 - len(out) if odd else int(n[6:])] = st


def _meta(ds: Any) -> dict[str, Any]:
    return {"schema": INDEX_SCHEMA, "schema_version": INDEX_SCHEMA_VERSION, "config_hash": ds.info["config_hash"]}


def _hexbytes(h: str) -> np.ndarray:
    return np.frombuffer(bytes.fromhex(h), dtype=np.uint8)


def _shard_rows(s: Any, st: tuple[Any, Any]) -> dict[str, np.ndarray]:
    """One shard's rows of every column (its annotations read once)."""
    a = s.annotations
    n_f, n_i = len(a.scene_id), len(a.inst_id)
    files = {e["path"]: e for e in s.manifest["files"]}
    with open(s.path / MANIFEST_FILE, "rb") as f:
        raw = f.read()
    msha = hashlib.sha256(raw).hexdigest()
    ms, an = st
    r = {"shard_index": [s.index], "num_frames": [n_f], "num_instances": [n_i], "manifest_size": [ms.st_size],
         "manifest_mtime_ns": [ms.st_mtime_ns], "annotations_size": [-1 if an is None else an.st_size],
         "annotations_mtime_ns": [-1 if an is None else an.st_mtime_ns], "manifest_sha256": _hexbytes(msha)[None],
         "annotations_sha256": _hexbytes(files[ANNOTATIONS_FILE]["sha256"])[None],
         "frame_shard": np.full(n_f, s.index), "frame": np.arange(n_f), "scene_id": a.scene_id,
         "view_id": a.view_id, "K": a.K, "shard": np.full(n_i, s.index), "inst_frame": a.inst_frame,
         "frame_row": a.inst_frame}  # frame_row is made global when the shards are joined
    for k in ("inst_id", "obj_id", "T_cam_obj", "bbox_obj", "bbox_visib", "px_count_all", "px_count_visib",
              "visib_fract"):
        r[k] = getattr(a, k)
    out = {k: np.asarray(v, dtype=g[k][0]).reshape(-1, *g[k][1]) for g in GROUPS for k, v in r.items() if k in g}
    out["manifest_size"][0] = len(raw)  # the bytes kept (the manifest is never rewritten in place)
    out["manifest_bytes"] = np.frombuffer(raw, dtype=np.uint8)
    return out


def _join(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate per-shard rows (sorted by shard), making ``frame_row`` global."""
    parts = sorted(parts, key=lambda p: int(p["shard_index"][0]))
    out: dict[str, np.ndarray] = {}
    for g in GROUPS:
        for k, (dt, shape) in g.items():
            out[k] = np.concatenate([p[k] for p in parts]) if parts else np.zeros((0, *shape), dtype=dt)
    nf = np.array([len(p["frame"]) for p in parts], dtype=np.int64)
    ni = np.array([len(p["shard"]) for p in parts], dtype=np.int64)
    offs = np.repeat(np.concatenate([[0], np.cumsum(nf)[:-1]]) if parts else np.zeros(0, np.int64), ni)
    out["frame_row"] = out["frame_row"] + offs
    out["manifest_bytes"] = np.concatenate([p["manifest_bytes"] for p in parts]) if parts else np.zeros(0, np.uint8)
    return out


def _split(cols: dict[str, np.ndarray]) -> dict[int, dict[str, np.ndarray]]:
    """The inverse of ``_join``: shard index -> its rows (``frame_row`` local again)."""
    out: dict[int, dict[str, np.ndarray]] = {}
    f0 = i0 = b0 = 0
    for j, s in enumerate(cols["shard_index"].tolist()):
        nf, ni, nb = int(cols["num_frames"][j]), int(cols["num_instances"][j]), int(cols["manifest_size"][j])
        p = {k: cols[k][j:j + 1] for k in SHARD_KEYS}
        p["manifest_bytes"] = cols["manifest_bytes"][b0:b0 + nb]
        b0 += nb
        p.update({k: cols[k][f0:f0 + nf] for k in FRAME_KEYS})
        p.update({k: cols[k][i0:i0 + ni] for k in INSTANCE_KEYS})
        p["frame_row"] = p["frame_row"] - f0
        out[int(s)] = p
        f0, i0 = f0 + nf, i0 + ni
    return out


def _read(root: Path, ds: Any, groups: tuple[dict[str, Any], ...] = GROUPS) -> dict[str, np.ndarray] | None:
    """The index file's columns (of ``groups``, and the manifests' bytes) when the file is a complete index of
    this dataset's config (else None)."""
    try:
        f = Path(root) / INDEX_FILE
        with zipfile.ZipFile(f) as zf:  # np.savez stores members: none may claim more bytes than the file holds
            infos = zf.infolist()
            if len(infos) > 64 or any(i.compress_type != zipfile.ZIP_STORED for i in infos) or \
                    sum(i.file_size for i in infos) > f.stat().st_size:
                return None
        with np.load(f, allow_pickle=False) as z:
            if set(z.files) != {"meta", "manifest_bytes", *SHARD_KEYS, *FRAME_KEYS, *INSTANCE_KEYS}:
                return None
            meta = json.loads(z["meta"].tobytes().decode())
            if not isinstance(meta, dict) or {k: meta.get(k) for k in _meta(ds)} != _meta(ds):
                return None
            cols = {k: z[k] for g in (SHARD_KEYS, *groups) for k in g}
            cols["manifest_bytes"] = z["manifest_bytes"]
    except (OSError, ValueError, KeyError, EOFError, MemoryError, zipfile.BadZipFile, UnicodeDecodeError):
        return None  # missing, truncated, corrupt
    mb = cols["manifest_bytes"]
    if mb.dtype != np.uint8 or mb.ndim != 1 or len(mb) != cols["manifest_size"].sum():
        return None
    for g, n in ((SHARD_KEYS, "shard_index"), (FRAME_KEYS, "frame"), (INSTANCE_KEYS, "shard")):
        if g is not SHARD_KEYS and g not in groups:
            continue
        for k, (dt, shape) in g.items():
            a = cols[k]
            if a.dtype != np.dtype(dt) or a.shape[1:] != shape or len(a) != len(cols[n]):
                return None
    s = cols
    if np.any(s["num_frames"] < 0) or np.any(s["num_instances"] < 0) or np.any(s["manifest_size"] < 0):
        return None
    if groups == GROUPS and (s["num_frames"].sum() != len(s["frame"]) or s["num_instances"].sum() != len(s["shard"])
                             or len(s["frame_row"]) and (s["frame_row"].min() < 0
                                                         or s["frame_row"].max() >= len(s["frame"]))):
        return None
    return cols


def _fresh(cols: dict[str, np.ndarray], shards: dict[int, Any]) -> set[int]:
    """The shards whose index rows still hold: listed, their manifest's and annotations' size and mtime unchanged."""
    ok = set()
    ms, mt = cols["manifest_size"].tolist(), cols["manifest_mtime_ns"].tolist()
    an, at = cols["annotations_size"].tolist(), cols["annotations_mtime_ns"].tolist()
    for j, s in enumerate(cols["shard_index"].tolist()):
        st = shards.get(s) if s >= 0 else None
        if st is None or st[0] is None or st[1] is None:
            continue
        if (st[0].st_size, st[0].st_mtime_ns, st[1].st_size, st[1].st_mtime_ns) == (ms[j], mt[j], an[j], at[j]):
            ok.add(s)
    return ok


def load_index(root: str | Path, ds: Any, groups: tuple[dict[str, Any], ...] = GROUPS) -> dict[str, np.ndarray] | None:
    """The index of ``ds`` (an open local ``Dataset`` of ``root``) when it is fresh, else None (missing, truncated,
    corrupt, another config's, or a shard added, removed or rewritten since it was written). A fresh result is kept
    on ``ds`` (``_fresh_index``) until ``ds.refresh()``: one freshness check per open dataset, not one per use."""
    try:
        st = os.stat(Path(root) / INDEX_FILE)
    except OSError:
        return None
    stamp = (os.fspath(root), st.st_size, st.st_mtime_ns, st.st_ino)
    got = _memo(ds, stamp, groups)
    if got is not None:
        return got
    memo = getattr(ds, "_fresh_index", None)
    if memo is not None and memo[0] == stamp:  # found fresh before, the file unchanged: other columns of it
        cols = _read(Path(root), ds, groups)
    else:
        cols = _read(Path(root), ds, groups)
        if cols is None:
            return None
        shards = _complete_shards(Path(root))
        if len(shards) != len(cols["shard_index"]) or _fresh(cols, shards) != set(shards):
            return None
    if cols is not None:
        _remember(ds, stamp, groups, cols)
    return cols


def _memo(ds: Any, stamp: Any, groups: tuple[dict[str, Any], ...]) -> dict[str, np.ndarray] | None:
    """The columns ``ds`` keeps of an index it found fresh (``stamp``: where, and which file), for ``groups``
    (the full columns serve any ``groups``)."""
    memo = getattr(ds, "_fresh_index", None)
    if memo is None or memo[0] != stamp:
        return None
    return memo[1].get(len(groups)) or memo[1].get(len(GROUPS))


def _remember(ds: Any, stamp: Any, groups: tuple[dict[str, Any], ...], cols: dict[str, np.ndarray]) -> None:
    memo = getattr(ds, "_fresh_index", None)
    kept = memo[1] if memo is not None and memo[0] == stamp else {}
    kept[len(groups)] = cols
    try:
        ds._fresh_index = (stamp, kept)
    except AttributeError:  # an object without attributes of its own: nothing kept
        pass


def _rows_chunk(opener: Any, root: str, indices: list[int]) -> list[dict[str, np.ndarray]]:
    """A worker's share of ``build_index(workers=K)``: the rows of these shards of the dataset ``opener(root)``
    opens (the reader's own class, handed over by ``build_index``: a folder, or the read cache of a URL, which opens
    that URL again)."""
    ds = opener(root)
    shards = _complete_shards(Path(root))
    out = []
    for i in indices:
        s = ds.shard(i)
        out.append(_shard_rows(s, shards.get(i) or (os.stat(s.path / MANIFEST_FILE), None)))
    return out


def build_index(ds: Any, old: dict[str, np.ndarray] | None = None, workers: int = 1) -> dict[str, np.ndarray]:
    """The index columns of ``ds`` (a local ``Dataset``, or one read by URL), reusing the rows of ``old`` for
    unchanged shards; the others are read in ``workers`` processes (contiguous chunks, joined in shard order: the
    same columns as one process gives)."""
    root = Path(ds.root)
    shards = _complete_shards(root)
    keep = _split(old) if old is not None else {}
    fresh = _fresh(old, shards) if old is not None else set()
    listed = ds.shards()
    todo = [s for s in listed if s.index not in fresh]
    parts = [keep[s.index] for s in listed if s.index in fresh]
    if workers > 1 and len(todo) > 1:
        from functools import partial

        from generator.formats.chunks import map_chunks

        parts += map_chunks(partial(_rows_chunk, type(ds), os.fspath(root)), [s.index for s in todo], workers,
                            max_chunk=256)
    else:
        for s in todo:
            parts.append(_shard_rows(s, shards.get(s.index) or (os.stat(s.path / MANIFEST_FILE), None)))
    return _join(parts)


def _to_bytes(cols: dict[str, np.ndarray], ds: Any, extra: dict[str, Any] | None = None) -> bytes:
    buf = io.BytesIO()
    meta = np.frombuffer(json.dumps({**_meta(ds), **(extra or {})}).encode(), dtype=np.uint8)
    np.savez(buf, meta=meta, **cols)
    return buf.getvalue()


def _listing_stamps(ds: Any, manifests: dict[str, int]) -> dict[str, list[Any]]:
    """Shard folder name -> [manifest size, what the store's listing says of its version] for a dataset URL."""
    st = ds.store.stamps
    return {n: [int(z), st.get(f"{SHARDS_DIR}/{n}/{MANIFEST_FILE}", "")] for n, z in sorted(manifests.items())}


def load_remote_index(ds: Any, manifests: dict[str, int] | None = None,
                      groups: tuple[dict[str, Any], ...] = GROUPS) -> dict[str, np.ndarray] | None:
    """The index of a dataset read by URL (``python -m generator index --data URL`` uploads it) when it is fresh:
    its copy in the read cache is the stored object (size and listing stamp), and the shards' manifests are those
    it was built from (the same names, sizes and listing stamps -- S3's ETag, else a modification time; ``manifests``
    is ``store.complete_shards()[0]``, listed when not given). Else None."""
    store = ds.store
    got = _memo(ds, store.url, groups)
    if got is not None:
        return got
    if manifests is None:
        manifests = store.complete_shards()[0]
    size = store.size(INDEX_FILE)
    if size is None:
        return None
    stamp_file = Path(ds.root) / ".index-stamp.json"
    want = [size, store.stamps.get(INDEX_FILE, "")]
    try:
        same = json.loads(stamp_file.read_text()) == want and (Path(ds.root) / INDEX_FILE).stat().st_size == size
    except (OSError, ValueError):
        same = False
    store.fetch(INDEX_FILE, size, refresh=not same)
    if not same:
        atomic_write_bytes(stamp_file, json.dumps(want).encode(), fsync=False)
    cols = _read(Path(ds.root), ds, groups)
    if cols is None:
        return None
    try:
        with np.load(Path(ds.root) / INDEX_FILE, allow_pickle=False) as z:
            listed = json.loads(z["meta"].tobytes().decode()).get("listing")
    except (OSError, ValueError, KeyError):
        return None
    if listed != _listing_stamps(ds, manifests):
        return None
    _remember(ds, store.url, groups, cols)
    return cols


def write_remote_index(ds: Any) -> dict[str, np.ndarray]:
    """Build the index of a dataset read by URL (every shard's manifest and annotations fetched into the read cache)
    and upload it as ``URL/index.npz``; its meta records the shards' listing (names, sizes, stamps) it was built
    from, taken before the build, so a shard rewritten meanwhile makes it stale."""
    manifests = ds.store.complete_shards()[0]
    listing = _listing_stamps(ds, manifests)
    ds.refresh()
    cols = build_index(ds)
    atomic_write_bytes(Path(ds.root) / INDEX_FILE, _to_bytes(cols, ds, {"listing": listing}), fsync=False)
    ds.store.put_file(Path(ds.root) / INDEX_FILE, INDEX_FILE)
    return cols


def write_index(ds: Any, cols: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Bring ``ds.root/index.npz`` up to date (only changed and new shards are read) and write it atomically."""
    if cols is None:
        cols = build_index(ds, _read(Path(ds.root), ds))
    atomic_write_bytes(Path(ds.root) / INDEX_FILE, _to_bytes(cols, ds), fsync=False)
    return cols


def ensure_index(ds: Any, workers: int = 1) -> dict[str, np.ndarray]:
    """The index columns of ``ds``: loaded when fresh, else brought up to date (the changed shards read in
    ``workers`` processes) and written back (kept in memory only where the folder is not writable)."""
    root = Path(ds.root)
    if getattr(ds, "store", None) is not None:  # a URL: its uploaded index when fresh, else built in memory
        cols = load_remote_index(ds)
        if cols is None:
            ds.refresh()
            cols = build_index(ds, workers=workers)
            _remember(ds, ds.store.url, GROUPS, cols)
    else:
        cols = load_index(root, ds)
    if cols is None:
        ds.refresh()  # the shards as they are now
        cols = build_index(ds, _read(root, ds), workers=workers)
        try:
            write_index(ds, cols)
        except OSError:
            pass  # a read-only dataset: the index lives in this process only
    unknown = ~np.isin(cols["obj_id"], np.array(sorted(ds.objects), dtype=np.int64))
    if unknown.any():  # what Shard.annotations refuses (dataset.json replaced by one with fewer objects)
        from generator.formats.layout import ShardFormatError, _short

        s = int(cols["shard"][np.flatnonzero(unknown)[0]])
        bad = sorted(set(cols["obj_id"][unknown & (cols["shard"] == s)].tolist()))
        raise ShardFormatError(f"{root / SHARDS_DIR / shard_name(s) / ANNOTATIONS_FILE}: obj_id {_short(bad)} not in "
                               "dataset.json")
    return cols


def indexed_shards(ds: Any, known: set[int] | None, make: Any) -> dict[int, Any] | None:
    """``Dataset._scan``'s result from a fresh index (None when there is none): the shards it lists, each with the
    manifest bytes the index holds (its size and mtime unchanged since), parsed and checked as ``read_manifest`` and
    the scan check them when the shard is first used (``make``: ``generator.formats.shards._IndexedShard``)."""
    from generator.formats.layout import DATASET_FILE

    root = Path(ds.root)
    sdir = root / SHARDS_DIR
    remote = getattr(ds, "store", None) is not None
    cols = load_remote_index(ds, groups=()) if remote else load_index(root, ds, groups=())
    if cols is None or (not remote and os.path.islink(sdir)):
        return None
    found: dict[int, Any] = {}
    mb, b0 = cols["manifest_bytes"].tobytes(), 0
    h, dj = ds.info["config_hash"], root / DATASET_FILE
    sd = os.fspath(sdir)
    for i, n in zip(cols["shard_index"].tolist(), cols["manifest_size"].tolist(), strict=True):
        found[i] = make(Path(sd, shard_name(i)), i, mb[b0:b0 + n], known, h, dj)
        if remote:  # its files are fetched on first use, as for a shard listed from the store
            found[i].attach_store(ds.store, f"{SHARDS_DIR}/{shard_name(i)}")
        b0 += n
    return found

