"""The method sees what FS6D's setting gives it: the k support views (RGB-D, mask, pose) and the query crop.

* No CAD model: changing every object's ``diameter_m`` and mesh file in a copy of the dataset changes no
  prediction of the method in ``trainer eval`` (the metrics, which read the CAD model, may change), nor any
  training episode's scale.
* No query ground truth: corrupting the query's pose, its mask (pixels outside the object, outside the box) and its
  ground-truth matches changes no prediction either.
"""

import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from generator.testing import make_fake_dataset

    d = tmp_path_factory.mktemp("nocad")
    return make_fake_dataset(d / "ds", shards=2, width=64, height=48, num_objects=4, scenes_per_shard=3,
                             views_per_scene=4, seed=3)


def _other_cad(src, dst):
    """A copy of ``src`` whose every object has another CAD model: the mesh scaled 1.7x about its centre, its
    ``diameter_m`` and box scaled alike, dataset.json's file list and self checksum updated (a consistent dataset)."""
    from generator.testing import edit_dataset_info

    shutil.copytree(src, dst)
    edit_dataset_info(dst, lambda info: _scale_cad(dst, info))
    return dst


def _scale_cad(dst, info):
    from generator.core.meshio import load_obj
    from generator.formats.files import sha256_file

    for o in info["objects"]:
        V, F, _ = load_obj(dst / o["mesh"])
        V = V * 1.7
        lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in V] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
        (dst / o["mesh"]).write_text("\n".join(lines) + "\n")
        o["diameter_m"] = 1.7 * o["diameter_m"]
        o["bbox_min"] = [1.7 * v for v in o["bbox_min"]]
        o["bbox_max"] = [1.7 * v for v in o["bbox_max"]]
    for f in info.get("files", []):
        p = dst / f["path"]
        if p.exists():
            f["size"] = p.stat().st_size
            f["sha256"] = sha256_file(p)



def _model(cfg):
    import torch

    from trainer.model.net import build_model

    torch.manual_seed(0)
    return build_model(cfg).eval()


def _poses(r):
    return [(p["obj_id"], p["scene_id"], p["im_id"], np.round(np.asarray(p["R"]), 12).tolist(),
             np.round(np.asarray(p["t"]), 12).tolist()) for p in r["predictions"]]


def test_predictions_do_not_depend_on_the_cad_model(dataset, tmp_path):
    from generator.shards import open_dataset
    from trainer.config import load_config
    from trainer.data.batch import EpisodeDataset
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings, ModelMatcher

    cfg = load_config("tiny", ["model.match_points=128"])
    other = _other_cad(dataset, tmp_path / "other")
    assert open_dataset(other).objects[1]["diameter_m"] == pytest.approx(1.7 * open_dataset(dataset).objects[1][
        "diameter_m"])
    model = _model(cfg)
    s = EvalSettings(k_support=4, max_queries_per_object=3, baselines=["tp_ub", "gt_matches"], select="fitness")
    a = evaluate(dataset, cfg.data, [1, 2, 3, 4], tmp_path / "a", matcher=ModelMatcher(model), settings=s,
                 progress=False)
    b = evaluate(other, cfg.data, [1, 2, 3, 4], tmp_path / "b", matcher=ModelMatcher(model), settings=s,
                 progress=False)
    assert len(a["predictions"]) >= 6
    assert _poses(a) == _poses(b)  # the method's poses: the same
    for k in a["sizes"]:  # the size the method used comes from the support views; the metrics' diameter from CAD
        assert a["sizes"][k]["support_size_m"] == b["sizes"][k]["support_size_m"]
        assert b["sizes"][k]["cad_diameter_m"] == pytest.approx(1.7 * a["sizes"][k]["cad_diameter_m"])
    assert a["records"]["fs6d_dpm"][0]["add"] != b["records"]["fs6d_dpm"][0]["add"]  # the metrics do read it
    # Training episodes are scaled the same way: by their support views, not by dataset.json.
    ea = EpisodeDataset(dataset, cfg.data, [1, 2, 3, 4], augment=False, seed=0)
    eb = EpisodeDataset(other, cfg.data, [1, 2, 3, 4], augment=False, seed=0)
    for i in range(3):
        x, y = ea.episode_np(i), eb.episode_np(i)
        assert x.diameter_m == y.diameter_m and x.corr_threshold_m == y.corr_threshold_m


def test_predictions_do_not_depend_on_the_query_ground_truth(dataset, tmp_path, monkeypatch):
    from trainer.config import load_config
    from trainer.data.episodes import EpisodeBuilder
    from trainer.eval import protocol
    from trainer.eval.protocol import evaluate
    from trainer.eval.settings import EvalSettings, ModelMatcher
    from trainer.geometry import correspondence

    cfg = load_config("tiny", ["model.match_points=128"])
    model = _model(cfg)
    s = EvalSettings(k_support=4, max_queries_per_object=3, baselines=[], select="fitness")
    a = evaluate(dataset, cfg.data, [1, 2, 3], tmp_path / "a", matcher=ModelMatcher(model), settings=s,
                 progress=False)
    orig = EpisodeBuilder.query_view
    rng = np.random.default_rng(7)

    def corrupted(self, row, r):
        q = orig(self, row, r)
        T = np.eye(4)
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, :3] *= np.sign(np.linalg.det(T[:3, :3]))
        T[:3, 3] = rng.normal(size=3)
        q.T_cam_obj = T  # another pose
        q.on_obj = rng.random(len(q.on_obj)) < 0.5  # a mask of random points, most outside the object
        q.mask = rng.random(q.mask.shape) < 0.5
        return q

    def random_matches(sup, q, thr, valid_supports=None, valid_query=None):
        k, n = sup.shape[:2]
        m = rng.integers(-1, len(q), size=(k, n))
        return m, rng.integers(-1, n, size=(k, len(q)))

    monkeypatch.setattr(EpisodeBuilder, "query_view", corrupted)
    monkeypatch.setattr(protocol, "mutual_nearest_matches_views", random_matches)
    monkeypatch.setattr(correspondence, "mutual_nearest_matches_views", random_matches)
    b = evaluate(dataset, cfg.data, [1, 2, 3], tmp_path / "b", matcher=ModelMatcher(model), settings=s,
                 progress=False)
    assert len(a["predictions"]) >= 6
    assert _poses(a) == _poses(b)


def test_support_size_is_the_merged_support_diameter():
    from trainer.data.support import SUPPORT_SIZE_FALLBACK_M, point_cloud_diameter, support_size

    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3))
    brute = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1).max())
    assert point_cloud_diameter(p) == pytest.approx(brute, rel=1e-12)
    flat = np.c_[rng.normal(size=(50, 2)), np.zeros(50)]  # qhull refuses a flat set: every pair compared
    assert point_cloud_diameter(flat) == pytest.approx(np.sqrt(((flat[:, None] - flat[None]) ** 2).sum(-1).max()))
    assert point_cloud_diameter(np.zeros((1, 3))) == 0.0
    assert support_size(np.zeros((1, 3))) == SUPPORT_SIZE_FALLBACK_M
    # a box's corners: its space diagonal
    c = np.array([[x, y, z] for x in (0, 0.1) for y in (0, 0.2) for z in (0, 0.3)])
    assert support_size(c) == pytest.approx(np.sqrt(0.1 ** 2 + 0.2 ** 2 + 0.3 ** 2))


def test_model_surface_points_are_area_weighted_and_seeded():
    from trainer.eval.solve import sample_surface

    # two triangles of areas 1 and 3 (unit squares' halves scaled): samples in proportion
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [10, 0, 0], [13, 0, 0], [10, 2, 0]], dtype=float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    p = sample_surface(V, F, 40000, np.random.default_rng(0))
    share = np.mean(p[:, 0] >= 10)
    assert share == pytest.approx(0.75, abs=0.01)
    assert np.all(p[:, 2] == 0)
    a = p[p[:, 0] < 10]  # inside the first triangle: x/1 + y/2 <= 1
    assert np.all(a[:, 0] + a[:, 1] / 2 <= 1 + 1e-12) and np.all(a >= -1e-12)
    assert np.array_equal(p, sample_surface(V, F, 40000, np.random.default_rng(0)))
    v = sample_surface(V, np.zeros((0, 3), dtype=int), 5, np.random.default_rng(0))  # no faces: vertices
    assert all(any(np.array_equal(x, y) for y in V) for x in v)


def test_support_size_ignores_points_no_other_view_confirms():
    """A sensor's edge pixels put a few points of a view far off the surface: the size leaves them out (points no
    other view confirms at 8+ views; statistical outliers with fewer), and stays the surface's diameter without them."""
    from types import SimpleNamespace

    from trainer.data.support import point_cloud_diameter, support_size

    rng = np.random.default_rng(1)

    def view(n=300, outliers=0):
        d = rng.normal(size=(n, 3))
        p = 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True)  # a sphere of diameter 0.1 m
        if outliers:
            p[:outliers] += np.array([0.0, 0.0, 0.12])  # background depth 12 cm behind
        return SimpleNamespace(points_obj=p, valid=np.ones(n, bool))

    for k in (16, 4):
        clean = [view() for _ in range(k)]
        noisy = [view(outliers=4 if i == 3 else 0) for i in range(k)]
        assert support_size(clean) == pytest.approx(0.1, rel=0.02)
        raw = point_cloud_diameter(np.concatenate([v.points_obj for v in noisy]))
        assert raw > 0.15 and support_size(noisy) == pytest.approx(0.1, rel=0.03)
