"""Typed trainer configuration: presets (``trainer/configs/*.json``) + a JSON file + ``key=value`` overrides.

A config is one dataclass per stage, collected as *sections* of ``TrainerConfig``::

    {"base": "tiny", "data": {"crop_size": 96}, "split": {"test_group": 1}}

starts from the ``tiny`` preset and overrides two values. Unknown sections or keys, wrong types and out-of-range
values are rejected with a ``ConfigError`` that names the key and lists the known ones (with a close-match hint).

Adding a stage (model, optimiser, ...) is adding a section: write a dataclass with defaults and an optional
``validate(self)`` method, and add it as a field of ``TrainerConfig`` (``model: ModelConfig =
field(default_factory=ModelConfig)``). Loading, merging, overrides, validation and ``to_dict`` pick it up without
further changes; presets that do not mention the section get its defaults.

The resolved config (``TrainerConfig.to_dict()``) is what every output saves beside itself (``save_config``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from generator import typed_config

__all__ = [
    "PRESET_DIR",
    "ConfigError",
    "BASELINES",
    "DataConfig",
    "EvalConfig",
    "ModelConfig",
    "OptimConfig",
    "SplitConfig",
    "TrainConfig",
    "TrainerConfig",
    "apply_overrides",
    "config_from_dict",
    "deep_merge",
    "load_config",
    "parse_override",
    "preset_names",
    "save_config",
    "saved_config",
]

PRESET_DIR = Path(__file__).parent / "configs"


class ConfigError(typed_config.ConfigError):
    """A config value is unknown, of the wrong type or out of range. The message names the key."""


# ``generator.typed_config`` with its default rules: close-match hints, a "comment" key, relative bases per file.
_LOADER = typed_config.ConfigLoader(PRESET_DIR, ConfigError, preset_label="trainer config")
# The shared machinery under this module's names.
_pos, _prob, _choice = _LOADER.check_positive, _LOADER.check_probability, _LOADER.check_choice
preset_names, parse_override, apply_overrides = _LOADER.preset_names, _LOADER.parse_override, _LOADER.apply_overrides
deep_merge = typed_config.deep_merge
_build = _LOADER.build


# --------------------------------------------------------------------------------------------------- sections
@dataclass
class SplitConfig:
    """Which objects are novel (test) and which are seen in training (``trainer.data.splits``).

    ``mode``: ``"modulo"`` (group = ``obj_id % num_groups``), ``"random"`` (seeded permutation cut into
    ``num_groups`` near-equal groups), ``"lists"`` (explicit ``groups``), ``"preset"`` (a named group list of
    ``trainer.data.splits.GROUP_PRESETS``, e.g. ``"linemod"``), ``"all_test"`` (every object is novel: evaluation on a
    dataset rendered from meshes never trained on). Setting ``preset`` while ``mode`` is left at its default
    ``"modulo"`` selects the preset (``--set split.preset='"linemod"'`` is enough); with ``"random"``, ``"lists"`` or
    ``"all_test"`` it is a contradiction and refused.

    Three object sets (``trainer.data.splits.Split``): ``test_group`` is the test set (reported once per
    configuration, never used for a choice); of the other groups' objects a seeded ``val_fraction`` (at least one
    when it is > 0 and two or more are left) are the validation objects, never trained on: ``fit`` validates and
    picks ``best.pt`` on them, ``trainer eval --objects val`` tunes every eval-side choice and the baselines' settings
    on them. ``val_mode``: ``"objects"`` (that), ``"images"`` (the training objects' images are cut instead: a seeded
    ``val_fraction`` of them hold the validation queries, never trained on -- for BOP folders, whose training groups
    are too few objects to give some up: FS6D fine-tunes on all of them), ``"auto"`` (images on a BOP folder,
    objects on our shards).
    """

    mode: str = "modulo"
    num_groups: int = 3
    test_group: int = 0
    seed: int = 0
    groups: list[list[int]] | None = None  # mode "lists"
    preset: str | None = None  # mode "preset"
    unlisted: str = "drop"  # objects in no group ("lists"/"preset"): "drop" | "train" | "error"
    val_fraction: float = 0.25  # of the training side's objects (or images): the validation set
    val_mode: str = "auto"  # "objects" | "images" | "auto" (images on BOP folders, objects on our shards)

    @property
    def effective_mode(self) -> str:
        """``mode``, except that a ``preset`` given with the default mode ``"modulo"`` means ``"preset"``."""
        return "preset" if self.preset and self.mode == "modulo" else self.mode

    def validate(self) -> None:
        _choice("split.mode", self.mode, ("modulo", "random", "lists", "preset", "all_test"))
        _choice("split.unlisted", self.unlisted, ("drop", "train", "error"))
        _choice("split.val_mode", self.val_mode, ("objects", "images", "auto"))
        if not 0.0 <= float(self.val_fraction) < 1.0:
            raise ConfigError(f"split.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.preset and self.mode not in ("modulo", "preset"):
            raise ConfigError(f"split.preset {self.preset!r} contradicts split.mode {self.mode!r} (a preset is its own "
                              "grouping: leave split.mode at 'modulo' or set it to 'preset')")
        if self.effective_mode in ("modulo", "random"):
            _pos("split.num_groups", self.num_groups)
            if not 0 <= self.test_group < self.num_groups:
                raise ConfigError(f"split.test_group must be in [0, {self.num_groups}), got {self.test_group}")
        if self.mode == "lists" and not self.groups:
            raise ConfigError("split.groups must be a non-empty list of object-id lists when split.mode is 'lists'")
        if self.mode == "preset" and not self.preset:
            raise ConfigError("split.preset must name a group preset when split.mode is 'preset'")


@dataclass
class DataConfig:
    """Few-shot episodes (``trainer.data.episodes`` / ``trainer.data.batch``). Sizes are per view; see the presets'
    JSON.

    Crops: a square box ``bbox_enlarge`` times the larger side of ``bbox_visib`` around its centre (FS6D §4:
    "relaxed ground-truth box"), optionally jittered in training, resampled to ``crop_size`` x ``crop_size``.
    Points: ``num_points`` per view (query: valid depth in the crop; support: inside the object mask).
    """

    crop_size: int = 128
    num_points: int = 1024
    k_support: int = 16
    support_visib_min: float = 0.6  # candidates for support views: visib_fract >= this
    query_visib_min: float = 0.3  # query instances: visib_fract >= this
    min_px_visib: int = 16  # and at least this many visible pixels (tiny objects give no usable crop)
    bbox_enlarge: float = 1.25  # crop side = enlarge * max(w, h) of bbox_visib
    bbox_jitter: float = 0.05  # training: centre shift and side scale jitter, fraction of the side
    support_exclude_same_scene: bool = False  # True: supports never come from the query's scene
    # How an episode's k support views start (fit's episodes only; eval picks its own, FS6D's protocol): "random"
    # = farthest rotation sampling from a random candidate; "nearest" = from the candidate nearest in rotation to
    # the query (another scene's when there is one), so every episode holds the pair a k = 16 test set would hold
    # (its nearest view) beside far ones that teach the dustbin.
    support_start: str = "random"
    corr_threshold: float = 0.02  # correspondence radius as a fraction of the object diameter
    texture_blend_prob: float = 0.5  # per episode (query and supports share the texture, FS6D §3.2)
    texture_size: int = 256  # textures are resampled to this square size in the bank
    # Blend textures from this image folder (jpg/png, recursive; e.g. COCO train2017) instead of the built-in pool
    # (the offline default, None): streamed from disk, each loader worker keeping at most texture_cache_mb of them.
    texture_dir: str | None = None
    texture_cache_mb: float = 64.0
    deform_range: float = 0.2  # per-axis scale factors in [1 - r, 1 + r] (FS-Net box-cage deformation)
    deform_prob: float = 0.5
    depth_max_m: float = 10.0  # depths beyond this are treated as invalid
    # Without a normal pass (BOP datasets; our shards unless output.normals): the points' normals estimated from the
    # depth image (trainer.geometry.normals, as FFB6D does); false: zeros (what every run before this key had, so
    # saved configs without it read as false: saved_config).
    estimate_normals: bool = True
    # Decoded frames kept per loader worker (an LRU by bytes, keyed by (shard, frame)): episodes share frames (the
    # supports of an object come from the same few images). 0 = no cache.
    frame_cache_mb: float = 256.0
    # The backbone's neighbourhoods (kNN per stage, fusion) computed in the loader's workers with a k-d tree
    # (trainer.model.neighbours) instead of on every forward; false: the backbone computes them (torch cdist).
    loader_neighbours: bool = True
    # The depth episodes see (generator.core.sensor): "none" = the exact rendered depth; "kinect" / "xtion" = that
    # sensor simulated online from it (seeded by the episode); "stored" = the frames' depth_sensor image. Never on BOP
    # folders (their depth already comes from a real sensor, or is kept exact there: trainer.data.episodes).
    depth_sensor: str = "none"

    def validate(self) -> None:
        _choice("data.depth_sensor", self.depth_sensor, ("none", "kinect", "xtion", "stored"))
        for name in ("crop_size", "num_points", "k_support", "texture_size", "depth_max_m", "texture_cache_mb"):
            _pos(f"data.{name}", getattr(self, name))
        for name in ("support_visib_min", "query_visib_min", "texture_blend_prob", "deform_prob"):
            _prob(f"data.{name}", getattr(self, name))
        if self.texture_dir is not None and not self.texture_dir.strip():
            raise ConfigError("data.texture_dir must be a folder or null (the built-in texture pool), got ''")
        if self.min_px_visib < 1:
            raise ConfigError(f"data.min_px_visib must be >= 1, got {self.min_px_visib}")
        if not self.frame_cache_mb >= 0:
            raise ConfigError(f"data.frame_cache_mb must be >= 0 (0: no frame cache), got {self.frame_cache_mb}")
        if self.bbox_enlarge < 1.0:
            raise ConfigError(f"data.bbox_enlarge must be >= 1 (a relaxed box), got {self.bbox_enlarge}")
        if not 0.0 <= self.bbox_jitter < 0.5:
            raise ConfigError(f"data.bbox_jitter must be in [0, 0.5), got {self.bbox_jitter}")
        _pos("data.corr_threshold", self.corr_threshold)
        _choice("data.support_start", self.support_start, ("random", "nearest"))
        if not 0.0 <= self.deform_range < 1.0:
            raise ConfigError(f"data.deform_range must be in [0, 1), got {self.deform_range}")


@dataclass
class ModelConfig:
    """FS6D-DPM network (``trainer.model.net``): FFB6D-style backbone, dense-prototype transformer, Sinkhorn matching.

    Backbone (``trainer.model.backbone``, FFB6D, He et al., CVPR 2021): a ResNet-style CNN encoder-decoder on the RGB
    crop (``cnn_widths`` / ``cnn_depths`` per stage; stage s works at stride ``2 ** (s + 1)``) and a RandLA-Net point
    encoder-decoder (``point_widths`` per stage, ``point_ratio`` sub-sampling between stages, ``knn`` neighbours), with
    bidirectional pixel<->point fusion after every encoder and decoder stage (``fusion_knn``: the nearest points each
    pixel pools from; ``fusion``: ``"image"`` = nearest in the image, each point reads its own pixel's cell, ``"3d"`` =
    FFB6D's neighbourhoods in 3D: a point max-pools the cells of its ``fusion_knn`` nearest points in 3D, a cell the 3D
    neighbours of its nearest point, so silhouettes do not mix object and background). Both lists need the same length.
    ``feat_dim``: the per-point descriptor width. Geometry is frame-agnostic (``geom_scale``: ``"diameter"`` divides the
    centred cloud by the object's size, as its support views give it: never the CAD's). ``point_descriptors="fpfh"``
    adds each point's FPFH (``trainer.model.fpfh``, rotation invariant; needs normals: a normal pass or
    ``data.estimate_normals``) to the point net's inputs, one block of 33 per entry of ``fpfh_knn``: 0 = over the
    backbone's stage-0 neighbourhoods (``knn``), n > 0 = over the view's n nearest valid points in 3D (a coarser scale
    of the surface).

    Dense prototypes (FS6D §3.3, LoFTR's linear-attention encoder): ``attention_layers`` of ``"self"`` / ``"cross"``
    with ``num_heads`` heads. Matching (FS6D §3.3.4, SuperGlue): ``sinkhorn_iters`` Sinkhorn iterations with a learned
    dustbin score (``dustbin_init``); ``sinkhorn_impl``: ``"matvec"`` (the default: the iterations as matrix-vector
    products with one exp and an analytic backward pass; a Sinkhorn's forward + backward 4x faster than ``"log"`` at 10
    iterations and 256 points on one CPU thread, and the memory of two matrices instead of one per iteration) or
    ``"log"`` (SuperGlue's log-sum-exps with autograd through every iteration; equal up to float32 rounding; the default
    before; a checkpoint whose config names it keeps it); ``sinkhorn_checkpoint`` recomputes the log-space iterations in
    backward (memory ~ one iteration instead of all; for large point counts; ``"log"`` only). ``head``: ``"pairs"``
    (FS6D's layout) = after the leading self layers, every (query, support view) pair runs the remaining layers on its
    own, the query's copy once per pair; ``"union"`` = the query is one set updated once per layer: a cross layer
    updates each view from the query (as in a pair) and then the query from the union of all k updated views' points, a
    self layer the query once; the k views' updates, scores and Sinkhorns stay per view. With k = 1 both are the same
    network; with k views the query side costs once instead of k times (eval, predict at 16 views). ``"oneway"`` = cross
    layers update the query only, from the union of all k views' points; the views see only themselves (their self
    layers), so their whole side -- features and final descriptors -- depends on the object's support views alone and
    eval / predict compute it once per object: per query only the query's own layers, the k score matrices and Sinkhorns
    remain (``DensePrototypeTransformer.support_path`` / ``query_path``). ``match_points``: how many of each view's
    points (the first M, a uniform random subset) go through attention and matching (0 = all; the backbone always sees
    all). ``match_threshold``: probability threshold of ``trainer.model.matching.predict_matches``; ``match_top_k`` > 0
    keeps, per (query, support view) pair, only the k most probable of the matches that pass it (0 = all).
    ``match_probability``: what a mutual match's probability is, for the threshold and ``match_top_k``: ``"pair"`` = its
    entry of its (query, view) pair's assignment (SuperGlue, FS6D); ``"consensus"`` = the probability that all k support
    views of the episode together give its place on the object (the mass of the mixture of the k views' assignments of
    its query point within the correspondence radius of its support point, in the object frame the views share:
    ``trainer.model.matching.view_consensus``; ours). Inference only: the loss never reads it. ``match_loss_balance``: 0
    = SuperGlue's NLL, one mean over all ground-truth terms (matched pairs and dustbin assignments); w in (0, 1) = ``w *
    mean(matched terms) + (1 - w) * mean(dustbin terms)``, which weights the (often few) matched pairs up
    (``trainer.model.net.matching_loss``). ``unmatched_margin``: points without a ground-truth partner but within this
    many correspondence radii of the other view's points are left out of the loss (SuperGlue's ignore band between its
    matched and unmatched thresholds; 1 = none left out). ``match_positives``: ``"exact"`` = a matched point's loss term
    is its ground-truth partner's probability (SuperGlue); ``"radius"`` = the probability mass on every on-object query
    point within the correspondence radius of its true position (what the precision metric counts as correct;
    ``trainer.model.net.matching_loss``).
    """

    cnn_widths: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    cnn_depths: list[int] = field(default_factory=lambda: [2, 2, 2, 2])
    point_widths: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    point_ratio: int = 4
    knn: int = 16
    fusion_knn: int = 3
    fusion: str = "image"  # "3d": the fusion's neighbourhoods in 3D (FFB6D), see trainer.model.backbone
    use_rgb_points: bool = True
    use_normals: bool = True
    point_descriptors: str = "none"  # "fpfh": FPFH of each point's neighbourhood as 33 more inputs (trainer.model.fpfh)
    fpfh_knn: list[int] = field(default_factory=lambda: [0])  # FPFH scales: 0 = stage-0 kNN, n = the n nearest points
    geom_scale: str = "diameter"
    feat_dim: int = 128
    num_heads: int = 4
    attention_layers: list[str] = field(default_factory=lambda: ["self", "cross", "self"])
    sinkhorn_iters: int = 50
    sinkhorn_checkpoint: bool = True
    sinkhorn_impl: str = "matvec"  # "log": SuperGlue's log-space iterations (trainer.model.matching)
    head: str = "pairs"  # "union": the query is updated once from all k views' points (see the docstring)
    dustbin_init: float = 1.0
    match_points: int = 0
    match_threshold: float = 0.2
    match_top_k: int = 0
    match_probability: str = "pair"  # "consensus": a match's probability from all k views (see the docstring)
    match_loss_balance: float = 0.0
    unmatched_margin: float = 1.0
    match_positives: str = "exact"

    def validate(self) -> None:
        if not self.cnn_widths or len(self.cnn_widths) != len(self.point_widths):
            raise ConfigError(f"model.cnn_widths and model.point_widths need the same non-zero length (one entry per "
                              f"fusion stage), got {self.cnn_widths} and {self.point_widths}")
        if len(self.cnn_depths) != len(self.cnn_widths):
            raise ConfigError(f"model.cnn_depths needs one entry per stage ({len(self.cnn_widths)}), "
                              f"got {self.cnn_depths}")
        for i, w in enumerate(self.cnn_widths):
            _pos(f"model.cnn_widths[{i}]", w)
            _pos(f"model.cnn_depths[{i}]", self.cnn_depths[i])
        for i, w in enumerate(self.point_widths):
            if w < 4 or w % 4:
                raise ConfigError(f"model.point_widths[{i}] must be a positive multiple of 4, got {w}")
        for name in ("point_ratio", "knn", "fusion_knn", "feat_dim", "num_heads", "sinkhorn_iters"):
            _pos(f"model.{name}", getattr(self, name))
        if self.feat_dim % self.num_heads:
            raise ConfigError(f"model.feat_dim ({self.feat_dim}) must be divisible by model.num_heads "
                              f"({self.num_heads})")
        if not self.attention_layers:
            raise ConfigError("model.attention_layers must list at least one of 'self' / 'cross'")
        for i, n in enumerate(self.attention_layers):
            _choice(f"model.attention_layers[{i}]", n, ("self", "cross"))
        _choice("model.geom_scale", self.geom_scale, ("diameter", "none"))
        _choice("model.sinkhorn_impl", self.sinkhorn_impl, ("log", "matvec"))
        _choice("model.head", self.head, ("pairs", "union", "oneway"))
        _choice("model.point_descriptors", self.point_descriptors, ("none", "fpfh"))
        _choice("model.fusion", self.fusion, ("image", "3d"))
        if not self.fpfh_knn or any(int(n) < 0 or int(n) != n for n in self.fpfh_knn):
            raise ConfigError(f"model.fpfh_knn must list integers >= 0 (0 = the stage-0 neighbourhoods), "
                              f"got {self.fpfh_knn}")
        if self.match_points < 0:
            raise ConfigError(f"model.match_points must be >= 0 (0 = all points), got {self.match_points}")
        _prob("model.match_threshold", self.match_threshold)
        _choice("model.match_probability", self.match_probability, ("pair", "consensus"))
        if self.match_top_k < 0:
            raise ConfigError(f"model.match_top_k must be >= 0 (0 = every match above the threshold), got "
                              f"{self.match_top_k}")
        if not 0.0 <= self.match_loss_balance < 1.0:
            raise ConfigError(f"model.match_loss_balance must be in [0, 1), got {self.match_loss_balance}")
        _choice("model.match_positives", self.match_positives, ("exact", "radius"))
        if not self.unmatched_margin >= 1.0:
            raise ConfigError(f"model.unmatched_margin must be >= 1 (1 = no ignore band), got {self.unmatched_margin}")


@dataclass
class OptimConfig:
    """AdamW and the learning-rate schedule (``trainer.fit.get_lr``: linear warmup, then cosine to ``min_lr`` at
    ``max_steps``, as in nanoGPT). ``max_steps`` is also where training stops unless ``fit --steps`` stops earlier.
    Weight decay applies to weight matrices / conv kernels only (biases and norms are not decayed)."""

    lr: float = 1e-3
    min_lr: float = 1e-5
    warmup_steps: int = 1000
    max_steps: int = 100000
    weight_decay: float = 0.01
    beta1: float = 0.9
    beta2: float = 0.999
    grad_clip: float = 1.0  # max global grad norm, 0 = off

    def validate(self) -> None:
        _pos("optim.lr", self.lr)
        if not 0.0 <= self.min_lr <= self.lr:
            raise ConfigError(f"optim.min_lr must be in [0, optim.lr], got {self.min_lr}")
        if self.warmup_steps < 0 or self.max_steps < 0:
            raise ConfigError(f"optim.warmup_steps and optim.max_steps must be >= 0, got {self.warmup_steps}, "
                              f"{self.max_steps}")
        for name in ("beta1", "beta2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"optim.{name} must be in [0, 1), got {getattr(self, name)}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError("optim.weight_decay and optim.grad_clip must be >= 0")


@dataclass
class TrainConfig:
    """The loop of ``trainer.fit``: batch size (episodes per step and per process), loader workers, intervals in
    steps, validation size (``eval_episodes``: a seeded sample of the held-out episodes, ``fit.validation_indices``),
    mixed precision (``amp``: ``"auto"`` = bf16 where the GPU supports it else fp16; CPU runs are always float32)
    and the metric ``best.pt`` tracks (``"f1"``, ``"precision"``, ``"recall"`` of the validation matches, or
    ``"loss"``; ties go to the lower validation loss). ``eval_augment``: validate on held-out episodes drawn with
    the training augmentations (texture blending, box jitter, deformation; the same draws at every validation) --
    for synthetic objects with no texture of their own, whose plain views are featureless."""

    batch_size: int = 4
    workers: int = 2
    log_every: int = 10
    eval_every: int = 2000
    eval_episodes: int = 128
    eval_at_start: bool = True
    eval_augment: bool = False  # validation episodes drawn like training ones (textures, jitter; fixed draws)
    ckpt_every: int = 1000
    amp: str = "auto"
    best_metric: str = "f1"

    def validate(self) -> None:
        for name in ("batch_size", "log_every", "eval_every", "eval_episodes", "ckpt_every"):
            _pos(f"train.{name}", getattr(self, name))
        if self.workers < 0:
            raise ConfigError(f"train.workers must be >= 0, got {self.workers}")
        _choice("train.amp", self.amp, ("auto", "bf16", "fp16", "off"))
        _choice("train.best_metric", self.best_metric, ("f1", "precision", "recall", "loss"))


@dataclass
class EvalConfig:
    """``python -m trainer eval`` (and ``predict``): every setting in one place; each eval flag is an alias of one
    key (``--k`` = ``eval.k_support``, ``--select`` = ``eval.select``, ...; ``--set eval.KEY=VALUE`` works too).
    Training's ``data.k_support`` is a separate setting (the views of a training episode).

    Object sets (``objects``): ``"test"`` (the split's test objects: evaluated once per configuration, never
    used for a choice), ``"val"`` (the validation objects: where every eval-side choice and each baseline's
    settings are decided, ``sweep``), ``"all"`` (every object of the dataset is novel: a dataset rendered from
    meshes never trained on). Sizes and thresholds: fractions of the object's size as its support views give it
    (``support_size``); the CAD model is read for the metrics only (surface samples, ``model_points`` of them,
    and its diameter for ADD-0.1d).
    """

    objects: str = "test"
    k_support: int = 16  # FS6D §4: 16 support views per object
    ransac_iters: int = 1000
    ransac_threshold: float = 0.04  # inlier distance as a fraction of the object's support-view size
    icp: bool = False  # also report "<method>+icp" (the same poses refined by ICP) as a separate row
    icp_max_dist: float = 0.02  # fraction of the object's support-view size
    baselines: list[str] = field(default_factory=lambda: ["tp_ub", "gt_matches", "fpfh", "fpfh_crop"])
    max_queries_per_object: int | None = None  # a seeded sample of this many of the object's queries
    model_points: int = 2000  # metric points per object: seeded, area-weighted samples of the CAD surface
    seed: int = 0
    batch_size: int = 4  # queries of one object per network / solver call
    # "best": one RANSAC pose per support view, the one of minimum alignment loss wins (FS6D §3.3.5: "we can obtain
    # K predicted pose parameters along with their losses. We select the one with minimum loss"); "pooled": one
    # RANSAC over the matches of all K views together (one correspondence set), not the paper's rule.
    views: str = "best"
    # How "best" ranks the K views' poses: "loss" = their own correspondences' alignment loss (FS6D §3.3.5);
    # "fitness" = the whole object's points (all K views) moved by each pose onto the query's crop points, mean
    # truncated distance at ransac_threshold (trainer.geometry.pose_result.select_by_fitness).
    select: str = "loss"
    # The FPFH baseline's voxel: the object's support-view size / this (normal radius 2 voxels, feature radius 5).
    fpfh_voxel_div: float = 20.0
    fpfh_crop_voxel_div: float = 20.0  # the same for FPFH on the method's crop (every crop point)
    sweep: bool = False  # on validation objects: try every eval-side option and baseline setting, write tuned.json
    # The depth of queries and supports alike: "exact", or "sensor" (the frames' depth_sensor image where they have
    # one, else sensor_model simulated online, seeded; never on BOP folders' real images).
    depth: str = "exact"
    sensor_model: str = "kinect"
    # The FPFH voxels a validation sweep tries: divisors of the object's support-view size (voxel = size / divisor)
    fpfh_sweep: list[float] = field(default_factory=lambda: [10.0, 15.0, 20.0, 25.0, 30.0, 40.0])
    support_split: str | None = None  # BOP folders: None = the protocol's default (trainer.eval.paper.DEFAULT_SPLITS)
    query_split: str | None = None
    targets: str = "auto"  # "auto" (BOP19 targets where the query split has them), "bop19", "all"
    symmetric_from: str = "auto"  # "auto" (the paper's set for LineMOD / YCB-V, else models_info; our shards:
    # dataset.json's symmetry, else detected), "paper", "models_info", "detect" (from the CAD models), "none"
    protocol: str = "auto"  # "auto" (from the BOP folder's name: lm, ycbv), "linemod", "ycbv", "none"

    def validate(self) -> None:
        _choice("eval.objects", self.objects, ("test", "val", "all"))
        _choice("eval.depth", self.depth, ("exact", "sensor"))
        _choice("eval.sensor_model", self.sensor_model, ("kinect", "xtion"))
        mq = 1 if self.max_queries_per_object is None else self.max_queries_per_object
        for name, v, lo, hi in (("k_support (--k)", self.k_support, 1, 64), ("ransac_iters", self.ransac_iters, 1,
                                10**6), ("batch_size", self.batch_size, 1, 1024), ("model_points", self.model_points,
                                1, 10**6), ("max_queries_per_object (--max-queries)", mq, 1, 10**7),
                                ("fpfh_voxel_div", self.fpfh_voxel_div, 1, 1000),
                                ("fpfh_crop_voxel_div", self.fpfh_crop_voxel_div, 1, 1000),
                                ("ransac_threshold", self.ransac_threshold, 1e-9, 10),
                                ("icp_max_dist", self.icp_max_dist, 1e-9, 10)):
            if not lo <= v <= hi:
                raise ConfigError(f"eval.{name} must be in [{lo:g}, {hi:g}], got {v}")
        if not self.fpfh_sweep or not all(1 <= float(v) <= 1000 for v in self.fpfh_sweep):
            raise ConfigError(f"eval.fpfh_sweep must be a non-empty list of divisors in [1, 1000], got "
                              f"{self.fpfh_sweep}")
        unknown = sorted(set(self.baselines) - set(BASELINES))
        if unknown:
            raise ConfigError(f"eval.baselines (--baselines): unknown {unknown} (known: {', '.join(BASELINES)})")
        _choice("eval.views", self.views, ("best", "pooled"))
        _choice("eval.select", self.select, ("loss", "fitness"))
        _choice("eval.targets", self.targets, ("auto", "bop19", "all"))
        _choice("eval.symmetric_from", self.symmetric_from, ("auto", "paper", "models_info", "detect", "none"))
        _choice("eval.protocol", self.protocol, ("auto", "linemod", "ycbv", "none"))


#: The baselines ``trainer eval`` can put in its table, and what each receives beyond the method's inputs.
BASELINES = {
    "tp_ub": "TP-UB, an oracle: the support view whose rotation is nearest the query's ground truth, translated by "
             "the shift between its points' centre and the query's ground-truth-mask points' centre",
    "gt_matches": "our RANSAC solver on ground-truth matches (an upper bound of what matching can give)",
    "fpfh": "Open3D FPFH + RANSAC, no ICP, from the merged support points to the query's points inside the "
            "ground-truth mask (given the query's segmentation)",
    "fpfh_crop": "Open3D FPFH + RANSAC, no ICP, from the merged support points to every point of the method's crop "
                 "(the method's own input)",
}


@dataclass
class TrainerConfig(typed_config.ConfigRoot):
    """All sections. Add a stage by adding a dataclass field here (see the module docstring)."""

    name: str = "default"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def validate(self) -> TrainerConfig:
        self.validate_sections()
        return self


def load_config(
    name_or_file: str | Path = "default",
    overrides: list[str] | dict[str, Any] | None = None,
) -> TrainerConfig:
    """Resolve a preset name or JSON file (with ``base`` chains) plus overrides, then validate.

    Args:
        name_or_file: a preset name (``tiny``, ``default``, ``paper``) or a path to a JSON file.
        overrides: ``["data.crop_size=64", ...]`` strings or a nested dict merged on top.
    """
    return config_from_dict(_LOADER.resolve(name_or_file, overrides))


#: Keys added after runs were saved, with the value that reproduces such a run (not today's default): a saved config
#: (``RUN/config.json``, a checkpoint's ``config``) lacking one meant that value.
SAVED_BEFORE_KEY: dict[tuple[str, str], Any] = {("data", "estimate_normals"): False,
                                                 # runs before validation objects validated on the test objects
                                                 ("split", "val_fraction"): 0.0}


def saved_config(d: dict[str, Any]) -> TrainerConfig:
    """A run's saved, resolved config (a checkpoint's ``config``) as a ``TrainerConfig``: keys the run predates get
    the value it ran with (``SAVED_BEFORE_KEY``), every other missing key its default."""
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    for (section, key), value in SAVED_BEFORE_KEY.items():
        d.setdefault(section, {}).setdefault(key, value)
    return config_from_dict(d)


def config_from_dict(d: dict[str, Any]) -> TrainerConfig:
    """Build and validate a ``TrainerConfig`` from a (resolved) dict, e.g. one saved beside a run."""
    return _LOADER.build(TrainerConfig, d).validate()


def save_config(cfg: TrainerConfig, path: str | Path) -> None:
    """Write the resolved config as JSON (what every output keeps beside itself)."""
    Path(path).write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
