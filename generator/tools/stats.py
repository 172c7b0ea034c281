"""``python -m generator stats DIR``: dataset counts in the spirit of the FS6D paper's dataset table, for our datasets
and for one split of a BOP dataset folder (``--split``)."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from generator.errors import UsageError
from generator.formats.bop_read import BopFormatError, bop_splits, open_any
from generator.formats.index import INDEX_FILE, ensure_index
from generator.formats.shards import open_dataset

__all__ = ["bop_stats", "dataset_stats", "format_stats"]


def dataset_stats(root: str | Path, split: str | None = None, workers: int = 1) -> dict[str, Any]:
    """The counts of our dataset (a folder or a URL) or of one split of a BOP dataset folder (``split``: needed when
    it has several; ``bop_stats``). ``workers``: processes reading the shards' annotations where the dataset index
    is missing or stale (the same report as one)."""
    from generator.tools.verify_bop import bop_target

    bop = bop_target(root, split)  # --split for anything else than a BOP folder: a UsageError
    if bop is not None:
        return bop_stats(*bop)
    ds = open_dataset(root)  # a folder or a URL
    shards = ds.shards()
    # From the dataset index (generator.formats.index; for a URL the uploaded one when fresh, else built from the
    # shards' annotations in memory): no annotations.npz opened where it is fresh.
    c = ensure_index(ds, workers=workers)
    t = {"obj_id": c["obj_id"], "visib_fract": c["visib_fract"]}
    n_frames = len(c["frame"])
    scenes = set(zip(c["frame_shard"].tolist(), c["scene_id"].tolist(), strict=True))
    per_frame = np.bincount(c["frame_row"], minlength=n_frames)
    visible_per_frame = np.bincount(c["frame_row"][c["px_count_visib"] > 0], minlength=n_frames)
    cats = Counter(ds.objects[int(o)].get("category", "?") for o in np.asarray(t["obj_id"], dtype=int)
                   if int(o) in ds.objects)
    if ds.url is None:
        index = Path(root) / INDEX_FILE
        size = _tree_bytes(Path(root), skip=index)  # the index is derived: not counted
    else:  # a URL: what the manifests and dataset.json list (nothing is downloaded for this)
        size = sum(e["size"] for s in shards for e in s.manifest["files"]) + sum(
            e["size"] for e in ds.info.get("files", []))
    render_s = [s.manifest.get("timings", {}).get("render_s") for s in shards]
    render_s = [x for x in render_s if x is not None]
    return {
        "shards_complete": len(shards),
        "shards_incomplete": len(ds.incomplete()),
        "shard_format_versions": {str(k): v for k, v in sorted(Counter(s.format_version for s in shards).items())},
        **_counts(ds, shards, t, len(scenes), per_frame, visible_per_frame),
        "categories": dict(cats.most_common()),
        "bytes_on_disk": int(size),
        "render_s_per_frame": float(sum(render_s) / n_frames) if n_frames and render_s else None,
    }


def _tree_bytes(root: Path, skip: Path | None = None) -> int:
    """Bytes of the regular files below ``root`` (links not followed), one ``scandir`` per folder: what
    ``Path.rglob`` + ``stat`` give, without a ``Path`` object and two ``stat`` calls per file."""
    total, stack, skip_s = 0, [os.fspath(root)], None if skip is None else os.fspath(skip)
    while stack:
        try:
            entries = list(os.scandir(stack.pop()))
        except OSError:
            continue
        for e in entries:
            if e.is_dir(follow_symlinks=False):
                stack.append(e.path)
            elif e.is_file(follow_symlinks=False) and e.path != skip_s:
                total += e.stat(follow_symlinks=False).st_size
    return total


def _counts(ds: Any, shards: list[Any], t: dict[str, Any], n_scenes: int, per_frame: np.ndarray,
            visible_per_frame: np.ndarray) -> dict[str, Any]:
    """The keys our datasets and BOP folders share: scenes, frames, image size, objects, instances."""
    n_frames = len(per_frame)
    vf = np.asarray(t["visib_fract"], dtype=float)
    hist, edges = np.histogram(vf, bins=10, range=(0.0, 1.0))
    return {
        "scenes": n_scenes,
        "frames": n_frames,
        "image_size": list(shards[0].image_size) if shards else None,
        "objects_in_table": len(ds.objects),
        "objects_seen": int(len(np.unique(t["obj_id"]))) if len(t["obj_id"]) else 0,
        "instances": int(len(vf)),
        "instances_per_frame": {
            "mean": float(per_frame.mean()) if n_frames else 0.0,
            "min": int(per_frame.min()) if n_frames else 0,
            "max": int(per_frame.max()) if n_frames else 0,
            "visible_mean": float(visible_per_frame.mean()) if n_frames else 0.0,
        },
        "visib_fract_hist": {"edges": edges.tolist(), "counts": hist.tolist()},
    }


def bop_stats(root: str | Path, split: str | None = None) -> dict[str, Any]:
    """The counts of one split of a BOP dataset folder (read by ``open_any``; ``split`` may be left out when the
    folder has only one). ``scenes`` are our scenes for our own exports (``bop_export.json`` keeps their ids), the
    scene folders otherwise; ``bytes_on_disk`` counts the split, the model folder and the files at the top."""
    root = Path(root)
    splits = bop_splits(root)
    if split is None and len(splits) > 1:
        raise UsageError(f"{root}: a BOP folder with the splits {', '.join(splits)}: say which with --split NAME")
    if split is not None and split not in splits:
        raise BopFormatError(f"{root / split}: no such split folder with scenes (splits here: "
                             f"{', '.join(splits) or 'none'})")
    ds = open_any(root, split)
    split = split or splits[0]  # the folder's only split (open_any refused none)
    shards = ds.shards()
    t = ds.instance_table()
    per_frame = np.zeros(ds.num_frames, dtype=int)
    visible_per_frame = np.zeros(ds.num_frames, dtype=int)
    scenes, off = set(), 0
    for s in shards:
        a = s.annotations
        np.add.at(per_frame, off + a.inst_frame, 1)
        np.add.at(visible_per_frame, off + a.inst_frame[a.px_count_visib > 0], 1)
        scenes.update((s.index, int(x)) for x in np.unique(a.scene_id))
        off += s.num_frames
    cats = Counter(ds.objects[int(o)].get("category", "?") for o in np.asarray(t["obj_id"], dtype=int)
                   if int(o) in ds.objects)
    paths = [p for p in root.iterdir() if p.is_file()] + [root / split, Path(ds.models_dir)]
    size = sum(q.stat().st_size for p in paths for q in ([p] if p.is_file() else p.rglob("*")) if q.is_file())
    return {
        "format": "bop", "split": split, "splits": splits, "models": ds.models_name, "scene_folders": len(shards),
        **_counts(ds, shards, t, len(scenes), per_frame, visible_per_frame),
        "categories": dict(cats.most_common()) if ds.export_record else {},
        "bytes_on_disk": int(size),
        "render_s_per_frame": None,
    }


def format_stats(st: dict[str, Any]) -> str:
    if st.get("format") == "bop":
        head = (f"bop         split {st['split']} (splits here: {', '.join(st['splits'])}), {st['scene_folders']} "
                f"scene folder(s), models {st['models']}/")
    else:
        head = (f"shards      {st['shards_complete']} complete, {st['shards_incomplete']} incomplete; format "
                + ", ".join(f"{k}: {v}" for k, v in st["shard_format_versions"].items()))
    lines = [
        head,
        f"scenes      {st['scenes']}",
        f"frames      {st['frames']}  ({st['image_size'][1]}x{st['image_size'][0]})" if st["image_size"]
        else f"frames      {st['frames']}",
        f"objects     {st['objects_seen']} seen of {st['objects_in_table']} in the table",
        f"instances   {st['instances']}  per frame: mean {st['instances_per_frame']['mean']:.2f}, "
        f"min {st['instances_per_frame']['min']}, max {st['instances_per_frame']['max']}, "
        f"visible mean {st['instances_per_frame']['visible_mean']:.2f}",
        f"disk        {st['bytes_on_disk'] / 2**20:.1f} MiB"
        + (f" ({st['bytes_on_disk'] / max(st['frames'], 1) / 2**10:.0f} KiB/frame)" if st["frames"] else ""),
    ]
    if st["render_s_per_frame"] is not None:
        lines.append(f"render      {st['render_s_per_frame']:.2f} s/frame")
    lines.append("visible fraction of instances:")
    counts = st["visib_fract_hist"]["counts"]
    edges = st["visib_fract_hist"]["edges"]
    top = max(counts) if counts and max(counts) > 0 else 1
    for c, a, b in zip(counts, edges[:-1], edges[1:], strict=True):
        lines.append(f"  [{a:.1f}, {b:.1f}{']' if b == 1.0 else ')'} {c:7d} {'#' * round(40 * c / top)}")
    if st["categories"]:
        lines.append("instances by category: " + ", ".join(f"{k} {v}" for k, v in list(st["categories"].items())[:15]))
    return "\n".join(lines)
