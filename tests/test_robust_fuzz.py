"""Fuzz the trainer's readers as ``tests/test_untrusted.py`` fuzzes the factory's: seeded mutations of a small
dataset (its JSON and npz files, half of them re-signed so the decoders see the damage) and of a checkpoint (bytes,
the pickled dict's values, the pickle itself inside a valid zip), each loop bounded in time.

Whatever the mutation, the trainer's readers -- ``EpisodeBuilder`` (opening the dataset, its instance index) and
``build`` (frames, support views), ``load_checkpoint``, ``load_model``, ``restore_training_state`` -- either
succeed or raise one of the project's error types.
"""

from __future__ import annotations

import io
import pickle
import time
import zipfile

import numpy as np
import pytest

from generator.errors import UserError
from generator.formats.layout import ShardFormatError

pytestmark = pytest.mark.torch

BUDGET_S = 10.0  # each loop stops early past this on a slow machine, once it has run its minimum (no timed assertion)
N_DATASET, N_CHECKPOINT = 120, 250
_POOL = [None, True, 0, -1, 7, 2**63, 1.5, float("nan"), float("inf"), "", "x", [], {}, [1, 2], {"a": 1}]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from generator.testing import make_fake_dataset

    return make_fake_dataset(tmp_path_factory.mktemp("fuzz-trainer") / "ds", shards=1, seed=11, width=32,
                             height=24, num_objects=3, scenes_per_shard=3, views_per_scene=2)


def _read_like_the_trainer(root, cfg) -> int:
    """What fit / eval do with a dataset: open it, index its instances, build a few episodes. Returns how many."""
    from trainer.data.episodes import EpisodeBuilder

    b = EpisodeBuilder(root, cfg.data, [1, 2, 3], augment=False, cache_frames=0)
    rng = np.random.default_rng(0)
    n = 0
    for i in range(min(len(b), 2)):
        b.build(i, rng)
        n += 1
    return n


def test_mutated_datasets_give_only_project_errors(small):
    from test_untrusted import _mutate_json, _mutate_npz, _resign  # the factory fuzz's mutations

    from trainer.config import load_config
    from trainer.data.views import EpisodeError

    errors = (ShardFormatError, UserError, EpisodeError)
    cfg = load_config("tiny", ["data.k_support=2", "data.num_points=64", "model.match_points=64"])
    sdir = small / "shards" / "shard-000000"
    targets = {"dataset.json": small / "dataset.json", "manifest.json": sdir / "manifest.json",
               "scenes.json": sdir / "scenes.json", "annotations.npz": sdir / "annotations.npz"}
    frames = sorted((sdir / "frames").iterdir())
    targets.update({f"frame {p.name}": p for p in frames[:2]})
    originals = {name: p.read_bytes() for name, p in targets.items()}
    assert _read_like_the_trainer(small, cfg) > 0  # the unmutated dataset reads cleanly
    rng = np.random.default_rng(36)
    names = sorted(targets)
    t0, done, refused = time.monotonic(), 0, 0
    for it in range(N_DATASET):
        if it >= 30 and time.monotonic() - t0 > BUDGET_S:
            break
        name = names[rng.integers(0, len(names))]
        p = targets[name]
        if name.endswith(".json"):
            mutated = _mutate_json(originals[name], rng)
        elif name.endswith(".npz"):
            mutated = _mutate_npz(originals[name], rng)
        else:  # a frame: its bytes
            b = bytearray(originals[name])
            if rng.random() < 0.5:
                b = b[: rng.integers(0, len(b))]
            else:
                for _ in range(rng.integers(1, 6)):
                    b[rng.integers(0, len(b))] = int(rng.integers(0, 256))
            mutated = bytes(b)
        p.write_bytes(mutated)
        if name not in ("dataset.json", "manifest.json") and rng.random() < 0.5:
            _resign(sdir, p.relative_to(sdir).as_posix())
        try:
            _read_like_the_trainer(small, cfg)
        except errors:
            refused += 1
        except Exception as e:  # anything else is a bug: say which mutation found it
            raise AssertionError(f"mutation {it} of {name}: {mutated[:120]!r}\nraised {type(e).__name__}: {e}") from e
        finally:
            for n, q in targets.items():
                q.write_bytes(originals[n])
        done += 1
    assert done >= 30, f"only {done} mutations"
    assert refused >= done // 4, (refused, done)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch

    from trainer.checkpoint import get_rng_state, save_checkpoint
    from trainer.config import load_config
    from trainer.model.net import build_model

    cfg = load_config("tiny")
    model = build_model(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    path = tmp_path_factory.mktemp("fuzz-ckpt") / "last.pt"
    save_checkpoint({"config": cfg.to_dict(), "model": model.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": {"kind": "warmup_cosine", "step": 3, "next_lr": 1e-3}, "scaler": {}, "step": 3,
                     "best_metric": 0.5, "best_loss": 1.0, "best_step": 2, "rng": get_rng_state(),
                     "split": {"train_obj_ids": [1], "test_obj_ids": [2]}, "data": "data/x", "data_split": None,
                     "world_size": 1}, path)
    return path, cfg


def _nodes(x, path=()):
    yield path, x
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _nodes(v, (*path, k))
    elif isinstance(x, list | tuple):
        for i, v in enumerate(x):
            yield from _nodes(v, (*path, i))


def _set(x, path, value):
    for p in path[:-1]:
        x = x[p]
    if isinstance(x, tuple):
        return False
    x[path[-1]] = value
    return True


def _mutate_dict(ck, rng):
    """A deep copy of the checkpoint dict with one value replaced, a key deleted, or a tensor of another shape."""
    import copy

    import torch

    ck = copy.deepcopy(ck)
    nodes = [(p, v) for p, v in _nodes(ck) if p]
    path, node = nodes[rng.integers(0, len(nodes))]
    op = rng.integers(0, 4)
    if op == 0:
        parent = ck
        for p in path[:-1]:
            parent = parent[p]
        if isinstance(parent, dict):
            del parent[path[-1]]
            return ck
    if op == 1 and isinstance(node, torch.Tensor):
        shape = list(node.shape) or [1]
        shape[rng.integers(0, len(shape))] += int(rng.integers(1, 3))
        _set(ck, path, torch.zeros(shape, dtype=[torch.float32, torch.int64, torch.uint8][rng.integers(0, 3)]))
        return ck
    value = _POOL[rng.integers(0, len(_POOL))]
    if op == 2:
        value = torch.zeros(int(rng.integers(0, 4)))
    _set(ck, path, value)
    return ck


def _mutate_pickle(data: bytes, rng) -> bytes:
    """The checkpoint's zip with its ``data.pkl`` bytes damaged and the archive rebuilt (CRCs valid): the
    unpickler itself sees the damage."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            b = src.read(info.filename)
            if info.filename.endswith("data.pkl"):
                b = bytearray(b)
                if rng.random() < 0.3:
                    b = b[: rng.integers(1, len(b))]
                else:
                    for _ in range(rng.integers(1, 4)):
                        b[rng.integers(0, len(b))] = int(rng.integers(0, 256))
                b = bytes(b)
            dst.writestr(info.filename, b)
    return out.getvalue()


def test_mutated_checkpoints_give_only_checkpoint_errors(checkpoint, tmp_path):
    import torch

    from trainer.checkpoint import CheckpointError, load_checkpoint, load_model, restore_training_state
    from trainer.model.net import build_model

    path, cfg = checkpoint
    original = path.read_bytes()
    ck = torch.load(path, weights_only=True)
    load_model(path)  # the unmutated checkpoint loads
    target = tmp_path / "m.pt"
    rng = np.random.default_rng(3636)
    t0, done, refused = time.monotonic(), 0, 0
    model = build_model(cfg)
    for it in range(N_CHECKPOINT):
        if it >= 50 and time.monotonic() - t0 > BUDGET_S:
            break
        kind = ["bytes", "dict", "pickle"][it % 3]
        if kind == "bytes":
            b = bytearray(original)
            if rng.random() < 0.3:
                b = b[: rng.integers(0, len(b))]
            else:
                for _ in range(rng.integers(1, 6)):
                    b[rng.integers(0, len(b))] = int(rng.integers(0, 256))
            target.write_bytes(bytes(b))
        elif kind == "dict":
            torch.save(_mutate_dict(ck, rng), target)
        else:
            target.write_bytes(_mutate_pickle(original, rng))
        try:
            loaded = load_checkpoint(target)
            load_model(target)
            opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
            restore_training_state(loaded, target, model, opt, torch.amp.GradScaler("cpu", enabled=False), cfg)
        except CheckpointError:
            refused += 1
        except Exception as e:
            raise AssertionError(f"mutation {it} ({kind}) raised {type(e).__name__}: {e}") from e
        done += 1
    assert done >= 50, f"only {done} mutations"
    assert refused >= done // 3, (refused, done)


def test_pickle_is_never_executed(tmp_path):
    """``weights_only=True`` stays: a pickle that would run code is refused, and the code does not run."""
    from trainer.checkpoint import CheckpointError, load_checkpoint

    class Boom:
        def __reduce__(self):
            return (exec, (f"open({str(tmp_path / 'ran')!r}, 'w').write('ran')",))

    import torch

    torch.save({"format": "fs6d-dpm-checkpoint", "x": Boom()}, tmp_path / "evil.pt", pickle_protocol=2)
    with pytest.raises(CheckpointError, match="torch cannot load it"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not (tmp_path / "ran").exists()
    assert pickle.HIGHEST_PROTOCOL >= 2
