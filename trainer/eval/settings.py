"""Evaluation settings and errors shared by the protocol, its sources, the solver and the report."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from trainer.data.batch import Episode


class EvalError(ValueError):
    """Bad evaluation input (a split, targets or symmetry choice that does not fit the dataset); the message says
    what exists and what to pass."""


@dataclass
class EvalSettings:
    k_support: int = 16
    ransac_iters: int = 1000
    ransac_threshold: float = 0.04  # inlier distance as a fraction of the object diameter
    icp: bool = False  # also report "<method>+icp" (the same poses refined by ICP) as a separate row
    icp_max_dist: float = 0.02  # fraction of the diameter
    baselines: tuple[str, ...] = ("tp_ub", "gt_matches", "fpfh")
    max_queries_per_object: int | None = None  # a seeded sample of this many of the object's queries
    max_model_points: int = 2000
    seed: int = 0
    support_split: str | None = None  # BOP folders: None = the protocol's default (trainer.eval.paper.DEFAULT_SPLITS)
    query_split: str | None = None
    targets: str = "auto"  # "auto" (BOP19 targets where the query split has them), "bop19", "all"
    symmetric_from: str = "auto"  # "auto" (the paper's set for LineMOD / YCB-V, else models_info), "paper",
    # "models_info", "none"
    protocol: str = "auto"  # "auto" (from the BOP folder's name: lm, ycbv), "linemod", "ycbv", "none"


class GroundTruthMatcher:
    """The oracle: the episode's ground-truth matches (an upper bound; also what tests use without a model)."""

    name = "gt_matches"

    def __call__(self, batch: Episode) -> torch.Tensor:
        return batch.match_s2q


