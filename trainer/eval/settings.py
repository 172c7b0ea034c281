"""Evaluation settings, errors and matchers (the oracle, the trained model) shared by the protocol, its sources, the
solver, the report and ``predict``."""

from __future__ import annotations

from typing import Any, Protocol

import torch

from trainer.config import EvalConfig
from trainer.data.batch import Episode


class EvalError(ValueError):
    """Bad evaluation input (a split, targets or symmetry choice that does not fit the dataset); the message says
    what exists and what to pass."""


#: The evaluation settings are the trainer config's ``eval`` section (``trainer.config.EvalConfig``): one place for
#: eval's k, its view rule, the baselines and their settings; ``EvalSettings(...)`` builds one directly.
EvalSettings = EvalConfig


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
