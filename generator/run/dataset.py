"""A dataset folder: ``dataset.json`` created once under a lock (object table, config, checksums) or checked
against the config; its objects; output errors (disk full, read-only) turned into user errors."""

from __future__ import annotations

import errno
import fcntl
import os
import re
import shutil
import sys
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from generator.config import ConfigError, GeneratorConfig, config_from_dict
from generator.core.scene import DatasetObject
from generator.errors import InputError, OutputError, UserError
from generator.formats.shards import (
    DATASET_FILE,
    DATASET_SCHEMA,
    DATASET_SCHEMA_VERSION,
    SHARDS_DIR,
    TMP_PREFIX,
    ShardFormatError,
    dataset_files,
    fsync_dir,
    read_dataset_info,
    write_dataset_info,
)


class DatasetConfigMismatchError(InputError):
    """The dataset folder was rendered with another config; resuming must never mix configs."""


@dataclass
class DatasetContext:
    """What every worker needs to render shards of one dataset."""

    root: Path
    config: GeneratorConfig
    objects: list[DatasetObject]
    textures: list[str] = field(default_factory=list)
    hdris: list[str] = field(default_factory=list)
    pbr_sets: list[Any] = field(default_factory=list)  # generator.assets.pbr.PBRSet

    @property
    def pool_files(self) -> list[str]:
        """Every file of the texture, HDRI and PBR pools (what ``scenes.json``'s content references resolve to)."""
        return self.textures + self.hdris + [f for s in self.pbr_sets for f in s.files]


# ---------------------------------------------------------------------------------------------------- dataset
#: How long a worker waits for another process holding a dataset's creation lock (which prepares the object
#: library: bounded, since every mesh has a deadline) before it gives up with an error.
DATASET_LOCK_TIMEOUT_S = 3 * 3600.0


@contextmanager
def _locked(path: Path, timeout_s: float = DATASET_LOCK_TIMEOUT_S):
    """Hold an exclusive ``flock`` on ``path``; wait at most ``timeout_s`` for it (the kernel releases the lock of
    a process that dies, so a dead holder never blocks). Raises ``OutputError`` after the deadline."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        t0, told = time.monotonic(), False
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() - t0 > timeout_s:
                    raise OutputError(f"{path}: another process held this lock for over {timeout_s:.0f} s; "
                                      "is a render of this folder stuck? (delete nothing: stop that process)") from None
                if not told:
                    print(f"waiting for another process to finish creating {path.parent} ...", file=sys.stderr)
                    told = True
                time.sleep(0.5)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


_OUTPUT_ERRNOS = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only file system",
                  errno.EACCES: "permission denied", errno.EPERM: "operation not permitted"}


# What libraries that lose the errno (OpenEXR raises RuntimeError('Failed to write pixel data to image file "…".
# No space left on device.')) still say in their message: the C library's strerror texts.
_DISK_FULL_TEXTS = {"No space left on device": errno.ENOSPC, "Disk quota exceeded": errno.EDQUOT}
MIN_FREE_BYTES = 1 << 20  # below this, a write error without an errno is taken as a full disk


def _free_bytes(path: Path) -> int | None:
    """Bytes this process may still write on the file system of ``path`` (``None`` if unknown)."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        st = os.statvfs(p)
    except OSError:
        return None
    return (st.f_bfree if os.geteuid() == 0 else st.f_bavail) * st.f_frsize


def _output_errno(e: BaseException, path: Path | None) -> int | None:
    """The user-fixable errno behind ``e``: its own, one named in its message, or ENOSPC when the output file
    system has (almost) no space left."""
    if isinstance(e, OSError) and e.errno in _OUTPUT_ERRNOS:
        return e.errno
    if not isinstance(e, OSError | RuntimeError) or isinstance(e, UserError):
        return None
    for text, code in _DISK_FULL_TEXTS.items():
        if text.lower() in str(e).lower():
            return code
    if path is not None and (free := _free_bytes(path)) is not None and free < MIN_FREE_BYTES:
        return errno.ENOSPC
    return None


@contextmanager
def output_errors(what: str, path: str | Path | None = None):
    """Turn the OS errors a user can fix (full disk, read-only, permissions) into one clear ``OutputError``.

    A disk-full error is recognised also when a library dropped its errno (OpenEXR raises a bare
    ``RuntimeError``): by the strerror text in its message, or by the free space left under ``path``.
    """
    try:
        yield
    except (OSError, RuntimeError) as e:
        code = _output_errno(e, Path(path) if path is not None else None)
        if code is None:
            raise
        filename = getattr(e, "filename", None)
        if not filename:
            quoted = re.search(r'"([^"]+)"', str(e))  # OpenEXR quotes the file it failed to write
            filename = quoted.group(1) if quoted else (str(path) if path is not None else "")
        raise OutputError(f"{what}: {_OUTPUT_ERRNOS[code]} ({filename}). Complete shards are kept; "
                          "fix it and rerun the same command to resume.") from e


def _objects_from_table(root: Path, table: list[dict[str, Any]]) -> list[DatasetObject]:
    out = []
    for o in table:
        out.append(
            DatasetObject(
                obj_id=int(o["obj_id"]),
                name=o["name"],
                category=o.get("category", "unknown"),
                source=o.get("source", ""),
                mesh_path=str(root / o["mesh"]),
                diameter_m=float(o["diameter_m"]),
                collision_path=str(root / o["collision"]) if o.get("collision") else None,
                texture_path=str(root / o["texture"]) if o.get("texture") else None,
                symmetry=o.get("symmetry"),
            )
        )
    return out


def prepare_objects(cfg: GeneratorConfig, progress: bool) -> tuple[list[Any], dict[str, Any]]:
    """Prepare the configured mesh library into canonical objects (cached by content hash); also returns
    ``dataset.json``'s ``library`` record (which meshes ``assets.max_objects`` chose, from how many)."""
    from generator.assets.meshes import open_source, source_defaults
    from generator.assets.prepare import PrepareParams, prepare_library

    a = cfg.assets
    source = open_source(a.meshes, Path(a.cache), seed=cfg.seed)
    scale, frame = source_defaults(source)
    params = PrepareParams(size_range_m=(a.min_diameter_m, a.max_diameter_m), collision=a.collision,
                           max_faces=a.max_faces, prepare_timeout_s=a.prepare_timeout_s,
                           vhacd_timeout_s=a.vhacd_timeout_s, size_jitter=a.size_jitter,
                           scale_mode=a.scale or scale, frame=a.frame or frame)
    workers = max(1, min(4, os.cpu_count() or 1))  # V-HACD is ~1 s per mesh: use the cores, once (cached)
    prepared, report = prepare_library(source, Path(a.cache), max_objects=a.max_objects, seed=cfg.seed,
                                       progress=progress, params=params, workers=workers)
    if not prepared:
        reasons = "; ".join(f"{r}" for r in list(getattr(report, "rejected", []))[:5])
        raise InputError(f"no usable meshes in {a.meshes!r}: {report.n_records if hasattr(report, 'n_records') else 0} "
                         f"candidate file(s), all rejected or none found ({reasons or 'no mesh files'})")
    chosen = Counter(c for _, c in report.chosen)
    library = {
        "selection": "all" if len(report.chosen) == report.n_candidates else "category-stratified",
        "candidates": report.n_candidates,
        "categories": {c: {"candidates": n, "chosen": chosen.get(c, 0)}
                       for c, n in report.candidate_categories.items()},
        "chosen": [{"name": name, "category": c} for name, c in report.chosen],
        "rejected": sorted(r.object_id for r in report.rejected),
        "scale": params.scale_mode,  # config.assets.scale / frame, or the source's defaults when those are null
        "frame": params.frame,
    }
    return prepared, library


def _copy_obj(src: Path, dst: Path, texture_name: str | None) -> None:
    """Copy a canonical OBJ under its dataset name, with a material file that points at its renamed texture
    (so any mesh viewer shows it textured), or without material lines when it has no texture."""
    out = []
    for line in src.read_text().splitlines():
        if line.startswith(("mtllib ", "usemtl ")):
            continue
        out.append(line)
    if texture_name:
        stem = dst.stem
        (dst.parent / f"{stem}.mtl").write_text(f"newmtl {stem}\nKd 1 1 1\nmap_Kd {texture_name}\n")
        head = [i for i, line in enumerate(out) if line.startswith("v ")]
        at = head[0] if head else 0
        out[at:at] = [f"mtllib {stem}.mtl", f"usemtl {stem}"]
    dst.write_text("\n".join(out) + "\n")


def _build_object_table(root: Path, prepared: list[Any]) -> list[dict[str, Any]]:
    """Copy the canonical meshes (and collision shapes, textures) into ``root/models``; the object table."""
    models = root / "models"
    (models / "collision").mkdir(parents=True, exist_ok=True)
    table = []
    for k, p in enumerate(sorted(prepared, key=lambda p: p.object_id), start=1):
        stem = f"obj_{k:06d}"
        tex_ext = Path(p.texture_path).suffix.lower() if p.texture_path else None
        _copy_obj(Path(p.mesh_path), models / f"{stem}.obj", f"{stem}{tex_ext}" if tex_ext else None)
        entry: dict[str, Any] = {
            "obj_id": k,
            "name": p.object_id,
            "category": p.category,
            "source": p.source,
            "mesh": f"models/{stem}.obj",
            "scale": float(p.scale),
            "frame": getattr(p, "frame", "canonical"),
            "diameter_m": float(p.diameter_m),
            "bbox_min": [float(x) for x in p.bbox_min],
            "bbox_max": [float(x) for x in p.bbox_max],
            "n_faces": int(p.n_faces),
            "content_hash": p.content_hash,
            "symmetry": None,
        }
        if p.collision_path:
            shutil.copyfile(p.collision_path, models / "collision" / f"{stem}.obj")
            entry["collision"] = f"models/collision/{stem}.obj"
        if p.texture_path:
            shutil.copyfile(p.texture_path, models / f"{stem}{tex_ext}")
            entry["texture"] = f"models/{stem}{tex_ext}"
        table.append(entry)
    return table


def pool_order(path: str) -> tuple[str, ...]:
    """Sort key of a texture/HDRI pool that does not depend on where the files live: the file name, then its
    parents from the nearest up. Built-in photographs (inside the venv) and procedural images (in the cache) then
    interleave the same way on every machine, and a user folder keeps one order wherever it is mounted."""
    parts = Path(path).parts
    return (parts[-1].lower(), parts[-1], *reversed(parts[:-1]))


def _pools(cfg: GeneratorConfig) -> tuple[list[str], list[str], list[Any]]:
    from generator.assets.hdri import hdri_pool
    from generator.assets.pbr import pbr_pool
    from generator.assets.textures import texture_pool

    cache = Path(cfg.assets.cache)
    try:
        textures = sorted(texture_pool(cfg.assets.textures, cache), key=pool_order)
    except FileNotFoundError as e:
        raise InputError(f"textures: {e}") from e
    try:
        hdris = sorted(hdri_pool(cfg.assets.hdris, cache, n=cfg.assets.num_hdris), key=pool_order)
    except FileNotFoundError as e:
        raise InputError(f"HDRIs: {e}") from e
    try:
        pbr_sets = sorted(pbr_pool(cfg.assets.pbr_textures, cache), key=lambda s: pool_order(s.color))
    except FileNotFoundError as e:
        raise InputError(f"PBR textures: {e}") from e
    return textures, hdris, pbr_sets


def open_or_create_dataset(
    root: str | Path,
    cfg: GeneratorConfig,
    *,
    progress: bool = True,
    prepared: list[Any] | None = None,
    pools: tuple[list[str], ...] | None = None,
) -> DatasetContext:
    """Create ``root/dataset.json`` (object table, resolved config, hash) or check an existing one matches ``cfg``.

    Several workers may call this at once: creation happens under a file lock, and an existing dataset with a
    different config hash is refused (resuming must never mix configs). ``prepared`` (objects with the fields of
    ``generator.assets.prepare.PreparedObject``) and ``pools`` (textures, hdris[, PBR sets]: none when left out)
    replace the configured asset sources, e.g. in tests.
    """
    cfg.validate()  # a config built in code gets the same checks as a loaded one, before anything is written
    root = Path(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create output folder {root}: {e.strerror}") from e
    if not os.access(root, os.W_OK):
        raise OutputError(f"output folder {root} is not writable (read-only file system or permissions)")
    dpath = root / DATASET_FILE
    with output_errors(f"preparing dataset folder {root}", root), _locked(root / ".dataset.lock"):
        if dpath.exists():
            info = read_dataset_info(root)  # any version read, checked key by key; never rewritten (nor upgraded)
            if info["config_hash"] != cfg.hash():
                raise DatasetConfigMismatchError(
                    f"{root} was rendered with a different config (hash {info['config_hash'][:12]} vs "
                    f"{cfg.hash()[:12]}); render into a new --out folder, or use the same config to resume"
                )
            _check_models_sizes(root, info)
        else:
            existing = _existing_shards(root)
            if existing:
                # Never build a new object table (and models/) under shards whose obj_ids refer to the old one.
                raise DatasetConfigMismatchError(
                    f"{dpath} is missing but {root / SHARDS_DIR} holds {len(existing)} shard folder(s) "
                    f"({existing[0].name}, ...): refusing to write a new dataset.json and models/ under them; "
                    "restore dataset.json, or render into a new --out folder"
                )
            library = None
            if prepared is None:
                prepared, library = prepare_objects(cfg, progress)
            table = _build_object_table(root, prepared)
            info = {
                "schema": DATASET_SCHEMA,
                "schema_version": DATASET_SCHEMA_VERSION,
                "name": root.name,
                "units": "metres",
                "camera_convention": "OpenCV (x right, y down, z forward); K pixel centres at integer coordinates",
                "pose_convention": "T_cam_obj maps canonical-mesh points (models/) to camera points",
                "config": cfg.to_dict(),
                "config_hash": cfg.hash(),
                "created_unix": time.time(),
                "objects": table,
                "files": dataset_files(root),
            }
            if library is not None:
                info["library"] = library
            _fsync_tree(root / "models")  # the files dataset.json vouches for are on disk before it is
            (root / SHARDS_DIR).mkdir(exist_ok=True)
            info = write_dataset_info(root, info)  # objects.json, then dataset.json naming it
    textures, hdris, *pbr = pools if pools is not None else _pools(cfg)
    return DatasetContext(root=root, config=cfg, objects=_objects_from_table(root, info["objects"]),
                          textures=textures, hdris=hdris, pbr_sets=list(pbr[0]) if pbr else [])


def record_num_shards(root: str | Path, n: int) -> int | None:
    """Record in ``dataset.json`` that the dataset should hold shards ``0 .. n-1`` (``num_shards``, an optional key:
    the largest ``n`` any ``render --shards`` asked for; ``verify`` reports shards below it that are missing).
    Version-2 and -3 files only (``self_sha256`` is recomputed; a version-1 file is never rewritten). Returns the value
    recorded, None when nothing was (version 1)."""
    root = Path(root)
    dpath = root / DATASET_FILE
    with output_errors(f"recording the shard count in {dpath}", root), _locked(root / ".dataset.lock"):
        info = read_dataset_info(root)
        if info["schema_version"] < 2:
            return None
        old = info.get("num_shards")
        if isinstance(old, int) and old >= n:
            return old
        info["num_shards"] = int(n)
        write_dataset_info(root, info)  # version 3: objects.json is unchanged and not rewritten
        return int(n)


def _check_models_sizes(root: Path, info: dict[str, Any]) -> None:
    """Resume only where ``dataset.json`` (version 2) describes the ``models/`` on disk: a dataset.json replaced by
    another run's (same config, another object table) would render new shards against the wrong meshes. Sizes
    only, so every worker can afford it; ``verify`` compares the checksums."""
    for e in info.get("files", []):
        p = root / e["path"]
        try:
            size = p.stat().st_size
        except OSError:
            size = None
        if size != e["size"]:
            raise DatasetConfigMismatchError(
                f"{root / DATASET_FILE} does not describe {p} ({'missing' if size is None else f'{size} B'}, it lists "
                f"{e['size']} B): dataset.json was replaced or models/ changed; restore them, or render into a new "
                "--out folder"
            )


def _existing_shards(root: Path) -> list[Path]:
    """Shard folders (complete or being written) under ``root/shards``."""
    sdir = root / SHARDS_DIR
    if not sdir.is_dir():
        return []
    return sorted(p for p in sdir.iterdir() if p.name.startswith(("shard-", TMP_PREFIX)))


def _fsync_tree(folder: Path) -> None:
    if not folder.is_dir():
        return
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    for d in sorted({p.parent for p in folder.rglob("*")} | {folder}):
        fsync_dir(d)


def load_dataset_config(root: str | Path) -> GeneratorConfig:
    """The config recorded in ``root/dataset.json`` (checked; a malformed one is a ``ShardFormatError``)."""

    info = read_dataset_info(root)
    try:
        return config_from_dict(info["config"])
    except (ConfigError, TypeError, ValueError, KeyError, AttributeError) as e:
        raise ShardFormatError(f"{Path(root) / DATASET_FILE}: 'config' is not a valid generator config: {e}") from e


