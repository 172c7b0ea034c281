"""Bad input for every subcommand of ``python -m trainer`` (fit, eval, predict): one ``error: ...`` line, the
documented exit status (``generator.errors``), never a traceback; checkpoints that are not ones, weights that do
not fit the config (which keys differ), stale temporary checkpoint files."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from generator.errors import EXIT_INPUT, EXIT_OK, EXIT_USAGE

pytestmark = pytest.mark.torch

REPO = Path(__file__).resolve().parents[1]
FAST = ["optim.max_steps=2", "optim.warmup_steps=1", "train.eval_every=2", "train.eval_episodes=2",
        "train.log_every=1", "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128"]
SETS = [a for o in FAST for a in ("--set", o)]
EVAL = ["--k", "4", "--max-queries", "1", "--baselines", "", "--device", "cpu", "--quiet"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny dataset, a run of ``trainer fit`` on it (best.pt, last.pt) and a folder of broken checkpoints."""
    import torch

    from generator.testing import make_fake_dataset
    from trainer.cli import main

    d = tmp_path_factory.mktemp("robust-trainer")
    root = make_fake_dataset(d / "ds", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=3,
                             views_per_scene=4, seed=1)
    assert main(["fit", "--data", str(root), "--out", str(d / "run"), "--config", "tiny", "--device", "cpu",
                 "--quiet", *SETS]) == 0
    bad = d / "bad"
    bad.mkdir()
    good = (d / "run" / "best.pt").read_bytes()
    (bad / "text.pt").write_text("hi\n")
    (bad / "empty.pt").write_bytes(b"")
    (bad / "truncated.pt").write_bytes(good[: len(good) // 2])
    with zipfile.ZipFile(bad / "zip.pt", "w") as z:
        z.writestr("a.txt", "hello")
    torch.save({"a": 1}, bad / "plain.pt")
    torch.save({"x": Path("a")}, bad / "class.pt")  # weights_only refuses the pickled class
    ck = torch.load(d / "run" / "best.pt", weights_only=True)
    torch.save({**ck, "config": {"model": {"feat_dim": "wide"}}}, bad / "config.pt")
    torch.save({**ck, "model": {"w": 3}}, bad / "model.pt")
    torch.save({**ck, "version": 99}, bad / "version.pt")
    (bad / "crc.pt").write_bytes(_flip_in_member(good, "data/"))
    with zipfile.ZipFile(io.BytesIO(good)) as src, zipfile.ZipFile(bad / "deflated.pt", "w", zipfile.ZIP_DEFLATED) \
            as dst:  # a zip bomb's way in: torch.save never compresses
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info.filename))
    return root, d


def _flip_in_member(data: bytes, part: str) -> bytes:
    """Flip one byte inside the first stored member whose name contains ``part`` (its CRC no longer matches)."""
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        info = next(i for i in z.infolist() if part in i.filename and i.file_size > 16)
    b = bytearray(data)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    b[start + info.compress_size // 2] ^= 0xFF
    return bytes(b)


def call(capsys, argv):
    from trainer.cli import main

    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else EXIT_INPUT
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _damaged(root, tmp_path, damage):
    d = tmp_path / "ds"
    shutil.copytree(root, d)
    damage(d)
    return d


def _truncate_annotations(d):
    p = d / "shards/shard-000001/annotations.npz"
    p.write_bytes(p.read_bytes()[:20])


def _symlink_shard(d):
    shutil.move(d / "shards/shard-000001", d.parent / "elsewhere")
    (d / "shards/shard-000001").symlink_to(d.parent / "elsewhere", target_is_directory=True)


def _shard_is_a_file(d):
    shutil.rmtree(d / "shards/shard-000001")
    (d / "shards/shard-000001").write_text("x")


CKPT_ROWS = [
    ("text.pt", "not a checkpoint (not a zip archive: starts with b'hi\\n'"),
    ("empty.pt", "empty file (0 B)"),
    ("truncated.pt", "truncated zip archive"),
    ("zip.pt", "a zip archive, but not one written by torch.save (no single top folder with data.pkl; members "
               "['a.txt'])"),
    ("plain.pt", "is not an FS6D-DPM checkpoint (found a dict without 'format', keys ['a'])"),
    ("class.pt", "torch cannot load it (UnpicklingError: "),
    ("config.pt", "its config cannot be rebuilt: "),
    ("model.pt", "'model' must be a non-empty dict of tensors"),
    ("version.pt", "checkpoint version 99; this trainer reads version(s) [1]"),
    ("crc.pt", "fails its CRC check (the file is damaged)"),
    ("deflated.pt", "compressed members ["),
]


@pytest.mark.parametrize("name, text", CKPT_ROWS, ids=[r[0] for r in CKPT_ROWS])
def test_checkpoints_that_are_not_ones(run, tmp_path, capsys, name, text):
    """``eval``, ``predict`` and ``fit --init`` read checkpoints the same way: exit 1, the file and its problem."""
    root, d = run
    ckpt = d / "bad" / name
    for argv in (["eval", "--data", root, "--checkpoint", ckpt, "--out", tmp_path / "ev", *EVAL],
                 ["predict", "--checkpoint", ckpt, "--from-dataset", root, "--out", tmp_path / "pr"],
                 ["fit", "--data", root, "--out", tmp_path / "r", "--config", "tiny", "--init", ckpt, "--device",
                  "cpu", "--quiet", *SETS]):
        rc, out, err = call(capsys, argv)
        assert rc == EXIT_INPUT, (argv[0], rc, err)
        assert text in err and str(ckpt) in err, (argv[0], err)
        assert [ln for ln in err.splitlines() if ln.startswith("error:")] == [err.strip().splitlines()[-1]]
    assert not (tmp_path / "r" / "last.pt").exists()


DATA_ROWS = [
    ("truncated annotations", _truncate_annotations, "annotations.npz: size 20 B differs from the manifest's"),
    ("shard folder a symlink out", _symlink_shard, "shard folder is a symlink out of the dataset"),
    ("shard replaced by a file", _shard_is_a_file, "shard path is a file, not a shard folder"),
]


@pytest.mark.parametrize("damage, text", [r[1:] for r in DATA_ROWS], ids=[r[0] for r in DATA_ROWS])
def test_corrupt_dataset_after_opening(run, tmp_path, capsys, damage, text):
    """The readers' clean message (``ShardFormatError``) is printed as one line, exit 1."""
    root, d = run
    data = _damaged(root, tmp_path, damage)
    rc, out, err = call(capsys, ["eval", "--data", data, "--checkpoint", d / "run" / "best.pt", "--out",
                                 tmp_path / "ev", *EVAL])
    assert rc == EXIT_INPUT and text in err, (rc, err)
    assert err.strip().splitlines()[-1].startswith("error: ")


def test_fit_bounds(run, tmp_path, capsys):
    root, _ = run
    base = ["fit", "--data", root, "--config", "tiny", "--device", "cpu", "--quiet", *SETS]
    rc, _, err = call(capsys, [*base, "--out", tmp_path / "a", "--steps", -5])
    assert rc == EXIT_USAGE and "error: --steps must be >= 0" in err and not (tmp_path / "a").exists()
    rc, _, err = call(capsys, [*base, "--out", tmp_path / "b", "--epochs", 0])
    assert rc == EXIT_USAGE and "error: --epochs must be >= 1, got 0" in err
    rc, out, err = call(capsys, [*base, "--out", tmp_path / "c", "--steps", 0])  # start-up only: valid
    assert rc == EXIT_OK and "done: step 0" in out and (tmp_path / "c" / "last.pt").is_file()


def test_resume_and_init_name_the_keys_that_differ(run, tmp_path, capsys):
    root, d = run
    r = tmp_path / "run"
    shutil.copytree(d / "run", r)
    rc, _, err = call(capsys, ["fit", "--out", r, "--resume", "--set", "model.feat_dim=32", "--device", "cpu",
                               "--quiet"])
    assert rc == EXIT_USAGE, err
    assert (f"error: {r}/last.pt: cannot load its weights: --resume with --set differs from the checkpoint's config "
            "in model.feat_dim 64 -> 32: the network's shape changes") in err
    assert "size mismatch" not in err and len(err.strip().splitlines()) <= 2  # a note line + the error
    rc, _, err = call(capsys, ["fit", "--data", root, "--out", tmp_path / "ft", "--config", "tiny", "--init",
                               d / "run" / "best.pt", "--device", "cpu", "--quiet", *SETS, "--set",
                               "model.feat_dim=32"])
    assert rc == EXIT_USAGE and "model.feat_dim 64 -> 32" in err and "this run's config (--config, --set)" in err
    (r / "last.pt").write_bytes((r / "last.pt").read_bytes()[:1000])
    rc, _, err = call(capsys, ["fit", "--out", r, "--resume", "--device", "cpu", "--quiet"])
    assert rc == EXIT_INPUT and f"checkpoint {r}/last.pt: truncated zip archive" in err


def test_config_diff():
    from trainer.checkpoint import config_diff, format_diff

    a = {"model": {"feat_dim": 64, "knn": 16}, "optim": {"lr": 1e-3}}
    b = {"model": {"feat_dim": 32, "knn": 16, "new": 1}, "optim": {"lr": 1e-4}}
    assert config_diff(a, b) == [("model.feat_dim", 64, 32), ("model.new", None, 1), ("optim.lr", 1e-3, 1e-4)]
    assert config_diff(a, b, "model") == [("model.feat_dim", 64, 32), ("model.new", None, 1)]
    assert format_diff(config_diff(a, b, "model")) == "model.feat_dim 64 -> 32, model.new None -> 1"


def test_stale_temporary_checkpoints_are_removed_at_the_next_save(tmp_path):
    import socket

    from trainer.checkpoint import _host, load_checkpoint, save_checkpoint

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that no longer exists (reaped)
    run = tmp_path / "run"
    run.mkdir()
    stale = [run / f".last.pt.tmp-{dead.pid}", run / f".last.pt.tmp-{_host()}-{dead.pid}"]
    kept = [run / f".last.pt.tmp-{_host()}-1",  # pid 1 is alive
            run / f".last.pt.tmp-otherhost-{dead.pid}",  # another host's pid means nothing here
            run / f".best.pt.tmp-{dead.pid}"]  # another file's (removed when that file is saved)
    for p in stale + kept:
        p.write_bytes(b"half a checkpoint")
    assert socket.gethostname()
    save_checkpoint({"config": {}, "model": {}}, run / "last.pt")
    assert [p.exists() for p in stale] == [False, False] and all(p.exists() for p in kept)
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".last.pt.tmp")) == sorted(
        p.name for p in kept if p.name.startswith(".last.pt"))
    with pytest.raises(Exception, match="'model' must be a non-empty dict of tensors"):
        load_checkpoint(run / "last.pt")


def test_subprocess_prints_one_line(run, tmp_path):
    root, d = run
    r = subprocess.run([sys.executable, "-m", "trainer", "eval", "--data", str(root), "--checkpoint",
                        str(d / "bad" / "text.pt"), "--out", str(tmp_path / "ev"), "--quiet"], capture_output=True,
                       text=True, cwd=REPO, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == EXIT_INPUT and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        f"error: checkpoint {d}/bad/text.pt: not a checkpoint (not a zip archive: starts with b'hi\\n'; a checkpoint "
        "is what `trainer fit` writes, RUN/best.pt or RUN/last.pt)"]


# (id, argv given the dataset root, the run folder and tmp, expected status, text that must appear)
TABLE = [
    ("fit --steps -5", lambda r, d, t: ["fit", "--data", r, "--out", t / "a", "--steps", -5], EXIT_USAGE,
     "--steps must be >= 0"),
    ("fit --epochs 0", lambda r, d, t: ["fit", "--data", r, "--out", t / "a", "--epochs", 0], EXIT_USAGE,
     "--epochs must be >= 1"),
    ("fit --steps x", lambda r, d, t: ["fit", "--steps", "x"], EXIT_USAGE, "invalid int value"),
    ("fit --resume --init", lambda r, d, t: ["fit", "--out", d / "run", "--resume", "--init", d / "run" / "best.pt"],
     EXIT_USAGE, "--resume and --init exclude each other"),
    ("fit --set bogus", lambda r, d, t: ["fit", "--data", r, "--out", t / "a", "--config", "tiny", "--set",
                                         "model.bogus=1"], EXIT_USAGE, "bogus"),
    ("fit --resume without last.pt", lambda r, d, t: ["fit", "--out", t / "none", "--resume"], EXIT_INPUT,
     "last.pt does not exist (start the run without --resume first)"),
    ("fit --init text", lambda r, d, t: ["fit", "--data", r, "--out", t / "a", "--config", "tiny", "--init",
                                         d / "bad" / "text.pt"], EXIT_INPUT, "not a checkpoint"),
    pytest.param("fit --data /no/such", lambda r, d, t: ["fit", "--data", t / "nope", "--out", t / "a", "--config",
                                                         "tiny"], EXIT_INPUT, "does not exist"),
    ("eval --checkpoint text", lambda r, d, t: ["eval", "--data", r, "--checkpoint", d / "bad" / "text.pt",
                                                "--out", t / "e"], EXIT_INPUT, "not a checkpoint"),
    ("eval --k 0", lambda r, d, t: ["eval", "--data", r, "--checkpoint", d / "run" / "best.pt", "--out", t / "e",
                                    "--k", 0, *EVAL[2:]], EXIT_USAGE, "--k"),
    ("eval --baselines nope", lambda r, d, t: ["eval", "--data", r, "--checkpoint", d / "run" / "best.pt", "--out",
                                               t / "e", "--baselines", "nope"], EXIT_USAGE, "--baselines"),
    pytest.param("eval --checkpoint /no/such", lambda r, d, t: ["eval", "--data", r, "--checkpoint", t / "no.pt",
                                                                "--out", t / "e"], EXIT_INPUT, "no such file"),
    pytest.param("eval --data /no/such", lambda r, d, t: ["eval", "--data", t / "nope", "--checkpoint",
                                                          d / "run" / "best.pt", "--out", t / "e"], EXIT_INPUT,
                 "no such folder"),
    ("predict --checkpoint text", lambda r, d, t: ["predict", "--checkpoint", d / "bad" / "text.pt",
                                                   "--from-dataset", r, "--out", t / "p"], EXIT_INPUT,
     "not a checkpoint"),
    ("predict --k 0", lambda r, d, t: ["predict", "--checkpoint", d / "run" / "best.pt", "--from-dataset", r,
                                       "--out", t / "p", "--k", 0], EXIT_USAGE, "--k"),
    ("predict without views", lambda r, d, t: ["predict", "--checkpoint", d / "run" / "best.pt", "--out", t / "p"],
     EXIT_USAGE, "give --support FILES... and --query FILE, or --data DIR"),
    pytest.param("predict --checkpoint /no/such", lambda r, d, t: ["predict", "--checkpoint", t / "no.pt",
                                                                   "--from-dataset", r, "--out", t / "p"],
                 EXIT_INPUT, "no such file"),
    ("config show --set model.bogus=1", lambda r, d, t: ["config", "show", "--set", "model.bogus=1"], EXIT_USAGE,
     "error: config: unknown config key(s) in section 'model': ['bogus']"),
    ("config show --config nope", lambda r, d, t: ["config", "show", "--config", "nope"], EXIT_USAGE,
     "error: config: unknown trainer config preset 'nope'"),
    ("no subcommand", lambda r, d, t: [], EXIT_USAGE, "COMMAND"),
]


def _id(row) -> str:
    return row.values[0] if hasattr(row, "marks") else row[0]  # a pytest.param, or a plain row


@pytest.mark.parametrize("name, argv, code, text", TABLE,
                         ids=[_id(r) for r in TABLE])
def test_bad_input_table(name, argv, code, text, run, tmp_path, capsys):
    root, d = run
    rc, out, err = call(capsys, argv(root, d, tmp_path))
    assert "Traceback" not in out + err
    assert text in out + err, (rc, out, err)
    assert len([ln for ln in err.splitlines() if ln.startswith("error:")]) <= 1, err
    assert rc == code, (rc, err)


def test_every_trainer_subcommand_has_a_row():
    from trainer.cli import SUBCOMMANDS

    ids = [_id(r) for r in TABLE]
    assert {name for name, _ in SUBCOMMANDS} <= {i.split()[0] for i in ids}


def test_fit_says_which_recorded_shards_are_missing(run, tmp_path, capsys):
    """Training on fewer shards than ``render --shards N`` recorded is never silent."""
    from generator.run.dataset import record_num_shards
    from trainer.fit import note_missing_shards

    root, _ = run
    d = tmp_path / "ds"
    shutil.copytree(root, d)
    assert note_missing_shards(d) == [] and capsys.readouterr().err == ""  # no count recorded: nothing to say
    record_num_shards(d, 2)
    assert note_missing_shards(d) == [] and capsys.readouterr().err == ""
    shutil.rmtree(d / "shards" / "shard-000001")
    assert note_missing_shards(d) == [1]
    assert (f"note: {d}: 1 of the 2 shards that `render --shards 2` recorded are not complete (deleted, or still "
            "being rendered: 1); training on the 1 others.") in capsys.readouterr().err
    assert note_missing_shards(tmp_path / "nope") == []  # the loaders report a missing folder themselves
