"""Many objects: what opening a dataset of N objects costs with ``dataset.json`` version 2 (one file) and version 3
(``objects.json`` apart), side by side in one run: the bytes of ``dataset.json``, ``open_dataset`` on a folder, and
the bytes a second open of a dataset URL fetches (fsspec's ``memory://`` file system, so no network time: bytes are
what to read).

The object table is synthetic: the rows of a small fake-renderer dataset repeated with new ids and names up to N
(every row names one of the template's meshes, so ``models/`` stays small; a real 12K-object table has ~1 KB per
object with its ``files`` entries, these rows ~0.6 KB). Usage: ``python -m bench.objects [--objects 12000]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path


def _synthetic(template: Path, out: Path, n: int, version: int) -> Path:
    import shutil

    from generator.shards import read_dataset_info, write_dataset_info

    info = read_dataset_info(template)
    rows = info["objects"]
    objs = []
    for i in range(n):
        r = dict(rows[i % len(rows)])
        r.update(obj_id=i + 1, name=f"{r['name']}_{i:06d}")
        objs.append(r)
    shutil.copytree(template, out, ignore=shutil.ignore_patterns("shards", "index.npz", "objects.json",
                                                                 "dataset.json", ".*"))
    (out / "shards").mkdir()
    rec = {k: v for k, v in info.items() if k not in ("objects_file", "self_sha256")}
    rec.update(objects=objs, schema_version=version)
    write_dataset_info(out, rec)
    return out


def _open_s(root: str, repeat: int = 5) -> float:
    from generator.shards import open_dataset

    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        open_dataset(root)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _remote_reopen_bytes(local: Path, url: str, cache: Path) -> tuple[int, float]:
    """Bytes fetched by the second open of ``url`` (a copy of ``local`` in memory://), and its time."""
    import fsspec

    from generator.formats.remote import RemoteStore
    from generator.shards import open_dataset

    fs = fsspec.filesystem("memory")
    fs.put(str(local) + "/", url.split("://", 1)[1], recursive=True)
    open_dataset(url, cache_dir=cache)
    fetched: list[int] = []
    real = RemoteStore.fetch

    def spy(self, rel, *a, **k):
        p = self.cache / rel
        before = p.stat().st_ino if p.exists() else None
        out = real(self, rel, *a, **k)
        if out.stat().st_ino != before:
            fetched.append(out.stat().st_size)
        return out

    RemoteStore.fetch = spy
    try:
        t0 = time.perf_counter()
        open_dataset(url, cache_dir=cache)
        dt = time.perf_counter() - t0
    finally:
        RemoteStore.fetch = real
    return sum(fetched), dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.objects", description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=12000, help="objects in the synthetic table (default 12000)")
    args = ap.parse_args(argv)
    from generator.testing import make_fake_dataset

    print(f"CPU: {platform.processor() or platform.machine()}; objects: {args.objects}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        template = make_fake_dataset(tmp / "template", shards=1, scenes_per_shard=1, views_per_scene=1)
        print("| dataset.json version | dataset.json bytes | objects.json bytes | open_dataset (folder) | "
              "second open of a URL: bytes fetched | its time |")
        print("|---|---|---|---|---|---|")
        for version in (2, 3):
            ds = _synthetic(template, tmp / f"v{version}", args.objects, version)
            dj = (ds / "dataset.json").stat().st_size
            oj = (ds / "objects.json").stat().st_size if (ds / "objects.json").exists() else 0
            t = _open_s(str(ds))
            b, rt = _remote_reopen_bytes(ds, f"memory://bench-objects-v{version}", tmp / f"cache-v{version}")
            print(f"| {version} | {dj:,} | {oj:,} | {t * 1000:.0f} ms | {b:,} | {rt * 1000:.0f} ms |")
        print(json.dumps({"note": "the rows are synthetic (see the module docstring); compare the two lines"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
