"""Pose overlays (``generator.tools.overlay``, bop_toolkit's ``vis_gt_poses``): on a fake render the ground-truth
pose's silhouette contour lies on the rendered instance mask's border and a perturbed pose's does not; the depth
difference of the ground truth on exact depth is ~0; ``preview --poses`` on our shards and a LineMOD-shaped BOP
folder; the trainer's ``eval --vis N`` and ``predict --data`` pictures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from generator.core.conventions import make_T, transform_points
from generator.core.meshio import load_obj
from generator.core.raster import rasterize
from generator.tools.overlay import (
    DARK_GREY,
    GREY,
    colorize_difference,
    contour,
    depth_difference,
    draw_contours,
    pose_overlay,
    render_model,
    rendered_depth,
)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from generator.shards import open_dataset
    from generator.testing import make_fake_dataset

    root = make_fake_dataset(tmp_path_factory.mktemp("overlay") / "ds", shards=1, width=320, height=240,
                             num_objects=3, scenes_per_shard=2, views_per_scene=2, seed=3)
    return open_dataset(root)


def _instances(ds):
    """(frame, instance annotation, (V, F)) of every fully visible instance (its mask is its whole silhouette)."""
    out = []
    for s, f in ds.frames():
        fr = ds.read_frame(s, f)
        for ia in fr.annotation.instances:
            if ia.px_count_visib > 30 and ia.px_count_visib == ia.px_count_all:
                out.append((fr, ia, load_obj(ds.object_mesh_path(ia.obj_id))[:2]))
    assert len(out) >= 4
    return out


def _contour_of(fr, V, F, T, color=(255, 0, 255)):
    """The pixels ``draw_contours`` paints for the model under pose T (a 1 px contour on a black image)."""
    H, W = fr.images["depth"].shape
    r = render_model(V, F, T, fr.annotation.K, H, W)
    img = draw_contours(np.zeros((H, W, 3), np.uint8), [r], [color], width=1)
    return np.all(img == color, axis=2)


def _mean_distance_to_border(drawn, mask):
    """Mean distance (px) from the drawn contour pixels to the nearest border pixel of ``mask``."""
    border = contour(mask)
    return float(distance_transform_edt(~border)[drawn].mean())


def _perturb(T, deg=5.0, shift_m=0.01):
    a = np.radians(deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    dT = make_T(Rz, np.zeros(3))
    out = T @ dT  # a rotation about the object's own z axis
    out[:3, 3] += [shift_m, 0, 0]  # then 1 cm sideways in the camera frame
    return out


def test_gt_contour_on_the_mask_border_and_a_perturbed_pose_off_it(ds):
    for fr, ia, (V, F) in _instances(ds):
        mask = fr.images["instance"] == ia.inst_id
        gt = _contour_of(fr, V, F, ia.T_cam_obj)
        assert gt.any()
        d_gt = _mean_distance_to_border(gt, mask)
        assert d_gt <= 1.0, (ia.obj_id, d_gt)
        d_off = _mean_distance_to_border(_contour_of(fr, V, F, _perturb(ia.T_cam_obj)), mask)
        assert d_off > 2.0, (ia.obj_id, d_gt, d_off)


def test_crop_render_equals_the_full_image_raster(ds):
    fr, ia, (V, F) = _instances(ds)[0]
    H, W = fr.images["depth"].shape
    r = render_model(V, F, ia.T_cam_obj, fr.annotation.K, H, W)
    full = rasterize(transform_points(ia.T_cam_obj, V), F, fr.annotation.K, H, W)
    assert r.depth.shape[0] < H and r.depth.shape[1] < W  # cropped to the projected box
    np.testing.assert_array_equal(r.mask(H, W), full.mask)
    np.testing.assert_allclose(r.full(H, W)[full.mask], full.depth[full.mask], rtol=0, atol=1e-12)


def test_gt_depth_difference_is_zero_on_exact_depth(ds):
    checked = 0
    for s, f in ds.frames():
        fr = ds.read_frame(s, f)
        H, W = fr.images["depth"].shape
        rs = [render_model(*load_obj(ds.object_mesh_path(ia.obj_id))[:2], ia.T_cam_obj, fr.annotation.K, H, W)
              for ia in fr.annotation.instances]
        diff, only = depth_difference(rendered_depth(rs, H, W), fr.images["depth"])
        # The models where the image sees them (where the box's walls hide a model, its rendered depth is rightly
        # behind the measured wall: positive).
        overlap = np.isfinite(diff) & (fr.images["instance"] > 0)
        assert overlap.sum() > 100
        assert np.mean(np.abs(diff[overlap]) < 1e-3) >= 0.99
        assert not (only == 1).any()  # the render never has depth where the exact depth has none
        checked += 1
    assert checked >= 2


def test_depth_difference_colours_and_perturbed_pose():
    diff, only = depth_difference(np.array([[1.0, 1.0, 0.0, 0.0]]), np.array([[1.0, 1.05, 1.0, 0.0]]))
    assert diff[0, 0] == 0 and np.isclose(diff[0, 1], -0.05) and np.isnan(diff[0, 2:]).all()
    assert only.tolist() == [[0, 0, 2, 0]]
    c = colorize_difference(diff, only, range_mm=20)
    assert tuple(c[0, 2]) == DARK_GREY and tuple(c[0, 3]) == (0, 0, 0)
    assert c[0, 1, 2] > c[0, 1, 0]  # in front of the measurement (negative): blue
    assert tuple(colorize_difference(*depth_difference(np.ones((1, 1)), np.zeros((1, 1))))[0, 0]) == GREY


def test_pose_overlay_panels(ds):
    fr, ia, (V, F) = _instances(ds)[0]
    H, W = fr.images["depth"].shape
    panel, dpanel = pose_overlay(fr.images["rgb"], fr.images["depth"], fr.annotation.K,
                                 [(V, F, ia.T_cam_obj, (255, 0, 255))], scale=2, width=2)
    assert panel.shape == (2 * H, 2 * W, 3) and dpanel.shape[1] == 2 * W and dpanel.shape[0] > 2 * H  # + legend
    assert np.all(panel == (255, 0, 255), axis=2).sum() > 0


def test_preview_poses_on_our_shards_and_on_a_linemod_like_bop_folder(ds, tmp_path, capsys):
    from PIL import Image

    from generator.cli import main
    from generator.testing.linemod import make_linemod_like_bop

    assert main(["preview", "--data", str(ds.root), "--poses", "--frames", "2", "--image",
                 str(tmp_path / "a.png")]) == 0
    plain = tmp_path / "plain.png"
    assert main(["preview", "--data", str(ds.root), "--frames", "2", "--image", str(plain)]) == 0
    with Image.open(tmp_path / "a.png") as a, Image.open(plain) as b:
        assert a.size[0] == b.size[0] + 2 * b.size[0] // 4 and a.size[1] > b.size[1]  # two tiles more, the legend
    lm = make_linemod_like_bop(tmp_path / "lm-work")
    capsys.readouterr()
    assert main(["preview", "--data", str(lm), "--poses", "--frames", "2", "--image", str(tmp_path / "b.png")]) == 2
    assert "--split" in capsys.readouterr().err  # LineMOD has train and test: say which
    assert main(["preview", "--data", str(lm), "--split", "test", "--poses", "--frames", "2", "--image",
                 str(tmp_path / "b.png")]) == 0
    assert (tmp_path / "b.png").stat().st_size > 0
    assert main(["preview", "--data", str(ds.root), "--split", "test", "--image", str(tmp_path / "c.png")]) == 2


@pytest.mark.torch
def test_trainer_eval_vis_and_predict_vis(tmp_path, pose_found, capsys):
    from generator.testing import make_fake_dataset
    from trainer.cli import main

    root = make_fake_dataset(tmp_path / "ds", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=3,
                             views_per_scene=4, seed=1)
    fast = ["optim.max_steps=1", "optim.warmup_steps=1", "train.eval_every=1", "train.eval_episodes=1",
            "train.log_every=1", "train.ckpt_every=1", "train.eval_at_start=false", "model.match_points=64"]
    assert main(["fit", "--data", str(root), "--out", str(tmp_path / "run"), "--config", "tiny", "--device", "cpu",
                 "--quiet", *[a for o in fast for a in ("--set", o)]]) == 0
    ckpt = str(tmp_path / "run" / "best.pt")
    assert main(["eval", "--data", str(root), "--checkpoint", ckpt, "--out", str(tmp_path / "eval"), "--k", "2",
                 "--max-queries", "2", "--baselines", "", "--device", "cpu", "--quiet", "--vis", "3"]) == 0
    pngs = sorted((tmp_path / "eval" / "vis").glob("*.png"))
    assert 1 <= len(pngs) <= 3 and all(p.stat().st_size > 0 for p in pngs)
    assert "vis/" in capsys.readouterr().out
    assert main(["eval", "--data", str(root), "--checkpoint", ckpt, "--out", str(tmp_path / "e2"), "--vis",
                 "-1"]) == 2
    assert main(["predict", "--checkpoint", ckpt, "--data", str(root), "--k", "2", "--out",
                 str(tmp_path / "pred")]) == 0
    assert (tmp_path / "pred" / "vis.png").stat().st_size > 0
    assert "error_rotation_deg" in json.loads((tmp_path / "pred" / "pose.json").read_text())
