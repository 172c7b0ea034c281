"""Pose metrics (``trainer.eval.metrics``) and baselines (``trainer.eval.baselines``): hand-computed values, brute-force
references, the PoseCNN/FFB6D AUC on lists computed by hand. numpy/scipy only (Open3D test skipped without it)."""

import numpy as np
import pytest

from trainer.eval.baselines import fpfh_ransac_registration, tp_ub
from trainer.eval.metrics import (
    PoseErrorRecord,
    add,
    add_01d_recall,
    add_or_adds,
    adds,
    auc_accuracy_threshold,
    auc_exact,
    format_table,
    per_object_table,
    rotation_error_deg,
    translation_error,
)


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ---------------------------------------------------------------------------------------------------- ADD / ADD-S
def test_add_hand_values():
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    I, z = np.eye(3), np.zeros(3)
    assert add(I, [0.01, 0, 0], I, z, pts) == pytest.approx(0.01)  # a pure 1 cm shift moves every point 1 cm
    # 90 degrees about z: (0,0,0) stays, (0.1,0,0) -> (0,0.1,0) moves 0.1*sqrt(2), (0,0.1,0) -> (-0.1,0,0) too.
    assert add(rot_z(90), z, I, z, pts) == pytest.approx(2 * 0.1 * np.sqrt(2) / 3)
    assert add(I, z, I, z, pts) == 0.0


def test_adds_zero_under_symmetry_and_equals_add_for_a_shift_of_one_point():
    # A square of 4 points is symmetric under 90 degrees about z: ADD-S = 0, ADD > 0.
    sq = np.array([[0.05, 0, 0], [0, 0.05, 0], [-0.05, 0, 0], [0, -0.05, 0]])
    I, z = np.eye(3), np.zeros(3)
    assert adds(rot_z(90), z, I, z, sq) == pytest.approx(0.0, abs=1e-15)
    assert add(rot_z(90), z, I, z, sq) == pytest.approx(0.05 * np.sqrt(2))
    assert add_or_adds(rot_z(90), z, I, z, sq, symmetric=True) == pytest.approx(0.0, abs=1e-15)
    assert add_or_adds(rot_z(90), z, I, z, sq, symmetric=False) == pytest.approx(0.05 * np.sqrt(2))
    # One point: the closest point is the point itself, ADD-S = ADD = the shift.
    one = np.array([[0.01, 0.02, 0.03]])
    assert adds(I, [0.0, 0.003, 0.004], I, z, one) == pytest.approx(0.005)


def test_adds_matches_brute_force_distance_matrix():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, size=(400, 3))
    for _ in range(3):
        Rp, Rg = random_rotation(rng), random_rotation(rng)
        tp, tg = rng.normal(scale=0.02, size=3), rng.normal(scale=0.02, size=3)
        p_pred = pts @ Rp.T + tp
        p_gt = pts @ Rg.T + tg
        D = np.linalg.norm(p_gt[:, None, :] - p_pred[None, :, :], axis=-1)  # (gt, pred) full distance matrix
        assert adds(Rp, tp, Rg, tg, pts) == pytest.approx(D.min(axis=1).mean(), rel=1e-12)
        assert add(Rp, tp, Rg, tg, pts) == pytest.approx(np.diag(D).mean(), rel=1e-12)
        assert adds(Rp, tp, Rg, tg, pts) <= add(Rp, tp, Rg, tg, pts) + 1e-15


def test_rotation_and_translation_errors():
    assert rotation_error_deg(rot_z(30), np.eye(3)) == pytest.approx(30.0)
    np.testing.assert_allclose(rotation_error_deg(np.stack([rot_z(10), rot_z(-170)]), np.eye(3)), [10.0, 170.0])
    assert translation_error([0.003, 0.004, 0], [0, 0, 0]) == pytest.approx(0.005)


# ------------------------------------------------------------------------------------------------------------ AUC
def voc_auc_reference(errors, max_threshold=0.1):
    """Loop transcription of PoseCNN's YCB_Video_toolbox VOCap (the MATLAB steps, 1-based -> 0-based)."""
    D = [np.inf if e > max_threshold else float(e) for e in errors]
    d = sorted(D)
    n = len(d)
    accuracy = [(j + 1) / n for j in range(n)]
    rec = [x for x in d if np.isfinite(x)]
    prec = [a for x, a in zip(d, accuracy, strict=True) if np.isfinite(x)]
    if not rec:
        return 0.0
    mrec = [0.0] + rec + [max_threshold]
    mpre = [0.0] + prec + [prec[-1]]
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    ap = 0.0
    for i in range(1, len(mrec)):
        if mrec[i] != mrec[i - 1]:
            ap += (mrec[i] - mrec[i - 1]) * mpre[i]
    return ap / max_threshold * 100


def test_auc_hand_computed_short_list():
    errors = [0.02, 0.05, 0.2, 0.01]
    # PoseCNN/FFB6D VOCap, n = 4:  0.2 > 0.1 -> inf;  sorted finite d = [0.01, 0.02, 0.05] with accuracy
    # j/n = [0.25, 0.50, 0.75];  mrec = [0, 0.01, 0.02, 0.05, 0.1],  mpre = [0, 0.25, 0.50, 0.75, 0.75];
    # area = 0.01*0.25 + 0.01*0.50 + 0.03*0.75 + 0.05*0.75 = 0.0025 + 0.005 + 0.0225 + 0.0375 = 0.0675;
    # * 10 (= / 0.1) = 0.675  ->  67.5 %.
    assert auc_accuracy_threshold(errors) == pytest.approx(67.5, abs=1e-12)
    assert voc_auc_reference(errors) == pytest.approx(67.5, abs=1e-12)
    # Exact area under acc(tau) = #{e < tau}/n:  mean(max(0, 1 - e/0.1)) = (0.8 + 0.5 + 0 + 0.9) / 4 = 0.55 -> 55 %.
    assert auc_exact(errors) == pytest.approx(55.0, abs=1e-12)
    # The gap is d_max / (n * 0.1) = 0.05 / 0.4 = 12.5 points.
    assert auc_accuracy_threshold(errors) - auc_exact(errors) == pytest.approx(12.5, abs=1e-12)


def test_auc_hand_computed_ties_and_edges():
    # Ties: d = [0.03, 0.03, 0.06], acc = [1/3, 2/3, 1]; mrec = [0, .03, .03, .06, .1] changes at i = 1, 3, 4:
    # 0.03 * 1/3 + 0.03 * 1 + 0.04 * 1 = 0.08 -> 80 %.  Exact: (0.7 + 0.7 + 0.4) / 3 = 0.6 -> 60 %; gap 0.06/0.3 = 20.
    assert auc_accuracy_threshold([0.03, 0.06, 0.03]) == pytest.approx(80.0, abs=1e-12)
    assert auc_exact([0.03, 0.06, 0.03]) == pytest.approx(60.0, abs=1e-12)
    assert auc_accuracy_threshold([]) == 0.0 and auc_exact([]) == 0.0
    assert auc_accuracy_threshold([0.2, np.inf, 0.11]) == 0.0
    assert auc_accuracy_threshold([0.0, 0.0]) == pytest.approx(100.0)  # perfect poses
    assert auc_accuracy_threshold([0.1]) == pytest.approx(100.0)  # error == threshold is kept (only > is inf)
    assert auc_exact([0.1]) == 0.0
    assert auc_accuracy_threshold([np.nan, 0.05]) == pytest.approx(auc_accuracy_threshold([np.inf, 0.05]))
    # Generalised end point: with max_threshold = 0.02, 0.01 -> (0.01 * 1 + 0.01 * 1) / 0.02 = 100 %.
    assert auc_accuracy_threshold([0.01], max_threshold=0.02) == pytest.approx(100.0)


def test_auc_matches_reference_and_exact_integral_on_random_lists():
    rng = np.random.default_rng(1)
    for trial in range(20):
        n = int(rng.integers(1, 60))
        e = rng.exponential(0.04, size=n)
        if trial % 3 == 0:
            e = np.round(e, 2)  # ties
        assert auc_accuracy_threshold(e) == pytest.approx(voc_auc_reference(e), abs=1e-9)
        # Exact variant vs a fine numerical integral of the empirical curve (midpoint rule, strict <).
        tau = (np.arange(20000) + 0.5) / 20000 * 0.1
        acc = (e[None, :] < tau[:, None]).mean(axis=1)
        assert auc_exact(e) == pytest.approx(100 * acc.mean(), abs=0.02)
        kept = e[e <= 0.1]
        gap = 100 * kept.max() / (n * 0.1) if kept.size else 0.0
        assert auc_accuracy_threshold(e) - auc_exact(e) == pytest.approx(gap, abs=1e-9)


def test_add_01d_recall():
    # diameter 0.2 m -> 2 cm threshold: 0.019 and 0.0 pass, 0.021 and 0.05 fail -> 2/4.
    assert add_01d_recall([0.019, 0.021, 0.05, 0.0], 0.2) == pytest.approx(0.5)
    assert add_01d_recall([0.1, 0.0999], 1.0) == pytest.approx(0.5)  # strict "<" (0.1 * 1.0 is exact)
    assert add_01d_recall([0.019, 0.021], [0.1, 0.3]) == pytest.approx(0.5)  # per-sample diameters
    assert add_01d_recall([], 0.1) == 0.0


def test_per_object_table_rows_and_mean():
    recs = [
        # object 1 (not symmetric): ADD [0.01, 0.2], ADD-S [0.005, 0.05]
        PoseErrorRecord(1, add=0.01, adds=0.005, diameter=0.2),
        PoseErrorRecord(1, add=0.2, adds=0.05, diameter=0.2),
        # object 2 (symmetric): ADD-S [0.004] drives both AUC columns and ADD-0.1d
        {"obj_id": 2, "add": 0.3, "adds": 0.004, "diameter": 0.1, "symmetric": True},
    ]
    rows = per_object_table(recs)
    assert [r["obj_id"] for r in rows] == [1, 2, "mean"]
    r1, r2, mean = rows
    # Object 1 ADD-S AUC: d = [0.005, 0.05], acc [0.5, 1]: 0.005*0.5 + 0.045*1 + 0.05*1 = 0.0975 -> 97.5 %.
    assert r1["adds_auc"] == pytest.approx(97.5)
    # Object 1 ADD(S) = ADD: [0.01, inf], acc [0.5]: 0.01*0.5 + 0.09*0.5 = 0.05 -> 50 %.
    assert r1["add_s_auc"] == pytest.approx(50.0) and r1["add_auc"] == pytest.approx(50.0)
    assert r1["add_01d"] == pytest.approx(50.0) and r1["add_s_01d"] == pytest.approx(50.0)  # 0.01 < 0.02, 0.2 fails
    # Object 2 (symmetric): ADD-S [0.004]: 0.004*1 + 0.096*1 = 0.1 -> 100 % for ADD-S and ADD(S) AUC, 0.004 < 0.01 ->
    # ADD(S)-0.1d 100 %; its plain ADD 0.3 is beyond 10 cm and 0.1 d: ADD AUC and ADD-0.1d are 0.
    assert r2["adds_auc"] == pytest.approx(100.0) and r2["add_s_auc"] == pytest.approx(100.0)
    assert r2["add_auc"] == 0.0 and r2["add_01d"] == 0.0
    assert r2["add_s_01d"] == pytest.approx(100.0) and r2["symmetric"] is True
    assert mean["n"] == 3
    assert mean["adds_auc"] == pytest.approx(98.75) and mean["add_s_auc"] == pytest.approx(75.0)
    assert mean["add_auc"] == pytest.approx(25.0)
    assert mean["add_01d"] == pytest.approx(25.0) and mean["add_s_01d"] == pytest.approx(75.0)
    text = format_table(rows)
    assert "| object | n | ADD-S AUC | ADD AUC | ADD(S) AUC | ADD-0.1d | ADD(S)-0.1d |" in text
    assert "| 2* | 1 | 100.00 | 0.00 | 100.00 | 0.00 | 100.00 |" in text and "| mean | 3 |" in text


def test_metric_columns_on_hand_made_poses_of_a_rotated_symmetric_object():
    # A cylinder (radius 4 cm, height 10 cm), densely sampled on its surface; the predictions are the ground truth
    # turned about the symmetry axis by 60-180 degrees: the same surface, different points.
    rng = np.random.default_rng(5)
    n = 20000
    phi, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(-0.05, 0.05, n)
    cyl = np.stack([0.04 * np.cos(phi), 0.04 * np.sin(phi), z], axis=1)
    dia = float(np.hypot(0.08, 0.10))
    R_gt, t_gt = random_rotation(rng), np.array([0.0, 0.0, 0.7])
    recs = []
    for deg in (60.0, 90.0, 120.0, 180.0):
        R = R_gt @ rot_z(deg)  # rotation about the object's own z (its axis)
        e_add, e_adds = add(R, t_gt, R_gt, t_gt, cyl), adds(R, t_gt, R_gt, t_gt, cyl)
        assert e_add >= 0.039 and e_adds < 0.001  # plain ADD is large (the chord 2 r sin(deg / 2)), ADD-S ~0
        recs.append({"obj_id": 10, "add": e_add, "adds": e_adds, "diameter": dia, "symmetric": True})
    row = per_object_table(recs)[0]
    assert row["adds_auc"] > 99.0 and row["add_s_auc"] > 99.0 and row["add_s_01d"] == 100.0  # symmetric-aware
    assert row["add_auc"] < row["adds_auc"] - 35 and row["add_01d"] == 0.0  # plain ADD: like 024 bowl in Table 2
    # The same errors for an object not marked symmetric: the ADD(S) columns become the plain ADD ones.
    plain = per_object_table([{**r, "symmetric": False} for r in recs])[0]
    assert plain["add_s_auc"] == plain["add_auc"] == row["add_auc"] and plain["add_s_01d"] == 0.0
    assert plain["adds_auc"] == row["adds_auc"]


# ---------------------------------------------------------------------------------------------------- baselines
def test_tp_ub_picks_closest_rotation_and_centroid_shift():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.05, 0.05, size=(500, 3))
    support_R = np.stack([random_rotation(rng) for _ in range(6)])
    visible = pts[pts[:, 0] > 0]  # the part a support view sees, object frame
    centroids = np.tile(visible.mean(0), (6, 1))
    # Query: the rotation of view 4 (+ a 3 degree tweak), seeing the same part of the object.
    R_q = rot_z(3.0) @ support_R[4]
    t_q = np.array([0.1, -0.05, 0.8])
    q_cam = visible @ R_q.T + t_q
    m = tp_ub(support_R, centroids, R_q, q_cam)
    assert m.index == 4 and m.angle_deg == pytest.approx(3.0, abs=1e-6)
    np.testing.assert_allclose(m.R, support_R[4])
    # t = mean(q_cam) - R_4 c = t_q + (R_q - R_4) c: off only by the rotation error acting on the centroid.
    np.testing.assert_allclose(m.t, q_cam.mean(0) - support_R[4] @ centroids[4], atol=1e-12)
    assert np.linalg.norm(m.t - t_q) <= np.radians(3.0) * np.linalg.norm(centroids[4]) + 1e-9
    # Exact when the query's rotation is a template's; the mask drops padding / background points.
    q_pad = np.concatenate([visible @ support_R[1].T + t_q, np.full((7, 3), 9.0)])
    mask = np.arange(len(q_pad)) < len(visible)
    m1 = tp_ub(support_R, centroids, support_R[1], q_pad, mask)
    assert m1.index == 1 and m1.angle_deg == pytest.approx(0.0, abs=1e-5)
    np.testing.assert_allclose(m1.t, t_q, atol=1e-12)
    with pytest.raises(ValueError):
        tp_ub(support_R, centroids[:3], R_q, q_cam)


def test_fpfh_ransac_registration_recovers_pose():
    pytest.importorskip("open3d")
    rng = np.random.default_rng(3)
    # An asymmetric object: a 10 x 6 x 4 cm box with a 4 x 2 x 2 cm block on one corner, surface-sampled.
    def box(n, c, e):
        area = np.array([e[1] * e[2], e[0] * e[2], e[0] * e[1]])
        p = rng.uniform(-1, 1, size=(n, 3))
        f = rng.choice(3, size=n, p=area / area.sum())
        p[np.arange(n), f] = rng.choice([-1.0, 1.0], size=n)
        return p * e + c
    model = np.concatenate([box(4000, [0, 0, 0], [0.05, 0.03, 0.02]),
                            box(1000, [0.03, 0.02, 0.03], [0.02, 0.01, 0.01])])
    R = random_rotation(rng)
    t = np.array([0.02, -0.01, 0.7])
    query = model[rng.permutation(len(model))[:3000]] @ R.T + t + rng.normal(scale=0.0003, size=(3000, 3))
    res = fpfh_ransac_registration(model, query, voxel_size=0.004, seed=0, icp=True)
    assert rotation_error_deg(res.R, R) < 3.0
    assert np.linalg.norm(res.t - t) < 0.005
    assert 0.0 < res.fitness <= 1.0
