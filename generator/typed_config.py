"""Typed dataclass configs from JSON presets, ``base`` chains and ``key=value`` overrides.

The machinery shared by ``generator.config`` (render config) and ``trainer.config`` (trainer config):

* ``ConfigError``: the base of each config module's own error class (a ``ValueError`` whose message names the key).
* ``ConfigLoader``: one per config module. It holds the module's preset folder, the error class it raises and its
  wording and path rules (the only things in which the generator's and the trainer's loading differ; what differs
  in content is each module's declared sections). ``resolve`` reads a preset name or JSON file, follows its
  ``base`` chain (cycles are an error) and applies overrides on top (``apply_overrides``: ``key=value`` strings or
  a nested dict, merged with ``deep_merge``); ``build`` turns the resulting dict into the dataclass, checking every
  value against the field's annotation (``coerce``: bool, int, float, str, ``Any``, ``X | None``, fixed-length
  ``tuple[...]``, ``list[X]``, ``dict[...]``, nested dataclasses) and rejecting unknown keys. ``check_*`` are small
  validators that raise the module's error.
* ``ConfigRoot``: a mixin for the top-level dataclass: ``to_dict()`` (JSON-ready), ``hash()`` and
  ``validate_sections()`` (``check_section`` of each section in field order: the section's own ``validate()``, or
  the config's rule for every section, e.g. the render config's table of bounds).

A config module uses it like this::

    class ConfigError(typed_config.ConfigError): ...

    _LOADER = typed_config.ConfigLoader(Path(__file__).parent / "configs", ConfigError)

    @dataclass
    class MyConfig(typed_config.ConfigRoot):
        seed: int = 0
        data: DataConfig = field(default_factory=DataConfig)  # a section: a dataclass with defaults

        def validate(self) -> MyConfig:
            self.validate_sections()  # DataConfig.validate() checks its own keys
            return self

    def load_config(name_or_file: str = "default", overrides: list[str] | None = None) -> MyConfig:
        return _LOADER.build(MyConfig, _LOADER.resolve(name_or_file, overrides)).validate()

    def reload_with(saved: dict, overrides: list[str]) -> MyConfig:  # e.g. a run's saved config and --set
        return _LOADER.build(MyConfig, _LOADER.apply_overrides(saved, overrides)).validate()
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A config value is unknown, of the wrong type or out of range. The message names the key."""


def deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """``b`` over ``a``, recursively into dicts present in both; neither input is modified."""
    out = dict(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def plain(x: Any) -> Any:
    """Dicts, lists and tuples (recursively) as dicts and lists: what JSON writes."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    return x


class ConfigRoot:
    """Mixin for a top-level config dataclass: its resolved dict and a hash of it."""

    def to_dict(self) -> dict[str, Any]:
        return plain(dataclasses.asdict(self))

    def hashed_dict(self) -> dict[str, Any]:
        """What ``hash()`` covers: ``to_dict()``; a config may leave out a section at its defaults (one added after
        outputs with the old hash existed)."""
        return self.to_dict()

    def hash(self) -> str:
        """SHA-256 of the canonical JSON (sorted keys) of ``hashed_dict()``: everything the config determines."""
        return hashlib.sha256(json.dumps(self.hashed_dict(), sort_keys=True).encode()).hexdigest()

    def validate_sections(self) -> None:
        """``check_section`` of every section (a dataclass field), in field order."""
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            section = getattr(self, f.name)
            if dataclasses.is_dataclass(section):
                self.check_section(f.name, section)

    def check_section(self, name: str, section: Any) -> None:
        """One section's checks: its own ``validate()`` where it has one (a config may declare a rule for all)."""
        if hasattr(section, "validate"):
            section.validate()


@dataclass(frozen=True)
class ConfigLoader:
    """Loading, merging, checking and validating for one config module (see the module docstring).

    Args:
        preset_dir: the folder of ``<name>.json`` presets.
        error: the ``ConfigError`` subclass every error is raised as.
        preset_label: names the presets in "unknown <preset_label> preset 'x'".
        override_form: the shape a ``key=value`` override is told to have when it has no ``=``.
        unknown_where: where an unknown key of a section is (a format string of ``prefix``, the section's key).
        close_match_hint: unknown keys end with "did you mean 'section.key'?" when one is close.
        resolve_paths: a relative ``.json`` base is relative to the file naming it and cycles are found on resolved
            paths; False: both as given (relative to the working directory).

    A file's top-level ``"comment"`` (a preset's explanation) is dropped. A section given as an object is built from
    its class's defaults with the given keys checked and set.
    """

    preset_dir: Path
    error: type[ConfigError] = ConfigError
    preset_label: str = "config"
    override_form: str = "section.key=value"
    unknown_where: str = " in section {prefix!r}"
    close_match_hint: bool = True
    resolve_paths: bool = True

    # ------------------------------------------------------------------------------------------ construction
    def coerce(self, tp: Any, value: Any, key: str) -> Any:
        """Check/convert a JSON value against a type annotation, raising the error class naming ``key``."""
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            if value is None and type(None) in args:
                return None
            errors = []
            for a in args:
                if a is type(None):
                    continue
                try:
                    return self.coerce(a, value, key)
                except ConfigError as e:
                    errors.append(str(e))
            raise self.error(errors[0] if errors else f"{key}: invalid value {value!r}")
        if origin is list:
            if not isinstance(value, list | tuple):
                raise self.error(f"{key} must be a list, got {value!r}")
            return [self.coerce(args[0], v, f"{key}[{i}]") for i, v in enumerate(value)] if args else list(value)
        if origin is tuple:
            if not isinstance(value, list | tuple) or len(value) != len(args):
                raise self.error(f"{key} must be a list of {len(args)} values, got {value!r}")
            return tuple(self.coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
        if origin is dict:
            if not isinstance(value, dict):
                raise self.error(f"{key} must be an object, got {value!r}")
            return dict(value)
        if dataclasses.is_dataclass(tp):
            return self.build(tp, value, key)
        if tp is bool:
            if not isinstance(value, bool):
                raise self.error(f"{key} must be true or false, got {value!r}")
            return value
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.error(f"{key} must be an integer, got {value!r}")
            return value
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.error(f"{key} must be a number, got {value!r}")
            return float(value)
        if tp is str:
            if not isinstance(value, str):
                raise self.error(f"{key} must be a string, got {value!r}")
            return value
        if tp is Any:
            return value
        raise self.error(f"{key}: unsupported type {tp}")

    def build(self, cls: type, data: Any, prefix: str = "") -> Any:
        """The dataclass ``cls`` from a dict (missing keys: defaults); ``prefix`` is its key in messages."""
        if not isinstance(data, dict):
            raise self.error(f"{prefix or 'config'} must be an object, got {data!r}")
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            where = self.unknown_where.format(prefix=prefix) if prefix else ""
            close = difflib.get_close_matches(unknown[0], names, n=1) if self.close_match_hint else []
            hint = f"; did you mean {(prefix + '.' if prefix else '') + close[0]!r}?" if close else ""
            raise self.error(f"unknown config key(s){where}: {unknown} (known: {sorted(names)}){hint}")
        kwargs = {}
        for name in names:
            if name in data:
                kwargs[name] = self.coerce(hints[name], data[name], f"{prefix}.{name}" if prefix else name)
        return cls(**kwargs)

    # ----------------------------------------------------------------------------------------------- layers
    def preset_names(self) -> list[str]:
        """The presets' names (``<name>.json`` in the preset folder), sorted."""
        return sorted(p.stem for p in self.preset_dir.glob("*.json"))

    def load_layer(self, name_or_file: str | Path, seen: tuple[str, ...] = ()) -> dict[str, Any]:
        """A preset or JSON file as a dict with its ``base`` chain merged under it (``seen``: the files below)."""
        p = Path(name_or_file)
        if p.suffix == ".json" or p.exists():
            if not p.is_file():
                raise self.error(f"config file {p} does not exist")
            src = p
        else:
            src = self.preset_dir / f"{name_or_file}.json"
            if not src.is_file():
                raise self.error(
                    f"unknown {self.preset_label} preset {str(name_or_file)!r} (presets: {self.preset_names()}; "
                    "or give a .json file)"
                )
        ident = str(src.resolve()) if self.resolve_paths else str(src)
        if ident in seen:
            raise self.error(f"config {src}: circular 'base' chain {list(seen)}")
        try:
            data = json.loads(src.read_text())
        except (OSError, ValueError) as e:
            raise self.error(f"config {src}: not valid JSON: {e}") from e
        if not isinstance(data, dict):
            raise self.error(f"config {src}: top level must be an object")
        data.pop("comment", None)
        base = data.pop("base", None)
        if base is not None:
            if not isinstance(base, str):
                raise self.error(f"config {src}: 'base' must be a preset name or file")
            if self.resolve_paths and base.endswith(".json") and not Path(base).is_absolute():
                base = str(src.parent / base)
            data = deep_merge(self.load_layer(base, (*seen, ident)), data)
        return data

    def parse_override(self, s: str) -> dict[str, Any]:
        """``"data.crop_size=64"`` -> ``{"data": {"crop_size": 64}}`` (the value is parsed as JSON, else a string)."""
        if "=" not in s:
            raise self.error(f"override {s!r} must look like {self.override_form}")
        key, raw = s.split("=", 1)
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        out: dict[str, Any] = {}
        cur = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = value
        return out

    def resolve(
        self, name_or_file: str | Path, overrides: Sequence[str] | dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """A preset name or JSON file (with its ``base`` chain) plus ``key=value`` strings or a nested dict on top."""
        return self.apply_overrides(self.load_layer(name_or_file), overrides)

    def apply_overrides(
        self, data: dict[str, Any], overrides: Sequence[str] | dict[str, Any] | None
    ) -> dict[str, Any]:
        """``data`` (a resolved config dict, e.g. one saved beside a run) with ``key=value`` strings (in order) or a
        nested dict merged on top; ``data`` itself is not modified."""
        if isinstance(overrides, dict):
            return deep_merge(data, overrides)
        for o in overrides or []:
            data = deep_merge(data, self.parse_override(o))
        return data

    # ------------------------------------------------------------------------------------------- validators
    def check_positive(self, name: str, v: float) -> None:
        if not v > 0:
            raise self.error(f"{name} must be > 0, got {v!r}")

    def check_probability(self, name: str, v: float) -> None:
        if not 0.0 <= v <= 1.0:
            raise self.error(f"{name} must be in [0, 1], got {v!r}")

    def check_choice(self, name: str, v: str, options: tuple[str, ...]) -> None:
        if v not in options:
            raise self.error(f"{name} must be one of {list(options)}, got {v!r}")

    def check_range(self, name: str, r: tuple[float, float], lo: float | None = None, hi: float | None = None) -> None:
        """A ``[min, max]`` pair with min <= max, within ``[lo, hi]`` where given."""
        a, b = r
        if a > b:
            raise self.error(f"{name} is a [min, max] range but min > max: {list(r)}")
        if lo is not None and a < lo:
            raise self.error(f"{name} must be >= {lo}, got {list(r)}")
        if hi is not None and b > hi:
            raise self.error(f"{name} must be <= {hi}, got {list(r)}")
