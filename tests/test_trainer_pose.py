"""Pose solvers (``trainer.geometry.pose``), kornia-style: smoke and shapes, hand cases, a numpy reference, properties
(det +1, determinism, batched == looped), robustness, degenerate inputs, ICP."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from trainer.geometry.pose import (  # noqa: E402
    PoseResult,
    _sample_minimal_sets,
    correspondences_from_matches,
    free_cpu_threads,
    icp_point_to_point,
    ransac_iterations_needed,
    ransac_umeyama,
    select_best_view,
    torch_threads,
    umeyama,
)

pytestmark = pytest.mark.torch


# ------------------------------------------------------------------------------------------------------- helpers
def random_rotations(n, rng):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(n, 3, 3)


def rot_err_deg(R_a, R_b):
    M = np.einsum("...ji,...jk->...ik", np.asarray(R_a, np.float64), np.asarray(R_b, np.float64))
    return np.degrees(np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def umeyama_numpy(src, dst, w=None, with_scale=False):
    """Independent reference: Umeyama (1991) eqs. 34-42, one problem at a time, plain numpy."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if w is None else np.asarray(w, np.float64)
    w = w / w.sum()
    mx, my = w @ src, w @ dst
    Sxy = sum(wi * np.outer(y - my, x - mx) for wi, x, y in zip(w, src, dst, strict=True))
    U, D, Vt = np.linalg.svd(Sxy)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_x = sum(wi * np.sum((x - mx) ** 2) for wi, x in zip(w, src, strict=True))
    c = np.trace(np.diag(D) @ S) / var_x if with_scale else 1.0
    return R, my - c * R @ mx, c


def make_problem(K, N, inlier_ratio, noise, seed, dtype=torch.float64):
    """K views of N correspondences: object-frame points in a 10 cm box, camera-frame points ~0.8 m away."""
    rng = np.random.default_rng(seed)
    R = random_rotations(K, rng)
    t = rng.normal(scale=0.1, size=(K, 3)) + [0, 0, 0.8]
    src = rng.uniform(-0.05, 0.05, size=(K, N, 3))
    dst = np.einsum("kij,knj->kni", R, src) + t[:, None] + rng.normal(scale=noise, size=(K, N, 3))
    inlier = rng.random((K, N)) < inlier_ratio
    outl = t[:, None] + rng.uniform(-0.08, 0.08, size=(K, N, 3))
    dst = np.where(inlier[..., None], dst, outl)
    as_t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return as_t(src), as_t(dst), R, t, torch.tensor(inlier)


# ------------------------------------------------------------------------------------------------------- Umeyama
def test_umeyama_smoke_shapes_and_properties():
    src = torch.randn(2, 4, 10, 3, dtype=torch.float64)
    dst = torch.randn(2, 4, 10, 3, dtype=torch.float64)
    R, t, s, valid = umeyama(src, dst, with_scale=True)
    assert R.shape == (2, 4, 3, 3) and t.shape == (2, 4, 3) and s.shape == (2, 4) and valid.shape == (2, 4)
    assert valid.all()
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(2, 4, dtype=torch.float64), atol=1e-12, rtol=0)


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_exact_recovery_noiseless(with_scale):
    rng = np.random.default_rng(0)
    R = random_rotations(5, rng)
    t = rng.normal(size=(5, 3))
    s = rng.uniform(0.5, 2.0, size=5) if with_scale else np.ones(5)
    src = rng.normal(size=(5, 20, 3))
    dst = s[:, None, None] * np.einsum("kij,knj->kni", R, src) + t[:, None]
    out = umeyama(torch.tensor(src), torch.tensor(dst), with_scale=with_scale)
    np.testing.assert_allclose(out.R.numpy(), R, atol=1e-10)
    np.testing.assert_allclose(out.t.numpy(), t, atol=1e-10)
    np.testing.assert_allclose(out.s.numpy(), s, atol=1e-10)


def test_umeyama_hand_case_translation_and_quarter_turn():
    # Unit square + apex rotated 90 degrees about z (x -> y) and shifted by (1, 2, 3).
    src = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]], dtype=torch.float64)
    Rz = torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]], dtype=torch.float64)
    dst = src @ Rz.T + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    R, t, s, ok = umeyama(src, dst)
    torch.testing.assert_close(R, Rz, atol=1e-12, rtol=0)
    torch.testing.assert_close(t, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), atol=1e-12, rtol=0)
    assert bool(ok) and float(s) == 1.0


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_matches_numpy_reference_weighted_noisy(with_scale):
    rng = np.random.default_rng(1)
    for _ in range(5):
        src = rng.normal(size=(30, 3))
        dst = rng.normal(size=(30, 3)) + 0.5 * src  # noisy, partly correlated: a generic, non-exact problem
        w = rng.uniform(0, 1, size=30)
        R_ref, t_ref, s_ref = umeyama_numpy(src, dst, w, with_scale)
        R, t, s, ok = umeyama(torch.tensor(src), torch.tensor(dst), torch.tensor(w), with_scale=with_scale)
        assert bool(ok)
        np.testing.assert_allclose(R.numpy(), R_ref, atol=1e-10)
        np.testing.assert_allclose(t.numpy(), t_ref, atol=1e-10)
        np.testing.assert_allclose(float(s), s_ref, atol=1e-10)


def test_umeyama_zero_weights_equal_removal_and_ignore_nan_padding():
    rng = np.random.default_rng(2)
    src = torch.tensor(rng.normal(size=(12, 3)))
    dst = torch.tensor(rng.normal(size=(12, 3)))
    mask = torch.tensor([True] * 8 + [False] * 4)
    src_pad = src.clone()
    src_pad[~mask] = float("nan")
    dst_pad = dst.clone()
    dst_pad[~mask] = float("inf")
    full = umeyama(src_pad, dst_pad, mask)
    part = umeyama(src[:8], dst[:8])
    torch.testing.assert_close(full.R, part.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(full.t, part.t, atol=1e-12, rtol=0)
    assert torch.isfinite(full.R).all() and bool(full.valid)


def test_umeyama_reflection_safe_mirrored_points():
    # dst is the mirror image of src (z -> -z): the best *orthogonal* map is the reflection diag(1, 1, -1), which a
    # naive Kabsch (R = U V^T) returns; Umeyama's correction must return a proper rotation instead.
    rng = np.random.default_rng(3)
    src = rng.normal(size=(40, 3)) * [1.0, 0.7, 0.4]
    dst = src * [1.0, 1.0, -1.0]
    H = (dst - dst.mean(0)).T @ (src - src.mean(0))
    U, _, Vt = np.linalg.svd(H)
    assert np.linalg.det(U @ Vt) < 0  # the case really bites the uncorrected solution
    R, t, _, ok = umeyama(torch.tensor(src), torch.tensor(dst))
    assert bool(ok)
    assert abs(float(torch.linalg.det(R)) - 1.0) < 1e-12
    R_ref, t_ref, _ = umeyama_numpy(src, dst)
    np.testing.assert_allclose(R.numpy(), R_ref, atol=1e-10)
    np.testing.assert_allclose(t.numpy(), t_ref, atol=1e-10)


def test_umeyama_planar_points_exact_with_det_plus_one():
    # Coplanar points (rank-2 covariance, the third singular vector's sign is arbitrary): still exact, det +1.
    rng = np.random.default_rng(4)
    R = random_rotations(50, rng)
    src = np.concatenate([rng.normal(size=(50, 6, 2)), np.zeros((50, 6, 1))], axis=-1)
    dst = np.einsum("kij,knj->kni", R, src) + 1.0
    out = umeyama(torch.tensor(src), torch.tensor(dst))
    assert out.valid.all()
    np.testing.assert_allclose(torch.linalg.det(out.R).numpy(), 1.0, atol=1e-12)
    np.testing.assert_allclose(out.R.numpy(), R, atol=1e-9)


def test_umeyama_degenerate_inputs_give_identity_and_flag_not_nan():
    p = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], dtype=torch.float64)  # collinear
    two = torch.tensor([[0.0, 0, 0], [0, 1, 0]], dtype=torch.float64)  # fewer than 3 points
    same = torch.ones(5, 3, dtype=torch.float64)  # coincident
    for src, dst, w in [
        (p, p + 1.0, None),
        (two, two, None),
        (same, same * 2, None),
        (p, p, torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64)),  # 2 weighted points
        (p, p, torch.zeros(4, dtype=torch.float64)),  # no weight at all
    ]:
        R, t, s, ok = umeyama(src, dst, w, with_scale=True)
        assert not bool(ok)
        torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64))
        assert torch.isfinite(t).all() and float(s) == 1.0
    # The flag is per batch element: a good problem next to a degenerate one.
    good = torch.randn(6, 3, dtype=torch.float64)
    src = torch.stack([good, torch.cat([p, p[:2]])])
    out = umeyama(src, src + 0.5)
    assert out.valid.tolist() == [True, False]
    torch.testing.assert_close(out.t[0], torch.full((3,), 0.5, dtype=torch.float64))


def test_umeyama_float32():
    src, dst, R, t, _ = make_problem(4, 50, 1.0, 0.0, seed=5, dtype=torch.float32)
    out = umeyama(src, dst)
    assert out.R.dtype == torch.float32 and out.valid.all()
    np.testing.assert_allclose(out.R.numpy(), R, atol=2e-5)  # (an arccos-based angle would be noisy at 1e-7)
    np.testing.assert_allclose(out.t.numpy(), t, atol=2e-5)


# -------------------------------------------------------------------------------------------------------- RANSAC
def test_ransac_exact_on_noiseless_inliers():
    src, dst, R, t, _ = make_problem(4, 100, 1.0, 0.0, seed=6)
    res = ransac_umeyama(src, dst, iters=50, threshold=1e-4, generator=torch.Generator().manual_seed(0))
    assert isinstance(res, PoseResult) and res.valid.all()
    np.testing.assert_allclose(res.R.numpy(), R, atol=1e-9)
    np.testing.assert_allclose(res.t.numpy(), t, atol=1e-9)
    assert (res.num_inliers == 100).all() and torch.allclose(res.inlier_ratio, torch.ones(4, dtype=torch.float64))
    assert (res.residual < 1e-9).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ransac_robust_to_half_outliers(dtype):
    src, dst, R, t, inlier = make_problem(16, 400, 0.5, 0.002, seed=7, dtype=dtype)
    res = ransac_umeyama(src, dst, iters=500, threshold=0.008, generator=torch.Generator().manual_seed(1))
    assert res.R.shape == (16, 3, 3) and res.t.shape == (16, 3) and res.inlier_mask.shape == (16, 400)
    assert res.valid.all()
    assert rot_err_deg(res.R.numpy(), R).max() < 1.0
    assert np.linalg.norm(res.t.numpy() - t, axis=1).max() < 0.003
    # Inliers found ~ the true inliers (a few true ones fall outside 4 sigma, a few outliers fall inside).
    agree = (res.inlier_mask == inlier).double().mean()
    assert agree > 0.97
    np.testing.assert_allclose(res.inlier_ratio.numpy(), inlier.double().mean(1).numpy(), atol=0.05)
    assert ((res.residual > 0) & (res.residual < 0.008)).all()
    torch.testing.assert_close(torch.linalg.det(res.R), torch.ones(16, dtype=dtype), atol=1e-5, rtol=0)


def test_minimal_sets_are_distinct_uniform_and_in_range():
    n_valid = torch.tensor([5, 3, 2, 0])
    ranks = _sample_minimal_sets(n_valid, 20000, torch.Generator().manual_seed(0), torch.device("cpu"))
    assert ranks.shape == (4, 20000, 3)
    r = ranks[0]
    assert (r >= 0).all() and (r < 5).all()
    assert (r[:, 0] != r[:, 1]).all() and (r[:, 0] != r[:, 2]).all() and (r[:, 1] != r[:, 2]).all()
    # All C(5, 3) = 10 subsets about equally likely (2000 each; 5 sigma ~ 212).
    codes = (1 << r).sum(-1)
    counts = torch.bincount(codes, minlength=32)[codes.unique()]
    assert len(counts) == 10 and (counts - 2000).abs().max() < 212
    assert (ranks[1].sort(-1).values == torch.tensor([0, 1, 2])).all()  # n = 3: the only subset
    assert (ranks[2:] >= 0).all() and (ranks[2] <= 1).all() and (ranks[3] == 0).all()  # clamped, flagged later


def test_pose_result_helpers():
    src, dst, R, t, _ = make_problem(2, 60, 1.0, 0.0, seed=23)
    res = ransac_umeyama(src, dst, iters=10, threshold=1e-3)
    T = res.T_cam_obj
    assert T.shape == (2, 4, 4)
    np.testing.assert_allclose(T[:, :3, :3].numpy(), R, atol=1e-9)
    np.testing.assert_allclose(T[:, :3, 3].numpy(), t, atol=1e-9)
    assert (T[:, 3] == torch.tensor([0, 0, 0, 1.0], dtype=T.dtype)).all()
    moved = res.to("cpu")
    assert torch.equal(moved.R, res.R) and moved.threshold == res.threshold


def test_ransac_deterministic_given_generator():
    src, dst, *_ = make_problem(3, 200, 0.4, 0.003, seed=8)
    a = ransac_umeyama(src, dst, iters=64, threshold=0.01, refit_iters=0, generator=torch.Generator().manual_seed(5))
    b = ransac_umeyama(src, dst, iters=64, threshold=0.01, refit_iters=0, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t) and torch.equal(a.inlier_mask, b.inlier_mask)


def test_ransac_batched_equals_looped():
    # Batched view b uses draws [3 H b, 3 H (b + 1)) of the generator's stream (module docstring): skipping the
    # draws of the views before it gives a looped call the very same hypotheses, hence the same result.
    K, N, H = 4, 150, 40
    src, dst, R, t, _ = make_problem(K, N, 0.5, 0.002, seed=9)
    mask = torch.rand(K, N, generator=torch.Generator().manual_seed(3)) < 0.8
    mask[2, 60:] = False  # views with different match counts
    batched = ransac_umeyama(src, dst, mask, iters=H, threshold=0.01, generator=torch.Generator().manual_seed(11))
    for b in range(K):
        g = torch.Generator().manual_seed(11)
        torch.rand(3 * H * b, generator=g, dtype=torch.float64)  # skip the earlier views' draws
        one = ransac_umeyama(src[b:b + 1], dst[b:b + 1], mask[b:b + 1], iters=H, threshold=0.01, generator=g)
        torch.testing.assert_close(one.R[0], batched.R[b], atol=1e-12, rtol=0)
        torch.testing.assert_close(one.t[0], batched.t[b], atol=1e-12, rtol=0)
        assert torch.equal(one.inlier_mask[0], batched.inlier_mask[b])
        assert int(one.num_inliers[0]) == int(batched.num_inliers[b])
    # And independently seeded loops find the same solutions (up to noise).
    for b in range(K):
        one = ransac_umeyama(src[b], dst[b], mask[b], iters=H, threshold=0.01,
                             generator=torch.Generator().manual_seed(100 + b))
        assert rot_err_deg(one.R.numpy(), batched.R[b].numpy()) < 0.5


def test_ransac_padding_is_ignored_and_matches_unpadded():
    src, dst, *_ = make_problem(1, 120, 0.6, 0.002, seed=10)
    n = 90
    src_p, dst_p = src.clone(), dst.clone()
    src_p[0, n:] = float("nan")
    dst_p[0, n:] = 1e6
    mask = torch.zeros(1, 120, dtype=torch.bool)
    mask[0, :n] = True
    a = ransac_umeyama(src_p, dst_p, mask, iters=100, threshold=0.01, generator=torch.Generator().manual_seed(2))
    b = ransac_umeyama(src[:, :n], dst[:, :n], iters=100, threshold=0.01, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(a.R, b.R, atol=1e-10, rtol=0)
    torch.testing.assert_close(a.t, b.t, atol=1e-10, rtol=0)
    assert int(a.num_valid) == n and not a.inlier_mask[0, n:].any()


def test_ransac_views_without_enough_matches_are_flagged():
    src, dst, *_ = make_problem(3, 50, 1.0, 0.0, seed=11)
    mask = torch.ones(3, 50, dtype=torch.bool)
    mask[1, 2:] = False  # 2 matches
    mask[2] = False  # none
    res = ransac_umeyama(src, dst, mask, iters=20, threshold=0.01, min_inliers=10)
    assert res.valid.tolist() == [True, False, False]
    assert torch.isfinite(res.R).all() and torch.isfinite(res.t).all()
    torch.testing.assert_close(res.R[1:], torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert res.num_inliers[2] == 0 and math.isinf(float(res.residual[2])) and float(res.inlier_ratio[2]) == 0.0


def test_ransac_leading_batch_dims_and_correspondences_from_matches():
    rng = np.random.default_rng(12)
    Q, K, Ns, Nq = 2, 3, 60, 80
    tq = rng.normal(scale=0.05, size=(Q, 3)) + [0, 0, 0.7]
    sup = torch.tensor(rng.uniform(-0.05, 0.05, size=(Q, K, Ns, 3)))
    match = torch.tensor(rng.integers(-1, Nq, size=(Q, K, Ns)))
    query = torch.tensor(rng.uniform(-0.05, 0.05, size=(Q, Nq, 3)) + tq[:, None])
    src, dst, mask = correspondences_from_matches(sup, query, match)
    assert src.shape == (Q, K, Ns, 3) and dst.shape == (Q, K, Ns, 3) and mask.shape == (Q, K, Ns)
    j = match.clamp_min(0)
    torch.testing.assert_close(dst[mask], query[torch.arange(Q)[:, None, None].expand_as(j), j][mask])
    res = ransac_umeyama(src, dst, mask, iters=30, threshold=0.005)
    assert res.R.shape == (Q, K, 3, 3) and res.num_inliers.shape == (Q, K)
    best, sel = select_best_view(res)
    assert best.shape == (Q,) and sel.R.shape == (Q, 3, 3) and sel.t.shape == (Q, 3)


# ---------------------------------------------------------------------------------- adaptive termination (issue 16)
def test_ransac_iterations_needed_is_the_standard_bound():
    w = torch.tensor([0.5, 0.9, 1.0, 0.0, 0.2], dtype=torch.float64)
    need = ransac_iterations_needed(w, 0.999, 3)
    assert need.dtype == torch.float64
    torch.testing.assert_close(need[:2], torch.tensor([math.log(0.001) / math.log(1 - 0.125),
                                                       math.log(0.001) / math.log(1 - 0.729)], dtype=torch.float64))
    assert float(need[0]) == pytest.approx(51.73, abs=0.01)
    assert float(need[2]) == 0.0 and math.isinf(float(need[3])) and float(need[4]) > 800
    assert torch.isinf(ransac_iterations_needed(w, 1.0)).all()  # confidence 1: never stop early


@pytest.mark.parametrize("ratio", [0.3, 0.5, 0.8])
def test_adaptive_ransac_recovers_poses_as_well_as_fixed(ratio):
    src, dst, R, t, _ = make_problem(16, 400, ratio, 0.002, seed=30 + int(10 * ratio), dtype=torch.float32)
    kw = dict(max_iterations=1000, threshold=0.01)
    fixed = ransac_umeyama(src, dst, confidence=1.0, generator=torch.Generator().manual_seed(3), **kw)
    adapt = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(3), **kw)
    assert (fixed.iterations == 1000).all()
    assert (adapt.iterations < 1000).all() and (adapt.iterations % 32 == 0).all()  # rounds of 32, stopped early
    e_fixed, e_adapt = rot_err_deg(fixed.R.numpy(), R), rot_err_deg(adapt.R.numpy(), R)
    t_fixed = np.linalg.norm(fixed.t.numpy() - t, axis=1)
    t_adapt = np.linalg.norm(adapt.t.numpy() - t, axis=1)
    assert adapt.valid.all() and fixed.valid.all()
    assert (e_adapt < 1.0).all() and (t_adapt < 0.003).all()  # every view solved
    # Both refit on (nearly) the same inlier set: the same poses to well below the noise.
    assert np.abs(e_adapt - e_fixed).max() < 0.1 and np.abs(t_adapt - t_fixed).max() < 3e-4
    assert (adapt.num_inliers >= fixed.num_inliers - 3).all()
    # Harder problems draw more hypotheses.
    need = ransac_iterations_needed(torch.tensor(ratio), 0.999)
    assert float(adapt.iterations.float().mean()) >= min(float(need), 1000) * 0.5


def test_adaptive_stops_early_when_easy_and_runs_to_the_cap_when_hopeless():
    src, dst, *_ = make_problem(4, 300, 0.9, 0.001, seed=40)
    easy = ransac_umeyama(src, dst, max_iterations=500, threshold=0.01, round_size=1)
    # w ~ 0.9 after the first all-inlier sample: the bound asks for ~6 samples (w^3 = 0.73).
    assert (easy.iterations <= 12).all() and (easy.iterations >= 1).all(), easy.iterations
    assert easy.valid.all()
    easy32 = ransac_umeyama(src, dst, max_iterations=500, threshold=0.01)
    assert easy32.iterations.tolist() == [32] * 4  # one round
    # Hopeless: the matches point anywhere (no inliers but chance ones): every view runs to the cap.
    rng = np.random.default_rng(41)
    s = torch.tensor(rng.uniform(-0.05, 0.05, size=(3, 300, 3)))
    d = torch.tensor(rng.uniform(-0.05, 0.05, size=(3, 300, 3)) + [0, 0, 0.8])
    hopeless = ransac_umeyama(s, d, max_iterations=300, threshold=0.002)
    assert hopeless.iterations.tolist() == [300] * 3
    assert (hopeless.inlier_ratio < 0.1).all()
    # A view without 3 matches draws nothing; the others still stop on their own.
    mask = torch.ones(4, 300, dtype=torch.bool)
    mask[2, 2:] = False
    mixed = ransac_umeyama(src, dst, mask, max_iterations=500, threshold=0.01)
    assert mixed.iterations.tolist() == [32, 32, 0, 32] and mixed.valid.tolist() == [True, True, False, True]


def test_padding_and_invalid_matches_do_not_change_the_result():
    src, dst, R, t, _ = make_problem(3, 200, 0.5, 0.002, seed=42, dtype=torch.float32)
    n = torch.tensor([200, 150, 90])
    ref = [ransac_umeyama(src[b, :int(n[b])], dst[b, :int(n[b])], generator=torch.Generator().manual_seed(7))
           for b in range(3)]
    pad = 1000  # far more padding slots than matches, as in eval's padded predictions
    S = torch.zeros(3, pad, 3)
    D = torch.full((3, pad, 3), 5.0)
    for b in range(3):
        S[b, :int(n[b])], D[b, :int(n[b])] = src[b, :int(n[b])], dst[b, :int(n[b])]
    real = torch.arange(pad)[None] < n[:, None]
    weights = torch.where(real, torch.rand(3, pad) + 0.5, torch.zeros(3, pad))
    weights[0, -1] = float("nan")
    S_nan = torch.where(real[..., None], S, torch.tensor(float("nan")))
    calls = {
        "bool mask": dict(src=S, dst=D, mask=real),
        "weights (0 / NaN = none)": dict(src=S, dst=D, mask=weights),
        "counts": dict(src=S, dst=D, counts=n),
        "NaN padding, no mask": dict(src=S_nan, dst=D),
    }
    for name, kw in calls.items():
        for b in range(3):
            g = torch.Generator().manual_seed(7)
            one = ransac_umeyama(**{k: v[b:b + 1] for k, v in kw.items()}, generator=g)
            assert int(one.num_valid[0]) == int(n[b]), name
            torch.testing.assert_close(one.R[0], ref[b].R, atol=1e-6, rtol=0, msg=name)
            torch.testing.assert_close(one.t[0], ref[b].t, atol=1e-6, rtol=0, msg=name)
            assert int(one.iterations[0]) == int(ref[b].iterations), name
            assert torch.equal(one.inlier_mask[0, :int(n[b])], ref[b].inlier_mask), name
            assert not one.inlier_mask[0, int(n[b]):].any(), name
            assert rot_err_deg(one.R[0].numpy(), R[b]) < 1.0, name
    # Real matches scattered among the padding (not a prefix) are found where they are.
    perm = torch.randperm(pad, generator=torch.Generator().manual_seed(8))
    sh = ransac_umeyama(S[:, perm], D[:, perm], real[:, perm])
    assert sh.num_valid.tolist() == n.tolist() and not (sh.inlier_mask & ~real[:, perm]).any()
    assert (rot_err_deg(sh.R.numpy(), R) < 1.0).all()


def test_float64_inputs_get_float64_results_and_bad_arguments_are_refused():
    src, dst, *_ = make_problem(2, 100, 0.7, 0.001, seed=43)
    res = ransac_umeyama(src, dst, iters=50)  # ``iters``: the older name of the cap
    assert res.R.dtype == torch.float64 and res.t.dtype == torch.float64 and (res.iterations <= 50).all()
    with pytest.raises(ValueError, match="max_iterations"):
        ransac_umeyama(src, dst, max_iterations=0)
    with pytest.raises(ValueError, match="confidence"):
        ransac_umeyama(src, dst, confidence=0.0)
    with pytest.raises(ValueError, match="counts"):
        ransac_umeyama(src, dst, counts=torch.tensor([3]))
    with pytest.raises(ValueError, match="threads"):
        ransac_umeyama(src, dst, threads=0)


def test_threads_are_set_for_the_call_and_restored():
    before = torch.get_num_threads()
    free = free_cpu_threads()
    assert 1 <= free <= len(__import__("os").sched_getaffinity(0))
    with torch_threads(1) as n:
        assert n == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with torch_threads("auto") as n:
        assert 1 <= n and torch.get_num_threads() == n
    assert torch.get_num_threads() == before
    src, dst, *_ = make_problem(2, 100, 0.7, 0.001, seed=44)
    a = ransac_umeyama(src, dst, threads=1)
    b = ransac_umeyama(src, dst, threads="auto")
    assert torch.get_num_threads() == before
    torch.testing.assert_close(a.R, b.R)


# ---------------------------------------------------------------------------------------------- best view (§3.3.5)
def test_alignment_loss_is_mean_truncated_residual():
    src, dst, *_ = make_problem(5, 200, 0.5, 0.003, seed=13)
    res = ransac_umeyama(src, dst, iters=200, threshold=0.01)
    r = (dst - (src @ res.R.transpose(-1, -2) + res.t[:, None])).norm(dim=-1)
    expected = r.clamp_max(0.01).mean(-1)
    torch.testing.assert_close(res.alignment_loss(), expected, atol=1e-12, rtol=0)


def test_select_best_view_prefers_clean_view_and_ranks_invalid_last():
    # View 0: 30 % inliers with 4 mm noise; view 1: 80 % inliers, 1 mm; view 2: 3 perfect matches only (would
    # win on the mean inlier residual alone: the min_inliers rule ranks it last); view 3: 50 %, 2 mm.
    parts = [make_problem(1, 300, r, s, seed=14 + i) for i, (r, s) in enumerate([(0.3, 0.004), (0.8, 0.001),
                                                                                   (1.0, 0.0), (0.5, 0.002)])]
    src = torch.cat([p[0] for p in parts])
    dst = torch.cat([p[1] for p in parts])
    mask = torch.ones(4, 300, dtype=torch.bool)
    mask[2, 3:] = False
    res = ransac_umeyama(src, dst, mask, iters=300, threshold=0.01, min_inliers=10)
    assert res.valid.tolist() == [True, True, False, True]
    assert float(res.alignment_loss()[2]) < float(res.alignment_loss()[1])  # the trap is real
    best, sel = select_best_view(res)
    assert int(best) == 1
    torch.testing.assert_close(sel.R, res.R[1])
    assert float(sel.residual) == float(res.residual[1]) and sel.inlier_mask.shape == (300,)
    # (Q, K) batches: per query.
    res2 = ransac_umeyama(src.flip(0)[None].expand(2, 4, 300, 3).clone(), dst.flip(0)[None].expand(2, 4, 300, 3)
                          .clone(), mask.flip(0)[None].expand(2, 4, 300).clone(), iters=300, threshold=0.01,
                          min_inliers=10)
    best2, sel2 = select_best_view(res2)
    assert best2.tolist() == [2, 2] and sel2.R.shape == (2, 3, 3)
    # All views invalid: the least-bad one is still returned, flagged invalid.
    res3 = ransac_umeyama(src, dst, mask, iters=50, threshold=0.01, min_inliers=10_000)
    b3, sel3 = select_best_view(res3)
    assert not bool(sel3.valid) and int(b3) == int(res3.alignment_loss().argmin())


def test_cloud_fitness_ranks_the_true_pose_first_and_selects_by_it():
    from trainer.geometry.pose_result import cloud_fitness_loss, select_by_fitness

    rng = np.random.default_rng(5)
    model = _surface_points(400, rng)  # object frame
    R_gt = random_rotations(1, rng)[0]
    t_gt = np.array([0.02, -0.01, 0.7])
    scene_obj = model[model @ R_gt[2] < 0.01]  # roughly the camera-facing half is seen ...
    bg = np.column_stack([rng.uniform(-0.2, 0.2, (300, 2)), np.full(300, 0.76)])  # ... in front of a wall
    scene = np.concatenate([scene_obj @ R_gt.T + t_gt, bg])
    tilt = random_rotations(3, np.random.default_rng(6))
    Rs = np.stack([R_gt, tilt[0] @ R_gt, tilt[1] @ R_gt, R_gt])
    ts = np.stack([t_gt, t_gt, t_gt, t_gt + [0.0, 0.0, 0.03]])
    T = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    thr = 0.004
    valid_m, valid_s = torch.ones(400, dtype=torch.bool), torch.ones(len(scene), dtype=torch.bool)
    loss = cloud_fitness_loss(T(Rs), T(ts), T(model), valid_m, T(scene), valid_s, thr)
    assert loss.shape == (4,) and (loss >= 0).all() and (loss <= thr + 1e-9).all()
    assert int(loss.argmin()) == 0 and float(loss[0]) < 0.7 * float(loss[1:].min())
    # by hand for the true pose: the seen half at distance 0, the rest truncated or at its nearest scene point
    moved = model @ R_gt.T + t_gt
    d = np.linalg.norm(moved[:, None] - scene[None], axis=-1).min(1)
    assert float(loss[0]) == pytest.approx(np.minimum(d, thr).mean(), abs=1e-6)
    # no valid model or scene point: the threshold
    none = cloud_fitness_loss(T(Rs), T(ts), T(model), torch.zeros(400, dtype=torch.bool), T(scene), valid_s, thr)
    assert torch.allclose(none, torch.full((4,), thr, dtype=none.dtype))
    # the k-d tree (the CPU default) and the dense distances agree, batched, with masks, and on empty items
    rng2 = np.random.default_rng(9)
    Rb = torch.stack([T(Rs), T(Rs[::-1].copy())])  # (2, 4, 3, 3)
    tb = torch.stack([T(ts), T(ts + 0.002)])
    mvb = torch.tensor(rng2.random((2, 400)) > 0.3)
    svb = torch.tensor(rng2.random((2, len(scene))) > 0.2)
    svb[1] = False  # no scene point: the threshold
    args = (Rb, tb, T(model)[None].expand(2, 400, 3), mvb, T(scene)[None].expand(2, len(scene), 3), svb, thr)
    kd, dense = cloud_fitness_loss(*args, method="kdtree"), cloud_fitness_loss(*args, method="dense")
    assert kd.shape == dense.shape == (2, 4) and torch.allclose(kd, dense, rtol=0, atol=1e-15)
    assert torch.equal(kd[1], torch.full((4,), thr, dtype=kd.dtype))
    assert torch.allclose(cloud_fitness_loss(T(Rs), T(ts), T(model), valid_m, T(scene), valid_s, thr,
                                             method="dense"), loss, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="method"):
        cloud_fitness_loss(*args, method="octree")
    # selection among a query's views by this loss; an invalid view ranks last even with the best fitness
    res = PoseResult(R=T(Rs), t=T(ts), num_inliers=torch.full((4,), 50), num_valid=torch.full((4,), 100),
                     inlier_ratio=torch.full((4,), 0.5, dtype=torch.float64), residual=torch.full((4,), 0.001,
                                                                                                  dtype=torch.float64),
                     valid=torch.tensor([True, True, True, True]), inlier_mask=torch.ones(4, 100, dtype=torch.bool),
                     iterations=torch.full((4,), 10), threshold=thr)
    best, sel = select_by_fitness(res, T(model), valid_m, T(scene), valid_s, thr)
    assert int(best) == 0 and torch.equal(sel.R, T(R_gt))
    res.valid = torch.tensor([False, True, True, True])
    best, _ = select_by_fitness(res, T(model), valid_m, T(scene), valid_s, thr)
    assert int(best) == int(loss[1:].argmin()) + 1


# ----------------------------------------------------------------------------------------------------------- ICP
def _surface_points(n, rng, ext=(0.05, 0.03, 0.02)):
    """Points on the surface of a 10 x 6 x 4 cm box (area-weighted faces), object frame: edges and faces give
    point-to-point ICP a well-posed local problem."""
    ext = np.asarray(ext)
    area = np.array([ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[1]])
    p = rng.uniform(-1, 1, size=(n, 3))
    face = rng.choice(3, size=n, p=area / area.sum())
    p[np.arange(n), face] = rng.choice([-1.0, 1.0], size=n)
    return p * ext


def test_icp_improves_perturbed_pose():
    rng = np.random.default_rng(20)
    model = _surface_points(1500, rng)
    R = random_rotations(2, rng)
    t = np.array([[0.0, 0.0, 0.7], [0.05, -0.02, 0.9]])
    # The query sees a different sample of the surface (+ noise) and some background points far away.
    q_obj = _surface_points(700, rng)
    q_cam = np.einsum("kij,nj->kni", R, q_obj) + t[:, None] + rng.normal(scale=0.0005, size=(2, 700, 3))
    q_cam[:, :100] = t[:, None] + rng.uniform(0.2, 0.3, size=(2, 100, 3))
    # Perturb the pose by ~4 degrees and 6 mm.
    axis = rng.normal(size=(2, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.radians(4.0)
    Kx = np.array([[[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]] for a in axis])
    dR = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
    R0 = dR @ R
    t0 = t + [0.004, -0.003, 0.003]
    src = torch.tensor(model)[None].expand(2, -1, -1).contiguous()
    out = icp_point_to_point(src, torch.tensor(q_cam), torch.tensor(R0), torch.tensor(t0), iters=20, max_dist=0.02)
    e_r0, e_r1 = rot_err_deg(R0, R), rot_err_deg(out.R.numpy(), R)
    e_t0, e_t1 = np.linalg.norm(t0 - t, axis=1), np.linalg.norm(out.t.numpy() - t, axis=1)
    assert (e_r1 < 0.5 * e_r0).all() and (e_r1 < 1.0).all()
    assert (e_t1 < 0.5 * e_t0).all() and (e_t1 < 0.002).all()
    assert out.R.shape == (2, 3, 3) and out.num_pairs.shape == (2,)
    assert (out.num_pairs == 600).all()  # the 100 background points got no partner
    assert (out.rmse < 0.003).all()
    # Chunking does not change the answer.
    out2 = icp_point_to_point(src, torch.tensor(q_cam), torch.tensor(R0), torch.tensor(t0), iters=20,
                              max_dist=0.02, chunk=333)
    torch.testing.assert_close(out2.R, out.R, atol=1e-10, rtol=0)


def test_icp_after_ransac_pipeline_float32():
    rng = np.random.default_rng(21)
    model = _surface_points(1000, rng).astype(np.float32)
    R = random_rotations(1, rng)[0]
    t = np.array([0.02, 0.01, 0.6])
    q = (model[:600] @ R.T + t + rng.normal(scale=0.001, size=(600, 3))).astype(np.float32)
    src = torch.tensor(model[:600])
    dst = torch.tensor(q)
    bad = torch.rand(600, generator=torch.Generator().manual_seed(0)) < 0.4
    dst_c = torch.where(bad[:, None], dst[torch.randperm(600, generator=torch.Generator().manual_seed(1))], dst)
    res = ransac_umeyama(src, dst_c, iters=200, threshold=0.005)
    out = icp_point_to_point(torch.tensor(model), dst, res.R, res.t, iters=20, max_dist=0.005)
    assert out.R.dtype == torch.float32
    assert rot_err_deg(out.R.numpy(), R) < 1.0 and np.linalg.norm(out.t.numpy() - t) < 0.002


# -------------------------------------------------------------------------------------------------------- device
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_ransac_cuda_matches_cpu():
    src, dst, R, t, _ = make_problem(8, 300, 0.5, 0.002, seed=22)
    cpu = ransac_umeyama(src, dst, iters=200, threshold=0.01, generator=torch.Generator().manual_seed(4))
    gpu = ransac_umeyama(src.cuda(), dst.cuda(), iters=200, threshold=0.01, generator=torch.Generator().manual_seed(4))
    assert gpu.R.device.type == "cuda"
    torch.testing.assert_close(gpu.R.cpu(), cpu.R, atol=1e-8, rtol=0)
    assert torch.equal(gpu.inlier_mask.cpu(), cpu.inlier_mask)
