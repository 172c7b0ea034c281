"""Portable asset references: how ``scenes.json`` names the files a scene was rendered from.

A scene spec holds local paths (meshes, collision shapes, textures, HDRIs) while it renders. What is stored in a
shard's ``scenes.json`` must mean the same file on any machine, so every path is recorded as

* a path relative to the dataset folder (``models/obj_000001.obj``, ``models/obj_000001.png``) when the file lies
  inside it: canonical meshes, collision shapes and objects' own textures always do;
* ``sha256:<64 hex digits>/<file name>`` otherwise: the content hash of the file plus its name, for files of the
  texture and HDRI pools (a user's folder, the package's photographs, the cache's procedural images), whose
  location differs between machines.

``resolve_asset_ref`` turns a reference back into a local path: relative ones against the dataset folder,
content references by finding the file with that hash among the pools of this machine (``pool_files``; the file
of the same name is tried first, so resolving costs one hash per reference when the pools are the same).
``scene_from_record`` does it for a whole ``scenes.json`` entry, giving a ``SceneSpec`` that renders the scene
again. Older datasets recorded absolute paths; those are returned as they are.
"""

from __future__ import annotations

import copy
import functools
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from generator.core.spec import MATERIAL_FILE_FIELDS, SceneSpec
from generator.errors import InputError

CONTENT_REF = re.compile(r"^sha256:([0-9a-f]{64})/(.+)$")


@functools.lru_cache(maxsize=4096)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    from generator.formats.shards import sha256_file

    return sha256_file(Path(path))


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, cached per process by path, size and modification time (pool files are read
    once per worker, not once per scene)."""
    st = os.stat(path)
    return _sha256_cached(os.path.abspath(path), st.st_size, st.st_mtime_ns)


def asset_ref(path: str | None, root: str | os.PathLike) -> str | None:
    """The portable reference of a local file (see the module docstring); None stays None."""
    if path is None:
        return None
    p, root = Path(path), Path(root)
    try:
        return p.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return f"sha256:{file_sha256(p)}/{p.name}"


def resolve_asset_ref(ref: str | None, root: str | os.PathLike, pool_files: Iterable[str] = ()) -> str | None:
    """The local file a reference names: relative to ``root``, or the file of ``pool_files`` with its content
    hash. Raises ``InputError`` naming the reference when no such file exists here."""
    if ref is None:
        return None
    m = CONTENT_REF.match(ref)
    if m is None:
        p = Path(ref)
        if p.is_absolute():
            return ref  # recorded by an older version
        if ".." in p.parts or "\\" in ref:
            raise InputError(f"asset reference {ref!r} leaves the dataset folder")
        return str(Path(root) / p)
    digest, name = m.groups()
    files = list(pool_files)
    for f in sorted(files, key=lambda f: Path(f).name != name):  # same name first: normally the only hash needed
        if os.path.isfile(f) and file_sha256(f) == digest:
            return str(f)
    raise InputError(f"asset {name!r} (sha256 {digest[:12]}…) is in none of the {len(files)} texture/HDRI/PBR "
                     "pool file(s) of this machine; render with the same --textures / --hdris / --pbr-textures "
                     "pools")


def _asset_slots(d: dict[str, Any]) -> list[tuple[dict[str, Any], str]]:
    """(holder, key) of every asset path of a scene dict (``SceneSpec.to_dict`` layout)."""
    slots: list[tuple[dict[str, Any], str]] = []
    for o in d.get("objects", []):
        slots += [(o, "mesh_path"), (o, "collision_path")]
    box = d.get("box", {})
    materials = [o["material"] for o in d.get("objects", [])]
    materials += [box[k] for k in ("wall_material", "floor_material") if k in box]
    slots += [(m, k) for m in materials for k in MATERIAL_FILE_FIELDS if k in m]
    if "world" in d:
        slots.append((d["world"], "hdri"))
    return slots


def portable_scene_dict(d: dict[str, Any], root: str | os.PathLike) -> dict[str, Any]:
    """A copy of a scene dict (``SceneSpec.to_dict()``) with every asset path replaced by its reference."""
    out = copy.deepcopy(d)
    for holder, key in _asset_slots(out):
        holder[key] = asset_ref(holder.get(key), root)
    return out


def scene_from_record(d: dict[str, Any], root: str | os.PathLike, pool_files: Iterable[str] = ()) -> SceneSpec:
    """The ``SceneSpec`` of a ``scenes.json`` entry with every reference resolved to a file of this machine."""
    files = list(pool_files)
    local = copy.deepcopy(d)
    for holder, key in _asset_slots(local):
        holder[key] = resolve_asset_ref(holder.get(key), root, files)
    return SceneSpec.from_dict(local)
