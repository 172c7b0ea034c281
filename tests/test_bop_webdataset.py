"""BOP-webdataset: ``export-bop --layout webdataset`` (generator.formats.bop_webdataset) -> read back by the
``webdataset`` library, by bop_toolkit's decoders (ported below), by our tar reader (generator.formats.bop_tar) against
the scenewise export, resumed after an interruption, and trained on.

Reference: bop_toolkit's ``bop_toolkit_lib/dataset/bop_webdataset.py`` (``decode_sample``, ``load_image_data``),
``bop_imagewise.py`` (``io_load_gt``, ``io_load_masks``), ``pycoco_utils.py`` (``rle_to_binary_mask``) and
``inout.py`` (``_gt_as_numpy``, ``_camera_as_numpy``).
"""

import io
import json
import tarfile

import numpy as np
import pytest
from PIL import Image

from generator.cli import main as cli_main
from generator.errors import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, UserError
from generator.formats import bop_webdataset as gwds
from generator.formats.bop_export import EXPORT_MARKER, export_bop
from generator.formats.bop_frames import depth_to_bop
from generator.formats.bop_webdataset import KEY_TO_SHARD, export_webdataset, mask_to_rle, plan_tars
from generator.formats.shards import open_dataset
from generator.shards import (
    BopDataset,
    BopFormatError,
    BopWebDataset,
    bop_splits,
    image_ids,
    is_bop_folder,
    is_webdataset_folder,
    open_any,
    rle_to_mask,
    tar_member_index,
)
from generator.testing import make_fake_dataset

PER_TAR = 3
WEB = "train_pbr_web"
ANN_COLUMNS = ("scene_id", "view_id", "K", "T_world_cam", "obj_id", "T_cam_obj", "inst_id", "bbox_obj",
               "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("wds-src") / "ds", shards=2, width=64, height=48,
                             scenes_per_shard=2, views_per_scene=2, objects_per_scene=(2, 4), seed=3)


@pytest.fixture(scope="module")
def out(src, tmp_path_factory):
    """Both layouts in one BOP folder: train_pbr (scenewise) and train_pbr_web (webdataset), one models/."""
    o = tmp_path_factory.mktemp("wds-out") / "bop"
    s = export_webdataset(src, o, images_per_shard=PER_TAR, progress=False)
    assert s.tars == 3 and s.images == open_dataset(src).num_frames == 8 and s.tars_skipped == 0
    export_bop(src, o, progress=False)
    return o


def _tars(o, split=WEB):
    return sorted((o / split).glob("shard-*.tar"))


def _samples(o, split=WEB):
    """Every sample as the webdataset library groups the tars (bytes per member suffix, ``__key__``)."""
    import webdataset as wds

    return list(wds.WebDataset([str(p) for p in _tars(o, split)], shardshuffle=False, empty_check=False))


def _rle_to_binary_mask(rle):
    """bop_toolkit pycoco_utils.rle_to_binary_mask (uncompressed counts), as written there."""
    binary_array = np.zeros(np.prod(rle.get("size")), dtype=bool)
    counts = rle.get("counts")
    start = 0
    for i in range(len(counts) - 1):
        start += counts[i]
        end = start + counts[i + 1]
        binary_array[start:end] = (i + 1) % 2
    return binary_array.reshape(*rle.get("size"), order="F")


def _io_load_masks(data):
    """bop_toolkit bop_imagewise.io_load_masks: {instance id: RLE} -> [N, H, W] in sorted instance order."""
    masks_rle = {int(k): v for k, v in json.loads(data).items()}
    return np.stack([_rle_to_binary_mask(masks_rle[i]) for i in sorted(masks_rle)])


def _io_load_gt(data):
    """bop_toolkit bop_imagewise.io_load_gt + inout._gt_as_numpy."""
    gt = json.loads(data)
    for g in gt:
        g["cam_R_m2c"] = np.array(g["cam_R_m2c"], np.float64).reshape((3, 3))
        g["cam_t_m2c"] = np.array(g["cam_t_m2c"], np.float64).reshape((3, 1))
    return gt


def _src_frame(ds, key):
    s, f = (int(v) for v in key.split("_"))
    return ds.shard(s), f


# ------------------------------------------------------------------------------------------------------ layout
def test_layout_shards_and_key_to_shard(src, out):
    d = out / WEB
    assert [p.name for p in _tars(out)] == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    k2s = json.loads((d / KEY_TO_SHARD).read_text())
    ds = open_dataset(src)
    assert sorted(k2s) == sorted(f"{s:06d}_{f:06d}" for s, f in ds.frames())  # BOP's {scene_id}_{im_id}
    plan = plan_tars(list(ds.frames()), 0, PER_TAR)
    assert plan == plan_tars(list(ds.frames()), 0, PER_TAR) != plan_tars(list(ds.frames()), 1, PER_TAR)
    assert [len(p) for p in plan] == [3, 3, 2] and sorted(sum(plan, [])) == list(ds.frames())
    order = []
    for i, p in enumerate(_tars(out)):
        with tarfile.open(p) as tf:
            names = tf.getnames()
        keys = list(dict.fromkeys(n.split(".", 1)[0] for n in names))
        assert all(k2s[k] == i for k in keys) and len(keys) <= PER_TAR
        for k in keys:  # each image's members are consecutive, as webdataset groups them
            exts = [n.split(".", 1)[1] for n in names if n.startswith(k + ".")]
            assert exts == ["rgb.png", "depth.png", "camera.json", "gt.json", "gt_info.json", "mask.json",
                            "mask_visib.json"]
        order += keys
    assert order == [f"{s:06d}_{f:06d}" for s, f in sum(plan, [])]  # shuffled, not in frame order
    assert order != sorted(order)
    assert not list(d.glob(".tmp-*"))
    mi = json.loads((out / "models" / "models_info.json").read_text())
    assert sorted(int(k) for k in mi) == sorted(ds.objects)
    rec = json.loads((out / EXPORT_MARKER).read_text())["splits"]
    assert rec[WEB]["layout"] == "webdataset" and rec[WEB]["complete"] and rec["train_pbr"]["complete"]


# ---------------------------------------------------------------------------------- the webdataset library
def test_webdataset_library_decodes_our_arrays(src, out):
    ds = open_dataset(src)
    samples = _samples(out)
    assert len(samples) == ds.num_frames
    for smp in samples:
        s, f = _src_frame(ds, smp["__key__"])
        ours, fa = s.read_images(f), s.annotations.frame(f)
        cam = json.loads(smp["camera.json"])
        rgb = np.asarray(Image.open(io.BytesIO(smp["rgb.png"])))
        np.testing.assert_array_equal(rgb, ours["rgb"])  # PNG: lossless
        stored = np.asarray(Image.open(io.BytesIO(smp["depth.png"])))
        assert stored.dtype == np.uint16 and cam["depth_scale"] == 0.1
        np.testing.assert_array_equal(stored, depth_to_bop(ours["depth"], cam["depth_scale"]))
        depth_mm = stored.astype(np.float32) * cam["depth_scale"]  # decode_sample's rescale_depth
        err = np.abs(depth_mm - ours["depth"] * 1000.0)[ours["depth"] > 0]
        assert err.max() <= cam["depth_scale"] / 2 + 1e-3  # exact up to the depth scale's rounding
        np.testing.assert_array_equal(np.asarray(cam["cam_K"]).reshape(3, 3), fa.K)
        T_cw = np.linalg.inv(fa.T_world_cam)
        np.testing.assert_allclose(np.asarray(cam["cam_R_w2c"]).reshape(3, 3), T_cw[:3, :3], atol=1e-12)
        np.testing.assert_allclose(np.asarray(cam["cam_t_w2c"]) / 1000.0, T_cw[:3, 3], atol=1e-12)
        insts = sorted(fa.instances, key=lambda i: i.inst_id)
        gts = _io_load_gt(smp["gt.json"])
        assert len(gts) == len(insts)
        for g, inst in zip(gts, insts, strict=True):
            assert g["obj_id"] == inst.obj_id
            np.testing.assert_allclose(g["cam_R_m2c"], inst.T_cam_obj[:3, :3], atol=1e-12)
            np.testing.assert_allclose(g["cam_t_m2c"][:, 0] / 1000.0, inst.T_cam_obj[:3, 3], atol=1e-12)
        if insts:
            visib = _io_load_masks(smp["mask_visib.json"])
            full = _io_load_masks(smp["mask.json"])
            assert visib.shape == full.shape == (len(insts), *s.image_size)
            for k, inst in enumerate(insts):
                np.testing.assert_array_equal(visib[k], ours["instance"] == inst.inst_id)  # masks exactly
                assert (full[k] | visib[k] == full[k]).all()  # amodal contains visible
                assert int(visib[k].sum()) == inst.px_count_visib


def test_json_members_have_bop_toolkits_fields(src, out):
    ds = open_dataset(src)
    for smp in _samples(out):
        s, f = _src_frame(ds, smp["__key__"])
        H, W = s.image_size
        cam = json.loads(smp["camera.json"])
        assert set(cam) == {"cam_K", "cam_R_w2c", "cam_t_w2c", "depth_scale"}  # inout._camera_as_numpy's fields
        assert len(cam["cam_K"]) == len(cam["cam_R_w2c"]) == 9 and len(cam["cam_t_w2c"]) == 3
        gt, info = json.loads(smp["gt.json"]), json.loads(smp["gt_info.json"])
        assert isinstance(gt, list) and isinstance(info, list) and len(gt) == len(info)
        for g in gt:
            assert set(g) == {"cam_R_m2c", "cam_t_m2c", "obj_id"} and isinstance(g["obj_id"], int)
        for i in info:
            assert set(i) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                              "visib_fract"}
            assert all(isinstance(v, int) for v in i["bbox_obj"] + i["bbox_visib"])
        for member in ("mask.json", "mask_visib.json"):
            m = json.loads(smp[member])
            assert sorted(m, key=int) == [str(k) for k in range(len(gt))]  # instance ids 0..N-1, as save_masks
            for rle in m.values():
                assert set(rle) == {"counts", "size"} and rle["size"] == [H, W]
                assert all(isinstance(c, int) for c in rle["counts"]) and sum(rle["counts"]) == H * W


def test_rle_matches_bop_toolkit_both_ways():
    rng = np.random.default_rng(0)
    for shape, p in (((5, 7), 0.5), ((4, 3), 0.0), ((4, 3), 1.0), ((48, 64), 0.1)):
        m = rng.random(shape) < p
        rle = mask_to_rle(m)
        np.testing.assert_array_equal(_rle_to_binary_mask(rle), m)
        np.testing.assert_array_equal(rle_to_mask(rle), m)
    assert mask_to_rle(np.array([[1, 0], [1, 1]], bool))["counts"] == [0, 2, 1, 1]  # column-major, background first
    with pytest.raises(BopFormatError, match="sum"):
        rle_to_mask({"counts": [1, 2], "size": [2, 2]})
    with pytest.raises(BopFormatError, match="compressed"):
        rle_to_mask({"counts": "PPYo0", "size": [2, 2]})


# ----------------------------------------------------------------------------------------------- our reader
def test_tar_reader_equals_scenewise_reader(src, out):
    w, b = open_any(out, WEB), open_any(out, "train_pbr")
    assert isinstance(w, BopWebDataset) and isinstance(b, BopDataset)
    assert bop_splits(out) == ["train_pbr", WEB] and is_bop_folder(out) and is_webdataset_folder(out / WEB)
    assert w.objects == {k: {**v, "mesh": "../models/" + v["mesh"].split("/", 1)[1]} for k, v in b.objects.items()}
    assert w.shard_indices == [0, 1, 2] and w.num_frames == b.num_frames
    for obj_id in w.objects:
        for x, y in zip(w.load_object_mesh(obj_id), b.load_object_mesh(obj_id), strict=True):
            np.testing.assert_array_equal(x, y)
    for s_idx, f in w.frames():
        t = w.shard(s_idx)
        key = t.key(f)
        assert t.frame_of(key) == f and t.keys == sorted(t.keys)
        bs, bf = (int(v) for v in key.split("_"))
        assert image_ids(w, s_idx, f) == image_ids(b, bs, bf) == (bs, bf)
        fw, fb = w.read_frame(s_idx, f), b.read_frame(bs, bf)
        assert set(fw.images) == set(fb.images) == {"rgb", "depth", "instance"}
        for k in fb.images:
            assert fw.images[k].dtype == fb.images[k].dtype
            np.testing.assert_array_equal(fw.images[k], fb.images[k], err_msg=k)
        aw, ab = w.shard(s_idx).annotations, b.shard(bs).annotations
        rw, rb = aw.inst_frame == f, ab.inst_frame == bf
        for k in ANN_COLUMNS:
            x, y = getattr(aw, k), getattr(ab, k)
            x, y = (x[f], y[bf]) if k in ("scene_id", "view_id", "K", "T_world_cam") else (x[rw], y[rb])
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y, err_msg=k)
        assert fw.annotation.scene_id == fb.annotation.scene_id  # our ids back from bop_export.json
    tw, tb = w.instance_table(), b.instance_table()
    assert len(tw["obj_id"]) == len(tb["obj_id"]) and sorted(tw["obj_id"]) == sorted(tb["obj_id"])
    assert w.shard(0).manifest["num_frames"] == PER_TAR and w.shard(0).image_size == (48, 64)


def test_open_any_forms_and_the_cached_index(out, monkeypatch):
    d = out / WEB
    direct = open_any(d)  # the folder of tars itself: one split, named as the folder
    assert isinstance(direct, BopWebDataset) and direct.split == WEB and bop_splits(d) == [WEB]
    assert direct.objects == open_any(out, WEB).objects
    with pytest.raises(BopFormatError, match="one split"):
        open_any(d, "train_pbr")
    with pytest.raises(BopFormatError, match="several splits"):
        open_any(out)
    idx = tar_member_index(_tars(out)[0])
    first = next(iter(idx))
    with open(_tars(out)[0], "rb") as fh, tarfile.open(_tars(out)[0]) as tf:
        fh.seek(idx[first][0])
        assert fh.read(idx[first][1]) == tf.extractfile(first).read()  # offsets address the member's bytes
    assert sorted(p.name for p in (d / ".tar_index").glob("*.json")) == [p.stem + ".json" for p in _tars(out)]
    import generator.formats.bop_tar as bt

    def no_scan(path):
        raise AssertionError("scanned again")

    monkeypatch.setattr(bt, "tar_member_index", no_scan)  # cached: a fresh reader does not scan the tars
    again = BopWebDataset(d)
    assert again.read_frame(1, 0).images["rgb"].shape == (48, 64, 3)


def test_jpg_rgb_within_tolerance_and_as_the_scenewise_jpg(src, tmp_path):
    o = tmp_path / "jpg"
    export_webdataset(src, o, images_per_shard=4, image_format="jpg", progress=False)
    export_bop(src, o, image_format="jpg", progress=False)
    w, b, ds = open_any(o, WEB), open_any(o, "train_pbr"), open_dataset(src)
    assert all(n.endswith((".json", ".png", ".jpg")) for p in _tars(o) for n in tarfile.open(p).getnames())
    for s_idx, f in w.frames():
        key = w.shard(s_idx).key(f)
        rgb = w.read_frame(s_idx, f).images["rgb"]
        sb, fb = (int(v) for v in key.split("_"))
        np.testing.assert_array_equal(rgb, b.read_frame(sb, fb).images["rgb"])  # the same JPEG bytes
        ours = ds.shard(sb).read_images(fb, ("rgb",))["rgb"].astype(int)
        assert np.abs(rgb.astype(int) - ours).mean() < 12  # JPEG quality 95 is lossy: mean error < 12 levels


# ------------------------------------------------------------------------------------- resume, refusal, CLI
def test_interrupted_export_keeps_complete_tars_and_resumes(src, out, tmp_path, monkeypatch):
    o = tmp_path / "crash"
    real = gwds.bop_frame
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == PER_TAR + 2:  # inside the second tar
            raise KeyboardInterrupt  # as Ctrl-C
        return real(*a, **k)

    monkeypatch.setattr(gwds, "bop_frame", flaky)
    assert cli_main(["export-bop", "--data", str(src), "--out", str(o), "--layout", "webdataset",
                     "--images-per-shard", str(PER_TAR), "--quiet"]) == EXIT_INTERRUPTED
    d = o / WEB
    assert [p.name for p in _tars(o)] == ["shard-000000.tar"] and not list(d.glob(".tmp-*"))
    assert not (d / KEY_TO_SHARD).exists()
    rec = json.loads((o / EXPORT_MARKER).read_text())["splits"][WEB]
    assert rec["complete"] is False and list(rec["tars"]) == ["shard-000000.tar"]
    assert (d / "shard-000000.tar").read_bytes() == (out / WEB / "shard-000000.tar").read_bytes()
    monkeypatch.setattr(gwds, "bop_frame", real)
    (d / ".tmp-shard-000001.tar-999-abcdef").write_bytes(b"half a tar")  # a killed run's temporary file
    s = export_webdataset(src, o, images_per_shard=PER_TAR, progress=False)
    assert s.tars == 2 and s.tars_skipped == 1 and s.images == 8 and not list(d.glob(".tmp-*"))
    for p in _tars(out):  # the same bytes as an uninterrupted export
        assert (d / p.name).read_bytes() == p.read_bytes()
    assert json.loads((d / KEY_TO_SHARD).read_text()) == json.loads((out / WEB / KEY_TO_SHARD).read_text())
    again = export_webdataset(src, o, images_per_shard=PER_TAR, progress=False)
    assert again.tars == 0 and again.tars_skipped == 3
    fewer = export_webdataset(src, o, images_per_shard=5, progress=False)  # a new plan: rewritten, stale tar gone
    assert fewer.tars == 2 and [p.name for p in _tars(o)] == ["shard-000000.tar", "shard-000001.tar"]
    assert sorted(json.loads((d / KEY_TO_SHARD).read_text()).values()) == [0] * 5 + [1] * 3


def test_cli_flags_refusals_and_workers(src, tmp_path, capsys):
    o = tmp_path / "cli"
    assert cli_main(["export-bop", "--data", str(src), "--out", str(o), "--layout", "webdataset", "--quiet",
                     "--images-per-shard", "4", "--seed", "5", "--split", "web", "--workers", "2"]) == EXIT_OK
    assert "BOP-webdataset web: 2 tar(s) written" in capsys.readouterr().out
    one = tmp_path / "one"
    export_webdataset(src, one, split="web", images_per_shard=4, seed=5, progress=False)
    for p in _tars(one, "web"):  # two worker processes write the same bytes as one
        assert (o / "web" / p.name).read_bytes() == p.read_bytes()
    assert cli_main(["export-bop", "--data", str(src), "--out", str(o), "--layout", "webdataset",
                     "--images-per-shard", "0"]) == EXIT_USAGE
    other = make_fake_dataset(tmp_path / "other", shards=1, width=32, height=24, scenes_per_shard=1,
                              views_per_scene=1, seed=11)
    assert cli_main(["export-bop", "--data", str(other), "--out", str(o), "--layout", "webdataset",
                     "--quiet"]) == EXIT_INPUT
    assert "different dataset" in capsys.readouterr().err
    export_bop(src, tmp_path / "sw", progress=False, split="mixed")
    with pytest.raises(UserError, match="scenewise"):
        export_webdataset(src, tmp_path / "sw", split="mixed", progress=False)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "shard-000000.tar").write_bytes(b"not a tar" * 100)
    (broken / "models").mkdir()
    (broken / "models" / "models_info.json").write_text("{}")
    with pytest.raises(BopFormatError, match="not a readable tar"):
        BopWebDataset(broken).shard(0).num_frames  # noqa: B018


@pytest.mark.torch
def test_trainer_fit_on_webdataset(tmp_path, capsys):
    from trainer.cli import main

    src = make_fake_dataset(tmp_path / "ds", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=3,
                            views_per_scene=4, seed=1)
    o = tmp_path / "web"
    export_webdataset(src, o, images_per_shard=10, progress=False)
    fast = ["optim.warmup_steps=1", "train.eval_every=2", "train.eval_episodes=2", "train.log_every=1",
            "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128"]
    argv = ["fit", "--data", str(o), "--config", "tiny", "--steps", "2", "--out", str(tmp_path / "run"),
            "--device", "cpu", "--quiet", *[a for s in fast for a in ("--set", s)]]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"split '{WEB}'" in err
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    assert split["val_images"]["fraction"] == 0.25  # BOP data: validation on a held-out quarter of the images
    assert (tmp_path / "run" / "last.pt").exists()


def test_stats_preview_and_verify_read_webdataset_shards(src, out, tmp_path, capsys):
    """Every read tool takes the webdataset split: stats counts what the source holds, preview --poses draws the
    models under their poses (a PNG), verify checks the tars."""
    assert cli_main(["stats", "--data", str(out), "--split", WEB, "--json"]) == EXIT_OK
    st = json.loads(capsys.readouterr().out)
    assert st["frames"] == open_dataset(src).num_frames == 8
    png = tmp_path / "preview.png"
    assert cli_main(["preview", "--data", str(out), "--split", WEB, "--poses", "--image", str(png)]) == EXIT_OK
    capsys.readouterr()
    im = np.asarray(Image.open(png))
    assert im.ndim == 3 and im.shape[0] > 4 * 48 and im.std() > 10
    assert cli_main(["verify", "--data", str(out), "--split", WEB, "--quiet"]) == EXIT_OK
    assert "3 of 3 tar(s) OK, 0 problem(s)" in capsys.readouterr().out
