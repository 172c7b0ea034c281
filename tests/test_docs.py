"""The README and ``docs/`` as a user meets them: short, free of the project's own history, every link alive, every
command real. Needs neither bpy nor torch (without torch the trainer's flags are not checked).

Convention for fenced ``bash`` blocks in README.md and docs/*.md (FORMAT.md and results.md have their own
owners and are only link-checked): the block's first line (the second, after a ``#!`` line) is a comment that says
whether this test runs it:

    # run in tests ...               run here, as one ``bash -e`` script, in a temporary folder whose
                                     data/shapenet6d is a small dataset of the numpy test renderer (seconds)
    # not run in tests: <why>        not run (it renders with Blender, trains, needs downloads or a cluster)

Every bash block, run or not, has its commands checked: each ``python -m generator|trainer|bench.NAME ...`` names
a subcommand that exists, and every ``--flag`` it passes is in that subcommand's ``--help`` (run once per
subcommand, cached); in blocks that are not run, its ``--config PRESET --set KEY=VALUE`` load as that command's
config (keys exist, values fit); each ``make TARGET VAR=...`` names a Makefile target and variable.
``.venv/bin/python`` and ``python`` in a block run as this interpreter.

Fenced ``python`` blocks are run too, unless their first line is ``# not run in tests: <why>``. A page's blocks
that run share one such folder and run in page order, so a later block may use what an earlier one wrote.

Also: README.md has at most 250 lines; no page speaks of the project's history (numbered work periods, issue
numbers, commit hashes, "previous demo"); every relative link and image resolves (anchors included); every config
key a page names (``section.key``) exists; docs/api.md names every public name of ``generator.shards``;
docs/bad-input.md lists every exit status of ``generator.errors.EXIT_CODES``.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
#: Pages whose content others own: links checked, nothing else.
OTHERS = {ROOT / "docs" / "FORMAT.md"}
#: Pages the README links to before they exist.
PENDING: set = set()  # pages linked before they exist (none now)
PAGES = [README] + sorted(p for p in (ROOT / "docs").glob("*.md") if p not in OTHERS)
ALL_PAGES = PAGES + sorted(p for p in OTHERS if p.exists())
MAX_README_LINES = 250
RUN = "# run in tests"
NOT_RUN = "# not run in tests:"
BLOCK_TIMEOUT_S = 120

HISTORY = [
    (re.compile(r"\bsessions? \d+", re.I), "a numbered work period"),
    (re.compile(r"\bissues? \d+", re.I), "an issue number"),
    (re.compile(r"(?<![\w&/])#\d+\b"), "an issue reference"),
    (re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b"), "a commit hash"),
    (re.compile(r"\bprevious (demo|session|version)s?\b", re.I), "change narrative"),
    (re.compile(r"\bbefore this (session|change|commit|version)\b", re.I), "change narrative"),
    (re.compile(r"\bthe goal'?s? margins?\b", re.I), "the project's goals"),
]


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"

    @property
    def marker(self) -> str:
        lines = self.text.splitlines()
        if lines and lines[0].startswith("#!"):
            lines = lines[1:]
        return lines[0].strip() if lines else ""


def _blocks(page: Path) -> list[Block]:
    out, lang, start, body = [], None, 0, []
    for i, line in enumerate(page.read_text().splitlines(), 1):
        if lang is None and line.startswith("```"):
            lang, start, body = line[3:].strip(), i, []
        elif lang is not None and line.startswith("```"):
            out.append(Block(page, start, lang, "\n".join(body) + "\n"))
            lang = None
        elif lang is not None:
            body.append(line)
    assert lang is None, f"{page}: fence opened at line {start} is never closed"
    return out


def _prose(page: Path) -> str:
    """The page without its fenced blocks and inline code spans (where links are written)."""
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


# ------------------------------------------------------------------------------------------------ the README
def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines (at most {MAX_README_LINES}): move detail into docs/"


# ----------------------------------------------------------------------------------------------- no history
@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_project_history(page):
    found = []
    for i, line in enumerate(page.read_text().splitlines(), 1):
        for rx, what in HISTORY:
            for m in rx.finditer(line):
                found.append(f"{page.relative_to(ROOT)}:{i}: {what}: {m.group(0)!r}")
    assert not found, "say what a user gets, not how the project got there:\n" + "\n".join(found)


# ------------------------------------------------------------------------------------------------------ links
def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    s = re.sub(r"[`*_]", "", heading.strip().lower())
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


@functools.cache
def _anchors(page: Path) -> set[str]:
    names, counts = set(), {}
    for line in re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M).splitlines():
        m = re.match(r"#{1,6}\s+(.*)", line)
        if m:
            s = _slug(m.group(1))
            names.add(s if s not in counts else f"{s}-{counts[s]}")
            counts[s] = counts.get(s, 0) + 1
    return names


@pytest.mark.parametrize("page", ALL_PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_and_images_exist(page):
    prose = _prose(page)
    targets = re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", prose)
    targets += re.findall(r"<img\s[^>]*src=\"([^\"]+)\"", prose)
    bad = []
    for t in targets:
        if re.match(r"[a-z][a-z0-9+.-]*:", t):  # https:, mailto: ...
            continue
        path, _, anchor = t.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if dest in PENDING and not dest.exists():
            continue
        if not dest.exists():
            bad.append(f"{t}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{t}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{page.relative_to(ROOT)}: broken links:\n" + "\n".join(bad)


# ---------------------------------------------------------------------------------------------- bash blocks
BASH_BLOCKS = [b for p in PAGES for b in _blocks(p) if b.lang in ("bash", "sh", "shell")]


def test_every_bash_block_says_whether_it_runs():
    bad = [f"{b.where}: first line {b.marker!r}" for b in BASH_BLOCKS
           if not (b.marker.startswith(RUN) or (b.marker.startswith(NOT_RUN) and b.marker[len(NOT_RUN):].strip()))]
    assert not bad, (f"each bash block starts with '{RUN}' or '{NOT_RUN} <why>':\n" + "\n".join(bad))


def _commands(text: str) -> list[list[str]]:
    """The simple commands of a shell snippet, as word lists (continuations joined, comments dropped)."""
    out: list[list[str]] = []
    for line in text.replace("\\\n", " ").splitlines():
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split = True
        try:
            words = list(lex)
        except ValueError:  # an unbalanced quote: not a command line we can check
            continue
        cur: list[str] = []
        for w in [*words, ";"]:
            if w and set(w) <= set(";&|()"):
                if cur:
                    out.append(cur)
                cur = []
            elif w in ("do", "then", "else", "until", "while", "if", "done", "fi") and not cur:
                continue
            else:
                cur.append(w)
    return out


@functools.cache
def _help(module: str, subs: tuple[str, ...]) -> tuple[int, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", module, *subs, "--help"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    return r.returncode, r.stdout + r.stderr


@functools.cache
def _makefile() -> tuple[set[str], set[str]]:
    text = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([A-Za-z][\w-]*)\s*:(?!=)", text, re.M))
    variables = set(re.findall(r"^([A-Z_][A-Z0-9_]*)\s*[?:+]?=", text, re.M)) | set(re.findall(r"\$\(([A-Z_]+)\)",
                                                                                                  text))
    return targets, variables


_HAS_TORCH = importlib.util.find_spec("torch") is not None


def _check_command(words: list[str], check_sets: bool = True) -> list[str]:
    while words and re.match(r"[A-Za-z_][A-Za-z0-9_]*=", words[0]):  # VAR=value prefixes
        words = words[1:]
    if not words:
        return []
    if words[0] == "make":
        targets, variables = _makefile()
        errs = [f"make: no variable {w.split('=')[0]}" for w in words[1:] if "=" in w
                and w.split("=")[0] not in variables]
        return errs + [f"make: no target {w}" for w in words[1:] if "=" not in w and not w.startswith("-")
                       and w not in targets]
    if "-m" not in words[:-1]:
        return []
    i = words.index("-m")
    module, rest = words[i + 1], words[i + 2:]
    if module not in ("generator", "trainer") and not module.startswith(("bench.", "trainer.")):
        return []
    if module.startswith("trainer") and not _HAS_TORCH:
        return []
    subs: tuple[str, ...] = ()
    if module in ("generator", "trainer") and rest and not rest[0].startswith("-"):
        subs = (rest[0],) + ((rest[1],) if rest[0] in ("assets", "config") and len(rest) > 1 else ())
        rest = rest[len(subs):]
    rc, text = _help(module, subs)
    name = " ".join(["python -m", module, *subs])
    if rc != 0:
        return [f"{name}: --help failed (rc {rc}): {text[-300:]}"]
    known = set(re.findall(r"--[A-Za-z0-9][\w-]*", text))
    errs = [f"{name}: no option {w.split('=')[0]}" for w in rest if w.startswith("--") and w.split("=")[0] not in known]
    return errs + (_check_sets(module, subs, rest, name) if check_sets else [])


def _check_sets(module: str, subs: tuple[str, ...], rest: list[str], name: str) -> list[str]:
    """``--set KEY=VALUE`` overrides (and ``--config PRESET``) load as a config of that command: keys exist, values
    fit (a shell variable stands for 0)."""
    if module == "generator" and subs[:1] in (("render",), ("render-shard",)):
        from generator.config import load_config
    elif module == "trainer" and subs or module == "trainer.eval.match_precision":
        from trainer.config import load_config
    else:
        return []
    sets = [re.sub(r"\$\{?\w+\}?", "0", v) for k, v in zip(rest, rest[1:], strict=False) if k == "--set"]
    preset = next((v for k, v in zip(rest, rest[1:], strict=False) if k == "--config"), "default")
    if preset.endswith(".json") or not sets and preset == "default":
        return []
    try:
        load_config(preset, sets)
    except Exception as e:  # noqa: BLE001 (any refusal is the finding)
        return [f"{name}: --config {preset} {' '.join('--set ' + v for v in sets)}: {e}"]
    return []


@pytest.mark.parametrize("block", BASH_BLOCKS, ids=lambda b: b.where)
def test_commands_use_real_subcommands_and_flags(block):
    # a block that runs shows its own errors (and may show a refused value on purpose)
    errs = [f"{' '.join(c)}\n    {e}" for c in _commands(block.text)
            for e in _check_command(c, check_sets=not block.marker.startswith(RUN))]
    assert not errs, f"{block.where}:\n" + "\n".join(errs)


def test_the_command_parser_sees_flags():
    cmds = _commands("# c\nOMP_NUM_THREADS=1 .venv/bin/python -m trainer fit --data d \\\n  --steps 5; "
                     "make demo WORKERS=2 && x --y\nuntil python -m generator render-shard --quiet; do\n")
    assert cmds == [["OMP_NUM_THREADS=1", ".venv/bin/python", "-m", "trainer", "fit", "--data", "d", "--steps", "5"],
                    ["make", "demo", "WORKERS=2"], ["x", "--y"],
                    ["python", "-m", "generator", "render-shard", "--quiet"]]
    assert _check_command(["python", "-m", "generator", "render", "--no-such-flag"]) == [
        "python -m generator render: no option --no-such-flag"]
    assert _check_command(["python", "-m", "generator", "render", "--set", "camera.widht=3"])[0].startswith(
        "python -m generator render: --config default --set camera.widht=3: ")
    assert _check_command(["make", "no-such-target", "NOSUCHVAR=1"]) == [
        "make: no variable NOSUCHVAR", "make: no target no-such-target"]


# ------------------------------------------------------------------------------------------ running examples
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    from generator.testing import make_fake_dataset

    base = tmp_path_factory.mktemp("docs-dataset")
    make_fake_dataset(base / "data" / "shapenet6d", shards=1, scenes_per_shard=1, views_per_scene=2)
    return base / "data" / "shapenet6d"


def _as_this_python(script: str) -> str:
    script = script.replace(".venv/bin/python", shlex.quote(sys.executable))
    return re.sub(r"(?<![\w/.-])python(?=\s+-[mc]\s)", shlex.quote(sys.executable), script)


def _runs(block: Block) -> bool:
    if block.lang in ("bash", "sh", "shell"):
        return block.marker.startswith(RUN)
    return block.lang == "python" and not block.marker.startswith(NOT_RUN)


RUN_PAGES = [p for p in PAGES if any(_runs(b) for b in _blocks(p))]


@pytest.mark.parametrize("page", RUN_PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_examples_run(page, small_dataset, tmp_path):
    shutil.copytree(small_dataset, tmp_path / "data" / "shapenet6d")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SHAPENET6D_CACHE": str(tmp_path / ".cache"), "MPLBACKEND": "Agg"}
    for block in (b for b in _blocks(page) if _runs(b)):
        if block.lang == "python":
            cmd = [sys.executable, "-c", block.text]
        else:
            cmd = ["bash", "-e", "-o", "pipefail", "-c", _as_this_python(block.text)]
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S)
        assert r.returncode == 0, f"{block.where} ({block.lang}) failed, rc {r.returncode}:\n{r.stdout[-2000:]}\n" \
                                  f"{r.stderr[-3000:]}"


# ------------------------------------------------------------------------------------------------- the API page
def test_api_page_names_every_public_name_of_generator_shards():
    import generator.shards as shards

    text = (ROOT / "docs" / "api.md").read_text()
    missing = [n for n in shards.__all__ if not re.search(rf"`{re.escape(n)}[`(]", text)]
    assert not missing, f"docs/api.md does not document: {missing}"


# ---------------------------------------------------------------------------------------------- config keys
_FILE_SUFFIXES = {"json", "jsonl", "py", "md", "png", "pt", "npz", "zip", "csv", "txt", "obj", "ply", "exr", "yaml",
                  "sh"}
_DELIBERATELY_WRONG = {"camera.widht", "physics.bogus"}  # bad-input.md's unknown-key rows


@functools.cache
def _config_sections() -> dict[str, set[str]]:
    import dataclasses

    from generator.config import load_config as generator_config
    from trainer.config import load_config as trainer_config

    out: dict[str, set[str]] = {}
    for cfg in (generator_config("default"), trainer_config("default")):
        for f in dataclasses.fields(cfg):
            section = getattr(cfg, f.name)
            if dataclasses.is_dataclass(section):
                out[f.name] = {g.name for g in dataclasses.fields(section)}
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_config_keys_named_in_docs_exist(page):
    sections = _config_sections()
    rx = re.compile(rf"(?<![\w./-])({'|'.join(sections)})\.([a-z_][a-z0-9_]*)\b")
    bad = sorted({f"{m.group(1)}.{m.group(2)}" for m in rx.finditer(page.read_text())
                  if m.group(2) not in _FILE_SUFFIXES and m.group(2) not in sections[m.group(1)]} - _DELIBERATELY_WRONG)
    assert not bad, f"{page.relative_to(ROOT)} names config keys that do not exist: {bad}"


def test_bad_input_page_lists_every_exit_status():
    from generator.errors import EXIT_CODES

    text = (ROOT / "docs" / "bad-input.md").read_text()
    missing = [f"{code} {name}" for code, name, _ in EXIT_CODES if not re.search(rf"^\| {code} \| `{name}` \|", text,
                                                                                   re.M)]
    assert not missing, f"docs/bad-input.md's exit-status table lacks: {missing}"
