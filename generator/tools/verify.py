"""``python -m generator verify DIR``: check every complete shard against its manifest and its own content.

Checks, for the dataset: ``dataset.json`` key by key and (version 2) against its own ``self_sha256``; every file
under ``models/`` against the size and SHA-256 that ``dataset.json`` lists, and no unlisted ones. Per shard: the
folder lies inside the dataset (no symlink out); the manifest's schema, types and safe paths; its ``config_hash``
equals ``dataset.json``'s; every listed file exists with the listed size and SHA-256
(decoders only ever see files whose checksum matched); no unlisted files; the annotations decode with the right
dtypes/shapes; every frame EXR decodes with the manifest's image size in its shard's format version (1 or 2, the
manifest's ``schema_version``); value ranges (finite non-negative depth,
UV in [0, 1], instance ids that the frame's annotations know); pose validity (orthonormal R with det +1, finite t,
objects in front of the camera); pixel counts consistent with the masks; ``obj_id`` values known to ``dataset.json``;
``scenes.json``'s structure. Incomplete shards are reported. Malformed input is a reported problem, never a crash.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generator.core.conventions import derive_seed, is_rotation
from generator.formats.remote import is_url, model_files
from generator.formats.shards import (
    ANNOTATIONS_FILE,
    DATASET_FILE,
    MANIFEST_FILE,
    SCENES_FILE,
    TMP_PREFIX,
    Dataset,
    ShardFormatError,
    check_config_hash,
    check_inside,
    check_scenes,
    check_shard_entry,
    dataset_info_sha256,
    frame_file,
    load_annotations,
    read_frame,
    read_json,
    read_manifest,
    safe_relpath,
    sha256_file,
)

__all__ = ["VerifyReport", "verify_dataset"]


@dataclass
class VerifyReport:
    shards_ok: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    incomplete: list[str] = field(default_factory=list)
    frames_checked: int = 0
    expected_shards: int | None = None  # --expect-shards, else dataset.json's num_shards (render --shards N)
    missing: list[int] = field(default_factory=list)  # indices below expected_shards with no shard folder at all

    @property
    def ok(self) -> bool:
        return not self.problems


def _verify_dataset_files(ds: Dataset, report: VerifyReport) -> None:
    """``dataset.json`` against its ``self_sha256``; ``models/`` against the files it lists (version 2)."""
    info, root = ds.info, ds.root
    dpath = root / DATASET_FILE
    if info["schema_version"] < 2:
        return  # version 1 recorded no dataset-level checksums: only the meshes' presence is checked
    try:
        ok = dataset_info_sha256(info) == info["self_sha256"]  # version 3: objects.json was checked on open
    except ValueError:  # NaN or infinity: never written by the generator
        ok = False
    if not ok:
        report.problems.append(f"{dpath}: checksum mismatch (self_sha256): edited or corrupted since it was written")
    listed = set()
    for e in info["files"]:
        listed.add(e["path"])
        p = safe_relpath(root, e["path"], dpath)
        try:
            if not p.is_file():
                report.problems.append(f"{p}: missing (listed in {dpath})")
            elif p.stat().st_size != e["size"]:
                report.problems.append(f"{p}: size {p.stat().st_size} B differs from the {e['size']} B listed in "
                                       f"{dpath}")
            elif sha256_file(p) != e["sha256"]:
                report.problems.append(f"{p}: checksum mismatch (listed in {dpath}): changed or corrupted")
        except OSError as err:
            report.problems.append(f"{p}: cannot read: {err.strerror or err}")
    models = root / "models"
    for p in sorted(models.rglob("*")) if models.is_dir() else []:
        if p.is_file() and p.relative_to(root).as_posix() not in listed:
            report.problems.append(f"{p}: not listed in {dpath}")
    for oid, o in ds.objects.items():
        for k in ("mesh", "collision", "texture"):
            if o.get(k) and o[k] not in listed:
                report.problems.append(f"{dpath}: object {oid}'s {k} {o[k]!r} is not among the listed files")


def _verify_shard(path: Path, deep: bool, report: VerifyReport, ds: Dataset) -> bool:
    try:
        check_inside(ds.root, path)
        m = read_manifest(path)
        check_config_hash(m, path, ds.info["config_hash"], ds.root / DATASET_FILE)
    except ShardFormatError as e:
        report.problems.append(str(e))
        return False
    mpath = path / MANIFEST_FILE
    bad: list[str] = []
    checksum_ok: set[str] = set()
    listed = set()
    for e in m["files"]:
        rel = e["path"]
        listed.add(rel)
        p = safe_relpath(path, rel, mpath)
        try:
            if not p.is_file():
                bad.append(f"{p}: missing (listed in {mpath})")
                continue
            size = p.stat().st_size
            if size != e["size"]:
                bad.append(f"{p}: size {size} B differs from the manifest's {e['size']} B (truncated or overwritten)")
                continue
            if sha256_file(p) != e["sha256"]:
                bad.append(f"{p}: checksum mismatch (corrupted)")
                continue
        except OSError as err:
            bad.append(f"{p}: cannot read: {err.strerror or err}")
            continue
        checksum_ok.add(rel)
    cfg_seed = ds.info["config"].get("seed")
    if type(cfg_seed) is int and m["seed"] != derive_seed(cfg_seed, m["shard_index"]):
        bad.append(f"{mpath}: seed {m['seed']} is not derive_seed(config.seed, {m['shard_index']})")
    for p in sorted(path.rglob("*")):
        if p.is_file():
            rel = p.relative_to(path).as_posix()
            if rel != MANIFEST_FILE and rel not in listed:
                bad.append(f"{p}: not listed in {mpath}")
    for required in (ANNOTATIONS_FILE, SCENES_FILE):
        if required not in listed:
            bad.append(f"{mpath}: does not list {required}")
    n = int(m["num_frames"])
    version = int(m["schema_version"])
    for f in range(n):
        if frame_file(f, version) not in listed:
            bad.append(f"{mpath}: does not list {frame_file(f, version)}")
    if SCENES_FILE in checksum_ok:
        try:
            check_scenes(read_json(path / SCENES_FILE), path / SCENES_FILE)
        except ShardFormatError as e:
            bad.append(str(e))
    ann = None
    if ANNOTATIONS_FILE in checksum_ok:
        try:
            ann = load_annotations(path / ANNOTATIONS_FILE)
        except ShardFormatError as e:
            bad.append(str(e))
    if ann is not None:
        if ann.num_frames != n:
            bad.append(f"{path / ANNOTATIONS_FILE}: {ann.num_frames} frames, manifest says {n}")
        counts = {"num_scenes": len(np.unique(ann.scene_id)), "num_instances": len(ann.inst_id)}
        for k, v in counts.items():
            if k in m and m[k] != v:
                bad.append(f"{mpath}: {k} is {m[k]}, the annotations hold {v}")
        unknown = sorted(set(np.unique(ann.obj_id).tolist()) - set(ds.objects))
        if unknown:
            bad.append(f"{path / ANNOTATIONS_FILE}: obj_id {unknown[:10]} not in {ds.root / DATASET_FILE}")
        for f in range(ann.num_frames):
            K = ann.K[f]
            finite = np.all(np.isfinite(K))
            if not (finite and K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[2, 0] == K[2, 1] == 0):
                bad.append(f"{path / ANNOTATIONS_FILE}: frame {f}: invalid K {K.tolist()}")
            if not is_rotation(ann.T_world_cam[f][:3, :3]):
                bad.append(f"{path / ANNOTATIONS_FILE}: frame {f}: camera rotation is not a proper rotation")
        for r in range(len(ann.inst_id)):
            T = ann.T_cam_obj[r]
            where = f"{path / ANNOTATIONS_FILE}: instance row {r} (frame {ann.inst_frame[r]}, obj {ann.obj_id[r]})"
            if not is_rotation(T[:3, :3]) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
                bad.append(f"{where}: T_cam_obj is not a rigid transform (R orthonormal, det +1)")
            if not 0.0 <= ann.visib_fract[r] <= 1.0:
                bad.append(f"{where}: visib_fract {ann.visib_fract[r]} outside [0, 1]")
            if ann.px_count_visib[r] < 0 or ann.px_count_all[r] < 0:
                bad.append(f"{where}: negative pixel count")
    if deep:
        H, W = (int(v) for v in m["image_size"])
        for f in range(n):
            rel = frame_file(f, version)
            if rel not in checksum_ok:
                continue
            p = path / rel
            try:
                im = read_frame(p, image_size=(H, W), version=version)
            except ShardFormatError as e:
                bad.append(str(e))
                continue
            report.frames_checked += 1
            for k, a in im.items():
                if a.shape[:2] != (H, W):
                    bad.append(f"{p}: {k} is {a.shape[:2]}, manifest image_size is {(H, W)}")
            d = im["depth"]
            if not np.all(np.isfinite(d)) or d.min() < 0:
                bad.append(f"{p}: depth has negative or non-finite values")
            uv = im["uv"]
            if not np.all(np.isfinite(uv)) or uv.min() < -1e-4 or uv.max() > 1 + 1e-4:
                bad.append(f"{p}: uv outside [0, 1]")
            if ann is not None and f < ann.num_frames:
                rows = np.nonzero(ann.inst_frame == f)[0]
                known = set(ann.inst_id[rows].tolist()) | {0}
                ids, counts = np.unique(im["instance"], return_counts=True)
                unknown = sorted(set(ids.tolist()) - known)
                if unknown:
                    bad.append(f"{p}: instance ids {unknown} are not annotated for frame {f}")
                cnt = dict(zip(ids.tolist(), counts.tolist(), strict=True))
                for r in rows:
                    if cnt.get(int(ann.inst_id[r]), 0) != int(ann.px_count_visib[r]):
                        bad.append(f"{p}: instance {ann.inst_id[r]} covers {cnt.get(int(ann.inst_id[r]), 0)} px, "
                                   f"annotation says px_count_visib={ann.px_count_visib[r]}")
                    if (d[im["instance"] == ann.inst_id[r]] <= 0).any():
                        bad.append(f"{p}: instance {ann.inst_id[r]} has pixels without depth")
    report.problems.extend(bad)
    if not bad:
        report.shards_ok.append(int(m["shard_index"]))
    return not bad


def _verify_remote(url: str, deep: bool, progress: bool, cache_dir: str | Path | None,
                   expect_shards: int | None = None) -> VerifyReport:
    """A dataset URL: every listed file is downloaded into the local cache and checked there as a folder is; objects
    under a complete shard's prefix that its manifest does not list, and shard prefixes without a manifest (a
    cut-off upload), are reported from the remote listing. Messages name the URL, not the cache."""
    report = VerifyReport()
    try:
        ds = Dataset(url, cache_dir=cache_dir)
        manifests, remote_files = ds.store.complete_shards()
        sdir = ds.root / "shards"
        for p in sorted(sdir.glob("shard-*")) if sdir.is_dir() else []:
            if p.name not in manifests:  # cached, but no longer a complete shard there: not part of the dataset
                shutil.rmtree(p, ignore_errors=True)
        shards = ds.shards()
    except ShardFormatError as e:
        report.problems.append(str(e))
        return report
    # Everything is downloaded again (the cache trusts names and sizes; verify checks what is stored there), and
    # cached files that the manifests no longer list (a shard migrated there since) are dropped from the cache.
    wanted = [(rel, size) for rel, size in model_files(ds.info)]
    for s in shards:
        listed = {e["path"] for e in s.manifest["files"]} | {MANIFEST_FILE}
        for p in sorted(s.path.rglob("*")):
            if p.is_file() and p.relative_to(s.path).as_posix() not in listed:
                p.unlink()
        wanted += [(f"shards/{s.path.name}/{e['path']}", e["size"]) for e in s.manifest["files"]]
    for rel, size in wanted:
        try:
            safe_relpath(ds.root, rel, ds.root / DATASET_FILE)
            ds.store.fetch(rel, size, refresh=True)
        except ShardFormatError as err:
            if not str(err).endswith(": missing"):  # a missing object is reported below, as for a folder
                report.problems.append(str(err))
    local = verify_dataset(ds.root, deep=deep, progress=progress, expect_shards=expect_shards)
    for s in shards:
        listed = {e["path"] for e in s.manifest["files"]} | {MANIFEST_FILE}
        for rel in sorted(set(remote_files.get(s.path.name, {})) - listed):
            local.problems.append(f"{url}/shards/{s.path.name}/{rel}: not listed in its manifest")
    cache = str(ds.root)
    local.problems = [p.replace(cache, ds.url) for p in report.problems + local.problems]
    local.incomplete = [str(p) for p in ds.incomplete()]
    return local


def _missing_shards(report: VerifyReport, expected: int | None, present: set[int]) -> None:
    report.expected_shards = expected
    if expected is not None:
        report.missing = [i for i in range(expected) if i not in present]


def _index_of(name: str) -> int | None:
    """The shard index of a ``shard-NNNNNN`` or ``.tmp-shard-NNNNNN-...`` folder name, else None."""
    rest = name[len(TMP_PREFIX):] if name.startswith(TMP_PREFIX) else name[len("shard-"):] if name.startswith(
        "shard-") else None
    head = (rest or "").split("-", 1)[0]
    return int(head) if head.isdigit() else None


def _verify_chunk(root: Path, paths: list[Path], deep: bool) -> list[tuple[list[int], list[str], int]]:
    """A worker's share of ``verify --workers K``: each shard's (shards_ok, problems, frames) in order."""
    ds = Dataset(root)
    out = []
    for p in paths:
        r = VerifyReport()
        if (p / MANIFEST_FILE).exists():
            _verify_shard(p, deep, r, ds)
        out.append((r.shards_ok, r.problems, r.frames_checked))
    return out


def _verify_parallel(root: Path, dirs: list[Path], deep: bool, report: VerifyReport, workers: int, bar) -> None:
    """The shards in ``workers`` processes (``generator.formats.chunks.map_chunks``): the report a single process
    gives."""
    from functools import partial

    from generator.formats.chunks import map_chunks

    for ok, problems, frames in map_chunks(partial(_verify_chunk, root, deep=deep), dirs, workers, bar=bar):
        report.shards_ok += ok
        report.problems += problems
        report.frames_checked += frames
    bar.close()


def verify_dataset(root: str | Path, *, deep: bool = True, progress: bool = False,
                   cache_dir: str | Path | None = None, expect_shards: int | None = None,
                   workers: int = 1) -> VerifyReport:
    """Verify every complete shard of the dataset at ``root`` (a folder, or a URL read through the local cache in
    ``cache_dir``); never raises for bad data, reports it. ``expect_shards`` (default: ``dataset.json``'s
    ``num_shards``, which ``render --shards N`` records): shards ``0 .. N-1`` of which no folder exists at all are
    listed in ``missing``. ``workers`` > 1 checks the shards of a folder in that many processes (the same report)."""
    from generator.progress import tqdm  # tqdm where installed, else no bar (core install)

    if is_url(root):
        rep = _verify_remote(str(root), deep, progress, cache_dir, expect_shards)
        unfinished = {_index_of(str(p).rstrip("/").rsplit("/", 1)[-1]) for p in rep.incomplete}
        rep.missing = [i for i in rep.missing if i not in unfinished]  # prefixes without a manifest: incomplete
        return rep
    report = VerifyReport()
    try:
        ds = Dataset(root)
    except ShardFormatError as e:
        report.problems.append(str(e))
        return report
    for oid in ds.objects:
        try:
            p = ds.object_mesh_path(oid)
            if not p.is_file():
                report.problems.append(f"{p}: canonical mesh of object {oid} is missing")
        except ShardFormatError as e:
            report.problems.append(str(e))
    try:
        _verify_dataset_files(ds, report)
    except ShardFormatError as e:
        report.problems.append(str(e))
    sdir = Path(root) / "shards"
    entries = sorted(sdir.glob("shard-*")) if sdir.is_dir() else []
    dirs = []
    for p in entries:
        try:
            check_shard_entry(p)  # a shard replaced by a file is a problem, never "no shard"
            dirs.append(p)
        except ShardFormatError as e:
            report.problems.append(str(e))
    report.incomplete = [str(p) for p in ds.incomplete()]
    if workers > 1 and len(dirs) > 1:
        _verify_parallel(Path(root), dirs, deep, report, workers, tqdm(total=len(dirs), desc="verify", unit="shard",
                                                                       disable=not progress))
    for p in tqdm(dirs, desc="verify", unit="shard", disable=not progress) if workers <= 1 or len(dirs) <= 1 else ():
        if not (p / MANIFEST_FILE).exists():
            continue
        _verify_shard(p, deep, report, ds)
    present = {i for i in (_index_of(p.name) for p in [*entries, *(sdir.glob(f"{TMP_PREFIX}*") if sdir.is_dir()
                                                                     else [])]) if i is not None}
    _missing_shards(report, expect_shards if expect_shards is not None else ds.info.get("num_shards"), present)
    return report
