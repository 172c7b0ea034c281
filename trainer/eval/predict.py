"""``python -m trainer predict``: one query RGB-D + k support views (RGB-D, mask, pose) -> the query's pose.

Inputs are plain ``.npz`` files (no pickles), one per view:

* support view: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres (planar z), ``mask`` (H, W) bool,
  ``K`` (3, 3), ``T_cam_obj`` (4, 4) — the object's pose in that view (OpenCV camera, metres).
* query: ``rgb``, ``depth``, ``K``, and either ``mask`` (H, W) bool or ``box`` ``[x, y, w, h]`` pixels.

Or take both from a dataset (``--data DIR [--object ID] [--query-ref SCENE:IM]``, by default the
best-visible query of a held-out object that has support views; our shards: shard index and frame index, BOP
folders: ``scene_id`` and ``im_id``, with ``--support-split`` / ``--query-split`` as in ``trainer
eval``): k support views by farthest rotation sampling, as ``trainer eval`` does. The pose is printed, saved as JSON
(``T_cam_obj``, R row-major, t in metres and mm, the winning support view, inliers, the diameter used) and drawn over
the query RGB (``overlay.png``: the object's axes and its support points placed with the predicted pose); with
``--data``, also ``vis.png`` (``trainer.eval.vis``): the dataset's CAD model under the predicted (magenta) and the
ground-truth (green) pose, contours over the RGB, the predicted pose's depth difference, the errors.

The object's size scales the network's input and the RANSAC inlier threshold (``eval.ransac_threshold`` is a fraction
of it). It is the size the support views give (``trainer.data.support.support_size``: the diameter of their merged
points), as in ``trainer eval`` and ``fit``, never the CAD model's (FS6D's setting has none); ``--diameter M``
replaces it by a size you know (not the paper's setting: ``pose.json``'s ``diameter_source`` says so).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from generator.core.conventions import make_rng, project_points
from trainer.data.support import make_support_view, select_support_views, support_size
from trainer.data.views import crop_view, relaxed_box, sample_points

if TYPE_CHECKING:  # torch and the modules that import it: where they are used (`trainer --help` needs none)
    from trainer.data.episodes import EpisodeNp

__all__ = ["load_view", "predict_pose", "views_from_dataset", "write_overlay"]


def load_view(path: str | Path, *, support: bool) -> dict[str, np.ndarray]:
    """Read one view ``.npz`` and check keys, shapes and dtypes (clear errors naming the file)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(f"{path}: cannot read view file: {type(e).__name__}: {e}") from e
    need = ["rgb", "depth", "K"] + (["mask", "T_cam_obj"] if support else [])
    missing = [k for k in need if k not in d]
    if not support and "mask" not in d and "box" not in d:
        missing.append("mask or box")
    if missing:
        raise ValueError(f"{path}: missing {missing} (see `python -m trainer predict --help`)")
    H, W = d["depth"].shape[:2]
    if d["rgb"].shape != (H, W, 3) or d["rgb"].dtype != np.uint8:
        raise ValueError(f"{path}: rgb must be ({H}, {W}, 3) uint8, got {d['rgb'].shape} {d['rgb'].dtype}")
    if "mask" in d and d["mask"].shape != (H, W):
        raise ValueError(f"{path}: mask must be ({H}, {W}), got {d['mask'].shape}")
    if d["K"].shape != (3, 3) or (support and d["T_cam_obj"].shape != (4, 4)):
        raise ValueError(f"{path}: K must be (3, 3) and T_cam_obj (4, 4)")
    d["depth"] = d["depth"].astype(np.float32)
    return d


def _images(view: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """A view as the frame dict ``crop_view`` takes (instance id 1 = the object) and its visible box."""
    H, W = view["depth"].shape
    if "mask" in view:
        m = view["mask"].astype(bool)
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            raise ValueError("the view's mask is empty")
        box = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])
    else:
        x, y, w, h = (int(v) for v in view["box"])
        m = np.zeros((H, W), bool)
        m[max(0, y): y + h, max(0, x): x + w] = True  # no mask: the box stands for the object's pixels
        box = np.array([x, y, w, h])
    images = {"rgb": view["rgb"], "depth": view["depth"], "instance": m.astype(np.uint16)}
    if "uv" in view:
        images["uv"] = view["uv"]
    return images, box


def predict_pose(supports: list[dict[str, np.ndarray]], query: dict[str, np.ndarray], matcher, data_cfg: Any,
                 *, settings: Any = None, seed: int = 0, diameter: float | None = None,
                 diameter_source: str = "given") -> tuple[np.ndarray, dict[str, Any], EpisodeNp]:
    """Pose of the query's object from the matcher's dense matches (batched RANSAC over views, best view wins).

    ``diameter`` (metres): a size given by the caller; None (FS6D's setting) = the support views' own
    (``support_size``). ``info`` reports ``diameter_m`` and ``diameter_source``."""
    import torch

    from trainer.data.batch import collate, episode_to_tensors
    from trainer.data.episodes import EpisodeNp, QueryView
    from trainer.eval.settings import EvalSettings
    from trainer.eval.solve import _solve
    from trainer.geometry.correspondence import correspondence_radius

    settings = settings or EvalSettings()
    rng = make_rng(seed, "predict")
    S, N = data_cfg.crop_size, data_cfg.num_points
    sv = []
    for s in supports:
        images, box = _images(s)
        crop = crop_view(images, s["K"], 1, relaxed_box(box, data_cfg.bbox_enlarge), S,
                         depth_max_m=data_cfg.depth_max_m, estimate_normals=data_cfg.estimate_normals)
        sv.append(make_support_view(crop, s["T_cam_obj"], N, rng))
    images, box = _images(query)
    crop = crop_view(images, query["K"], 1, relaxed_box(box, data_cfg.bbox_enlarge), S,
                     depth_max_m=data_cfg.depth_max_m, estimate_normals=data_cfg.estimate_normals)
    pix, valid = sample_points((crop.depth > 0) & crop.unique, N, rng)
    qv = QueryView(rgb=crop.rgb, mask=crop.mask, depth=crop.depth, uv=crop.uv, K=crop.K, T_cam_obj=np.eye(4),
                   points=crop.points_at(pix), normals=crop.normals_at(pix), pix=pix, valid=valid,
                   on_obj=crop.mask.reshape(-1)[pix], box=crop.box)
    k = len(sv)
    estimate = support_size(sv)  # the object's size as the support views give it
    if diameter is None or not diameter > 0:
        diameter, diameter_source = estimate, "the support views: diameter of their merged points"
    diameter = float(diameter)
    none = -np.ones((k, N), dtype=np.int64)
    ep = EpisodeNp(obj_id=0, query=qv, supports=sv, match_s2q=none, match_q2s=none.copy(),
                   query_ref=np.zeros(3, np.int64), support_ref=np.zeros((k, 3), np.int64), diameter_m=diameter,
                   corr_threshold_m=correspondence_radius(data_cfg.corr_threshold, diameter))
    batch = collate([episode_to_tensors(ep)])
    with torch.no_grad():
        m = matcher(batch, matcher.prepare(batch))
    gen = torch.Generator().manual_seed(seed)
    T, info = _solve(batch, m, diameter, settings, gen)
    info["diameter_m"] = diameter
    info["diameter_source"] = diameter_source
    info["diameter_estimate_m"] = estimate
    return T, info, ep


def write_overlay(path: Path, query: dict[str, np.ndarray], T_cam_obj: np.ndarray, points_obj: np.ndarray,
                  axis_len: float) -> None:
    """Query RGB with the support points placed by the predicted pose (green) and the object's axes (x r, y g, z b)."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(query["rgb"]).convert("RGB")
    scale = max(1, 512 // max(im.size))
    im = im.resize((im.size[0] * scale, im.size[1] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(im)
    K = query["K"]

    def px(p: np.ndarray) -> np.ndarray:
        uv = project_points(K, p @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3])
        return (uv + 0.5) * scale

    for u, v in px(points_obj[:: max(1, len(points_obj) // 1500)]):
        if np.isfinite(u):
            draw.point((float(u), float(v)), fill=(60, 255, 60))
    o, x, y, z = px(np.array([[0, 0, 0], [axis_len, 0, 0], [0, axis_len, 0], [0, 0, axis_len]], dtype=float))
    for end, col in ((x, (255, 40, 40)), (y, (40, 255, 40)), (z, (60, 120, 255))):
        if np.all(np.isfinite(end)) and np.all(np.isfinite(o)):
            draw.line([tuple(o), tuple(end)], fill=col, width=max(2, scale))
    im.save(path)


def views_from_dataset(
    root: str | Path, obj_id: int, query_ref: tuple[int, int], k: int, data_cfg: Any, seed: int = 0, *,
    support_split: str | None = None, query_split: str | None = None,
) -> tuple[list[dict[str, np.ndarray]], dict[str, np.ndarray], np.ndarray]:
    """Support views (farthest rotation sampling) and the query as view dicts from a dataset; also returns the
    query's ground-truth pose (for reporting the error).

    ``query_ref``: ``(scene_id, im_id)`` -- our shards: (shard index, frame index); BOP folders: the image's ids in
    the query split. Supports come from the support split (BOP: ``trainer.eval.protocol.resolve_sources``' defaults,
    e.g. LineMOD ``train``) or, from one split, from the object's views outside the query's scene."""
    from trainer.data.episodes import EpisodeBuilder
    from trainer.eval.settings import EvalSettings
    from trainer.eval.sources import resolve_sources

    src = resolve_sources(root, EvalSettings(support_split=support_split, query_split=query_split))
    qb = EpisodeBuilder(root, data_cfg, [obj_id], augment=False, split=src.query_split)
    sb = qb if src.rule == "disjoint-scenes" else EpisodeBuilder(root, data_cfg, [obj_id], augment=False,
                                                                 split=src.support_split)
    qix, six = qb.index, sb.index
    scene, im_id = query_ref
    try:
        frame = qb.dataset.shard(int(scene)).frame_of(int(im_id)) if src.kind == "bop" else int(im_id)
    except KeyError as e:
        raise ValueError(f"--query-ref {scene}:{im_id}: {e.args[0] if e.args else e}") from e
    rows = np.flatnonzero((qix.shard == scene) & (qix.frame == frame) & (qix.obj_id == obj_id))
    if len(rows) == 0:
        raise ValueError(f"object {obj_id} is not annotated in scene {scene} image {im_id}"
                         f"{f' of split {src.query_split!r}' if src.query_split else ''}")
    q = int(rows[0])
    cands = sb.support_rows.get(obj_id, np.zeros(0, np.int64))
    if src.rule == "disjoint-scenes":
        cands = cands[six.scene[cands] != qix.scene[q]]
    if len(cands) == 0:
        where = "outside the query's scene" if src.rule == "disjoint-scenes" else f"in split {src.support_split!r}"
        raise ValueError(f"object {obj_id} has no support candidate {where}")
    sel = cands[select_support_views(None, k, make_rng(seed, "predict-support", obj_id), quats=sb.quats[cands])]

    def view(b: EpisodeBuilder, row: int, support: bool) -> dict[str, np.ndarray]:
        ix = b.index
        im = b.read_images(int(ix.shard[row]), int(ix.frame[row]))
        d = {"rgb": im["rgb"], "depth": im["depth"], "K": ix.K[row], "mask": im["instance"] == ix.inst_id[row]}
        if support:
            d["T_cam_obj"] = ix.T_cam_obj[row]
        return d

    return [view(sb, int(r), True) for r in sel], view(qb, q, False), qix.T_cam_obj[q]


def default_query(root: str | Path, data_cfg: Any, obj_id: int | None, k: int, *, support_split: str | None = None,
                  query_split: str | None = None, prefer: Sequence[int] = ()) -> tuple[int, tuple[int, int], str]:
    """A query for ``predict --data`` when ``--object`` / ``--query-ref`` are not given: among the object's
    (or every object's) query candidates, the best-visible instance that has the most support candidates (up to
    ``k``) under the same rule ``views_from_dataset`` applies; objects in ``prefer`` (the checkpoint's novel ones)
    first. Returns ``(obj_id, (scene_id, im_id), why)``."""
    from trainer.data.bop import image_ids, open_any
    from trainer.data.episodes import EpisodeBuilder
    from trainer.eval.settings import EvalSettings
    from trainer.eval.sources import resolve_sources

    src = resolve_sources(root, EvalSettings(support_split=support_split, query_split=query_split))
    objs = [int(obj_id)] if obj_id is not None else sorted(int(o) for o in open_any(root, src.query_split).objects)
    qb = EpisodeBuilder(root, data_cfg, objs, augment=False, split=src.query_split)
    sb = qb if src.rule == "disjoint-scenes" else EpisodeBuilder(root, data_cfg, objs, augment=False,
                                                                 split=src.support_split)
    qix, six, c = qb.index, sb.index, data_cfg
    ok = np.isin(qix.obj_id, objs) & (qix.px_count_visib >= c.min_px_visib) & (qix.visib_fract >= c.query_visib_min)
    best: tuple[int, float, int] | None = None
    for q in np.flatnonzero(ok):
        cands = sb.support_rows.get(int(qix.obj_id[q]), np.zeros(0, np.int64))
        if src.rule == "disjoint-scenes":
            cands = cands[six.scene[cands] != qix.scene[q]]
        key = (int(int(qix.obj_id[q]) in prefer), min(len(cands), k), float(qix.visib_fract[q]), -int(q))
        if len(cands) and (best is None or key > best):
            best = key
    if best is None:
        what = f"object {obj_id}" if obj_id is not None else "any object"
        raise ValueError(f"no query of {what} in {root} has a support view under the protocol's rule "
                         f"({src.rule}); pass --object and --query-ref explicitly")
    q = -best[3]
    ref = image_ids(qb.dataset, int(qix.shard[q]), int(qix.frame[q]))
    among = "" if obj_id is not None else (" among the checkpoint's novel (held-out) objects" if best[0] else
                                           " among all objects")
    why = f"the best-visible query (visible fraction {best[2]:.2f}) with {best[1]} support candidate(s){among}"
    return int(qix.obj_id[q]), ref, why


def save_prediction(out: Path, T: np.ndarray, info: dict[str, Any], T_gt: np.ndarray | None = None) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = {
        "T_cam_obj": T.tolist(),
        "R_row_major": T[:3, :3].reshape(-1).tolist(),
        "t_m": T[:3, 3].tolist(),
        "t_mm": (1000 * T[:3, 3]).tolist(),
        **info,
    }
    if T_gt is not None:
        from generator.core.conventions import rotation_angle

        res["error_rotation_deg"] = float(np.degrees(rotation_angle(T[:3, :3], T_gt[:3, :3])))
        res["error_translation_mm"] = float(1000 * np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))
        res["T_cam_obj_gt"] = np.asarray(T_gt).tolist()
    (out / "pose.json").write_text(json.dumps(res, indent=1))
    return res


def _run_predict(args: Any) -> int:
    import sys

    import torch

    from generator.shards import ShardFormatError
    from trainer.config import ConfigError, apply_overrides, config_from_dict
    from trainer.eval.cli import checkpoint_and_config, flag_overrides
    from trainer.eval.settings import ModelMatcher

    loaded = checkpoint_and_config(args.checkpoint, args.overrides)
    if loaded is None:
        from trainer.eval.cli import checkpoint_status

        return checkpoint_status(args.checkpoint)
    model, cfg = loaded
    flags = flag_overrides(args, {"k": "k_support", "icp": "icp", "select": "select"})
    if flags:
        try:
            cfg = config_from_dict(apply_overrides(cfg.to_dict(), args.overrides + flags))
        except ConfigError as e:
            print(f"error: config: {e}", file=sys.stderr)
            return 2
    args.k = cfg.eval.k_support
    T_gt = None
    try:
        if args.from_dataset:
            if args.query_ref is None:
                args.object, (scene, im_id), why = default_query(
                    args.from_dataset, cfg.data, args.object, args.k, support_split=args.support_split,
                    query_split=args.query_split, prefer=_novel_objects(args.from_dataset, cfg))
                print(f"predict: object {args.object}, --query-ref {scene}:{im_id}: {why}")
            else:
                if args.object is None:
                    print("error: --query-ref needs --object ID", file=sys.stderr)
                    return 2
                try:
                    scene, im_id = (int(v) for v in args.query_ref.split(":"))
                except ValueError:
                    print(f"error: --query-ref {args.query_ref!r}: expected SCENE:IM (two integers)", file=sys.stderr)
                    return 2
            supports, query, T_gt = views_from_dataset(args.from_dataset, args.object, (scene, im_id), args.k,
                                                       cfg.data, seed=args.seed, support_split=args.support_split,
                                                       query_split=args.query_split)
        else:
            if not args.support or not args.query:
                print("error: give --support FILES... and --query FILE, or --data DIR", file=sys.stderr)
                return 2
            supports = [load_view(p, support=True) for p in args.support]
            query = load_view(args.query, support=False)
        diameter, dsrc = None, "support views"
        if args.diameter is not None:
            if not args.diameter > 0:
                print(f"error: --diameter must be > 0 (metres), got {args.diameter}", file=sys.stderr)
                return 2
            diameter, dsrc = float(args.diameter), "--diameter (given, not from the support views)"
    except (ValueError, ShardFormatError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    matcher = ModelMatcher(model, "cuda" if torch.cuda.is_available() else "cpu")
    T, info, ep = predict_pose(supports, query, matcher, cfg.data, settings=cfg.eval, seed=args.seed,
                               diameter=diameter, diameter_source=dsrc)
    print(f"diameter: {info['diameter_m']:.4f} m, {info['diameter_source']}")
    if not info.get("valid", True):  # RANSAC found no pose: its identity fallback is not a prediction
        print(f"error: no pose found: RANSAC gave no valid pose from the matches of {len(supports)} support view(s) "
              f"(best view: {info.get('inliers', 0)} inlier(s)); nothing written to {args.out}", file=sys.stderr)
        return 1
    out = Path(args.out)
    res = save_prediction(out, T, info, T_gt)
    pts = np.concatenate([s.points_obj[s.valid] for s in ep.supports])
    write_overlay(out / "overlay.png", query, T, pts, 0.5 * info["diameter_m"])
    print(json.dumps({k: v for k, v in res.items() if k not in ("T_cam_obj", "T_cam_obj_gt")}, indent=1))
    vis = _write_vis(args, out / "vis.png", query, T, T_gt) if args.from_dataset else None
    print(f"wrote {out / 'pose.json'}, {out / 'overlay.png'}{f' and {vis}' if vis else ''}")
    return 0


def _write_vis(args: Any, path: Path, query: dict[str, np.ndarray], T: np.ndarray, T_gt: np.ndarray | None):
    """``OUT/vis.png`` of a query taken from a dataset: the predicted and ground-truth poses' CAD contours and the
    depth difference (``trainer.eval.vis``); None, with a note, when the dataset's model cannot be read."""
    import sys

    from trainer.data.bop import open_any
    from trainer.eval.solve import _load_mesh
    from trainer.eval.vis import draw_pose_vis

    try:
        V, F = _load_mesh(open_any(args.from_dataset, _bop_query_split(args)), int(args.object))
    except Exception as e:  # noqa: BLE001 - the picture is extra: the pose is written already
        print(f"note: no vis.png: object {args.object}'s model cannot be read ({e})", file=sys.stderr)
        return None
    return draw_pose_vis(path, query["rgb"], query["depth"], query["K"], V, F, T, T_gt, int(args.object))


def _novel_objects(root: str | Path, cfg: Any) -> list[int]:
    """The checkpoint's held-out objects in this dataset (its split's test objects); [] when that cannot be said."""
    from trainer.data.bop import open_any
    from trainer.data.splits import make_split

    try:
        ids = sorted(int(i) for i in open_any(root).objects)
        return [int(o) for o in make_split(ids, cfg.split).test_obj_ids]
    except Exception:  # a BOP folder with several splits, a split config that does not fit: no preference
        return []


def _bop_query_split(args: Any) -> str | None:
    from trainer.data.bop import is_bop_folder
    from trainer.eval.settings import EvalSettings
    from trainer.eval.sources import resolve_sources

    if not is_bop_folder(args.from_dataset):
        return None
    return resolve_sources(args.from_dataset, EvalSettings(support_split=args.support_split,
                                                           query_split=args.query_split)).query_split


def add_predict_parser(sub: Any) -> None:
    import argparse

    p = sub.add_parser(
        "predict",
        help="one query RGB-D + support views (RGB-D, mask, pose) -> pose and an overlay image",
        description=__doc__.replace("``", ""),  # --help is plain text, no reST markup
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint of `python -m trainer fit` (best.pt)")
    p.add_argument("--support", nargs="+", help="support view .npz files (rgb, depth, mask, K, T_cam_obj)")
    p.add_argument("--query", help="query .npz (rgb, depth, K, and mask or box)")
    p.add_argument("--data", dest="from_dataset", metavar="DIR",
                   help="take support views and the query from this dataset (shards or a BOP folder) instead")
    p.add_argument("--from-dataset", dest="from_dataset", metavar="DIR", help="the old name of --data (deprecated)")
    p.add_argument("--object", type=int,
                   help="with --data: the object id (default: the object of the chosen query)")
    p.add_argument("--query-ref", metavar="SCENE:IM",
                   help="with --data: the query image, shard:frame for our shards, scene_id:im_id for BOP "
                        "(default: the best-visible query of --object, or of any object, that has support views)")
    p.add_argument("--support-split", default=None, help="with a BOP --data: the split of the support views")
    p.add_argument("--query-split", default=None, help="with a BOP --data: the split of the query")
    p.add_argument("--diameter", type=float, default=None, metavar="M",
                   help="the object's size in metres, if you know it (default, FS6D's setting: the diameter of the "
                   "support views' merged points; never the CAD model's)")
    p.add_argument("--k", type=int, default=None,
                   help="eval.k_support: with --data, support views by farthest rotation sampling (default 16)")
    p.add_argument("--icp", action="store_const", const=True, default=None, help="eval.icp: refine with ICP")
    p.add_argument("--select", choices=("loss", "fitness"), default=None,
                   help="eval.select: how the support views' poses are ranked (as eval --select): loss (default) = "
                   "each pose's own matches' alignment loss (the paper, §3.3.5); fitness = the whole object moved "
                   "onto the query's points")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value of the checkpoint's config (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="seed: support views, points, RANSAC (default 0)")
    p.add_argument("--out", default="predict_out", help="output folder (pose.json, overlay.png; with --data also "
                   "vis.png: the predicted and ground-truth poses' CAD contours and depth difference, the errors)")
    p.set_defaults(func=_run_predict)
