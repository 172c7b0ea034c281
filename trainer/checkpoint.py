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
and are renamed over the target (``os.replace``): a crash never leaves a half-written ``last.pt``; a temporary file
that a killed writer left behind (``.last.pt.tmp-HOST-PID``, its process gone) is removed at the next save.

Loading checks the file before torch reads it and the dict after (``load_checkpoint``): a regular, non-empty file,
a zip archive in ``torch.save``'s layout (one top folder holding ``data.pkl``) whose members pass their CRC check,
then ``torch.load(weights_only=True)``, then this module's keys and their types (``format``, ``version``, a
``config`` the trainer can rebuild, ``model`` a dict of tensors, ...). Every problem is a ``CheckpointError``
naming the file and what is wrong with it. ``load_weights`` puts a checkpoint's weights into a network built from
another config (``--resume --set``, ``--init``) and, when they do not fit, says which ``model.*`` keys differ
(``WeightsMismatchError``).
"""

from __future__ import annotations

import os
import random
import re
import socket
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from generator.errors import UserError

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "WeightsMismatchError",
    "check_resumable",
    "config_diff",
    "get_rng_state",
    "load_checkpoint",
    "load_model",
    "load_weights",
    "restore_training_state",
    "save_checkpoint",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "fs6d-dpm-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_VERSIONS_READ = (1,)


class CheckpointError(UserError):
    """A file that is not a usable checkpoint (missing, empty, truncated, another kind of file, damaged, keys of the
    wrong type). The message names the file and the problem. Exit status 1 in the CLIs."""


class WeightsMismatchError(CheckpointError):
    """A checkpoint's weights do not fit the network of the config asked for (``--resume --set model.*``,
    ``--init`` with another architecture); the message lists the ``model.*`` keys that differ. Exit status 2: the
    config value is what is not allowed."""


#: Keys every checkpoint has, and the type checks of the optional ones (``save_checkpoint``'s callers write all).
_OPTIONAL_KEYS: dict[str, tuple[str, Any]] = {
    "optimizer": ("an object", lambda v: isinstance(v, dict)),
    "scheduler": ("an object", lambda v: isinstance(v, dict)),
    "scaler": ("an object", lambda v: isinstance(v, dict)),
    "step": ("an integer >= 0", lambda v: type(v) is int and v >= 0),
    "best_metric": ("a number or null", lambda v: v is None or type(v) in (int, float)),
    "best_loss": ("a number or null", lambda v: v is None or type(v) in (int, float)),
    "best_step": ("an integer or null", lambda v: v is None or (type(v) is int and v >= 0)),
    "rng": ("an object", lambda v: isinstance(v, dict)),
    "split": ("an object", lambda v: isinstance(v, dict)),
    "data": ("a string", lambda v: isinstance(v, str)),
    "data_split": ("a string or null", lambda v: v is None or isinstance(v, str)),
    "world_size": ("an integer >= 1", lambda v: type(v) is int and v >= 1),
}
#: What ``--resume`` needs besides the weights.
RESUME_KEYS = ("optimizer", "step", "rng", "data")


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
    remove_stale_tmp(path)
    tmp = path.with_name(f".{path.name}.tmp-{_host()}-{os.getpid()}")
    state = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9._]", "_", socket.gethostname())[:64] or "host"


def _pid_dead(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, ValueError):
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return False


_TMP = re.compile(r"^\.(?P<name>.+)\.tmp-(?:(?P<host>[A-Za-z0-9._]+)-)?(?P<pid>\d+)$")


def remove_stale_tmp(path: str | Path) -> list[Path]:
    """Remove the temporary files of ``path`` (``.NAME.tmp-HOST-PID``, or ``.NAME.tmp-PID`` as written before)
    whose writer is gone: this host's, with a dead or zombie pid. Other hosts' are left alone (their pid means
    nothing here). Returns what was removed."""
    path = Path(path)
    removed = []
    try:
        entries = list(path.parent.glob(f".{path.name}.tmp-*"))
    except OSError:
        return removed
    for p in entries:
        m = _TMP.match(p.name)
        if m is None or m["name"] != path.name or (m["host"] is not None and m["host"] != _host()):
            continue
        pid = int(m["pid"])
        if pid != os.getpid() and _pid_dead(pid):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def _check_file(path: Path) -> None:
    """The container: a regular non-empty file, a zip archive in ``torch.save``'s layout, members intact."""
    if not path.exists():
        raise CheckpointError(f"checkpoint {path}: no such file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: not a regular file")
    try:
        size = path.stat().st_size
        if size == 0:
            raise CheckpointError(f"checkpoint {path}: empty file (0 B): a save was cut off, or not a checkpoint")
        with open(path, "rb") as f:
            head = f.read(4)
        if not zipfile.is_zipfile(path):
            if head[:1] == b"\x80":
                raise CheckpointError(f"checkpoint {path}: a pickle in torch's legacy (non-zip) format, not a "
                                      "checkpoint of `trainer fit`")
            if head[:2] == b"PK":
                raise CheckpointError(f"checkpoint {path}: truncated zip archive ({size} B: its central directory "
                                      "is missing); the file was cut off while it was written or copied")
            raise CheckpointError(f"checkpoint {path}: not a checkpoint (not a zip archive: starts with {head!r}; "
                                  "a checkpoint is what `trainer fit` writes, RUN/best.pt or RUN/last.pt)")
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            pkl = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
            if len(pkl) != 1 or not all(n.startswith(pkl[0][: -len("data.pkl")]) for n in names):
                raise CheckpointError(f"checkpoint {path}: a zip archive, but not one written by torch.save (no "
                                      f"single top folder with data.pkl; members {names[:4]})")
            packed = [i.filename for i in zf.infolist() if i.compress_type != zipfile.ZIP_STORED]
            if packed:  # torch.save stores every record uncompressed (and torch.load reads no other kind)
                raise CheckpointError(f"checkpoint {path}: compressed members {packed[:3]}: not written by "
                                      "torch.save")
            bad = zf.testzip()
            if bad is not None:
                raise CheckpointError(f"checkpoint {path}: member {bad} fails its CRC check (the file is damaged)")
    except CheckpointError:
        raise
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, NotImplementedError,
            RuntimeError) as e:  # unreadable, a damaged local header, an unsupported compression
        raise CheckpointError(f"checkpoint {path}: cannot be read as a zip archive ({type(e).__name__}: "
                              f"{_first_line(e)})") from e


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:200]


def _check_keys(ckpt: Any, path: Path) -> dict[str, Any]:
    """The checkpoint dict: ``format``, ``version``, ``config`` (rebuildable), ``model`` (tensors), typed extras."""
    from trainer.config import ConfigError, saved_config

    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path} is not an FS6D-DPM checkpoint (found {type(ckpt).__name__!r})")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        found = (f"format {repr(ckpt['format'])[:60]}" if "format" in ckpt else
                 f"a dict without 'format', keys {sorted(map(str, ckpt))[:6]}")
        raise CheckpointError(f"{path} is not an FS6D-DPM checkpoint (found {found})")
    if ckpt.get("version") not in CHECKPOINT_VERSIONS_READ:
        raise CheckpointError(f"{path}: checkpoint version {repr(ckpt.get('version'))[:20]}; this trainer reads "
                              f"version(s) {list(CHECKPOINT_VERSIONS_READ)}")
    model = ckpt.get("model")
    if not isinstance(model, dict) or not model or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()):
        raise CheckpointError(f"{path}: 'model' must be a non-empty dict of tensors (a state_dict)")
    if not isinstance(ckpt.get("config"), dict):
        raise CheckpointError(f"{path}: 'config' must be an object (the run's resolved config)")
    try:
        saved_config(ckpt["config"])
    except (ConfigError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"{path}: its config cannot be rebuilt: {_first_line(e)}") from e
    for k, (what, ok) in _OPTIONAL_KEYS.items():
        if k in ckpt and not ok(ckpt[k]):
            raise CheckpointError(f"{path}: '{k}' must be {what}, got {type(ckpt[k]).__name__}")
    return ckpt


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by ``save_checkpoint`` (``weights_only=True``: no code runs while loading)."""
    path = Path(path)
    _check_file(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # whatever the decoder of an untrusted file raises (UnpicklingError, struct.error,
        # RuntimeError from the zip reader, KeyError from a damaged opcode stream, ...) means "cannot be loaded"
        raise CheckpointError(f"checkpoint {path}: torch cannot load it ({type(e).__name__}: {_first_line(e)})") \
            from e
    return _check_keys(ckpt, path)


def load_model(path: str | Path, map_location: str | torch.device = "cpu"):
    """``(model, cfg, ckpt)``: the network of a checkpoint rebuilt from its own resolved config, in eval mode."""
    from trainer.config import saved_config
    from trainer.model.net import build_model

    ckpt = load_checkpoint(path, map_location)
    cfg = saved_config(ckpt["config"])
    model = build_model(cfg)
    load_weights(model, ckpt, path, ckpt["config"], "the checkpoint's own config")
    return model.to(map_location).eval(), cfg, ckpt


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def config_diff(old: dict[str, Any], new: dict[str, Any], section: str | None = None) -> list[tuple[str, Any, Any]]:
    """``(key, old value, new value)`` of every dotted key whose value differs between two config dicts (a key on
    one side only has ``None`` on the other), sorted; only ``section``'s keys when given (e.g. ``"model"``)."""
    a, b = _flat(old), _flat(new)
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if section is not None:
        keys = [k for k in keys if k.startswith(section + ".")]
    return [(k, a.get(k), b.get(k)) for k in keys]


def format_diff(diff: list[tuple[str, Any, Any]], limit: int = 8) -> str:
    shown = ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in diff[:limit])
    return shown + (f" (and {len(diff) - limit} more)" if len(diff) > limit else "")


def load_weights(model: torch.nn.Module, ckpt: dict[str, Any], path: str | Path, cfg: Any, what: str) -> None:
    """Load ``ckpt["model"]`` into ``model`` (built from ``cfg``, a ``TrainerConfig`` or its dict). When the
    weights do not fit, raise ``WeightsMismatchError`` naming the ``model.*`` keys in which ``cfg`` differs from
    the checkpoint's config (``what`` says where ``cfg`` came from, e.g. ``"--set"``)."""
    try:
        model.load_state_dict(ckpt["model"])
    except Exception as e:  # size mismatches, missing or unexpected keys, tensors of another dtype
        from trainer.config import saved_config

        new = cfg if isinstance(cfg, dict) else cfg.to_dict()
        try:  # as the run saw it: keys the checkpoint predates have the value it ran with
            old = saved_config(ckpt["config"]).to_dict()
        except Exception:  # load_checkpoint checked it; a dict built in code may not be complete
            old = ckpt.get("config") or {}
        diff = config_diff(old, new, "model")
        why = (f"{what} differs from the checkpoint's config in {format_diff(diff)}: the network's shape changes"
               if diff else f"the weights do not fit the network of {what} ({_first_line(e)})")
        raise (WeightsMismatchError if diff else CheckpointError)(f"{path}: cannot load its weights: {why}") from e


def check_resumable(ckpt: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """Raise ``CheckpointError`` unless ``ckpt`` holds what ``--resume`` needs (``RESUME_KEYS``); returns it."""
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: cannot resume from it: no {missing} (a checkpoint of an older trainer, or "
                              "not a last.pt); start a new run with --init instead")
    return ckpt


def restore_training_state(ckpt: dict[str, Any], path: str | Path, model: torch.nn.Module, optimizer: Any,
                           scaler: Any, cfg: Any) -> tuple[int, tuple[float, float] | None, int | None]:
    """``--resume``: weights, optimiser, scaler and RNG states from ``ckpt`` (``load_checkpoint``'s) into the run's
    objects; returns ``(step, best, best_step)``. Raises ``CheckpointError`` for a checkpoint without what a resume
    needs and ``WeightsMismatchError`` when ``--set`` changed the network's shape (naming the keys)."""
    check_resumable(ckpt, path)
    load_weights(model, ckpt, path, cfg, "--resume with --set")
    try:
        optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        set_rng_state(ckpt["rng"])
    except Exception as e:  # untrusted state: whatever these setters raise on it means "cannot resume"
        raise CheckpointError(f"{path}: cannot resume from it: its optimiser, scaler or RNG state does not load "
                              f"({type(e).__name__}: {_first_line(e)})") from e
    step, best_step = int(ckpt["step"]), ckpt.get("best_step")
    best = None if ckpt.get("best_metric") is None else (ckpt["best_metric"], ckpt.get("best_loss"))
    return step, best, best_step
