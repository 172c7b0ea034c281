"""The inputs of a training run (``trainer.fit``): the dataset and its object split, checked; the seeded batch order
of every epoch; the training and validation loaders; the process's rank (``torchrun``) and device.

Data order: step s of a run is batch ``s mod E`` of epoch ``s // E`` (E = steps per epoch), an epoch being a seeded
permutation of the training episodes cut into ``batch_size * world`` slices, one ``batch_size`` part per rank
(``epoch_batches``; the whole story is in ``trainer.fit``'s docstring).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from generator.core.conventions import derive_seed, make_rng
from trainer.config import ConfigError, TrainerConfig
from trainer.data.batch import (
    LOADER_TIMEOUT_S,
    Episode,
    EpisodeDataset,
    collate,
    make_episode_datasets,
    worker_init_fn,
)

__all__ = ["Dist", "FitError", "FitInputError", "all_reduce", "check_training_objects", "data_root_of", "epoch_batches",
           "init_distributed", "open_datasets", "resolve_data_split", "train_batches", "validation_indices",
           "validation_loader"]


class FitError(RuntimeError):
    """A problem with the inputs of a run (dataset, split, run folder), with a message saying what to do."""


class FitInputError(FitError):
    """A dataset that is missing or cannot be read (exit status 1, ``generator.errors``), not a usage error."""


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1) -> list[list[int]]:
    """Rank ``rank``'s batches of episode indices for one epoch (see the module docstring); every rank gets the same
    number of batches, ``max(1, n // (batch_size * world))`` (an epoch smaller than one global batch repeats)."""
    per_step = batch_size * world
    steps = max(1, n // per_step)
    perm = make_rng(seed, "fit-order", epoch).permutation(n)
    if len(perm) < steps * per_step:
        perm = np.resize(perm, steps * per_step)  # repeats the permutation
    return [perm[s * per_step + rank * batch_size: s * per_step + (rank + 1) * batch_size].tolist()
            for s in range(steps)]


def validation_indices(n: int, k: int, seed: int) -> list[int]:
    """Indices of the validation episodes: a seeded sample of ``min(k, n)`` of the ``n`` held-out episodes, sorted
    (drawn over all of them, so every held-out shard or scene can be in it -- not the first ``k``, which are the
    first shard's; the same sample at every validation, so ``best.pt`` compares like with like)."""
    if k >= n:
        return list(range(n))
    return sorted(int(i) for i in make_rng(seed, "fit-validation").choice(n, size=k, replace=False))


def check_training_objects(train: EpisodeDataset, split: Any) -> None:
    """Raise ``FitError`` when a training episode could use a test or validation object, as query or as support
    view: the builder's objects, its query instances and its support candidates must all be training objects (and,
    with held-out validation images, never one of those images)."""
    test = set(int(i) for i in split.test_obj_ids)
    if getattr(split, "val_images", None) is None:
        test |= set(int(i) for i in getattr(split, "val_obj_ids", ()))
    b = train.builder
    bad = set(b.obj_ids) & test
    rows = np.concatenate([b.query_rows] + [r for r in b.support_rows.values()]) if len(b.index) else np.zeros(0, int)
    used = set(int(o) for o in np.unique(b.index.obj_id[rows])) if len(rows) else set()
    bad |= used & test
    bad |= used - set(int(i) for i in split.train_obj_ids)
    if bad:
        raise FitError(f"the training episodes would use object(s) {sorted(bad)} outside the training side of the "
                       f"split ({split.to_dict()}): refusing to train")
    vi = getattr(split, "val_images", None)
    if vi is not None and len(rows):
        from trainer.data.splits import val_image_mask

        if val_image_mask(b.index.shard[rows], b.index.frame[rows], vi).any():
            raise FitError("the training episodes would use held-out validation images: refusing to train")


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """One process (default) or a ``torchrun`` rank (``WORLD_SIZE`` > 1: NCCL on CUDA, gloo on the CPU)."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise FitError("--device cuda: no CUDA device is available (use --device cpu)")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(device=torch.device(device))
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda":
        torch.cuda.set_device(local)
        dist.init_process_group("nccl")
        return Dist(rank, world, local, torch.device("cuda", local))
    dist.init_process_group("gloo")
    return Dist(rank, world, local, torch.device("cpu"))


def all_reduce(t: torch.Tensor, d: Dist) -> torch.Tensor:
    if d.world > 1:
        import torch.distributed as dist

        dist.all_reduce(t)
    return t


def resolve_data_split(root: Path, requested: str | None) -> str | None:
    """The split ``fit`` reads: None for our shards; for a BOP folder ``requested`` or the protocol's training split
    (``trainer.data.bop.default_split``), with a ``FitError`` saying what exists when neither is there."""
    from trainer.data.bop import BopFormatError, bop_splits, default_split, is_bop_folder
    from trainer.eval.paper import protocol_of

    if not is_bop_folder(root):
        if requested is not None:
            raise FitError(f"--split {requested}: {root} is not a BOP dataset folder (our shards have no splits)")
        return None
    if requested is not None:
        if requested not in bop_splits(root):
            raise FitError(f"--split {requested}: {root} has no such split (splits: {bop_splits(root)})")
        return requested
    try:
        return default_split(root, "support", protocol_of(root.name))[0]
    except BopFormatError as e:
        raise FitInputError(str(e)) from e


def data_root_of(data: str | Path) -> Path:
    """``--data``: a folder, or a dataset URL (``s3://bucket/ds``: our dataset, or BOP-webdataset shards), read
    through its local cache folder (``generator.shards.local_folder``)."""
    from generator.shards import local_folder

    return local_folder(str(data))


def open_datasets(root: Path, cfg: TrainerConfig,
                  data_split: str | None = None) -> tuple[EpisodeDataset, EpisodeDataset, Any]:
    """Training and held-out episode datasets, with errors that say what is wrong with the folder or the split.
    ``data_split``: for a BOP folder, the split both read (``resolve_data_split``)."""
    from generator.shards import ShardFormatError
    from trainer.data.episodes import open_shared

    hint = (f"render one with `make render OUT={root}` or `python -m generator render --out {root} --shards 2`, "
            "download a BOP dataset (docs/bop.md: LineMOD / YCB-V), or pass --data DIR")
    if not root.exists():
        raise FitInputError(f"dataset folder {root} does not exist: {hint}")
    try:
        ds = open_shared(root, data_split)  # the Dataset the episode builders below use too
        objects = sorted(ds.objects)
        shards = list(ds.shards())
        if getattr(ds, "remote", None) is not None:  # BOP-webdataset tars at a URL: their header scans in parallel
            ds.build_index()
    except ShardFormatError as e:
        raise FitInputError(f"{root} is not a readable dataset folder ({e}): {hint}") from e
    if not shards:
        raise FitError(f"dataset folder {root} has no finished shard yet: {hint}")
    textures: Any = "pool" if data_split is None else None  # BOP data has no UV pass: no texture blending
    try:
        train, val, split = make_episode_datasets(root, cfg, textures=textures, data_split=data_split)
    except ConfigError as e:
        raise FitError(f"cannot split the {len(objects)} objects of {root} ({objects}) into training and held-out "
                       f"objects: {e}. Render more objects, or change the split (e.g. --set split.num_groups=2, "
                       "split.mode=lists with split.groups)") from e
    if not split.train_obj_ids or not split.test_obj_ids:
        raise FitError(f"the split of {root} leaves no {'training' if not split.train_obj_ids else 'test'} "
                       f"objects ({split.to_dict()}); fit needs both (check split.mode / split.test_group)")
    if not split.val_obj_ids:
        raise FitError(f"the split of {root} leaves no validation objects ({split.to_dict()}): fit validates and "
                       "chooses best.pt on validation objects, never on the test objects; set split.val_fraction > 0 "
                       "(e.g. --set split.val_fraction=0.25) with at least two objects on the training side")
    if cfg.train.eval_augment:  # fixed augmented draws (epoch 0 of the validation side), see TrainConfig
        vi = split.val_images
        val = EpisodeDataset(root, cfg.data, split.val_obj_ids, augment=True, textures=train.textures, seed=cfg.seed,
                             split=data_split, neighbours=train.neighbours,
                             images=None if vi is None else ("val", vi))
    for name, d in (("training", train), ("validation", val)):
        if len(d) == 0:
            raise FitError(f"no usable query instance of the {name} objects in {root} (visibility below "
                           f"data.query_visib_min={cfg.data.query_visib_min} or fewer than data.min_px_visib pixels)")
    check_training_objects(train, split)
    return train, val, split


def train_batches(ds: EpisodeDataset, cfg: TrainerConfig, start_step: int, d: Dist) -> Iterator[Episode]:
    """Endless stream of this rank's training batches from global step ``start_step`` on (module docstring).

    One ``DataLoader`` for the whole run: its batch sampler walks the epochs (``epoch_batches``) and hands the
    workers ``(epoch, index)`` pairs, so the same workers (and their frame caches) serve every epoch and each
    episode still depends only on (seed, epoch, index). The workers' global RNGs are seeded once, from the
    start step's epoch (no episode draws from them)."""
    bs = cfg.train.batch_size
    per_epoch = len(epoch_batches(len(ds), bs, cfg.seed, 0, d.rank, d.world))

    def batches() -> Iterator[list[tuple[int, int]]]:
        step = start_step
        while True:
            epoch, offset = divmod(step, per_epoch)
            for b in epoch_batches(len(ds), bs, cfg.seed, epoch, d.rank, d.world)[offset:]:
                yield [(epoch, i) for i in b]
                step += 1

    g = torch.Generator()
    g.manual_seed(derive_seed(cfg.seed, "fit-workers", start_step // per_epoch, d.rank))
    loader = DataLoader(ds, batch_sampler=batches(), collate_fn=collate, num_workers=cfg.train.workers, generator=g,
                        worker_init_fn=worker_init_fn if cfg.train.workers > 0 else None,
                        pin_memory=d.device.type == "cuda", timeout=LOADER_TIMEOUT_S if cfg.train.workers else 0.0)
    yield from loader


def validation_loader(ds: EpisodeDataset, cfg: TrainerConfig, d: Dist) -> DataLoader:
    """The held-out batches of every validation (``validation_indices``, split over ranks): one loader whose workers
    persist across validations (its own, beside the training loader's ``train.workers``)."""
    idx = validation_indices(len(ds), cfg.train.eval_episodes, cfg.seed)[d.rank :: d.world]
    bs = cfg.train.batch_size
    w = cfg.train.workers
    return DataLoader(ds, batch_sampler=[idx[i:i + bs] for i in range(0, len(idx), bs)], collate_fn=collate,
                      num_workers=w, worker_init_fn=worker_init_fn if w else None, persistent_workers=w > 0,
                      timeout=LOADER_TIMEOUT_S if w else 0.0)
