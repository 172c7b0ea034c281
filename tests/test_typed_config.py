"""The shared typed-config machinery (generator.typed_config) on its own: presets, base chains, checks, overrides."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from generator import typed_config
from generator.typed_config import ConfigLoader


class MyError(typed_config.ConfigError):
    """A module's own error class, as each config module defines one."""


@dataclass
class Sec:
    size: int = 4
    scale: float = 1.0
    span: tuple[float, float] = (0.0, 1.0)
    ids: list[int] = field(default_factory=lambda: [1, 2])
    groups: list[list[int]] | None = None
    label: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Root(typed_config.ConfigRoot):
    seed: int = 0
    sec: Sec = field(default_factory=Sec)
    other: Sec = field(default_factory=lambda: Sec(size=9))


@dataclass
class Checked:
    size: int = 1

    def validate(self) -> None:
        if self.size <= 0:
            raise MyError(f"checked.size must be > 0, got {self.size}")


@dataclass
class WithChecks(typed_config.ConfigRoot):
    seed: int = 0
    checked: Checked = field(default_factory=Checked)


def _write(path: Path, data: Any) -> Path:
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def loader(tmp_path: Path) -> ConfigLoader:
    presets = tmp_path / "presets"
    presets.mkdir()
    _write(presets / "small.json", {"comment": "the small one", "seed": 1, "sec": {"size": 2, "label": "s"}})
    _write(presets / "smaller.json", {"base": "small", "sec": {"size": 1}})
    _write(presets / "loop_a.json", {"base": "loop_b"})
    _write(presets / "loop_b.json", {"base": "loop_a"})
    return ConfigLoader(presets, MyError, preset_label="test config")


def test_preset_names_and_base_inheritance(loader: ConfigLoader):
    assert loader.preset_names() == ["loop_a", "loop_b", "small", "smaller"]
    # smaller inherits seed and sec.label from small, overrides sec.size; the comment key is dropped
    assert loader.resolve("smaller") == {"seed": 1, "sec": {"size": 1, "label": "s"}}
    cfg = loader.build(Root, loader.resolve("smaller", ["sec.span=[0.5, 2]", "other.label=x"]))
    assert (cfg.seed, cfg.sec.size, cfg.sec.label, cfg.sec.span) == (1, 1, "s", (0.5, 2.0))
    assert (cfg.sec.scale, cfg.sec.ids, cfg.other.label) == (1.0, [1, 2], "x")
    assert cfg.other.size == 4  # a section given as an object is built from its class's defaults
    assert loader.resolve("small", {"sec": {"size": 7}})["sec"] == {"size": 7, "label": "s"}  # dict overrides


def test_apply_overrides_on_a_saved_dict_and_sections_validate(loader: ConfigLoader):
    saved = loader.build(Root, loader.resolve("smaller")).to_dict()
    out = loader.apply_overrides(saved, ["sec.size=7", "other.label=y", "sec.size=8"])  # in order: the last wins
    assert (out["sec"]["size"], out["sec"]["label"], out["other"]["label"], out["other"]["size"]) == (8, "s", "y", 9)
    assert saved["sec"]["size"] == 1  # the input is not modified
    assert loader.apply_overrides(saved, {"seed": 3})["seed"] == 3 and loader.apply_overrides(saved, None) == saved
    with pytest.raises(MyError, match=r"^override 'seed' must look like section\.key=value$"):
        loader.apply_overrides(saved, ["seed"])

    loader.build(WithChecks, {"checked": {"size": 2}}).validate_sections()
    with pytest.raises(MyError, match=r"^checked.size must be > 0, got 0$"):
        loader.build(WithChecks, {"checked": {"size": 0}}).validate_sections()
    seen = []

    @dataclass
    class OneRule(WithChecks):
        def check_section(self, name: str, section: Any) -> None:  # a rule for every section instead
            seen.append((name, section.size))

    OneRule(checked=Checked(size=0)).validate_sections()
    assert seen == [("checked", 0)]


def test_file_base_relative_to_the_file_and_to_the_working_directory(tmp_path: Path, monkeypatch):
    sub = tmp_path / "sub"
    sub.mkdir()
    _write(sub / "parent.json", {"seed": 5})
    child = _write(sub / "child.json", {"base": "parent.json", "sec": {"size": 3}})
    assert ConfigLoader(tmp_path, MyError).resolve(child) == {"seed": 5, "sec": {"size": 3}}
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MyError, match=r"^config file parent.json does not exist$"):
        ConfigLoader(tmp_path, MyError, resolve_paths=False).resolve(child)


def test_circular_base_chain_is_an_error(loader: ConfigLoader, tmp_path: Path):
    with pytest.raises(MyError) as e:
        loader.resolve("loop_a")
    presets = tmp_path / "presets"
    assert str(e.value) == (
        f"config {presets / 'loop_a.json'}: circular 'base' chain "
        f"[{str((presets / 'loop_a.json').resolve())!r}, {str((presets / 'loop_b.json').resolve())!r}]"
    )
    self_loop = _write(tmp_path / "self.json", {"base": "self.json"})
    with pytest.raises(MyError, match="circular 'base' chain"):
        loader.resolve(self_loop)


def test_unknown_presets_files_and_bad_json(loader: ConfigLoader, tmp_path: Path):
    with pytest.raises(MyError) as e:
        loader.resolve("huge")
    assert str(e.value) == (
        "unknown test config preset 'huge' (presets: ['loop_a', 'loop_b', 'small', 'smaller']; or give a .json file)"
    )
    with pytest.raises(MyError, match=r"config file .*missing.json does not exist"):
        loader.resolve(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(MyError, match=r"bad.json: not valid JSON"):
        loader.resolve(bad)
    with pytest.raises(MyError, match=r"top level must be an object"):
        loader.resolve(_write(tmp_path / "list.json", [1, 2]))
    with pytest.raises(MyError, match=r"'base' must be a preset name or file"):
        loader.resolve(_write(tmp_path / "num.json", {"base": 3}))


def test_unknown_key_names_the_section_and_a_close_match(loader: ConfigLoader, tmp_path: Path):
    with pytest.raises(MyError) as e:
        loader.build(Root, {"sec": {"sise": 3}})
    known = "['extra', 'groups', 'ids', 'label', 'scale', 'size', 'span']"
    hint = "; did you mean 'sec.size'?"
    assert str(e.value) == f"unknown config key(s) in section 'sec': ['sise'] (known: {known}){hint}"
    with pytest.raises(MyError) as e:
        loader.build(Root, {"sede": 1})
    assert str(e.value) == "unknown config key(s): ['sede'] (known: ['other', 'sec', 'seed']); did you mean 'seed'?"
    with pytest.raises(MyError) as e:
        loader.build(Root, {"zzz": 1})
    assert str(e.value) == "unknown config key(s): ['zzz'] (known: ['other', 'sec', 'seed'])"  # nothing close
    plain_words = ConfigLoader(tmp_path, MyError, unknown_where=" in {prefix}", close_match_hint=False)
    with pytest.raises(MyError) as e:
        plain_words.build(Root, {"sec": {"sise": 3}})
    assert str(e.value) == f"unknown config key(s) in sec: ['sise'] (known: {known})"


def test_coercion_of_tuples_lists_optionals_and_dicts(loader: ConfigLoader):
    c = loader.coerce
    assert c(tuple[float, float], [1, 2.5], "k") == (1.0, 2.5)
    assert isinstance(c(tuple[float, float], [1, 2], "k")[0], float)
    assert c(list[int], (3, 4), "k") == [3, 4]
    assert c(list[list[int]] | None, [[1], [2, 3]], "k") == [[1], [2, 3]]
    assert c(list[list[int]] | None, None, "k") is None
    assert c(str | None, "a", "k") == "a" and c(float, 3, "k") == 3.0 and c(dict[str, Any], {"a": 1}, "k") == {"a": 1}
    for tp, value, message in [
        (tuple[float, float], [1.0], "k must be a list of 2 values, got [1.0]"),
        (tuple[int, int], [1, "a"], "k[1] must be an integer, got 'a'"),
        (list[int], 5, "k must be a list, got 5"),
        (list[list[int]] | None, [[1], [2, "x"]], "k[1][1] must be an integer, got 'x'"),
        (str | None, 3, "k must be a string, got 3"),
        (int, True, "k must be an integer, got True"),
        (float, "1", "k must be a number, got '1'"),
        (bool, 1, "k must be true or false, got 1"),
        (dict[str, Any], [], "k must be an object, got []"),
        (set[int], [], "k: unsupported type set[int]"),
    ]:
        with pytest.raises(MyError) as e:
            c(tp, value, "k")
        assert str(e.value) == message
    with pytest.raises(MyError, match=r"^sec must be an object, got 3$"):
        loader.build(Root, {"sec": 3})
    with pytest.raises(MyError, match=r"^config must be an object, got \[\]$"):
        loader.build(Root, [])


def test_override_parsing_and_merging(tmp_path: Path):
    lay = ConfigLoader(tmp_path, MyError)
    assert lay.parse_override("sec.span=[1, 2]") == {"sec": {"span": [1, 2]}}
    assert lay.parse_override(" a.b.c =true") == {"a": {"b": {"c": True}}}
    assert lay.parse_override("sec.label=hello world") == {"sec": {"label": "hello world"}}  # not JSON: a string
    assert lay.parse_override("sec.label=a=b") == {"sec": {"label": "a=b"}}
    with pytest.raises(MyError, match=r"^override 'sec\.size' must look like section\.key=value$"):
        lay.parse_override("sec.size")
    with pytest.raises(MyError, match=r"must look like key\.sub=value$"):
        ConfigLoader(tmp_path, MyError, override_form="key.sub=value").parse_override("x")
    a, b = {"sec": {"extra": {"p": {"q": 1}}, "size": 1}}, {"sec": {"extra": {"p": {"r": 2}}}}
    assert typed_config.deep_merge(a, b) == {"sec": {"extra": {"p": {"q": 1, "r": 2}}, "size": 1}}
    assert typed_config.deep_merge(a, {"sec": 3}) == {"sec": 3}  # a non-dict replaces
    assert a == {"sec": {"extra": {"p": {"q": 1}}, "size": 1}}  # inputs are not modified


def test_errors_validators_and_root_dict_hash(loader: ConfigLoader):
    assert issubclass(MyError, ValueError)
    with pytest.raises(MyError, match=r"^x must be > 0, got 0$"):
        loader.check_positive("x", 0)
    with pytest.raises(MyError, match=r"^p must be in \[0, 1\], got 1\.5$"):
        loader.check_probability("p", 1.5)
    with pytest.raises(MyError, match=r"^m must be one of \['a', 'b'\], got 'c'$"):
        loader.check_choice("m", "c", ("a", "b"))
    with pytest.raises(MyError, match=r"min > max: \[2, 1\]"):
        loader.check_range("r", (2, 1))
    with pytest.raises(MyError, match=r"^r must be <= 5, got \[1, 6\]$"):
        loader.check_range("r", (1, 6), lo=0, hi=5)
    cfg = loader.build(Root, {"sec": {"span": [0, 2]}})
    d = cfg.to_dict()
    assert d["sec"]["span"] == [0.0, 2.0] and d["other"]["size"] == 9 and json.loads(json.dumps(d)) == d
    assert cfg.hash() == loader.build(Root, d).hash() and len(cfg.hash()) == 64
    assert cfg.hash() != loader.build(Root, {"seed": 1}).hash()
