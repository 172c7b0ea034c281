"""What ``config show`` prints: each key of a typed config (``generator.typed_config``) with its value, its meaning
and its bounds or choices, read from the config module's own source.

* ``field_comments(cls)``: a dataclass's field -> its comment: the trailing ``# ...`` on the field's line (with the
  comment lines right below it when they continue it: followed by a blank line or the end of the class, or starting
  in lower case or with a quote before a field with its own comment), else the comment block right above the field.
  A field with neither has no entry (``config show`` then prints its type only); ``docstring_mentions`` finds a
  sentence of the class docstring that names it (````name````) instead.
* ``validate_rules(module)``: key -> rule, from the calls of the module's ``ConfigLoader`` validators
  (``check_choice``: "one of ...", ``check_positive``: "> 0", ``check_probability``: "in [0, 1]") with a literal key
  (or an f-string over a loop of literal names) anywhere in the module (its ``validate()`` methods).
* ``config_rows`` / ``format_config``: every key of a resolved config in field order, ``section.key``.
* ``add_config_parser``: the ``config show`` / ``config presets`` sub-commands for one command line.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import io
import json
import re
import shutil
import textwrap
import tokenize
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from generator import typed_config

__all__ = ["KeyDoc", "add_config_parser", "config_rows", "docstring_mentions", "field_comments", "format_config",
           "preset_comment", "validate_rules"]


def _clean(lines: list[str]) -> str:
    return " ".join(t for t in (ln.strip() for ln in lines) if t)


def field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` of a dataclass, from its source (see the module docstring); {} without a source."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    comments: dict[int, tuple[str, bool]] = {}  # line (1-based) -> (text, comment-only line)
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            row, col = tok.start
            comments[row] = (tok.string[1:].strip(), not lines[row - 1][:col].strip())
    body = ast.parse(src).body[0]
    if not isinstance(body, ast.ClassDef):
        return {}
    fields = [(n.target.id, n.lineno, n.end_lineno or n.lineno) for n in body.body
              if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)]
    names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {f[0] for f in fields}
    starts = {n.lineno for n in body.body}
    trailing: dict[str, list[str]] = {}
    above: dict[str, list[str]] = {}
    for name, first, last in fields:
        own = [comments[r][0] for r in range(first, last + 1) if r in comments and not comments[r][1]]
        block, r = [], first - 1  # the comment-only lines right above
        while r >= 1 and comments.get(r, ("", False))[1]:
            block.insert(0, comments[r][0])
            r -= 1
        if block:
            above[name] = block
        if own:
            trailing[name] = own
    # comment-only lines right below a field with a trailing comment: its continuation, or the next field's block
    for name, _first, last in fields:
        if name not in trailing:
            continue
        below, r = [], last + 1
        while r <= len(lines) and comments.get(r, ("", False))[1]:
            below.append(comments[r][0])
            r += 1
        if not below:
            continue
        nxt = next((f for f in fields if f[1] == r), None) if r in starts else None
        if nxt is None:  # a blank line, the end of the class or a method: the block continues this field's comment
            trailing[name] += below
        elif nxt[0] in trailing and (below[0][:1].islower() or below[0][:1] in "\"'`("):
            trailing[name] += below
            above.pop(nxt[0], None)
    out = {}
    for name, _, _ in fields:
        if name in names and (name in trailing or name in above):
            out[name] = _clean(trailing.get(name) or above[name])
    return out


def _doc_text(cls: type) -> str:
    """``cls``' docstring as one line, without its paragraph headings (a line with an indented paragraph below)."""
    doc = inspect.getdoc(cls) or ""
    if dataclasses.is_dataclass(cls) and doc.startswith(f"{cls.__name__}("):  # dataclass's generated signature
        return ""
    lines = doc.splitlines()
    indent = [len(ln) - len(ln.lstrip()) for ln in lines]
    kept = [ln for i, ln in enumerate(lines)
            if not (i + 1 < len(lines) and ln.strip() and indent[i + 1] > indent[i] and ln.strip()[-1] not in ".,:;)")]
    return " ".join(" ".join(kept).split())


def docstring_mentions(cls: type, name: str, limit: int = 200) -> str | None:
    """The first clause (up to a ``;`` or a sentence's end) of ``cls``' docstring that names ````name````: its meaning
    where the field has no comment (cut at ``limit`` characters); None when none does."""
    for clause in re.split(r"(?<=;)\s+|(?<=\.)\s+(?=[A-Z`(])", _doc_text(cls)):
        if f"``{name}``" in clause:
            clause = clause.strip().rstrip(";")
            return clause if len(clause) <= limit else clause[: limit - 3].rsplit(" ", 1)[0] + " ..."
    return None


def _first_sentence(doc: str | None, limit: int = 240) -> str:
    text = " ".join((doc or "").split())
    m = re.search(r"(?<=\.)\s+(?=[A-Z`(])", text)
    text = text[: m.start()] if m else text
    return text if len(text) <= limit else text[: limit - 3].rsplit(" ", 1)[0] + " ..."


# ------------------------------------------------------------------------------------------ validate() rules
_CHECKS = {"check_choice": "choice", "check_positive": "> 0", "check_probability": "in [0, 1]"}


def _imports(tree: ast.Module) -> dict[str, str]:
    """Every ``import`` / ``from ... import`` of the module (also inside functions): local name -> module or
    ``module:attribute``."""
    out = {}
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            for a in n.names:
                out[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(n, ast.ImportFrom) and n.module and not n.level:
            for a in n.names:
                out[a.asname or a.name] = f"{n.module}:{a.name}"
    return out


def _resolve(node: ast.expr, module: ModuleType, imports: dict[str, str]) -> Any:
    """A literal, or a name / attribute of the module or of what it imports; raises ValueError otherwise."""
    try:
        return ast.literal_eval(node)
    except ValueError:
        pass
    if isinstance(node, ast.Name):
        if hasattr(module, node.id):
            return getattr(module, node.id)
        where = imports.get(node.id)
        if where:
            mod, _, attr = where.partition(":")
            try:
                m = importlib.import_module(mod)
                if not attr:
                    return m
                return getattr(m, attr) if hasattr(m, attr) else importlib.import_module(f"{mod}.{attr}")
            except ImportError as e:
                raise ValueError(node.id) from e
    if isinstance(node, ast.Attribute):
        base = _resolve(node.value, module, imports)
        if hasattr(base, node.attr):
            return getattr(base, node.attr)
    raise ValueError(ast.dump(node))


def _keys(node: ast.expr, loops: dict[str, tuple]) -> list[str]:
    """The config keys a validator's first argument names: a literal, or an f-string over loop variables of literal
    tuples (``f"data.{name}"``); an index (``f"model.x[{i}]"``) names the list ``model.x``."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if not isinstance(node, ast.JoinedStr):
        return []
    parts: list[list[str]] = [[""]]
    for v in node.values:
        if isinstance(v, ast.Constant):
            parts.append([str(v.value)])
        elif isinstance(v, ast.FormattedValue) and isinstance(v.value, ast.Name) and v.value.id in loops:
            parts.append([str(x) for x in loops[v.value.id]])
        else:  # an index or another expression: the key up to it
            head = "".join(p[0] for p in parts if len(p) == 1)
            return [head.rstrip("[")] if head.endswith("[") else []
    keys = [""]
    for p in parts:
        keys = [k + x for k in keys for x in p]
    return keys


def validate_rules(module: ModuleType) -> dict[str, str]:
    """``{"section.key": rule}`` from the module's calls of its ``ConfigLoader``'s ``check_*`` validators."""
    try:
        tree = ast.parse(inspect.getsource(module))
    except (OSError, TypeError, SyntaxError):
        return {}
    imports = _imports(tree)
    checker: dict[str, str] = {}  # the module's names of the loader's validators (``_choice = _LOADER.check_choice``)
    for name, v in vars(module).items():
        f = getattr(v, "__func__", None)
        if f is not None and isinstance(getattr(v, "__self__", None), typed_config.ConfigLoader):
            if f.__name__ in _CHECKS:
                checker[name] = f.__name__
    rules: dict[str, str] = {}

    def visit(node: ast.AST, loops: dict[str, tuple]) -> None:
        if isinstance(node, ast.For) and isinstance(node.target, ast.Name):
            try:
                seq = ast.literal_eval(node.iter)
            except ValueError:
                seq = None
            if isinstance(seq, tuple | list) and all(isinstance(x, str) for x in seq):
                loops = {**loops, node.target.id: tuple(seq)}
        if isinstance(node, ast.Call) and node.args:
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            kind = checker.get(name) or (name if isinstance(f, ast.Attribute) and name in _CHECKS else None)
            if kind:
                rule = _CHECKS[kind]
                if rule == "choice":
                    try:
                        options = _resolve(node.args[2], module, imports) if len(node.args) > 2 else None
                    except ValueError:
                        options = None
                    rule = "one of " + ", ".join(map(str, options)) if options else ""
                for key in _keys(node.args[0], loops):
                    if rule and key not in rules:
                        rules[key] = rule
        for child in ast.iter_child_nodes(node):
            visit(child, loops)

    visit(tree, {})
    return rules


# ------------------------------------------------------------------------------------------------- the rows
@dataclass(frozen=True)
class KeyDoc:
    """One key of a resolved config: ``key`` (``section.name``), its value, annotation, meaning (None: none
    written), bounds or choices ("" where the config states none in a table) and where the meaning came from
    (``comment``, ``docstring`` or ``""``)."""

    key: str
    value: Any
    type: str
    meaning: str | None
    rule: str
    source: str


def config_rows(cfg: Any, rules: dict[str, str] | None = None, prefix: str = "") -> list[KeyDoc]:
    """Every key of a config dataclass instance, sections (nested dataclasses) expanded in field order."""
    rules = rules or {}
    cls = type(cfg)
    comments = field_comments(cls)
    rows = []
    for f in dataclasses.fields(cfg):
        key, v = f"{prefix}{f.name}", getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            rows += config_rows(v, rules, f"{key}.")
            continue
        meaning, source = comments.get(f.name), "comment"
        if meaning is None:
            meaning, source = docstring_mentions(cls, f.name), "docstring"
        tp = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        rows.append(KeyDoc(key, typed_config.plain(v), tp, meaning, rules.get(key, ""), source if meaning else ""))
    return rows


def section_docs(cfg: Any) -> dict[str, str]:
    """``{section: first sentence of its class docstring}`` for the sections that have one."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            doc = inspect.getdoc(type(v)) or ""
            if doc and not doc.startswith(f"{type(v).__name__}("):
                out[f.name] = _first_sentence(doc)
    return out


def format_config(cfg: Any, rules: dict[str, str] | None = None, width: int | None = None) -> str:
    """The resolved config as text: per key ``key = value`` (JSON), then, indented, its type, bounds or choices and
    meaning; a section starts with ``[section]`` and its class docstring's first sentence."""
    width = width or max(60, min(120, shutil.get_terminal_size((100, 24)).columns))
    heads = section_docs(cfg)
    out: list[str] = []
    section = None
    for r in config_rows(cfg, rules):
        sec = r.key.split(".", 1)[0] if "." in r.key else ""
        if sec != section:
            section = sec
            if sec:
                out += ["", f"[{sec}]"]
                if sec in heads:
                    out += textwrap.wrap(heads[sec], width, initial_indent="# ", subsequent_indent="# ")
        out.append(f"{r.key} = {json.dumps(r.value)}")
        what = r.type + (f", {r.rule}" if r.rule else "")
        text = f"{what}: {r.meaning}" if r.meaning else what
        out += textwrap.wrap(text, width, initial_indent="    ", subsequent_indent="    ",
                             break_on_hyphens=False) or ["    " + what]
    return "\n".join(out).lstrip("\n") + "\n"


def preset_comment(loader: typed_config.ConfigLoader, name: str) -> str:
    """A preset's top-level ``"comment"`` (first sentence) or its ``base``; "" when it has neither."""
    try:
        data = json.loads((loader.preset_dir / f"{name}.json").read_text())
    except (OSError, ValueError):
        return ""
    if not isinstance(data, dict):
        return ""
    text = _first_sentence(str(data.get("comment", "")), limit=120)
    base = data.get("base")
    return f"{text} (base: {base})" if base and text else (f"base: {base}" if base else text)


# --------------------------------------------------------------------------------------------- sub-commands
def add_config_parser(sub: argparse._SubParsersAction, *, prog: str, loader: typed_config.ConfigLoader,
                      load: Callable[[str, list[str]], Any], rules: Callable[[], dict[str, str]],
                      default: str = "default", set_example: str = "section.key=value") -> argparse.ArgumentParser:
    """``config show [--config X] [--set KEY=VALUE ...] [--json]`` and ``config presets`` for one command line.

    ``load(name_or_file, overrides)`` returns the validated config (raising the module's ``ConfigError``, which the
    command line's ``main`` turns into one ``error: config: ...`` line, exit 2); ``rules()`` the key -> bounds or
    choices to print."""
    names = loader.preset_names()
    listing = "\n".join(f"  {n:12s} {preset_comment(loader, n)}".rstrip() for n in names)
    p = sub.add_parser("config", help="the config: every key with its value, meaning and bounds (config show); the "
                       "presets (config presets)",
                       description=f"presets:\n{listing}", formatter_class=argparse.RawDescriptionHelpFormatter)
    csub = p.add_subparsers(dest="config_cmd", metavar="{show,presets}", required=True)
    show = csub.add_parser(
        "show", help="print the resolved config: every key, its value, type, bounds or choices and meaning",
        description="Print the resolved config (a preset or JSON file, its base chain and --set overrides, "
        "validated): every key of every section with its value, its type, its bounds or choices where the config "
        "checks them by a table, and its meaning.",
        epilog=f"presets:\n{listing}\n\nexamples:\n  {prog} config show --config tiny\n  {prog} config show --set "
        f"{set_example}\n  {prog} config show --config tiny --json > resolved.json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    show.add_argument("--config", default=default, help=f"preset name ({', '.join(names)}) or a JSON file "
                      f"(default {default})")
    show.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                      help="override one value (repeatable): VALUE is JSON (8, true, [1, 2], null), anything else "
                      "a string (--set split.preset=linemod)")
    show.add_argument("--json", action="store_true", help="the resolved config only, as JSON (what runs save)")

    def run_show(args: argparse.Namespace) -> int:
        cfg = load(args.config, list(args.overrides))
        if args.json:
            print(json.dumps(cfg.to_dict(), indent=1))
        else:
            print(f"# {prog} config show --config {args.config}"
                  + "".join(f" --set {o}" for o in args.overrides) + f"  (hash {cfg.hash()[:12]})")
            print(format_config(cfg, rules()), end="")
        return 0

    show.set_defaults(func=run_show)
    pr = csub.add_parser("presets", help="list the presets (name, what it is for)")

    def run_presets(args: argparse.Namespace) -> int:
        print(listing)
        return 0

    pr.set_defaults(func=run_presets)
    return p
