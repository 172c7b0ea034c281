"""``render-shard --out s3://bucket/ds``: render one shard in local scratch space and upload it, manifest last.

No shared file system is needed (Kubernetes Jobs without a volume): the worker fetches ``dataset.json`` and
``models/`` from the URL (or, for the first worker of a new dataset, creates them and uploads ``models/`` then
``dataset.json``), renders the shard into ``$SHAPENET6D_SCRATCH/<hash>`` (default: beside the read cache,
``~/.cache/shapenet6d/<hash>-scratch``) exactly as into a folder, and uploads the finished shard with every other
file first and ``manifest.json`` last (``generator.formats.remote.upload_shard``). A shard is complete when its
manifest object exists: a worker killed mid-upload leaves a prefix without a manifest, which readers ignore and
the next worker for that index renders and uploads again. Claims are local to the scratch folder: give each index
to one worker at a time (an Indexed Job does); two workers racing on one index upload the same shard (its files
are a pure function of config and index, up to the renderer's timings in the manifest) and the last manifest
stands.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from generator.formats.layout import DATASET_FILE, MANIFEST_FILE, SHARDS_DIR, shard_name
from generator.formats.remote import (
    RemoteStore,
    default_cache_dir,
    fetch_dataset_info,
    model_files,
    upload_dataset_files,
    upload_shard,
)
from generator.formats.shards import read_dataset_info

__all__ = ["render_shard_to_url", "scratch_dir"]

SCRATCH_ENV = "SHAPENET6D_SCRATCH"


def scratch_dir(url: str) -> Path:
    base = os.environ.get(SCRATCH_ENV)
    if base:
        return Path(base) / hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:16]
    d = default_cache_dir(url)
    return d.with_name(d.name + "-scratch")


def render_shard_to_url(url: str, index: int, config: Callable[[Path | None], Any], make_renderer,
                        *, progress: bool = False) -> str:
    """Render shard ``index`` of the dataset at ``url`` and upload it. ``config(local_root)`` returns the config
    (``local_root`` is the scratch copy when the dataset exists there, else None). Returns ``"complete"`` (it was
    there already), ``"done"`` or ``"busy"``."""
    from generator.run.claims import render_claimed
    from generator.run.dataset import open_or_create_dataset

    store = RemoteStore(url, scratch_dir(url))
    name = shard_name(index)
    if store.exists(f"{SHARDS_DIR}/{name}/{MANIFEST_FILE}"):
        return "complete"
    local = store.cache
    existed = store.exists(DATASET_FILE)
    if existed:
        for rel, size in model_files(fetch_dataset_info(store)):
            store.fetch(rel, size)
    cfg = config(local if existed else None)
    ctx = open_or_create_dataset(local, cfg, progress=progress)
    if not existed:
        upload_dataset_files(store, local, read_dataset_info(local))
    status = render_claimed(ctx, index, make_renderer)
    if status == "busy":
        return status
    shard = local / SHARDS_DIR / name
    upload_shard(store, shard)
    shutil.rmtree(shard, ignore_errors=True)  # the scratch space is returned; the dataset is at the URL
    return status
