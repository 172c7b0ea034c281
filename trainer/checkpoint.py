"""Checkpoints: plain dicts (nanoGPT), written atomically, loadable with ``torch.load(weights_only=True)``.

A checkpoint carries everything needed to continue a run or rebuild its model::

    {"format": "fs6d-dpm-checkpoint", "version": 1,
     "config": TrainerConfig.to_dict(),          # the resolved config (rebuilds the model: ``load_model``)
     "model": state_dict, "optimizer": state_dict, "scheduler": {"kind": "warmup_cosine", "step": s, "lr": lr},
     "scaler": GradScaler state (fp16 AMP) or {}, "step": s,
     "best_metric": float | None, "best_loss": its validation loss, "best_step": int | None,
     "rng": {"torch": ByteTensor, "cuda": [ByteTensor], "numpy": {...}, "python": [...]},
     "split": {"train_obj_ids": [...], "test_obj_ids": [...]}, "data": str, "world_size": int}

Only plain containers, numbers, strings and tensors: the RNG states of numpy and ``random`` are converted to
lists, so loading needs no pickled classes (``weights_only=True``). Writes go to a temporary file in the same folder
and are renamed over the target (``os.replace``): a crash never leaves a half-written ``last.pt``.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CHECKPOINT_FORMAT",
    "get_rng_state",
    "load_checkpoint",
    "load_model",
    "save_checkpoint",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "fs6d-dpm-checkpoint"
CHECKPOINT_VERSION = 1


def get_rng_state() -> dict[str, Any]:
    """torch (CPU and every CUDA device), numpy's legacy global and ``random``'s states, as plain data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (the global state is what we save)
    py = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"kind": kind, "keys": keys.tolist(), "pos": int(pos), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached)},
        "python": [py[0], list(py[1]), py[2]],
    }


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state((n["kind"], np.asarray(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"],  # noqa: NPY002
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


def save_checkpoint(state: dict[str, Any], path: str | Path) -> Path:
    """Atomically write ``state`` (a plain dict) to ``path`` (temp file in the same folder + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    state = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by ``save_checkpoint`` (``weights_only=True``: no code runs while loading)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        what = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not an FS6D-DPM checkpoint (found {what!r})")
    return ckpt


def load_model(path: str | Path, map_location: str | torch.device = "cpu"):
    """``(model, cfg, ckpt)``: the network of a checkpoint rebuilt from its own resolved config, in eval mode."""
    from trainer.config import saved_config
    from trainer.model.net import build_model

    ckpt = load_checkpoint(path, map_location)
    cfg = saved_config(ckpt["config"])
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    return model.to(map_location).eval(), cfg, ckpt
