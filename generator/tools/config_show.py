"""``python -m generator config show`` / ``config presets``: the render config, every key with its value, meaning
(``generator.config``'s field comments) and bounds (``generator.config.BOUNDS``) or choices (its ``validate()``)."""

from __future__ import annotations

import argparse

__all__ = ["add_config_parser", "bound_text", "rules"]


def bound_text(b) -> str:
    """A ``generator.config.Bound`` as text: ``> 0``, ``>= 1``, ``in (0, 16384]``."""
    lo = None if b.lo is None else f"{b.lo:g}"
    hi = None if b.hi is None else f"{b.hi:g}"
    what = f" ({b.what})" if b.what else ""
    if lo is not None and hi is not None:
        return f"in {'(' if b.lo_open else '['}{lo}, {hi}]{what}"
    if lo is not None:
        return f"{'>' if b.lo_open else '>='} {lo}{what}"
    return f"<= {hi}{what}" if hi is not None else ""


def rules() -> dict[str, str]:
    """Key -> bounds (``BOUNDS``; a ``[min, max]`` range: each end, min <= max) or choices (``validate()``)."""
    import dataclasses
    import typing

    from generator import config
    from generator.config_docs import validate_rules

    out = validate_rules(config)
    ranges = set()

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, f"{prefix}{f.name}.")
            elif typing.get_origin(tp) is tuple:
                ranges.add(f"{prefix}{f.name}")

    walk(config.GeneratorConfig, "")
    for key, b in config.BOUNDS.items():
        text = bound_text(b)
        out[key] = f"[min, max], each {text}" if key in ranges else text
    return out


def _load(name_or_file: str, overrides: list[str]):
    from generator.config import load_config

    return load_config(name_or_file, overrides)


def add_config_parser(sub: argparse._SubParsersAction) -> None:
    from generator.config import _LOADER
    from generator.config_docs import add_config_parser as add

    add(sub, prog="python -m generator", loader=_LOADER, load=_load, rules=rules,
        set_example="render.device=gpu --set camera.width=320")
