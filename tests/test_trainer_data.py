"""Few-shot episodes from real (fake-rendered) shards: shapes, splits, geometry of points and correspondences."""

import dataclasses
import pickle
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from generator.core.conventions import invert_T, make_T, project_points, quat_to_matrix, transform_points  # noqa: E402
from generator.core.meshio import load_obj  # noqa: E402
from generator.formats.shards import open_dataset  # noqa: E402
from generator.testing import make_fake_dataset  # noqa: E402
from trainer.config import load_config  # noqa: E402
from trainer.data.augment import TextureBank, denormalize_rgb  # noqa: E402
from trainer.data.batch import (  # noqa: E402
    Episode,
    EpisodeDataset,
    collate,
    episode_to_tensors,
    make_episode_datasets,
    make_loader,
)
from trainer.data.splits import make_split  # noqa: E402
from trainer.geometry.correspondence import (  # noqa: E402
    correspondence_radius,
    matches_to_pairs,
    mutual_nearest_matches,
)

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("trainer-data") / "fake", shards=2, width=128, height=96,
                             scenes_per_shard=2, views_per_scene=4, seed=0)


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def split(root, cfg):
    return make_split(open_dataset(root).objects.keys(), cfg.split)


def _dataset(root, cfg, ids, **kw):
    return EpisodeDataset(root, cfg.data, ids, **kw)


def _point_triangle_distance(points, V, F):
    """Exact distance of each point to a triangle mesh (all pairs; trimesh's vectorised closest point)."""
    from trimesh.triangles import closest_point

    tri = V[F]
    P = np.repeat(points, len(tri), axis=0)
    c = closest_point(np.tile(tri, (len(points), 1, 1)), P)
    return np.linalg.norm(c - P, axis=1).reshape(len(points), len(tri)).min(1)


# ------------------------------------------------------------------------------------------------ shapes/dtypes
def test_episode_shapes_and_dtypes(root, cfg, split):
    ds = _dataset(root, cfg, split.train_obj_ids)
    assert len(ds) > 10
    S, N, k = cfg.data.crop_size, cfg.data.num_points, cfg.data.k_support
    e = ds[0]
    assert isinstance(e, Episode)
    expected = {
        "obj_id": ((), torch.int64), "query_rgb": ((3, S, S), torch.float32), "query_points": ((N, 3), torch.float32),
        "query_normals": ((N, 3), torch.float32), "query_pix": ((N,), torch.int64),
        "query_valid": ((N,), torch.bool), "query_on_obj": ((N,), torch.bool), "T_cam_obj": ((4, 4), torch.float32),
        "support_rgb": ((k, 3, S, S), torch.float32), "support_points": ((k, N, 3), torch.float32),
        "support_normals": ((k, N, 3), torch.float32), "support_pix": ((k, N), torch.int64),
        "support_valid": ((k, N), torch.bool), "support_T_cam_obj": ((k, 4, 4), torch.float32),
        "match_s2q": ((k, N), torch.int64), "match_q2s": ((k, N), torch.int64), "query_ref": ((3,), torch.int64),
        "support_ref": ((k, 3), torch.int64), "deform_scales": ((3,), torch.float32),
        "texture_id": ((), torch.int64), "diameter_m": ((), torch.float32), "corr_threshold_m": ((), torch.float32),
    }
    got = {name: (tuple(t.shape), t.dtype) for name, t in e.fields().items()}
    assert got == expected
    plain = _dataset(root, load_config("tiny", ["data.deform_prob=0.0"]), split.train_obj_ids)
    for i in range(0, len(ds), 3):
        en = plain.episode_np(i)  # undeformed: FS-Net deformation moves points away from their depth pixels on purpose
        e = episode_to_tensors(en)
        for t in e.fields().values():
            assert not t.is_floating_point() or torch.isfinite(t).all()
        assert ((e.query_pix >= 0) & (e.query_pix < S * S)).all()
        assert ((e.support_pix >= 0) & (e.support_pix < S * S)).all()
        # a point's pixel holds its depth and mask: the pixel->point fusion gathers at the right place
        torch.testing.assert_close(torch.from_numpy(en.query.depth).reshape(-1)[e.query_pix], e.query_points[:, 2])
        assert torch.equal(torch.from_numpy(en.query.mask).reshape(-1)[e.query_pix], e.query_on_obj)
        for v in range(k):  # supports: inside the object mask only
            assert torch.from_numpy(en.supports[v].mask).reshape(-1)[e.support_pix[v]].all()
        # distinct points (no duplicates from upsampled crops) among the valid ones
        qv = e.query_points[e.query_valid]
        assert len(torch.unique(qv, dim=0)) == len(qv)
        # dense matchings are consistent both ways
        for v in range(k):
            s2q, q2s = e.match_s2q[v], e.match_q2s[v]
            m = s2q >= 0
            assert torch.equal(q2s[s2q[m]], torch.nonzero(m)[:, 0])
            assert e.query_on_obj[s2q[m]].all()


def test_collated_batch(root, cfg, split):
    ds = _dataset(root, cfg, split.train_obj_ids)
    batch = next(iter(make_loader(ds, batch_size=3, workers=0, seed=0)))
    one = ds[0]
    for name, t in batch.fields().items():
        assert t.shape == (3, *getattr(one, name).shape), name
        assert t.dtype == getattr(one, name).dtype
    assert collate([ds[1], ds[2]]).query_points.shape == (2, cfg.data.num_points, 3)
    with pytest.raises(ValueError, match="different shapes"):
        other = _dataset(root, load_config("tiny", ["data.num_points=64"]), split.train_obj_ids)
        collate([ds[0], other[0]])


# --------------------------------------------------------------------------------------------------------- split
def test_training_never_sees_a_test_object(root, cfg, split):
    ds = _dataset(root, cfg, split.train_obj_ids)
    index = ds.builder.index
    cols = zip(index.shard, index.frame, index.inst_id, index.obj_id, strict=True)
    key_to_obj = {(int(s), int(f), int(i)): int(o) for s, f, i, o in cols}
    test = set(split.test_obj_ids)
    assert test and set(split.train_obj_ids)
    seen = set()
    for batch in make_loader(ds, batch_size=4, workers=0, seed=1):  # one full epoch
        for b in range(batch.obj_id.shape[0]):
            refs = [tuple(batch.query_ref[b].tolist())] + [tuple(r) for r in batch.support_ref[b].tolist()]
            objs = {key_to_obj[r] for r in refs}
            assert objs == {int(batch.obj_id[b])}
            assert not objs & test
            seen |= objs
    assert seen <= set(split.train_obj_ids) and len(seen) >= 2
    # and the novel side only ever gives novel objects
    te = _dataset(root, cfg, split.test_obj_ids, augment=False)
    assert {int(te[i].obj_id) for i in range(len(te))} <= test


# ------------------------------------------------------------------------------------------------------ geometry
def test_query_and_support_points_lie_on_the_canonical_mesh(root, cfg, split):
    meta = open_dataset(root)
    ds = _dataset(root, cfg, split.train_obj_ids + split.test_obj_ids, augment=False)
    meshes = {}
    worst, shifted = 0.0, []
    for i in range(0, len(ds), max(1, len(ds) // 6)):
        ep = ds.episode_np(i)
        if ep.obj_id not in meshes:
            V, F, _ = load_obj(meta.object_mesh_path(ep.obj_id))
            meshes[ep.obj_id] = (V, F)
        V, F = meshes[ep.obj_id]
        q = ep.query
        sel = q.valid & q.on_obj
        p_obj = transform_points(invert_T(q.T_cam_obj), q.points[sel])
        worst = max(worst, float(_point_triangle_distance(p_obj, V, F).max()))
        for s in ep.supports[:2]:
            worst = max(worst, float(_point_triangle_distance(s.points_obj[s.valid], V, F).max()))
        # Negative control: the same depths back-projected half a pixel off (a wrong pixel-centre convention).
        uv = project_points(ds.builder.index.K[ds.builder.query_rows[i]], q.points[sel])
        K = ds.builder.index.K[ds.builder.query_rows[i]]
        z = q.points[sel, 2]
        wrong = np.stack([(uv[:, 0] + 0.5 - K[0, 2]) / K[0, 0] * z, (uv[:, 1] + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
        shifted.append(_point_triangle_distance(transform_points(invert_T(q.T_cam_obj), wrong), V, F))
    assert worst < 1e-4, f"points are {worst * 1e3:.3f} mm off the mesh"
    assert np.mean(np.concatenate(shifted)) > 10 * max(worst, 1e-5)


def test_crop_K_projects_points_to_their_pixels(root, split):
    cfg = load_config("tiny", ["data.deform_prob=0.0"])  # box jitter on, deformation off
    ds = _dataset(root, cfg, split.train_obj_ids)
    S = cfg.data.crop_size
    for i in range(0, len(ds), 4):
        ep = ds.episode_np(i)
        for view, pts, K in [(ep.query, ep.query.points, ep.query.K)] + [(s, transform_points(s.T_cam_obj,
                                                                           s.points_obj), s.K) for s in ep.supports]:
            a = view.box.side / S
            uv = project_points(K, pts)
            rc = np.stack([view.pix % S, view.pix // S], axis=1)
            assert np.abs(uv - rc).max() <= 0.5 / a + 1e-6


def test_ground_truth_pairs_are_close_and_random_poses_give_far_fewer(root, cfg, split):
    ds = _dataset(root, cfg, split.train_obj_ids, augment=False)
    rng = np.random.default_rng(0)
    n_gt = n_rand = 0
    for i in range(0, len(ds), 2):
        ep = ds.episode_np(i)
        q = ep.query
        T_obj_cam = invert_T(q.T_cam_obj)
        q_obj = transform_points(T_obj_cam, q.points)
        for v, s in enumerate(ep.supports):
            pairs = matches_to_pairs(ep.match_s2q[v])
            d = np.linalg.norm(s.points_obj[pairs[:, 0]] - q_obj[pairs[:, 1]], axis=1)
            assert np.all(d <= ep.corr_threshold_m + 1e-9)
            # the radius is data.corr_threshold of the object's diameter, from the one function that computes it
            assert ep.corr_threshold_m == correspondence_radius(cfg.data.corr_threshold, ep.diameter_m)
            assert ep.corr_threshold_m == cfg.data.corr_threshold * ep.diameter_m
            n_gt += len(pairs)
            # a random pose hypothesis (rotation ~ 30-180 deg, shift ~ object size) explains far fewer points
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            ang = rng.uniform(np.pi / 6, np.pi)
            R = quat_to_matrix(np.r_[np.cos(ang / 2), np.sin(ang / 2) * axis])
            T_bad = make_T(R, rng.normal(scale=0.3 * ep.diameter_m, size=3)) @ T_obj_cam
            s2q, _ = mutual_nearest_matches(s.points_obj, transform_points(T_bad, q.points), ep.corr_threshold_m,
                                            valid_support=s.valid, valid_query=q.valid & q.on_obj)
            n_rand += int((s2q >= 0).sum())
    assert n_gt > 100
    assert n_rand < 0.25 * n_gt, (n_gt, n_rand)


def test_deformation_keeps_correspondences_valid(root, split):
    base = load_config("tiny", {"data": {"deform_prob": 0.0, "deform_range": 0.3, "bbox_jitter": 0.0}})
    warp = load_config("tiny", {"data": {"deform_prob": 1.0, "deform_range": 0.3, "bbox_jitter": 0.0}})
    meta = open_dataset(root)
    a = _dataset(root, base, split.train_obj_ids)
    b = _dataset(root, warp, split.train_obj_ids)
    for i in (0, 3, 7):
        ea, eb = a.episode_np(i), b.episode_np(i)
        s = eb.deform_scales
        assert not np.allclose(s, 1.0) and np.allclose(ea.deform_scales, 1.0)
        np.testing.assert_array_equal(ea.match_s2q, eb.match_s2q)  # same pairs ...
        q_obj = transform_points(invert_T(eb.query.T_cam_obj), eb.query.points)
        for v, sv in enumerate(eb.supports):
            pairs = matches_to_pairs(eb.match_s2q[v])
            d = np.linalg.norm(sv.points_obj[pairs[:, 0]] - q_obj[pairs[:, 1]], axis=1)
            assert np.all(d <= eb.corr_threshold_m * s.max() + 1e-9)  # ... still pairs on the deformed object
            np.testing.assert_allclose(sv.points_obj, ea.supports[v].points_obj * s, atol=1e-12)
        # deformed query object points lie on the deformed canonical mesh; background points did not move
        V, F, _ = load_obj(meta.object_mesh_path(eb.obj_id))
        on = eb.query.on_obj & eb.query.valid
        assert _point_triangle_distance(q_obj[on], V * s, F).max() < 1e-4
        np.testing.assert_array_equal(eb.query.points[~eb.query.on_obj], ea.query.points[~ea.query.on_obj])


def test_texture_blending_in_episodes(root, cfg, split):
    rng = np.random.default_rng(0)
    bank = TextureBank([rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8) for _ in range(3)], size=32)
    c = load_config("tiny", ["data.texture_blend_prob=1.0"])
    ds = _dataset(root, c, split.train_obj_ids, textures=bank)
    ep = ds.episode_np(2)
    assert 0 <= ep.texture_id < 3
    blended = episode_to_tensors(ep, bank)
    ep.texture_id = -1
    plain = episode_to_tensors(ep, None)
    masks = torch.from_numpy(np.stack([ep.query.mask] + [v.mask for v in ep.supports]))
    for rgb_b, rgb_p, mask in ((blended.query_rgb[None], plain.query_rgb[None], masks[:1]),
                               (blended.support_rgb, plain.support_rgb, masks[1:])):
        m = mask.unsqueeze(1).expand_as(rgb_b)
        assert torch.equal(rgb_b[~m], rgb_p[~m])
        assert m.any() and not torch.allclose(rgb_b[m], rgb_p[m])
        assert float(denormalize_rgb(rgb_b).min()) >= -1e-5 and float(denormalize_rgb(rgb_b).max()) <= 1 + 1e-5


# ---------------------------------------------------------------------------------------- determinism/workers
def test_loader_is_deterministic_and_independent_of_workers(root, cfg, split):
    ds = _dataset(root, cfg, split.train_obj_ids, seed=3)
    a = next(iter(make_loader(ds, batch_size=4, workers=0, seed=5)))
    b = next(iter(make_loader(ds, batch_size=4, workers=0, seed=5)))
    c = next(iter(make_loader(ds, batch_size=4, workers=2, seed=5)))
    d = next(iter(make_loader(ds, batch_size=4, workers=0, seed=6)))
    for name, t in a.fields().items():
        assert torch.equal(t, b.fields()[name]) and torch.equal(t, c.fields()[name]), name
    assert not torch.equal(a.query_ref, d.query_ref)  # another seed, another order
    ds.set_epoch(1)
    assert not torch.equal(ds[0].query_points, _dataset(root, cfg, split.train_obj_ids, seed=3)[0].query_points)
    ev = _dataset(root, cfg, split.test_obj_ids, augment=False)
    e0 = ev[1]
    ev.set_epoch(4)
    assert torch.equal(ev[1].query_points, e0.query_points)  # evaluation episodes do not change per epoch


def test_epoch_tagged_items_and_the_runs_single_loader(root, cfg, split):
    """``ds[(epoch, i)]`` is item i of that epoch whatever ``set_epoch`` said: what lets ``trainer.fit`` keep one
    loader (persistent workers) over every epoch; its batches are those of ``epoch_batches``, epoch after epoch."""
    from trainer.fit import Dist, epoch_batches, train_batches

    ds = _dataset(root, cfg, split.train_obj_ids, seed=3)
    ds.set_epoch(2)
    e2 = ds[1]
    ds.set_epoch(0)
    assert torch.equal(ds[(2, 1)].query_points, e2.query_points)
    assert not torch.equal(ds[1].query_points, e2.query_points)
    c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=4, workers=0))
    per_epoch = len(epoch_batches(len(ds), 4, c.seed, 0))
    it = train_batches(ds, c, per_epoch - 1, Dist())  # the last batch of epoch 0, then epoch 1's first
    for epoch, b in ((0, epoch_batches(len(ds), 4, c.seed, 0)[-1]), (1, epoch_batches(len(ds), 4, c.seed, 1)[0])):
        got = next(it)
        assert torch.equal(got.query_points, torch.stack([ds[(epoch, i)].query_points for i in b]))
    it.close()


def test_frame_cache_is_an_lru_bounded_by_bytes(root, split):
    probe = _dataset(root, load_config("tiny"), split.train_obj_ids).builder
    ix = probe.index
    keys = sorted({(int(s), int(f)) for s, f in zip(ix.shard, ix.frame, strict=True)})[:4]
    size = sum(a.nbytes for a in probe.read_images(*keys[0]).values())  # the fake frames all have one size
    b = _dataset(root, load_config("tiny", [f"data.frame_cache_mb={2.5 * size / 2**20}"]), split.train_obj_ids).builder
    for k in keys:
        b.read_images(*k)
    assert list(b._cache) == keys[-2:] and b._cached_bytes == 2 * size <= b.cache_bytes  # 2 of 2.5 frames fit
    hits, misses = b.cache_hits, b.cache_misses
    b.read_images(*keys[-2])  # a hit, now the most recent
    b.read_images(*keys[0])  # evicted long ago: read again, evicting the least recent (keys[-1])
    assert (b.cache_hits - hits, b.cache_misses - misses) == (1, 1) and list(b._cache) == [keys[-2], keys[0]]
    off = _dataset(root, load_config("tiny", ["data.frame_cache_mb=0"]), split.train_obj_ids).builder
    off.read_images(*keys[0])
    assert not off._cache and off._cached_bytes == 0


def test_dataset_pickles_without_open_files(root, cfg, split):
    ds = _dataset(root, cfg, split.train_obj_ids)
    ds[0]  # opens the dataset and fills the frame cache in this process
    assert ds.builder._ds is not None and ds.builder._cache
    clone = pickle.loads(pickle.dumps(ds))
    assert clone.builder._ds is None and not clone.builder._cache
    assert torch.equal(clone[0].query_points, ds[0].query_points)


def test_make_episode_datasets_with_the_texture_pool(root, cfg):
    pytest.importorskip("generator.assets.textures")
    c = load_config("tiny", ["data.texture_blend_prob=1.0"])
    train, val, split = make_episode_datasets(root, c, cache_dir=root.parent / "tex-cache")
    assert train.textures is not None and len(train.textures) > 3 and val.textures is None
    assert train.augment and not val.augment
    assert set(train.builder.obj_ids) == set(split.train_obj_ids)
    assert set(val.builder.obj_ids) == set(split.val_obj_ids) and split.val_obj_ids  # validation objects, not test
    assert not set(val.builder.obj_ids) & set(split.test_obj_ids)
    assert int(train[0].texture_id) >= 0 and int(val[0].texture_id) == -1


def test_episode_supports_are_farthest_rotation_samples(root, cfg, split):
    from generator.core.conventions import matrix_to_quat, quat_distance

    ds = _dataset(root, cfg, split.train_obj_ids, augment=False)
    b = ds.builder
    row_of = {(int(s), int(f), int(i)): r for r, (s, f, i) in
              enumerate(zip(b.index.shard, b.index.frame, b.index.inst_id, strict=True))}
    for i in range(0, len(ds), 5):
        ep = ds.episode_np(i)
        q_row = int(b.query_rows[i])
        cands = b._support_candidates(q_row)
        rows = [row_of[tuple(r)] for r in ep.support_ref.tolist()]
        assert set(rows) <= set(cands.tolist()) and q_row not in rows
        assert all(b.index.visib_fract[r] >= cfg.data.support_visib_min for r in rows)
        chosen = list(dict.fromkeys(rows))  # the distinct views, in the order chosen (then cycled if too few)
        assert len(chosen) == min(len(cands), cfg.data.k_support)
        q = matrix_to_quat(b.index.T_cam_obj[:, :3, :3])
        for step in range(1, len(chosen)):
            rest = [r for r in cands.tolist() if r not in chosen[:step]]
            score = [min(quat_distance(q[r], q[c]) for c in chosen[:step]) for r in rest]
            assert min(quat_distance(q[chosen[step]], q[c]) for c in chosen[:step]) == pytest.approx(max(score))


def test_supports_can_start_from_the_view_nearest_the_query(root, split):
    from generator.core.conventions import matrix_to_quat, quat_distance

    c = load_config("tiny", ['data.support_start="nearest"'])
    ds = _dataset(root, c, split.train_obj_ids, augment=False)
    b = ds.builder
    ix = b.index
    refs = zip(ix.shard, ix.frame, ix.inst_id, strict=True)
    row_of = {(int(s), int(f), int(i)): r for r, (s, f, i) in enumerate(refs)}
    q = matrix_to_quat(ix.T_cam_obj[:, :3, :3])
    checked = 0
    for i in range(len(ds)):
        ep = ds.episode_np(i)
        q_row = int(b.query_rows[i])
        cands = b._support_candidates(q_row)
        other = cands[ix.scene[cands] != ix.scene[q_row]]
        pool = other if len(other) else cands
        first = row_of[tuple(ep.support_ref[0].tolist())]
        d = quat_distance(q[pool], q[q_row][None])
        assert quat_distance(q[first], q[q_row]) == pytest.approx(d.min())
        assert ix.scene[first] != ix.scene[q_row] or not len(other)
        checked += len(other) > 0
    assert checked > 0  # the fixture has other-scene candidates, so the rule was exercised
    # The rest of the list is still farthest rotation sampling (from that start), and the default is a random start.
    assert load_config("tiny").data.support_start == "random"


def test_supports_can_exclude_the_query_scene(root, split):
    c = load_config("tiny", ["data.support_exclude_same_scene=true"])
    ds = _dataset(root, c, split.train_obj_ids, augment=False)
    b = ds.builder
    scene = {(int(s), int(f)): int(sc) for s, f, sc in zip(b.index.shard, b.index.frame, b.index.scene, strict=True)}
    assert len(ds) > 0
    for i in range(len(ds)):
        ep = ds.episode_np(i)
        q_scene = scene[(int(ep.query_ref[0]), int(ep.query_ref[1]))]
        assert all(scene[(int(r[0]), int(r[1]))] != q_scene for r in ep.support_ref)


class _StuckDataset(torch.utils.data.Dataset):
    """Every item blocks, as a worker stuck in a decoder or on a dead network mount would."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int):
        time.sleep(3600)


def test_a_stuck_loader_worker_fails_loudly_instead_of_stalling():
    loader = make_loader(_StuckDataset(), batch_size=2, workers=1, seed=0, timeout_s=2.0)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="timed out"):
        next(iter(loader))
    assert time.monotonic() - t0 < 60
