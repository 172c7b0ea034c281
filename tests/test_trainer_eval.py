"""The evaluation protocol end to end on fake shards with the ground-truth oracle and the baselines."""

import csv
import json

import numpy as np
import pytest

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from generator.testing import make_fake_dataset
    from trainer.config import load_config
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    d = tmp_path_factory.mktemp("eval")
    root = make_fake_dataset(d / "ds", shards=3, num_objects=3, width=96, height=72, scenes_per_shard=3,
                             views_per_scene=4)
    cfg = load_config("tiny")
    r = evaluate(root, cfg.data, [1, 2, 3], d / "out", method_name="gt_matches", progress=False,
                 settings=EvalSettings(k_support=4, max_queries_per_object=4, baselines=("tp_ub",)))
    return root, d / "out", r


def test_outputs_written(evaluated):
    _, out, r = evaluated
    for name in ("results.md", "results.csv", "results.json", "predictions_bop.csv", "accuracy_threshold.png"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "results.md").read_text()
    assert "| object |" in md and "**mean**" in md and "Timing per query" in md
    assert set(r["tables"]) == {"gt_matches", "tp_ub"}


def test_oracle_matches_give_accurate_poses_and_tp_ub_is_weaker(evaluated):
    _, _, r = evaluated
    gt = r["tables"]["gt_matches"][-1]
    tp = r["tables"]["tp_ub"][-1]
    assert gt["obj_id"] == "mean" and gt["adds_auc"] > 85.0  # solver on true correspondences: near-exact poses
    assert tp["adds_auc"] < gt["adds_auc"]  # a template's rotation is only approximately the query's


def test_bop_csv_format_and_units(evaluated):
    root, out, r = evaluated
    from generator.formats.shards import open_dataset

    ds = open_dataset(root)
    rows = list(csv.DictReader(open(out / "predictions_bop.csv")))
    assert rows and list(rows[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    for row, p in zip(rows, r["predictions"], strict=True):
        R = np.array([float(v) for v in row["R"].split()]).reshape(3, 3)  # row-major
        t = np.array([float(v) for v in row["t"].split()])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(t, 1000.0 * p["t"], atol=1e-3)  # millimetres
        # scene_id/im_id address the query frame, which holds the object.
        ann = ds.frame_annotation(int(row["scene_id"]), int(row["im_id"]))
        assert int(row["obj_id"]) in {i.obj_id for i in ann.instances}
        assert float(row["time"]) > 0


def test_bop_time_is_the_whole_per_image_time(evaluated):
    _, out, r = evaluated
    rows = list(csv.DictReader(open(out / "predictions_bop.csv")))
    per_image = {}
    for p in r["predictions"]:
        key = (p["scene_id"], p["im_id"])
        per_image[key] = per_image.get(key, 0.0) + p["time_instance"]
    assert any(sum(1 for p in r["predictions"] if (p["scene_id"], p["im_id"]) == k) > 1 for k in per_image)
    for row in rows:  # every row of an image carries the image's total, as BOP defines `time`
        assert float(row["time"]) == pytest.approx(per_image[(int(row["scene_id"]), int(row["im_id"]))], abs=2e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["splits"]["kind"] == "shards" and summary["splits"]["rule"] == "disjoint-scenes"


def test_no_refinement_in_compared_rows_icp_reported_apart(evaluated, tmp_path, monkeypatch):
    import sys
    import types

    import trainer.eval.baselines as tb
    from trainer.config import load_config
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    root, _, _ = evaluated
    calls = []

    def spy(src, dst, **kw):
        calls.append(kw)
        return tb.RegistrationResult(R=np.eye(3), t=dst.mean(0), fitness=1.0, inlier_rmse=0.0)

    monkeypatch.setattr(tb, "fpfh_ransac_registration", spy)
    monkeypatch.setitem(sys.modules, "open3d", sys.modules.get("open3d") or types.ModuleType("open3d"))
    cfg = load_config("tiny")
    kw = dict(method_name="gt_matches", progress=False)
    plain = evaluate(root, cfg.data, [1], tmp_path / "a", **kw,
                     settings=EvalSettings(k_support=4, max_queries_per_object=2, baselines=("fpfh",)))
    icp = evaluate(root, cfg.data, [1], tmp_path / "b", **kw,
                   settings=EvalSettings(k_support=4, max_queries_per_object=2, baselines=("fpfh",), icp=True))
    assert calls and all(c["icp"] is False for c in calls)  # the FPFH baseline never refines
    assert set(plain["tables"]) == {"gt_matches", "fpfh"} and set(icp["tables"]) == {"gt_matches", "gt_matches+icp",
                                                                                      "fpfh"}
    assert icp["tables"]["gt_matches"] == plain["tables"]["gt_matches"]  # --icp leaves the compared row alone
    assert (tmp_path / "b" / "predictions_bop_icp.csv").exists()
    md = (tmp_path / "b" / "results.md").read_text()
    assert "gt_matches+icp: the same poses refined by ICP, reported apart" in md


def _poses(r, method):
    return np.stack([np.r_[np.ravel(p["R"]), p["t"]] for p in r["predictions"] if p["method"] == method]), \
        [(rec["obj_id"], rec["scene_id"], rec["im_id"]) for rec in r["records"][method]]


def test_cached_supports_and_batched_queries_give_the_same_poses(evaluated, tmp_path):
    """Issue 16: the support views' backbone features are computed once per object and queries go through the
    network and the solver in batches, the oracle in the same solver call; the poses are those of the uncached,
    one-query-at-a-time run with the same seed."""
    import dataclasses

    import torch

    from trainer.config import load_config
    from trainer.eval.protocol import ModelMatcher, evaluate
    from trainer.eval.settings import EvalSettings
    from trainer.model.net import build_model

    root, _, _ = evaluated
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, match_threshold=0.0))
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    runs = {}
    for cache, bs in ((False, 1), (True, 1), (True, 3)):
        s = EvalSettings(k_support=4, max_queries_per_object=3, baselines=("gt_matches",), batch_size=bs)
        runs[cache, bs] = evaluate(root, cfg.data, [1, 2], tmp_path / f"{cache}-{bs}", progress=False, settings=s,
                                   matcher=ModelMatcher(model, cache_supports=cache))
    ref, ref_ids = _poses(runs[False, 1], "fs6d_dpm")
    assert len(ref) == 6
    for key in ((True, 1), (True, 3)):
        got, ids = _poses(runs[key], "fs6d_dpm")
        assert ids == ref_ids
        np.testing.assert_allclose(got, ref, atol=1e-6, err_msg=str(key))
        assert runs[key]["tables"]["gt_matches"] == runs[False, 1]["tables"]["gt_matches"]
    summary = json.loads((tmp_path / "True-3" / "summary.json").read_text())
    full = json.loads((tmp_path / "True-3" / "results.json").read_text())
    assert summary["support_prepare_ms_per_object"] > 0 and full["settings"]["batch_size"] == 3
    from trainer.eval.protocol import EvalError

    with pytest.raises(EvalError, match="--batch-size"):
        evaluate(root, cfg.data, [1], tmp_path / "bad", progress=False, settings=EvalSettings(batch_size=0))


def test_pooled_views_solve_one_set_per_query(evaluated, tmp_path):
    """``views="pooled"``: the k views' matches are one correspondence set (every support point is in the object
    frame), so the oracle's pooled poses are as accurate as the per-view ones and no view is named; an unknown
    rule is refused."""
    from trainer.config import load_config
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    root, _, per_view = evaluated
    cfg = load_config("tiny")
    s = EvalSettings(k_support=4, max_queries_per_object=4, baselines=(), views="pooled")
    r = evaluate(root, cfg.data, [1, 2, 3], tmp_path / "pooled", method_name="gt_matches", progress=False, settings=s)
    pooled = r["tables"]["gt_matches"][-1]
    assert pooled["adds_auc"] > 85.0
    assert abs(pooled["adds_auc"] - per_view["tables"]["gt_matches"][-1]["adds_auc"]) < 5.0
    assert json.loads((tmp_path / "pooled" / "results.json").read_text())["settings"]["views"] == "pooled"
    with pytest.raises(ValueError, match="views must be"):  # EvalError: the CLI prints it as an error line
        evaluate(root, cfg.data, [1], tmp_path / "bad", method_name="gt_matches", progress=False,
                 settings=EvalSettings(k_support=4, max_queries_per_object=1, baselines=(), views="all"))
    with pytest.raises(ValueError, match="--ransac-iters must be >= 1"):
        evaluate(root, cfg.data, [1], tmp_path / "bad", method_name="gt_matches", progress=False,
                 settings=EvalSettings(ransac_iters=0))
