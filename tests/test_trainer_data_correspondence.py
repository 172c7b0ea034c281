"""Mutual-nearest-neighbour ground truth and the assignment NLL (``trainer.geometry.correspondence``)."""

import numpy as np
import pytest

from trainer.geometry.correspondence import assignment_nll, matches_to_pairs, mutual_nearest_matches, unmatched_masks


def _brute_force(ps, pq, thr, vs, vq):
    D = np.linalg.norm(ps[:, None] - pq[None], axis=-1)
    D[~vs] = np.inf
    D[:, ~vq] = np.inf
    s2q = np.full(len(ps), -1)
    for i in range(len(ps)):
        if not vs[i]:
            continue
        j = int(np.argmin(D[i]))
        if np.isfinite(D[i, j]) and int(np.argmin(D[:, j])) == i and D[i, j] <= thr:
            s2q[i] = j
    return s2q


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_equal_brute_force(seed):
    rng = np.random.default_rng(seed)
    ps = rng.uniform(-0.05, 0.05, size=(120, 3))
    pq = np.concatenate([ps[:70] + rng.normal(scale=0.001, size=(70, 3)), rng.uniform(0.2, 0.3, size=(40, 3))])
    vs = rng.random(120) > 0.1
    vq = rng.random(110) > 0.1
    s2q, q2s = mutual_nearest_matches(ps, pq, 0.004, valid_support=vs, valid_query=vq)
    np.testing.assert_array_equal(s2q, _brute_force(ps, pq, 0.004, vs, vq))
    m = s2q >= 0
    np.testing.assert_array_equal(q2s[s2q[m]], np.flatnonzero(m))  # consistent both ways
    assert (q2s >= 0).sum() == m.sum()
    assert np.all(q2s[70:] == -1)  # far points go to the dustbin
    pairs = matches_to_pairs(s2q)
    assert pairs.shape == (m.sum(), 2)
    assert np.all(np.linalg.norm(ps[pairs[:, 0]] - pq[pairs[:, 1]], axis=1) <= 0.004)
    us, uq = unmatched_masks(s2q, q2s)
    assert us.sum() + m.sum() == 120 and uq.sum() + m.sum() == 110


def test_empty_and_all_invalid():
    s2q, q2s = mutual_nearest_matches(np.zeros((3, 3)), np.zeros((0, 3)), 0.1)
    assert (s2q == -1).all() and q2s.shape == (0,)
    s2q, q2s = mutual_nearest_matches(np.zeros((3, 3)), np.zeros((2, 3)), 0.1, valid_query=np.zeros(2, bool))
    assert (s2q == -1).all() and (q2s == -1).all()


@pytest.mark.torch
def test_assignment_nll_hand_value():
    torch = pytest.importorskip("torch")
    # N_s = 2, N_q = 3: support 0 <-> query 1, support 1 unmatched, queries 0 and 2 unmatched.
    P = torch.full((3, 4), 0.05)
    P[0, 1] = 0.8
    P[1, 3] = 0.6
    P[2, 0] = 0.7
    P[2, 2] = 0.5
    logP = P.log()
    s2q = torch.tensor([1, -1])
    q2s = torch.tensor([-1, 0, -1])
    expected = -(np.log(0.8) + np.log(0.6) + np.log(0.7) + np.log(0.5)) / 4
    assert float(assignment_nll(logP, s2q, q2s)) == pytest.approx(expected, rel=1e-6)
    # Batched, with padding left out: query 2 invalid drops its dustbin term.
    out = assignment_nll(logP.expand(2, 3, 4), s2q.expand(2, 2), q2s.expand(2, 3),
                         valid_query=torch.tensor([[True, True, True], [True, True, False]]))
    assert out.shape == (2,)
    assert float(out[1]) == pytest.approx(-(np.log(0.8) + np.log(0.6) + np.log(0.7)) / 3, rel=1e-6)
    # Gradient flows only into the entries of the ground truth.
    logP = logP.clone().requires_grad_(True)
    assignment_nll(logP, s2q, q2s).backward()
    nz = {tuple(i) for i in torch.nonzero(logP.grad).tolist()}
    assert nz == {(0, 1), (1, 3), (2, 0), (2, 2)}
    with pytest.raises(ValueError):
        assignment_nll(torch.zeros(3, 3), s2q, q2s)


def test_views_variant_equals_per_view_matching():
    from trainer.geometry.correspondence import mutual_nearest_matches_views

    rng = np.random.default_rng(5)
    pq = rng.uniform(-0.05, 0.05, size=(90, 3))
    ps = pq[rng.permutation(90)[:60]][None] + rng.normal(scale=0.002, size=(3, 60, 3))
    vs = rng.random((3, 60)) > 0.2
    vq = rng.random(90) > 0.2
    s2q, q2s = mutual_nearest_matches_views(ps, pq, 0.003, valid_supports=vs, valid_query=vq)
    assert s2q.shape == (3, 60) and q2s.shape == (3, 90)
    for v in range(3):
        a, b = mutual_nearest_matches(ps[v], pq, 0.003, valid_support=vs[v], valid_query=vq)
        np.testing.assert_array_equal(s2q[v], a)
        np.testing.assert_array_equal(q2s[v], b)
