"""Object splits: which objects are novel (test), which validate every choice, which the network is trained on.

FS6D's protocol (He et al., CVPR 2022, §4) evaluates on objects never seen in training: the objects are partitioned
into groups, one group is held out as the novel test objects and the network is trained on the others. Groups are
made by object-id modulo, by a seeded random permutation, or given as explicit lists (``GROUP_PRESETS`` holds named
lists such as LineMOD's). Three sets, disjoint by construction (``Split``): the held-out group is the **test** set
(evaluated once per configuration and reported as it comes out); of the other groups' objects a seeded fraction
(``split.val_fraction``) are the **validation** objects (never trained on; ``fit``'s validation, ``best.pt``, and
every eval-side choice and baseline setting are decided on them); the rest are the **training** objects. On BOP
folders (``split.val_mode`` "images"), the training groups keep all their objects and a seeded fraction of their
images is held out for validation instead (``Split.val_images``); never an image of a test object.
``trainer.data.batch`` asserts every episode it builds stays on its side.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from trainer.config import ConfigError, SplitConfig

__all__ = ["GROUP_PRESETS", "Split", "ValImages", "make_groups", "make_split", "split_from_groups", "val_image_mask"]

#: Named object groups (BOP obj_ids), FS6D's appendix tables (He et al., CVPR 2022, "Grouping information of
#: benchmark datasets"; one group is the novel test group, the model is fine-tuned on the two others -- for five
#: epochs in the paper, §4.4 "fine-tuned on benchmark datasets for five epochs",
#: ``trainer.eval.paper.FINETUNE_EPOCHS``):
#:
#: ``linemod``, ``tab:linemod_group_info`` ("Group information of the LineMOD dataset"): group 0 = ape, benchvise,
#: camera, can, cat (BOP ids 1, 2, 4, 5, 6); group 1 = driller, duck, eggbox, glue (8, 9, 10, 11); group 2 =
#: holepuncher, iron, lamp, phone (12, 13, 14, 15). BOP's 3 bowl and 7 cup are in no group (not evaluated).
#:
#: ``ycbv``, ``tab:ycb_group_info`` ("Group information of the YCB-Video dataset"): group 0 = 002 master chef can ..
#: 008 pudding box (BOP ids 1-7); group 1 = 009 gelatin box, 010 potted meat can, 011 banana, 019 pitcher base,
#: 021 bleach cleanser, 024 bowl, 025 mug (8-14); group 2 = 035 power drill, 036 wood block, 037 scissors,
#: 040 large marker, 051 large clamp, 052 extra large clamp, 061 foam brick (15-21).
#:
#: Fine-tuning and evaluating on one of them (``split.preset`` alone selects it; ``split.mode`` may stay default):
#: ``trainer fit --data data/bop/lm --init runs/pretrain/best.pt --set split.preset='"linemod"' --set
#: split.test_group=0``, then ``trainer eval`` with the run's checkpoint.
GROUP_PRESETS: dict[str, tuple[tuple[int, ...], ...]] = {
    "linemod": ((1, 2, 4, 5, 6), (8, 9, 10, 11), (12, 13, 14, 15)),
    "ycbv": (tuple(range(1, 8)), tuple(range(8, 15)), tuple(range(15, 22))),
}


@dataclass(frozen=True)
class ValImages:
    """Validation by held-out images of the training objects (``split.val_mode`` "images"): an image (shard or
    scene, frame) is a validation image when its seeded hash falls below ``fraction`` (``val_image_mask``)."""

    fraction: float
    seed: int


def val_image_mask(shard: np.ndarray, frame: np.ndarray, v: ValImages) -> np.ndarray:
    """(n,) bool: which of the images ``(shard[i], frame[i])`` are validation images under ``v`` -- a seeded hash
    of the pair, so the cut is the same in every process and for every reader of the same dataset."""
    s = np.asarray(shard, dtype=np.uint64)
    f = np.asarray(frame, dtype=np.uint64)
    with np.errstate(over="ignore"):
        h = (s * np.uint64(0x9E3779B97F4A7C15)) ^ (f * np.uint64(0xC2B2AE3D27D4EB4F)) ^ np.uint64(
            (int(v.seed) * 0x165667B19E3779F9 + 0x27D4EB2F165667C5) % 2**64)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53) < float(v.fraction)


@dataclass(frozen=True)
class Split:
    """Disjoint training, validation and test object ids (sorted tuples); ``val_images`` set when validation is by
    held-out images of the training objects instead (then ``val_obj_ids == train_obj_ids``, and the images
    ``val_image_mask`` selects are never trained on)."""

    train_obj_ids: tuple[int, ...]
    test_obj_ids: tuple[int, ...]
    val_obj_ids: tuple[int, ...] = ()
    val_images: ValImages | None = None

    def __post_init__(self) -> None:
        tr = tuple(sorted({int(i) for i in self.train_obj_ids}))
        te = tuple(sorted({int(i) for i in self.test_obj_ids}))
        va = tuple(sorted({int(i) for i in self.val_obj_ids}))
        both = set(tr) & set(te)
        if both:
            raise ValueError(f"Split: objects {sorted(both)} are in both the training and the test side")
        if set(va) & set(te):
            raise ValueError(f"Split: objects {sorted(set(va) & set(te))} are in both the validation and the test set")
        if self.val_images is None and set(va) & set(tr):
            raise ValueError(f"Split: objects {sorted(set(va) & set(tr))} are in both the training and the "
                             "validation set")
        object.__setattr__(self, "train_obj_ids", tr)
        object.__setattr__(self, "test_obj_ids", te)
        object.__setattr__(self, "val_obj_ids", va)

    def obj_ids(self, stage: str) -> tuple[int, ...]:
        """``"train"`` -> training objects; ``"val"`` -> validation objects; ``"test"`` / ``"eval"`` -> the novel
        test objects."""
        if stage == "train":
            return self.train_obj_ids
        if stage == "val":
            return self.val_obj_ids
        if stage in ("test", "eval"):
            return self.test_obj_ids
        raise ValueError(f"Split.obj_ids: stage must be 'train', 'val' or 'test', got {stage!r}")

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"train_obj_ids": list(self.train_obj_ids), "val_obj_ids": list(self.val_obj_ids),
                             "test_obj_ids": list(self.test_obj_ids)}
        if self.val_images is not None:
            d["val_images"] = {"fraction": self.val_images.fraction, "seed": self.val_images.seed}
        return d


def make_groups(
    obj_ids: Iterable[int],
    mode: str = "modulo",
    num_groups: int = 3,
    *,
    seed: int = 0,
    groups: Sequence[Sequence[int]] | None = None,
    preset: str | None = None,
    unlisted: str = "drop",
) -> list[tuple[int, ...]]:
    """Partition ``obj_ids`` into groups.

    Args:
        obj_ids: the dataset's object ids.
        mode: ``"modulo"`` (group ``g`` = ids with ``id % num_groups == g``), ``"random"`` (seeded permutation cut
            into ``num_groups`` near-equal consecutive chunks), ``"lists"`` (``groups``), ``"preset"``
            (``GROUP_PRESETS[preset]``).
        unlisted: for lists/presets, what to do with dataset objects in no group: ``"drop"`` (in no group),
            ``"train"`` (returned as an extra last group, never a test group by default), ``"error"``.

    Returns:
        Groups as sorted tuples of ids (lists/presets keep only ids present in ``obj_ids``; an id listed in two
        groups raises).
    """
    ids = sorted({int(i) for i in obj_ids})
    if mode == "modulo":
        if num_groups < 1:
            raise ValueError(f"make_groups: num_groups must be >= 1, got {num_groups}")
        return [tuple(i for i in ids if i % num_groups == g) for g in range(num_groups)]
    if mode == "random":
        if num_groups < 1:
            raise ValueError(f"make_groups: num_groups must be >= 1, got {num_groups}")
        perm = np.random.Generator(np.random.PCG64(int(seed))).permutation(len(ids))
        chunks = np.array_split(np.asarray(ids, dtype=np.int64)[perm], num_groups)
        return [tuple(sorted(int(i) for i in c)) for c in chunks]
    if mode in ("lists", "preset"):
        if mode == "preset":
            if preset not in GROUP_PRESETS:
                raise ValueError(f"make_groups: unknown group preset {preset!r} (presets: {sorted(GROUP_PRESETS)})")
            groups = GROUP_PRESETS[preset]
        if not groups:
            raise ValueError("make_groups: mode 'lists' needs a non-empty list of groups")
        seen: dict[int, int] = {}
        for g, grp in enumerate(groups):
            for i in grp:
                if int(i) in seen:
                    raise ValueError(f"make_groups: object {int(i)} is in groups {seen[int(i)]} and {g}")
                seen[int(i)] = g
        present = set(ids)
        out = [tuple(sorted(int(i) for i in grp if int(i) in present)) for grp in groups]
        rest = tuple(i for i in ids if i not in seen)
        if rest and unlisted == "error":
            raise ValueError(f"make_groups: objects {list(rest)} are in no group (unlisted='error')")
        if rest and unlisted == "train":
            out.append(rest)
        return out
    raise ValueError(f"make_groups: unknown mode {mode!r}")


def split_from_groups(groups: Sequence[Sequence[int]], test_group: int) -> Split:
    """Hold out ``groups[test_group]`` as the novel objects; every other group is for training."""
    if not 0 <= test_group < len(groups):
        raise ValueError(f"split_from_groups: test_group {test_group} out of range for {len(groups)} groups")
    train = [i for g, grp in enumerate(groups) if g != test_group for i in grp]
    return Split(tuple(train), tuple(groups[test_group]))


def make_split(obj_ids: Iterable[int], cfg: SplitConfig, *, bop: bool = False) -> Split:
    """The ``Split`` a ``SplitConfig`` describes for a dataset's objects (raises ``ConfigError`` if empty).
    ``bop``: the dataset is a BOP folder (``split.val_mode`` "auto" then validates on held-out images)."""
    ids = sorted({int(i) for i in obj_ids})
    mode = cfg.effective_mode  # a preset name alone selects the preset
    if mode == "all_test":
        return Split((), tuple(ids))
    groups = make_groups(ids, mode, cfg.num_groups, seed=cfg.seed, groups=cfg.groups, preset=cfg.preset,
                         unlisted=cfg.unlisted)
    if not 0 <= cfg.test_group < len(groups):
        raise ConfigError(f"split.test_group {cfg.test_group} out of range: the split has {len(groups)} groups")
    split = split_from_groups(groups, cfg.test_group)
    if not split.test_obj_ids:
        raise ConfigError(f"split: test group {cfg.test_group} has no objects of this dataset (groups: {groups})")
    return with_validation(split, cfg, bop=bop)


def with_validation(split: Split, cfg: SplitConfig, *, bop: bool = False) -> Split:
    """``split`` with its validation set: ``cfg.val_fraction`` of the training objects, drawn with
    ``cfg.seed`` (at least one while two or more training objects remain: validation never takes the last), or, in
    images mode, the same fraction of the training objects' images."""
    frac = float(cfg.val_fraction)
    if frac <= 0 or not split.train_obj_ids:
        return split
    images = cfg.val_mode == "images" or (cfg.val_mode == "auto" and bop)
    if images:
        return Split(split.train_obj_ids, split.test_obj_ids, split.train_obj_ids, ValImages(frac, int(cfg.seed)))
    tr = np.asarray(split.train_obj_ids, dtype=np.int64)
    n = int(round(frac * len(tr)))
    n = min(max(n, 1), len(tr) - 1)
    if n < 1:
        return split
    val = np.random.Generator(np.random.PCG64([int(cfg.seed), 0x5A11D])).choice(tr, size=n, replace=False)
    return Split(tuple(int(i) for i in tr if i not in set(val.tolist())), split.test_obj_ids,
                 tuple(int(i) for i in val))
