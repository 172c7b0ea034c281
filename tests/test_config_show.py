"""One CLI vocabulary (issue 33): ``config show`` / ``config presets`` of both command lines, bare-string ``--set``
values, and ``python -m trainer --help`` without torch."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass

import pytest

from generator import config_docs

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("groups",):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _cli(name: str):
    if name == "generator":
        from generator.cli import main
        from generator.config import load_config, preset_names
    else:
        from trainer.cli import main
        from trainer.config import load_config, preset_names
    return main, load_config, preset_names


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def _shown(text: str) -> dict[str, list[str]]:
    """``config show``'s text: key -> the indented lines below its ``key = value`` line."""
    rows: dict[str, list[str]] = {}
    key = None
    for line in text.splitlines():
        if line.startswith("    ") and key is not None:
            rows[key].append(line.strip())
        elif " = " in line and not line.startswith(("#", "[")):
            key = line.split(" = ", 1)[0]
            rows[key] = [line.split(" = ", 1)[1]]
        else:
            key = None
    return rows


# ------------------------------------------------------------------------------------------------ config show
@pytest.mark.parametrize("cli", ["generator", "trainer"])
def test_config_show_prints_every_key_with_its_value_and_a_meaning_or_type(cli, capsys):
    main, load_config, preset_names = _cli(cli)
    for preset in preset_names():
        assert main(["config", "show", "--config", preset]) == 0
        rows = _shown(capsys.readouterr().out)
        want = _flat(load_config(preset).to_dict())
        assert set(rows) == set(want), (preset, set(rows) ^ set(want))
        for key, value in want.items():
            shown, *doc = rows[key]
            assert json.loads(shown) == value, key
            assert doc and doc[0], f"{preset}: {key} has no type or meaning line"


def test_every_generator_field_has_a_comment_and_numbers_show_their_bounds():
    """generator/config.py: every field has its comment (trailing, or the block above it); every number of
    ``BOUNDS`` shows its bound, every choice of ``validate()`` its options."""
    from generator.config import BOUNDS, GeneratorConfig
    from generator.tools.config_show import rules

    r = rules()
    rows = config_docs.config_rows(GeneratorConfig(), r)
    missing = [row.key for row in rows if row.source != "comment" and row.key != "seed"]
    assert not missing, f"fields of generator/config.py without a comment: {missing}"
    by_key = {row.key: row for row in rows}
    for key in BOUNDS:
        assert by_key[key].rule, key
    assert by_key["camera.width"].rule == "in (0, 16384] (an image side in pixels)"
    assert by_key["camera.distance_m"].rule == "[min, max], each >= 0.05"
    assert by_key["render.device"].rule.startswith("one of CPU, GPU, CUDA")
    assert by_key["scene.placement"].rule == "one of physics, floor"


def test_trainer_rules_come_from_its_validators():
    from trainer import config

    r = config_docs.validate_rules(config)
    assert r["split.mode"] == "one of modulo, random, lists, preset, all_test"
    assert r["data.crop_size"] == "> 0" and r["data.deform_prob"] == "in [0, 1]"  # loops over literal names
    assert r["model.attention_layers"] == "one of self, cross"  # f"model.attention_layers[{i}]"
    assert r["train.amp"] == "one of auto, bf16, fp16, off"


@dataclass
class _Example:
    """An example. ``e`` is described here only; so is nothing else."""

    a: int = 1  # the a
    b: int = 2  # b's comment, which goes on
    # on the next line (lower case: a continuation) before a field with its own comment
    c: int = 3  # c's own
    # The block above d: d's comment.
    d: int = 4
    e: int = 5
    f: int = 6  # f, continued
    # below, up to the blank line

    g: int = 7


def test_field_comments_trailing_continued_and_above():
    c = config_docs.field_comments(_Example)
    assert c["a"] == "the a"
    assert c["b"] == ("b's comment, which goes on on the next line (lower case: a continuation) before a field with "
                      "its own comment")
    assert c["c"] == "c's own"
    assert c["d"] == "The block above d: d's comment."
    assert "e" not in c and "g" not in c
    assert c["f"] == "f, continued below, up to the blank line"
    assert config_docs.docstring_mentions(_Example, "e") == "``e`` is described here only"
    assert config_docs.docstring_mentions(_Example, "g") is None


@pytest.mark.parametrize("cli", ["generator", "trainer"])
def test_presets_are_listed(cli, capsys):
    main, _, preset_names = _cli(cli)
    assert main(["config", "presets"]) == 0
    listed = [ln.split()[0] for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert listed == preset_names()
    with pytest.raises(SystemExit):
        main(["config", "show", "--help"])
    text = capsys.readouterr().out
    assert all(f"  {n} " in text or text.count(f"  {n}\n") for n in preset_names())


# ------------------------------------------------------------------------------------------- --set key=value
@pytest.mark.parametrize("cli, sets, want", [
    ("generator", ["render.device=gpu", "scene.placement=floor", "assets.meshes=folder:/x y"],
     {"render.device": "gpu", "scene.placement": "floor", "assets.meshes": "folder:/x y"}),
    ("generator", ["camera.width=320", "render.denoise=false", "camera.distance_m=[0.5, 0.6]", "assets.hdris=null"],
     {"camera.width": 320, "render.denoise": False, "camera.distance_m": [0.5, 0.6], "assets.hdris": None}),
    ("trainer", ["split.preset=linemod", "eval.protocol=linemod"], {"split.preset": "linemod",
                                                                      "eval.protocol": "linemod"}),
    ("trainer", ['split.preset="linemod"', "data.crop_size=96", "model.cnn_widths=[16,32,64,128]", "eval.icp=true"],
     {"split.preset": "linemod", "data.crop_size": 96, "model.cnn_widths": [16, 32, 64, 128], "eval.icp": True}),
])
def test_set_takes_json_or_a_bare_string(cli, sets, want, capsys):
    main, _, _ = _cli(cli)
    assert main(["config", "show", "--json", *[a for s in sets for a in ("--set", s)]]) == 0
    got = _flat(json.loads(capsys.readouterr().out))
    for k, v in want.items():
        assert got[k] == v, k


def test_parse_override_json_else_string():
    from generator.config import parse_override

    assert parse_override("a.b=linemod") == {"a": {"b": "linemod"}}
    assert parse_override("a.b=3") == {"a": {"b": 3}}
    assert parse_override("a=[1, 2]") == {"a": [1, 2]}
    assert parse_override("a=true") == {"a": True}
    assert parse_override("a=x=y") == {"a": "x=y"}


@pytest.mark.parametrize("cli, bad", [("generator", "render.sampels=3"), ("trainer", "split.prest=linemod"),
                                      ("trainer", "data.crop_size=big"), ("generator", "nosection=1")])
def test_bad_key_or_value_is_exit_2_with_one_error_line(cli, bad):
    r = _run("-m", cli, "config", "show", "--set", bad)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: config: "), r.stderr
    assert r.stdout == ""


# ------------------------------------------------------------------------------------------ help without torch
_NO_TORCH = """
import runpy, sys
sys.argv = {argv!r}
try:
    runpy.run_module("trainer", run_name="__main__")
except SystemExit as e:
    code = e.code
heavy = sorted(m for m in ("torch", "scipy", "open3d") if m in sys.modules)
print("HEAVY", heavy, code)
"""


@pytest.mark.parametrize("argv", [["trainer", "--help"], ["trainer", "fit", "--help"], ["trainer", "eval", "--help"],
                                  ["trainer", "predict", "--help"], ["trainer", "config", "show"]])
def test_trainer_help_does_not_import_torch(argv):
    r = _run("-c", _NO_TORCH.format(argv=argv))
    last = r.stdout.strip().splitlines()[-1]
    assert last in ("HEAVY [] 0", "HEAVY [] None"), (last, r.stderr[-2000:])
