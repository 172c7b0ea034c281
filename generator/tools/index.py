"""``python -m generator index DIR``: write (or bring up to date) the dataset index ``DIR/index.npz``.

Readers keep the index up to date themselves where the folder is writable (``generator.formats.index``); this is
the way to write it after shards were added by other means (copied in, ``render-shard`` array jobs), and for a
dataset in object storage: run it on a local copy (or the read cache) and upload ``index.npz`` beside
``dataset.json``. Only shards whose manifest or annotations changed since the last index are read again.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_index_parser", "cmd_index", "update_index_after_render"]


def cmd_index(args: argparse.Namespace) -> int:
    from generator.formats.index import INDEX_FILE, load_index, write_index
    from generator.formats.shards import ShardFormatError, open_dataset

    t0 = time.perf_counter()
    ds = open_dataset(args.dir)
    if ds.url is not None:
        raise ShardFormatError(f"{args.dir}: index writes a local dataset folder; run it on a copy of the dataset "
                               "and upload index.npz beside dataset.json")
    cols = load_index(ds.root, ds)
    fresh = cols is not None
    if cols is None:
        cols = write_index(ds)
    n = len(cols["shard_index"])
    print(f"{ds.root / INDEX_FILE}: {n} shard(s), {len(cols['frame'])} frame(s), {len(cols['shard'])} instance(s)"
          f" ({'was up to date' if fresh else 'written'}, {time.perf_counter() - t0:.1f} s)")
    return 0


def add_index_parser(sub: argparse._SubParsersAction) -> None:
    ix = sub.add_parser("index", help="write the dataset index DIR/index.npz (every instance, every shard's "
                        "manifest digest; readers keep it up to date themselves where they can write)")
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
