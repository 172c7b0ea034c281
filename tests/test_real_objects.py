"""Real objects keep their size and frame (issue 17, item 3): ``assets.scale = table | keep | auto`` and
``assets.frame = canonical | source``; a mesh folder defaults to ``auto`` + ``source``, ShapeNet and the embedded
library to ``table`` + ``canonical``; ``assets.size_jitter`` varies table sizes per object."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from generator.core.meshio import load_obj, write_obj
from generator.core.raster import rasterize
from generator.formats.shards import read_dataset_info


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) distance from each row of a to the nearest row of b."""
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(axis=1)


def _ycb_like(root: Path) -> dict[str, tuple[np.ndarray, float]]:
    """A folder of real-object-like scans: two in millimetres (BOP style) and one in metres (YCB / GSO style), each
    with its origin away from its bounding-box centre (off-centre and not at the bottom). Returns
    {object id: (source vertices, metres per source unit)}."""
    import trimesh

    meshes = {
        "mug/025_mug": (trimesh.creation.cylinder(radius=40.0, height=95.0, sections=20), (31.0, -12.0, 47.5), 1e-3),
        "box/003_cracker_box": (trimesh.creation.box((60.0, 80.0, 110.0)), (-17.0, 25.0, 40.0), 1e-3),
        "can/005_tomato_can": (trimesh.creation.cylinder(radius=0.034, height=0.1, sections=16),
                               (0.01, 0.02, -0.03), 1.0),
    }
    out = {}
    for oid, (m, offset, unit) in meshes.items():
        V = np.asarray(m.vertices) + np.asarray(offset)
        p = root / f"{oid}.obj"
        p.parent.mkdir(parents=True, exist_ok=True)
        write_obj(p, V, np.asarray(m.faces))
        out[oid] = (V, unit)
    return out


def test_a_metric_mesh_folder_renders_with_its_own_size_and_frame(tmp_path: Path):
    """The folder's defaults (auto + source): mm and m scans keep their physical size, the stored mesh is the
    source's vertices in metres (not re-centred), the fake render's masks and depth agree with a rasteriser of the
    stored mesh under T_cam_obj, and verify passes."""
    from generator.config import load_config
    from generator.formats.shards import open_dataset
    from generator.run.dataset import open_or_create_dataset
    from generator.run.shard import render_shard
    from generator.testing.fake_renderer import FakeRenderer
    from generator.tools.verify import verify_dataset

    src = _ycb_like(tmp_path / "ycb")
    cfg = load_config("fake", [f'assets.meshes="folder:{tmp_path / "ycb"}"', f'assets.cache="{tmp_path / "cache"}"',
                               "camera.width=96", "camera.height=72", "camera.fx=90", "camera.fy=90",
                               "scene.objects_per_scene=[2, 3]"])
    assert cfg.assets.scale is None and cfg.assets.frame is None  # the source decides
    ctx = open_or_create_dataset(tmp_path / "ds", cfg, progress=False, pools=([], []))
    render_shard(ctx, 0, FakeRenderer())

    info = read_dataset_info(tmp_path / "ds")
    assert info["library"]["scale"] == "auto" and info["library"]["frame"] == "source"
    ds = open_dataset(tmp_path / "ds")
    by_name = {o["name"]: o for o in info["objects"]}
    assert sorted(by_name) == sorted(src)
    for oid, (V_src, unit) in src.items():
        o = by_name[oid]
        assert o["frame"] == "source" and o["scale"] == unit  # millimetres detected, metres kept
        V, F, _ = load_obj(ds.object_mesh_path(o["obj_id"]))
        want = V_src * unit
        # the stored mesh is the source mesh in metres: same vertex positions (OBJ's 9 significant digits), same
        # origin and axes, the same physical size
        assert _nearest(V, want).max() < 1e-9 and _nearest(want, V).max() < 1e-9
        np.testing.assert_allclose(o["bbox_min"], want.min(0), atol=1e-9)
        np.testing.assert_allclose(o["bbox_max"], want.max(0), atol=1e-9)
        assert np.abs(np.add(o["bbox_min"], o["bbox_max"])).max() > 0.01  # not re-centred
        d_src = np.sqrt(((want[:, None] - want[None]) ** 2).sum(-1)).max()
        assert o["diameter_m"] == pytest.approx(d_src, rel=1e-6)

    checked = 0
    for s, f in ds.frames():
        fr = ds.read_frame(s, f)
        H, W = fr.images["depth"].shape
        for ia in fr.annotation.instances:
            V, F, _ = load_obj(ds.object_mesh_path(ia.obj_id))
            r = rasterize(V @ ia.T_cam_obj[:3, :3].T + ia.T_cam_obj[:3, 3], F, fr.annotation.K, H, W)
            m = fr.images["instance"] == ia.inst_id
            assert r.mask.sum() == ia.px_count_all and m.sum() == ia.px_count_visib
            assert not (m & ~r.mask).any()
            if ia.visib_fract >= 0.9 and m.sum() > 20:
                np.testing.assert_allclose(fr.images["depth"][m], r.depth[m], atol=0.5e-4 + 1e-6)  # 0.1 mm steps
                checked += 1
    assert checked >= 2
    assert verify_dataset(tmp_path / "ds").ok


def test_scale_and_frame_choices(tmp_path: Path):
    """table + canonical (ShapeNet's defaults) re-centres and rescales; keep takes metres as they are and rejects a
    mm mesh with a message that says what to do; an unknown choice is a config error naming the key."""
    from generator.assets.meshes import FolderSource, ShapeNetSource, source_defaults
    from generator.assets.prepare import MeshRejectedError, PrepareParams, prepare_object
    from generator.config import ConfigError, load_config

    src = _ycb_like(tmp_path / "ycb")
    recs = {r.object_id: r for r in FolderSource(tmp_path / "ycb").records()}
    assert source_defaults(FolderSource(tmp_path / "ycb")) == ("auto", "source")
    (tmp_path / "sn" / "03797390" / "m1").mkdir(parents=True)
    (tmp_path / "sn" / "03797390" / "m1" / "model.obj").write_bytes((tmp_path / "ycb/mug/025_mug.obj").read_bytes())
    assert source_defaults(ShapeNetSource(tmp_path / "sn")) == ("table", "canonical")

    obj, _ = prepare_object(recs["mug/025_mug"], tmp_path / "c", params=PrepareParams(collision="hull"))
    assert obj.frame == "canonical" and obj.diameter_m == pytest.approx(0.12)  # the mug's table diameter
    np.testing.assert_allclose(np.add(obj.bbox_min, obj.bbox_max), 0, atol=1e-12)

    keep = PrepareParams(collision="hull", scale_mode="keep", frame="source")
    can, _ = prepare_object(recs["can/005_tomato_can"], tmp_path / "c", params=keep)
    V, _, _ = load_obj(can.mesh_path)
    assert can.scale == 1.0 and _nearest(V, src["can/005_tomato_can"][0]).max() < 1e-9
    with pytest.raises(MeshRejectedError, match=r"too_large.*assets.scale=keep.*millimetres.*assets.scale=auto"):
        prepare_object(recs["mug/025_mug"], tmp_path / "c", params=keep)

    with pytest.raises(ConfigError, match="assets.scale"):
        load_config("fake", ['assets.scale="mm"'])
    with pytest.raises(ConfigError, match="assets.frame"):
        load_config("fake", ['assets.frame="world"'])
    with pytest.raises(ConfigError, match="assets.size_jitter"):
        load_config("fake", ["assets.size_jitter=1.5"])


def test_size_jitter_varies_table_sizes_per_object(tmp_path: Path):
    """assets.size_jitter (default 10 %) reaches preparation: mugs are no longer all 12 cm, each within +-10 %."""
    import trimesh

    from generator.config import load_config
    from generator.run.dataset import prepare_objects

    for k in range(6):
        p = tmp_path / "sn" / "03797390" / f"m{k}" / "model.obj"
        p.parent.mkdir(parents=True)
        m = trimesh.creation.cylinder(radius=1.0 + 0.1 * k, height=2.0, sections=12)
        write_obj(p, m.vertices, m.faces)
    cfg = load_config("fake", [f'assets.meshes="shapenet:{tmp_path / "sn"}"', f'assets.cache="{tmp_path / "c"}"'])
    assert cfg.assets.size_jitter == 0.1
    prepared, library = prepare_objects(cfg, progress=False)
    assert library["scale"] == "table" and library["frame"] == "canonical"
    d = np.array([p.diameter_m for p in prepared])
    assert len(d) == 6 and np.all(np.abs(d / 0.12 - 1) <= 0.1 + 1e-9) and np.ptp(d) > 0.005


def test_assets_list_prints_the_scale_and_frame(tmp_path: Path, capsys: pytest.CaptureFixture):
    from generator.cli import build_parser

    _ycb_like(tmp_path / "ycb")
    p = build_parser()
    args = p.parse_args(["assets", "list", "--meshes", f"folder:{tmp_path / 'ycb'}", "--cache", str(tmp_path)])
    assert args.func(args) == 0
    assert "# scale auto, frame source (the source's defaults" in capsys.readouterr().out
    args = p.parse_args(["assets", "list", "--meshes", "procedural:2", "--cache", str(tmp_path), "--frame", "source"])
    assert args.func(args) == 0
    assert "# scale table, frame source (as given" in capsys.readouterr().out
