"""``python -m generator index DIR``: write (or bring up to date) the dataset index ``DIR/index.npz``.

Readers keep the index up to date themselves where the folder is writable (``generator.formats.index``); this is
the way to write it after shards were added by other means (copied in, ``render-shard`` array jobs), and for a
dataset in object storage (``--data s3://...``): it reads every shard's manifest and annotations through the read
cache and uploads ``URL/index.npz``, which readers of the URL then use instead of fetching each shard's files while
the shards' listing (names, manifest sizes, ETags or modification times) is the one it was built from. Only shards
whose manifest or annotations changed since the last (local) index are read again.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_index_parser", "cmd_index", "update_index_after_render"]


def cmd_index(args: argparse.Namespace) -> int:
    from generator.formats.index import INDEX_FILE, load_index, load_remote_index, write_index, write_remote_index
    from generator.formats.shards import open_dataset

    t0 = time.perf_counter()
    ds = open_dataset(args.dir)
    remote = ds.url is not None
    cols = load_remote_index(ds) if remote else load_index(ds.root, ds)
    fresh = cols is not None
    if cols is None:
        cols = write_remote_index(ds) if remote else write_index(ds)
    n = len(cols["shard_index"])
    where = f"{ds.url}/{INDEX_FILE}" if remote else ds.root / INDEX_FILE
    print(f"{where}: {n} shard(s), {len(cols['frame'])} frame(s), {len(cols['shard'])} instance(s)"
          f" ({'was up to date' if fresh else 'written' + (' and uploaded' if remote else '')}, "
          f"{time.perf_counter() - t0:.1f} s)")
    return 0


def add_index_parser(sub: argparse._SubParsersAction) -> None:
    ix = sub.add_parser("index", help="write the dataset index DIR/index.npz (every instance, every shard's "
                        "manifest digest; readers keep it up to date themselves where they can write); for a "
                        "dataset URL, build it through the read cache and upload it")
    ix.add_argument("dir", help="dataset folder")
    ix.set_defaults(func=cmd_index)


def update_index_after_render(root: str | Path) -> None:
    """``render``'s last step: bring ``root/index.npz`` up to date (only the shards it rendered are read). Never
    fails the render: a shard it cannot read, or a folder it cannot write, leaves the index to the next reader."""
    from generator.formats.index import INDEX_FILE, write_index
    from generator.formats.shards import ShardFormatError, open_dataset

    try:
        write_index(open_dataset(root))
    except (ShardFormatError, OSError) as e:
        print(f"note: {root}/{INDEX_FILE} not written ({e}); readers write it", file=sys.stderr)
