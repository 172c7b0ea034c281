"""The trainer reads BOP folders through the same code path as shards: episodes and evaluation on an export."""

import numpy as np
import pytest

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from generator.formats.bop_export import export_bop
    from generator.testing import make_fake_dataset

    d = tmp_path_factory.mktemp("bop")
    src = make_fake_dataset(d / "ds", shards=3, num_objects=3, width=96, height=72, scenes_per_shard=3,
                            views_per_scene=4)
    export_bop(src, d / "bop", progress=False)
    return src, d / "bop"


def test_episodes_from_bop_equal_episodes_from_shards(exported):
    from trainer.config import load_config
    from trainer.data.episodes import EpisodeBuilder

    src, bop = exported
    cfg = load_config("tiny").data
    a = EpisodeBuilder(src, cfg, [1, 2, 3], augment=False)
    b = EpisodeBuilder(bop, cfg, [1, 2, 3], augment=False)
    assert len(a) == len(b) > 0
    ea = a.build(0, np.random.default_rng(0))
    eb = b.build(0, np.random.default_rng(0))
    np.testing.assert_allclose(ea.query.points, eb.query.points, atol=1e-4)  # depth quantised to 0.1 mm
    np.testing.assert_allclose(ea.query.T_cam_obj, eb.query.T_cam_obj, atol=1e-9)
    np.testing.assert_array_equal(ea.query.mask, eb.query.mask)
    assert not eb.query.uv.any()  # BOP has no UV pass: zeros, no texture blending


def test_eval_on_bop_folder(exported, tmp_path):
    from trainer.config import load_config
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    _, bop = exported
    settings = EvalSettings(k_support=4, max_queries_per_object=3, baselines=())
    r = evaluate(bop, load_config("tiny").data, [1, 2, 3], tmp_path / "out", method_name="gt_matches",
                 progress=False, settings=settings)
    assert r["tables"]["gt_matches"][-1]["adds_auc"] > 80.0
    assert (tmp_path / "out" / "predictions_bop.csv").exists()
