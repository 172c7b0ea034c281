"""Mesh sources: where raw meshes come from, behind one interface yielding ``MeshRecord``s.

A source is selected by a spec string (``open_source`` / ``list_meshes``):

==========================  =========================================================================================
spec                        meaning
==========================  =========================================================================================
``"default"``               the embedded library: pybullet_data's textured models, procedural shapes, then the 1000
                            ``random_urdfs`` shapes
``"pybullet"``              pybullet_data meshes only (textured models + random_urdfs)
``"procedural[:N]"``        N procedural shapes only (superquadrics, boxes, cylinders, capsules), default 32
``"shapenet:/path"``        a ShapeNetCore root (v1 ``synset/model/model.obj`` or v2
                            ``synset/model/models/model_normalized.obj``), or a single synset folder
``"folder:/path"``          any folder of OBJ / GLB / GLTF / PLY / STL files, recursive; category = parent folder name
``"/path"``                 auto-detect: a ShapeNet root if it has ``NNNNNNNN/<model>/`` folders holding model files,
                            else a plain folder
==========================  =========================================================================================

Records only point at raw files (any units, any axes); ``generator.assets.prepare`` turns them into canonical
objects, with the size and frame a source defaults to (``source_defaults``: a folder keeps its meshes' physical size
and own frame, ``auto`` + ``source``; the others are rescaled and centred, ``table`` + ``canonical``).
Listing is deterministic (sorted paths), and ``max_objects`` draws a seeded, category-stratified subset
(``balanced_subset``: every category before any repeats), so a seed selects the same subset every time. The only
files a source writes are the procedural shapes, generated deterministically from the seed into
``<cache_dir>/procedural/`` (raw units ~1; preprocessing gives them a metric size). ShapeNet's layout lives in
``generator.assets.shapenet``, the shapes' geometry in ``generator.assets.procedural``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from generator.assets.procedural import _PROCEDURAL_VERSION, PROCEDURAL_KINDS, make_procedural_mesh
from generator.assets.shapenet import (
    _SYNSET_RE,
    SHAPENET_SYNSETS,
    _is_synset_dir,
    _shapenet_model_file,
    is_shapenet_root,
)
from generator.core.conventions import derive_seed, make_rng
from generator.core.meshio import write_obj

__all__ = [
    "MESH_EXTENSIONS",
    "PYBULLET_MODELS",
    "SHAPENET_SYNSETS",
    "DefaultSource",
    "FolderSource",
    "MeshRecord",
    "MeshSource",
    "ProceduralSource",
    "PyBulletDataSource",
    "ShapeNetSource",
    "balanced_subset",
    "is_shapenet_root",
    "list_meshes",
    "make_procedural_mesh",
    "normalise_category",
    "open_source",
    "pybullet_data_dir",
    "source_defaults",
]

#: File types a folder source picks up (lower-case suffixes).
MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".ply", ".stl")

#: Textured / hand-made models shipped in pybullet_data: (path relative to the data dir, object name, category).
#: Missing files (other pybullet builds) are skipped. teddy and mug ship without UVs (unwrapped at preprocessing).
PYBULLET_MODELS: tuple[tuple[str, str, str], ...] = (
    ("duck.obj", "duck", "duck"),
    ("teddy2_VHACD_CHs.obj", "teddy", "teddy"),
    ("objects/mug.obj", "mug", "mug"),
    ("soccerball.obj", "soccerball", "ball"),
    ("torus/torus_textured.obj", "torus", "torus"),
    ("bunny.obj", "bunny", "bunny"),
    ("textured_sphere_smooth.obj", "sphere", "sphere"),
    ("lego/lego.obj", "lego", "lego"),
    ("jenga/jenga.obj", "jenga", "block"),
    ("domino/domino.obj", "domino", "domino"),
    ("toys/cylinder.obj", "toy_cylinder", "toy"),
    ("toys/prism.obj", "toy_prism", "toy"),
    ("toys/shape_sorter.obj", "shape_sorter", "toy"),
    ("toys/concave_box.obj", "concave_box", "toy"),
)


@dataclass(frozen=True)
class MeshRecord:
    """One raw mesh of a library.

    Attributes:
        object_id: unique, stable id within the library (e.g. ``"02876657/1a7b..."``, ``"pybullet/duck"``).
        category: normalised category name (``"bottle"``, ``"mug"``; the synset id for an unknown ShapeNet synset).
        mesh_path: absolute path of the raw mesh file (any units and axes).
        source: which source produced it: ``shapenet_v1``, ``shapenet_v2``, ``folder``, ``pybullet_data`` or
            ``procedural``.
        meta: source-specific facts (ShapeNet synset/model id and ``up_axis``, procedural parameters, ...).
    """

    object_id: str
    category: str
    mesh_path: str
    source: str
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class MeshSource(Protocol):
    """Anything that lists raw meshes. ``skipped`` holds ``(path, reason)`` for entries it could not use."""

    spec: str
    skipped: list[tuple[str, str]]

    def records(self) -> list[MeshRecord]: ...


def normalise_category(name: str) -> str:
    """Folder or synset name -> category: lower case, ``_`` for spaces/hyphens, synset ids mapped to names."""
    name = name.strip()
    if name in SHAPENET_SYNSETS:
        return SHAPENET_SYNSETS[name]
    return re.sub(r"[\s\-]+", "_", name.lower()) or "unknown"


# ------------------------------------------------------------------------------------------------------- ShapeNet
class ShapeNetSource:
    """ShapeNetCore v1 or v2 (detected per model). Object id ``"<synset>/<model_id>"``, category from
    ``SHAPENET_SYNSETS``. ShapeNet models are y-up (recorded as ``meta["up_axis"]``); preprocessing keeps the
    source axes."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise FileNotFoundError(f"ShapeNet root {self.root} is not a folder")
        self.spec = f"shapenet:{self.root}"
        self.skipped: list[tuple[str, str]] = []

    def _synset_dirs(self) -> list[Path]:
        if _SYNSET_RE.match(self.root.name) and _is_synset_dir(self.root):
            return [self.root]
        return sorted(c for c in self.root.iterdir() if c.is_dir() and _SYNSET_RE.match(c.name))

    def records(self) -> list[MeshRecord]:
        self.skipped = []
        out: list[MeshRecord] = []
        for syn_dir in self._synset_dirs():
            synset = syn_dir.name
            category = SHAPENET_SYNSETS.get(synset, synset)
            for model_dir in sorted(d for d in syn_dir.iterdir() if d.is_dir()):
                found = _shapenet_model_file(model_dir)
                if found is None:
                    self.skipped.append((str(model_dir), "no model.obj or models/model_normalized.obj"))
                    continue
                mesh, version = found
                out.append(
                    MeshRecord(
                        object_id=f"{synset}/{model_dir.name}",
                        category=category,
                        mesh_path=str(mesh),
                        source=f"shapenet_v{version}",
                        meta={"synset": synset, "model_id": model_dir.name, "version": version, "up_axis": "y"},
                    )
                )
        return out


# --------------------------------------------------------------------------------------------------------- folder
class FolderSource:
    """Every OBJ / GLB / GLTF / PLY / STL file under ``root`` (recursive, hidden folders skipped).

    Object id: the path relative to ``root`` without its suffix (the suffix is kept when two files share a stem).
    Category: the parent folder's name (``normalise_category``), so ``root/mug/a.obj`` is a mug.
    """

    #: Folders hold the user's own (often metric, real) objects: physical size and own frame (``source_defaults``).
    default_scale, default_frame = "auto", "source"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise FileNotFoundError(f"mesh folder {self.root} is not a folder")
        self.spec = f"folder:{self.root}"
        self.skipped: list[tuple[str, str]] = []

    def _files(self) -> Iterator[Path]:
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            for name in sorted(filenames):
                if not name.startswith(".") and name.lower().endswith(MESH_EXTENSIONS):
                    yield Path(dirpath) / name

    def records(self) -> list[MeshRecord]:
        self.skipped = []
        files = sorted(self._files())
        stems: dict[str, int] = {}
        for f in files:
            key = f.relative_to(self.root).with_suffix("").as_posix()
            stems[key] = stems.get(key, 0) + 1
        out = []
        for f in files:
            rel = f.relative_to(self.root)
            oid = rel.with_suffix("").as_posix()
            if stems[oid] > 1:
                oid = rel.as_posix()
            out.append(
                MeshRecord(
                    object_id=oid,
                    category=normalise_category(f.parent.name),
                    mesh_path=str(f),
                    source="folder",
                    meta={"relpath": rel.as_posix(), "format": f.suffix.lower().lstrip(".")},
                )
            )
        return out


# -------------------------------------------------------------------------------------------------- pybullet_data
def pybullet_data_dir() -> Path | None:
    """The folder of the installed ``pybullet_data`` package, or None when pybullet is not installed."""
    try:
        import pybullet_data
    except ImportError:
        return None
    return Path(pybullet_data.getDataPath())


class PyBulletDataSource:
    """Meshes shipped inside ``pybullet_data``: the ``PYBULLET_MODELS`` textured models (ids ``pybullet/<name>``)
    and, optionally, the 1000 ``random_urdfs/NNN/NNN.obj`` shapes (ids ``pybullet/random_urdfs/NNN``, category
    ``random_shape``)."""

    def __init__(self, *, models: bool = True, random_urdfs: bool = True, data_dir: str | os.PathLike | None = None):
        d = Path(data_dir) if data_dir is not None else pybullet_data_dir()
        if d is None or not d.is_dir():
            raise FileNotFoundError("pybullet_data is not installed (pip install pybullet) and no data_dir was given")
        self.data_dir = d
        self.models = models
        self.random_urdfs = random_urdfs
        self.spec = "pybullet"
        self.skipped: list[tuple[str, str]] = []

    def records(self) -> list[MeshRecord]:
        self.skipped = []
        out: list[MeshRecord] = []
        if self.models:
            for rel, name, category in PYBULLET_MODELS:
                p = self.data_dir / rel
                if not p.is_file():
                    self.skipped.append((str(p), "not in this pybullet_data build"))
                    continue
                out.append(MeshRecord(f"pybullet/{name}", category, str(p), "pybullet_data", {"kind": "model"}))
        if self.random_urdfs:
            rdir = self.data_dir / "random_urdfs"
            if rdir.is_dir():
                for sub in sorted(c for c in rdir.iterdir() if c.is_dir()):
                    p = sub / f"{sub.name}.obj"
                    if p.is_file():
                        out.append(
                            MeshRecord(
                                f"pybullet/random_urdfs/{sub.name}",
                                "random_shape",
                                str(p),
                                "pybullet_data",
                                {"kind": "random_urdf"},
                            )
                        )
            else:
                self.skipped.append((str(rdir), "no random_urdfs folder"))
        return out


# ----------------------------------------------------------------------------------------------------- procedural
class ProceduralSource:
    """``n`` procedural shapes, kinds cycling through ``PROCEDURAL_KINDS``, shape i drawn from
    ``make_rng(seed, "procedural", i)``; written once to ``<cache_dir>/procedural/`` (file names carry the seed
    and a generator version, so a different seed never reuses stale files). Ids ``procedural/s<seed>/<kind>_<i>``,
    category = kind."""

    def __init__(self, cache_dir: str | os.PathLike, *, n: int = 32, seed: int = 0):
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        self.cache_dir = Path(cache_dir)
        self.n = int(n)
        self.seed = int(seed)
        self.spec = f"procedural:{n}"
        self.skipped: list[tuple[str, str]] = []

    def records(self) -> list[MeshRecord]:
        out_dir = self.cache_dir / "procedural"
        out = []
        for i in range(self.n):
            kind = PROCEDURAL_KINDS[i % len(PROCEDURAL_KINDS)]
            tag = f"{derive_seed(self.seed, 'procedural', i, _PROCEDURAL_VERSION):016x}"[:10]
            path = out_dir / f"{kind}_{i:03d}_v{_PROCEDURAL_VERSION}_{tag}.obj"
            params: dict[str, Any] = {"kind": kind, "index": i, "seed": self.seed}
            if not path.is_file():
                V, F, shape_params = make_procedural_mesh(kind, make_rng(self.seed, "procedural", i))
                out_dir.mkdir(parents=True, exist_ok=True)
                write_obj(path, V, F, header=f"procedural {kind} #{i} seed {self.seed}: {shape_params}")
            out.append(MeshRecord(f"procedural/s{self.seed}/{kind}_{i:03d}", kind, str(path), "procedural", params))
        return out


class DefaultSource:
    """The embedded library: pybullet_data models, then ``n_procedural`` procedural shapes, then (optionally) the
    1000 random_urdfs. Needs no download; falls back to procedural shapes only when pybullet is missing."""

    def __init__(
        self, cache_dir: str | os.PathLike, *, seed: int = 0, n_procedural: int = 32, random_urdfs: bool = True
    ):
        self.cache_dir = Path(cache_dir)
        self.seed = seed
        self.n_procedural = n_procedural
        self.random_urdfs = random_urdfs
        self.spec = "default"
        self.skipped: list[tuple[str, str]] = []

    def records(self) -> list[MeshRecord]:
        self.skipped = []
        models: list[MeshRecord] = []
        randoms: list[MeshRecord] = []
        try:
            pb = PyBulletDataSource(random_urdfs=self.random_urdfs)
            recs = pb.records()
            self.skipped.extend(pb.skipped)
            models = [r for r in recs if r.meta.get("kind") == "model"]
            randoms = [r for r in recs if r.meta.get("kind") == "random_urdf"]
        except FileNotFoundError as e:
            self.skipped.append(("pybullet_data", str(e)))
        proc = ProceduralSource(self.cache_dir, n=self.n_procedural, seed=self.seed).records()
        return models + proc + randoms


# --------------------------------------------------------------------------------------------------- spec parsing
def open_source(spec: str | os.PathLike | None, cache_dir: str | os.PathLike = "data/cache", *, seed: int = 0):
    """Parse a source spec (see module docstring) into a ``MeshSource``.

    Raises:
        FileNotFoundError: the path does not exist.
        ValueError: an unknown ``kind:`` prefix.
    """
    s = "default" if spec is None else os.fspath(spec).strip()
    if s in ("", "default"):
        return DefaultSource(cache_dir, seed=seed)
    if s == "pybullet":
        return PyBulletDataSource()
    if s == "procedural" or s.startswith("procedural:"):
        n = int(s.split(":", 1)[1]) if ":" in s else 32
        return ProceduralSource(cache_dir, n=n, seed=seed)
    kind, sep, rest = s.partition(":")
    # 'C:\\...' style drive letters are one character: only treat known words as prefixes.
    if sep and kind in ("shapenet", "folder"):
        path = Path(rest).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"mesh source {s!r}: {path} does not exist")
        return ShapeNetSource(path) if kind == "shapenet" else FolderSource(path)
    if sep and len(kind) > 1 and not Path(s).exists():
        raise ValueError(f"unknown mesh source {s!r}: use default, pybullet, procedural[:N], shapenet:PATH, "
                         "folder:PATH or a path")
    path = Path(s).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"mesh source {s!r} does not exist")
    return ShapeNetSource(path) if is_shapenet_root(path) else FolderSource(path)


def source_defaults(source: Any) -> tuple[str, str]:
    """(``assets.scale``, ``assets.frame``) a source gets when the config leaves them unset (null): ``auto`` +
    ``source`` for a folder (real objects keep their size and frame), ``table`` + ``canonical`` for ShapeNet, the
    embedded library and anything else (their raw units and origins mean nothing)."""
    return getattr(source, "default_scale", "table"), getattr(source, "default_frame", "canonical")


def list_meshes(
    spec: str | os.PathLike | None = "default",
    cache_dir: str | os.PathLike = "data/cache",
    *,
    seed: int = 0,
    max_objects: int | None = None,
) -> list[MeshRecord]:
    """Records of the source ``spec`` in its deterministic order; ``max_objects`` of them (``balanced_subset``)
    if given."""
    recs = open_source(spec, cache_dir, seed=seed).records()
    return balanced_subset(recs, max_objects, seed)


def balanced_subset(records: list[MeshRecord], max_objects: int | None, seed: int = 0) -> list[MeshRecord]:
    """``max_objects`` records drawn category by category: the categories in a seeded order, each category's
    records in a seeded order, one record per category per round (round-robin), so every category is represented
    before any has two, and a category that runs out drops out of the rounds. ShapeNetCore with 100 objects gives
    about 2 of each of its 55 synsets, not 100 airplanes (the first synset in sorted order). The result keeps the
    source's order; all records (unchanged) when ``max_objects`` is None or covers them. Random draws come from
    ``make_rng(seed, "max_objects")``."""
    if max_objects is None or int(max_objects) >= len(records):
        return list(records)
    n = max(0, int(max_objects))
    by_category: dict[str, list[int]] = {}
    for i, r in enumerate(records):
        by_category.setdefault(r.category, []).append(i)
    rng = make_rng(seed, "max_objects")
    categories = sorted(by_category)
    queues = [[by_category[c][k] for k in rng.permutation(len(by_category[c]))] for c in categories]
    queues = [queues[k] for k in rng.permutation(len(queues))]
    chosen: list[int] = []
    while len(chosen) < n:  # terminates: n < len(records), and every round takes at least one record
        for q in queues:
            if q and len(chosen) < n:
                chosen.append(q.pop(0))
    return [records[i] for i in sorted(chosen)]
