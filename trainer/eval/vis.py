"""Pose error pictures: a query image with the predicted pose (magenta) and the ground-truth pose (green) drawn the
way ``python -m generator preview --poses`` draws ground truth (``generator.tools.overlay``: the object's CAD model
rendered under each pose, its silhouette contour over the RGB), beside the depth difference of the predicted pose
(its rendered depth minus the measured depth, +-``DIFF_RANGE_MM`` on a diverging map), labelled with the object id and
the rotation and translation errors.

``draw_pose_vis`` draws one picture; ``write_eval_vis`` draws ``n`` of an evaluation's queries (``trainer eval --vis
N``: ``EVAL/vis/``), spread evenly over its predictions; ``trainer predict --data`` draws its query (``OUT/vis.png``).
The CAD model is read for the picture only, as for the metrics; the method never sees it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from generator.core.conventions import rotation_angle
from generator.tools.overlay import DIFF_RANGE_MM, ModelPose, pose_overlay

__all__ = ["GT_COLOR", "PRED_COLOR", "draw_pose_vis", "pose_errors", "write_eval_vis"]

PRED_COLOR = (255, 60, 220)  # magenta: the predicted pose
GT_COLOR = (60, 255, 60)  # green: the ground-truth pose
MIN_WIDTH = 480  # small images are enlarged (nearest pixel) to at least this width; contours stay 2 px wide


def pose_errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """``(rotation error in degrees, translation error in mm)`` of pose ``T`` against ``T_gt`` (4 x 4, metres)."""
    re = float(np.degrees(rotation_angle(np.asarray(T)[:3, :3], np.asarray(T_gt)[:3, :3])))
    return re, float(1000 * np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(T_gt)[:3, 3]))


def draw_pose_vis(path: str | Path, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, V: np.ndarray, F: np.ndarray,
                  T_pred: np.ndarray, T_gt: np.ndarray | None, obj_id: int, *, title: str = "",
                  range_mm: float = DIFF_RANGE_MM) -> Path:
    """Write one PNG: [contours of the ground truth (green) and the prediction (magenta) over ``rgb``] [the
    prediction's rendered minus measured depth, with its legend], a label line above them (object id, errors)."""
    from PIL import Image, ImageDraw

    rgb = np.asarray(rgb, np.uint8)
    H, W = rgb.shape[:2]
    scale = max(1, int(np.ceil(MIN_WIDTH / W)))
    models = ([ModelPose(V, F, T_gt, GT_COLOR)] if T_gt is not None else []) + [ModelPose(V, F, T_pred, PRED_COLOR)]
    panel, diff = pose_overlay(rgb, depth, K, models, range_mm=range_mm, width=2, scale=scale,
                               diff_models=[len(models) - 1])
    head = 30
    sheet = Image.new("RGB", (2 * panel.shape[1], head + diff.shape[0]), (0, 0, 0))
    sheet.paste(Image.fromarray(panel), (0, head))
    sheet.paste(Image.fromarray(diff), (panel.shape[1], head))
    d = ImageDraw.Draw(sheet)
    if T_gt is not None:
        re, te = pose_errors(T_pred, T_gt)
        label = f"obj {int(obj_id)}: rotation error {re:.1f} deg, translation error {te:.1f} mm"
    else:
        label = f"obj {int(obj_id)}: no ground truth"
    d.text((4, 2), label + (f"   {title}" if title else ""), fill=(255, 255, 255))
    d.text((4, 16), "predicted", fill=PRED_COLOR)
    if T_gt is not None:
        d.text((70, 16), "ground truth", fill=GT_COLOR)
    d.text((panel.shape[1] + 4, 16), "depth difference of the predicted pose", fill=(200, 200, 200))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


def _gt_instance(ds: Any, shard: int, frame: int, obj_id: int, t_pred: np.ndarray) -> np.ndarray | None:
    """The ground-truth pose of ``obj_id`` in the frame (of several instances, the one nearest the prediction)."""
    cands = [ia.T_cam_obj for ia in ds.frame_annotation(shard, frame).instances if int(ia.obj_id) == int(obj_id)]
    if not cands:
        return None
    return min(cands, key=lambda T: float(np.linalg.norm(np.asarray(T)[:3, 3] - t_pred)))


def write_eval_vis(root: str | Path, result: dict[str, Any], out_dir: str | Path, n: int,
                   method_name: str = "fs6d_dpm") -> list[Path]:
    """``n`` pictures (``draw_pose_vis``) of an evaluation's queries, spread evenly over its predictions (the
    ``evaluate`` result's ``predictions``; ``records`` give each one's shard and frame), written to ``out_dir`` as
    ``NNN_obj{obj}_scene{scene}_im{im}.png``. Returns the paths."""
    from trainer.data.bop import open_any
    from trainer.eval.solve import _load_mesh

    preds = [p for p in result.get("predictions", []) if p.get("method", method_name) == method_name]
    if n <= 0 or not preds:
        return []
    where = {(int(r["scene_id"]), int(r["im_id"])): (int(r["shard"]), int(r["frame"]))
             for r in result.get("records", {}).get(method_name, [])}
    src = result.get("sources")
    ds = open_any(root, getattr(src, "query_split", None))
    picks = np.unique(np.linspace(0, len(preds) - 1, min(int(n), len(preds))).round().astype(int))
    meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    out: list[Path] = []
    for i, k in enumerate(picks):
        p = preds[int(k)]
        scene, im, oid = int(p["scene_id"]), int(p["im_id"]), int(p["obj_id"])
        if (scene, im) not in where:
            continue
        shard, frame = where[(scene, im)]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.asarray(p["R"]), np.asarray(p["t"])
        if oid not in meshes:
            meshes[oid] = _load_mesh(ds, oid)
        fr = ds.read_frame(shard, frame, ("rgb", "depth"))
        T_gt = _gt_instance(ds, shard, frame, oid, T[:3, 3])
        name = f"{i:03d}_obj{oid:06d}_scene{scene:06d}_im{im:06d}.png"
        out.append(draw_pose_vis(Path(out_dir) / name, fr.images["rgb"], fr.images["depth"],
                                 fr.annotation.K, *meshes[oid], T, T_gt, oid,
                                 title=f"scene {scene} image {im} ({method_name})"))
    return out
