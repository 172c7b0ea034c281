"""``python -m generator verify --data BOPDIR [--split S]``: check a BOP dataset folder (ours from ``export-bop``, or
one downloaded from the BOP site) against the BOP-scenewise layout of bop_toolkit's ``docs/bop_datasets_format.md``.
This module checks the folder and runs the scenes; ``generator.tools.verify_bop_scene`` checks one scene.

The folder: the camera file (``camera.json``, else ``camera_uw.json`` / ``camera_*.json``, as ``BopDataset`` picks
it: ``cx``, ``cy``, ``fx``, ``fy`` numbers, ``width``, ``height`` positive ints, optional ``depth_scale`` > 0); every
``models*/`` holding a ``models_info.json`` (``models/`` must): entries keyed by obj_id (``diameter`` > 0, ``min_*``,
``size_*`` numbers, optional symmetries of the right shapes) and one ``obj_NNNNNN.ply`` per object that parses;
``test_targets_bop19.json`` naming images of ``test/``; split folders holding scene folders; ``bop_export.json``
(ours: an unfinished export and ``.tmp-*`` scene folders are incomplete, scenes it records but that are absent are
missing, as ``--expect-shards N`` makes scenes 0 .. N-1 expected).

A scene: ``scene_camera.json`` (``cam_K`` 9 finite numbers of an intrinsic matrix, ``depth_scale`` > 0 here or in
the camera file, optional ``cam_R_w2c`` rotation with ``cam_t_w2c``), ``scene_gt.json`` (``cam_R_m2c`` 9 numbers
of a rotation, ``cam_t_m2c`` 3 with z > 0, ``obj_id`` in ``models/models_info.json``), ``scene_gt_info.json``
(``bbox_obj`` / ``bbox_visib`` 4 ints, ``px_count_all`` / ``px_count_valid`` / ``px_count_visib`` ints >= 0,
``visib_fract`` in [0, 1] and = ``px_count_visib / px_count_all``, ``bbox_visib`` empty iff ``px_count_visib`` is 0,
one entry per GT); the same im_ids in the three files; for every im_id an ``rgb/`` (or ``gray/``) and a ``depth/``
image, ``mask/`` and ``mask_visib/IMID_GTID.png`` per GT, and no image naming an unknown im_id or GT; every image
``width`` x ``height`` of the camera file. A scene without ``scene_gt.json`` (private test ground truth) has images
only.

``deep`` (the default; ``--shallow``: image sizes from the headers, nothing decoded, PLY headers only) decodes every
image: depth is one channel of 16-bit integers whose median valid value times ``depth_scale`` is within
``DEPTH_RANGE_M`` (0.05 to 20 m; one line per scene); each ``mask_visib`` has ``px_count_visib`` pixels and the box
``bbox_visib`` (bop_toolkit ``misc.calc_2d_bbox``: ``[x, y, x_max - x_min, y_max - y_min]``, ``[-1, -1, -1, -1]``
when empty) and lies inside its ``mask``, whose pixels with depth number ``px_count_valid``. These hold exactly for
our exports (``bop_export.json`` present: the masks are the annotations). Elsewhere bop_toolkit writes
``scene_gt_info.json`` (``scripts/calc_gt_info.py``: the model rendered on a canvas 3x the image) and the masks
(``scripts/calc_gt_masks.py``: rendered at image size) separately, with the same visibility test (depth tolerance
delta, ``visib_mode="bop19"``), so edge pixels may differ: a count may be off by ``max(PX_TOL, PX_TOL_FRACT x
count)`` (10 px, 2 %), a box coordinate by ``BBOX_TOL`` (2 px). ``px_count_all`` is not compared with ``mask``: BOP
counts the silhouette outside the image too, ours counts the rasterised model, which ``mask`` unites with the
visible mask.

Splits of BOP-webdataset shards (``SPLIT/shard-*.tar``, or such a folder itself, its models here or beside it) are
checked by ``generator.tools.verify_bop_tar`` (its docstring lists the checks): the tars, their members, the JSON
of every image as above, the RLE masks against ``gt_info.json`` and ``key_to_shard.json``; no camera file is needed
(every image carries its ``camera.json``).

Never raises on bad data: every problem is one line naming the file. ``workers`` > 1 checks the scenes in that many
processes, in contiguous chunks merged in order: the report one process gives.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.errors import UsageError
from generator.formats.bop_read import (
    EXPORT_MARKER,
    TARGETS_BOP19,
    _find_camera_file,
    bop_splits,
    is_bop_folder,
    is_webdataset_folder,
)
from generator.formats.files import read_json
from generator.formats.ply import read_ply
from generator.formats.shards import ShardFormatError
from generator.tools.verify_bop_scene import (
    BBOX_TOL,
    DEPTH_RANGE_M,
    PX_TOL,
    PX_TOL_FRACT,
    SceneContext,
    check_chunk,
    check_scene,
    is_int,
    is_num,
    load_keyed,
    nums_error,
)

__all__ = ["BBOX_TOL", "DEPTH_RANGE_M", "PX_TOL", "PX_TOL_FRACT", "BopVerifyReport", "bop_target", "print_report",
           "verify_bop"]


@dataclass
class BopVerifyReport:
    root: str = ""
    splits: list[str] = field(default_factory=list)
    scenes_ok: list[str] = field(default_factory=list)  # "SPLIT/NNNNNN"
    scenes_checked: int = 0
    problems: list[str] = field(default_factory=list)
    incomplete: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # "SPLIT/NNNNNN" expected but absent
    expected_from: str | None = None  # "--expect-shards N" or "bop_export.json"
    frames_checked: int = 0
    tars_ok: list[str] = field(default_factory=list)  # "SPLIT/shard-NNNNNN.tar" (BOP-webdataset splits)
    tars_checked: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def bop_target(path: str | os.PathLike, split: str | None) -> tuple[Path, str | None] | None:
    """``(root, split)`` when ``path`` is a BOP folder or one of its split folders, else None (our dataset, a URL,
    anything else). ``--split`` for something that is not a BOP folder, or naming another split than the split
    folder given, is a ``UsageError``."""
    s = str(path)
    p = Path(s)
    target = None
    if "://" not in s and p.is_dir():
        if is_bop_folder(p):
            target = (p, split)
        elif is_bop_folder(p.parent) and p.name in bop_splits(p.parent):
            if split is not None and split != p.name:
                raise UsageError(f"--split {split}: {p} is the split folder {p.name!r}")
            target = (p.parent, p.name)
    if target is None and split is not None:
        raise UsageError(f"--split {split}: {path} is not a BOP dataset folder (--split is for BOP folders only)")
    return target


# --------------------------------------------------------------------------------------------------- the folder
def _check_camera(root: Path, bad: list[str]) -> tuple[tuple[int, int] | None, float | None]:
    path = _find_camera_file(root)
    if path is None:
        bad.append(f"{root / 'camera.json'}: missing (no camera*.json)")
        return None, None
    try:
        c = read_json(path)
    except ShardFormatError as e:
        bad.append(str(e))
        return None, None
    if not isinstance(c, dict):
        bad.append(f"{path}: expected a JSON object")
        return None, None
    wrong = [k for k in ("cx", "cy", "fx", "fy") if not is_num(c.get(k))]
    wrong += [k for k in ("width", "height") if not (is_int(c.get(k)) and c[k] > 0)]
    if "depth_scale" in c and not (is_num(c["depth_scale"]) and c["depth_scale"] > 0):
        wrong.append("depth_scale")
    if wrong:
        bad.append(f"{path}: missing or invalid {', '.join(wrong)} (cx, cy, fx, fy numbers; width, height positive "
                   "ints; depth_scale > 0)")
    size = (c["width"], c["height"]) if "width" not in wrong and "height" not in wrong else None
    ds = float(c["depth_scale"]) if "depth_scale" in c and "depth_scale" not in wrong else None
    return size, ds


def _check_models(mdir: Path, deep: bool, bad: list[str]) -> frozenset[int] | None:
    path = mdir / "models_info.json"
    info = load_keyed(path, bad)
    if info is None:
        return None
    for oid, v in sorted(info.items()):
        where = f"{path}: obj {oid}"
        if not isinstance(v, dict):
            bad.append(f"{where}: expected an object, got {type(v).__name__}")
            continue
        keys = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
        wrong = [k for k in keys if not is_num(v.get(k))]
        wrong += [k for k in ("diameter",) if k not in wrong and not v[k] > 0]
        wrong += [k for k in keys[4:] if k not in wrong and v[k] < 0]
        if wrong:
            bad.append(f"{where}: missing or invalid {', '.join(wrong)} (numbers in mm; diameter > 0, sizes >= 0)")
        sd = v.get("symmetries_discrete", [])
        if not isinstance(sd, list) or any(nums_error(s, 16, "") for s in sd):
            bad.append(f"{where}: symmetries_discrete must be a list of 16-number lists (4x4 row-major, mm)")
        sc = v.get("symmetries_continuous", [])
        if not isinstance(sc, list) or any(not isinstance(s, dict) or nums_error(s.get("axis"), 3, "")
                                           or nums_error(s.get("offset", [0, 0, 0]), 3, "") for s in sc):
            bad.append(f"{where}: symmetries_continuous must be a list of {{axis: 3 numbers, offset: 3 numbers}}")
        ply = mdir / f"obj_{oid:06d}.ply"
        try:
            if not ply.is_file():
                bad.append(f"{ply}: missing (the model of obj {oid} in {path})")
            elif deep:
                m = read_ply(ply)
                if not len(m.vertices) or not np.all(np.isfinite(m.vertices)):
                    bad.append(f"{ply}: no vertices, or non-finite ones")
            else:
                with open(ply, "rb") as f:
                    head = f.read(1 << 16)
                if not head.startswith(b"ply") or b"end_header" not in head:
                    bad.append(f"{ply}: not a PLY file (no 'ply' ... 'end_header' header)")
        except (ShardFormatError, OSError, ValueError) as e:
            bad.append(str(e) if isinstance(e, ShardFormatError) else f"{ply}: cannot read: {e}")
    return frozenset(info)


def _split_dirs(root: Path) -> list[str]:
    """Folders holding at least one scene folder (digits), models and hidden ones aside."""
    out = []
    for p in sorted(root.iterdir()):
        if p.is_dir() and not p.name.startswith((".", "models")):
            try:
                if any(q.is_dir() and q.name.isdigit() for q in p.iterdir()):
                    out.append(p.name)
            except OSError:
                continue
    return out


def _check_targets(root: Path, bad: list[str]) -> None:
    """``test_targets_bop19.json``: a list of ``{scene_id, im_id, obj_id, inst_count}`` naming test images."""
    path = root / TARGETS_BOP19
    if not path.exists():
        return
    try:
        data = read_json(path)
    except ShardFormatError as e:
        bad.append(str(e))
        return
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    if not isinstance(data, list) or not all(isinstance(t, dict) and all(is_int(t.get(k)) for k in keys)
                                             for t in data):
        bad.append(f"{path}: expected a list of {{{', '.join(keys)}}} (ints)")
        return
    test = root / "test"
    if not test.is_dir():
        return
    cams: dict[int, dict[int, Any] | None] = {}
    for i, t in enumerate(data):
        sid = t["scene_id"]
        if sid not in cams:
            cams[sid] = load_keyed(test / f"{sid:06d}" / "scene_camera.json", [], optional=True)
        if cams[sid] is None or t["im_id"] not in cams[sid]:
            bad.append(f"{path}: entry {i}: scene {sid} im_id {t['im_id']} is not an image of {test}")
            return


# ------------------------------------------------------------------------------------------------------ the run
def _export_record(root: Path, bad: list[str]) -> dict[str, Any] | None:
    path = root / EXPORT_MARKER
    if not path.exists():
        return None
    try:
        rec = read_json(path)
    except ShardFormatError as e:
        bad.append(str(e))
        return {}
    if not isinstance(rec, dict) or not isinstance(rec.get("splits", {}), dict):
        bad.append(f"{path}: expected a JSON object with 'splits'")
        return {}
    return rec


def verify_bop(root: str | os.PathLike, *, split: str | None = None, deep: bool = True, workers: int = 1,
               expect_shards: int | None = None, progress: bool = False) -> BopVerifyReport:
    """Verify the BOP folder ``root`` (one ``split``, or every split folder). ``expect_shards`` N: each split checked
    should hold scenes 0 .. N-1 (the shard indices of an export of ours); default: the scenes ``bop_export.json``
    records. Never raises for bad data, reports it."""
    from generator.progress import tqdm

    root = Path(root)
    rep = BopVerifyReport(root=str(root))
    if not root.is_dir():
        rep.problems.append(f"{root}: not a BOP dataset folder (does not exist)")
        return rep
    if is_webdataset_folder(root):  # a folder of BOP-webdataset shards is one split itself
        base = next((d for d in (root, root.parent) if (d / "models" / "models_info.json").is_file()), root)
        ids = None
        if (base / "models" / "models_info.json").is_file():
            ids = _check_models(base / "models", deep, rep.problems)
        else:
            rep.problems.append(f"{root / 'models' / 'models_info.json'}: missing (here or in {root.parent})")
        rec = _export_record(base, rep.problems) if (base / EXPORT_MARKER).is_file() else None
        _check_web(rep, [root], ids, rec, deep, workers, progress)
        return rep
    found = _split_dirs(root)
    web = [w for w in bop_splits(root) if w not in found and (split is None or w == split)]
    size, scale = (None, None) if web and not found else _check_camera(root, rep.problems)  # tars carry cameras
    if not (root / "models" / "models_info.json").is_file():
        dirs = sorted(p.name for p in root.glob("models*") if p.is_dir())
        rep.problems.append(f"{root / 'models' / 'models_info.json'}: missing (model folders here: {dirs})")
    obj_ids = None
    for mdir in sorted(p for p in root.glob("models*") if (p / "models_info.json").is_file()):
        ids = _check_models(mdir, deep, rep.problems)
        if mdir.name == "models":
            obj_ids = ids
    rec = _export_record(root, rep.problems)
    _check_targets(root, rep.problems)
    if split is not None and split not in found and split not in web:
        rep.problems.append(f"{root / split}: no such split folder with scenes (splits here: {found + web})")
    rep.splits = [split] if split is not None and split in found else ([] if split is not None else found)
    if split is None and not found and not web:
        rep.problems.append(f"{root}: no split folder with scene folders (SPLIT/NNNNNN/scene_camera.json)")
    scenes: list[Path] = []
    for s in rep.splits:
        sdir = root / s
        try:
            present = sorted(p for p in sdir.iterdir() if p.is_dir() and p.name.isdigit())
        except OSError as e:
            rep.problems.append(f"{sdir}: cannot list: {e.strerror or e}")
            continue
        scenes += present
        rep.incomplete += [str(p) for p in sorted(sdir.glob(".tmp-*"))]
        srec = ((rec or {}).get("splits") or {}).get(s)
        if isinstance(srec, dict) and srec.get("complete") is False:
            rep.incomplete.append(f"{sdir} (bop_export.json: export not finished; rerun export-bop to resume)")
        names = {p.name for p in present}
        expected: set[str] = set()
        if expect_shards is not None:
            expected, rep.expected_from = {f"{i:06d}" for i in range(expect_shards)}, f"--expect-shards {expect_shards}"
        elif isinstance(srec, dict) and isinstance(srec.get("scenes"), dict):
            expected, rep.expected_from = set(srec["scenes"]), EXPORT_MARKER
            for name, e in sorted(srec["scenes"].items()):
                cam = load_keyed(sdir / name / "scene_camera.json", [], optional=True) if name in names else None
                want = e.get("num_images") if isinstance(e, dict) else None
                if cam is not None and is_int(want) and len(cam) != want:
                    rep.problems.append(f"{sdir / name / 'scene_camera.json'}: {len(cam)} images, {EXPORT_MARKER} "
                                        f"records {want}")
        rep.missing += [f"{s}/{n}" for n in sorted(expected - names)]
    ctx = SceneContext(size=size, depth_scale=scale, obj_ids=obj_ids, exact=rec is not None, deep=deep)
    bar = tqdm(total=len(scenes), desc="verify", unit="scene", disable=not progress)
    results: list[tuple[bool, list[str], int]] = []
    if workers > 1 and len(scenes) > 1:
        from functools import partial

        from generator.formats.chunks import map_chunks

        results = map_chunks(partial(check_chunk, ctx), scenes, workers, bar=bar)
    else:
        for d in scenes:
            results.append(check_scene(ctx, d))
            bar.update(1)
    bar.close()
    for d, (ok, problems, n) in zip(scenes, results, strict=True):
        rep.scenes_checked += 1
        rep.problems += problems
        rep.frames_checked += n
        if ok:
            rep.scenes_ok.append(f"{d.parent.name}/{d.name}")
    _check_web(rep, [root / w for w in web], obj_ids, rec, deep, workers, progress)
    return rep


def _check_web(rep: BopVerifyReport, dirs: list[Path], obj_ids: frozenset[int] | None, rec: dict[str, Any] | None,
               deep: bool, workers: int, progress: bool) -> None:
    """The BOP-webdataset splits ``dirs`` (``generator.tools.verify_bop_tar``) into ``rep``."""
    from generator.tools.verify_bop_tar import TarContext, verify_web_split

    ctx = TarContext(obj_ids=obj_ids, exact=rec is not None, deep=deep)
    for d in dirs:
        srec = ((rec or {}).get("splits") or {}).get(d.name)
        w = verify_web_split(d, ctx, record=srec if isinstance(srec, dict) else None, workers=workers,
                             progress=progress)
        rep.splits.append(d.name)
        rep.problems += w.problems
        rep.incomplete += w.incomplete
        rep.missing += w.missing
        rep.tars_ok += w.tars_ok
        rep.tars_checked += w.tars_checked
        rep.frames_checked += w.frames_checked
        if w.missing:
            rep.expected_from = EXPORT_MARKER


def print_report(rep: BopVerifyReport, strict: bool) -> int:
    """``verify``'s lines and exit status for a BOP folder (the table of ``generator.errors``)."""
    from generator.errors import EXIT_INPUT, EXIT_OK, EXIT_PROBLEMS

    for p in rep.problems:
        print(f"PROBLEM  {p}")
    for p in rep.incomplete:
        print(f"INCOMPLETE  {p}")
    for s in rep.missing:
        if s.endswith(".tar"):
            print(f"MISSING  tar {s}: absent, recorded by {EXPORT_MARKER}")
        else:
            print(f"MISSING  scene {s}: no scene folder, expected by {rep.expected_from}")
    missing = f", {len(rep.missing)} missing" if rep.missing else ""
    tars = f"{len(rep.tars_ok)} of {rep.tars_checked} tar(s) OK, " if rep.tars_checked else ""
    scenes = f"{len(rep.scenes_ok)} of {rep.scenes_checked} scene(s) OK, " if rep.scenes_checked or not tars else ""
    print(f"{rep.root}: BOP folder, split(s) {', '.join(rep.splits) or '-'}: {scenes}{tars}{len(rep.problems)} "
          f"problem(s), {len(rep.incomplete)} incomplete{missing}, {rep.frames_checked} image(s) decoded")
    if rep.problems:
        return EXIT_INPUT
    return EXIT_PROBLEMS if strict and (rep.incomplete or rep.missing) else EXIT_OK
