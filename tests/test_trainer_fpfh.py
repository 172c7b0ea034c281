"""FPFH point descriptors (``trainer.model.fpfh``) against geometry: invariance, what planes and spheres give, and the
model with them (``model.point_descriptors="fpfh"``) with and without the loader's neighbourhoods."""

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from generator.core.conventions import random_rotation  # noqa: E402
from generator.testing import make_fake_dataset  # noqa: E402
from trainer.config import load_config  # noqa: E402
from trainer.data.batch import EpisodeDataset, collate  # noqa: E402
from trainer.data.splits import make_split  # noqa: E402
from trainer.model.backbone import knn  # noqa: E402
from trainer.model.fpfh import FPFH_BINS, FPFH_DIM, fpfh  # noqa: E402
from trainer.model.net import build_model  # noqa: E402

pytestmark = pytest.mark.torch


def _sphere(n=300, r=0.1, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(1, n, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    return d * r, d  # points, outward normals


def _features(p, n, k=10, valid=None):
    valid = torch.ones(p.shape[:2], dtype=torch.bool) if valid is None else valid
    nbr = knn(p, p, k, valid)
    ok = valid.gather(1, nbr.flatten(1)).view(nbr.shape)
    return fpfh(p, n, nbr, ok), nbr, ok


def test_fpfh_is_invariant_to_rotation_translation_and_scale():
    p, n = _sphere()
    f, nbr, ok = _features(p, n)
    R = torch.as_tensor(random_rotation(np.random.default_rng(3)))
    moved = 2.5 * p @ R.T + torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64)
    f2 = fpfh(moved, n @ R.T, nbr, ok)
    assert f.shape == (1, 300, FPFH_DIM) and f.dtype == torch.float32
    assert torch.allclose(f, f2, atol=1e-5)
    blocks = f.view(1, 300, 3, FPFH_BINS).sum(-1)
    assert torch.allclose(blocks, torch.ones_like(blocks), atol=1e-5)  # each angle's histogram sums to 1


def test_planes_and_spheres_give_their_angles():
    # A plane: every neighbour's normal equals the point's and d is in the plane: alpha = phi = theta = 0, i.e. all
    # mass in the middle bin of each block (the bin centred on 0).
    g = torch.Generator().manual_seed(1)
    p = torch.cat([torch.rand(1, 200, 2, generator=g, dtype=torch.float64), torch.zeros(1, 200, 1,
                                                                                     dtype=torch.float64)], -1)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 200, 3)
    f, _, _ = _features(p, n)
    mid = FPFH_BINS // 2
    blocks = f.view(1, 200, 3, FPFH_BINS)
    assert torch.allclose(blocks[..., mid], torch.ones_like(blocks[..., mid]), atol=1e-4)
    # A sphere of outward normals: phi = u . d / |d| = -|d| / (2 r) < 0 for every pair: no mass above the middle.
    p, n = _sphere()
    phi = _features(p, n)[0].view(1, 300, 3, FPFH_BINS)[:, :, 1]
    assert phi[..., mid + 1:].sum() < 1e-6 and phi[..., :mid].sum(-1).min() > 0.3
    # Convex and flat surfaces are told apart.
    assert (blocks[:, :, 1] - phi.mean(1, keepdim=True)).abs().sum(-1).min() > 0.5


def test_points_without_normals_or_neighbours_get_zeros():
    p, n = _sphere(n=50)
    n = n.clone()
    n[0, :10] = 0.0
    f, _, _ = _features(p, n)
    assert (f[0, :10] == 0).all() and (f[0, 10:].sum(-1) > 0).all()
    valid = torch.zeros(1, 50, dtype=torch.bool)
    valid[0, 0] = True  # one valid point: no valid neighbour but itself (distance 0 is no pair)
    f, _, _ = _features(p, n.abs() + 1.0, k=4, valid=valid)
    assert (f[0, 0] == 0).all()
    assert math.isfinite(float(f.sum()))


def test_model_with_fpfh_inputs_uses_the_loader_neighbourhoods_or_its_own(tmp_path):
    cfg = load_config("tiny", ['model.point_descriptors="fpfh"', "data.estimate_normals=true"])
    root = make_fake_dataset(tmp_path / "fake", shards=2, width=64, height=48, num_objects=6, scenes_per_shard=2,
                             views_per_scene=4, seed=0)
    from generator.formats.shards import open_dataset
    from trainer.model.neighbours import NeighbourSpec

    split = make_split(open_dataset(root).objects.keys(), cfg.split)
    spec = NeighbourSpec.from_model_config(cfg.model)
    with_nb = EpisodeDataset(root, cfg.data, split.train_obj_ids, augment=False, seed=0, neighbours=spec)
    without = EpisodeDataset(root, cfg.data, split.train_obj_ids, augment=False, seed=0)
    a, b = collate([with_nb[0], with_nb[1]]), collate([without[0], without[1]])
    assert (a.query_normals.norm(dim=-1) > 0).float().mean() > 0.9  # estimated from the depth
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    assert model.backbone.pt_stem[0].in_features == 3 + 3 + 3 + FPFH_DIM
    seen = {}
    orig = model.backbone.neighbours

    def spy(*args):
        seen["nb"] = orig(*args)
        return seen["nb"]

    with torch.no_grad():
        model.backbone.neighbours = spy
        ref = model(b).log_assign  # no loader neighbourhoods: FPFH and the backbone on the model's own
        model.backbone.neighbours = orig
        B, k = b.support_points.shape[:2]
        own = {n: t.view(B, 1 + k, *t.shape[1:]) for n, t in seen["nb"].items()}
        got = model(dataclasses.replace(b, neighbours=own)).log_assign
        loader = model(a).log_assign  # the k-d tree's: the same up to neighbour ties and float rounding
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    assert torch.isfinite(loader).all() and (loader - ref).abs().max() < 0.05 * ref.abs().max()


def test_fpfh_at_a_coarser_scale_uses_the_nearest_valid_points_and_stays_invariant():
    """``model.fpfh_knn=[0, n]``: a second FPFH block over each point's n nearest valid points (brute force agrees,
    itself and padding excluded), 33 more inputs, the same under a rigid motion of the view."""
    from trainer.config import ConfigError
    from trainer.model.net import _nearest_valid

    g = torch.Generator().manual_seed(3)
    xyz = torch.randn(2, 40, 3, generator=g)
    valid = torch.rand(2, 40, generator=g) > 0.25
    nbr = _nearest_valid(xyz, valid, 6)
    for v in range(2):
        d = np.linalg.norm(xyz[v].numpy()[:, None] - xyz[v].numpy()[None], axis=-1)
        d[:, ~valid[v].numpy()] = np.inf
        np.fill_diagonal(d, np.inf)
        want = np.sort(d, axis=1)[:, :6]
        got = np.take_along_axis(d, nbr[v].numpy(), axis=1)
        np.testing.assert_allclose(np.sort(got, axis=1), want, rtol=1e-5)
    cfg = load_config("tiny", ['model.point_descriptors="fpfh"', "model.fpfh_knn=[0,16]"])
    assert build_model(cfg).backbone.pt_stem[0].in_features == 3 + 3 + 3 + 2 * FPFH_DIM
    p, n = _sphere(200)
    p, n = p.float() * torch.tensor([1.0, 0.6, 0.3]), n.float()  # an ellipsoid: the scale matters
    ok, nb_ok = torch.ones(1, 200, dtype=torch.bool), torch.ones(1, 200, 16, dtype=torch.bool)
    f1 = fpfh(p, n, _nearest_valid(p, ok, 16), nb_ok)
    R = torch.as_tensor(random_rotation(np.random.default_rng(0)), dtype=torch.float32)
    p2, n2 = p @ R.T + torch.tensor([0.3, -0.1, 2.0]), n @ R.T
    f2 = fpfh(p2, n2, _nearest_valid(p2, ok, 16), nb_ok)
    torch.testing.assert_close(f2, f1, atol=1e-4, rtol=0)
    with pytest.raises(ConfigError, match="fpfh_knn"):
        load_config("tiny", ["model.fpfh_knn=[-1]"])
