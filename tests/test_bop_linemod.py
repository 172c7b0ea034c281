"""FS6D's LineMOD protocol on a LineMOD-shaped BOP folder (``generator.testing.linemod.make_linemod_like_bop``: an
export of a
tiny fake render, one scene per object, ``train`` / ``test`` splits, ``test_targets_bop19.json``, sparse im_ids).

eval: every object of the test group, supports only from ``train``, queries only the BOP19 targets of ``test``, the
splits printed and recorded, the paper's layout; the BOP CSV points at the right images; fit --init fine-tunes on
the training groups only; predict uses the CAD diameter; no split is ever replaced silently by another.
"""

import contextlib
import csv
import io
import json
import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.torch

FAST = ["optim.max_steps=2", "optim.warmup_steps=1", "train.eval_every=2", "train.eval_episodes=2",
        "train.log_every=1", "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128"]


def _sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


@pytest.fixture(scope="module")
def lm(tmp_path_factory):
    from generator.testing.linemod import make_linemod_like_bop

    return make_linemod_like_bop(tmp_path_factory.mktemp("lm-like"))


@pytest.fixture(scope="module")
def targets(lm):
    return {(t["scene_id"], t["im_id"], t["obj_id"]) for t in json.loads((lm / "test_targets_bop19.json").read_text())}


@pytest.fixture(scope="module")
def eval_g0(lm, tmp_path_factory):
    """``trainer eval --oracle`` of LineMOD group 0 (the fixture has its objects 1 ape and 2 benchvise)."""
    from trainer.cli import main

    out = tmp_path_factory.mktemp("eval-g0") / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["eval", "--data", str(lm), "--oracle", "--config", "tiny", "--out", str(out), "--k", "4",
                   "--baselines", "tp_ub", "--quiet", *_sets(['split.preset="linemod"', "split.test_group=0"])])
    assert rc == 0
    return out, buf.getvalue()


@pytest.fixture(scope="module")
def pretrained(lm, tmp_path_factory):
    """A 2-step tiny checkpoint trained on the fixture's own fake shards (stands in for the ShapeNet6D pretraining)."""
    from trainer.cli import main

    out = tmp_path_factory.mktemp("pretrain") / "run"
    argv = ["fit", "--data", str(lm.parent / "ds"), "--out", str(out), "--config", "tiny", "--device", "cpu",
            "--quiet", *_sets(FAST)]
    assert main(argv) == 0
    return out / "best.pt"


def test_fixture_is_shaped_like_bop_linemod(lm):
    from trainer.data.bop import BopDataset, bop_splits

    assert bop_splits(lm) == ["test", "train"]
    test = BopDataset(lm, "test")
    assert test.shard_indices == [1, 2, 8, 10, 12, 13]  # one scene per object, scene_id = obj_id
    for s in test.shard_indices:
        sc = test.shard(s)
        assert sc.im_ids[0] == 1 and np.all(np.diff(sc.im_ids) == 2)  # sparse, from 1
        assert set(sc.annotations.obj_id.tolist()) == {s}  # only the scene's object is annotated
    assert test.objects[10]["name"] == "eggbox"


def test_eval_runs_every_test_group_object_supports_from_train_queries_from_targets(eval_g0, lm, targets):
    from trainer.data.bop import BopDataset

    out, stdout = eval_g0
    res = json.loads((out / "results.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert res["objects"] == [1, 2] and res["skipped"] == []  # group 0 = ape, benchvise, camera, can, cat
    sp = summary["splits"]
    assert (sp["support_split"], sp["query_split"], sp["rule"], sp["targets"]) == ("train", "test", "two-splits",
                                                                                   "bop19")
    said = "supports from split 'train'"
    assert said in stdout and "queries from split 'test'" in stdout and "BOP19 targets" in stdout
    assert said in (out / "results.md").read_text()  # the table's header says it too
    train = BopDataset(lm, "train")
    for oid in (1, 2):
        sup = res["support_views"][str(oid)]
        assert len(sup) == 4 and all(s["split"] == "train" for s in sup)
        for s in sup:  # a real training image of the object (train im_ids are even, test ones odd)
            assert s["im_id"] % 2 == 0 and s["scene_id"] == oid
            sc = train.shard(s["scene_id"])
            assert oid in sc.annotations.obj_id[sc.annotations.inst_frame == sc.frame_of(s["im_id"])]
    rows = list(csv.DictReader(open(out / "predictions_bop.csv")))
    got = {(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])) for r in rows}
    want = {t for t in targets if t[2] in (1, 2)}
    assert got == want  # queries: exactly the targets, and every one of them
    test = BopDataset(lm, "test")
    for oid in (1, 2):  # the last test image of each object is no target: never queried
        assert (oid, int(test.shard(oid).im_ids[-1]), oid) not in got


def test_bop_csv_round_trip_finds_each_rows_ground_truth(eval_g0, lm):
    from trainer.data.bop import BopDataset
    from trainer.eval.metrics import add

    out, _ = eval_g0
    test = BopDataset(lm, "test")
    rows = list(csv.DictReader(open(out / "predictions_bop.csv")))
    keys = [(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])) for r in rows]
    assert len(keys) == len(set(keys)) > 0  # one row per (image, instance)
    moved = 0
    for r, (scene_id, im_id, obj_id) in zip(rows, keys, strict=True):
        sc = test.shard(scene_id)
        f = sc.frame_of(im_id)  # KeyError if im_id were not one of the scene's image ids
        moved += f != im_id
        a = sc.annotations
        T_gt = a.T_cam_obj[(a.inst_frame == f) & (a.obj_id == obj_id)][0]
        R = np.array([float(v) for v in r["R"].split()]).reshape(3, 3)
        t = np.array([float(v) for v in r["t"].split()]) / 1000.0
        V = test.load_object_mesh(obj_id)[0]
        # The oracle's pose is the ground truth's to a fraction of the diameter: the row points at its own image.
        assert add(R, t, T_gt[:3, :3], T_gt[:3, 3], V) < 0.1 * test.objects[obj_id]["diameter_m"]
        assert float(r["time"]) > 0
    assert moved > 0  # im_ids are not frame ranks here, so this checks the mapping


def test_paper_layout_with_all_groups_and_the_symmetric_eggbox(lm, tmp_path):
    from trainer.config import load_config
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    r = evaluate(lm, load_config("tiny").data, [1, 2, 8, 10, 12, 13], tmp_path / "all", method_name="gt_matches",
                 progress=False, settings=EvalSettings(k_support=4, max_queries_per_object=2, baselines=()))
    md = (tmp_path / "all" / "results.md").read_text()
    assert r["symmetric"] == [10]  # eggbox (and glue, absent here): the paper's bold objects
    assert "| group | object | gt_matches ADD(S)-0.1d | paper ADD(S)-0.1d |" in md
    assert "| 0 | 1 ape | " in md and " | 70.5 |" in md  # tab:lm_details: ape 70.5
    assert "| 1 | **10 eggbox** | " in md and " | 100.0 |" in md
    assert "**mean of the groups**" in md and "Table 3" in md
    assert all(rec["symmetric"] == (rec["obj_id"] == 10) for rec in r["records"]["gt_matches"])
    summary = json.loads((tmp_path / "all" / "summary.json").read_text())
    assert summary["paper"]["objects"]["10"]["add_s_01d"] == 100.0
    assert summary["symmetric"]["obj_ids"] == [10]


def test_max_queries_is_a_seeded_sample_over_all_of_an_objects_queries(lm, tmp_path, targets):
    from trainer.config import load_config
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    first3 = sorted(t[1] for t in targets if t[2] == 1)[:3]
    picked = []
    for seed in (0, 1, 0):
        r = evaluate(lm, load_config("tiny").data, [1], tmp_path / f"s{seed}", method_name="gt_matches",
                     progress=False, settings=EvalSettings(k_support=4, max_queries_per_object=3, baselines=(),
                                                           seed=seed))
        ims = sorted(p["im_id"] for p in r["predictions"])
        assert len(ims) == 3 and all((1, i, 1) in targets for i in ims)
        picked.append(ims)
    assert picked[0] == picked[2]  # seeded
    assert picked[0] != first3 or picked[1] != first3  # drawn over all the queries, not the first three


def test_no_split_is_replaced_silently(lm, tmp_path, capsys):
    from trainer.cli import main
    from trainer.data.bop import BopFormatError, open_any

    with pytest.raises(BopFormatError, match="several splits"):
        open_any(lm)  # train and test: no silent choice
    base = ["eval", "--oracle", "--config", "tiny", "--out", str(tmp_path / "e"), "--quiet"]
    assert main([*base, "--data", str(lm), "--support-split", "train_pbr"]) == 2
    assert "no such split" in capsys.readouterr().err
    assert main([*base, "--data", str(lm), "--targets", "bop19", "--query-split", "train"]) == 2
    assert "lists images of the test split" in capsys.readouterr().err
    assert main([*base, "--data", str(lm), "--targets", "all", "--k", "4", "--max-queries", "1", "--baselines", "",
                 *_sets(['split.preset="linemod"', "split.test_group=0"])]) == 0
    assert "queries from split 'test' (the linemod protocol's query split): every annotated instance" in \
        capsys.readouterr().out  # what was asked for, and said
    no_train = tmp_path / "lm"
    shutil.copytree(lm, no_train)
    shutil.rmtree(no_train / "train")
    assert main([*base, "--data", str(no_train)]) == 1  # a dataset without the split it needs: invalid input
    err = capsys.readouterr().err
    assert "no 'train' or 'train_real' split" in err and "['test']" in err
    assert main(["fit", "--data", str(no_train), "--out", str(tmp_path / "f"), "--config", "tiny", "--device", "cpu",
                 "--quiet"]) == 1
    assert "no 'train' or 'train_real' split" in capsys.readouterr().err


def test_fit_init_on_bop_trains_only_on_the_training_groups(lm, pretrained, tmp_path, capsys):
    from trainer.checkpoint import load_checkpoint
    from trainer.cli import main
    from trainer.config import load_config
    from trainer.data.batch import EpisodeDataset
    from trainer.data.splits import Split
    from trainer.fit import FitError, check_training_objects, open_datasets

    out = tmp_path / "ft"
    argv = ["fit", "--data", str(lm), "--out", str(out), "--init", str(pretrained), "--config", "tiny", "--device",
            "cpu", "--quiet", "--epochs", "1",
            *_sets([*FAST, "train.batch_size=8", 'split.preset="linemod"', "split.test_group=0"])]
    assert main(argv) == 0
    err = capsys.readouterr().err
    # Validation: a seeded quarter of the training groups' 'train' images, held out (never trained on); the test
    # group's images are never read by fit.
    assert "split 'train'" in err and "17 training episodes" in err and "9 validation episodes" in err
    assert "5 epochs = 10 steps" in err
    assert json.loads((out / "split.json").read_text()) == {
        "train_obj_ids": [8, 10, 12, 13], "val_obj_ids": [8, 10, 12, 13], "test_obj_ids": [1, 2],
        "val_images": {"fraction": 0.25, "seed": 0}}
    ck = load_checkpoint(out / "last.pt")
    # --epochs 1: 17 episodes of the training groups in batches of 8 = 2 steps, the schedule's end too.
    assert ck["data_split"] == "train" and ck["step"] == 2 and ck["config"]["optim"]["max_steps"] == 2
    cfg = load_config("tiny", ['split.preset="linemod"', "split.test_group=0"])
    train, val, split = open_datasets(lm, cfg, "train")
    from trainer.data.splits import val_image_mask

    for ds, held in ((train, False), (val, True)):
        b = ds.builder
        assert b.split == "train"  # never the test split that eval queries
        assert set(b.index.obj_id[b.query_rows].tolist()) <= {8, 10, 12, 13}
        assert (val_image_mask(b.index.shard[b.query_rows], b.index.frame[b.query_rows], split.val_images)
                == held).all()
        sup = np.concatenate(list(b.support_rows.values()))
        assert not val_image_mask(b.index.shard[sup], b.index.frame[sup], split.val_images).any()
    assert train.textures is None  # BOP has no UV pass: no texture blending
    leaky = EpisodeDataset(lm, cfg.data, [1, 8], augment=False, split="train")
    with pytest.raises(FitError, match=r"object\(s\) \[1\]"):
        check_training_objects(leaky, Split((8, 10, 12, 13), (1, 2)))
    check_training_objects(train, split)


def test_predict_uses_the_support_views_size_not_the_cad_model(lm, pretrained, tmp_path, capsys, pose_found):
    """FS6D's setting gives predict no CAD model: the object's size is the support views' (the diameter of their
    merged points), never models_info.json's, and pose.json says so."""
    from trainer.cli import main
    from trainer.data.support import support_size

    out = tmp_path / "pred"
    im = 3  # a test image of object 1 (scene 1)
    assert main(["predict", "--checkpoint", str(pretrained), "--from-dataset", str(lm), "--object", "1",
                 "--query-ref", f"1:{im}", "--k", "4", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    pose = json.loads((out / "pose.json").read_text())
    dia = json.loads((lm / "models" / "models_info.json").read_text())["1"]["diameter"] / 1000.0
    assert pose["diameter_m"] == pose["diameter_estimate_m"] != pytest.approx(dia, rel=1e-6)
    assert "support views" in pose["diameter_source"] and "support views" in said
    assert 0.5 * dia < pose["diameter_m"] <= dia * 1.001  # the visible surface spans most of the object
    assert support_size(np.zeros((0, 3))) > 0


def test_symmetric_set_choice(lm):
    from trainer.data.bop import BopDataset
    from trainer.eval.settings import EvalError
    from trainer.eval.sources import _symmetric_ids

    ds = BopDataset(lm, "test")
    assert _symmetric_ids(ds, [1, 10], "auto", "linemod")[0] == {10}  # the paper's set for LineMOD
    assert _symmetric_ids(ds, [1, 10], "models_info", "linemod")[0] == set()  # the fixture's models_info has none
    assert _symmetric_ids(ds, [1, 10], "auto", None)[0] == set()  # other datasets: models_info
    with pytest.raises(EvalError, match="only for the paper's datasets"):
        _symmetric_ids(ds, [1, 10], "paper", None)


def test_ycbv_table_mirrors_table_2_with_the_papers_numbers():
    from trainer.eval.metrics import per_object_table
    from trainer.eval.report import _paper_table_md

    recs = [{"obj_id": o, "add": 0.03, "adds": 0.01, "diameter": 0.2, "symmetric": o == 13} for o in range(8, 15)]
    tables = {"fs6d_dpm": per_object_table(recs), "tp_ub": per_object_table(recs)}
    names = {13: "024_bowl", 8: "009_gelatin_box"}
    md, shown = _paper_table_md("ycbv", tables, names, "fs6d_dpm")
    assert md.splitlines()[0] == ("| group | object | fs6d_dpm ADD-S AUC | paper ADD-S AUC | fs6d_dpm ADD AUC | "
                                  "paper ADD AUC | tp_ub ADD-S AUC | tp_ub ADD AUC |")
    bowl = next(ln for ln in md.splitlines() if "024_bowl" in ln)
    assert bowl.startswith("| 1 | **13 024_bowl** |") and "| 74.7 |" in bowl and "| 0.9 |" in bowl
    group = next(ln for ln in md.splitlines() if "**mean**" in ln)
    paper_mean = np.mean([98.3, 87.6, 94.0, 91.1, 89.4, 74.7, 86.5])  # Table 2, group 1's ADD-S AUC values
    assert shown["groups"]["1"]["complete"] and f"| {paper_mean:.1f} |" in group
