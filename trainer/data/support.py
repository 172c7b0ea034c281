"""Support views: choosing k views of an object by farthest rotation sampling, and turning them into samples.

FS6D (He et al., CVPR 2022, §4) picks the k support views of a novel object so that they cover its rotations: start
from a random view and repeatedly add the view whose rotation is farthest from the chosen set (max over candidates
of the min distance to the chosen ones), with the quaternion distance ``D(q1, q2) = min(||q1 - q2||, ||q1 + q2||)``
(``generator.core.conventions.quat_distance``; sign-invariant since q and -q are one rotation). The rotation of a view
is the rotation of its ``T_cam_obj`` (how the camera sees the object), as a wxyz quaternion (``matrix_to_quat``).

A support view is processed like the query (``trainer.data.views``: relaxed-box crop, resize), but its points come from
inside the instance mask only and are expressed in the object frame, ``p_obj = inv(T_cam_obj) p_cam``: a support
set is a posed, partial point cloud of the object (FS6D's few-shot "prototypes" are built on it).

The object's size, where the method needs one (its input scale, the correspondence radius, RANSAC, fitness and ICP
thresholds, the consensus radius, the FPFH baseline's voxel), is ``support_size``: the diameter (largest distance
between two points) of the support views' merged object-frame cloud. FS6D's setting gives the method only the k
support views; the CAD model's diameter (``diameter_m`` in ``dataset.json``, BOP's ``models_info``) is for the
metrics alone (ADD-0.1d).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from generator.core.conventions import invert_T, matrix_to_quat, quat_distance
from trainer.data.views import CropBox, ViewCrop, sample_points

__all__ = ["SUPPORT_SIZE_FALLBACK_M", "SupportView", "farthest_rotation_sampling", "make_support_view",
           "point_cloud_diameter", "select_support_views", "support_size"]

#: The size used when the support views hold fewer than two valid points (no size can be measured).
SUPPORT_SIZE_FALLBACK_M = 0.1


def point_cloud_diameter(points: np.ndarray) -> float:
    """The largest distance between two of ``points`` (n, 3), exactly: the farthest pair lies on the convex hull, so
    only its vertices are compared (all points when the hull cannot be built: fewer than 5, or flat). 0 for n < 2."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(1)]
    if len(p) < 2:
        return 0.0
    if len(p) > 4:
        try:
            from scipy.spatial import ConvexHull

            p = p[ConvexHull(p).vertices]
        except Exception:  # noqa: BLE001 - qhull refuses flat or degenerate sets: compare every point (below)
            pass
    best = 0.0
    for i in range(0, len(p), 1024):  # blocks of rows keep the distance matrix small
        d = ((p[i:i + 1024, None, :] - p[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d.max()))
    return float(np.sqrt(best))


def _consistent_across_views(clouds: list[np.ndarray], radius: float) -> np.ndarray:
    """(sum n_i,) bool: which points of the views' clouds have a point of another view within ``radius``."""
    from scipy.spatial import cKDTree

    trees = [cKDTree(c) if len(c) else None for c in clouds]
    keep = []
    for i, c in enumerate(clouds):
        best = np.full(len(c), np.inf)
        for j, t in enumerate(trees):
            if j != i and t is not None and len(c):
                best = np.minimum(best, t.query(c, k=1, distance_upper_bound=radius)[0])
        keep.append(best < radius)
    return np.concatenate(keep) if keep else np.zeros(0, dtype=bool)


def _statistical_inliers(p: np.ndarray, k: int = 8, n_mad: float = 3.0) -> np.ndarray:
    """(n,) bool: points whose mean distance to their ``k`` nearest neighbours is within ``n_mad`` scaled MADs of
    the median (statistical outlier removal)."""
    from scipy.spatial import cKDTree

    if len(p) <= k:
        return np.ones(len(p), dtype=bool)
    d = cKDTree(p).query(p, k=k + 1)[0][:, 1:].mean(1)
    med = np.median(d)
    return d <= med + n_mad * 1.4826 * np.median(np.abs(d - med)) + 1e-12


def support_size(supports: list[SupportView] | np.ndarray, *, min_views_consistent: int = 8,
                 radius_fraction: float = 0.03) -> float:
    """The object's size as its support views give it: the diameter (``point_cloud_diameter``) of their merged
    valid object-frame points, without the points that no other view confirms.

    A sensor's depth (``data.depth_sensor``, ``eval --depth sensor``) puts a few points of a view far off the
    surface (edge pixels that took the background's depth), and a diameter is as large as its farthest outlier: with
    ``min_views_consistent`` views or more, a point counts only when a point of another view lies within
    ``radius_fraction`` of the (first, raw) diameter, twice (the second pass with the first pass's diameter); with
    fewer views, a statistical outlier removal (``_statistical_inliers``) instead. On exact depth both keep
    essentially everything: the size stays within about 1 % of the raw diameter at 16 views (the demo's objects),
    against up to 2.8x for the raw diameter of Kinect depth. An (n, 3) array is one cloud (outlier removal only).
    ``SUPPORT_SIZE_FALLBACK_M`` when fewer than two points remain. The module docstring says where it is used."""
    if isinstance(supports, np.ndarray):
        clouds = [np.asarray(supports, dtype=np.float64).reshape(-1, 3)]
    else:
        clouds = [np.asarray(s.points_obj[s.valid], dtype=np.float64) for s in supports]
    clouds = [c[np.isfinite(c).all(1)] for c in clouds]
    pts = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    d = point_cloud_diameter(pts)
    if len(clouds) >= min_views_consistent and d > 0:
        for _ in range(2):
            keep = _consistent_across_views(clouds, radius_fraction * d)
            if keep.sum() < 0.5 * len(pts):  # too few confirmed (views that barely overlap): keep the last size
                break
            d = point_cloud_diameter(pts[keep])
    elif len(pts) > 1:
        d = point_cloud_diameter(pts[_statistical_inliers(pts)])
    return d if d > 0 else SUPPORT_SIZE_FALLBACK_M


def farthest_rotation_sampling(
    quats: np.ndarray,
    k: int,
    rng: np.random.Generator,
    *,
    start: int | None = None,
) -> np.ndarray:
    """Greedy farthest-point sampling of rotations.

    Args:
        quats: (M, 4) unit quaternions (wxyz; the sign does not matter).
        k: how many to choose.
        rng: picks the random first view (unless ``start`` is given).

    Returns:
        (min(k, M),) int64 indices into ``quats``, in the order chosen, all distinct. Step ``i > 0`` chose an index
        maximising ``min_{j < i} D(q, q_chosen[j])`` over the not yet chosen ones (ties: lowest index).
    """
    q = np.asarray(quats, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"farthest_rotation_sampling: need (M, 4) quaternions, got {q.shape}")
    M = len(q)
    if M == 0 or k <= 0:
        return np.zeros((0,), dtype=np.int64)
    first = int(rng.integers(M)) if start is None else int(start)
    chosen = [first]
    min_d = quat_distance(q, q[first][None, :])  # (M,) distance of every candidate to the chosen set
    taken = np.zeros(M, dtype=bool)
    taken[first] = True
    for _ in range(min(k, M) - 1):
        score = np.where(taken, -np.inf, min_d)
        nxt = int(np.argmax(score))
        chosen.append(nxt)
        taken[nxt] = True
        min_d = np.minimum(min_d, quat_distance(q, q[nxt][None, :]))
    return np.asarray(chosen, dtype=np.int64)


def select_support_views(
    T_cam_obj: np.ndarray | None,
    k: int,
    rng: np.random.Generator,
    *,
    quats: np.ndarray | None = None,
    start: int | None = None,
) -> np.ndarray:
    """Choose k of M candidate views of one object by farthest rotation sampling of their ``T_cam_obj`` rotations.

    Args:
        T_cam_obj: (M, 4, 4) the candidates' poses (already filtered: visib_fract >= threshold, not the query).
        quats: instead of ``T_cam_obj``, their rotations as (M, 4) wxyz quaternions (precomputed once per dataset).
        start: the candidate the sampling starts from (default: a random one, drawn from ``rng``).

    Returns:
        (k,) int64 indices into the candidates. With M < k every candidate is used and the list is filled by
        cycling through the chosen order again (repeated views), so batches keep a fixed k.
    """
    if quats is None:
        T = np.asarray(T_cam_obj, dtype=np.float64).reshape(-1, 4, 4)
        quats = matrix_to_quat(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
    if len(quats) == 0:
        raise ValueError("select_support_views: no candidate views")
    idx = farthest_rotation_sampling(quats, k, rng, start=start)
    if len(idx) < k:
        idx = np.resize(idx, k)  # cycles: [a, b, c] -> [a, b, c, a, b, ...]
    return idx


@dataclass
class CroppedView:
    """What a processed support view and a query view share (numpy). S = crop size.

    rgb: (S, S, 3) uint8. mask: (S, S) bool (the object). depth: (S, S) float32. uv: (S, S, 2) float32. K: (3, 3)
    crop intrinsics. T_cam_obj: (4, 4) the ground-truth pose.
    """

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    uv: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray


@dataclass
class SupportView(CroppedView):
    """One processed support view (numpy): the ``CroppedView`` fields, then (N = points per view)
    points_obj: (N, 3) float64 object frame. normals_obj: (N, 3) float64 object frame (0 if the dataset has no
    normal pass). pix: (N,) int64 flat crop index. valid: (N,) bool (False = padding). box: the crop box in source
    pixels.
    """

    points_obj: np.ndarray
    normals_obj: np.ndarray
    pix: np.ndarray
    valid: np.ndarray
    box: CropBox


def make_support_view(crop: ViewCrop, T_cam_obj: np.ndarray, num_points: int,
                      rng: np.random.Generator) -> SupportView:
    """Sample ``num_points`` distinct points inside the instance mask of a crop and map them into the object frame."""
    pix, valid = sample_points(crop.mask & crop.unique, num_points, rng)
    T_obj_cam = invert_T(T_cam_obj)
    p_cam = crop.points_at(pix)
    n_cam = crop.normals_at(pix)
    p_obj = p_cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
    n_obj = n_cam @ T_obj_cam[:3, :3].T  # normals rotate only
    return SupportView(rgb=crop.rgb, mask=crop.mask, depth=crop.depth, uv=crop.uv, K=crop.K,
                       T_cam_obj=np.asarray(T_cam_obj, dtype=np.float64), points_obj=p_obj, normals_obj=n_obj,
                       pix=pix, valid=valid, box=crop.box)
