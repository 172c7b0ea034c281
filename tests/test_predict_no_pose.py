"""``trainer predict`` when RANSAC finds no pose: exit 1, one ``error: no pose found: ...`` line, nothing written
(the solver's identity fallback is not a prediction)."""

import numpy as np
import pytest

pytestmark = pytest.mark.torch


def test_predict_without_a_valid_pose_exits_1_and_writes_nothing(tmp_path, monkeypatch, capsys):
    import trainer.eval.cli as eval_cli
    import trainer.eval.solve as solve
    from generator.testing import make_fake_dataset
    from trainer.cli import main
    from trainer.config import load_config
    from trainer.model.net import build_model

    root = make_fake_dataset(tmp_path / "ds", shards=1, width=64, height=48, num_objects=3, scenes_per_shard=3,
                             views_per_scene=3, seed=1)
    cfg = load_config("tiny", ["model.match_points=64"])
    model = build_model(cfg).eval()  # untrained weights: the pose comes from the patched solver anyway
    monkeypatch.setattr(eval_cli, "checkpoint_and_config", lambda checkpoint, overrides, *a, **k: (model, cfg))
    calls = []

    def no_pose(batch, s2q, diameter, settings, gen, query_mask=None):
        calls.append(1)
        return np.eye(4), {"view": 0, "inliers": 0, "score": 0.0, "valid": False}

    monkeypatch.setattr(solve, "_solve", no_pose)
    out = tmp_path / "pred"
    rc = main(["predict", "--checkpoint", str(tmp_path / "unused.pt"), "--from-dataset", str(root), "--k", "2",
               "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert calls, "the patched solver was not reached"
    assert rc == 1
    assert len(err) == 1 and err[0].startswith("error: no pose found: "), err
    assert not (out / "pose.json").exists() and not (out / "overlay.png").exists()
