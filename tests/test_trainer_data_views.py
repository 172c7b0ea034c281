"""Crop, resample and back-projection conventions of ``trainer.data.views`` (hand values, references, round trips)."""

import numpy as np
import pytest

from generator.core.conventions import backproject_depth, project_points
from trainer.data.views import CropBox, EpisodeError, backproject_pixels, crop_view, relaxed_box, sample_points

K_SKEW = np.array([[120.0, 0.7, 63.2], [0.0, 118.0, 47.9], [0.0, 0.0, 1.0]])


def _frame(H=48, W=64, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.4, 0.9, size=(H, W)).astype(np.float32)
    depth[:3] = 0.0  # a strip without surface
    inst = np.zeros((H, W), np.uint16)
    inst[10:30, 20:40] = 3
    return {
        "rgb": rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8),
        "depth": depth,
        "instance": inst,
        "uv": rng.random((H, W, 2)).astype(np.float32),
        "normal": rng.normal(size=(H, W, 3)).astype(np.float32),
    }


def test_backproject_pixels_matches_conventions():
    img = _frame()
    ref = backproject_depth(img["depth"], K_SKEW)
    v, u = np.meshgrid(np.arange(48), np.arange(64), indexing="ij")
    np.testing.assert_allclose(backproject_pixels(img["depth"], K_SKEW, v, u), ref, atol=1e-12)


def test_crop_K_is_the_exact_affine_map_of_the_crop_grid():
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-0.1, 0.1, 50), rng.uniform(-0.1, 0.1, 50), rng.uniform(0.4, 1.0, 50)])
    box = CropBox(left=12.3, top=-4.6, side=37.5)
    S = 64
    a, bu, bv = box.affine(S)
    uv = project_points(K_SKEW, p)
    expected = np.column_stack([(uv[:, 0] - bu) / a, (uv[:, 1] - bv) / a])  # crop (column, row) coordinates
    np.testing.assert_allclose(project_points(box.crop_K(K_SKEW, S), p), expected, atol=1e-9)
    # Hand value: output pixel 0's centre sits half an output pixel inside the box edge.
    assert bu == pytest.approx(12.3 + 0.5 * 37.5 / 64)


def test_identity_crop_reproduces_the_image():
    img = _frame(H=32, W=32)
    box = CropBox(-0.5, -0.5, 32.0)  # the whole image: edges at -0.5 .. W - 0.5
    c = crop_view(img, K_SKEW, 3, box, 32)
    np.testing.assert_array_equal(c.rgb, img["rgb"])
    np.testing.assert_array_equal(c.depth, img["depth"])
    np.testing.assert_array_equal(c.mask, (img["instance"] == 3) & (img["depth"] > 0))
    np.testing.assert_array_equal(c.uv, img["uv"])
    np.testing.assert_allclose(c.K, K_SKEW, atol=1e-12)
    np.testing.assert_allclose(c.points, backproject_depth(img["depth"], K_SKEW), atol=1e-12)
    assert c.unique.all()


@pytest.mark.parametrize("box,S", [(CropBox(15.2, 8.9, 23.0), 64), (CropBox(-10.0, 30.0, 40.0), 32),
                                   (CropBox(3.0, 2.0, 90.0), 40)])
def test_nearest_neighbour_resampling_and_points(box, S):
    img = _frame()
    H, W = img["depth"].shape
    c = crop_view(img, K_SKEW, 3, box, S, depth_max_m=0.85)
    a, bu, bv = box.affine(S)
    full = backproject_depth(img["depth"], K_SKEW)
    for r in range(0, S, 5):
        for col in range(0, S, 3):
            u, v = a * col + bu, a * r + bv
            su, sv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
            if not (0 <= su < W and 0 <= sv < H):
                assert c.depth[r, col] == 0 and not c.mask[r, col] and (c.rgb[r, col] == 0).all()
                continue
            d = img["depth"][sv, su]
            d = d if 0 < d <= 0.85 else 0.0
            assert c.depth[r, col] == d
            assert c.mask[r, col] == (img["instance"][sv, su] == 3 and d > 0)
            np.testing.assert_array_equal(c.uv[r, col], img["uv"][sv, su])
            if d > 0:  # the exact back-projection of the source pixel, with the original K
                np.testing.assert_allclose(c.points[r, col], full[sv, su], atol=1e-12)
                # K_crop projects it to within half a source pixel of the crop pixel centre
                proj = project_points(c.K, c.points[r, col][None])[0]
                assert np.all(np.abs(proj - [col, r]) <= 0.5 / a + 1e-9)


def test_upsampling_keeps_one_crop_pixel_per_source_pixel():
    img = _frame()
    box = CropBox(19.5, 9.5, 16.0)  # 16 source pixels -> 64 crop pixels (x4)
    c = crop_view(img, K_SKEW, 3, box, 64)
    assert c.unique.sum() == 16 * 16
    pts = c.points[c.unique & (c.depth > 0)]
    assert len(np.unique(pts, axis=0)) == len(pts)


def test_relaxed_box():
    b = relaxed_box(np.array([10, 20, 30, 10]), 1.5)
    # centre of pixels 10..39 is 24.5, of rows 20..29 is 24.5; side 45
    assert b.side == 45.0 and b.left == pytest.approx(24.5 - 22.5) and b.top == pytest.approx(24.5 - 22.5)
    rng = np.random.default_rng(0)
    for _ in range(50):
        j = relaxed_box(np.array([10, 20, 30, 10]), 1.5, jitter=0.1, rng=rng)
        assert 45 * 0.9 - 1e-9 <= j.side <= 45 * 1.1 + 1e-9
        assert abs(j.left + j.side / 2 - 24.5) <= 0.1 * 45 + 1e-9
    with pytest.raises(EpisodeError):
        relaxed_box(np.array([-1, -1, 0, 0]), 1.2)


def test_sample_points():
    rng = np.random.default_rng(0)
    cand = np.zeros((8, 8), bool)
    cand[2:6, 1:7] = True  # 24 candidates
    pix, valid = sample_points(cand, 10, rng)
    assert len(set(pix.tolist())) == 10 and valid.all() and cand.reshape(-1)[pix].all()
    pix, valid = sample_points(cand, 40, rng)
    assert valid.sum() == 24 and set(pix[valid].tolist()) == set(np.flatnonzero(cand).tolist())
    assert cand.reshape(-1)[pix].all()  # padding repeats valid pixels
    with pytest.raises(EpisodeError):
        sample_points(np.zeros((4, 4), bool), 5, rng)
