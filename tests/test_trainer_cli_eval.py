"""``python -m trainer eval`` and ``predict`` end to end with a tiny checkpoint of ``trainer fit``."""

import csv
import json

import numpy as np
import pytest

pytestmark = pytest.mark.torch

FAST = ["optim.max_steps=2", "optim.warmup_steps=1", "train.eval_every=2", "train.eval_episodes=2",
        "train.log_every=1", "train.ckpt_every=2", "train.eval_at_start=false", "model.match_points=128"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from generator.testing import make_fake_dataset
    from trainer.cli import main

    d = tmp_path_factory.mktemp("cli-eval")
    root = make_fake_dataset(d / "ds", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=3,
                             views_per_scene=4, seed=1)
    argv = ["fit", "--data", str(root), "--out", str(d / "run"), "--config", "tiny", "--device", "cpu",
            "--quiet"] + [a for o in FAST for a in ("--set", o)]
    assert main(argv) == 0
    return root, d


def test_eval_cli_writes_tables_curves_and_bop_csv(run, capsys):
    from trainer.cli import main

    root, d = run
    rc = main(["eval", "--data", str(root), "--checkpoint", str(d / "run" / "best.pt"), "--out", str(d / "eval"),
               "--k", "4", "--max-queries", "2", "--baselines", "tp_ub,gt_matches", "--device", "cpu",
               "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "fs6d_dpm ADD-S" in out and "tp_ub ADD-S" in out  # one table, methods side by side
    res = json.loads((d / "eval" / "results.json").read_text())
    assert {"fs6d_dpm", "tp_ub", "gt_matches"} <= set(res["tables"])
    assert res["timing_ms"]["network_s"]["mean"] > 0 and res["timing_ms"]["pose_s"]["mean"] > 0
    split = json.loads((d / "run" / "split.json").read_text())
    assert set(res["objects"]) <= set(split["test_obj_ids"])  # only held-out objects
    rows = list(csv.DictReader(open(d / "eval" / "predictions_bop.csv")))
    assert rows and all(len(r["R"].split()) == 9 and len(r["t"].split()) == 3 for r in rows)
    assert (d / "eval" / "accuracy_threshold.png").stat().st_size > 0


def test_eval_all_objects(run):
    from trainer.cli import main

    root, d = run
    assert main(["eval", "--data", str(root), "--checkpoint", str(d / "run" / "best.pt"), "--out",
                 str(d / "eval-all"), "--objects", "all", "--k", "4", "--max-queries", "1", "--baselines", "",
                 "--device", "cpu", "--quiet"]) == 0
    res = json.loads((d / "eval-all" / "results.json").read_text())
    assert len(res["objects"]) > len(json.loads((d / "run" / "split.json").read_text())["test_obj_ids"])


def test_predict_cli_from_dataset_and_from_files(run, capsys, pose_found):
    from generator.formats.shards import open_dataset
    from trainer.cli import main
    from trainer.config import load_config
    from trainer.data.episodes import EpisodeBuilder
    from trainer.eval.predict import views_from_dataset

    root, d = run
    b = EpisodeBuilder(root, load_config("tiny").data, [1], augment=False)
    q = int(b.query_rows[0])
    ref = f"{int(b.index.shard[q])}:{int(b.index.frame[q])}"
    ckpt = str(d / "run" / "best.pt")
    assert main(["predict", "--checkpoint", ckpt, "--from-dataset", str(root), "--object", "1", "--query-ref", ref,
                 "--k", "4", "--out", str(d / "pred")]) == 0
    pose = json.loads((d / "pred" / "pose.json").read_text())
    T = np.array(pose["T_cam_obj"])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert "error_rotation_deg" in pose and (d / "pred" / "overlay.png").stat().st_size > 0
    # The same views as .npz files: the documented file interface.
    sup, query, _ = views_from_dataset(root, 1, tuple(int(v) for v in ref.split(":")), 4, load_config("tiny").data)
    files = []
    for i, s in enumerate(sup):
        files.append(d / f"s{i}.npz")
        np.savez(files[-1], **s)
    ys, xs = np.nonzero(query.pop("mask"))
    np.savez(d / "q.npz", **query, box=np.array([xs.min(), ys.min(), xs.ptp() + 1, ys.ptp() + 1]))
    assert main(["predict", "--checkpoint", ckpt, "--support", *map(str, files), "--query", str(d / "q.npz"),
                 "--out", str(d / "pred2")]) == 0
    assert (d / "pred2" / "pose.json").exists()
    bad = d / "bad.npz"
    np.savez(bad, rgb=np.zeros((4, 4, 3), np.uint8))
    assert main(["predict", "--checkpoint", ckpt, "--support", str(bad), "--query", str(d / "q.npz"),
                 "--out", str(d / "pred3")]) == 2
    assert "missing" in capsys.readouterr().err
    del open_dataset


def test_eval_overrides_reach_the_model_that_applies_match_threshold(run):
    """``--set model.match_threshold=...`` is the model's own config after loading (one route: the model applies
    it in ``predict``); an override that changes the network's shape is a clear config error."""
    import torch

    from trainer.checkpoint import load_model
    from trainer.config import ConfigError
    from trainer.eval.cli import resolve_eval_config

    _, d = run
    ckpt = d / "run" / "best.pt"
    base, _, _ = load_model(ckpt)
    model, cfg = resolve_eval_config(ckpt, ["model.match_threshold=1.0"])
    assert model.cfg.match_threshold == 1.0 == cfg.model.match_threshold != base.cfg.match_threshold
    for (n, a), (_, b) in zip(base.state_dict().items(), model.state_dict().items(), strict=True):
        assert torch.equal(a, b), n
    with pytest.raises(ConfigError, match="weights do not fit"):
        resolve_eval_config(ckpt, ["model.feat_dim=32", "model.num_heads=4"])


def test_predict_chooses_a_query_when_none_is_given(run, capsys, pose_found):
    """``predict --from-dataset`` alone works on any dataset (the README's command cannot know which objects a
    render holds): it picks the best-visible query of a held-out object that has support views, says which, and
    the choice is one the explicit form accepts; a named object that has no usable query is a clear error."""
    from trainer.cli import main

    root, d = run
    ckpt = str(d / "run" / "best.pt")
    capsys.readouterr()
    assert main(["predict", "--checkpoint", ckpt, "--from-dataset", str(root), "--k", "4",
                 "--out", str(d / "pred-auto")]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("predict: object "))
    obj, ref = line.split()[2].rstrip(","), line.split()[4].rstrip(":")
    assert "among the checkpoint's novel (held-out) objects" in line  # predicting a training object shows little
    assert (d / "pred-auto" / "pose.json").exists()
    assert main(["predict", "--checkpoint", ckpt, "--from-dataset", str(root), "--object", obj, "--query-ref", ref,
                 "--k", "4", "--out", str(d / "pred-explicit")]) == 0
    a = json.loads((d / "pred-auto" / "pose.json").read_text())
    b = json.loads((d / "pred-explicit" / "pose.json").read_text())
    assert a["T_cam_obj"] == b["T_cam_obj"]
    assert main(["predict", "--checkpoint", ckpt, "--from-dataset", str(root), "--object", "999",
                 "--out", str(d / "pred-none")]) == 2
    assert "no query of object 999" in capsys.readouterr().err


def test_eval_and_predict_checkpoint_errors(run, capsys, tmp_path):
    """Both commands load a checkpoint the same way (``trainer.eval.cli.checkpoint_and_config``): a missing file and
    a ``--set`` the config rejects are one-line errors, exit 2."""
    from trainer.cli import main

    root, d = run
    ckpt, missing = str(d / "run" / "best.pt"), str(tmp_path / "nope.pt")
    for cmd, extra in (("eval", ["--data", str(root)]), ("predict", ["--from-dataset", str(root)])):
        capsys.readouterr()
        assert main([cmd, "--checkpoint", missing, "--out", str(tmp_path / cmd), *extra]) == 1
        err = capsys.readouterr().err
        assert f"error: --checkpoint {missing}: no such file" in err
        assert ("or pass --oracle" in err) == (cmd == "eval")
        assert main([cmd, "--checkpoint", ckpt, "--out", str(tmp_path / cmd), "--set", "model.bogus=1", *extra]) == 2
        err = capsys.readouterr().err
        assert "error: config: " in err and "bogus" in err


def test_match_precision_cli_applies_set_overrides(run, capsys, monkeypatch):
    """``python -m trainer.eval.match_precision --set``: the model is rebuilt from the overridden config (here more
    Sinkhorn iterations) and the report is printed; a bad override is a clear error, exit 2."""
    import trainer.eval.match_precision as mp

    root, d = run
    seen = []
    real = mp.match_precision
    monkeypatch.setattr(mp, "match_precision", lambda model, *a, **k: (seen.append(model.cfg), real(model, *a, **k))[1])
    base = ["--data", str(root), "--checkpoint", str(d / "run" / "last.pt"), "--episodes", "3"]
    assert mp.main(base) == 0
    assert mp.main(base + ["--set", "model.sinkhorn_iters=40"]) == 0
    assert [c.sinkhorn_iters for c in seen] == [10, 40]  # the tiny preset's 10, then the override
    out = capsys.readouterr().out
    assert out.count("| all |") == 2 and out.count("| top 100 %") == 2
    assert mp.main(base + ["--set", "model.no_such_key=1"]) == 2
    assert "config" in capsys.readouterr().err


def test_match_precision_query_on_object_leaves_the_background_out(run, monkeypatch):
    """``--query-on-object``: the model sees the query with its off-object points as padding (ground-truth
    segmentation), every other point as before; without it, the relaxed box's points, their on-object share reported."""
    import torch

    import trainer.eval.match_precision as mp
    from trainer.eval.cli import checkpoint_and_config
    from trainer.fit_data import open_datasets

    root, d = run
    model, cfg = checkpoint_and_config(d / "run" / "last.pt", [])
    _, held_out, _ = open_datasets(root, cfg)
    seen = []
    real_forward = type(model).forward
    monkeypatch.setattr(type(model), "forward", lambda self, b, *a: (seen.append(b), real_forward(self, b, *a))[1])
    box = mp.match_precision(model, held_out, {}, episodes=2)
    seg = mp.match_precision(model, held_out, {}, episodes=2, query_on_object=True)
    (b0, b1), (s0, s1) = seen[:2], seen[2:]
    for b, sb in ((b0, s0), (b1, s1)):
        assert torch.equal(sb.query_points, b.query_points) and torch.equal(sb.support_valid, b.support_valid)
        assert torch.equal(sb.query_valid, b.query_valid & b.query_on_obj)
        assert bool((b.query_valid & ~b.query_on_obj).any())  # the box has background points: the test means something
    frac = np.mean([float((b.query_valid & b.query_on_obj).sum() / b.query_valid.sum()) for b in (b0, b1)])
    assert box["query_on_object"] == pytest.approx(frac) and seg["query_on_object"] == pytest.approx(frac)


def test_sweep_on_validation_objects_then_tuned_test_eval(run, capsys):
    """Choices on validation objects only: ``--objects val --sweep`` evaluates the validation objects (never a test
    object), tries the method's eval options and every FPFH voxel, writes tuned.json; ``--tuned`` applies the winners
    to the test objects; ``--sweep`` on the test objects is refused; flags are aliases of eval keys."""
    from trainer.cli import main
    from trainer.eval.cli import METHOD_GRID

    root, d = run
    ckpt = str(d / "run" / "best.pt")
    split = json.loads((d / "run" / "split.json").read_text())
    assert split["val_obj_ids"] and not set(split["val_obj_ids"]) & set(split["test_obj_ids"])
    common = ["--data", str(root), "--checkpoint", ckpt, "--k", "4", "--max-queries", "2", "--device", "cpu",
              "--quiet"]
    pytest.importorskip("open3d")
    assert main(["eval", *common, "--objects", "val", "--sweep", "--out", str(d / "val"),
                 "--set", "eval.fpfh_sweep=[10, 20]"]) == 0
    out = capsys.readouterr().out
    assert "the validation objects" in out and "# Validation sweep" in out
    res = json.loads((d / "val" / "results.json").read_text())
    assert set(res["objects"]) <= set(split["val_obj_ids"])
    assert {"fpfh@size/10", "fpfh@size/20", "fpfh_crop@size/10", "fpfh_crop@size/20"} <= set(res["tables"])
    tuned = json.loads((d / "val" / "tuned.json").read_text())
    assert tuned["val_obj_ids"] == split["val_obj_ids"]
    keys = {o.split("=")[0] for o in tuned["overrides"]}
    assert keys == {"eval.fpfh_voxel_div", "eval.fpfh_crop_voxel_div", "eval.views", "eval.select",
                    "model.match_threshold"}
    assert len(list((d / "val" / "sweep").iterdir())) == 2 * len(METHOD_GRID)  # threshold 0 and the model's own
    assert main(["eval", *common, "--tuned", str(d / "val"), "--out", str(d / "test")]) == 0
    out = capsys.readouterr().out
    assert "settings tuned on the validation objects" in out and "the test objects" in out
    res = json.loads((d / "test" / "results.json").read_text())
    assert set(res["objects"]) <= set(split["test_obj_ids"])
    for o in tuned["overrides"]:
        k, v = o.split("=")
        if k.startswith("eval."):
            assert json.dumps(res["settings"][k[5:]]) == v or float(res["settings"][k[5:]]) == float(v)
    assert {"fpfh", "fpfh_crop"} <= set(res["tables"]) and (d / "test" / "model_points.npz").exists()
    assert main(["eval", *common, "--sweep", "--out", str(d / "bad")]) == 2
    assert "--objects val" in capsys.readouterr().err
    assert main(["eval", *common, "--k", "0", "--out", str(d / "bad")]) == 2
    assert "eval.k_support" in capsys.readouterr().err
