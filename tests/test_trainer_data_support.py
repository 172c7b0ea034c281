"""Farthest rotation sampling of support views (FS6D §4): the greedy max-min property and q = -q invariance."""

import numpy as np
import pytest

from generator.core.conventions import make_T, matrix_to_quat, quat_distance, quat_to_matrix
from trainer.data.support import farthest_rotation_sampling, select_support_views


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _D(q1, q2):
    """Independent reference of FS6D's distance, written out: min(||q1 - q2||, ||q1 + q2||)."""
    return min(np.sqrt(np.sum((q1 - q2) ** 2)), np.sqrt(np.sum((q1 + q2) ** 2)))


def test_distance_is_sign_invariant():
    rng = np.random.default_rng(0)
    a, b = _random_quats(rng, 50), _random_quats(rng, 50)
    d = quat_distance(a, b)
    np.testing.assert_allclose(quat_distance(-a, b), d)
    np.testing.assert_allclose(quat_distance(a, -b), d)
    np.testing.assert_allclose(quat_distance(a, -a), 0.0, atol=1e-12)
    np.testing.assert_allclose(d, [_D(x, y) for x, y in zip(a, b, strict=True)])
    assert np.all(d <= np.sqrt(2) + 1e-12)  # the farthest two rotations can be in this metric


@pytest.mark.parametrize("M,k", [(1, 1), (5, 3), (40, 16), (200, 16)])
def test_greedy_max_min_property(M, k):
    rng = np.random.default_rng(M)
    q = _random_quats(rng, M)
    idx = farthest_rotation_sampling(q, k, np.random.default_rng(1))
    assert len(idx) == min(k, M) and len(set(idx.tolist())) == len(idx)
    for step in range(1, len(idx)):
        chosen = idx[:step]
        rest = [i for i in range(M) if i not in set(chosen.tolist())]
        # min distance of each remaining candidate to the chosen set (brute force)
        score = {i: min(_D(q[i], q[j]) for j in chosen) for i in rest}
        best = max(score.values())
        assert score[int(idx[step])] == pytest.approx(best, abs=1e-12), f"step {step} did not pick the farthest"


def test_sign_flips_do_not_change_the_selection():
    rng = np.random.default_rng(3)
    q = _random_quats(rng, 80)
    flip = rng.random(80) < 0.5
    q2 = np.where(flip[:, None], -q, q)
    a = farthest_rotation_sampling(q, 12, np.random.default_rng(7))
    b = farthest_rotation_sampling(q2, 12, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)


def test_start_is_random_and_seeded():
    q = _random_quats(np.random.default_rng(0), 60)
    a = farthest_rotation_sampling(q, 8, np.random.default_rng(5))
    b = farthest_rotation_sampling(q, 8, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    starts = {int(farthest_rotation_sampling(q, 1, np.random.default_rng(s))[0]) for s in range(20)}
    assert len(starts) > 5
    assert farthest_rotation_sampling(q, 4, np.random.default_rng(0), start=17)[0] == 17


def test_farthest_sampling_covers_rotations_better_than_random():
    rng = np.random.default_rng(11)
    q = _random_quats(rng, 300)

    def min_pairwise(ix):
        return min(_D(q[i], q[j]) for a, i in enumerate(ix) for j in ix[a + 1:])

    frs = min_pairwise(farthest_rotation_sampling(q, 16, rng).tolist())
    rand = [min_pairwise(rng.choice(300, 16, replace=False).tolist()) for _ in range(20)]
    assert frs > np.max(rand)


def test_select_support_views_from_poses():
    rng = np.random.default_rng(2)
    q = _random_quats(rng, 30)
    T = make_T(quat_to_matrix(q), rng.normal(size=(30, 3)))
    np.testing.assert_allclose(quat_distance(matrix_to_quat(T[:, :3, :3]), q), 0.0, atol=1e-9)
    idx = select_support_views(T, 16, np.random.default_rng(4))
    np.testing.assert_array_equal(idx, farthest_rotation_sampling(q, 16, np.random.default_rng(4)))
    # Fewer candidates than k: all of them, then cycling in the chosen order, so the batch keeps k views.
    few = select_support_views(T[:3], 7, np.random.default_rng(0))
    assert len(few) == 7 and set(few.tolist()) == {0, 1, 2}
    np.testing.assert_array_equal(few[3:6], few[:3])
    with pytest.raises(ValueError):
        select_support_views(T[:0], 4, np.random.default_rng(0))
