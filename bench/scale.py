"""Start-up cost of many shards: ``python -m bench.scale [--shards 300,3000] [--keep DIR]``.

For each N builds a dataset of N shards that are hard-linked copies of one small fake shard
(``generator.testing.make_fake_dataset``: 4 frames of 64x48, 2 scenes), each with its own ``manifest.json``
(``shard_index`` and ``seed`` of its index; every other file a hard link, so the checksums still hold and ``verify``
passes), then times in child processes: ``trainer fit --config tiny --steps 0`` (start-up: opening the dataset,
the split, the episode indices, the model, before the first step), ``generator stats``, ``generator verify
--workers 2`` (where verify has ``--workers``) and ``open_dataset(...).shards()`` plus the instance table, with
each child's peak RSS (``os.wait4``). The dataset index (``shards/index.npz``, docs/FORMAT.md) is what a fresh
dataset lacks: the first ``fit`` writes it, the timed runs are those after it (the first is printed as ``cold``).
Prints the ratio of every time at the largest N to the smallest. N = 30000 takes minutes (30k x 6 hard links,
then ``verify`` decodes 120k frames): ``make bench-scale SCALE_SHARDS=300,3000,30000``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["clone_shards", "main", "make_scaled_dataset"]

OPEN = ("import sys; from generator.shards import open_dataset; from trainer.data.episodes import InstanceIndex; "
        "ds = open_dataset(sys.argv[1]); ds.shards(); print(len(InstanceIndex.from_dataset(ds)))")


def make_template(root: Path) -> Path:
    """One small fake shard (4 frames, 64x48, 6 objects) to copy."""
    from generator.testing import make_fake_dataset

    return make_fake_dataset(root, shards=1, num_objects=6, scenes_per_shard=2, views_per_scene=2,
                             objects_per_scene=(3, 4), seed=3)


def clone_shards(template: Path, out: Path, n: int) -> Path:
    """``out``: ``template``'s ``dataset.json`` and ``models/`` and ``n`` shards, each a hard-linked copy of its
    shard 0 with a manifest of its own index (``shard_index``, ``seed = derive_seed(config.seed, i)``)."""
    from generator.core.conventions import derive_seed
    from generator.formats.shards import atomic_write_json, read_dataset_info

    template, out = Path(template), Path(out)
    info = read_dataset_info(template)
    out.mkdir(parents=True)
    for name in ("dataset.json", "objects.json"):  # objects.json: dataset.json version 3
        if (template / name).exists():
            shutil.copy2(template / name, out / name)
    shutil.copytree(template / "models", out / "models", copy_function=os.link)
    src = template / "shards" / "shard-000000"
    manifest = json.loads((src / "manifest.json").read_text())
    files = [e["path"] for e in manifest["files"]]
    dirs = sorted({str(Path(f).parent) for f in files} - {"."})
    seed = info["config"]["seed"]
    for i in range(n):
        d = out / "shards" / f"shard-{i:06d}"
        for sub in ("", *dirs):
            (d / sub).mkdir(parents=True, exist_ok=True)
        for f in files:
            os.link(src / f, d / f)
        atomic_write_json(d / "manifest.json", {**manifest, "shard_index": i, "seed": derive_seed(seed, i)})
    return out


def make_scaled_dataset(out: Path, n: int, work: Path | None = None) -> Path:
    """A dataset of ``n`` hard-linked shards in ``out`` (its template rendered into ``work`` or a temp folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        template = make_template(Path(work or tmp) / "template")
        return clone_shards(template, out, n)


def _timed(cmd: list[str], env: dict[str, str] | None = None, mark: str | None = None) -> tuple[float, float, str]:
    """Seconds (until a line starting with ``mark`` when given, else until it exits), peak RSS (MiB) and the output
    of a child process; raises when it fails."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    lines, t_mark = [], None
    for ln in iter(p.stdout.readline, b""):
        lines.append(ln.decode(errors="replace"))
        if mark is not None and t_mark is None and lines[-1].startswith(mark):
            t_mark = time.perf_counter() - t0
    out = "".join(lines)
    _, status, ru = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t0 if t_mark is None else t_mark
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}\n{out[-3000:]}")
    return dt, ru.ru_maxrss / 1024, out


def _has_workers(tool: str) -> bool:
    h = subprocess.run([sys.executable, "-m", "generator", tool, "--help"], capture_output=True, text=True).stdout
    return "--workers" in h


def measure(ds: Path, tmp: Path, skip: set[str] = frozenset()) -> dict[str, tuple[float, float]]:
    """Seconds and peak RSS of each measurement (``skip``: names of those to leave out: fit, open, stats, verify).
    ``fit start-up`` is the time until fit prints its objects line (the dataset, split and episode indices
    are ready, the model is built: what precedes the first step); ``fit --steps 0`` the whole run (it validates
    once at step 0: 32 episodes, the same work at every N)."""
    py = sys.executable
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    fit = [py, "-m", "trainer", "fit", "--config", "tiny", "--steps", "0", "--data", str(ds), "--device", "cpu"]
    r: dict[str, tuple[float, float]] = {}
    if "fit" not in skip:
        r["fit start-up, cold"] = _timed([*fit, "--out", str(tmp / "fit-cold")], env, mark="fit: objects")[:2]
        r["fit start-up"] = _timed([*fit, "--out", str(tmp / "fit-startup")], env, mark="fit: objects")[:2]
        r["fit --steps 0"] = _timed([*fit, "--out", str(tmp / "fit"), "--quiet"], env)[:2]
    if "open" not in skip:
        r["open_dataset+index"] = _timed([py, "-c", OPEN, str(ds)], env)[:2]
    if "stats" not in skip:
        st = [py, "-m", "generator", "stats", str(ds)]
        r["stats"] = _timed(st + (["--workers", "2"] if _has_workers("stats") else []), env)[:2]
    if "verify" not in skip:
        workers = _has_workers("verify")
        v = [py, "-m", "generator", "verify", str(ds), "--quiet", *(["--workers", "2"] if workers else [])]
        r["verify --workers 2" if workers else "verify"] = _timed(v, env)[:2]
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.scale", description=__doc__.splitlines()[0],
                                 epilog=__doc__.split("\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", default="300,3000", help="comma-separated shard counts (default 300,3000)")
    ap.add_argument("--keep", type=Path, default=None, help="build the datasets here and keep them")
    ap.add_argument("--skip", default="", help="comma-separated measurements to leave out: fit, open, stats, verify")
    a = ap.parse_args(argv)
    ns = [int(x) for x in a.shards.split(",") if x]
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        base = a.keep or tmp
        template = make_template(tmp / "template")
        results: dict[int, dict[str, tuple[float, float]]] = {}
        for n in ns:
            ds = base / f"scale-{n}"
            if not ds.exists():
                t0 = time.perf_counter()
                clone_shards(template, ds, n)
                print(f"N={n}: built {n} hard-linked shards in {time.perf_counter() - t0:.1f} s", flush=True)
            (ds / "index.npz").unlink(missing_ok=True)  # the first fit writes it ("cold")
            (tmp / f"runs-{n}").mkdir()
            results[n] = measure(ds, tmp / f"runs-{n}", set(a.skip.split(",")) - {""})
            for k, (t, m) in results[n].items():
                print(f"N={n:>6}  {k:<22} {t:8.2f} s  RSS {m:7.0f} MiB", flush=True)
        lo, hi = min(ns), max(ns)
        if hi != lo:
            print(f"ratio N={hi} / N={lo}:")
            for k in results[lo]:
                if k in results[hi]:
                    print(f"  {k:<22} {results[hi][k][0] / results[lo][k][0]:6.2f}x time, "
                          f"{results[hi][k][1] / results[lo][k][1]:5.2f}x RSS")
    return 0


if __name__ == "__main__":
    sys.exit(main())
