"""Shard format version 2 (``docs/FORMAT.md``): the same frames as version 1 within the documented precision
(exact RGB and instance ids, depth within 0.05 mm, UV within a quarter texel of a 2048 texture), its hostile-input
checks, ``migrate`` (atomic per shard, resumable) and ``verify`` on both versions."""

from __future__ import annotations

import io
import json
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from generator.cli import main as cli_main
from generator.formats.frames_v2 import decode_frame_v2, encode_frame_v2
from generator.formats.migrate import OLD_PREFIX, TMP_MIGRATE_PREFIX, migrate_dataset
from generator.shards import ShardFormatError, open_dataset
from generator.testing import make_fake_dataset
from generator.tools.verify import verify_dataset

V1 = ("output.format_version=1", "output.normals=true")


def _images(rng, H=12, W=16, ids=3):
    return {
        "rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "depth": rng.uniform(0.2, 2.0, (H, W)).astype(np.float32),
        "instance": rng.integers(0, ids, (H, W)).astype(np.uint16),
        "uv": rng.uniform(0, 1, (H, W, 2)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same fake render stored in version 1 (with normals, as before) and in version 2 (the default)."""
    base = tmp_path_factory.mktemp("pair")
    kw = dict(shards=1, seed=5, scenes_per_shard=1, views_per_scene=3)
    return make_fake_dataset(base / "v1", overrides=V1, **kw), make_fake_dataset(base / "v2", **kw)


def test_v2_is_the_default_and_matches_v1_frames(pair):
    a, b = open_dataset(pair[0]), open_dataset(pair[1])
    assert a.shard(0).format_version == 1 and b.shard(0).format_version == 2
    assert a.shard(0).manifest["files"][0]["path"].endswith(".npz")
    assert {e["path"] for e in b.shard(0).manifest["files"]} >= {"frames/000000.zip", "frames/000002.zip"}
    for f in range(a.shard(0).num_frames):
        x, y = a.read_frame(0, f).images, b.read_frame(0, f).images
        assert "normal" in x and "normal" not in y  # normals are off by default in version 2
        assert y["rgb"].dtype == np.uint8 and y["instance"].dtype == np.uint16 and y["depth"].dtype == np.float32
        np.testing.assert_array_equal(y["rgb"], x["rgb"])
        np.testing.assert_array_equal(y["instance"], x["instance"])  # exact ids
        assert np.abs(y["depth"].astype(np.float64) - x["depth"]).max() <= 0.5e-4 + 1e-7  # within 0.05 mm
        assert ((y["depth"] > 0) == (x["depth"] > 0)).all()
        d = np.abs(y["uv"].astype(np.float64) - x["uv"])
        assert np.minimum(d, 1 - d).max() * 2048 <= 0.25 + 1e-3  # wrapped texture distance, in 2048-texels
    np.testing.assert_array_equal(a.shard(0).annotations.T_cam_obj, b.shard(0).annotations.T_cam_obj)


def test_uv_lookup_error_under_half_a_texel_of_2048():
    """Every UV, including those next to 0, 0.5 and 1, looks up the same 2048-texture texel position within a
    quarter texel (wrapping, as a repeating texture lookup does)."""
    rng = np.random.default_rng(0)
    H, W = 64, 64
    im = _images(rng, H, W)
    edge = np.array([0, 1e-7, 0.5 - 1e-7, 0.5, 0.5 + 1e-7, 1 - 1e-4, 1 - 1e-7, 1.0, 1 / 4096 / 2, 1 / 4096 * 1.5])
    u = rng.uniform(0, 1, (H, W, 2))
    u.reshape(-1)[: edge.size] = edge
    im["uv"] = u.astype(np.float32)
    back = decode_frame_v2(encode_frame_v2(im), Path("x.zip"))["uv"]
    assert back.min() >= 0 and back.max() < 1
    d = np.abs(back.astype(np.float64) - im["uv"])
    err_texels = np.minimum(d, 1 - d) * 2048
    assert err_texels.max() < 0.5 and err_texels.max() <= 0.25 + 1e-3


def test_depth_range_ids_and_normals_round_trip():
    rng = np.random.default_rng(1)
    im = _images(rng, 10, 12, ids=1000)  # ids above 255: a 16-bit instance image
    im["depth"][0, :4] = [0.0, 6.5535, 6.5536, 1500.0]  # beyond 16 bits of 0.1 mm
    im["normal"] = rng.normal(size=(10, 12, 3)).astype(np.float32)
    im["normal"] /= np.linalg.norm(im["normal"], axis=-1, keepdims=True)
    im["normal"][1, 1] = 0
    back = decode_frame_v2(encode_frame_v2(im), Path("x.zip"), image_size=(10, 12))
    np.testing.assert_array_equal(back["instance"], im["instance"])
    assert np.abs(back["depth"].astype(np.float64) - im["depth"]).max() <= 0.5e-4 * (1 + 1e-3) + 1500 * 1.2e-7
    assert back["depth"][0, 0] == 0
    assert np.abs(back["normal"] - im["normal"]).max() <= 0.5 / 32767 + 1e-6 and (back["normal"][1, 1] == 0).all()
    assert set(decode_frame_v2(encode_frame_v2(im), Path("x.zip"), ("depth",))) == {"depth"}
    for bad, msg in [({"depth": np.full((10, 12), -1.0)}, "depth must be"), ({"uv": np.full((10, 12, 2), 1.5)}, "uv"),
                     ({"rgb": im["rgb"].astype(np.float32)}, "uint8")]:
        with pytest.raises(ValueError, match=msg):
            encode_frame_v2({**im, **bad})


def test_pillow_decodes_what_opencv_decodes(monkeypatch):
    pytest.importorskip("cv2")
    rng = np.random.default_rng(2)
    data = encode_frame_v2(_images(rng, 9, 11, ids=300))
    with_cv2 = decode_frame_v2(data, Path("x.zip"))
    monkeypatch.setitem(sys.modules, "cv2", None)  # import cv2 now fails: the Pillow path
    without = decode_frame_v2(data, Path("x.zip"))
    for k in with_cv2:
        np.testing.assert_array_equal(with_cv2[k], without[k], err_msg=k)


def _rezip(data: bytes, edit) -> bytes:
    z = zipfile.ZipFile(io.BytesIO(data))
    members = [(i.filename, z.read(i.filename)) for i in z.infolist()]
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as w:
        for name, blob, comp in edit(members):
            w.writestr(zipfile.ZipInfo(name), blob, compress_type=comp)
    return out.getvalue()


def test_hostile_frames_are_refused_before_decoding(monkeypatch):
    import generator.formats.frames_v2 as fv2

    rng = np.random.default_rng(3)
    good = encode_frame_v2(_images(rng))
    other = encode_frame_v2(_images(rng, 5, 7))
    decoded = []
    real = fv2._decode
    monkeypatch.setattr(fv2, "_decode", lambda *a: decoded.append(a[0]) or real(*a))
    S = zipfile.ZIP_STORED
    cases = {
        "another size": (other, r"rgb.webp is 5x7 \(H x W\), the manifest's image_size is 12x16"),
        "not a zip": (b"garbage" * 10, "not a version-2 frame"),
        "unknown member": (_rezip(good, lambda m: [*((n, b, S) for n, b in m), ("x.txt", b"1", S)]), "members"),
        "missing member": (_rezip(good, lambda m: [(n, b, S) for n, b in m if n != "uv.webp"]), "lacks uv.webp"),
        "compressed": (_rezip(good, lambda m: [(n, b, zipfile.ZIP_DEFLATED) for n, b in m]), "compressed"),
        "png posing as webp": (_rezip(good, lambda m: [(n, m[2][1] if n == "rgb.webp" else b, S) for n, b in m]),
                               "not a WebP"),
    }
    for name, (data, msg) in cases.items():
        decoded.clear()
        with pytest.raises(ShardFormatError, match=msg):
            decode_frame_v2(data, Path("f.zip"), image_size=(12, 16))
        assert decoded == [], name


def test_verify_reads_both_versions_and_unknown_versions_are_refused(pair, tmp_path, capsys):
    for root in pair:
        rep = verify_dataset(root)
        assert rep.ok and rep.frames_checked == 3, rep.problems
    ds = tmp_path / "v3"
    shutil.copytree(pair[1], ds)
    mpath = ds / "shards" / "shard-000000" / "manifest.json"
    m = json.loads(mpath.read_text())
    mpath.write_text(json.dumps({**m, "schema_version": 3}))
    with pytest.raises(ShardFormatError, match=r"manifest.json: schema version 3 is not supported \(this reader "
                                               r"reads version 1 or 2\)"):
        open_dataset(ds).shards()
    # A version-1 frame in a version-2 shard (or the reverse) is refused by name, not misread.
    sdir = pair[1] / "shards" / "shard-000000"
    bad = tmp_path / "mixed"
    shutil.copytree(pair[1], bad)
    shutil.copyfile(pair[0] / "shards" / "shard-000000" / "frames" / "000000.exr", bad / sdir.relative_to(pair[1])
                    / "frames" / "000000.zip")
    from tests.test_shards import _resign

    _resign(bad / "shards" / "shard-000000", "frames/000000.zip")
    with pytest.raises(ShardFormatError, match="not a version-2 frame"):
        open_dataset(bad).read_frame(0, 0)
    assert any("000000.zip: not a version-2 frame" in p for p in verify_dataset(bad).problems)


def test_migrate_rewrites_v1_shards_atomically_and_resumes(pair, tmp_path, capsys):
    v1, v2 = pair
    root = tmp_path / "ds"
    shutil.copytree(v1, root)
    make_fake_dataset(tmp_path / "two", shards=2, seed=5, scenes_per_shard=1, views_per_scene=3, overrides=V1)
    shutil.copytree(tmp_path / "two" / "shards" / "shard-000001", root / "shards" / "shard-000001")
    info_before = (root / "dataset.json").read_bytes()
    # A migration killed after setting shard 1 aside (before its new copy was renamed in), with its build left:
    sdir = root / "shards"
    (sdir / "shard-000001").rename(sdir / f"{OLD_PREFIX}shard-000001-abc123")
    (sdir / f"{TMP_MIGRATE_PREFIX}000001-deadbeef" / "frames").mkdir(parents=True)
    assert open_dataset(root).shard_indices == [0]  # the shard is missing, never half-migrated
    assert cli_main(["migrate", str(root), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "2 shard(s) migrated to version 2, 0 already version 2, 1 interrupted migration(s) recovered" in out
    assert sorted(p.name for p in sdir.iterdir()) == ["shard-000000", "shard-000001"]
    assert (root / "dataset.json").read_bytes() == info_before  # only shards change
    ds = open_dataset(root)
    assert [s.format_version for s in ds.shards()] == [2, 2]
    m = ds.shard(0).manifest
    assert m["migrated"]["from_schema_version"] == 1 and not m["migrated"]["normals_dropped"]
    assert not any(e["path"].endswith(".exr") for e in m["files"])
    rep = verify_dataset(root)
    assert rep.ok and rep.shards_ok == [0, 1], rep.problems
    # Migrated frames decode like a version-2 render of the same config (normals kept unless dropped).
    ref, old = open_dataset(v2), open_dataset(v1)
    for f in range(3):
        got = ds.read_frame(0, f).images
        for k, a in ref.read_frame(0, f).images.items():
            np.testing.assert_array_equal(got[k], a, err_msg=k)
        assert np.abs(got["normal"] - old.read_frame(0, f).images["normal"]).max() <= 0.5 / 32767 + 1e-6
    assert cli_main(["migrate", str(root), "--quiet"]) == 0  # nothing left to do
    assert "0 shard(s) migrated to version 2, 2 already version 2" in capsys.readouterr().out


def test_migrate_refuses_a_corrupt_v1_shard_and_leaves_it(pair, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(pair[0], root)
    victim = root / "shards" / "shard-000000" / "frames" / "000001.exr"
    data = bytearray(victim.read_bytes())
    data[-10] ^= 0xFF
    victim.write_bytes(bytes(data))
    with pytest.raises(ShardFormatError, match="000001.exr: checksum mismatch"):
        migrate_dataset(root)
    assert sorted(p.name for p in (root / "shards").iterdir()) == ["shard-000000"]
    assert open_dataset(root).shard(0).format_version == 1
