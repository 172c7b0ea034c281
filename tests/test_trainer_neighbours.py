"""The loader's neighbourhoods (``trainer.model.neighbours``, a k-d tree in numpy) against the backbone's own
(``FFB6DBackbone.neighbours``, cdist + topk in torch), and the network's output both ways.

Ties: the point -> pixel neighbours compare cell centres with pixel centres on grids, so equal distances are common
and either side may keep another of the tied points: those are compared by their distances. The network's output is
compared on views made tie-free (points that tie at a cell's k-th place are turned into padding)."""

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from generator.testing import make_fake_dataset  # noqa: E402
from trainer.config import load_config  # noqa: E402
from trainer.data.batch import collate, make_episode_datasets  # noqa: E402
from trainer.model.backbone import FFB6DBackbone  # noqa: E402
from trainer.model.neighbours import (  # noqa: E402
    NeighbourSpec,
    cnn_map_sizes,
    point_stage_sizes,
    valid_first_order,
    view_neighbours,
)
from trainer.model.net import build_model  # noqa: E402

pytestmark = pytest.mark.torch

SPEC = NeighbourSpec(num_stages=3, point_ratio=4, k=8, fusion_k=3)
S, N = 37, 128  # an odd crop: cell centres off the pixel grid, ties only on symmetric cells


def _backbone(seed: int = 0) -> FFB6DBackbone:
    torch.manual_seed(seed)
    return FFB6DBackbone([8, 16, 16], [1, 1, 1], [8, 16, 16], SPEC.point_ratio, SPEC.k, SPEC.fusion_k, 3).eval()


def _views(seed: int = 0, V: int = 3):
    """Random views: float points (no 3D ties), distinct pixels, some padding; the last view has fewer valid points
    than k (the padding fill is exercised)."""
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(V, N, 3))
    pix = np.stack([rng.choice(S * S, N, replace=False) for _ in range(V)])
    valid = rng.random((V, N)) < 0.8
    valid[-1] = False
    valid[-1, rng.choice(N, 5, replace=False)] = True
    return xyz, pix, valid


def _numpy(xyz, pix, valid):
    per = [view_neighbours(xyz[v], pix[v], valid[v], S, SPEC) for v in range(len(xyz))]
    return {k: torch.from_numpy(np.stack([d[k] for d in per])) for k in per[0]}


def _torch(bb, xyz, pix, valid):
    return bb.neighbours(torch.tensor(xyz, dtype=torch.float32), torch.tensor(pix), torch.tensor(valid), S)


def _stage(xyz, pix, valid, s):
    """(points, pixels, validity) of point stage s of each view."""
    sizes = point_stage_sizes(N, SPEC.num_stages, SPEC.point_ratio)
    out = []
    for v in range(len(xyz)):
        idx = valid_first_order(valid[v])[: sizes[s]] if s else np.arange(N)
        out.append((xyz[v][idx], pix[v][idx], valid[v][idx]))
    return out


def _cell_dist(pix_s, idx, H):
    """Distances (crop pixels) from every cell centre of an (H, H) map to the points ``idx`` (H*H, K)."""
    r, c = np.divmod(pix_s, S)
    pts = np.stack([r, c], -1) + 0.5
    g = (np.arange(H) + 0.5) * (S / H)
    cells = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 1, 2)
    return np.linalg.norm(cells - pts[idx], axis=-1)


def test_cnn_map_sizes_are_the_backbones():
    bb = _backbone()
    for side in (31, 32, 37):
        x = bb.stem(torch.zeros(1, 3, side, side))
        got = []
        for s in range(SPEC.num_stages):
            x = bb.cnn_enc[s](x)
            got.append(x.shape[-1])
        assert got == cnn_map_sizes(side, SPEC.num_stages)


def test_point_neighbourhoods_equal_the_torch_ones():
    xyz, pix, valid = _views()
    a, b = _numpy(xyz, pix, valid), _torch(_backbone(), xyz, pix, valid)
    assert a.keys() == b.keys() and all(a[k].shape == b[k].shape for k in a)
    for s in range(SPEC.num_stages):
        st = _stage(xyz, pix, valid, s)
        prev = _stage(xyz, pix, valid, s - 1) if s else None
        for v in range(len(xyz)):
            ok = st[v][2]
            for name, ref_ok in ((f"nbr{s}", ok), (f"down{s}", prev[v][2] if s else None)):
                if ref_ok is None:
                    continue
                ia, ib = a[name][v].numpy(), b[name][v].numpy()
                # the valid neighbours are the same set (padding fill, where too few are valid, may differ)
                for row_a, row_b in zip(ia, ib, strict=True):
                    assert set(row_a[ref_ok[row_a]]) == set(row_b[ref_ok[row_b]])
                    assert ref_ok[row_a].sum() == min(SPEC.k, len(ref_ok), ref_ok.sum())
            if s:
                assert torch.equal(a[f"up{s}"][v].long(), b[f"up{s}"][v])
    assert a["nbr0"].dtype == torch.int32


def test_cell_neighbourhoods_equal_the_torch_ones_up_to_ties():
    xyz, pix, valid = _views(1)
    a, b = _numpy(xyz, pix, valid), _torch(_backbone(), xyz, pix, valid)
    maps = cnn_map_sizes(S, SPEC.num_stages)
    ties = 0
    for s in range(SPEC.num_stages):
        for v, (_, pix_s, ok) in enumerate(_stage(xyz, pix, valid, s)):
            ia, ib = a[f"cell{s}"][v].numpy().astype(np.int64), b[f"cell{s}"][v].numpy()
            kv = min(SPEC.fusion_k, int(ok.sum()))
            assert ok[ia[:, :kv]].all() and ok[ib[:, :kv]].all()
            da = np.sort(_cell_dist(pix_s, ia[:, :kv], maps[s]), -1)
            db = np.sort(_cell_dist(pix_s, ib[:, :kv], maps[s]), -1)
            np.testing.assert_allclose(da, db, rtol=0, atol=1e-9)
            ties += int((np.sort(ia[:, :kv], -1) != np.sort(ib[:, :kv], -1)).any(-1).sum())
    assert ties < a["cell0"].shape[1]  # ties are the exception, not the rule


def _tie_free(xyz, pix, valid):
    """Turn points that tie at some cell's k-th place into padding until no cell of any stage has such a tie."""
    valid = valid.copy()
    maps = cnn_map_sizes(S, SPEC.num_stages)
    for _ in range(50):
        changed = False
        for s in range(SPEC.num_stages):
            sizes = point_stage_sizes(N, SPEC.num_stages, SPEC.point_ratio)
            for v in range(len(xyz)):
                idx = valid_first_order(valid[v])[: sizes[s]] if s else np.arange(N)
                ok = valid[v][idx]
                kv = min(SPEC.fusion_k, int(ok.sum()))
                if kv >= ok.sum():
                    continue
                cand = np.flatnonzero(ok)
                d = _cell_dist(pix[v][idx], np.broadcast_to(cand, (maps[s] ** 2, len(cand))), maps[s])
                ds = np.sort(d, -1)
                for row in np.flatnonzero(np.isclose(ds[:, kv - 1], ds[:, kv], rtol=0, atol=1e-9)):
                    tied = cand[np.isclose(d[row], ds[row, kv - 1], rtol=0, atol=1e-9)]
                    valid[v, idx[tied[-1]]] = False
                    changed = True
        if not changed:
            return valid
    raise AssertionError("could not make the views tie-free")


def test_backbone_output_is_the_same_with_loader_neighbourhoods():
    xyz, pix, valid = _views(2)
    valid = _tie_free(xyz, pix, valid)
    bb = _backbone()
    rgb = torch.randn(len(xyz), 3, S, S, generator=torch.Generator().manual_seed(0))
    x, p, m = torch.tensor(xyz, dtype=torch.float32), torch.tensor(pix), torch.tensor(valid)
    with torch.no_grad():
        ref = bb(rgb, x, x, p, m)
        got = bb(rgb, x, x, p, m, _numpy(xyz, pix, valid))
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


def test_neighbourhoods_of_another_config_are_refused():
    xyz, pix, valid = _views()
    nb = _numpy(xyz, pix, valid)
    nb["nbr0"] = nb["nbr0"][..., :4]
    x = torch.tensor(xyz, dtype=torch.float32)
    with pytest.raises(ValueError, match="do not fit this backbone"):
        _backbone()(torch.zeros(len(xyz), 3, S, S), x, x, torch.tensor(pix), torch.tensor(valid), nb)


@pytest.fixture(scope="module")
def tiny_batch(tmp_path_factory):
    cfg = load_config("tiny")
    root = make_fake_dataset(tmp_path_factory.mktemp("nbrs") / "fake", shards=1, width=64, height=48, num_objects=4,
                             scenes_per_shard=2, views_per_scene=4, seed=0)
    train, _, _ = make_episode_datasets(root, cfg, textures=None)
    return cfg, collate([train[0], train[1]])


def test_episodes_carry_the_model_configs_neighbourhoods(tiny_batch):
    cfg, batch = tiny_batch
    B, k, N_ = batch.support_points.shape[:3]
    spec = NeighbourSpec.from_model_config(cfg.model)
    nb = batch.neighbours
    assert set(nb) == {f"{n}{s}" for s in range(spec.num_stages) for n in ("nbr", "cell")} | {
        f"{n}{s}" for s in range(1, spec.num_stages) for n in ("down", "up")}
    assert nb["nbr0"].shape == (B, 1 + k, N_, min(spec.k, N_))
    assert nb["cell0"].shape[:3] == (B, 1 + k, cnn_map_sizes(cfg.data.crop_size, spec.num_stages)[0] ** 2)
    moved = batch.to("cpu")
    assert moved.neighbours.keys() == nb.keys()


def test_model_reads_the_batchs_neighbourhoods_in_its_view_layout(tiny_batch):
    """Neighbourhoods the backbone computes itself, put into the episodes' (B, 1 + k) layout, give bit-identical
    outputs through every path of the network (one Siamese pass, cached supports)."""
    cfg, batch = tiny_batch
    model = build_model(cfg).eval()
    seen = {}
    orig = model.backbone.neighbours

    def spy(xyz, pix, valid, S_):
        out = orig(xyz, pix, valid, S_)
        seen["nb"] = out
        return out

    plain = dataclasses.replace(batch, neighbours=None)
    with torch.no_grad():
        model.backbone.neighbours = spy
        ref = model(plain)
        B, k = batch.support_points.shape[:2]
        own = {n: t.view(B, 1 + k, *t.shape[1:]) for n, t in seen["nb"].items()}
        model.backbone.neighbours = orig
        got = model(dataclasses.replace(batch, neighbours=own))
        torch.testing.assert_close(got.log_assign, ref.log_assign, rtol=0, atol=0)
        cache = model.encode_supports(dataclasses.replace(batch, neighbours=own))
        ref_cache = model.encode_supports(plain)
        torch.testing.assert_close(cache.feat, ref_cache.feat, rtol=0, atol=0)
        q = model(dataclasses.replace(batch, neighbours=own), cache)
        q_ref = model(plain, ref_cache)
        torch.testing.assert_close(q.log_assign, q_ref.log_assign, rtol=0, atol=0)
        # the loader's (k-d tree) neighbourhoods: the same network output up to ties (see the module docstring)
        loader = model(batch)
        assert loader.log_assign.shape == ref.log_assign.shape and torch.isfinite(loader.log_assign).all()


def test_3d_fusion_keeps_object_and_background_apart_at_the_silhouette():
    """A 16 x 16 crop, left half an object 0.5 m away, right half a wall at 1.0 m: with ``fusion="3d"`` every cell
    pools points of one surface only, and every point reads cells of its own surface; the image rule mixes them."""
    from trainer.model.backbone import cell_point_neighbours, fusion_neighbourhoods_3d, knn, stage_cells

    side = 16
    r, c = np.divmod(np.arange(side * side), side)
    obj = c < side // 2
    xyz = np.stack([c * 0.01, r * 0.01, np.where(obj, 0.5, 1.0)], -1)  # 1 cm pixels: 3D gaps of 50 cm between layers
    x = torch.tensor(xyz[None], dtype=torch.float32)
    pix = torch.arange(side * side)[None]
    valid = torch.ones(1, side * side, dtype=torch.bool)
    H = 5  # cells of 3.2 px: the middle column of cells straddles the silhouette
    cell_nbr, cell_ok = cell_point_neighbours(pix, valid, side, H, H, 3)
    nbr = knn(x, x, 8, valid)
    own = stage_cells(pix, side, H, H)
    point_cells, c3, c3_ok, p_ok = fusion_neighbourhoods_3d(own, cell_nbr, cell_ok, nbr, valid[:, :, None].expand_as(
        nbr), 3)
    assert c3_ok.all() and p_ok.all()
    is_obj = torch.tensor(obj)
    # every cell's 3D pool is one surface, that of its nearest image point
    assert (is_obj[c3[0]] == is_obj[cell_nbr[0, :, :1]]).all()
    # the image rule pools both surfaces in some cell (what the 3D rule fixes)
    mixed = is_obj[cell_nbr[0]].any(-1) & ~is_obj[cell_nbr[0]].all(-1)
    assert mixed.any()
    # each point's cells are those of its own surface's points (itself first)
    assert (point_cells[0, :, 0] == own[0]).all()
    assert (is_obj[nbr[0, :, :3]] == is_obj[:, None]).all()


def test_3d_fusion_model_reads_the_same_neighbourhoods_both_ways(tiny_batch):
    cfg, batch = tiny_batch
    c3 = dataclasses.replace(cfg.model, fusion="3d")
    torch.manual_seed(0)
    model = build_model(c3).eval()
    torch.manual_seed(0)
    image = build_model(cfg.model).eval()
    seen = {}
    orig = model.backbone.neighbours

    def spy(*args):
        seen["nb"] = orig(*args)
        return seen["nb"]

    plain = dataclasses.replace(batch, neighbours=None)
    with torch.no_grad():
        model.backbone.neighbours = spy
        ref = model(plain).log_assign
        model.backbone.neighbours = orig
        B, k = batch.support_points.shape[:2]
        own = {n: t.view(B, 1 + k, *t.shape[1:]) for n, t in seen["nb"].items()}
        torch.testing.assert_close(model(dataclasses.replace(batch, neighbours=own)).log_assign, ref, rtol=0, atol=0)
        assert torch.isfinite(model(batch).log_assign).all()
        assert not torch.allclose(image(plain).log_assign, ref)  # the same weights, another fusion
