"""Evaluation settings, errors and matchers (the oracle, the trained model) shared by the protocol, its sources, the
solver, the report and ``predict``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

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
    batch_size: int = 4  # queries of one object per network / solver call (``--batch-size``)
    # "best": one RANSAC pose per support view, the one of minimum alignment loss wins (FS6D §3.3.5, "Pose
    # Parameters Estimation": "we can obtain K predicted pose parameters along with their losses. We select the one
    # with minimum loss"); "pooled": one RANSAC over the matches of all K views together (every support point is in
    # the object frame, so the K sets are one correspondence set), an alternative the paper does not use.
    views: str = "best"
    # How "best" ranks the K views' poses: "loss" = their own correspondences' alignment loss (FS6D §3.3.5);
    # "fitness" = the whole object's points (all K views) moved by each pose onto the query's points, mean truncated
    # distance at ransac_threshold (trainer.geometry.pose_result.select_by_fitness; a cloud check like Open3D's
    # evaluate_registration).
    select: str = "loss"
    support_split: str | None = None  # BOP folders: None = the protocol's default (trainer.eval.paper.DEFAULT_SPLITS)
    query_split: str | None = None
    targets: str = "auto"  # "auto" (BOP19 targets where the query split has them), "bop19", "all"
    symmetric_from: str = "auto"  # "auto" (the paper's set for LineMOD / YCB-V, else models_info), "paper",
    # "models_info", "none"
    protocol: str = "auto"  # "auto" (from the BOP folder's name: lm, ycbv), "linemod", "ycbv", "none"


class Matcher(Protocol):
    """Dense matches for a batch of queries of ONE object: ``prepare`` once per object on a batch holding its
    support views (whatever depends only on them, e.g. the network's support features), then ``__call__`` per
    batch of that object's queries with what ``prepare`` returned. -> (B, k, N) int64 ``match_s2q``, -1 = none."""

    name: str

    def prepare(self, batch: Episode) -> Any: ...

    def __call__(self, batch: Episode, prepared: Any = None) -> torch.Tensor: ...


class GroundTruthMatcher:
    """The oracle: the episode's ground-truth matches (an upper bound; also what tests use without a model)."""

    name = "gt_matches"

    def prepare(self, batch: Episode) -> None:
        return None  # nothing to compute per object

    def __call__(self, batch: Episode, prepared: Any = None) -> torch.Tensor:
        return batch.match_s2q


class ModelMatcher:
    """The trained FS6D-DPM as a matcher: ``FS6DModel.predict`` (mutual argmax above the model's own
    ``match_threshold``). ``prepare`` encodes an object's support views once (``FS6DModel.encode_supports``);
    ``cache_supports=False`` runs them through the backbone again with every batch (the reference the cache is
    checked and benchmarked against)."""

    name = "fs6d_dpm"

    def __init__(self, model: Any, device: str | torch.device = "cpu", *, cache_supports: bool = True) -> None:
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.cache_supports = bool(cache_supports)

    def prepare(self, batch: Episode) -> Any:
        return self.model.encode_supports(batch.to(self.device)) if self.cache_supports else None

    def __call__(self, batch: Episode, prepared: Any = None) -> torch.Tensor:
        return self.model.predict(batch.to(self.device), prepared).cpu()
