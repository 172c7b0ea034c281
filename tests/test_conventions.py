"""Conventions, kornia-style: smoke, shapes, hand values, round trips, properties, an independent reference."""

import numpy as np
import pytest

from generator.core.conventions import (
    T_CV_FROM_GL,
    backproject_depth,
    derive_seed,
    invert_T,
    is_rotation,
    look_at,
    make_rng,
    make_T,
    matrix_to_quat,
    project_points,
    quat_distance,
    quat_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rotation_angle,
    transform_points,
)


def random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# ---------------------------------------------------------------------------------------------------- quaternions
def test_quat_hand_values():
    # 90 degrees about z: (w, x, y, z) = (cos 45, 0, 0, sin 45) maps x -> y.
    R = quat_to_matrix(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(np.array([1.0, 0, 0, 0])), np.eye(3))
    # 180 degrees about x.
    np.testing.assert_allclose(quat_to_matrix(np.array([0.0, 1, 0, 0])), np.diag([1.0, -1, -1]), atol=1e-12)


@pytest.mark.parametrize("shape", [(4,), (7, 4), (2, 3, 4)])
def test_quat_shapes_and_orthonormal(shape):
    q = random_quats(int(np.prod(shape[:-1])) if len(shape) > 1 else 1).reshape(shape)
    R = quat_to_matrix(q)
    assert R.shape == shape[:-1] + (3, 3)
    for Ri in R.reshape(-1, 3, 3):
        assert is_rotation(Ri)


def test_quat_sign_invariance():
    q = random_quats(50)
    np.testing.assert_allclose(quat_to_matrix(q), quat_to_matrix(-q), atol=1e-12)
    np.testing.assert_allclose(quat_distance(q, -q), 0.0, atol=1e-12)
    q2 = random_quats(50, seed=1)
    np.testing.assert_allclose(quat_distance(q, q2), quat_distance(-q, q2), atol=1e-12)
    np.testing.assert_allclose(quat_distance(q, q2), quat_distance(q2, q), atol=1e-12)


def test_quat_round_trip_including_180_degrees():
    q = random_quats(200)
    q = np.concatenate([q, [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0]]])
    q2 = matrix_to_quat(quat_to_matrix(q))
    assert np.all(q2[:, 0] >= 0)
    np.testing.assert_allclose(quat_distance(q, q2), 0.0, atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(q2), quat_to_matrix(q), atol=1e-9)


def test_quat_matches_scipy_reference():
    from scipy.spatial.transform import Rotation

    q = random_quats(20)
    ref = Rotation.from_quat(quat_wxyz_to_xyzw(q)).as_matrix()  # scipy is scalar-last
    np.testing.assert_allclose(quat_to_matrix(q), ref, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)), q)


def test_quat_distance_vs_angle_monotone():
    # D = 2 sin(theta / 4) for the relative angle theta: check against the geodesic angle.
    q1, q2 = random_quats(100), random_quats(100, seed=3)
    theta = rotation_angle(quat_to_matrix(q1), quat_to_matrix(q2))
    np.testing.assert_allclose(quat_distance(q1, q2), 2 * np.sin(theta / 4), atol=1e-9)


# ------------------------------------------------------------------------------------------------------ transforms
def test_make_invert_transform_round_trip():
    R = quat_to_matrix(random_quats(5))
    t = np.random.default_rng(0).normal(size=(5, 3))
    T = make_T(R, t)
    np.testing.assert_allclose(invert_T(T) @ T, np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-12)
    p = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert_T(T[0]), transform_points(T[0], p)), p, atol=1e-12)
    # p_a = R p_b + t (not R (p_b + t)).
    np.testing.assert_allclose(transform_points(T[0], p), p @ R[0].T + t[0])


def test_pose_composition_convention():
    # T_cam_obj = inv(T_world_cam) @ T_world_obj: an object at the camera's look-at point is on the optical axis.
    T_world_cam = look_at(np.array([0.3, -0.4, 0.5]), np.array([0.0, 0.0, 0.05]))
    T_world_obj = make_T(np.eye(3), np.array([0.0, 0.0, 0.05]))
    T_cam_obj = invert_T(T_world_cam) @ T_world_obj
    np.testing.assert_allclose(T_cam_obj[:2, 3], 0.0, atol=1e-12)
    assert T_cam_obj[2, 3] == pytest.approx(np.linalg.norm([0.3, -0.4, 0.45]))


def test_look_at_axes():
    T = look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3))  # looking along +y, z up
    assert is_rotation(T[:3, :3])
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # camera z forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # camera y down = world -z
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)  # camera x right
    with pytest.raises(ValueError):
        look_at(np.zeros(3), np.array([0.0, 0.0, -1.0]))


def test_opengl_to_opencv():
    np.testing.assert_allclose(T_CV_FROM_GL @ T_CV_FROM_GL, np.eye(4))
    # A point 1 m in front of an OpenGL camera (at -z) is at +z in OpenCV; "up" (+y GL) is -y (CV).
    np.testing.assert_allclose((T_CV_FROM_GL @ [0, 1, -1, 1])[:3], [0, -1, 1])


# ------------------------------------------------------------------------------------------------ pixels and depth
def test_projection_pins_pixel_centre_convention():
    W, H = 64, 48
    K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
    # A point on the optical axis projects to the centre of the image: between pixels 31 and 32 (W even).
    uv = project_points(K, np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv, [[31.5, 23.5]])
    # A point offset by exactly 0.5 px lands on the centre of pixel (row 24, column 32): integer coordinates.
    uv = project_points(K, np.array([[0.5 / 50, 0.5 / 50, 1.0]]))
    np.testing.assert_allclose(uv, [[32.0, 24.0]])
    # Hand value: u = fx x / z + cx.
    np.testing.assert_allclose(project_points(K, np.array([[0.1, -0.2, 2.0]])), [[31.5 + 2.5, 23.5 - 5.0]])
    assert np.isnan(project_points(K, np.array([[0.0, 0.0, -1.0]]))).all()


def test_backproject_round_trip():
    K = np.array([[60.0, 0, 30.2], [0, 55.0, 20.7], [0, 0, 1]])
    d = np.random.default_rng(0).uniform(0.5, 2.0, size=(40, 50))
    d[0, 0] = 0.0
    P = backproject_depth(d, K)
    assert P.shape == (40, 50, 3)
    np.testing.assert_allclose(P[..., 2], d)
    np.testing.assert_allclose(P[0, 0], 0.0)
    uv = project_points(K, P.reshape(-1, 3)[1:])
    v, u = np.divmod(np.arange(1, 40 * 50), 50)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-9)  # pixel (v, u) -> its own centre


def test_backproject_with_skew():
    K = np.array([[60.0, 2.0, 30.0], [0, 55.0, 20.0], [0, 0, 1]])
    d = np.full((5, 6), 1.5)
    uv = project_points(K, backproject_depth(d, K).reshape(-1, 3))
    v, u = np.divmod(np.arange(30), 6)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-9)


def test_bad_intrinsics_rejected():
    with pytest.raises(ValueError, match="intrinsics"):
        project_points(np.eye(3) * 0, np.ones((1, 3)))


# ------------------------------------------------------------------------------------------------------- seeding
def test_seed_derivation_stable_and_distinct():
    assert derive_seed(0, 1) == derive_seed(0, 1)
    seeds = {derive_seed(7, i) for i in range(1000)}
    assert len(seeds) == 1000
    assert derive_seed(0, 1) != derive_seed(1, 0)
    assert derive_seed(0, "shard", 1) != derive_seed(0, "shard", 1, "scene", 0)
    # Pinned value: a change here silently changes every dataset, so it must be deliberate.
    assert derive_seed(0, 0) == 3056769172604291498
    assert derive_seed(42, "shard", 3) == 562828734003343793
    a = make_rng(3, 5).random(4)
    np.testing.assert_array_equal(a, make_rng(3, 5).random(4))
    assert not np.array_equal(a, make_rng(3, 6).random(4))
