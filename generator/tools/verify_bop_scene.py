"""One scene folder of a BOP dataset (``SPLIT/NNNNNN``) checked for ``generator.tools.verify_bop`` (its docstring
lists the checks and the tolerances): the three JSON files entry by entry, the image files, and, when ``deep``, their
pixels against ``scene_gt_info.json``. ``check_scene`` never raises: each problem is one line naming the file.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from generator.core.conventions import is_rotation
from generator.formats.bop_scene import _image_file, _load_array
from generator.formats.files import read_json
from generator.formats.shards import ShardFormatError

__all__ = ["BBOX_TOL", "DEPTH_RANGE_M", "PX_TOL", "PX_TOL_FRACT", "ROT_TOL", "SceneContext", "check_chunk",
           "check_scene", "is_int", "is_num", "load_keyed", "nums_error"]

PX_TOL, PX_TOL_FRACT, BBOX_TOL = 10, 0.02, 2  # pixel-count / box tolerances for folders that are not our export
DEPTH_RANGE_M = (0.05, 20.0)  # plausible median depth of an image
ROT_TOL = 1e-3  # BOP's rotations are stored with 6-8 decimals
IMAGE_DIRS = ("rgb", "gray", "depth", "mask", "mask_visib")


@dataclass(frozen=True)
class SceneContext:
    """What a scene check needs of the folder (picklable: sent to worker processes)."""
    size: tuple[int, int] | None  # camera file (width, height)
    depth_scale: float | None  # camera file's
    obj_ids: frozenset[int] | None  # models/models_info.json's (None: unreadable, not checked)
    exact: bool  # our export: pixel counts and boxes must match the masks exactly
    deep: bool


# ------------------------------------------------------------------------------------------------------- values
def is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def nums_error(v: Any, n: int, what: str) -> str | None:
    """None when ``v`` is a list of ``n`` finite numbers, else what is wrong."""
    if not isinstance(v, list):
        return f"{what} is {type(v).__name__}, need a list of {n} numbers"
    if len(v) != n:
        return f"{what} has {len(v)} values, need {n}"
    if not all(is_num(x) for x in v):
        return f"{what} holds values that are not finite numbers"
    return None


def load_keyed(path: Path, bad: list[str], *, optional: bool = False) -> dict[int, Any] | None:
    """A JSON object keyed by non-negative ints (im_id, obj_id) -> ``{int: value}``; None when missing or bad."""
    if optional and not path.exists():
        return None
    try:
        d = read_json(path)
    except ShardFormatError as e:
        bad.append(str(e))
        return None
    if not isinstance(d, dict):
        bad.append(f"{path}: expected a JSON object keyed by id, got {type(d).__name__}")
        return None
    out = {}
    for k, v in d.items():
        if not (isinstance(k, str) and k.isdigit()):
            bad.append(f"{path}: key {k!r} is not a non-negative integer id")
            continue
        out[int(k)] = v
    return out


def _close(n_mask: int, n_json: int, exact: bool) -> bool:
    return n_mask == n_json if exact else abs(n_mask - n_json) <= max(PX_TOL, PX_TOL_FRACT * max(n_mask, n_json))


def _bbox(m: np.ndarray) -> list[int]:
    """bop_toolkit ``misc.calc_2d_bbox`` of a mask: ``[x, y, x_max - x_min, y_max - y_min]``; empty: ``[-1] * 4``."""
    ys, xs = np.nonzero(m)
    if not len(xs):
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


# ---------------------------------------------------------------------------------------------------- one scene
def _cam_errors(c: Any, ctx: SceneContext) -> tuple[list[str], float | None]:
    """What is wrong with one ``scene_camera.json`` entry, and its depth scale (mm per stored step; None: unknown)."""
    if not isinstance(c, dict):
        return [f"expected an object, got {type(c).__name__}"], None
    errs = [e for e in (nums_error(c.get("cam_K"), 9, "cam_K"),) if e]
    K = c.get("cam_K")
    if not errs and not (K[0] > 0 and K[4] > 0 and K[3] == K[6] == K[7] == 0 and K[8] == 1):
        errs.append(f"cam_K {K} is not an intrinsic matrix (fx, fy > 0, last row 0 0 1)")
    scale = ctx.depth_scale
    if "depth_scale" in c:
        scale = float(c["depth_scale"]) if is_num(c["depth_scale"]) and c["depth_scale"] > 0 else None
        if scale is None:
            errs.append(f"depth_scale {c['depth_scale']!r} is not a number > 0")
    elif scale is None:
        errs.append("no depth_scale (here or in the camera file)")
    if ("cam_R_w2c" in c) != ("cam_t_w2c" in c):
        errs.append("cam_R_w2c and cam_t_w2c come together")
    elif "cam_R_w2c" in c:
        err = nums_error(c["cam_R_w2c"], 9, "cam_R_w2c") or nums_error(c["cam_t_w2c"], 3, "cam_t_w2c")
        if err is None and not is_rotation(np.reshape(c["cam_R_w2c"], (3, 3)), ROT_TOL):
            err = "cam_R_w2c is not a rotation (orthonormal, det +1)"
        errs += [err] if err else []
    return errs, scale


def _gt_errors(e: Any, ctx: SceneContext) -> list[str]:
    if not isinstance(e, dict):
        return [f"expected an object, got {type(e).__name__}"]
    errs = []
    err = nums_error(e.get("cam_R_m2c"), 9, "cam_R_m2c")
    if err is None and not is_rotation(np.reshape(e["cam_R_m2c"], (3, 3)), ROT_TOL):
        err = "cam_R_m2c is not a rotation (orthonormal, det +1)"
    errs += [err] if err else []
    err = nums_error(e.get("cam_t_m2c"), 3, "cam_t_m2c")
    if err is None and not e["cam_t_m2c"][2] > 0:
        err = f"cam_t_m2c {e['cam_t_m2c']} puts the object behind the camera (z <= 0)"
    errs += [err] if err else []
    if not is_int(e.get("obj_id")):
        errs.append(f"obj_id {e.get('obj_id')!r} is not an int")
    elif ctx.obj_ids is not None and e["obj_id"] not in ctx.obj_ids:
        errs.append(f"obj_id {e['obj_id']} is not in models/models_info.json")
    return errs


def _info_errors(e: Any) -> list[str]:
    if not isinstance(e, dict):
        return [f"expected an object, got {type(e).__name__}"]
    wrong = [k for k in ("bbox_obj", "bbox_visib") if not (isinstance(e.get(k), list) and len(e[k]) == 4
                                                             and all(is_int(x) for x in e[k]))]
    wrong += [k for k in ("px_count_all", "px_count_valid", "px_count_visib") if not (is_int(e.get(k)) and e[k] >= 0)]
    if not (is_num(e.get("visib_fract")) and 0.0 <= e["visib_fract"] <= 1.0):
        wrong.append("visib_fract")
    if wrong:
        return [f"missing or invalid {', '.join(wrong)} (boxes 4 ints, pixel counts ints >= 0, visib_fract in "
                "[0, 1])"]
    errs = []
    vis, all_px = e["px_count_visib"], e["px_count_all"]
    if (vis == 0) != (e["bbox_visib"] == [-1, -1, -1, -1]):
        errs.append(f"bbox_visib {e['bbox_visib']} with px_count_visib={vis} (empty box [-1, -1, -1, -1] iff 0)")
    want = min(1.0, vis / all_px) if all_px > 0 else 0.0
    if abs(e["visib_fract"] - want) > 1e-4:
        errs.append(f"visib_fract {e['visib_fract']} is not px_count_visib / px_count_all = {want:.6g}")
    return errs


def _check_entries(d: Path, cam: dict[int, Any], gt: dict[int, Any] | None, info: dict[int, Any] | None,
                   ctx: SceneContext, bad: list[str]) -> dict[int, tuple[float | None, list[Any], list[Any]]]:
    """The three JSON files, entry by entry -> im_id -> (depth_scale, GTs, infos: [] unless one per GT)."""
    cpath, gpath, ipath = d / "scene_camera.json", d / "scene_gt.json", d / "scene_gt_info.json"
    for other, p in ((gt, gpath), (info, ipath)):
        if other is not None and set(other) != set(cam):
            extra, lack = sorted(set(other) - set(cam)), sorted(set(cam) - set(other))
            bad.append(f"{p}: im_ids differ from {cpath.name}'s" + (f"; extra {extra[:10]}" if extra else "")
                       + (f"; missing {lack[:10]}" if lack else ""))
    out = {}
    for im, c in sorted(cam.items()):
        errs, scale = _cam_errors(c, ctx)
        bad += [f"{cpath}: im_id {im}: {e}" for e in errs]
        gts = gt.get(im, []) if gt is not None else []
        infos = info.get(im, []) if info is not None else []
        for what, p in ((gts, gpath), (infos, ipath)):
            if not isinstance(what, list):
                bad.append(f"{p}: im_id {im}: expected a list (one entry per GT), got {type(what).__name__}")
        gts, infos = (gts if isinstance(gts, list) else []), (infos if isinstance(infos, list) else [])
        for g, e in enumerate(gts):
            bad += [f"{gpath}: im_id {im} gt {g}: {x}" for x in _gt_errors(e, ctx)]
        if info is not None and len(infos) != len(gts):
            bad.append(f"{ipath}: im_id {im}: {len(infos)} entries, {gpath.name} has {len(gts)} GTs")
        for g, e in enumerate(infos):
            bad += [f"{ipath}: im_id {im} gt {g}: {x}" for x in _info_errors(e)]
        out[im] = (scale, gts, infos if info is not None and len(infos) == len(gts) else [])
    return out


def _mask(a: np.ndarray | None) -> np.ndarray | None:
    """A decoded mask PNG as bool (> 127, as ``BopScene`` reads them)."""
    if a is None or a.dtype == bool:
        return a
    return (a[..., 0] if a.ndim == 3 else a) > 127


def _box_ok(box: list[int], want: list[int], n: int, exact: bool) -> bool:
    if exact:
        return box == want
    if min(box) < 0 or min(want) < 0:  # one of them empty: only a few edge pixels may differ
        return min(box) < 0 and min(want) < 0 or n <= PX_TOL
    return all(abs(a - b) <= BBOX_TOL for a, b in zip(box, want, strict=True))


def _check_images(d: Path, entries: dict[int, tuple[float | None, list[Any], list[Any]]], ctx: SceneContext,
                  bad: list[str], *, masks: bool = True) -> int:
    """Image files of every im_id: present, sized as the camera file says; decoded and compared when ``deep``."""
    from PIL import Image

    for sub in IMAGE_DIRS:  # files that name no im_id / GT
        names = sorted(os.listdir(d / sub)) if (d / sub).is_dir() else []
        for n in names:
            if n.startswith("."):
                continue
            im_s, _, g_s = n.split(".", 1)[0].partition("_")
            if not im_s.isdigit() or (int(im_s) not in entries):
                bad.append(f"{d / sub / n}: not an im_id of {d / 'scene_camera.json'}")
            elif sub.startswith("mask") and masks and (not g_s.isdigit() or int(g_s) >= len(entries[int(im_s)][1])):
                bad.append(f"{d / sub / n}: no such GT in {d / 'scene_gt.json'}")
    need_masks = any(gts for _, gts, _ in entries.values())
    for sub in ("mask", "mask_visib"):
        if need_masks and not (d / sub).is_dir():
            bad.append(f"{d / sub}: missing (masks of the GTs in {d / 'scene_gt.json'})")
    size, said = ctx.size, "the camera file"
    decoded = 0
    depth_off: list[tuple[Path, float]] = []
    for im, (scale, gts, infos) in sorted(entries.items()):
        stem = f"{im:06d}"
        files = {"rgb": _image_file(d / "rgb", stem) or _image_file(d / "gray", stem),
                 "depth": _image_file(d / "depth", stem, (".png", ".tif"))}
        for g in range(len(gts)):
            for sub in ("mask", "mask_visib"):
                p = d / sub / f"{stem}_{g:06d}.png"
                files[f"{sub}/{g}"] = p if p.is_file() else None
                if files[f"{sub}/{g}"] is None and (d / sub).is_dir():
                    bad.append(f"{p}: missing (GT {g} of im_id {im} in {d / 'scene_gt.json'})")
        if files["rgb"] is None:
            bad.append(f"{d / 'rgb' / stem}.png: missing (no rgb/ or gray/ image of im_id {im})")
        if files["depth"] is None:
            bad.append(f"{d / 'depth' / stem}.png: missing (no depth image of im_id {im})")
        arrays: dict[str, np.ndarray] = {}
        for key, p in files.items():
            if p is None:
                continue
            try:
                if ctx.deep:
                    a = _load_array(p)
                    wh = (a.shape[1], a.shape[0])
                    arrays[key] = a
                else:
                    with Image.open(p) as f:
                        wh = f.size
            except ShardFormatError as e:
                bad.append(str(e))
                continue
            except Exception as e:  # noqa: BLE001 (Pillow raises many types for bad headers)
                bad.append(f"{p}: cannot read the image header: {type(e).__name__}: {e}")
                continue
            if size is None:
                size, said = wh, f"{p.name} (the scene's first image; no usable camera file)"
            if wh != size:
                bad.append(f"{p}: {wh[0]}x{wh[1]} px, {said} says {size[0]}x{size[1]}")
                arrays.pop(key, None)
        if ctx.deep and "rgb" in arrays:
            decoded += 1
        depth = arrays.get("depth")
        if depth is not None:
            if depth.ndim != 2 or depth.dtype.kind not in "iu" or depth.dtype.itemsize < 2 or depth.min() < 0:
                bad.append(f"{files['depth']}: depth must be one channel of 16-bit unsigned ints, got "
                           f"{depth.dtype} {depth.shape}")
                depth = None
            elif scale is not None and (depth > 0).any():
                med = float(np.median(depth[depth > 0])) * float(scale) / 1000.0
                if not DEPTH_RANGE_M[0] <= med <= DEPTH_RANGE_M[1]:
                    depth_off.append((files["depth"], med))
        for g, e in enumerate(infos):
            if not isinstance(e, dict):
                continue
            mv, m = _mask(arrays.get(f"mask_visib/{g}")), _mask(arrays.get(f"mask/{g}"))
            pv, pm = files[f"mask_visib/{g}"], files[f"mask/{g}"]
            info_at = f"{d / 'scene_gt_info.json'} im_id {im} gt {g}"
            if mv is not None and is_int(e.get("px_count_visib")):
                n = int(mv.sum())
                if not _close(n, e["px_count_visib"], ctx.exact):
                    bad.append(f"{pv}: {n} px, {info_at} says px_count_visib={e['px_count_visib']}")
                box, want = _bbox(mv), e.get("bbox_visib")
                if isinstance(want, list) and len(want) == 4 and all(is_int(x) for x in want) and not _box_ok(
                        box, want, n, ctx.exact):
                    bad.append(f"{pv}: box {box} (x, y, x_max - x_min, y_max - y_min), {info_at} says "
                               f"bbox_visib={want}")
            if m is not None and mv is not None:
                outside = int((mv & ~m).sum())
                if outside > (0 if ctx.exact else max(PX_TOL, PX_TOL_FRACT * int(mv.sum()))):
                    bad.append(f"{pv}: {outside} px outside {pm}")
            if m is not None and depth is not None and is_int(e.get("px_count_valid")):
                n = int((m & (depth > 0)).sum())
                if not _close(n, e["px_count_valid"], ctx.exact):
                    bad.append(f"{pm}: {n} px with depth, {info_at} says px_count_valid={e['px_count_valid']}")
    if depth_off:
        p, med = depth_off[0]
        bad.append(f"{p}: median depth {med:.4g} m (stored value x depth_scale mm) outside [{DEPTH_RANGE_M[0]}, "
                   f"{DEPTH_RANGE_M[1]}] m; {len(depth_off)} of {len(entries)} image(s) of the scene: a wrong "
                   "depth_scale?")
    return decoded


def check_scene(ctx: SceneContext, d: Path) -> tuple[bool, list[str], int]:
    """One scene folder -> (ok, problems, images decoded); never raises."""
    bad: list[str] = []
    try:
        cam = load_keyed(d / "scene_camera.json", bad)
        if cam is None:
            return False, bad, 0
        gt = load_keyed(d / "scene_gt.json", bad, optional=True)
        gt_known = gt is not None or not (d / "scene_gt.json").exists()  # else unreadable: GT checks are moot
        info = load_keyed(d / "scene_gt_info.json", bad, optional=gt is None)
        if gt is None and gt_known and info is not None:
            bad.append(f"{d / 'scene_gt_info.json'}: present without {d / 'scene_gt.json'}")
        entries = _check_entries(d, cam, gt, info if gt_known else None, ctx, bad)
        n = _check_images(d, entries, ctx, bad, masks=gt_known)
    except Exception as e:  # noqa: BLE001 (a bug of this checker must not hide the other scenes' report)
        bad.append(f"{d}: cannot check: {type(e).__name__}: {e}")
        n = 0
    return not bad, bad, n


def check_chunk(ctx: SceneContext, dirs: list[Path]) -> list[tuple[bool, list[str], int]]:
    return [check_scene(ctx, d) for d in dirs]


