"""One CLI vocabulary across ``python -m generator`` and ``python -m trainer`` (issue 33): every subparser of both
command lines is walked; a dataset a command reads is ``--data DIR`` (the positional form kept as an alias), ``--out``
is a folder, ``--quiet`` is on every command that prints progress, every option has a help line without reST
markup, and bad input gives the exit statuses of ``generator.errors``' table. No torch: the parsers need none."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from generator.cli import build_parser as generator_parser
from generator.cli import main as generator_main
from generator.errors import EXIT_INPUT, EXIT_OK, EXIT_USAGE
from trainer.cli import build_parser as trainer_parser

REPO = Path(__file__).resolve().parents[1]

#: Commands that read a dataset: the dataset is ``--data DIR``.
READS_DATASET = {"generator verify", "generator stats", "generator index", "generator preview",
                 "generator export-bop", "generator migrate", "trainer fit", "trainer eval", "trainer predict"}
#: Commands that print progress (a bar, or lines off a terminal): each has ``--quiet``.
PRINTS_PROGRESS = {"generator render", "generator render-shard", "generator verify", "generator export-bop",
                   "generator migrate", "generator assets prepare", "generator assets stats",
                   "generator assets fetch-hdris", "trainer fit", "trainer eval"}


def _walk(parser: argparse.ArgumentParser, path: str):
    yield path, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield from _walk(sp, f"{path} {name}")


def _commands() -> dict[str, argparse.ArgumentParser]:
    out = dict(_walk(generator_parser(), "generator"))
    out.update(_walk(trainer_parser(), "trainer"))
    return out


COMMANDS = _commands()


def _shown(parser: argparse.ArgumentParser):
    """The actions ``--help`` lists (not -h, not the hidden aliases, not the sub-command collection)."""
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction | argparse._SubParsersAction) or a.help == argparse.SUPPRESS:
            continue
        yield a


def test_the_lists_name_commands_that_exist():
    missing = (READS_DATASET | PRINTS_PROGRESS) - set(COMMANDS)
    assert not missing


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_every_option_has_a_plain_help_line(cmd):
    parser = COMMANDS[cmd]
    for a in _shown(parser):
        assert a.help and a.help.strip(), f"{cmd} {a.option_strings or a.dest}: no help"
        assert "``" not in a.help, f"{cmd} {a.option_strings or a.dest}: reST markup in {a.help!r}"
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for ca in a._choices_actions:
                assert ca.help and "``" not in ca.help, f"{cmd} {ca.dest}: {ca.help!r}"
    for text in (parser.description, parser.epilog):
        assert "``" not in (text or ""), f"{cmd}: reST markup in its description or epilog"


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_a_dataset_input_is_data(cmd):
    parser = COMMANDS[cmd]
    positional_dir = any(not a.option_strings and a.dest == "dir" for a in parser._actions)
    if positional_dir:  # the older positional form: only beside --data, and optional
        assert cmd in READS_DATASET, f"{cmd} takes a positional dataset folder: add it to READS_DATASET"
        assert next(a for a in parser._actions if a.dest == "dir").nargs == "?"
    if cmd in READS_DATASET:
        assert "--data" in parser._option_string_actions, f"{cmd}: the dataset is not --data"
    old = parser._option_string_actions.get("--from-dataset")  # predict's old name: listed as deprecated
    assert old is None or "deprecated" in old.help


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_out_is_a_folder(cmd):
    a = COMMANDS[cmd]._option_string_actions.get("--out")
    if a is None or a.help == argparse.SUPPRESS:
        return
    text = a.help.lower()
    assert "folder" in text and not re.search(r"\bfile\b|png path|json\)", text), f"{cmd} --out: {a.help!r}"


@pytest.mark.parametrize("cmd", sorted(PRINTS_PROGRESS))
def test_quiet_where_progress_is_printed(cmd):
    assert "--quiet" in COMMANDS[cmd]._option_string_actions


def test_old_names_still_parse():
    g, t = generator_parser(), trainer_parser()
    assert t.parse_args(["predict", "--checkpoint", "c.pt", "--from-dataset", "D"]).from_dataset == "D"
    assert t.parse_args(["predict", "--checkpoint", "c.pt", "--data", "D"]).from_dataset == "D"
    assert g.parse_args(["assets", "prepare", "--out", "t.json"]).out == "t.json"
    assert g.parse_args(["assets", "prepare", "--table", "t.json"]).out == "t.json"


def test_parsing_the_trainer_needs_no_torch():
    code = "import sys; from trainer.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "False", res.stderr


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from generator.testing import make_fake_dataset

    return make_fake_dataset(tmp_path_factory.mktemp("vocab") / "ds", shards=1, width=32, height=24,
                             num_objects=2, scenes_per_shard=1, views_per_scene=2, seed=5)


def _run(capsys, argv):
    try:
        rc = generator_main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own usage errors
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


ROWS = [
    ("verify --data /no/such", lambda ds, t: ["verify", "--data", t / "nope", "--quiet"], EXIT_INPUT, ""),
    ("verify without a dataset", lambda ds, t: ["verify"], EXIT_USAGE, "error: verify: no dataset folder"),
    ("verify DIR --data OTHER", lambda ds, t: ["verify", ds, "--data", t / "other"], EXIT_USAGE, "given twice"),
    ("verify DIR --data DIR", lambda ds, t: ["verify", ds, "--data", ds, "--quiet"], EXIT_OK, ""),
    ("verify --data DIR", lambda ds, t: ["verify", "--data", ds, "--quiet"], EXIT_OK, ""),
    ("verify DIR (the old form)", lambda ds, t: ["verify", ds, "--quiet"], EXIT_OK, ""),
    ("stats --data DIR", lambda ds, t: ["stats", "--data", ds, "--json"], EXIT_OK, ""),
    ("stats --data /no/such", lambda ds, t: ["stats", "--data", t / "nope"], EXIT_INPUT, "error: "),
    ("preview --image unwritable", lambda ds, t: ["preview", "--data", ds, "--image", "/proc/nope/x.png"],
     EXIT_INPUT, "error: "),
    ("preview --image and --out", lambda ds, t: ["preview", "--data", ds, "--image", t / "a.png", "--out", t / "o"],
     EXIT_USAGE, "exclude each other"),
    ("export-bop without --out", lambda ds, t: ["export-bop", "--data", ds], EXIT_USAGE, "give --out OUT"),
    ("export-bop --data /no/such --out", lambda ds, t: ["export-bop", "--data", t / "nope", "--out", t / "bop"],
     EXIT_INPUT, "error: "),
    ("migrate without a dataset", lambda ds, t: ["migrate"], EXIT_USAGE, "give --data DIR"),
]


@pytest.mark.parametrize("argv,code,text", [pytest.param(a, c, x, id=i) for i, a, c, x in ROWS])
def test_exit_statuses(capsys, ds, tmp_path, argv, code, text):
    rc, out, err = _run(capsys, argv(ds, tmp_path))
    assert rc == code, (out, err)
    assert text in err
    if code != EXIT_OK:
        assert "Traceback" not in err and len([ln for ln in err.splitlines() if ln.startswith("error:")]) <= 1


def test_preview_image_and_out_folder(capsys, ds, tmp_path):
    assert _run(capsys, ["preview", "--data", ds, "--image", tmp_path / "a.png", "--frames", 1])[0] == EXIT_OK
    assert (tmp_path / "a.png").is_file()
    assert _run(capsys, ["preview", "--data", ds, "--out", tmp_path / "o", "--frames", 1])[0] == EXIT_OK
    assert (tmp_path / "o" / "preview.png").is_file()
    rc, _, err = _run(capsys, ["preview", ds, "--out", tmp_path / "old.png", "--frames", 1])  # the old form
    assert rc == EXIT_OK and (tmp_path / "old.png").is_file() and "deprecated" in err


def test_export_bop_both_forms(capsys, ds, tmp_path):
    assert _run(capsys, ["export-bop", ds, tmp_path / "a", "--quiet"])[0] == EXIT_OK
    assert _run(capsys, ["export-bop", "--data", ds, "--out", tmp_path / "b", "--quiet"])[0] == EXIT_OK
    assert _run(capsys, ["export-bop", "--data", ds, tmp_path / "c", "--quiet"])[0] == EXIT_OK
    assert all((tmp_path / d / "models").is_dir() for d in "abc")


def test_progress_off_a_terminal_is_periodic_lines(capsys, monkeypatch):
    import generator.progress as gp

    monkeypatch.setattr(gp, "LINE_EVERY_S", 0.0)
    for _ in gp.tqdm(range(3), desc="work", unit="shard"):  # capsys: stderr is not a terminal
        pass
    err = capsys.readouterr().err
    assert "work: 3/3 shard" in err and "(done)" in err and "\r" not in err
    bar = gp.tqdm(total=3, desc="quiet", disable=True)  # --quiet
    bar.update(3)
    bar.close()
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_help_is_exit_0_and_an_unknown_flag_exit_2(capsys, cmd):
    top, *path = cmd.split()
    build = generator_parser if top == "generator" else trainer_parser
    for argv, code in ((path + ["--help"], EXIT_OK), (path + ["--no-such-flag"], EXIT_USAGE)):
        with pytest.raises(SystemExit) as e:
            build().parse_args(argv)
        assert e.value.code == code, (cmd, argv)
    assert "``" not in capsys.readouterr().out
