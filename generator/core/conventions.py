"""The project's one set of geometric conventions, stated once and pinned by ``tests/test_conventions.py``.

Units
    Metres everywhere inside the project (the BOP exporter converts to millimetres at its edge).

World frame
    Right-handed, z up. The box floor is the plane z = 0, centred on the origin.

Camera frame
    OpenCV: x right, y down, z forward (the camera looks along +z). Blender's camera is OpenGL-like
    (x right, y up, looking down -z); ``T_CV_FROM_GL`` converts, and only ``blender_scenes/`` uses it.

Poses
    ``T_a_b`` is a 4x4 rigid transform mapping points expressed in frame ``b`` to frame ``a``:
    ``p_a = R p_b + t``. So ``T_cam_obj`` maps object-frame points to camera-frame points, ``T_world_cam`` is the
    camera's pose in the world (its columns are the camera axes in world coordinates), and
    ``T_cam_obj = inv(T_world_cam) @ T_world_obj``.

Intrinsics and pixels
    ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, with the OpenCV / BOP pixel-centre convention: the
    centre of pixel (row v, column u) has continuous image coordinates (u, v) — integers. A camera point
    projects to ``u = fx x / z + cx``; the pixel that sees it is ``(round(v), round(u))``. The image spans
    ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, so a centred principal point is ``cx = (W - 1) / 2``.

Depth
    Planar z in metres (``float32``), not the distance along the ray; 0 where no surface.

Quaternions
    Scalar first, ``q = (w, x, y, z)``, unit norm; ``q`` and ``-q`` are the same rotation. PyBullet's (x, y, z, w)
    order is converted at its edge with ``quat_xyzw_to_wxyz`` / ``quat_wxyz_to_xyzw``.

Randomness
    Every sampler takes an explicit ``numpy.random.Generator``. A shard's seed is ``derive_seed(base_seed,
    shard_index)`` and is recorded in its manifest; sub-streams (scene k of a shard, a resample after a failure)
    use further ``derive_seed`` keys, never a global RNG.
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = [
    "T_CV_FROM_GL",
    "random_rotation",
    "backproject_depth",
    "backproject_pixels",
    "derive_seed",
    "invert_T",
    "is_rotation",
    "look_at",
    "make_T",
    "make_rng",
    "matrix_to_quat",
    "project_points",
    "quat_distance",
    "quat_to_matrix",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "rotation_angle",
    "transform_points",
]

#: Maps OpenGL/Blender camera-frame coordinates to OpenCV camera-frame coordinates (flip y and z).
#: ``T_world_cam_cv = T_world_cam_gl @ T_GL_FROM_CV`` where ``T_GL_FROM_CV == T_CV_FROM_GL`` (it is its own inverse).
T_CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------------------------------------- seeds
def derive_seed(base_seed: int, *keys: int | str) -> int:
    """A 63-bit seed derived from ``base_seed`` and any number of keys (shard index, scene index, retry count).

    Uses SHA-256 of the decimal/text representation, so it is stable across Python versions, platforms and
    processes (``hash()`` is salted per process) and neighbouring indices give unrelated streams.
    """
    h = hashlib.sha256(str(int(base_seed)).encode())
    for k in keys:
        h.update(b"/")
        h.update(str(k).encode())
    return int.from_bytes(h.digest()[:8], "little") >> 1


def make_rng(base_seed: int, *keys: int | str) -> np.random.Generator:
    """``numpy.random.Generator`` (PCG64) seeded with ``derive_seed(base_seed, *keys)``."""
    return np.random.Generator(np.random.PCG64(derive_seed(base_seed, *keys)))


# ------------------------------------------------------------------------------------------------------ transforms
def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transform(s) from rotation(s) ``R`` (*, 3, 3) and translation(s) ``t`` (*, 3) -> (*, 4, 4) float64."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or t.shape[-1] != 3 or R.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"make_T: need R (*,3,3) and t (*,3) with equal batch shapes, got {R.shape} and {t.shape}")
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (*, 4, 4), using ``R^T`` (exact for rigid transforms, no general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"invert_T: need (*,4,4), got {T.shape}")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply (4, 4) transform ``T`` to points ``p`` (N, 3): ``R p + t`` -> (N, 3)."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    if T.shape != (4, 4) or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"transform_points: need T (4,4) and p (N,3), got {T.shape} and {p.shape}")
    return p @ T[:3, :3].T + T[:3, 3]


def is_rotation(R: np.ndarray, atol: float = 1e-5) -> bool:
    """True when ``R`` (3, 3) is orthonormal with determinant +1 (a proper rotation, no reflection)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1.0) < atol)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotations (*, 3, 3) -> (*,)."""
    R = np.einsum("...ji,...jk->...ik", np.asarray(R_a, float), np.asarray(R_b, float))
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down).

    Image "up" (-y) is aligned as well as possible with world ``up``; raises when looking along ``up``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    x = np.cross(z, up)  # camera x (right) = forward x up for a y-down camera
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


# ---------------------------------------------------------------------------------------------------- quaternions
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``(w, x, y, z)`` (*, 4) -> rotation matrices (*, 3, 3). Input is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quat_to_matrix: need (*,4) wxyz, got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quat_to_matrix: zero quaternion")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation (3, 3): a normalised 4-D Gaussian is uniform on S^3, i.e. a uniform unit quaternion
    (wxyz; Shoemake 1992). The project's one random rotation (scene sampling, drop poses, augmentations)."""
    q = rng.standard_normal(4)
    while np.linalg.norm(q) < 1e-6:  # probability ~0; keeps quat_to_matrix away from the zero quaternion
        q = rng.standard_normal(4)
    return quat_to_matrix(q / np.linalg.norm(q))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (*, 3, 3) -> unit quaternions ``(w, x, y, z)`` (*, 4) with ``w >= 0`` (canonical sign).

    Shepperd's method: pick the largest of (w, x, y, z) to divide by, which is numerically stable for all
    rotations including 180 degrees.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat: need (*,3,3), got {R.shape}")
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    for i in range(R.shape[0]):
        m = R[i]
        s = 2.0 * np.sqrt(max(cand[i, k[i]], 1e-300))
        if k[i] == 0:
            q[i] = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif k[i] == 1:
            q[i] = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif k[i] == 2:
            q[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
        else:
            q[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(batch + (4,))


def quat_distance(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """``D(q1, q2) = min(||q1 - q2||, ||q1 + q2||)`` (FS6D's support-view distance), sign-invariant. (*, 4) -> (*,)."""
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    return np.minimum(np.linalg.norm(q1 - q2, axis=-1), np.linalg.norm(q1 + q2, axis=-1))


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """PyBullet order (x, y, z, w) -> project order (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Project order (w, x, y, z) -> PyBullet order (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


# ------------------------------------------------------------------------------------------------ camera geometry
def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or K[2, 2] != 1.0 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"invalid intrinsics K (need 3x3 with fx, fy > 0 and K[2,2] == 1): {K.tolist()}")
    return K


def project_points(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) -> continuous pixel coordinates (N, 2) as ``(u, v)`` = (column, row).

    Pixel centres are at integer coordinates (see module docstring). Points with ``z <= 0`` give NaN.
    """
    K = _check_K(K)
    p = np.asarray(p_cam, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"project_points: need (N,3), got {p.shape}")
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[:, 0] / z + K[0, 1] * p[:, 1] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv


def backproject_depth(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Planar depth (H, W) float in metres -> camera-frame points (H, W, 3); pixels with depth 0 give (0, 0, 0).

    Inverse of ``project_points`` at pixel centres: pixel (v, u) has image coordinates (u, v).
    """
    K = _check_K(K)
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"backproject_depth: need (H,W), got {d.shape}")
    H, W = d.shape
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    y = (v - K[1, 2]) / K[1, 1] * d
    x = (u - K[0, 2] - K[0, 1] * y / np.where(d > 0, d, 1.0)) / K[0, 0] * d
    return np.stack([x, y, d], axis=-1)


def backproject_pixels(depth_m: np.ndarray, K: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Camera-frame points of pixels (v, u) with planar depths ``depth_m`` -> (*, 3) float64.

    The same formula as ``backproject_depth`` (including skew), evaluated at given integer
    pixel centres only.
    """
    K = np.asarray(K, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    y = (np.asarray(v, dtype=np.float64) - K[1, 2]) / K[1, 1] * d
    x = (np.asarray(u, dtype=np.float64) - K[0, 2] - K[0, 1] * y / np.where(d > 0, d, 1.0)) / K[0, 0] * d
    return np.stack([x, y, d], axis=-1)
