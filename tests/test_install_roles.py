"""Installs by role (issue 33, ``docs/api.md`` "Installs by role"): ``pip install .`` (numpy, OpenEXR, Pillow) is
enough for the shard reader and ``verify``, ``stats``, ``preview``, ``migrate`` and ``config show``: run here with
scipy, trimesh, tqdm, torch, bpy and pybullet made unimportable, and none of them imported."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy", "trimesh", "tqdm", "torch", "bpy", "pybullet")

_CORE_ONLY = """
import importlib, pkgutil, runpy, sys
BLOCKED = set({heavy!r})

class Block:  # what a core install lacks
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (not in the core install)", name=name)

sys.meta_path.insert(0, Block())
import generator.formats
for m in pkgutil.iter_modules(generator.formats.__path__):
    importlib.import_module(f"generator.formats.{{m.name}}")
import generator.shards, generator.tools.verify, generator.tools.stats, generator.tools.preview  # noqa: E401
from generator.shards import open_dataset
ds = open_dataset({root!r})
im = ds.shard(0).read_images(0)
assert im["rgb"].ndim == 3 and im["depth"].ndim == 2 and ds.instance_table()
codes = []
for argv in ([], ["verify", {root!r}], ["stats", {root!r}], ["preview", {root!r}, "--out", {png!r}],
             ["config", "show", "--config", "tiny"], ["migrate", {root!r}]):
    sys.argv = ["generator", *argv]
    try:
        runpy.run_module("generator", run_name="__main__")
    except SystemExit as e:
        codes.append(e.code)
print("CODES", codes)
print("HEAVY", sorted(m for m in BLOCKED if m in sys.modules))
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from generator.testing import make_fake_dataset

    d = tmp_path_factory.mktemp("roles")
    return make_fake_dataset(d / "ds", shards=1, width=32, height=24, num_objects=3, scenes_per_shard=1,
                             views_per_scene=2)


def test_reader_verify_stats_preview_run_on_the_core_install(dataset, tmp_path):
    code = _CORE_ONLY.format(heavy=HEAVY, root=str(dataset), png=str(tmp_path / "p.png"))
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = r.stdout.strip().splitlines()
    assert r.returncode == 0 and lines, r.stderr[-3000:]
    codes = next(ln for ln in lines if ln.startswith("CODES"))
    assert codes == "CODES [2, 0, 0, 0, 0, 0]", (codes, r.stderr[-3000:])  # no command: usage (exit 2)
    assert lines[-1] == "HEAVY []", lines[-1]
    assert (tmp_path / "p.png").stat().st_size > 0


def test_pyproject_roles_and_console_scripts():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = sorted(d.split("==")[0].lower() for d in meta["dependencies"])
    assert core == ["numpy", "openexr", "pillow"]
    extras = {k: {d.split("==")[0].split("[")[0].lower() for d in v} for k, v in meta["optional-dependencies"].items()}
    assert {"scipy", "trimesh", "tqdm"} <= extras["render"]
    assert {"scipy", "tqdm", "torch"} <= extras["train"]
    scripts = meta["scripts"]
    assert scripts == {"shapenet6d-generator": "generator.cli:main", "shapenet6d-trainer": "trainer.cli:main"}
    import importlib

    for target in scripts.values():
        mod, fn = target.split(":")
        main = getattr(importlib.import_module(mod), fn)
        assert main(["config", "presets"]) == 0  # an int: the console script's exit status
