"""Few-shot episodes from shards: one query instance of an object plus k support views of the same object.

An episode (FS6D, He et al., CVPR 2022, §3 / §4) is what one training step of FS6D-DPM sees: a query RGB-D crop of
an object (relaxed ground-truth box, resized to S x S, N points sampled in its valid depth — object *and*
background, the network has to find the object), k support views of that object (same processing, points inside
the object mask, in the object frame), the query's ground-truth pose and the ground-truth point correspondences
between the query and every support view (``trainer.geometry.correspondence``). Crop and intrinsics conventions are
those of ``trainer.data.views``; support selection is ``trainer.data.support``'s farthest rotation sampling;
augmentations are ``trainer.data.augment``'s (deformation here, texture blending decided here and applied on tensors
in ``trainer.data.batch``).

Everything here is numpy; ``EpisodeBuilder`` reads a dataset folder through ``generator.formats.shards`` and opens it
lazily (in the process that first needs it), so a builder can be sent to DataLoader workers without open files.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generator.core.conventions import invert_T, matrix_to_quat, quat_distance
from generator.shards import Dataset
from trainer.config import DataConfig
from trainer.data.augment import deform_camera_points, deform_normals, deform_object_points, sample_axis_scales
from trainer.data.support import CroppedView, SupportView, make_support_view, select_support_views, support_size
from trainer.data.views import CropBox, EpisodeError, ViewCrop, crop_view, relaxed_box, sample_points
from trainer.geometry.correspondence import correspondence_radius, mutual_nearest_matches_views

__all__ = ["EpisodeBuilder", "EpisodeNp", "InstanceIndex", "QueryView", "open_shared"]

IMAGE_KEYS = ("rgb", "depth", "instance", "uv", "normal", "depth_sensor")


def open_shared(root: Path, split: str | None = None) -> Dataset:
    """Our shards, or one split of a BOP dataset folder behind the same interface (``trainer.data.bop.open_any``).
    Our dataset folders are opened once per process while ``dataset.json``, ``shards/`` and ``index.npz`` keep their
    ``stat`` (the training and validation builders share one ``Dataset``: its shard list and its index, checked for
    freshness once); anything else is opened each time."""
    from trainer.data.bop import open_any

    key = _open_key(root, split)
    if key is not None and key in _OPEN:
        return _OPEN[key]
    ds = open_any(root, split)
    if key is not None and isinstance(ds, Dataset):
        _OPEN.clear()  # one dataset state at a time
        _OPEN[key] = ds
    return ds


def _open_key(root: Path, split: str | None) -> tuple[Any, ...] | None:
    import os

    try:
        sts = [os.stat(Path(root) / n) for n in ("dataset.json", "shards", "index.npz")]
    except OSError:  # no dataset.json (a BOP folder, a URL's cache is a folder too: it has one), no index yet
        return None
    return (os.path.abspath(root), split, *((st.st_size, st.st_mtime_ns, st.st_ino) for st in sts))


_OPEN: dict[tuple[Any, ...], Dataset] = {}


_INDEX_CACHE: dict[tuple[str, bytes], dict[str, np.ndarray]] = {}  # InstanceIndex.from_dataset's


@dataclass
class InstanceIndex:
    """Annotation columns of every instance of a dataset (no images read), one row per instance.

    shard, frame, inst_id, obj_id: (I,) int64. scene: (I,) int64 a dataset-unique scene key
    (``shard << 32 | scene_id``). K: (I, 3, 3), T_cam_obj: (I, 4, 4) float64. bbox_visib: (I, 4) int64.
    px_count_visib: (I,) int64. visib_fract: (I,) float64.
    """

    shard: np.ndarray
    frame: np.ndarray
    inst_id: np.ndarray
    obj_id: np.ndarray
    scene: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray
    bbox_visib: np.ndarray
    px_count_visib: np.ndarray
    visib_fract: np.ndarray

    def __len__(self) -> int:
        return int(len(self.obj_id))

    @staticmethod
    def from_dataset(ds: Dataset, *, use_index: bool = True) -> InstanceIndex:
        """Our dataset: from its index (``generator.formats.index``: loaded when fresh, else brought up to date; for
        a URL the uploaded one when fresh, else built in memory), once per process and dataset state (the arrays
        are shared, read-only); otherwise (a BOP folder, ``use_index=False``) shard by shard, the same columns."""
        if use_index and isinstance(ds, Dataset):  # a URL too: its uploaded index, when fresh
            from generator.shards import ensure_index

            c = ensure_index(ds)
            key = (str(Path(ds.root).resolve()), b"".join(c[k].tobytes() for k in (
                "shard_index", "manifest_sha256", "manifest_mtime_ns", "annotations_sha256", "annotations_mtime_ns")))
            if key not in _INDEX_CACHE:
                _INDEX_CACHE.clear()  # one dataset state at a time
                fr = c["frame_row"]
                out = {"shard": c["shard"], "frame": c["inst_frame"], "inst_id": c["inst_id"].astype(np.int64),
                       "obj_id": c["obj_id"].astype(np.int64), "scene": (c["shard"] << 32) | c["scene_id"][fr],
                       "K": c["K"][fr], "T_cam_obj": c["T_cam_obj"],
                       "bbox_visib": c["bbox_visib"].astype(np.int64),
                       "px_count_visib": c["px_count_visib"].astype(np.int64),
                       "visib_fract": c["visib_fract"].astype(np.float64)}
                for a in out.values():
                    a.flags.writeable = False
                _INDEX_CACHE[key] = out
            return InstanceIndex(**_INDEX_CACHE[key])
        cols: dict[str, list[np.ndarray]] = {k: [] for k in InstanceIndex.__dataclass_fields__}
        for s in ds.shards():
            a = s.annotations
            f = a.inst_frame.astype(np.int64)
            cols["shard"].append(np.full(len(f), s.index, dtype=np.int64))
            cols["frame"].append(f)
            cols["inst_id"].append(a.inst_id.astype(np.int64))
            cols["obj_id"].append(a.obj_id.astype(np.int64))
            cols["scene"].append((np.int64(s.index) << 32) | a.scene_id[f].astype(np.int64))
            cols["K"].append(a.K[f])
            cols["T_cam_obj"].append(a.T_cam_obj)
            cols["bbox_visib"].append(a.bbox_visib.astype(np.int64))
            cols["px_count_visib"].append(a.px_count_visib.astype(np.int64))
            cols["visib_fract"].append(a.visib_fract.astype(np.float64))
        shapes = {"K": (0, 3, 3), "T_cam_obj": (0, 4, 4), "bbox_visib": (0, 4)}
        out = {k: np.concatenate(v) if v else np.zeros(shapes.get(k, (0,))) for k, v in cols.items()}
        return InstanceIndex(**out)


@dataclass
class QueryView(CroppedView):
    """The processed query (numpy): the ``CroppedView`` fields, then (N = points) points: (N, 3) float64 camera
    frame. normals: (N, 3) float64 camera frame (0 without a normal pass). pix: (N,) int64 flat crop index. valid:
    (N,) bool (False = padding). on_obj: (N,) bool, the point is on the object (instance mask). box: crop box.
    """

    points: np.ndarray
    normals: np.ndarray
    pix: np.ndarray
    valid: np.ndarray
    on_obj: np.ndarray
    box: CropBox


@dataclass
class EpisodeNp:
    """One episode in numpy (see ``trainer.data.batch.Episode`` for the tensor form and shapes).

    match_s2q: (k, N) int64 and match_q2s: (k, N) int64, per support view, -1 = dustbin
    (``trainer.geometry.correspondence``).
    query_ref / support_ref: (3,) / (k, 3) int64 ``(shard, frame, inst_id)`` of the views used.
    deform_scales: (3,) per-axis factors applied (ones when not deformed). texture_id: index in the texture bank
    to blend, -1 = none. corr_threshold_m: the correspondence radius used.
    """

    obj_id: int
    query: QueryView
    supports: list[SupportView]
    match_s2q: np.ndarray
    match_q2s: np.ndarray
    query_ref: np.ndarray
    support_ref: np.ndarray
    diameter_m: float
    corr_threshold_m: float
    deform_scales: np.ndarray = field(default_factory=lambda: np.ones(3))
    texture_id: int = -1


class EpisodeBuilder:
    """Builds ``EpisodeNp``s for the objects ``obj_ids`` of a dataset folder.

    Args:
        root: dataset folder (``generator.formats.shards`` layout).
        cfg: the data section of the trainer config.
        obj_ids: the objects episodes may use (a split's training or test side): queries AND supports are only
            ever drawn from these (checked again on every episode).
        augment: training-time randomness (box jitter, deformation, texture choice); off for evaluation.
        num_textures: size of the texture bank (0 = no texture blending).
        cache_frames: at most this many decoded frames kept per process (None: as many as ``data.frame_cache_mb``
            holds). The cache is an LRU keyed by (shard, frame), bounded by the bytes of its arrays
            (``data.frame_cache_mb``) and this count; frames are shared between episodes.
        split: for a BOP dataset folder, the split to read (``train``, ``test``, ...; needed when it has several).
        images: with held-out validation images (``trainer.data.splits.ValImages``), which images this builder's
            queries come from: ``("train", v)`` = the images that are not validation images (queries and support
            views alike: a validation image is never trained on), ``("val", v)`` = the validation images (queries;
            the support views come from the other images, as FS6D takes its support views from the training set).
            None: every image.
        depth: the depth the views see (``data.depth_sensor``'s choices; None = ``cfg.depth_sensor``): ``"none"``
            the exact depth, ``"kinect"`` / ``"xtion"`` that sensor simulated on the whole frame before cropping
            (``generator.core.sensor.simulate_depth``, drawn from the view's own RNG: seeded like the rest of the
            episode), ``"stored"`` the frame's ``depth_sensor`` image. BOP folders keep their depth as it is (their
            images come from a real sensor): the setting does not apply to them.

    The object's size (``EpisodeNp.diameter_m``: the network's input scale, the correspondence radius) is the
    diameter of the merged support views' points (``support_size``), never the CAD model's: FS6D's setting gives
    the method the support views only, and training is scaled as test is.
    """

    def __init__(self, root: str | Path, cfg: DataConfig, obj_ids: tuple[int, ...] | list[int], *,
                 augment: bool = True, num_textures: int = 0, cache_frames: int | None = None,
                 split: str | None = None, images: tuple[str, Any] | None = None, depth: str | None = None) -> None:
        self.root = Path(root)
        self.split = split
        self.cfg = cfg
        self.obj_ids = tuple(sorted({int(i) for i in obj_ids}))
        self.augment = bool(augment)
        self.num_textures = int(num_textures)
        self.cache_frames = None if cache_frames is None else int(cache_frames)
        self.cache_bytes = int(cfg.frame_cache_mb * 2**20)
        ds = open_shared(self.root, split)
        self.split = getattr(ds, "split", None)  # the split actually read (a BOP folder's only one), None for shards
        if images is not None and images[0] not in ("train", "val"):
            raise ValueError(f"EpisodeBuilder: images must be ('train' | 'val', ValImages), got {images!r}")
        self.images = images
        self.depth = cfg.depth_sensor if depth is None else depth
        if self.depth not in ("none", "kinect", "xtion", "stored"):
            raise ValueError(f"EpisodeBuilder: depth must be none, kinect, xtion or stored, got {self.depth!r}")
        if hasattr(ds, "split"):  # a BOP folder: its depth is a real sensor's (or BOP's own): never simulated
            self.depth = "none"
        elif self.depth == "stored" and ds.info.get("config", {}).get("sensor", {}).get("model", "none") == "none":
            raise EpisodeError(f"{self.root}: depth 'stored' (data.depth_sensor / eval.depth): the dataset's frames "
                               "have no depth_sensor image (rendered without sensor.model); simulate one online "
                               "instead (data.depth_sensor=kinect)")
        self.index = InstanceIndex.from_dataset(ds)
        self._ds: Dataset | None = None  # opened lazily per process (see __getstate__)
        self._cache: OrderedDict[tuple[int, int], dict[str, np.ndarray]] = OrderedDict()
        self._cached_bytes = 0
        self.cache_hits = self.cache_misses = 0  # this process's
        self._build_tables()

    # -- pickling: workers re-open the dataset themselves
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_ds"] = None
        state["_cache"] = OrderedDict()
        state["_cached_bytes"] = 0
        return state

    def _build_tables(self) -> None:
        c, ix = self.cfg, self.index
        allowed = np.isin(ix.obj_id, np.asarray(self.obj_ids, dtype=np.int64))
        big = ix.px_count_visib >= c.min_px_visib
        query_ok = allowed.copy()
        if self.images is not None:
            from trainer.data.splits import val_image_mask

            held = val_image_mask(ix.shard, ix.frame, self.images[1])
            allowed &= ~held  # support views never from a validation image
            query_ok &= held if self.images[0] == "val" else ~held
        support_ok = allowed & big & (ix.visib_fract >= c.support_visib_min)
        self.support_rows: dict[int, np.ndarray] = {o: np.flatnonzero(support_ok & (ix.obj_id == o))
                                                    for o in self.obj_ids}
        # Rotations of the support candidates as quaternions, once (farthest rotation sampling needs them per episode)
        self.quats = np.zeros((len(ix), 4))
        if support_ok.any():
            self.quats[support_ok] = matrix_to_quat(ix.T_cam_obj[support_ok, :3, :3])
        q = np.flatnonzero(query_ok & big & (ix.visib_fract >= c.query_visib_min))
        # A query needs at least one support candidate besides its own frame (scene): count, vectorised, the
        # object's candidates minus those sharing the query's frame (scene).
        group = ix.scene if c.support_exclude_same_scene else (ix.shard << 32) | ix.frame
        s_rows = np.flatnonzero(support_ok)
        n_obj = {o: len(r) for o, r in self.support_rows.items()}
        pair = np.stack([ix.obj_id, group], axis=1)
        uniq, counts = np.unique(pair[s_rows], axis=0, return_counts=True)
        same = dict(zip(map(tuple, uniq.tolist()), counts.tolist(), strict=True))
        n_left = np.array([n_obj[int(ix.obj_id[r])] - same.get((int(ix.obj_id[r]), int(group[r])), 0) for r in q],
                          dtype=np.int64)
        self.query_rows = q[n_left > 0].astype(np.int64)

    def _support_candidates(self, q_row: int) -> np.ndarray:
        ix = self.index
        rows = self.support_rows.get(int(ix.obj_id[q_row]), np.zeros(0, dtype=np.int64))
        if self.cfg.support_exclude_same_scene:
            return rows[ix.scene[rows] != ix.scene[q_row]]
        # never the query's own frame (the same image would make matching trivial)
        return rows[~((ix.shard[rows] == ix.shard[q_row]) & (ix.frame[rows] == ix.frame[q_row]))]

    def _nearest_candidate(self, q_row: int, cands: np.ndarray) -> int | None:
        """``data.support_start == "nearest"``: the index into ``cands`` of the view nearest in rotation to the
        query's, among another scene's candidates when there are any; else None (a random start)."""
        if self.cfg.support_start != "nearest":
            return None
        ix = self.index
        q = matrix_to_quat(ix.T_cam_obj[q_row, :3, :3])[None]
        d = quat_distance(self.quats[cands], q)
        other = ix.scene[cands] != ix.scene[q_row]
        if other.any():
            d = np.where(other, d, np.inf)
        return int(np.argmin(d))

    def __len__(self) -> int:
        return int(len(self.query_rows))

    @property
    def dataset(self) -> Dataset:
        if self._ds is None:
            self._ds = open_shared(self.root, self.split)
        return self._ds

    def read_images(self, shard: int, frame: int) -> dict[str, np.ndarray]:
        """A frame's decoded images, through this process's LRU (see the class docstring)."""
        key = (int(shard), int(frame))
        if key in self._cache:
            self._cache.move_to_end(key)
            self.cache_hits += 1
            return self._cache[key]
        self.cache_misses += 1
        images = self.dataset.shard(key[0]).read_images(key[1], IMAGE_KEYS)
        size = sum(a.nbytes for a in images.values())
        max_n = self.cache_frames if self.cache_frames is not None else len(self._cache) + 1
        if size <= self.cache_bytes and max_n > 0:
            self._cache[key] = images
            self._cached_bytes += size
            while self._cached_bytes > self.cache_bytes or len(self._cache) > max_n:
                _, old = self._cache.popitem(last=False)
                self._cached_bytes -= sum(a.nbytes for a in old.values())
        return images

    def clear_cache(self) -> None:
        self._cache.clear()
        self._cached_bytes = 0


    # -- one view
    def _sensor_images(self, images: dict[str, np.ndarray], row: int,
                       rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The frame's images with the depth this builder's views see (``depth``; the cached frame is untouched)."""
        if self.depth == "none":
            return images
        if self.depth == "stored":
            if "depth_sensor" not in images:
                raise EpisodeError(f"shard {int(self.index.shard[row])} frame {int(self.index.frame[row])}: no "
                                   "depth_sensor image")
            return {**images, "depth": images["depth_sensor"]}
        from generator.core.sensor import simulate_depth

        return {**images, "depth": simulate_depth(images["depth"], self.index.K[row], rng, self.depth,
                                                  rgb=images.get("rgb"))}

    def _crop(self, row: int, rng: np.random.Generator) -> ViewCrop:
        ix, c = self.index, self.cfg
        images = self._sensor_images(self.read_images(int(ix.shard[row]), int(ix.frame[row])), row, rng)
        jitter = c.bbox_jitter if self.augment else 0.0
        box = relaxed_box(ix.bbox_visib[row], c.bbox_enlarge, jitter=jitter, rng=rng)
        crop = crop_view(images, ix.K[row], int(ix.inst_id[row]), box, c.crop_size, depth_max_m=c.depth_max_m,
                         estimate_normals=c.estimate_normals)
        if not crop.mask.any():
            raise EpisodeError(f"instance {int(ix.inst_id[row])} of shard {int(ix.shard[row])} frame "
                               f"{int(ix.frame[row])}: object not visible in its crop")
        return crop

    def query_view(self, row: int, rng: np.random.Generator) -> QueryView:
        """Crop the query and sample N distinct points in the crop's valid depth (object and background)."""
        crop = self._crop(row, rng)
        pix, valid = sample_points((crop.depth > 0) & crop.unique, self.cfg.num_points, rng)
        return QueryView(rgb=crop.rgb, mask=crop.mask, depth=crop.depth, uv=crop.uv, K=crop.K,
                         T_cam_obj=self.index.T_cam_obj[row].copy(), points=crop.points_at(pix),
                         normals=crop.normals_at(pix), pix=pix, valid=valid, on_obj=crop.mask.reshape(-1)[pix],
                         box=crop.box)

    def support_view(self, row: int, rng: np.random.Generator) -> SupportView:
        crop = self._crop(row, rng)
        return make_support_view(crop, self.index.T_cam_obj[row], self.cfg.num_points, rng)

    def ref(self, row: int) -> np.ndarray:
        ix = self.index
        return np.array([ix.shard[row], ix.frame[row], ix.inst_id[row]], dtype=np.int64)

    # -- one episode
    def build(self, i: int, rng: np.random.Generator) -> EpisodeNp:
        """Episode for query ``i`` (an index into ``query_rows``), all randomness from ``rng``.

        Raises:
            EpisodeError: a view gave no usable sample (the caller may try another query).
        """
        c, ix = self.cfg, self.index
        q_row = int(self.query_rows[i])
        obj_id = int(ix.obj_id[q_row])
        if obj_id not in self.obj_ids:  # split safety: never leaks an object of the other side
            raise AssertionError(f"episode query object {obj_id} is not in this builder's objects {self.obj_ids}")
        query = self.query_view(q_row, rng)

        cands = self._support_candidates(q_row)
        sel = cands[select_support_views(None, c.k_support, rng, quats=self.quats[cands],
                                         start=self._nearest_candidate(q_row, cands))]
        if not np.all(ix.obj_id[sel] == obj_id):
            raise AssertionError("support views of another object")
        supports = [self.support_view(int(r), rng) for r in sel]

        # Ground-truth correspondences in the object frame (before any deformation; see trainer.data.augment).
        T_obj_cam = invert_T(query.T_cam_obj)
        q_obj = query.points @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
        diameter = support_size(supports)
        thr = correspondence_radius(c.corr_threshold, diameter)
        # Background query points never match: the ground truth of a background point is the dustbin.
        s2q, q2s = mutual_nearest_matches_views(np.stack([s.points_obj for s in supports]), q_obj, thr,
                                                valid_supports=np.stack([s.valid for s in supports]),
                                                valid_query=query.valid & query.on_obj)

        ep = EpisodeNp(obj_id=obj_id, query=query, supports=supports, match_s2q=s2q, match_q2s=q2s,
                       query_ref=self.ref(q_row), support_ref=np.stack([self.ref(int(r)) for r in sel]),
                       diameter_m=diameter, corr_threshold_m=thr)
        if self.augment and c.deform_range > 0 and rng.random() < c.deform_prob:
            deform_episode(ep, sample_axis_scales(rng, c.deform_range))
        if self.augment and self.num_textures > 0 and rng.random() < c.texture_blend_prob:
            ep.texture_id = int(rng.integers(self.num_textures))
        return ep


def deform_episode(ep: EpisodeNp, scales: np.ndarray) -> None:
    """Apply per-axis object-frame scaling ``scales`` (3,) to an episode in place (see ``trainer.data.augment``).

    Support points/normals (object frame) and the query's on-object points/normals (camera frame, through the
    ground-truth pose) are deformed with the same factors; background query points are left where they are; poses
    and matches are unchanged (they stay valid for the deformed object).
    """
    s = np.asarray(scales, dtype=np.float64)
    for v in ep.supports:
        v.points_obj = deform_object_points(v.points_obj, s)
        v.normals_obj = deform_normals(v.normals_obj, s)
    q = ep.query
    m = q.on_obj
    R = q.T_cam_obj[:3, :3]
    q.points = q.points.copy()
    q.normals = q.normals.copy()
    q.points[m] = deform_camera_points(q.points[m], q.T_cam_obj, s)
    q.normals[m] = deform_normals(q.normals[m] @ R, s) @ R.T
    ep.deform_scales = s
