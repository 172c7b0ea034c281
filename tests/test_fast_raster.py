"""``generator.core.coverage``: the amodal masks and unoccluded pixel counts equal the z-buffer rasteriser's
``rasterize(...).mask`` bit for bit (random triangle soups, meshes at random poses, edges through pixel centres,
triangles crossing the image border and the near plane); ``export_bop`` with ``amodal="rasterize"`` (the rasteriser
it used before), with another PNG level and with ``workers=2`` writes the same BOP dataset."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from generator.core.coverage import SPAN_MIN_PIXELS, coverage_counts, coverage_mask
from generator.core.raster import rasterize, unoccluded_pixel_counts
from generator.formats.bop_export import EXPORT_MARKER, export_bop
from generator.testing import make_fake_dataset

H, W = 120, 160
K = np.array([[140.0, 0.0, 79.5], [0.0, 141.0, 59.5], [0.0, 0.0, 1.0]])


def _same(V, F, near=1e-3, max_candidates=2_000_000):
    ref = rasterize(V, F, K, H, W, near=near).mask
    got = coverage_mask(V, F, K, H, W, near=near, max_candidates=max_candidates)
    assert got.dtype == bool and got.shape == (H, W)
    assert np.array_equal(got, ref), f"{int((got != ref).sum())} pixels differ"
    return ref


def _rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("seed", range(12))
def test_random_triangle_soups_match(seed):
    rng = np.random.default_rng(seed)
    n = 300
    centre = rng.uniform([-0.4, -0.3, 0.3], [0.4, 0.3, 1.5], (n, 1, 3))
    size = np.exp(rng.uniform(np.log(0.002), np.log(0.8), (n, 1, 1)))  # sub-pixel to larger than the image
    V = (centre + rng.normal(size=(n, 3, 3)) * size).reshape(-1, 3)
    V[rng.random(len(V)) < 0.02, 2] = rng.uniform(-0.1, 0.01)  # some behind or at the near plane: dropped
    F = np.arange(3 * n).reshape(n, 3)
    thin = rng.random(n) < 0.3  # slivers: the third vertex near the first edge
    V3 = V.reshape(n, 3, 3)
    V3[thin, 2] = V3[thin, 0] + (V3[thin, 1] - V3[thin, 0]) * 0.5 + rng.normal(size=(int(thin.sum()), 3)) * 1e-3
    m = _same(V3.reshape(-1, 3), F)
    assert m.any()
    _same(V3.reshape(-1, 3), F, max_candidates=500)  # chunked


@pytest.mark.parametrize("seed", range(6))
def test_meshes_at_random_poses_match(seed):
    trimesh = pytest.importorskip("trimesh")
    rng = np.random.default_rng(100 + seed)
    meshes = [trimesh.creation.icosphere(subdivisions=3),
              trimesh.creation.cylinder(radius=0.5, height=2.0, sections=48),
              trimesh.creation.torus(0.6, 0.2, major_sections=24, minor_sections=12),
              trimesh.creation.box(extents=(1.0, 1.4, 0.6)).subdivide()]
    for mesh in meshes:
        scale = rng.uniform(0.02, 0.3)
        V = np.asarray(mesh.vertices) * scale @ _rot(rng).T + rng.uniform([-0.3, -0.2, 0.25], [0.3, 0.2, 1.2])
        F = np.asarray(mesh.faces)
        _same(V, F)
    counts = coverage_counts([(V, F), (V + [0, 0, 0.5], F)], K, H, W)
    assert counts.dtype == np.int32
    assert counts.tolist() == [int(rasterize(V + d, F, K, H, W).mask.sum()) for d in ([0, 0, 0], [0, 0, 0.5])]
    assert unoccluded_pixel_counts([(V, F)], K, H, W).tolist() == counts[:1].tolist()


def test_edges_through_pixel_centres_match():
    """A grid of quads whose vertices project exactly onto pixel centres: every shared edge passes through centres,
    where the -1e-9 tolerance decides (both neighbours cover them)."""
    z = 1.0
    us, vs = np.arange(10, 150, 7.0), np.arange(5, 115, 5.0)
    uu, vv = np.meshgrid(us, vs)
    P = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], np.full(uu.shape, z)], -1)
    V = P.reshape(-1, 3)
    r, c = np.meshgrid(np.arange(len(vs) - 1), np.arange(len(us) - 1), indexing="ij")
    i = (r * len(us) + c).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + len(us) + 1], 1), np.stack([i, i + len(us) + 1, i + len(us)], 1)])
    m = _same(V, F)
    assert m.sum() == (us[-1] - us[0] + 1) * (vs[-1] - vs[0] + 1)  # the whole grid, its border centres included
    _same(V, F[:, ::-1])  # the other winding


def test_large_and_degenerate_triangles_match():
    big = np.array([[-5.0, -4.0, 1.0], [5.0, -4.0, 1.0], [0.0, 6.0, 1.0]])  # covers the image (row scan)
    assert (np.abs(big[:, :2]).max() * K[0, 0]) ** 2 > SPAN_MIN_PIXELS
    assert _same(big, np.array([[0, 1, 2]])).all()
    line = np.array([[0.0, 0.0, 1.0], [0.2, 0.1, 1.0], [0.4, 0.2, 1.0]])  # zero area: no pixel
    assert not _same(line, np.array([[0, 1, 2]])).any()
    assert not coverage_mask(np.zeros((0, 3)), np.zeros((0, 3), int), K, H, W).any()
    with pytest.raises(ValueError):
        coverage_mask(np.zeros((3, 2)), np.array([[0, 1, 2]]), K, H, W)


def _files(root: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(root))
        if p.name == EXPORT_MARKER:
            j = json.loads(p.read_text())
            j["source"].pop("path")
            for sp in j["splits"].values():
                sp.pop("summary")
            out[rel] = json.dumps(j, sort_keys=True).encode()
        elif p.suffix == ".png":
            with Image.open(p) as im:
                out[rel] = np.asarray(im).tobytes() + str(im.mode).encode()
        else:
            out[rel] = p.read_bytes()
    return out


def test_export_same_with_old_rasteriser_png_level_and_workers(tmp_path):
    src = make_fake_dataset(tmp_path / "ds", shards=3, width=64, height=48, scenes_per_shard=1, views_per_scene=2,
                            objects_per_scene=(2, 4), seed=5)
    ref = export_bop(src, tmp_path / "old", progress=False, amodal="rasterize")
    a = _files(tmp_path / "old")
    assert ref.scenes == 3 and any("/mask/" in k for k in a)
    for name, kw in {"new": {}, "png1": {"png_level": 1}, "workers2": {"workers": 2}}.items():
        s = export_bop(src, tmp_path / name, progress=False, **kw)
        assert (s.scenes, s.images, s.instances) == (ref.scenes, ref.images, ref.instances)
        assert _files(tmp_path / name) == a, name
    with pytest.raises(Exception, match="amodal"):
        export_bop(src, tmp_path / "bad", progress=False, amodal="embree")


def test_rasterize_chunks_do_not_change_its_result():
    """rasterize() sizes its chunks by the largest triangle of each run; any chunking gives the same z-buffer."""
    rng = np.random.default_rng(7)
    n = 400
    c = rng.uniform([-0.4, -0.3, 0.3], [0.4, 0.3, 1.5], (n, 1, 3))
    V = (c + rng.normal(size=(n, 3, 3)) * np.exp(rng.uniform(np.log(0.002), np.log(0.8), (n, 1, 1)))).reshape(-1, 3)
    F = np.arange(3 * n).reshape(n, 3)
    a, b = rasterize(V, F, K, H, W), rasterize(V, F, K, H, W, max_candidates=3000)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.tri, b.tri) and np.array_equal(a.bary, b.bary)


def test_a_failing_worker_fails_the_export_and_leaves_complete_scenes_only(tmp_path):
    import zipfile

    src = make_fake_dataset(tmp_path / "ds", shards=2, width=64, height=48, scenes_per_shard=1, views_per_scene=2,
                            objects_per_scene=(2, 3), seed=6)
    frame = next((src / "shards" / "shard-000001" / "frames").glob("000001.*"))
    with zipfile.ZipFile(frame) as z:  # shard 1's second RGB is garbage (its depth still reads)
        members = {n: b"not an image" if n.startswith("rgb") else z.read(n) for n in z.namelist()}
    with zipfile.ZipFile(frame, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    mpath = src / "shards" / "shard-000001" / "manifest.json"
    manifest = json.loads(mpath.read_text())
    for e in manifest["files"]:
        if e["path"] == f"frames/{frame.name}":
            e["size"], e["sha256"] = frame.stat().st_size, hashlib.sha256(frame.read_bytes()).hexdigest()
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(Exception, match="rgb"):
        export_bop(src, tmp_path / "bop", progress=False, workers=2)
    split = tmp_path / "bop" / "train_pbr"
    assert (split / "000000" / "scene_gt.json").exists() and not (split / "000001").exists()
    assert not list(split.glob(".tmp-*"))
    marker = json.loads((tmp_path / "bop" / EXPORT_MARKER).read_text())
    # Recorded when it finished before the failure was seen; else the next export writes it again.
    assert set(marker["splits"]["train_pbr"]["scenes"]) <= {"000000"}
