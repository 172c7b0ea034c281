"""A split of BOP-webdataset shards (``SPLIT/shard-NNNNNN.tar``, ``SPLIT/key_to_shard.json``; the layout of
bop_toolkit's ``bop_toolkit_lib/dataset/bop_webdataset.py``, summarised in ``generator.formats.bop_webdataset``)
checked for ``generator.tools.verify_bop``.

A tar: readable to its end-of-archive blocks (a tar cut short, or with a damaged header, is one line), regular
members named ``KEY.SUFFIX`` (the key ends at the name's first dot, webdataset's rule; no absolute or ``..`` paths,
no name twice), every key with the full member set (``rgb.png|jpg`` or ``gray.*``, ``depth.png``, ``camera.json``,
``gt.json``, ``gt_info.json``, ``mask.json``, ``mask_visib.json``) and no other member. Each image's JSON as the
scenewise checks (``generator.tools.verify_bop_scene``): ``camera.json`` ``cam_K`` 9 numbers of an intrinsic matrix
and ``depth_scale`` > 0; ``gt.json`` a list of ``cam_R_m2c`` rotations, ``cam_t_m2c`` in front of the camera,
``obj_id`` in ``models/models_info.json``; ``gt_info.json`` one entry per GT (4-int boxes, pixel counts, a
consistent ``visib_fract``); ``mask.json`` / ``mask_visib.json`` one COCO RLE per GT (``"0"`` .. ``"N-1"``, list
counts summing to the image's ``size`` [H, W]) whose visible pixels number ``px_count_visib``; all of one image size
(the tar's first image's: the reader's assumption). ``deep`` (the default; ``--shallow``: image sizes from the
headers, nothing decoded) also decodes the images: depth one channel of 16-bit ints with a plausible median depth
(``DEPTH_RANGE_M``, one line per tar), ``bbox_visib`` the box of ``mask_visib``, which lies inside ``mask``, whose
pixels with depth number ``px_count_valid``. Exact for our export (``bop_export.json``), with the scenewise
tolerances elsewhere.

The split: ``key_to_shard.json`` an object ``key -> tar number`` listing exactly the keys found, each in the tar
that holds it, no key in two tars; for our export the tars ``bop_export.json`` records (missing ones are
``MISSING``, one of another size a problem; an unfinished export and ``.tmp-*`` tars are ``INCOMPLETE``).

Never raises on bad data: one line per problem naming the tar and member (``TAR:KEY.SUFFIX: ...``). ``workers`` > 1
checks the tars in that many processes, in contiguous chunks merged in order: the report of one process.
"""

from __future__ import annotations

import io
import json
import re
import tarfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from generator.tools.verify_bop_scene import (
    DEPTH_RANGE_M,
    PX_TOL,
    PX_TOL_FRACT,
    SceneContext,
    _bbox,
    _box_ok,
    _cam_errors,
    _close,
    _gt_errors,
    _info_errors,
    is_int,
)

__all__ = ["IMAGE_MEMBERS", "REQUIRED_MEMBERS", "TarContext", "WebSplitReport", "check_tar", "verify_web_split"]

IMAGE_MEMBERS = ("rgb.png", "rgb.jpg", "rgb.jpeg", "gray.png", "gray.tiff")
REQUIRED_MEMBERS = ("depth.png", "camera.json", "gt.json", "gt_info.json", "mask.json", "mask_visib.json")
KEY_TO_SHARD = "key_to_shard.json"
_TAR = re.compile(r"^shard-(\d+)\.tar$")
_LIST = 10  # keys named in one line


@dataclass(frozen=True)
class TarContext:
    """What a tar check needs of the folder (picklable: sent to worker processes)."""
    obj_ids: frozenset[int] | None  # models/models_info.json's (None: unreadable, not checked)
    exact: bool  # our export: pixel counts and boxes must match the masks exactly
    deep: bool


@dataclass
class TarResult:
    problems: list[str]
    keys: list[str]  # the image keys found, sorted
    decoded: int  # rgb images decoded


@dataclass
class WebSplitReport:
    problems: list[str] = field(default_factory=list)
    incomplete: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # "SPLIT/shard-NNNNNN.tar" recorded by bop_export.json
    tars_ok: list[str] = field(default_factory=list)  # "SPLIT/shard-NNNNNN.tar"
    tars_checked: int = 0
    frames_checked: int = 0


# ---------------------------------------------------------------------------------------------------- one tar
def _scan(path: Path, bad: list[str]) -> dict[str, dict[str, tuple[int, int]]] | None:
    """key -> {suffix -> (data offset, size)} by a header scan, with the name / end-of-archive checks; None when the
    tar cannot be read (one line in ``bad``)."""
    out: dict[str, dict[str, tuple[int, int]]] = {}
    seen: set[str] = set()
    n = 0
    try:
        size = path.stat().st_size
        with tarfile.open(path, mode="r:") as tf:
            for m in tf:
                n += 1
                name = m.name
                where = f"{path}:{name}"
                if name in seen:
                    bad.append(f"{where}: a second member of this name")
                    continue
                seen.add(name)
                if not m.isfile():
                    bad.append(f"{where}: stray member (a {'folder' if m.isdir() else 'link or special file'}, "
                               "not an image's file)")
                    continue
                parts = PurePosixPath(name).parts
                base = parts[-1] if parts else ""
                if name.startswith("/") or ".." in parts or "." not in base or base.startswith("."):
                    bad.append(f"{where}: not a well-formed member name (KEY.SUFFIX, relative, no '..')")
                    continue
                stem, ext = base.split(".", 1)  # webdataset: the key ends at the name's first dot
                if ext not in IMAGE_MEMBERS + REQUIRED_MEMBERS:
                    bad.append(f"{where}: stray member (suffix {ext!r} is none of {', '.join(IMAGE_MEMBERS)}, "
                               f"{', '.join(REQUIRED_MEMBERS)})")
                    continue
                if m.offset_data + m.size > size:
                    bad.append(f"{where}: truncated ({m.size} bytes at {m.offset_data}, the tar has {size})")
                    return None
                out.setdefault(name[: len(name) - len(base)] + stem, {})[ext] = (int(m.offset_data), int(m.size))
            end = tf.offset
        with open(path, "rb") as fh:
            fh.seek(end)
            tail = fh.read(512)
    except (tarfile.TarError, OSError, UnicodeError) as e:
        bad.append(f"{path}: not a readable tar after {n} member(s) ({type(e).__name__}: {e}); truncated or damaged")
        return None
    if len(tail) < 512 or tail.count(0) != 512:
        what = "ends" if len(tail) < 512 else "has a damaged member header"
        bad.append(f"{path}: truncated or damaged: it {what} at byte {end} after {n} member(s), where a member header "
                   "or the end-of-archive blocks belong")
        return None
    return out


class _Tar:
    """One tar's members read by seek + read, with the problems of one tar (``bad``)."""

    def __init__(self, path: Path, fh: Any, members: dict[str, dict[str, tuple[int, int]]], bad: list[str]) -> None:
        self.path, self.fh, self.members, self.bad = path, fh, members, bad

    def read(self, key: str, ext: str) -> bytes | None:
        off, size = self.members[key][ext]
        self.fh.seek(off)
        data = self.fh.read(size)
        if len(data) != size:
            self.bad.append(f"{self.path}:{key}.{ext}: truncated")
            return None
        return data

    def json(self, key: str, ext: str) -> Any:
        if ext not in self.members[key]:
            return None
        data = self.read(key, ext)
        try:
            return None if data is None else json.loads(data)
        except ValueError as e:
            self.bad.append(f"{self.path}:{key}.{ext}: not JSON ({e})")
            return None

    def image(self, key: str, ext: str, deep: bool) -> tuple[tuple[int, int] | None, np.ndarray | None]:
        """((W, H), the decoded array when ``deep``) of an image member; (None, None) when unreadable."""
        from PIL import Image

        data = self.read(key, ext)
        if data is None:
            return None, None
        try:
            with Image.open(io.BytesIO(data)) as im:
                return im.size, (np.asarray(im) if deep else None)
        except Exception as e:  # noqa: BLE001 (Pillow raises many types for bad data)
            self.bad.append(f"{self.path}:{key}.{ext}: cannot decode the image: {type(e).__name__}: {e}")
            return None, None


def _rle(rle: Any, hw: tuple[int, int] | None) -> tuple[str | None, np.ndarray | None]:
    """(what is wrong, the runs) of one COCO RLE."""
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        return "not an RLE mask ({counts, size})", None
    size, counts = rle["size"], rle["counts"]
    if not (isinstance(size, list) and len(size) == 2 and all(is_int(v) and v > 0 for v in size)):
        return f"size {size!r} is not [H, W] (2 positive ints)", None
    if isinstance(counts, str):
        return "compressed (string) RLE counts; BOP-webdataset stores a list of runs", None
    if not (isinstance(counts, list) and all(is_int(v) and v >= 0 for v in counts)):
        return "counts is not a list of ints >= 0", None
    c = np.asarray(counts, dtype=np.int64)
    if int(c.sum()) != size[0] * size[1]:
        return f"runs sum to {int(c.sum())}, not H x W = {size[0]} x {size[1]}", None
    if hw is not None and tuple(size) != hw:
        return f"size {size} differs from the image's [{hw[0]}, {hw[1]}]", None
    return None, c


def _decode_rle(c: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    return np.repeat((np.arange(len(c)) % 2).astype(bool), c).reshape(hw, order="F")


def _check_key(ctx: TarContext, t: _Tar, key: str, state: dict[str, Any]) -> int:
    """One image's members; returns 1 when its rgb image was decoded. ``state``: the tar's image size (``size``,
    ``said``) and depth outliers (``depth_off``)."""
    at, have, bad = f"{t.path}:{key}", t.members[key], t.bad
    rgb = next((e for e in IMAGE_MEMBERS if e in have), None)
    if rgb is None:
        bad.append(f"{at}.rgb.png: missing (no rgb.png|jpg or gray member of image {key})")
    bad += [f"{at}.{e}: missing (every image has {', '.join(REQUIRED_MEMBERS)})" for e in REQUIRED_MEMBERS
            if e not in have]
    sctx = SceneContext(size=None, depth_scale=None, obj_ids=ctx.obj_ids, exact=ctx.exact, deep=ctx.deep)
    cam, gts, infos = t.json(key, "camera.json"), t.json(key, "gt.json"), t.json(key, "gt_info.json")
    scale = None
    if cam is not None:
        errs, scale = _cam_errors(cam, sctx)
        bad += [f"{at}.camera.json: {e}" for e in errs]
    for what, ext in ((gts, "gt.json"), (infos, "gt_info.json")):
        if what is not None and not isinstance(what, list):
            bad.append(f"{at}.{ext}: expected a JSON list (one entry per GT), got {type(what).__name__}")
    gts = gts if isinstance(gts, list) else None
    infos = infos if isinstance(infos, list) else None
    for g, e in enumerate(gts or []):
        bad += [f"{at}.gt.json: gt {g}: {x}" for x in _gt_errors(e, sctx)]
    if gts is not None and infos is not None and len(infos) != len(gts):
        bad.append(f"{at}.gt_info.json: {len(infos)} entries, {key}.gt.json has {len(gts)} GTs")
        infos = None
    for g, e in enumerate(infos or []):
        errs = _info_errors(e)
        bad += [f"{at}.gt_info.json: gt {g}: {x}" for x in errs]

    arrays: dict[str, np.ndarray] = {}
    for ext in (rgb, "depth.png"):
        if ext is None or ext not in have:
            continue
        wh, a = t.image(key, ext, ctx.deep)
        if wh is None:
            continue
        if state["size"] is None:
            state["size"], state["said"] = wh, f"the tar's first image {key}.{ext}"
        if wh != state["size"]:
            bad.append(f"{at}.{ext}: {wh[0]}x{wh[1]} px, {state['said']} is {state['size'][0]}x{state['size'][1]}")
        elif a is not None:
            arrays[ext] = a
    depth = arrays.get("depth.png")
    if depth is not None:
        if depth.ndim != 2 or depth.dtype.kind not in "iu" or depth.dtype.itemsize < 2 or depth.min() < 0:
            bad.append(f"{at}.depth.png: depth must be one channel of 16-bit unsigned ints, got {depth.dtype} "
                       f"{depth.shape}")
            depth = None
        elif scale is not None and (depth > 0).any():
            med = float(np.median(depth[depth > 0])) * float(scale) / 1000.0
            if not DEPTH_RANGE_M[0] <= med <= DEPTH_RANGE_M[1]:
                state["depth_off"].append((f"{at}.depth.png", med))
    hw = None if state["size"] is None else (state["size"][1], state["size"][0])
    n_gt = len(gts) if gts is not None else None
    masks: dict[str, dict[int, np.ndarray]] = {"mask.json": {}, "mask_visib.json": {}}
    for ext in masks:
        d = t.json(key, ext)
        if d is None:
            continue
        if not isinstance(d, dict):
            bad.append(f"{at}.{ext}: expected a JSON object {{GT index: RLE}}, got {type(d).__name__}")
            continue
        if n_gt is not None:
            want = {str(g) for g in range(n_gt)}
            lack = sorted(want - set(d), key=lambda s: int(s))
            extra = sorted(set(d) - want)
            if lack:
                bad.append(f"{at}.{ext}: no mask for GT {', '.join(lack[:_LIST])} ({key}.gt.json has {n_gt} GTs)")
            if extra:
                bad.append(f"{at}.{ext}: masks {extra[:_LIST]} name no GT of {key}.gt.json ({n_gt} GTs)")
        for k, rle in d.items():
            err, c = _rle(rle, hw)
            if err:
                bad.append(f"{at}.{ext}: GT {k}: {err}")
            elif k.isdigit():
                masks[ext][int(k)] = c
    for g, e in enumerate(infos or []):
        c = masks["mask_visib.json"].get(g)
        if not isinstance(e, dict) or c is None:
            continue
        n = int(c[1::2].sum())
        info_at = f"{key}.gt_info.json gt {g}"
        if is_int(e.get("px_count_visib")) and not _close(n, e["px_count_visib"], ctx.exact):
            bad.append(f"{at}.mask_visib.json: GT {g}: {n} px, {info_at} says px_count_visib={e['px_count_visib']}")
        if not ctx.deep or hw is None:
            continue
        mv = _decode_rle(c, hw)
        box, want = _bbox(mv), e.get("bbox_visib")
        if isinstance(want, list) and len(want) == 4 and all(is_int(x) for x in want) and not _box_ok(
                box, want, n, ctx.exact):
            bad.append(f"{at}.mask_visib.json: GT {g}: box {box} (x, y, x_max - x_min, y_max - y_min), {info_at} "
                       f"says bbox_visib={want}")
        cm = masks["mask.json"].get(g)
        if cm is None:
            continue
        m = _decode_rle(cm, hw)
        outside = int((mv & ~m).sum())
        if outside > (0 if ctx.exact else max(PX_TOL, PX_TOL_FRACT * n)):
            bad.append(f"{at}.mask_visib.json: GT {g}: {outside} px outside its {key}.mask.json mask")
        if depth is not None and is_int(e.get("px_count_valid")):
            nv = int((m & (depth > 0)).sum())
            if not _close(nv, e["px_count_valid"], ctx.exact):
                bad.append(f"{at}.mask.json: GT {g}: {nv} px with depth, {info_at} says "
                           f"px_count_valid={e['px_count_valid']}")
    return int(rgb in arrays)


def check_tar(ctx: TarContext, path: Path) -> TarResult:
    """One ``shard-NNNNNN.tar`` -> its problems, image keys and rgb images decoded; never raises."""
    bad: list[str] = []
    keys: list[str] = []
    decoded = 0
    try:
        members = _scan(path, bad)
        if members is None:
            return TarResult(bad, [], 0)
        keys = sorted(members)
        state: dict[str, Any] = {"size": None, "said": "", "depth_off": []}
        with open(path, "rb") as fh:
            t = _Tar(path, fh, members, bad)
            for key in keys:
                decoded += _check_key(ctx, t, key, state)
        if state["depth_off"]:
            p, med = state["depth_off"][0]
            bad.append(f"{p}: median depth {med:.4g} m (stored value x depth_scale mm) outside [{DEPTH_RANGE_M[0]}, "
                       f"{DEPTH_RANGE_M[1]}] m; {len(state['depth_off'])} of {len(keys)} image(s) of the tar: a wrong "
                       "depth_scale?")
    except Exception as e:  # noqa: BLE001 (a bug of this checker must not hide the other tars' report)
        bad.append(f"{path}: cannot check: {type(e).__name__}: {e}")
    return TarResult(bad, keys, decoded)


def _check_chunk(ctx: TarContext, paths: list[Path]) -> list[TarResult]:
    return [check_tar(ctx, p) for p in paths]


# ------------------------------------------------------------------------------------------------- the split
def _key_to_shard(path: Path, bad: list[str]) -> dict[str, int] | None:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeError) as e:
        bad.append(f"{path}: cannot read ({type(e).__name__}: {e})")
        return None
    if not isinstance(d, dict) or not all(is_int(v) and v >= 0 for v in d.values()):
        bad.append(f"{path}: expected a JSON object image key -> shard number (ints >= 0)")
        return None
    return d


def _some(keys: list[str]) -> str:
    return ", ".join(keys[:_LIST]) + (f", ... ({len(keys)} in all)" if len(keys) > _LIST else "")


def verify_web_split(split_dir: Path, ctx: TarContext, *, record: dict[str, Any] | None = None, workers: int = 1,
                     progress: bool = False) -> WebSplitReport:
    """Check the folder of tars ``split_dir``; ``record``: our export's record of this split (``bop_export.json``'s
    ``splits[SPLIT]``), None for other data. Never raises for bad data."""
    from generator.progress import tqdm

    rep = WebSplitReport()
    name = split_dir.name
    try:
        tars = sorted(p for p in split_dir.glob("shard-*.tar") if _TAR.match(p.name) and p.is_file())
        rep.incomplete += [str(p) for p in sorted(split_dir.glob(".tmp-*"))]
    except OSError as e:
        rep.problems.append(f"{split_dir}: cannot list: {e.strerror or e}")
        return rep
    unfinished = isinstance(record, dict) and record.get("complete") is False
    if unfinished:
        rep.incomplete.append(f"{split_dir} (bop_export.json: export not finished; rerun export-bop to resume)")
    k2s_path = split_dir / KEY_TO_SHARD
    k2s = None
    if k2s_path.is_file():
        k2s = _key_to_shard(k2s_path, rep.problems)
    elif not unfinished:
        rep.problems.append(f"{k2s_path}: missing (image key -> shard number of every image)")
    rec_tars = record.get("tars") if isinstance(record, dict) else None
    rec_tars = rec_tars if isinstance(rec_tars, dict) else None
    recorded = set(rec_tars or {})
    bar = tqdm(total=len(tars), desc=f"verify {name}", unit="tar", disable=not progress)
    results: list[TarResult] = []
    if workers > 1 and len(tars) > 1:
        from functools import partial

        from generator.formats.chunks import map_chunks

        results = map_chunks(partial(_check_chunk, ctx), tars, workers, max_chunk=16, bar=bar)
    else:
        for p in tars:
            results.append(check_tar(ctx, p))
            bar.update(1)
    bar.close()
    where: dict[str, Path] = {}
    for p, r in zip(tars, results, strict=True):
        rep.tars_checked += 1
        rep.frames_checked += r.decoded
        problems = list(r.problems)
        twice = [k for k in r.keys if k in where]
        if twice:
            problems.append(f"{p}: image(s) {_some(twice)} also in {where[twice[0]].name}")
        for k in r.keys:
            where.setdefault(k, p)
        if k2s is not None and r.keys:
            i = int(_TAR.match(p.name).group(1))
            unlisted = [k for k in r.keys if k not in k2s]
            wrong = [k for k in r.keys if k in k2s and k2s[k] != i]
            if unlisted:
                problems.append(f"{p}: image(s) {_some(unlisted)} not in {k2s_path}")
            if wrong:
                problems.append(f"{p}: image(s) {_some(wrong)} are in this tar, {k2s_path} puts them in shard "
                                f"{k2s[wrong[0]]}" + (" (and others)" if len({k2s[k] for k in wrong}) > 1 else ""))
        rec_t = (rec_tars or {}).get(p.name)
        if isinstance(rec_t, dict):
            if is_int(rec_t.get("bytes")) and p.stat().st_size != rec_t["bytes"]:
                problems.append(f"{p}: {p.stat().st_size} bytes, bop_export.json records {rec_t['bytes']}")
            if is_int(rec_t.get("num_images")) and r.keys and len(r.keys) != rec_t["num_images"]:
                problems.append(f"{p}: {len(r.keys)} images, bop_export.json records {rec_t['num_images']}")
        elif rec_tars is not None and not unfinished:
            problems.append(f"{p}: not a tar of this export (bop_export.json records {_some(sorted(rec_tars))})")
        rep.problems += problems
        if not problems:
            rep.tars_ok.append(f"{name}/{p.name}")
    if k2s is not None:
        readable = {p.name: bool(r.keys) or not r.problems for p, r in zip(tars, results, strict=True)}
        absent: dict[int, list[str]] = {}
        for k, i in sorted(k2s.items()):
            t = f"shard-{i:06d}.tar"
            if k in where or not readable.get(t, t not in recorded):  # an unreadable tar, a MISSING one: said
                continue
            absent.setdefault(i, []).append(k)
        for i, ks in sorted(absent.items()):
            t = split_dir / f"shard-{i:06d}.tar"
            rep.problems.append(f"{k2s_path}: image(s) {_some(ks)} -> shard {i}, but "
                                + (f"{t} does not hold them" if t.name in readable else f"there is no {t}"))
    rep.missing += [f"{name}/{t}" for t in sorted(recorded) if not (split_dir / t).is_file()]
    return rep
