"""The torch side of the data: an ``Episode`` of tensors, a ``Dataset`` of episodes, ``collate`` and ``make_loader``.

Shapes (one item; ``collate`` adds a leading batch dimension B to every field). S = ``data.crop_size``,
N = ``data.num_points``, k = ``data.k_support``:

=======================  =============  =========  ===============================================================
field                    shape          dtype      meaning
=======================  =============  =========  ===============================================================
``obj_id``               ()             int64      the episode's object
``query_rgb``            (3, S, S)      float32    crop, ImageNet-normalised (after texture blending)
``query_points``         (N, 3)         float32    camera frame, metres (object and background)
``query_normals``        (N, 3)         float32    camera frame (0 without a normal pass)
``query_pix``            (N,)           int64      flat index ``r * S + c`` of each point's crop pixel
``query_valid``          (N,)           bool       False = padding (fewer valid pixels than N)
``query_on_obj``         (N,)           bool       the point is on the object (segmentation target)
``T_cam_obj``            (4, 4)         float32    the query's ground-truth pose
``support_rgb``          (k, 3, S, S)   float32    like the query
``support_points``       (k, N, 3)      float32    OBJECT frame (inside the object mask)
``support_normals``      (k, N, 3)      float32    object frame
``support_pix``          (k, N)         int64
``support_valid``        (k, N)         bool
``support_T_cam_obj``    (k, 4, 4)      float32    the support views' poses
``match_s2q``            (k, N)         int64      query index matched to support point i of view v, -1 = dustbin
``match_q2s``            (k, N)         int64      support index (in view v) matched to query point j, -1 = dustbin
``query_ref``            (3,)           int64      (shard, frame, inst_id) of the query
``support_ref``          (k, 3)         int64
``deform_scales``        (3,)           float32    per-axis deformation applied (ones = none)
``texture_id``           ()             int64      blended texture, -1 = none
``diameter_m``           ()             float32
``corr_threshold_m``     ()             float32
``neighbours``           dict or None              the backbone's neighbourhoods of the 1 + k views (query first),
                                                   ``trainer.model.neighbours.view_neighbours``' keys, each
                                                   (1 + k, ...) int32; None when the dataset was given no
                                                   ``NeighbourSpec`` (the backbone then computes them)
=======================  =============  =========  ===============================================================

An episode carries what the model, the loss, validation and eval read; the crops' depth, UV, mask and intrinsics
stay in the workers (texture blending uses UV and mask there, ``episode_to_tensors``; ``EpisodeDataset.episode_np``
has them all for inspection).

Randomness: item ``i`` of epoch ``e`` uses ``make_rng(seed, e, i)`` (augmenting datasets) or ``make_rng(seed, i)``
(evaluation), so an episode depends neither on the number of workers nor on which worker builds it;
``make_loader`` seeds the shuffling with a ``torch.Generator`` and each worker's global numpy/random/torch state
from it (``worker_init_fn``), for any library code that uses global RNGs.
"""

from __future__ import annotations

import dataclasses
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset

from generator.core.conventions import make_rng
from trainer.config import DataConfig, TrainerConfig
from trainer.data.augment import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    FolderTextureBank,
    TextureBank,
    blend_episode_textures,
)
from trainer.data.episodes import EpisodeBuilder, EpisodeNp
from trainer.data.splits import Split, make_split
from trainer.data.views import EpisodeError
from trainer.model.neighbours import NeighbourSpec, view_neighbours

__all__ = [
    "Episode",
    "EpisodeDataset",
    "episode_neighbours",
    "collate",
    "episode_to_tensors",
    "make_episode_datasets",
    "LOADER_TIMEOUT_S",
    "make_loader",
    "worker_init_fn",
]


@dataclass
class Episode:
    """One episode (or a batch of them, after ``collate``) as tensors; see the module docstring for shapes."""

    obj_id: torch.Tensor
    query_rgb: torch.Tensor
    query_points: torch.Tensor
    query_normals: torch.Tensor
    query_pix: torch.Tensor
    query_valid: torch.Tensor
    query_on_obj: torch.Tensor
    T_cam_obj: torch.Tensor
    support_rgb: torch.Tensor
    support_points: torch.Tensor
    support_normals: torch.Tensor
    support_pix: torch.Tensor
    support_valid: torch.Tensor
    support_T_cam_obj: torch.Tensor  # noqa: N815 (T_a_b pose naming, generator.core.conventions)
    match_s2q: torch.Tensor
    match_q2s: torch.Tensor
    query_ref: torch.Tensor
    support_ref: torch.Tensor
    deform_scales: torch.Tensor
    texture_id: torch.Tensor
    diameter_m: torch.Tensor
    corr_threshold_m: torch.Tensor
    neighbours: dict[str, torch.Tensor] | None = None

    def fields(self) -> dict[str, torch.Tensor]:
        """The tensor fields (``neighbours`` apart)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "neighbours"}

    def _map(self, fn) -> Episode:
        nb = None if self.neighbours is None else {k: fn(v) for k, v in self.neighbours.items()}
        return Episode(**{k: fn(v) for k, v in self.fields().items()}, neighbours=nb)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Episode:
        return self._map(lambda v: v.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Episode:  # called by DataLoader(pin_memory=True)
        return self._map(lambda v: v.pin_memory())

    def shapes(self) -> dict[str, tuple[int, ...]]:
        out = {k: tuple(v.shape) for k, v in self.fields().items()}
        out.update({f"neighbours.{k}": tuple(v.shape) for k, v in (self.neighbours or {}).items()})
        return out


#: ImageNet normalisation of uint8 RGB in one multiply-add: x / 255 / std - mean / std.
_RGB_SCALE = (1.0 / (255.0 * np.asarray(IMAGENET_STD))).astype(np.float32)
_RGB_SHIFT = (np.asarray(IMAGENET_MEAN) / np.asarray(IMAGENET_STD)).astype(np.float32)


def _t(a: Any, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a)).to(dtype)


def episode_neighbours(ep: EpisodeNp, spec: NeighbourSpec) -> dict[str, torch.Tensor]:
    """The backbone's neighbourhoods of the episode's 1 + k views (query first), ``trainer.model.neighbours``: each
    view in its own frame (query: camera, support: object; the backbone's frame-agnostic geometry has the same
    neighbours)."""
    S = ep.query.rgb.shape[0]
    views = [(ep.query.points, ep.query.pix, ep.query.valid)] + [(s.points_obj, s.pix, s.valid) for s in ep.supports]
    per = [view_neighbours(p, x, v, S, spec) for p, x, v in views]
    return {k: torch.from_numpy(np.stack([d[k] for d in per])) for k in per[0]}


def episode_to_tensors(ep: EpisodeNp, bank: TextureBank | FolderTextureBank | None = None,
                       neighbours: NeighbourSpec | None = None) -> Episode:
    """``EpisodeNp`` -> ``Episode``: stack the views, blend the texture ``ep.texture_id`` (if any) into the object's
    pixels of every view, normalise RGB with ImageNet statistics; with ``neighbours``, the backbone's
    neighbourhoods of every view (``episode_neighbours``)."""
    sup = ep.supports
    rgb = np.stack([ep.query.rgb] + [s.rgb for s in sup])  # (1 + k, S, S, 3) uint8
    # ImageNet normalisation in numpy (torch element-wise ops on small tensors are slow in a main process whose
    # intra-op threads compete with the training loop; DataLoader workers run torch single-threaded anyway).
    x = rgb.astype(np.float32)  # (1 + k, S, S, 3)
    x *= _RGB_SCALE
    x -= _RGB_SHIFT
    rgb_t = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))  # (1 + k, 3, S, S)
    if ep.texture_id >= 0:
        if bank is None:
            raise ValueError("episode asks for texture blending but no texture bank was given")
        # Blend in normalised space with a normalised texture: the per-channel affine map commutes with the
        # bilinear lookup, and pixels outside the mask stay bit for bit what they were.
        uv_t = torch.from_numpy(np.stack([ep.query.uv] + [s.uv for s in sup]))  # (1 + k, S, S, 2)
        mask_t = torch.from_numpy(np.stack([ep.query.mask] + [s.mask for s in sup]))  # (1 + k, S, S)
        rgb_t = blend_episode_textures(rgb_t[None], uv_t[None], mask_t[None], bank.normalized(),
                                       torch.tensor([ep.texture_id]), torch.tensor([True]))[0]
    f32, i64 = torch.float32, torch.int64
    return Episode(
        obj_id=torch.tensor(ep.obj_id, dtype=i64),
        query_rgb=rgb_t[0],
        query_points=_t(ep.query.points, f32),
        query_normals=_t(ep.query.normals, f32),
        query_pix=_t(ep.query.pix, i64),
        query_valid=_t(ep.query.valid, torch.bool),
        query_on_obj=_t(ep.query.on_obj, torch.bool),
        T_cam_obj=_t(ep.query.T_cam_obj, f32),
        support_rgb=rgb_t[1:],
        support_points=_t(np.stack([s.points_obj for s in sup]), f32),
        support_normals=_t(np.stack([s.normals_obj for s in sup]), f32),
        support_pix=_t(np.stack([s.pix for s in sup]), i64),
        support_valid=_t(np.stack([s.valid for s in sup]), torch.bool),
        support_T_cam_obj=_t(np.stack([s.T_cam_obj for s in sup]), f32),
        match_s2q=_t(ep.match_s2q, i64),
        match_q2s=_t(ep.match_q2s, i64),
        query_ref=_t(ep.query_ref, i64),
        support_ref=_t(ep.support_ref, i64),
        deform_scales=_t(ep.deform_scales, f32),
        texture_id=torch.tensor(ep.texture_id, dtype=i64),
        diameter_m=torch.tensor(ep.diameter_m, dtype=f32),
        corr_threshold_m=torch.tensor(ep.corr_threshold_m, dtype=f32),
        neighbours=None if neighbours is None else episode_neighbours(ep, neighbours),
    )


def collate(items: list[Episode]) -> Episode:
    """Stack episodes into a batch (a leading B on every field). All items must share S, N and k."""
    if not items:
        raise ValueError("collate: empty batch")
    out = {}
    for name in items[0].fields():
        vals = [getattr(it, name) for it in items]
        shapes = {tuple(v.shape) for v in vals}
        if len(shapes) != 1:
            raise ValueError(f"collate: field {name!r} has different shapes in one batch: {sorted(shapes)}")
        out[name] = torch.stack(vals)
    nbs = [it.neighbours for it in items]
    if any(nb is None for nb in nbs) and not all(nb is None for nb in nbs):
        raise ValueError("collate: some episodes of the batch carry neighbourhoods, others do not")
    nb = None if nbs[0] is None else {k: torch.stack([n[k] for n in nbs]) for k in nbs[0]}
    return Episode(**out, neighbours=nb)


class EpisodeDataset(TorchDataset):
    """Few-shot episodes of one side of a split (``trainer.data.splits``): item i = query instance i + k supports.

    Args:
        root: dataset folder. cfg: ``DataConfig``. obj_ids: the split side's objects (``split.obj_ids(stage)``).
        augment: training randomness (jitter, deformation, texture blending); defaults to on.
        textures: a ``TextureBank`` (or None: no texture blending).
        seed: base seed of every item's RNG. max_retries: other queries tried when a view is unusable.
        split: for a BOP dataset folder, the split to read (e.g. ``train``).
        neighbours: the backbone's neighbourhood rules (``NeighbourSpec.from_model_config(cfg.model)``): episodes
            then carry every view's neighbourhoods, computed here (in the loader's workers) instead of on every
            forward; None: episodes carry none.
        images: held-out validation images (``EpisodeBuilder``'s ``images``): ``("train", ValImages)`` or
            ``("val", ValImages)``; None: every image of the objects.

    The dataset folder is opened lazily in each worker process; nothing open is pickled.
    """

    def __init__(self, root: str | Path, cfg: DataConfig, obj_ids: tuple[int, ...] | list[int], *,
                 augment: bool = True, textures: TextureBank | FolderTextureBank | None = None, seed: int = 0,
                 max_retries: int = 8, cache_frames: int | None = None, split: str | None = None,
                 neighbours: NeighbourSpec | None = None, images: tuple[str, Any] | None = None) -> None:
        self.cfg = cfg
        self.textures = textures
        self.seed = int(seed)
        self.augment = bool(augment)
        self.max_retries = int(max_retries)
        self.epoch = 0
        self.neighbours = neighbours
        self.builder = EpisodeBuilder(root, cfg, obj_ids, augment=augment,
                                      num_textures=len(textures) if textures is not None else 0,
                                      cache_frames=cache_frames, split=split, images=images)

    def __len__(self) -> int:
        return len(self.builder)

    def set_epoch(self, epoch: int) -> None:
        """New augmentation draws each epoch (call before iterating; workers copy the dataset per epoch unless
        ``persistent_workers``)."""
        self.epoch = int(epoch)

    def rng(self, i: int, epoch: int | None = None) -> np.random.Generator:
        e = self.epoch if epoch is None else int(epoch)
        return make_rng(self.seed, e, i) if self.augment else make_rng(self.seed, i)

    def episode_np(self, i: int, epoch: int | None = None) -> EpisodeNp:
        """Episode ``i`` of ``epoch`` (default: the one ``set_epoch`` set) in numpy."""
        if not 0 <= i < len(self):
            raise IndexError(f"episode {i} out of range ({len(self)})")
        rng = self.rng(i, epoch)
        j = i
        for attempt in range(self.max_retries + 1):
            try:
                return self.builder.build(j, rng)
            except EpisodeError:
                if attempt == self.max_retries:
                    raise
                j = int(rng.integers(len(self)))  # another query, drawn from the same stream (deterministic)
        raise AssertionError("unreachable")

    def __getitem__(self, i: int | tuple[int, int]) -> Episode:
        """Item ``i``, or ``(epoch, i)``: episode i of that epoch, whatever ``set_epoch`` said (what a sampler
        spanning epochs gives persistent workers, ``trainer.fit.train_batches``)."""
        epoch, i = (None, i) if np.isscalar(i) or isinstance(i, torch.Tensor) else i
        return episode_to_tensors(self.episode_np(int(i), epoch), self.textures, self.neighbours)


def worker_init_fn(worker_id: int) -> None:
    """Seed a worker's global numpy, ``random`` and torch RNGs from the seed torch gave it (itself derived from
    the loader's ``torch.Generator``), so global-RNG users are reproducible too."""
    seed = torch.initial_seed() % 2**63
    np.random.seed(seed % 2**32)  # noqa: NPY002 (seeding the legacy global state is the point)
    random.seed(seed)
    torch.manual_seed(seed)


#: Seconds a training process waits for one batch from its DataLoader workers before it raises (a worker stuck in
#: a decoder or on a dead network mount must fail the run loudly, never stall it; an episode takes ~0.1 s).
LOADER_TIMEOUT_S = 600.0


def make_loader(
    dataset: EpisodeDataset,
    batch_size: int,
    workers: int = 0,
    seed: int = 0,
    *,
    shuffle: bool = True,
    drop_last: bool = False,
    pin_memory: bool = False,
    persistent_workers: bool = False,
    timeout_s: float = LOADER_TIMEOUT_S,
) -> DataLoader:
    """A ``DataLoader`` of ``Episode`` batches with deterministic order and worker seeding.

    Shuffling uses a ``torch.Generator`` seeded with ``seed``; each epoch's order follows from it. Episode content
    is independent of ``workers`` (see the module docstring). With ``persistent_workers`` the dataset's
    ``set_epoch`` does not reach the workers: leave it off when augmentations should change per epoch, or index
    the dataset with ``(epoch, i)`` pairs (``trainer.fit.train_batches`` does, with one endless sampler).
    """
    g = torch.Generator()
    g.manual_seed(int(seed))
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=workers,
        collate_fn=collate,
        worker_init_fn=worker_init_fn if workers > 0 else None,
        generator=g,
        drop_last=drop_last,
        pin_memory=pin_memory,
        persistent_workers=persistent_workers and workers > 0,
        timeout=float(timeout_s) if workers > 0 else 0.0,  # a batch later than this raises (workers only)
    )


def make_episode_datasets(
    root: str | Path,
    cfg: TrainerConfig,
    *,
    textures: TextureBank | str | None = "pool",
    cache_dir: str | Path | None = None,
    data_split: str | None = None,
) -> tuple[EpisodeDataset, EpisodeDataset, Split]:
    """The training and validation episode datasets of a dataset folder under ``cfg``'s split (three object sets,
    ``trainer.data.splits``: the test objects are never read here).

    Args:
        textures: a ``TextureBank``, ``"pool"`` (the embedded texture pool of ``generator.assets.textures``, or
            the images of ``cfg.data.texture_dir`` streamed from disk (``FolderTextureBank``) when that is set;
            built only when ``cfg.data.texture_blend_prob > 0``) or None (no texture blending).
        cache_dir: where the pool may write its procedural textures (default ``<root>/.cache``).
        data_split: for a BOP dataset folder, the split both datasets read (e.g. ``train``: the training objects'
            episodes for training, the validation images' for validation).

    Returns:
        ``(train, val, split)``: ``train`` augments (seed ``cfg.seed``), ``val`` does not; both compute the
        backbone's neighbourhoods of ``cfg.model`` in the loader (``EpisodeDataset``'s ``neighbours``) unless
        ``data.loader_neighbours`` is false.
    """
    from trainer.data.bop import is_bop_folder, open_any

    root = Path(root)
    split = make_split(open_any(root, data_split).objects.keys(), cfg.split, bop=is_bop_folder(root))
    if isinstance(textures, str):
        if textures != "pool":
            raise ValueError(f"make_episode_datasets: textures must be a TextureBank, 'pool' or None, got {textures!r}")
        d = cfg.data
        if d.texture_blend_prob <= 0:
            textures = None
        elif d.texture_dir is not None:
            textures = FolderTextureBank(d.texture_dir, d.texture_size, int(d.texture_cache_mb * 2**20))
        else:
            textures = TextureBank.from_pool(cache_dir or root / ".cache", d.texture_size)
    nb = NeighbourSpec.from_model_config(cfg.model) if cfg.data.loader_neighbours else None
    vi = split.val_images
    train = EpisodeDataset(root, cfg.data, split.train_obj_ids, augment=True, textures=textures, seed=cfg.seed,
                           split=data_split, neighbours=nb, images=None if vi is None else ("train", vi))
    val = EpisodeDataset(root, cfg.data, split.val_obj_ids, augment=False, seed=cfg.seed, split=data_split,
                         neighbours=nb, images=None if vi is None else ("val", vi))
    return train, val, split
