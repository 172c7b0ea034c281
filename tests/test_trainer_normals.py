"""Normals estimated from depth (``trainer.geometry.normals``) against analytic geometry, and where the crops use
them (``trainer.data.views.ViewCrop.normals_at``)."""

import numpy as np

from generator.core.conventions import backproject_pixels
from trainer.data.views import CropBox, crop_view
from trainer.geometry.normals import estimate_normals_at

K = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
H, W = 96, 128
V, U = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
RAYS = np.stack([(U - K[0, 2]) / K[0, 0], (V - K[1, 2]) / K[1, 1], np.ones((H, W))], axis=-1)  # depth-1 rays


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _sphere(centre=(0.02, -0.01, 0.6), r=0.1, background=1.0):
    """Depth of a sphere in front of a fronto-parallel wall, its mask and its true (outward) normals."""
    c = np.asarray(centre)
    dirs = RAYS / np.linalg.norm(RAYS, axis=-1, keepdims=True)
    b = dirs @ c
    disc = b * b - (c @ c - r * r)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.maximum(disc, 0.0)), np.nan)
    pts = dirs * t[..., None]
    depth = np.where(hit, pts[..., 2], background).astype(np.float32)
    return depth, hit, (pts - c) / r


def test_plane_normals_are_exact_and_face_the_camera():
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    depth = (n @ np.array([0.0, 0.0, 0.8])) / (RAYS @ n)  # the plane n . p = n . (0, 0, 0.8)
    est = estimate_normals_at(depth.astype(np.float32), K, V.ravel(), U.ravel())
    assert _angle_deg(est, n).max() < 0.01  # every pixel, the image borders (one-sided differences) included
    p = backproject_pixels(depth.ravel(), K, V.ravel(), U.ravel())
    assert ((est * p).sum(-1) < 0).all()


def test_sphere_normals_follow_the_surface_and_stop_at_the_silhouette():
    depth, hit, true = _sphere()
    est = estimate_normals_at(depth, K, V.ravel(), U.ravel()).reshape(H, W, 3)
    err = _angle_deg(est[hit], true[hit])
    assert np.median(err) < 0.5 and np.percentile(err, 90) < 5.0
    # The wall next to the silhouette keeps the wall's normal (the step to the sphere is another surface).
    wall = ~hit
    assert _angle_deg(est[wall], np.array([0.0, 0.0, -1.0])).max() < 0.01


def test_no_depth_no_normal():
    depth, hit, _ = _sphere(background=0.0)  # nothing behind the sphere
    est = estimate_normals_at(depth, K, V.ravel(), U.ravel()).reshape(H, W, 3)
    assert (est[~hit] == 0).all()
    lone = np.zeros((H, W), np.float32)
    lone[10, 10] = 0.5  # a pixel with no neighbour: no tangent, no normal
    assert (estimate_normals_at(lone, K, np.array([10]), np.array([10])) == 0).all()


def test_crops_estimate_normals_without_a_normal_pass_and_prefer_the_pass():
    depth, hit, true = _sphere()
    inst = np.where(hit, 1, 0).astype(np.uint16)
    images = {"rgb": np.zeros((H, W, 3), np.uint8), "depth": depth, "instance": inst}
    box = CropBox(30.0, 15.0, 64.0)
    crop = crop_view(images, K, 1, box, 48)
    pix = np.flatnonzero(crop.mask.reshape(-1))
    n = crop.normals_at(pix)
    sv, su = crop.src_v.reshape(-1)[pix], crop.src_u.reshape(-1)[pix]
    assert crop.has_normals
    assert np.median(_angle_deg(n, true[sv, su])) < 0.5
    assert (crop_view(images, K, 1, box, 48, estimate_normals=False).normals_at(pix) == 0).all()
    given = dict(images, normal=np.tile(np.array([0.0, 1.0, 0.0], np.float32), (H, W, 1)))
    assert np.allclose(crop_view(given, K, 1, box, 48).normals_at(pix), [0.0, 1.0, 0.0])
    # Depths beyond depth_max_m are no surface: with a 0.9 m limit the wall (1 m) gets no normal and the sphere's
    # silhouette pixels use their sphere-side neighbours only.
    near = crop_view(images, K, 1, box, 48, depth_max_m=0.9)
    assert (near.normals_at(np.flatnonzero(~crop.mask.reshape(-1))) == 0).all()
    assert np.percentile(_angle_deg(near.normals_at(pix), true[sv, su]), 90) < 5.0
