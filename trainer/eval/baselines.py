"""Baselines of FS6D (He et al., CVPR 2022, §5): the template-matching upper bound and point-cloud registration.

* ``tp_ub``, TP-UB: an *oracle* template matcher. Among the support views (templates) it picks the one whose
  ground-truth rotation is closest to the query's ground-truth rotation, so no template matcher restricted to those
  k views can pick a better rotation; its error measures how coarsely k views cover the rotations. The translation
  is not taken from the query's ground truth (that would make ADD trivially small); it comes from the query's
  observed points (see ``tp_ub``).
* ``fpfh_ransac_registration``: classical geometric registration, Open3D FPFH features + feature-matching RANSAC
  (optional point-to-point ICP, off by default: FS6D §4.3, "all baselines and the proposed one are not equipped with
  iterative refinement, e.g., ICP"), registering the support points (object frame) to the query points (camera
  frame). Open3D is an optional dependency (``pip install open3d==0.20.0``; needs Debian's ``libusb-1.0-0``):
  imported inside the function only, never by the core.

All inputs and outputs are plain numpy arrays; poses are ``T_cam_obj`` (``p_cam = R p_obj + t``), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RegistrationResult", "TemplateMatch", "fpfh_ransac_registration", "tp_ub"]


@dataclass(frozen=True)
class TemplateMatch:
    """``R`` (3, 3), ``t`` (3,) the TP-UB pose; ``index`` the chosen support view; ``angle_deg`` its rotation error."""

    R: np.ndarray
    t: np.ndarray
    index: int
    angle_deg: float


def _geodesic_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    M = np.einsum("...ji,...jk->...ik", R_a, R_b)  # R_a^T R_b
    return np.degrees(np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)))


def tp_ub(
    support_R: np.ndarray,
    support_centroids_obj: np.ndarray,
    query_R_gt: np.ndarray,
    query_points_cam: np.ndarray,
    query_mask: np.ndarray | None = None,
) -> TemplateMatch:
    """TP-UB: the support view with the rotation closest to the ground truth, translation from the centroid shift.

    Rotation: ``k* = argmin_k angle(support_R[k], query_R_gt)`` (geodesic angle; ties: lowest k), ``R = support_R[k*]``
    (a template's ``T_cam_obj`` rotation is the pose it predicts for a query that looks like it).

    Translation (the query's ground-truth translation is NOT used): a template's observed points have centroid
    ``c_k`` in the OBJECT frame (``support_centroids_obj[k]``, the mean of the support view's points, which
    ``trainer.data.support`` already stores in the object frame; equivalently ``R_k^T (mean(p_cam) - t_k)`` of its
    back-projected depth). A query seen from nearly the same viewpoint sees nearly the same part of the object,
    so its observed centroid in the camera frame is ``mean(query_points_cam) ≈ R c_k* + t``; hence

        ``t = mean(query_points_cam[query_mask]) - R @ support_centroids_obj[k*]``,

    i.e. the query's observed centroid shifted by the template's centroid offset ``R c_k*`` (the template's own
    ``mean(p_cam) - t_k``, the offset from its visible-surface centroid to its object origin, in camera axes).

    Args:
        support_R: (K, 3, 3) ground-truth rotations of the support views' ``T_cam_obj``.
        support_centroids_obj: (K, 3) centroid of each support view's observed object points, object frame.
        query_R_gt: (3, 3) the query's ground-truth rotation.
        query_points_cam: (N, 3) the query's back-projected object points, camera frame (e.g. inside its mask).
        query_mask: optional (N,) bool selecting the points to average (padding / background off).

    Returns:
        ``TemplateMatch``.
    """
    Rs = np.asarray(support_R, dtype=np.float64)
    cs = np.asarray(support_centroids_obj, dtype=np.float64)
    Rq = np.asarray(query_R_gt, dtype=np.float64)
    pq = np.asarray(query_points_cam, dtype=np.float64)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or cs.shape != (len(Rs), 3) or Rq.shape != (3, 3):
        raise ValueError(f"tp_ub: need support_R (K,3,3), centroids (K,3), query_R_gt (3,3); got {Rs.shape}, "
                         f"{cs.shape}, {Rq.shape}")
    if pq.ndim != 2 or pq.shape[1] != 3:
        raise ValueError(f"tp_ub: need query_points_cam (N, 3), got {pq.shape}")
    if query_mask is not None:
        pq = pq[np.asarray(query_mask, dtype=bool)]
    if len(Rs) == 0 or len(pq) == 0:
        raise ValueError("tp_ub: need at least one support view and one query point")
    ang = _geodesic_deg(Rs, Rq[None])  # (K,)
    k = int(np.argmin(ang))
    R = Rs[k].copy()
    t = pq.mean(axis=0) - R @ cs[k]
    return TemplateMatch(R=R, t=t, index=k, angle_deg=float(ang[k]))


# ------------------------------------------------------------------------------------------------- registration
@dataclass(frozen=True)
class RegistrationResult:
    """``R`` (3, 3), ``t`` (3,) ``T_cam_obj``; Open3D's ``fitness`` (inlier fraction of the source points) and
    ``inlier_rmse`` (metres) of the last stage (RANSAC, or ICP when run)."""

    R: np.ndarray
    t: np.ndarray
    fitness: float
    inlier_rmse: float


def _require_open3d():
    try:
        import open3d as o3d
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "this baseline needs Open3D, an optional dependency: `pip install open3d==0.20.0` "
            "(on Debian also `apt-get install libusb-1.0-0`)"
        ) from e
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # its per-call warnings flood the terminal
    return o3d


def fpfh_ransac_registration(
    src_points: np.ndarray,
    dst_points: np.ndarray,
    *,
    voxel_size: float = 0.005,
    normal_radius: float | None = None,
    feature_radius: float | None = None,
    distance_threshold: float | None = None,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    icp: bool = False,
    icp_max_dist: float | None = None,
    icp_iterations: int = 30,
    seed: int = 0,
) -> RegistrationResult:
    """Open3D FPFH + RANSAC (``registration_ransac_based_on_feature_matching``), then point-to-point ICP if ``icp``
    (off by default: the paper compares methods without iterative refinement, §4.3).

    The pipeline of Open3D's global-registration tutorial (Rusu et al. 2009 FPFH; RANSAC with edge-length and
    distance checkers): voxel-downsample both clouds, estimate normals (radius ``normal_radius``, default
    2 x voxel), FPFH (radius ``feature_radius``, default 5 x voxel), RANSAC on mutual feature matches with inlier
    distance ``distance_threshold`` (default 1.5 x voxel), then ICP on the full-resolution clouds with
    ``icp_max_dist`` (default = ``distance_threshold``).

    Args:
        src_points: (M, 3) support points, object frame (e.g. all support views' points merged).
        dst_points: (N, 3) query points, camera frame.
        seed: Open3D's global RNG seed (``open3d.utility.random.seed``), for repeatable RANSAC.

    Returns:
        ``RegistrationResult`` mapping src to dst (``T_cam_obj``).

    Raises:
        ImportError: with install instructions when Open3D is missing.
    """
    o3d = _require_open3d()
    reg = o3d.pipelines.registration
    src = np.asarray(src_points, dtype=np.float64)
    dst = np.asarray(dst_points, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.ndim != 2 or dst.shape[1] != 3:
        raise ValueError(f"fpfh_ransac_registration: need (M,3) and (N,3), got {src.shape}, {dst.shape}")
    normal_radius = 2.0 * voxel_size if normal_radius is None else normal_radius
    feature_radius = 5.0 * voxel_size if feature_radius is None else feature_radius
    distance_threshold = 1.5 * voxel_size if distance_threshold is None else distance_threshold
    icp_max_dist = distance_threshold if icp_max_dist is None else icp_max_dist
    o3d.utility.random.seed(int(seed))

    def cloud(p: np.ndarray):
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(p)
        return pc

    def prepare(p: np.ndarray):
        pc = cloud(p).voxel_down_sample(voxel_size)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius, max_nn=100))
        return pc, f

    src_d, src_f = prepare(src)
    dst_d, dst_f = prepare(dst)
    result = reg.registration_ransac_based_on_feature_matching(
        src_d, dst_d, src_f, dst_f,
        True,  # mutual_filter
        distance_threshold,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(distance_threshold),
        ],
        reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)),
    )
    T = np.asarray(result.transformation, dtype=np.float64)
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    if icp:
        r_icp = reg.registration_icp(
            cloud(src), cloud(dst), icp_max_dist, T, reg.TransformationEstimationPointToPoint(False),
            reg.ICPConvergenceCriteria(max_iteration=int(icp_iterations)),
        )
        T = np.asarray(r_icp.transformation, dtype=np.float64)
        fitness, rmse = float(r_icp.fitness), float(r_icp.inlier_rmse)
    return RegistrationResult(R=T[:3, :3].copy(), t=T[:3, 3].copy(), fitness=fitness, inlier_rmse=rmse)
