"""``python -m trainer config show`` / ``config presets``: the trainer config, every key with its value, meaning
(``trainer.config``'s field comments, else the sentence of its section's docstring that names it) and choices or
bounds where its ``validate()`` checks them with the shared validators (``generator.config_docs.validate_rules``)."""

from __future__ import annotations

import argparse

__all__ = ["add_config_parser"]


def _load(name_or_file: str, overrides: list[str]):
    from trainer.config import load_config

    return load_config(name_or_file, overrides)


def _rules() -> dict[str, str]:
    from generator.config_docs import validate_rules
    from trainer import config

    return validate_rules(config)


def add_config_parser(sub: argparse._SubParsersAction) -> None:
    from generator.config_docs import add_config_parser as add
    from trainer.config import _LOADER

    add(sub, prog="python -m trainer", loader=_LOADER, load=_load, rules=_rules,
        set_example="split.preset=linemod --set data.crop_size=96")
