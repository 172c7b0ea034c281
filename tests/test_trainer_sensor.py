"""Sensor depth in the trainer: ``data.depth_sensor`` feeds training episodes the simulated (or stored) sensor's
depth instead of the exact one, seeded like the rest of the episode; ``eval --depth sensor`` changes supports and
queries both; BOP folders keep their own depth."""

import numpy as np
import pytest

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from generator.testing import make_fake_dataset

    d = tmp_path_factory.mktemp("sensor")
    exact = make_fake_dataset(d / "exact", shards=1, width=96, height=72, num_objects=3, scenes_per_shard=3,
                              views_per_scene=3, seed=2)
    stored = make_fake_dataset(d / "stored", shards=1, width=96, height=72, num_objects=3, scenes_per_shard=3,
                               views_per_scene=3, seed=2, overrides=('sensor.model="kinect"',))
    return exact, stored


def _cfg(*extra):
    from trainer.config import load_config

    return load_config("tiny", list(extra))


def test_fit_episodes_see_sensor_depth(datasets):
    from trainer.data.batch import EpisodeDataset

    exact, _ = datasets
    ids = [1, 2, 3]
    a = EpisodeDataset(exact, _cfg().data, ids, augment=False, seed=0)
    b = EpisodeDataset(exact, _cfg("data.depth_sensor=kinect").data, ids, augment=False, seed=0)
    b2 = EpisodeDataset(exact, _cfg("data.depth_sensor=kinect").data, ids, augment=False, seed=0)
    differ = 0
    for i in range(min(4, len(a))):
        x, y, y2 = a.episode_np(i), b.episode_np(i), b2.episode_np(i)
        # the network's inputs: the query crop's depth and points, the supports' points
        assert np.array_equal(y.query.depth, y2.query.depth)  # seeded: the same episode twice
        on = (x.query.depth > 0) & (y.query.depth > 0)
        differ += int(not np.allclose(x.query.depth[on], y.query.depth[on]))
        assert not np.array_equal(x.supports[0].points_obj, y.supports[0].points_obj)
        # the stored exact depth is untouched by the simulation (the frame cache holds the exact images)
        fr = b.builder.read_images(int(b.builder.index.shard[0]), int(b.builder.index.frame[0]))
        assert np.array_equal(fr["depth"], a.builder.read_images(int(a.builder.index.shard[0]),
                                                                 int(a.builder.index.frame[0]))["depth"])
    assert differ >= 1


def test_stored_channel_and_eval_depth(datasets):
    from trainer.data.episodes import EpisodeBuilder
    from trainer.data.views import EpisodeError
    from trainer.eval.protocol import eval_depth
    from trainer.eval.settings import EvalSettings

    exact, stored = datasets
    assert eval_depth(exact, EvalSettings()) == "none"
    assert eval_depth(exact, EvalSettings(depth="sensor")) == "kinect"  # simulated online
    assert eval_depth(stored, EvalSettings(depth="sensor")) == "stored"  # the dataset's own channel
    data = _cfg().data
    with pytest.raises(EpisodeError, match="no depth_sensor image"):
        EpisodeBuilder(exact, data, [1, 2, 3], augment=False, depth="stored")
    e = EpisodeBuilder(stored, data, [1, 2, 3], augment=False, depth="none")
    s = EpisodeBuilder(stored, data, [1, 2, 3], augment=False, depth="stored")
    row = int(s.query_rows[0])
    rng = np.random.default_rng
    qe, qs = e.query_view(row, rng(0)), s.query_view(row, rng(0))
    se, ss = e.support_view(row, rng(0)), s.support_view(row, rng(0))
    img = s.read_images(int(s.index.shard[row]), int(s.index.frame[row]))
    assert not np.array_equal(img["depth"], img["depth_sensor"])
    assert not np.array_equal(qe.depth, qs.depth) and not np.array_equal(se.points_obj, ss.points_obj)


def test_eval_depth_sensor_changes_supports_and_queries(datasets, tmp_path):
    import torch

    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings, ModelMatcher
    from trainer.model.net import build_model

    exact, _ = datasets
    cfg = _cfg("model.match_points=64")
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    common = dict(k_support=3, max_queries_per_object=2, baselines=["gt_matches"])
    seen = []
    real = ModelMatcher.prepare

    def spy(self, batch):
        seen.append((batch.support_points.clone(), batch.query_points.clone()))
        return real(self, batch)

    ModelMatcher.prepare = spy
    try:
        a = evaluate(exact, cfg.data, [1, 2, 3], tmp_path / "a", matcher=ModelMatcher(model),
                     settings=EvalSettings(**common), progress=False)
        n = len(seen)
        b = evaluate(exact, cfg.data, [1, 2, 3], tmp_path / "b", matcher=ModelMatcher(model),
                     settings=EvalSettings(**common, depth="sensor"), progress=False)
    finally:
        ModelMatcher.prepare = real
    assert n and len(seen) == 2 * n
    for (sa, qa), (sb, qb) in zip(seen[:n], seen[n:], strict=True):
        assert not torch.equal(sa, sb) and not torch.equal(qa, qb)  # supports and queries both
    assert len(a["predictions"]) == len(b["predictions"])
    c = evaluate(exact, cfg.data, [1, 2, 3], tmp_path / "c", matcher=ModelMatcher(model),
                 settings=EvalSettings(**common, depth="sensor"), progress=False)
    assert [p["t"].tolist() for p in b["predictions"]] == [p["t"].tolist() for p in c["predictions"]]  # seeded


def test_a_query_without_object_points_fails_the_baselines_that_need_them(datasets, tmp_path, monkeypatch):
    """The crop's sampled points can miss the few object pixels a sensor left with depth: TP-UB and FPFH (on the
    ground-truth segmentation) then fail that query (infinite error), instead of stopping the evaluation."""
    from trainer.data.episodes import EpisodeBuilder
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings

    exact, _ = datasets
    orig = EpisodeBuilder.query_view

    def no_object(self, row, rng):
        q = orig(self, row, rng)
        q.on_obj = np.zeros_like(q.on_obj)
        return q

    monkeypatch.setattr(EpisodeBuilder, "query_view", no_object)
    base = ["tp_ub", "gt_matches"]
    try:
        import open3d  # noqa: F401

        base.append("fpfh")
    except ImportError:
        pass
    r = evaluate(exact, _cfg().data, [1, 2, 3], tmp_path / "e", settings=EvalSettings(
        k_support=3, max_queries_per_object=2, baselines=base), progress=False)
    assert r["records"]["tp_ub"] and all(np.isinf(x["adds"]) for x in r["records"]["tp_ub"])
    if "fpfh" in base:
        assert all(np.isinf(x["adds"]) for x in r["records"]["fpfh"])
