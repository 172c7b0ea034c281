"""Pose-solver benchmark: ``python -m bench.pose [--views 16] [--n 500] [--inlier-ratio 0.5] [--threads auto]``.

A synthetic few-shot query: ``--views`` support views, each with ``--n`` correspondences (object-frame support
points in a 10 cm box -> camera-frame query points 0.6-1 m away) of which ``--inlier-ratio`` are true (Gaussian
noise ``--noise`` per axis) and the rest point to random places in a box around the object. The SAME
correspondences, iteration cap and inlier threshold go to

* ours: ``trainer.geometry.pose.ransac_umeyama``, all views and hypotheses in one batched call (inputs already tensors,
  as
  they come out of the matcher), at exactly ``--iters`` hypotheses per view (``confidence=1``) and with its
  per-view early stopping (``--confidence``, default 0.999), torch threads ``--threads`` (``auto``: the cores free
  at each call, ``trainer.geometry.threads.free_cpu_threads``); the same two rows on the GPU when CUDA is present;
* Open3D: ``registration_ransac_based_on_correspondence`` looped over the views as a user would (building its
  point clouds and correspondence vectors from numpy each time), with ``confidence=1`` so that it runs exactly
  ``--iters`` iterations like ours, and with its default ``confidence=0.999`` early stopping (what its users run).

Everything is timed twice in one run: on the machine as found ("as found": nothing started by the benchmark; on
a shared machine other jobs may be running, see the printed load average) and beside one CPU-bound process that
the benchmark starts itself ("+1 busy": a spin loop that ends by itself after ``--busy-seconds`` and is stopped as
soon as that half is timed).

What Open3D 0.20 does differently (its ``registration.cpp``): it samples the 3 correspondences with replacement,
scores each hypothesis by a KD-tree nearest-neighbour search of ALL transformed source points against the whole
target cloud (geometric overlap, not the residual of the given correspondences), and returns the best minimal-set
transform without an inlier refit. Ours scores by the correspondence residuals (inlier count, ties by the
truncated squared residual) and refits on the inliers in float64.

Each is timed at least ``--repeats`` times and for at least 1 s (median reported, after one warm-up); accuracy
is the rotation error (degrees), translation error (mm) and the success rate (rotation < 5 deg and translation
< 10 mm) over the views, from the first run; ``iters`` is ours' mean hypotheses per view. Without Open3D (an
optional dependency) only ours is timed, and a line says so.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np

__all__ = ["main", "make_problem"]

SUCCESS_DEG, SUCCESS_MM = 5.0, 10.0


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(n, 3, 3)


def make_problem(views: int, n: int, inlier_ratio: float, noise: float, seed: int, vary: bool = False):
    """Synthetic correspondences -> dict of numpy arrays.

    Returns keys ``src`` (V, n, 3) object frame, ``dst`` (V, n, 3) camera frame, ``mask`` (V, n) bool (all True
    unless ``vary``: then view v keeps a random count in [n/2, n]), ``inlier`` (V, n) bool, ``R`` (V, 3, 3),
    ``t`` (V, 3): the ground-truth ``T_cam_obj`` of the query as seen through each view's matches.
    """
    rng = np.random.default_rng(seed)
    R = _random_rotations(views, rng)
    t = np.stack([rng.uniform(-0.1, 0.1, views), rng.uniform(-0.1, 0.1, views), rng.uniform(0.6, 1.0, views)], 1)
    src = rng.uniform(-0.05, 0.05, size=(views, n, 3))
    dst = np.einsum("vij,vnj->vni", R, src) + t[:, None] + rng.normal(scale=noise, size=(views, n, 3))
    inlier = rng.random((views, n)) < inlier_ratio
    wrong = t[:, None] + rng.uniform(-0.08, 0.08, size=(views, n, 3))
    dst = np.where(inlier[..., None], dst, wrong)
    mask = np.ones((views, n), dtype=bool)
    if vary:
        for v in range(views):
            mask[v, int(rng.integers(n // 2, n + 1)):] = False
    return {"src": src, "dst": dst, "mask": mask, "inlier": inlier & mask, "R": R, "t": t}


def _errors(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> dict[str, float]:
    M = np.einsum("vji,vjk->vik", R, R_gt)
    deg = np.degrees(np.arccos(np.clip((np.trace(M, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    mm = 1000 * np.linalg.norm(t - t_gt, axis=1)
    ok = (deg < SUCCESS_DEG) & (mm < SUCCESS_MM)
    return {"rot_deg": float(np.median(deg)), "rot_deg_max": float(deg.max()), "t_mm": float(np.median(mm)),
            "t_mm_max": float(mm.max()), "success": float(ok.mean())}


def _time(fn, repeats: int, min_seconds: float = 1.0, max_repeats: int = 100) -> tuple[float, object]:
    """Median wall time of ``fn`` after one warm-up: at least ``repeats`` runs, more (up to ``max_repeats``) until
    ``min_seconds`` were spent, so that fast solvers get enough samples for the median to shrug off a neighbour's
    burst on a shared machine."""
    out = fn()  # warm-up (allocations, CUDA context, kernel selection)
    ts: list[float] = []
    while len(ts) < repeats or (sum(ts) < min_seconds and len(ts) < max_repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def _ours(prob, iters: int, threshold: float, device: str, seed: int, confidence: float, threads):
    import torch

    from trainer.geometry.pose import ransac_umeyama

    src = torch.tensor(prob["src"], dtype=torch.float32, device=device)
    dst = torch.tensor(prob["dst"], dtype=torch.float32, device=device)
    mask = torch.tensor(prob["mask"], device=device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def run():
        g = torch.Generator(device=device).manual_seed(seed)
        res = ransac_umeyama(src, dst, mask, max_iterations=iters, confidence=confidence, threshold=threshold,
                             generator=g, threads=threads)
        sync()
        return res

    return run


def _open3d(prob, iters: int, threshold: float, confidence: float, seed: int):
    import open3d as o3d

    reg = o3d.pipelines.registration

    def run():
        o3d.utility.random.seed(seed)
        Rs, ts = [], []
        for v in range(len(prob["src"])):
            m = prob["mask"][v]
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(prob["src"][v][m]))
            dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(prob["dst"][v][m]))
            idx = np.arange(int(m.sum()), dtype=np.int32)
            corres = o3d.utility.Vector2iVector(np.stack([idx, idx], axis=1))
            r = reg.registration_ransac_based_on_correspondence(
                src, dst, corres, threshold, reg.TransformationEstimationPointToPoint(False), 3, [],
                reg.RANSACConvergenceCriteria(iters, confidence),
            )
            T = np.asarray(r.transformation)
            Rs.append(T[:3, :3])
            ts.append(T[:3, 3])
        return np.stack(Rs), np.stack(ts)

    return run


_BURNER = "import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"


@contextlib.contextmanager
def _busy_neighbour(seconds: float):
    """A CPU-bound child process (a Python spin loop that ends by itself after ``seconds``), stopped on exit."""
    proc = subprocess.Popen([sys.executable, "-c", _BURNER.format(seconds=float(seconds))])
    try:
        time.sleep(0.5)  # let it reach the spin loop
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _load() -> str:
    try:
        with open("/proc/loadavg", encoding="ascii") as f:
            fields = f.read().split()
        return f"load average {fields[0]} {fields[1]} {fields[2]}, runnable now {fields[3]}"
    except OSError:
        la = os.getloadavg()
        return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"


def _solvers(args, have_o3d: bool, cuda: bool):
    """(label, kind, make-run) for every row: ours on the CPU (and the GPU), Open3D, each at the same iterations
    and with its own early stopping."""
    thr = "auto" if args.threads == "auto" else int(args.threads)
    rows = [
        (f"ours batched, {args.iters} iterations", "ours", lambda p: _ours(p, args.iters, args.threshold, "cpu",
                                                                          args.seed, 1.0, thr)),
        (f"ours batched, early stop (conf {args.confidence:g})", "ours",
         lambda p: _ours(p, args.iters, args.threshold, "cpu", args.seed, args.confidence, thr)),
    ]
    if cuda:
        rows += [
            (f"ours on {args.gpu}, {args.iters} iterations", "ours",
             lambda p: _ours(p, args.iters, args.threshold, args.gpu, args.seed, 1.0, None)),
            (f"ours on {args.gpu}, early stop (conf {args.confidence:g})", "ours",
             lambda p: _ours(p, args.iters, args.threshold, args.gpu, args.seed, args.confidence, None)),
        ]
    if have_o3d:
        rows += [
            (f"open3d loop, {args.iters} iterations (conf 1)", "o3d",
             lambda p: _open3d(p, args.iters, args.threshold, 1.0, args.seed)),
            ("open3d loop, early stop (conf 0.999)", "o3d",
             lambda p: _open3d(p, args.iters, args.threshold, 0.999, args.seed)),
        ]
    return rows


def _measure(rows, prob, repeats: int) -> dict[str, tuple[float, dict[str, float], float | None]]:
    out = {}
    for label, kind, make in rows:
        sec, res = _time(make(prob), repeats)
        if kind == "ours":
            errs = _errors(res.R.double().cpu().numpy(), res.t.double().cpu().numpy(), prob["R"], prob["t"])
            its = float(res.iterations.double().mean())
        else:
            errs = _errors(res[0], res[1], prob["R"], prob["t"])
            its = None
        out[label] = (sec, errs, its)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.pose", description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16, help="support views (k)")
    ap.add_argument("--n", type=int, default=500, help="correspondences per view")
    ap.add_argument("--inlier-ratio", type=float, default=0.5)
    ap.add_argument("--noise", type=float, default=0.002, help="inlier noise per axis, metres")
    ap.add_argument("--iters", type=int, default=1000, help="RANSAC hypotheses per view, the cap (both solvers)")
    ap.add_argument("--confidence", type=float, default=0.999, help="ours' early-stopping confidence")
    ap.add_argument("--threshold", type=float, default=0.01, help="inlier distance, metres (both solvers)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--gpu", default="cuda", help="device for the GPU rows (run when CUDA is present)")
    ap.add_argument("--threads", default="auto", help="torch CPU threads for ours: an int, or auto (free cores)")
    ap.add_argument("--busy-seconds", type=float, default=180.0,
                    help="lifetime cap of the CPU-bound neighbour process (it is stopped as soon as the busy half "
                         "is timed)")
    ap.add_argument("--no-busy", action="store_true", help="skip the run beside a CPU-bound process")
    ap.add_argument("--vary", action="store_true", help="views keep different match counts in [n/2, n]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-open3d", action="store_true", help="time ours only")
    args = ap.parse_args(argv)
    if args.threads != "auto" and not (args.threads.isdigit() and int(args.threads) >= 1):
        ap.error(f"--threads: a positive int or auto, got {args.threads!r}")

    import torch

    from trainer.geometry.threads import free_cpu_threads

    prob = make_problem(args.views, args.n, args.inlier_ratio, args.noise, args.seed, args.vary)
    cuda = torch.cuda.is_available()
    have_o3d = False
    if not args.no_open3d:
        try:
            import open3d as o3d  # noqa: F401
        except ImportError:
            print("open3d is not installed (optional: `make setup-bench`; Debian needs libusb-1.0-0): timing ours "
                  "only")
        else:
            have_o3d = True
    print(f"problem: {args.views} views x {args.n} correspondences ({int(prob['mask'].sum())} real), inlier ratio "
          f"{args.inlier_ratio:.2f}, noise {1000 * args.noise:.1f} mm, cap {args.iters} iterations, threshold "
          f"{1000 * args.threshold:.1f} mm, median of >= {args.repeats} runs and >= 1 s")
    print(f"CPU: {platform.machine()}, {os.cpu_count()} cores ({len(os.sched_getaffinity(0))} usable), torch "
          f"{torch.__version__}, ours' threads: {args.threads}; GPU: "
          f"{torch.cuda.get_device_name(torch.device(args.gpu)) if cuda else 'none (no GPU rows)'}")
    print(f"success = rotation < {SUCCESS_DEG:g} deg and translation < {SUCCESS_MM:g} mm")
    rows = _solvers(args, have_o3d, cuda)

    results = {}
    print(f"as found (nothing started by the benchmark): {_load()}, threads picked by auto: {free_cpu_threads()}")
    results["as found"] = _measure(rows, prob, args.repeats)
    if not args.no_busy:
        with _busy_neighbour(args.busy_seconds):
            print(f"+1 busy (one CPU-bound process started by the benchmark): {_load()}, threads picked by auto: "
                  f"{free_cpu_threads()}")
            results["+1 busy"] = _measure(rows, prob, args.repeats)
    conds = list(results)

    head = f"{'solver':44s} " + " ".join(f"{c + ' ms':>12s}" for c in conds)
    print(head + f" {'iters':>7s} {'rot deg med/max':>16s} {'t mm med/max':>14s} {'success':>8s}")
    for label, _kind, _make in rows:
        sec0, e, its = results["as found"][label]
        times = " ".join(f"{1000 * results[c][label][0]:12.1f}" for c in conds)
        it = f"{its:7.0f}" if its is not None else f"{'-':>7s}"
        print(f"{label:44s} {times} {it} {e['rot_deg']:7.3f}/{e['rot_deg_max']:<8.3f} "
              f"{e['t_mm']:6.2f}/{e['t_mm_max']:<7.2f} {100 * e['success']:7.1f}%")
    if have_o3d:
        o3d_fixed, o3d_early = rows[-2][0], rows[-1][0]
        for c in conds:
            r = results[c]
            print(f"{c}: speed-up ours vs open3d at the same iterations {r[o3d_fixed][0] / r[rows[0][0]][0]:.1f}x; "
                  f"each with its own early stop {r[o3d_early][0] / r[rows[1][0]][0]:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
