"""Object splits: which objects are novel (test) and which the network may see in training.

FS6D's protocol (He et al., CVPR 2022, §4) evaluates on objects never seen in training: the objects are partitioned
into groups, one group is held out as the novel test objects and the network is trained on the others. Groups are
made by object-id modulo, by a seeded random permutation, or given as explicit lists (``GROUP_PRESETS`` holds named
lists such as LineMOD's). ``Split`` keeps the two sides disjoint by construction; ``trainer.data.batch`` asserts every
episode it builds stays on its side.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from trainer.config import ConfigError, SplitConfig

__all__ = ["GROUP_PRESETS", "Split", "make_groups", "make_split", "split_from_groups"]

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
class Split:
    """Disjoint training and test object ids (sorted tuples)."""

    train_obj_ids: tuple[int, ...]
    test_obj_ids: tuple[int, ...]

    def __post_init__(self) -> None:
        tr = tuple(sorted({int(i) for i in self.train_obj_ids}))
        te = tuple(sorted({int(i) for i in self.test_obj_ids}))
        both = set(tr) & set(te)
        if both:
            raise ValueError(f"Split: objects {sorted(both)} are in both the training and the test side")
        object.__setattr__(self, "train_obj_ids", tr)
        object.__setattr__(self, "test_obj_ids", te)

    def obj_ids(self, stage: str) -> tuple[int, ...]:
        """``"train"`` -> training objects; ``"test"`` / ``"eval"`` -> novel objects."""
        if stage == "train":
            return self.train_obj_ids
        if stage in ("test", "eval"):
            return self.test_obj_ids
        raise ValueError(f"Split.obj_ids: stage must be 'train' or 'test', got {stage!r}")

    def to_dict(self) -> dict[str, list[int]]:
        return {"train_obj_ids": list(self.train_obj_ids), "test_obj_ids": list(self.test_obj_ids)}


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


def make_split(obj_ids: Iterable[int], cfg: SplitConfig) -> Split:
    """The ``Split`` a ``SplitConfig`` describes for a dataset's objects (raises ``ConfigError`` if empty)."""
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
    return split
