"""Refactors never change what the factory writes: the annotation arrays and decoded images of two tiny renders
(the fake renderer on floor placement, and the CLI with PyBullet settling on a folder of four meshes) hash to the
values the code produced before the layout redesign (commit 13eaf7f), for the same config and seed. A change that is
meant to change the data updates these digests in the same commit and says why. (The mesh folder holds exactly
``assets.max_objects`` meshes, so the library is the same however a subset would be drawn; its command pins
``assets.scale=table``, ``assets.frame=canonical`` and ``assets.size_jitter=0``, what every source got before a
folder's default became its meshes' own size and frame, ``auto`` + ``source``, and table sizes got a 10 % jitter: the
``cap`` folder is a table category.)

Shard format version 2 (``output.format_version``, the default since it came) stores the same renders in other
encodings, so its decoded images differ (depth to 0.1 mm, UV to 1/4096, no normals by default): the version-1
digests below are of renders that pin ``output.format_version=1`` and ``output.normals=true`` (what every render
wrote before), and ``*_V2_DIGEST`` of the default. The physics render's version-2 digest is taken from its
``migrate --drop-normals`` copy, which equals a version-2 render (the fake test checks that).

Digest history: 13eaf7f's values held through the layout redesign; they changed once since, on purpose, when the
texture and HDRI pools got a path-independent order (``generator.run.dataset.pool_order``: file name, then parents,
instead of the whole path string), which re-orders every preset's texture draws."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from generator.shards import open_dataset

FLOOR_DIGEST = "8c35111e40239016b363ad5a89cd2841272de896d64f16972e2204bc20134c2b"
PHYSICS_DIGEST = "d6e3d4618aea693b98baf9f4dec7b36db2d4eff17f4edddc85673c12c91fde71"
FLOOR_V2_DIGEST = "bec9df732d4038ae7557726983a6fafaecd655037e90388b9fb7ea71171a44dc"
PHYSICS_V2_DIGEST = "68184491d91d779bf74f62e0f120c10e49147a44a702ec21d8af67f33fd1a62c"
V1 = ("output.format_version=1", "output.normals=true")


def _digest(root: Path) -> str:
    """SHA-256 over every shard's annotation arrays (name + bytes, sorted) and every frame's decoded images."""
    ds = open_dataset(root)
    h = hashlib.sha256()
    for i in ds.shard_indices:
        s = ds.shard(i)
        with np.load(Path(s.path) / "annotations.npz") as a:
            for k in sorted(a.files):
                h.update(k.encode())
                h.update(np.ascontiguousarray(a[k]).tobytes())
        for f in range(s.num_frames):
            images = ds.read_frame(i, f).images
            for k in sorted(images):
                h.update(k.encode())
                h.update(np.ascontiguousarray(images[k]).tobytes())
    return h.hexdigest()


def test_fake_render_is_unchanged(tmp_path: Path):
    from generator.formats.migrate import migrate_dataset
    from generator.testing import make_fake_dataset

    v1 = make_fake_dataset(tmp_path / "a", shards=2, seed=3, overrides=V1)
    assert _digest(v1) == FLOOR_DIGEST
    assert _digest(make_fake_dataset(tmp_path / "b", shards=2, seed=3)) == FLOOR_V2_DIGEST
    migrate_dataset(v1, drop_normals=True)
    assert _digest(v1) == FLOOR_V2_DIGEST


@pytest.mark.pybullet
def test_physics_render_through_the_cli_is_unchanged(tmp_path: Path, capsys, monkeypatch):
    """The asset cache is a relative path, as the presets' ``data/cache`` (``test_pool_order_ignores_locations``
    checks that an absolute one gives the same order)."""
    pytest.importorskip("pybullet")
    import trimesh

    from generator.cli import main

    monkeypatch.chdir(tmp_path)
    meshes = Path("meshes")
    for cat, mesh in [("box", trimesh.creation.box((0.08, 0.05, 0.03))), ("cyl", trimesh.creation.cylinder(0.03, 0.1)),
                      ("cap", trimesh.creation.capsule(0.06, 0.02)), ("ico", trimesh.creation.icosphere(2, 0.04))]:
        (meshes / cat).mkdir(parents=True)
        mesh.export(meshes / cat / f"{cat}.obj")
    rc = main(["render", "--config", "fake", "--out", "p", "--shards", "1", "--workers", "0", "--quiet",
               "--meshes", f"folder:{meshes}", "--set", 'assets.cache="cache"',
               "--set", "assets.max_objects=4", "--set", 'assets.collision="hull"',
               "--set", 'scene.placement="physics"', "--set", 'assets.scale="table"',
               "--set", 'assets.frame="canonical"', "--set", "assets.size_jitter=0",
               *(x for kv in V1 for x in ("--set", kv))])
    assert rc == 0
    assert _digest(Path("p")) == PHYSICS_DIGEST
    assert main(["migrate", "p", "--drop-normals", "--quiet"]) == 0
    assert _digest(Path("p")) == PHYSICS_V2_DIGEST
