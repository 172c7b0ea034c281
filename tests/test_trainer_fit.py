"""``python -m trainer fit``: run folder contents, resume / init semantics, determinism, errors, the LR schedule.

Runs are in-process (``trainer.cli.main``) on a tiny fake dataset with a short schedule; one test goes through a
real ``python -m trainer`` subprocess.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from generator.testing import make_fake_dataset  # noqa: E402
from trainer.checkpoint import load_checkpoint, load_model  # noqa: E402
from trainer.cli import SUBCOMMANDS, build_parser, main  # noqa: E402
from trainer.config import OptimConfig, config_from_dict, load_config  # noqa: E402
from trainer.fit import FitOptions, epoch_batches, fit, get_lr, validation_indices  # noqa: E402

pytestmark = pytest.mark.torch

REPO = Path(__file__).resolve().parents[1]

#: A short complete schedule on the tiny preset: 6 steps, validation on 4 held-out episodes.
FAST = ["optim.max_steps=6", "optim.warmup_steps=2", "train.eval_every=4", "train.eval_episodes=4",
        "train.log_every=1", "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("trainer-fit") / "fake", shards=2, width=64, height=48,
                             num_objects=6, scenes_per_shard=2, views_per_scene=4, seed=0)


def _opts(root, out, *extra, **kw):
    return FitOptions(out=out, data=root, config="tiny", overrides=[*FAST, *extra], progress=False, device="cpu", **kw)


@pytest.fixture(scope="module")
def straight(root, tmp_path_factory):
    """An uninterrupted 6-step run (the reference of the resume and determinism tests)."""
    out = tmp_path_factory.mktemp("runs") / "straight"
    return fit(_opts(root, out))


# ------------------------------------------------------------------------------------------------- pure parts
def test_get_lr_warmup_cosine():
    o = OptimConfig(lr=1e-3, min_lr=1e-5, warmup_steps=10, max_steps=110)
    lrs = [get_lr(s, o) for s in range(130)]
    assert lrs[0] == pytest.approx(1e-3 / 11) and lrs[9] == pytest.approx(1e-3 * 10 / 11)
    assert all(a < b for a, b in zip(lrs[:10], lrs[1:11], strict=True))  # warmup rises
    assert lrs[10] == pytest.approx(1e-3)  # peak after warmup
    assert all(a >= b for a, b in zip(lrs[10:110], lrs[11:111], strict=True))  # cosine falls
    assert lrs[60] == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5))  # half way
    assert lrs[110] == lrs[129] == 1e-5


def test_epoch_batches_partition_ranks():
    a = epoch_batches(20, 3, seed=0, epoch=0, rank=0, world=2)
    b = epoch_batches(20, 3, seed=0, epoch=0, rank=1, world=2)
    assert len(a) == len(b) == 3 and all(len(x) == 3 for x in a + b)
    flat = [i for x in a + b for i in x]
    assert len(set(flat)) == len(flat)  # disjoint within an epoch
    assert a == epoch_batches(20, 3, seed=0, epoch=0, rank=0, world=2)  # deterministic
    assert a != epoch_batches(20, 3, seed=0, epoch=1, rank=0, world=2)  # a new order per epoch
    assert epoch_batches(2, 4, seed=0, epoch=0) and len(epoch_batches(2, 4, seed=0, epoch=0)[0]) == 4  # wraps


def test_validation_is_a_seeded_sample_over_all_held_out_shards(root):
    import numpy as np

    from trainer import fit as fit_mod
    from trainer.data.batch import EpisodeDataset, make_episode_datasets
    from trainer.model.net import build_model

    cfg = load_config("tiny", [*FAST, "train.eval_episodes=3"])
    _, v, split = make_episode_datasets(root, cfg, textures=None)
    assert set(v.builder.obj_ids) == set(split.val_obj_ids) and not set(split.val_obj_ids) & set(split.test_obj_ids)
    # validation_indices on a set of episodes that spans both shards (here: every object's)
    val = EpisodeDataset(root, cfg.data, [1, 2, 3, 4, 5, 6], augment=False, seed=cfg.seed)
    b = val.builder
    n = len(val)
    shard_of = b.index.shard[b.query_rows]
    assert set(shard_of[:3].tolist()) == {0} and len(set(shard_of.tolist())) == 2  # the first 3 are shard 0's
    idx = validation_indices(n, 3, cfg.seed)
    assert idx == sorted(set(idx)) and len(idx) == 3 and idx == validation_indices(n, 3, cfg.seed)
    assert validation_indices(n, n + 5, 0) == list(range(n))
    # Over seeds the sample reaches every held-out shard (the old first-N rule never left shard 0).
    assert set(np.concatenate([shard_of[validation_indices(n, 3, s)] for s in range(4)]).tolist()) == {0, 1}

    seen = []
    get = type(val).__getitem__
    val.__class__ = type("Spy", (type(val),), {"__getitem__": lambda self, i: seen.append(i) or get(self, i)})
    fit_mod.evaluate(build_model(cfg), val, cfg, fit_mod.Dist(), None)
    assert sorted(seen) == idx  # what fit validates on


def test_cli_lists_subcommands_and_explains_fit(capsys):
    assert [n for n, _ in SUBCOMMANDS][0] == "fit"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["fit", "--help"])
    text = capsys.readouterr().out
    for word in ("--data", "--out", "--config", "--set", "--resume", "--init", "--steps", "--device", "torchrun"):
        assert word in text
    assert main([]) == 2  # no subcommand: help + status 2


# ------------------------------------------------------------------------------------------------ run folder
def test_fit_writes_run_folder(straight, root):
    run = straight.run_dir
    assert straight.step == 6 and len(straight.losses) == 6 and all(math.isfinite(x) for x in straight.losses)
    cfg = config_from_dict(json.loads((run / "config.json").read_text()))
    assert cfg == load_config("tiny", FAST)
    for name in ("last.pt", "best.pt", "split.json", "metrics.jsonl"):
        assert (run / name).is_file(), name
    last = load_checkpoint(run / "last.pt")
    assert last["step"] == 6 and last["config"] == cfg.to_dict() and last["data"] == str(root)
    assert set(last) >= {"model", "optimizer", "scheduler", "scaler", "rng", "best_metric", "split"}
    best = load_checkpoint(run / "best.pt")
    assert best["step"] in (4, 6) and best["best_metric"] == last["best_metric"]
    kinds = [json.loads(x)["kind"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert kinds.count("train") == 6 and kinds.count("val") == 2
    val = straight.val
    assert 0.0 <= val["precision"] <= 1.0 and 0.0 <= val["recall"] <= 1.0 and val["episodes"] == 4
    model, cfg2, _ = load_model(run / "best.pt")
    assert cfg2 == cfg and not model.training
    pytest.importorskip("tensorboard")
    assert list((run / "tb").glob("events.out.tfevents.*"))


def test_refuses_to_overwrite_a_run(straight, root, capsys):
    assert main(["fit", "--data", str(root), "--out", str(straight.run_dir), "--config", "tiny", "--steps", "1"]) == 2
    assert "--resume" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- resume / init / seed
def test_same_seed_same_losses(straight, root, tmp_path):
    again = fit(_opts(root, tmp_path / "again", steps=3))
    assert again.losses == straight.losses[:3]  # bit for bit on the CPU


def test_loader_workers_do_not_change_the_run(straight, root, tmp_path):
    """Episodes depend only on (seed, epoch, index), so a loader worker (the `small` preset's) gives the same
    losses and validation as building them in the training process (the reference run has ``train.workers=0``)."""
    assert load_config("tiny").train.workers == 0 and load_config("small").train.workers == 1
    run = fit(_opts(root, tmp_path / "one-worker", "train.workers=1", steps=5))
    assert run.losses == straight.losses[:5]
    val = [json.loads(x) for x in (tmp_path / "one-worker" / "metrics.jsonl").read_text().splitlines()]
    ref = [json.loads(x) for x in (straight.run_dir / "metrics.jsonl").read_text().splitlines()]
    pick = lambda rows: [(r["step"], r["loss"]) for r in rows if r["kind"] == "val" and r["step"] == 4]  # noqa: E731
    assert pick(val) == pick(ref) and len(pick(val)) == 1  # the validation at step 4: same episodes, same loss


def test_resume_continues_step_optimiser_schedule_and_data(straight, root, tmp_path):
    run = tmp_path / "resumed"
    first = fit(_opts(root, run, steps=3))
    assert first.step == 3 and first.losses == straight.losses[:3]
    mid = load_checkpoint(run / "last.pt")
    assert mid["step"] == 3
    # A resume that runs no step saves exactly the optimiser state it loaded.
    fit(FitOptions(out=run, resume=True, steps=3, progress=False, device="cpu"))
    same = load_checkpoint(run / "last.pt")
    for pid, st in mid["optimizer"]["state"].items():
        for key, t in st.items():
            assert torch.equal(t, same["optimizer"]["state"][pid][key]), (pid, key)
    # Resume to the end (data folder from the checkpoint, schedule from the run's config).
    rest = fit(FitOptions(out=run, resume=True, progress=False, device="cpu"))
    assert rest.step == 6 and rest.losses == straight.losses[3:]  # the batches and weights of the straight run
    end = load_checkpoint(run / "last.pt")
    ref = load_checkpoint(straight.run_dir / "last.pt")
    assert end["step"] == 6
    assert all(float(s["step"]) == 6 for s in end["optimizer"]["state"].values())  # Adam's counters continued
    cfg = config_from_dict(end["config"])
    assert all(g["lr"] == pytest.approx(get_lr(5, cfg.optim)) for g in end["optimizer"]["param_groups"])
    for k, v in ref["model"].items():
        torch.testing.assert_close(end["model"][k], v, rtol=0, atol=0)


def test_init_loads_weights_only(straight, root, tmp_path):
    src = straight.run_dir / "last.pt"
    run = tmp_path / "init"
    r0 = fit(_opts(root, run, init=src, steps=0))
    assert r0.step == 0
    ck = load_checkpoint(run / "last.pt")
    ref = load_checkpoint(src)
    assert ck["step"] == 0 and ck["optimizer"]["state"] == {} and ck["best_metric"] is not None
    for k, v in ref["model"].items():
        assert torch.equal(ck["model"][k], v), k
    run2 = tmp_path / "init2"
    r2 = fit(_opts(root, run2, init=src, steps=2))
    ck2 = load_checkpoint(run2 / "last.pt")
    assert r2.step == 2 and all(float(s["step"]) == 2 for s in ck2["optimizer"]["state"].values())
    assert ck2["optimizer"]["param_groups"][0]["lr"] == pytest.approx(get_lr(1, config_from_dict(ck2["config"]).optim))


def test_keyboard_interrupt_saves_last(root, tmp_path, monkeypatch):
    import trainer.fit as fit_mod

    real = fit_mod.get_lr
    fired = []

    def interrupting(step, o):  # Ctrl-C arrives during step 2 (once)
        if step == 2 and not fired:
            fired.append(step)
            raise KeyboardInterrupt
        return real(step, o)

    monkeypatch.setattr(fit_mod, "get_lr", interrupting)
    res = fit(_opts(root, tmp_path / "int"))
    assert res.interrupted and res.step == 2
    assert load_checkpoint(tmp_path / "int" / "last.pt")["step"] == 2


# ----------------------------------------------------------------------------------------------------- errors
def test_missing_and_empty_dataset_folders(tmp_path, capsys):
    assert main(["fit", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r"), "--config", "tiny"]) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "python -m generator render" in err
    (tmp_path / "empty").mkdir()
    assert main(["fit", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "r"), "--config", "tiny"]) == 1
    assert "not a readable dataset folder" in capsys.readouterr().err


def test_objects_that_cannot_be_split(tmp_path, capsys):
    two = make_fake_dataset(tmp_path / "two", shards=1, width=64, height=48, num_objects=2, scenes_per_shard=1,
                            views_per_scene=2, objects_per_scene=(2, 2), seed=1)
    assert main(["fit", "--data", str(two), "--out", str(tmp_path / "r"), "--config", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "cannot split" in err and "split.num_groups" in err


# ------------------------------------------------------------------------------------------------- subprocess
def test_python_m_trainer_fit_subprocess(root, tmp_path):
    run = tmp_path / "sub"
    cmd = [sys.executable, "-m", "trainer", "fit", "--data", str(root), "--out", str(run), "--config", "tiny",
           "--steps", "1", "--quiet", "--device", "cpu"] + [a for o in FAST for a in ("--set", o)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert p.returncode == 0, p.stderr[-2000:]
    assert "done: step 1" in p.stdout
    assert (run / "last.pt").is_file() and (run / "best.pt").is_file() and (run / "config.json").is_file()


def test_torchrun_two_cpu_ranks(root, tmp_path):
    """``torchrun --nproc_per_node 2`` on the CPU (gloo): both ranks train, rank 0 writes the run folder."""
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "trainer", "fit", "--data", str(root), "--out", str(run), "--config", "tiny", "--steps", "2",
           "--quiet", "--device", "cpu"] + [a for o in FAST for a in ("--set", o)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr[-3000:]
    assert "device cpu x2" in p.stdout + p.stderr and p.stdout.count("done: step 2") == 1  # rank 0 reports
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["step"] == 2 and ckpt["world_size"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def test_checkpoint_selection_ignores_a_metric_from_too_few_matches():
    """One lucky match in 96 validation episodes (F1 0.0002) does not make a worse-loss checkpoint the best; a
    metric from at least one match per episode does."""
    from trainer.fit import _better, _metric_value

    best = (0.0, 2.60)  # an earlier validation: no match above the threshold, loss 2.60
    fluke = {"f1": 0.0002, "predicted": 1.0, "episodes": 96.0, "loss": 2.70}
    assert _metric_value("f1", fluke) == 0.0 and not _better("f1", fluke, best)
    assert _better("f1", {**fluke, "loss": 2.50}, best)  # still compared by loss
    real = {"f1": 0.12, "predicted": 480.0, "episodes": 96.0, "loss": 2.70}
    assert _metric_value("f1", real) == 0.12 and _better("f1", real, best)
    assert not _better("f1", {**real, "f1": 0.11}, (0.12, 2.9))
    assert _better("loss", {**fluke, "loss": 2.59}, best) and not _better("loss", fluke, best)
