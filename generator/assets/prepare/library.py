"""One raw mesh -> one cached canonical object (``prepare_object``), and a whole library of them in spawned workers
with a deadline per mesh (``prepare_library``)."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from generator.assets.meshes import MeshRecord, balanced_subset, open_source
from generator.assets.prepare.clean import (
    RawMesh,
    _clean,
    _face_areas,
    load_raw_mesh,
    mesh_diameter,
    uv_coverage,
)
from generator.assets.prepare.collision import make_collision
from generator.assets.prepare.params import (
    PHYSICAL_DIAMETER_RANGE_M,
    PREPROCESS_VERSION,
    MeshRejectedError,
    PreparedObject,
    PrepareParams,
    PrepareReport,
    RejectedItem,
    content_hash,
    resolved_target,
    source_units,
)
from generator.assets.prepare.uv_bake import _unwrap, bake_texture
from generator.core.meshio import write_obj
from generator.run.deadlines import map_with_deadline


# ---------------------------------------------------------------------------------------------------- one object
def _obj_dir(cache_dir: Path, h: str) -> Path:
    return cache_dir / "objects" / h[:20]


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _save_texture(raw: RawMesh, out_dir: Path) -> Path:
    if raw.texture_file is not None:
        dst = out_dir / f"texture{raw.texture_file.suffix.lower().replace('.jpeg', '.jpg')}"
        shutil.copyfile(raw.texture_file, dst)
        return dst
    dst = out_dir / "texture.png"
    img = raw.image
    if img.mode not in ("RGB", "RGBA", "L", "LA"):
        img = img.convert("RGBA" if "A" in img.getbands() or "transparency" in img.info else "RGB")
    tmp = out_dir / ".texture.tmp.png"
    img.save(tmp, format="PNG")
    os.replace(tmp, dst)
    return dst


def _build_canonical(record: MeshRecord, target_d: float, params: PrepareParams, out_dir: Path) -> dict[str, Any]:
    """Steps 1-5 of the module docstring for one record; writes into ``out_dir``; returns the mesh facts."""
    raw = load_raw_mesh(record.mesh_path)
    c = _clean(raw.V, raw.F, params)
    V, F, notes = c.V, c.F, list(c.notes)
    uv = vcol = fcol = None
    if c.vert_idx is not None:  # per-vertex / per-face appearance follows the repairs (not a decimation)
        if raw.uv is not None and np.all(np.isfinite(raw.uv)):
            uv = raw.uv[c.vert_idx]
        if raw.vertex_colors is not None:
            vcol = raw.vertex_colors[c.vert_idx]
        if raw.face_colors is not None:
            fcol = raw.face_colors[c.face_idx]
    image = np.asarray(raw.image.convert("RGB")) if raw.image is not None and uv is not None else None

    if params.frame == "canonical":  # the source frame keeps the raw origin and axes: only units change
        lo, hi = V.min(axis=0), V.max(axis=0)
        V = V - (lo + hi) / 2.0
    raw_d = mesh_diameter(V)
    if raw_d <= 0:
        raise MeshRejectedError("zero_area", "all vertices coincide")
    units = None
    if params.scale_mode == "table":
        scale = float(target_d / raw_d)
    else:
        units, scale = source_units(raw_d) if params.scale_mode == "auto" else ("m", 1.0)
        lo_m, hi_m = PHYSICAL_DIAMETER_RANGE_M
        d_m = raw_d * scale
        if not lo_m <= d_m <= hi_m:
            hint = "is the mesh in millimetres? use assets.scale=auto" if params.scale_mode == "keep" else \
                f"read as {units} ({raw_d:.4g} raw units); use assets.scale=table to rescale it"
            raise MeshRejectedError("too_large" if d_m > hi_m else "too_small",
                                    f"diameter {d_m:.4g} m with assets.scale={params.scale_mode} is outside "
                                    f"[{lo_m:g}, {hi_m:g}] m ({hint})")
    if scale != 1.0:
        V = V * scale

    out_dir.mkdir(parents=True, exist_ok=True)
    texture_path: Path | None = None
    cov = uv_coverage(V, F, uv)
    if cov >= params.min_uv_coverage:
        uv_source = "source"
        if image is not None:
            texture_path = _save_texture(raw, out_dir)
    else:
        V, F, new_uv, vmap, uv_source = _unwrap(V, F)
        # Appearance that the new UVs would lose is re-baked into a texture laid out by them: a packed
        # multi-material atlas (ShapeNet), per-vertex (BOP-style PLY) or per-face colours.
        baked = None
        if image is not None:
            size = int(np.clip(max(image.shape[:2]), 256, 1024))
            baked = bake_texture(new_uv, F, size, uv_old=uv[vmap], image=image)
            notes.append(f"source UVs cover {cov:.0%} of the surface: texture re-baked onto {uv_source} UVs")
        elif vcol is not None:
            baked = bake_texture(new_uv, F, 1024 if len(F) > 20_000 else 512, vertex_colors=vcol[vmap])
            notes.append(f"vertex colours baked into a texture on {uv_source} UVs")
        elif fcol is not None:
            baked = bake_texture(new_uv, F, 1024 if len(F) > 20_000 else 512, face_colors=fcol)
            notes.append(f"face colours baked into a texture on {uv_source} UVs")
        if baked is not None:
            from PIL import Image

            texture_path = out_dir / "texture.png"
            tmp = out_dir / ".texture.tmp.png"
            Image.fromarray(baked).save(tmp)
            os.replace(tmp, texture_path)
            uv_source += "+baked"
        uv = new_uv

    mtllib = None
    if texture_path is not None:
        mtllib = "model.mtl"
        (out_dir / "model.mtl").write_text(f"newmtl material_0\nKd 1 1 1\nKs 0 0 0\nmap_Kd {texture_path.name}\n")
    write_obj(
        out_dir / "model.obj", V, F, uv, mtllib=mtllib, material="material_0" if mtllib else None,
        header=f"canonical mesh of {record.object_id} (metres, "
               f"{'bbox-centred' if params.frame == 'canonical' else 'source frame'}, scale {scale:.9g})",
    )

    meta: dict[str, Any] = {"uv_source": uv_source, "notes": notes, "n_vertices": int(len(V))}
    if params.scale_mode != "table":  # (table objects keep the facts they had: cached entries stay valid)
        meta["scale_mode"] = params.scale_mode
        meta["source_units"] = units
    if raw.base_color is not None and texture_path is None:
        meta["base_color"] = list(raw.base_color)
    if raw.n_geometries > 1:
        meta["n_source_parts"] = raw.n_geometries
    return {
        "mesh_file": "model.obj",  # names relative to the entry's folder: a moved cache stays valid
        "texture_file": texture_path.name if texture_path is not None else None,
        "scale": scale,
        "diameter_m": mesh_diameter(V),
        "bbox_min": V.min(axis=0).tolist(),
        "bbox_max": V.max(axis=0).tolist(),
        "n_faces": int(len(F)),
        "area_m2": float(_face_areas(V, F).sum()),
        "meta": meta,
    }


def _collision_for(mesh_path: Path, h: str, params: PrepareParams) -> tuple[Path, str, bool]:
    """(collision path, method used, served from cache) for the canonical mesh with hash ``h``."""
    key = hashlib.sha256((h + json.dumps(params.collision_key(), sort_keys=True)).encode()).hexdigest()[:12]
    out = mesh_path.parent / f"collision-{params.collision}-{key}.obj"
    info = out.with_suffix(".json")
    if out.is_file() and info.is_file():
        return out, json.loads(info.read_text())["method"], True
    method = make_collision(mesh_path, out, params)
    _write_json(info, {"method": method, "params": params.collision_key()})
    return out, method, False


def prepare_object(
    record: MeshRecord, cache_dir: str | os.PathLike, *, seed: int = 0, params: PrepareParams | None = None
) -> tuple[PreparedObject, bool]:
    """Prepare one record (or serve it from the cache).

    Returns:
        (the canonical object, True when nothing had to be computed).

    Raises:
        MeshRejectedError: the mesh cannot be used (also when a cached rejection is found).
    """
    params = params or PrepareParams()
    cache_dir = Path(cache_dir)
    if not Path(record.mesh_path).is_file():
        raise MeshRejectedError("missing_file", f"{record.mesh_path} does not exist")
    target_d = resolved_target(record, seed, params)
    h = content_hash(record, target_d, params)
    d = _obj_dir(cache_dir, h)
    done, rejected = d / "prepared.json", d / "rejected.json"

    if rejected.is_file():
        r = json.loads(rejected.read_text())
        raise MeshRejectedError(r["reason"], r["detail"], cached=True)
    facts = None
    if done.is_file():
        facts = json.loads(done.read_text())
        files = [facts.get("mesh_file")] + ([facts["texture_file"]] if facts.get("texture_file") else [])
        if facts.get("version") != PREPROCESS_VERSION or not all(f and (d / f).is_file() for f in files):
            facts = None
    cached = facts is not None
    if facts is None:
        try:
            facts = _build_canonical(record, target_d, params, d)
        except MeshRejectedError as e:
            d.mkdir(parents=True, exist_ok=True)
            _write_json(rejected, {"reason": e.reason, "detail": e.detail, "mesh_path": record.mesh_path})
            raise
        facts["version"] = PREPROCESS_VERSION
        _write_json(done, facts)  # last: marks the folder complete

    mesh_path = d / facts["mesh_file"]
    col, method, col_cached = _collision_for(mesh_path, h, params)
    meta = dict(facts["meta"])
    meta["collision_method"] = method
    obj = PreparedObject(
        object_id=record.object_id,
        category=record.category,
        source=record.source,
        mesh_path=str(mesh_path),
        collision_path=str(col),
        texture_path=str(d / facts["texture_file"]) if facts.get("texture_file") else None,
        scale=float(facts["scale"]),
        diameter_m=float(facts["diameter_m"]),
        bbox_min=tuple(float(x) for x in facts["bbox_min"]),
        bbox_max=tuple(float(x) for x in facts["bbox_max"]),
        n_faces=int(facts["n_faces"]),
        content_hash=h,
        area_m2=float(facts["area_m2"]),
        source_path=str(record.mesh_path),
        meta=meta,
        frame=params.frame,
    )
    return obj, cached and col_cached


def _prepare_safe(record: MeshRecord, cache_dir: str, seed: int, params: PrepareParams) -> tuple[str, Any, bool]:
    """Never raises: ("ok", PreparedObject, cached) or ("rejected", RejectedItem, cached)."""
    try:
        obj, cached = prepare_object(record, cache_dir, seed=seed, params=params)
        return "ok", obj, cached
    except MeshRejectedError as e:
        return "rejected", RejectedItem(record.object_id, record.mesh_path, e.reason, e.detail), e.cached
    except Exception as e:  # one broken mesh (or a bug it triggers) must never stop a library run
        item = RejectedItem(record.object_id, record.mesh_path, "prepare_error", f"{type(e).__name__}: {e}")
        return "rejected", item, False


# ---------------------------------------------------------------------------------------------------- library
def _records_of(source: Any, cache_dir: Path, seed: int) -> list[MeshRecord]:
    if isinstance(source, str | os.PathLike) or source is None:
        return open_source(source, cache_dir, seed=seed).records()
    if hasattr(source, "records"):
        return list(source.records())
    return list(source)


def record_rejection(record: MeshRecord, cache_dir: str | os.PathLike, seed: int, params: PrepareParams,
                     reason: str, detail: str) -> None:
    """Cache a rejection decided outside ``prepare_object`` (a ``timeout``), so the next run skips the mesh too."""
    try:
        d = _obj_dir(Path(cache_dir), content_hash(record, resolved_target(record, seed, params), params))
        d.mkdir(parents=True, exist_ok=True)
        _write_json(d / "rejected.json", {"reason": reason, "detail": detail, "mesh_path": record.mesh_path})
    except OSError:  # the file vanished or the cache is unwritable: the rejection is still reported
        pass


def prepare_library(
    source: str | os.PathLike | Iterable[MeshRecord] | Any,
    cache_dir: str | os.PathLike,
    *,
    max_objects: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    params: PrepareParams | None = None,
    preparer: Callable[..., tuple[str, Any, bool]] | None = None,
) -> tuple[list[PreparedObject], PrepareReport]:
    """Prepare every mesh of ``source`` (a spec string/path, a ``MeshSource`` or ``MeshRecord``s).

    Bad meshes are rejected with a recorded reason and never stop the run (a spec naming a path that does not
    exist raises ``FileNotFoundError`` before any work: that is a configuration error, not a bad mesh).
    Results keep the source's order. ``max_objects`` prepares a seeded, category-stratified subset
    (``generator.assets.meshes.balanced_subset``); the report lists what was chosen from how many.

    ``workers >= 1`` prepares in that many spawned worker processes (``generator.run.deadlines``), each mesh with a
    deadline of ``params.prepare_timeout_s``: a mesh past it is killed with its worker and rejected as
    ``timeout`` (cached, like other rejections), a worker that dies (a native crash) costs its mesh as
    ``worker_crashed`` (not cached: it may be the machine), and the run goes on with a fresh worker.
    ``workers=0`` prepares in this process, without deadlines (debugging, tests that patch the steps).
    ``preparer`` replaces ``_prepare_safe`` (same signature; picklable): a hook for tests.
    Everything is cached under ``cache_dir``: a second run with the same inputs only hashes files.

    Returns:
        (prepared objects, report).
    """
    t0 = time.perf_counter()
    params = params or PrepareParams()
    cache_dir = Path(cache_dir)
    candidates = _records_of(source, cache_dir, seed)
    records = balanced_subset(candidates, max_objects, seed)
    report = PrepareReport(n_records=len(records), n_candidates=len(candidates),
                           candidate_categories=dict(sorted(Counter(r.category for r in candidates).items())),
                           chosen=[(r.object_id, r.category) for r in records])
    results: list[tuple[str, Any, bool] | None] = [None] * len(records)
    prep = preparer or _prepare_safe

    bar = _progress(len(records), progress, "preparing meshes")
    try:
        if workers <= 0:
            for i, rec in enumerate(records):
                results[i] = prep(rec, str(cache_dir), seed, params)
                bar.update(1)
        else:
            call = functools.partial(_apply_preparer, prep, cache_dir=str(cache_dir), seed=seed, params=params)
            timeout = params.prepare_timeout_s if params.prepare_timeout_s > 0 else None
            for i, out in map_with_deadline(call, records, workers=workers, timeout_s=timeout):
                rec = records[i]
                if out.status == "ok":
                    results[i] = out.value
                else:
                    reason = {"timeout": "timeout", "crashed": "worker_crashed"}.get(out.status, "prepare_error")
                    detail = out.detail if out.status != "timeout" else (
                        f"preparation took longer than assets.prepare_timeout_s = {params.prepare_timeout_s:g} s "
                        "(worker killed)")
                    if reason == "timeout":
                        record_rejection(rec, cache_dir, seed, params, reason, detail)
                        bar.write(f"{rec.object_id}: rejected ({detail})")
                    results[i] = ("rejected", RejectedItem(rec.object_id, rec.mesh_path, reason, detail), False)
                bar.update(1)
    finally:
        bar.close()

    objects: list[PreparedObject] = []
    for status, item, cached in results:  # type: ignore[misc]
        report.n_cached += int(cached)
        if status == "ok":
            objects.append(item)
            if item.meta.get("notes"):
                report.repairs[item.object_id] = list(item.meta["notes"])
        else:
            report.rejected.append(item)
    report.n_prepared = len(objects)
    report.elapsed_s = time.perf_counter() - t0
    return objects, report


def _apply_preparer(prep: Callable[..., tuple[str, Any, bool]], record: MeshRecord, *, cache_dir: str, seed: int,
                    params: PrepareParams) -> tuple[str, Any, bool]:
    return prep(record, cache_dir, seed, params)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def write(self, msg: str) -> None:  # quiet: the report's summary lists every rejection
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, desc: str) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from generator.progress import tqdm  # a bar on a terminal, else periodic lines
    except ImportError:
        return _NoBar()
    return tqdm(total=total, desc=desc, unit="mesh", file=sys.stderr)


def objects_table(objects: Sequence[PreparedObject]) -> list[dict[str, Any]]:
    """JSON-ready rows (``PreparedObject.to_dict``) for a dataset's object table."""
    return [o.to_dict() for o in objects]
