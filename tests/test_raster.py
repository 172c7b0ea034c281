"""The numpy rasteriser is the geometric reference: check it against hand-computed coverage and depth."""

import numpy as np
import pytest

from generator.core.raster import interpolate, rasterize, rasterize_many, unoccluded_pixel_counts


def K_(f=50.0, W=64, H=48):
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])


def square(half, z):
    V = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_square_coverage_and_depth_hand_values():
    # 0.4 m square at 1 m with f = 50 px spans 20 px; pixel centres at integers: columns 22..41, rows 14..33.
    V, F = square(0.2, 1.0)
    r = rasterize(V, F, K_(), 48, 64)
    assert r.mask.sum() == 400
    ys, xs = np.nonzero(r.mask)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (22, 41, 14, 33)
    np.testing.assert_allclose(r.depth[r.mask], 1.0)
    assert np.isinf(r.depth[~r.mask]).all() and (r.tri[~r.mask] == -1).all()


def test_tilted_plane_depth_is_planar_z():
    # Plane z = 1 + 0.5 x: the planar depth at pixel (v, u) solves z = 1 + 0.5 (u - cx) z / f.
    V = np.array([[-0.3, -0.3, 0.85], [0.3, -0.3, 1.15], [0.3, 0.3, 1.15], [-0.3, 0.3, 0.85]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    K = K_()
    r = rasterize(V, F, K, 48, 64)
    v, u = np.nonzero(r.mask)
    expect = 1.0 / (1.0 - 0.5 * (u - K[0, 2]) / K[0, 0])
    np.testing.assert_allclose(r.depth[v, u], expect, rtol=1e-9)


def test_occlusion_nearest_wins_and_owner():
    A = square(0.2, 1.0)
    B = square(0.1, 0.8)
    r, owner, offs = rasterize_many([A, B], K_(), 48, 64)
    # B (nearer, 0.2 m at 0.8 m -> 12.5 px) covers the centre.
    assert owner[24, 32] == 1 and r.depth[24, 32] == pytest.approx(0.8)
    assert owner[15, 23] == 0 and r.depth[15, 23] == pytest.approx(1.0)
    assert list(offs) == [0, 2, 4]


def test_unoccluded_pixel_counts_ignore_occluders():
    # B in front of A hides A's centre, but px_count_all counts each square alone: 400 and 12.5 px squared.
    A, B = square(0.2, 1.0), square(0.1, 0.8)
    counts = unoccluded_pixel_counts([A, B], K_(), 48, 64)
    assert counts.dtype == np.int32 and counts.tolist() == [400, int(rasterize(*B, K_(), 48, 64).mask.sum())]
    r, owner, _ = rasterize_many([A, B], K_(), 48, 64)
    assert int(((owner == 0) & r.mask).sum()) < 400  # occluded in the joint raster
    assert unoccluded_pixel_counts([], K_(), 48, 64).shape == (0,)


def test_sphere_area_matches_analytic():
    import trimesh

    s = trimesh.creation.icosphere(5, radius=0.1)
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    r = rasterize(s.vertices + [0, 0, 1.0], s.faces, K, 480, 640)
    # Silhouette of a sphere of radius a at distance d: a disc of radius f a / sqrt(d^2 - a^2) (near the axis).
    expect = np.pi * (500 * 0.1 / np.sqrt(1 - 0.01)) ** 2
    assert r.mask.sum() == pytest.approx(expect, rel=0.01)
    assert r.depth[240, 320] == pytest.approx(0.9, abs=1e-3)


def test_interpolation_perspective_correct():
    V, F = square(0.2, 1.0)
    attr = V[:, :2]  # interpolating x, y must give the 3D point hit by the ray
    r = rasterize(V, F, K_(), 48, 64)
    xy = interpolate(r, F, attr)
    v, u = np.nonzero(r.mask)
    np.testing.assert_allclose(xy[v, u, 0], (u - 31.5) / 50.0, atol=1e-9)
    np.testing.assert_allclose(xy[v, u, 1], (v - 23.5) / 50.0, atol=1e-9)


def test_behind_camera_and_empty():
    V, F = square(0.2, -1.0)
    assert rasterize(V, F, K_(), 48, 64).mask.sum() == 0
    assert rasterize(np.zeros((0, 3)), np.zeros((0, 3), int), K_(), 4, 4).mask.sum() == 0
