"""One option vocabulary for ``python -m generator`` (issue 33): a dataset a command reads is ``--data DIR``, a folder
it writes is ``--out DIR``. The older positional forms (``verify DIR``, ``export-bop DIR OUT``) are kept as aliases.

``alias_positionals(parser)`` turns a subcommand's positional ``dir`` / ``out`` into optional positionals and adds
the ``--data`` / ``--out`` option beside each; ``resolve_aliases(args)`` (called by ``main`` after parsing) merges
the two forms into the positional's attribute, which the command functions read: positionals fill, in order, the
slots not given as options; a slot given both ways with different values, or not at all, is a ``UsageError``
(exit 2, one ``error:`` line).
"""

from __future__ import annotations

import argparse

from generator.errors import UsageError

__all__ = ["ALIASES", "alias_positionals", "resolve_aliases"]

#: positional dest -> (option, metavar, what it names)
ALIASES = {"dir": ("--data", "DIR", "dataset folder"), "out": ("--out", "OUT", "output folder")}


def alias_positionals(parser: argparse.ArgumentParser) -> None:
    """Give ``parser``'s positional ``dir`` / ``out`` their option form (``--data`` / ``--out``); no-op without."""
    slots = []
    for action in list(parser._actions):
        if action.option_strings or action.dest not in ALIASES:
            continue
        flag, metavar, _what = ALIASES[action.dest]
        if flag in parser._option_string_actions:  # the option exists already (preview --out): leave both alone
            continue
        text = action.help or ALIASES[action.dest][2]
        parser.add_argument(flag, dest=f"{action.dest}_opt", metavar=metavar, default=None, help=text)
        action.nargs, action.required, action.default, action.metavar = "?", False, None, metavar
        action.help = f"the same as {flag} (the positional form, kept)"
        slots.append((action.dest, f"{action.dest}_opt", flag, True))
    if slots:
        parser.set_defaults(_aliases=tuple(slots))


def resolve_aliases(args: argparse.Namespace) -> None:
    """Merge each aliased slot's option and positional value into the positional's attribute (see the module)."""
    slots = getattr(args, "_aliases", ())
    if not slots:
        return
    free = [s for s in slots if getattr(args, s[1]) is None]
    given = [getattr(args, s[0]) for s in slots if getattr(args, s[0]) is not None]
    if len(given) <= len(free):  # positionals fill the slots not given as options, in order
        for s in slots:
            setattr(args, s[0], None)
        for s, v in zip(free, given, strict=False):
            setattr(args, s[1], v)
    cmd = getattr(args, "cmd", None) or "this command"
    for pos, opt, flag, required in slots:
        p, o = getattr(args, pos), getattr(args, opt)
        if p is not None and o is not None and str(p) != str(o):
            raise UsageError(f"{cmd}: {flag} given twice, as {flag} {o} and as the positional {p}: give one")
        value = o if o is not None else p
        if value is None and required:
            raise UsageError(f"{cmd}: no {ALIASES[pos][2]}: give {flag} {ALIASES[pos][1]}")
        setattr(args, pos, value)
