"""The layout's rules, checked on the source: no import cycle inside ``generator/`` or ``trainer/``, the generator
never imports ``blender_scenes`` or ``trainer`` (the CLI hands it a renderer factory), and no module grows past the
size a reader takes in at once. Imports are read with ``ast``, also those inside function bodies."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 520  # "no module over ~500 lines": a small margin for docstrings, not for a second concern


def _modules(pkg: str) -> dict[str, Path]:
    out = {}
    for p in sorted((ROOT / pkg).rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(path: Path, module: str, known: set[str]) -> set[str]:
    """Project modules ``module`` imports (anywhere in the file), resolved to the longest known module name."""
    is_pkg = path.name == "__init__.py"
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    found: set[str] = set()

    def resolve(name: str) -> None:
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            cand = ".".join(parts[:k])
            if cand in known:
                found.add(cand)
                return

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                resolve(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(stem + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            resolve(mod)
            for a in node.names:  # ``from pkg import submodule``
                resolve(f"{mod}.{a.name}")
    found.discard(module)
    return found


def _graph(pkgs: tuple[str, ...]) -> dict[str, set[str]]:
    mods = {}
    for pkg in pkgs:
        mods.update(_modules(pkg))
    known = set(mods)
    return {m: _imports(p, m, known) for m, p in mods.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle between modules (a package importing its own submodules is not one), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def parent_edge(a: str, b: str) -> bool:  # pkg/__init__ re-exporting pkg.sub, or pkg.sub importing pkg
        return b.startswith(a + ".") or a.startswith(b + ".")

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if parent_edge(m, n):
                continue
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (c := visit(n)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


@pytest.mark.parametrize("pkg", ["generator", "trainer", "blender_scenes"])
def test_no_import_cycle(pkg: str):
    graph = {m: {n for n in deps if n.split(".")[0] == pkg} for m, deps in _graph((pkg,)).items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


#: The composition root: the command line picks the renderer (``generator.cli.make_renderer``) and hands it to the
#: executors; no other module of ``generator`` may name ``blender_scenes``.
COMPOSITION_ROOT = "generator.cli"


def test_generator_never_reaches_up_to_blender_or_the_trainer():
    graph = _graph(("generator", "trainer", "blender_scenes"))
    bad = {m: sorted(n for n in deps if n.split(".")[0] in ("blender_scenes", "trainer"))
           for m, deps in graph.items() if m.split(".")[0] == "generator"}
    assert sorted(bad.pop(COMPOSITION_ROOT)) == ["blender_scenes"]  # at run time, in make_renderer
    assert not {m: d for m, d in bad.items() if d}


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycle({"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}}) == ["a.x", "a.y", "a.z", "a.x"]
    assert _cycle({"a": {"a.x"}, "a.x": {"a"}}) is None  # package <-> its submodule


@pytest.mark.parametrize("pkg", ["generator", "trainer", "blender_scenes"])
def test_no_module_is_too_long(pkg: str):
    long = {str(p.relative_to(ROOT)): n for p in _modules(pkg).values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_the_trainer_reads_datasets_through_the_public_reader_only():
    """One public reader API: the trainer imports ``generator.shards`` (and the conventions, the error table, the
    config machinery), never the format's internals under ``generator.formats``."""
    graph = _graph(("generator", "trainer"))
    bad = {m: sorted(n for n in deps if n == "generator.formats" or n.startswith("generator.formats."))
           for m, deps in graph.items() if m.split(".")[0] == "trainer"}
    assert not {m: d for m, d in bad.items() if d}
    assert any("generator.shards" in deps for m, deps in graph.items() if m.startswith("trainer."))
