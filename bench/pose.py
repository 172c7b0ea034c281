"""Pose-solver benchmark: ``python -m bench.pose [--views 16] [--n 500] [--inlier-ratio 0.5] [--device cuda]``.

A synthetic few-shot query: ``--views`` support views, each with ``--n`` correspondences (object-frame support
points in a 10 cm box -> camera-frame query points 0.6-1 m away) of which ``--inlier-ratio`` are true (Gaussian
noise ``--noise`` per axis) and the rest point to random places in a box around the object. The SAME
correspondences, iteration count and inlier threshold go to

* ours: ``trainer.geometry.pose.ransac_umeyama``, all views and hypotheses in one batched call (inputs already tensors
  on
  ``--device``, as they come out of the matcher), with and without its inlier refit;
* Open3D: ``registration_ransac_based_on_correspondence`` looped over the views as a user would (building its
  point clouds and correspondence vectors from numpy each time), with ``confidence=1`` so that it runs exactly
  ``--iters`` iterations like ours, and, for reference, with its default ``confidence=0.999`` early stopping.

What Open3D 0.20 does differently (its ``registration.cpp``): it samples the 3 correspondences with replacement,
scores each hypothesis by a KD-tree nearest-neighbour search of ALL transformed source points against the whole
target cloud (geometric overlap, not the residual of the given correspondences), and returns the best minimal-set
transform without an inlier refit. Ours scores by the correspondence residuals (inlier count, ties by the
truncated squared residual) and refits on the inliers; "ours (no refit)" is the like-for-like minimal-set pose.

Each is timed ``--repeats`` times (median reported, after one warm-up); accuracy is the rotation error (degrees),
translation error (mm) and the success rate (rotation < 5 deg and translation < 10 mm) over the views. Without
Open3D (an optional dependency) only ours is timed, and a line says so.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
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
    ], axis=1).reshape(n, 3, 3)  # fmt: skip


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


def _time(fn, repeats: int) -> tuple[float, object]:
    out = fn()  # warm-up (allocations, CUDA context, kernel selection)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def _ours(prob, iters: int, threshold: float, device: str, seed: int, refit_iters: int):
    import torch

    from trainer.geometry.pose import ransac_umeyama

    src = torch.tensor(prob["src"], dtype=torch.float32, device=device)
    dst = torch.tensor(prob["dst"], dtype=torch.float32, device=device)
    mask = torch.tensor(prob["mask"], device=device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def run():
        g = torch.Generator(device=device).manual_seed(seed)
        res = ransac_umeyama(src, dst, mask, iters=iters, threshold=threshold, generator=g, refit_iters=refit_iters)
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.pose", description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16, help="support views (k)")
    ap.add_argument("--n", type=int, default=500, help="correspondences per view")
    ap.add_argument("--inlier-ratio", type=float, default=0.5)
    ap.add_argument("--noise", type=float, default=0.002, help="inlier noise per axis, metres")
    ap.add_argument("--iters", type=int, default=1000, help="RANSAC hypotheses per view (both solvers)")
    ap.add_argument("--threshold", type=float, default=0.01, help="inlier distance, metres (both solvers)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i] for ours (Open3D runs on the CPU)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    ap.add_argument("--vary", action="store_true", help="views keep different match counts in [n/2, n]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-open3d", action="store_true", help="time ours only")
    args = ap.parse_args(argv)

    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"--device {args.device}: no CUDA GPU visible to torch {torch.__version__}; nothing timed")
        return 2
    prob = make_problem(args.views, args.n, args.inlier_ratio, args.noise, args.seed, args.vary)
    if args.device.startswith("cuda"):
        dev_name = torch.cuda.get_device_name(torch.device(args.device))
    else:
        dev_name = f"{platform.machine()} ({os.cpu_count()} cores, torch threads {torch.get_num_threads()})"
    print(f"problem: {args.views} views x {args.n} correspondences ({int(prob['mask'].sum())} real), inlier ratio "
          f"{args.inlier_ratio:.2f}, noise {1000 * args.noise:.1f} mm, {args.iters} iterations, threshold "
          f"{1000 * args.threshold:.1f} mm, median of {args.repeats}")
    print(f"device for ours: {args.device} [{dev_name}]; success = rotation < {SUCCESS_DEG:g} deg and translation "
          f"< {SUCCESS_MM:g} mm")

    rows = []
    for label, refit in (("ours batched (+refit)", 2), ("ours batched (no refit)", 0)):
        sec, res = _time(_ours(prob, args.iters, args.threshold, args.device, args.seed, refit), args.repeats)
        rows.append((label, sec, _errors(res.R.double().cpu().numpy(), res.t.double().cpu().numpy(),
                                         prob["R"], prob["t"])))
    t_ours = rows[0][1]
    t_o3d = None
    if not args.no_open3d:
        try:
            import open3d as o3d  # noqa: F401
        except ImportError:
            print("open3d is not installed (optional: `pip install open3d==0.20.0`, Debian needs libusb-1.0-0): "
                  "timing ours only")
        else:
            for label, conf in (("open3d loop, same iters (conf=1)", 1.0), ("open3d loop, early stop (conf=.999)",
                                                                             0.999)):
                sec, (R, t) = _time(_open3d(prob, args.iters, args.threshold, conf, args.seed), args.repeats)
                rows.append((label, sec, _errors(R, t, prob["R"], prob["t"])))
            t_o3d = rows[2][1]

    print(f"{'solver':38s} {'time ms':>9s} {'ms/view':>8s} {'rot deg med/max':>16s} {'t mm med/max':>14s} "
          f"{'success':>8s}")
    for label, sec, e in rows:
        print(f"{label:38s} {1000 * sec:9.1f} {1000 * sec / args.views:8.2f} "
              f"{e['rot_deg']:7.3f}/{e['rot_deg_max']:<8.3f} {e['t_mm']:6.2f}/{e['t_mm_max']:<7.2f} "
              f"{100 * e['success']:7.1f}%")
    if t_o3d is not None:
        print(f"speed-up ours (+refit) vs open3d at the same iterations: {t_o3d / t_ours:.1f}x; "
              f"vs open3d with early stopping: {rows[3][1] / t_ours:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
