"""FS6D-DPM network: shapes, gradients, frame-agnostic input, Sinkhorn marginals, linear attention, overfitting.

Order as kornia's / timm's model tests: smoke and shapes for several batch sizes, no NaNs, every parameter gets a
gradient; then the parts against independent references (naive O(N^2) attention, gradcheck in float64, Sinkhorn
marginals, the numpy ground-truth matcher), and last the network memorising one episode.
"""

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from generator.testing import make_fake_dataset  # noqa: E402
from trainer.config import ConfigError, load_config  # noqa: E402
from trainer.data.batch import EpisodeDataset, collate  # noqa: E402
from trainer.data.splits import make_split  # noqa: E402
from trainer.geometry.correspondence import mutual_nearest_matches  # noqa: E402
from trainer.model.attention import DensePrototypeTransformer, elu_feature_map, linear_attention  # noqa: E402
from trainer.model.matching import (  # noqa: E402
    NEG,
    invert_matches,
    log_optimal_transport,
    match_counts,
    mutual_nearest_matches_torch,
    predict_matches,
    view_consensus,
)
from trainer.model.net import (  # noqa: E402
    ambiguous_unmatched,
    batch_match_counts,
    build_model,
    count_parameters,
    ground_truth_matches,
    matching_loss,
    query_points_object_frame,
)

pytestmark = pytest.mark.torch


def naive_linear_attention(q, k, v, q_mask=None, kv_mask=None, eps=1e-6):
    """O(L S) reference of ``linear_attention`` (same feature map and masks): the explicit (B, H, L, S) matrix
    ``A_ij = phi(q_i) . phi(k_j)``, ``out_i = sum_j A_ij v_j / (sum_j A_ij + eps)``."""
    A = torch.einsum("blhd,bshd->bhls", elu_feature_map(q), elu_feature_map(k))  # (B, H, L, S)
    if kv_mask is not None:
        A = A * kv_mask[:, None, None, :]
    if q_mask is not None:
        A = A * q_mask[:, None, :, None]
    out = torch.einsum("bhls,bshv->blhv", A, v)  # (B, L, H, Dv)
    return out / (A.sum(-1).permute(0, 2, 1)[..., None] + eps)


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, cfg):
    root = make_fake_dataset(tmp_path_factory.mktemp("trainer-model") / "fake", shards=2, width=64, height=48,
                             num_objects=6, scenes_per_shard=2, views_per_scene=4, seed=0)
    from generator.formats.shards import open_dataset

    split = make_split(open_dataset(root).objects.keys(), cfg.split)
    train = EpisodeDataset(root, cfg.data, split.train_obj_ids, augment=True, seed=0)
    test = EpisodeDataset(root, cfg.data, split.test_obj_ids, augment=False, seed=0)
    return train, test


@pytest.fixture(scope="module")
def episodes(datasets):
    train, _ = datasets
    return [train[i] for i in range(3)]


def _model(cfg, seed=0):
    torch.manual_seed(seed)
    return build_model(cfg)


# --------------------------------------------------------------------------------------------- smoke / shapes
@pytest.mark.parametrize("B", [1, 2, 3])
def test_output_shapes_and_finite(cfg, episodes, B):
    batch = collate(episodes[:B])
    model = _model(cfg).eval()
    k, N, C = cfg.data.k_support, cfg.data.num_points, cfg.model.feat_dim
    with torch.no_grad():
        sup, qry = model.forward_features(batch)
        out = model(batch)
    assert sup.shape == (B, k, N, C) and qry.shape == (B, N, C)
    assert out.log_assign.shape == (B, k, N + 1, N + 1) and out.log_assign.dtype == torch.float32
    assert out.support_desc.shape == (B, k, N, C) and out.query_desc.shape == (B, k, N, C)
    assert torch.isfinite(sup).all() and torch.isfinite(qry).all() and torch.isfinite(out.log_assign).all()
    # Valid entries are proper log-probabilities (<= 0 up to the SuperGlue (m + n) scaling), padding has no mass.
    P = out.log_assign.exp()
    vs = torch.cat([out.support_valid, torch.ones(B, k, 1, dtype=torch.bool)], -1)
    assert (P[~vs] == 0).all()
    pred = out.predict(cfg.model.match_threshold)
    assert pred.shape == (B, k, N) and pred.dtype == torch.int64 and ((pred >= -1) & (pred < N)).all()
    loss, gt = matching_loss(out, batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and gt.shape == (B, k, N)


def test_batch_items_are_independent(cfg, episodes):
    """GroupNorm / LayerNorm and per-pair attention: an episode's output does not depend on its batch mates."""
    model = _model(cfg).eval()
    with torch.no_grad():
        one = model(collate(episodes[:1])).log_assign[0]
        two = model(collate(episodes[:2])).log_assign[0]
    torch.testing.assert_close(one, two, atol=1e-4, rtol=1e-4)


def _shared_supports(episodes):
    """A batch of the episodes' queries, all with the first episode's support views (one object's eval batch)."""
    b = collate(episodes)
    names = [f.name for f in dataclasses.fields(b) if f.name.startswith("support_")] + ["diameter_m"]
    return dataclasses.replace(b, **{n: getattr(b, n)[:1].expand_as(getattr(b, n)).clone() for n in names})


def test_cached_supports_give_the_same_matches(cfg, episodes):
    """Eval / predict encode an object's support views once (``encode_supports``) and reuse them for every batch of
    its queries: the same log-assignment and matches as the Siamese pass over all B * (1 + k) views."""
    batch = _shared_supports(episodes[:3])
    model = _model(cfg).eval()
    k, N, C = cfg.data.k_support, cfg.data.num_points, cfg.model.feat_dim
    with torch.no_grad():
        full = model(batch)
        cache = model.encode_supports(batch)
        cached = model(batch, cache)
        sup_full, _ = model.forward_features(batch)
    assert cache.feat.shape == (k, N, C)
    torch.testing.assert_close(cache.feat, sup_full[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached.log_assign, full.log_assign, atol=1e-4, rtol=1e-4)
    assert torch.equal(model.predict(batch, cache), model.predict(batch))
    with pytest.raises(ValueError, match="cached features"):
        model(collate(episodes[:1]), dataclasses.replace(cache, feat=cache.feat[:1]))


def test_the_model_applies_its_own_match_threshold(cfg, episodes):
    """``match_threshold`` lives in the model's config (as SuperGlue's): ``predict`` applies it, nobody passes it."""
    batch = collate(episodes[:2])
    outs = {}
    for thr in (0.0, 1.0):
        c = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, match_threshold=thr))
        model = _model(c).eval()
        with torch.no_grad():
            out = model(batch)
            outs[thr] = model.predict(batch)
        assert out.threshold == thr
        assert torch.equal(outs[thr], out.predict(thr))
        gt = torch.full_like(out.predict(), -1)[..., : out.match_points]
        assert batch_match_counts(out, batch, gt).predicted == float((outs[thr] >= 0).sum())
    assert (outs[0.0] >= 0).any() and (outs[1.0] < 0).all()  # probability > 1 never happens: no match at all


def test_every_parameter_gets_a_gradient(cfg, episodes):
    model = _model(cfg).train()
    batch = collate(episodes[:2])
    loss, _ = matching_loss(model(batch), batch)
    loss.backward()
    zero = []
    for name, p in model.named_parameters():
        assert p.grad is not None, f"{name} received no gradient"
        assert torch.isfinite(p.grad).all(), f"{name} has a non-finite gradient"
        if p.grad.abs().sum() == 0:
            zero.append(name)
    n = len(list(model.parameters()))
    assert len(zero) <= 0.05 * n, f"parameters with an all-zero gradient: {zero}"


def test_parameter_counts_per_preset():
    counts = {n: count_parameters(build_model(load_config(n)))["total"] for n in ("tiny", "default", "paper")}
    assert counts["tiny"] < 1e6 < counts["default"] < counts["paper"]


def test_geometry_input_is_frame_agnostic(cfg, episodes):
    """A new object frame (support points and poses re-expressed) or a shifted camera changes nothing: the point net
    sees each view centred in its own camera's orientation (trainer.model.net docstring)."""
    # float64: in float32 the rounding of the moved coordinates flips exact ties between equidistant neighbours
    # (the fake renderer's flat faces sample a regular grid), which changes features for a reason unrelated to frames.
    batch = collate(episodes[:1])
    batch = dataclasses.replace(batch, **{k: v.double() for k, v in batch.fields().items() if v.is_floating_point()})
    model = _model(cfg).eval().double()
    f64 = {"dtype": torch.float64}
    g = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], **f64) @ torch.tensor(
        [[1.0, 0.0, 0.0], [0.0, 0.6, -0.8], [0.0, 0.8, 0.6]], **f64)
    t_g = torch.tensor([0.3, -0.2, 0.5], **f64)
    G = torch.eye(4, **f64)
    G[:3, :3], G[:3, 3] = g, t_g  # p_obj' = G p_obj
    moved = dataclasses.replace(
        batch,
        support_points=batch.support_points @ g.T + t_g,
        support_normals=batch.support_normals @ g.T,
        support_T_cam_obj=batch.support_T_cam_obj @ torch.linalg.inv(G),
        query_points=batch.query_points + torch.tensor([0.1, 0.2, -0.05], **f64),  # a translated camera frame
    )
    with torch.no_grad():
        a = model(batch).log_assign
        b = model(moved).log_assign
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


# --------------------------------------------------------------------------------------------- linear attention
def _attn_inputs(B=2, L=5, S=7, H=2, D=3, Dv=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(B, L, H, D, generator=g, dtype=torch.float64)
    k = torch.randn(B, S, H, D, generator=g, dtype=torch.float64)
    v = torch.randn(B, S, H, Dv, generator=g, dtype=torch.float64)
    q_mask = torch.ones(B, L, dtype=torch.bool)
    kv_mask = torch.ones(B, S, dtype=torch.bool)
    q_mask[-1, -2:] = False
    kv_mask[-1, 3:] = False
    return q, k, v, q_mask, kv_mask


def test_linear_attention_equals_naive_reference():
    q, k, v, qm, km = _attn_inputs()
    torch.testing.assert_close(linear_attention(q, k, v), naive_linear_attention(q, k, v), atol=1e-10, rtol=1e-10)
    out = linear_attention(q, k, v, qm, km)
    torch.testing.assert_close(out, naive_linear_attention(q, k, v, qm, km), atol=1e-10, rtol=1e-10)
    assert (out[1, -2:] == 0).all()  # masked queries get no message
    # masked keys/values are ignored: dropping them gives the same result
    torch.testing.assert_close(out[1:], linear_attention(q[1:], k[1:, :3], v[1:, :3], qm[1:]), atol=1e-10, rtol=1e-10)


def test_linear_attention_gradcheck():
    q, k, v, qm, km = _attn_inputs(B=1, L=3, S=4, H=2, D=2, Dv=2, seed=1)
    km[0, -1] = False
    args = tuple(x.clone().requires_grad_(True) for x in (q, k, v))
    assert torch.autograd.gradcheck(lambda a, b, c: linear_attention(a, b, c, qm, km), args, eps=1e-6, atol=1e-5)


def test_transformer_ignores_padding():
    torch.manual_seed(0)
    tr = DensePrototypeTransformer(8, 2, ["self", "cross", "self"]).eval()
    fs, fq = torch.randn(1, 6, 8), torch.randn(1, 5, 8)
    ms = torch.tensor([[True] * 4 + [False] * 2])
    mq = torch.tensor([[True] * 5])
    a_s, a_q = tr(fs, fq, ms, mq)
    fs2 = fs.clone()
    fs2[0, 4:] = 100.0  # padding content must not leak into valid points
    b_s, b_q = tr(fs2, fq, ms, mq)
    torch.testing.assert_close(a_s[0, :4], b_s[0, :4])
    torch.testing.assert_close(a_q, b_q)


def test_union_head_with_one_view_is_the_pairs_head_and_ignores_padding():
    """``model.head="union"``: with one support view the query's union is that view, so it is the pairs head
    exactly; with several, padding of any view does not leak into the valid points of the views or the query."""
    torch.manual_seed(0)
    tr = DensePrototypeTransformer(8, 2, ["self", "cross", "self", "cross"]).eval()
    fs, fq = torch.randn(2, 6, 8), torch.randn(2, 5, 8)
    ms = torch.tensor([[True] * 4 + [False] * 2, [True] * 6])
    mq = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    for start in (0, 1):
        p_s, p_q = tr(fs, fq, ms, mq, start=start)
        u_s, u_q = tr.forward_union(fs[:, None], fq, ms[:, None], mq, start=start)
        torch.testing.assert_close(u_s[:, 0], p_s)
        torch.testing.assert_close(u_q, p_q)
    fs3, ms3 = torch.randn(2, 3, 6, 8), torch.rand(2, 3, 6) > 0.3
    a_s, a_q = tr.forward_union(fs3, fq, ms3, mq)
    fs4, fq4 = fs3.clone(), fq.clone()
    fs4[~ms3] = 100.0
    fq4[~mq] = -100.0
    b_s, b_q = tr.forward_union(fs4, fq4, ms3, mq)
    torch.testing.assert_close(a_s[ms3], b_s[ms3])
    torch.testing.assert_close(a_q[mq], b_q[mq])


def _head_and_permuted_views(cfg, episodes, head):
    """A model with ``model.head=head``, a batch of two queries sharing four support views, the same batch with the
    views permuted, and the permutation."""
    c = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, head=head))
    batch = _shared_supports(episodes[:2])
    perm = torch.tensor([2, 0, 3, 1])
    names = [f.name for f in dataclasses.fields(batch) if f.name.startswith("support_") or f.name.startswith("match_")]
    return _model(c).eval(), batch, dataclasses.replace(batch, **{n: getattr(batch, n)[:, perm] for n in names}), perm


def test_union_head_model_views_are_exchangeable_and_cache_equal(cfg, episodes):
    """The union head end to end: permuting the support views permutes the per-view assignments (the query's
    update does not depend on the views' order), the cached supports give the same result, and it trains."""
    model, batch, permuted, perm = _head_and_permuted_views(cfg, episodes, "union")
    with torch.no_grad():
        out = model(batch)
        out_p = model(permuted)
        cached = model(batch, model.encode_supports(batch))
    assert out.log_assign.shape == (2, 4, cfg.data.num_points + 1, cfg.data.num_points + 1)
    torch.testing.assert_close(out_p.log_assign, out.log_assign[:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.log_assign, out.log_assign, atol=1e-4, rtol=1e-4)
    pairs = _model(cfg).eval()
    with torch.no_grad():
        assert not torch.allclose(pairs(batch).log_assign, out.log_assign)  # a different network with k > 1
    model.train()
    loss, _ = matching_loss(model(batch), batch)
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in model.parameters())


def test_oneway_head_shares_views_across_queries_and_ignores_padding():
    """``model.head="oneway"``: the views' side is the self layers alone (a cross layer passes them on unchanged);
    the query's path with one set of views shared by all B queries (G = 1) is the path with a copy per query; and
    padding of views or query does not leak into valid points."""
    torch.manual_seed(0)
    tr = DensePrototypeTransformer(8, 2, ["self", "cross", "self", "cross"]).eval()
    fs, ms = torch.randn(3, 6, 8), torch.rand(3, 6) > 0.3  # k = 3 views
    fq, mq = torch.randn(2, 5, 8), torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    sources, final = tr.support_path(fs, ms)
    ref = fs
    for layer in (tr.layers[0], tr.layers[2]):
        ref = layer(ref, ref, ms, ms)
    torch.testing.assert_close(final, ref)
    torch.testing.assert_close(sources[0], tr.layers[0](fs, fs, ms, ms))
    torch.testing.assert_close(sources[1], ref)
    shared = tr.query_path(fq, mq, [t[None] for t in sources], ms[None])
    copies = tr.query_path(fq, mq, [t[None].expand(2, -1, -1, -1) for t in sources], ms[None].expand(2, -1, -1))
    torch.testing.assert_close(shared, copies)
    one = tr.query_path(fq[1:], mq[1:], [t[None] for t in sources], ms[None])
    torch.testing.assert_close(one, shared[1:])
    fs2, fq2 = fs.clone(), fq.clone()
    fs2[~ms], fq2[~mq] = 100.0, -100.0
    s2, f2 = tr.support_path(fs2, ms)
    torch.testing.assert_close(f2[ms], final[ms])
    b = tr.query_path(fq2, mq, [t[None] for t in s2], ms[None])
    torch.testing.assert_close(b[mq], shared[mq])


def test_oneway_head_model_supports_do_not_see_the_query_and_cache_equal(cfg, episodes):
    """The oneway head end to end: the support descriptors are the same whatever the query, permuting the views
    permutes the assignments, the cached object (whole support side once) gives the same result, and it trains."""
    model, batch, permuted, perm = _head_and_permuted_views(cfg, episodes, "oneway")
    with torch.no_grad():
        out = model(batch)
        out_p = model(permuted)
        cache = model.encode_supports(batch)
        cached = model(batch, cache)
    assert cache.oneway is not None and len(cache.oneway[0]) == 1  # one cross layer in the tiny preset
    assert out.log_assign.shape == (2, 4, cfg.data.num_points + 1, cfg.data.num_points + 1)
    torch.testing.assert_close(out.support_desc[0], out.support_desc[1])  # two queries, the same prototypes
    assert not torch.allclose(out.query_desc[0], out.query_desc[1])
    torch.testing.assert_close(out_p.log_assign, out.log_assign[:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.log_assign, out.log_assign, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.support_desc, out.support_desc, atol=1e-5, rtol=1e-5)
    model.train()
    loss, _ = matching_loss(model(batch), batch)
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in model.parameters())


# ---------------------------------------------------------------------------------------------------- Sinkhorn
def test_sinkhorn_marginals_with_dustbin_and_masks():
    g = torch.Generator().manual_seed(0)
    scores = torch.randn(2, 3, 7, 6, generator=g) * 3
    ms = torch.ones(2, 3, 7, dtype=torch.bool)
    mq = torch.ones(2, 3, 6, dtype=torch.bool)
    ms[0, 1, 5:] = False
    mq[0, 1, 4:] = False
    ms[1, 2, 1:] = False  # a single valid support point
    mq[1, 0, :] = False
    mq[1, 0, 0] = True
    P = log_optimal_transport(scores, torch.tensor(0.5), 200, ms, mq).exp()  # (2, 3, 8, 7)
    m, n = ms.sum(-1).float(), mq.sum(-1).float()
    rows = P.sum(-1)  # (2, 3, 8)
    cols = P.sum(-2)  # (2, 3, 7)
    exp_rows = torch.cat([ms.float(), n[..., None]], -1)
    exp_cols = torch.cat([mq.float(), m[..., None]], -1)
    torch.testing.assert_close(rows, exp_rows, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cols, exp_cols, atol=1e-4, rtol=1e-4)
    assert (P[..., :-1, :][~ms] == 0).all() and (P.transpose(-1, -2)[..., :-1, :][~mq] == 0).all()


def test_sinkhorn_checkpointing_gives_the_same_values_and_gradients():
    g = torch.Generator().manual_seed(1)
    s1 = torch.randn(3, 5, 4, generator=g, requires_grad=True)
    s2 = s1.detach().clone().requires_grad_(True)
    a1, a2 = torch.tensor(1.0, requires_grad=True), torch.tensor(1.0, requires_grad=True)
    mask = torch.tensor([[True] * 5, [True] * 3 + [False] * 2, [True] * 5])
    w = torch.randn(3, 6, 5, generator=g)
    o1 = log_optimal_transport(s1, a1, 10, mask, None)
    o2 = log_optimal_transport(s2, a2, 10, mask, None, use_checkpoint=True)
    torch.testing.assert_close(o1, o2)
    (o1.clamp(min=-50) * w).sum().backward()
    (o2.clamp(min=-50) * w).sum().backward()
    torch.testing.assert_close(s1.grad, s2.grad)
    torch.testing.assert_close(a1.grad, a2.grad)
    assert torch.isfinite(s1.grad).all()


def test_sinkhorn_fast_paths_are_the_reference_ops_bit_for_bit():
    """The set-up's shortcuts change no bit: ``_fill_rows_cols_`` is ``masked_fill`` with the outer-product mask
    (any leading shape, none; both of its ways), ``_masked_exp_`` is ``exp`` then ``masked_fill(~ok, 0)`` also
    where ``exp`` is denormal or 0 (inputs down to -1e4, the masked entries' ``NEG``), and the Sinkhorn without
    autograd (its matrix written once, its output summed in place, the mask work skipped when nothing is padded)
    returns what it returns with autograd, masked or not."""
    import trainer.model.matching as mt

    g = torch.Generator().manual_seed(11)
    for lead in ((), (3,), (2, 3)):
        R, C = 37, 29
        x = torch.randn(*lead, R, C, generator=g) * 40 - 60
        x.view(-1)[torch.randint(0, x.numel(), (x.numel() // 7,), generator=g)] = mt.NEG
        x.view(-1)[torch.randint(0, x.numel(), (x.numel() // 7,), generator=g)] = -88.5  # a denormal exp
        row_ok, col_ok = torch.rand(*lead, R, generator=g) > 0.2, torch.rand(*lead, C, generator=g) > 0.3
        ok = row_ok[..., :, None] & col_ok[..., None, :]
        for by_index in (True, False):  # the CPU's integer indices, the GPU's mask
            assert torch.equal(mt._fill_rows_cols_(x.clone(), row_ok, col_ok, -7.0, by_index), x.masked_fill(~ok, -7.0))
        ref = x.exp().masked_fill(~ok, 0.0)
        assert (ref[ok] == 0).any() and ((ref > 0) & (ref < torch.finfo(torch.float32).tiny)).any()
        assert torch.equal(mt._masked_exp_(x.clone(), row_ok, col_ok).view(torch.int32), ref.view(torch.int32))
    for padded in (True, False):
        sc = torch.randn(4, 6, 40, 33, generator=g) * 6
        ms, mq = torch.rand(4, 6, 40, generator=g) > 0.2 * padded, torch.rand(4, 6, 33, generator=g) > 0.3 * padded
        for impl in ("matvec", "log"):
            with torch.no_grad():
                fast = log_optimal_transport(sc, torch.tensor(0.6), 10, ms, mq, impl=impl)
            ref = log_optimal_transport(sc.clone().requires_grad_(True), torch.tensor(0.6), 10, ms, mq, impl=impl)
            assert torch.equal(fast.view(torch.int32), ref.detach().view(torch.int32)), (padded, impl)
    # Nothing padded: the shortcut that skips the mask work gives the general path's bits, values and gradients.
    sc = torch.randn(3, 4, 40, 33, generator=g) * 6
    ms, mq = torch.ones(3, 4, 40, dtype=torch.bool), torch.ones(3, 4, 33, dtype=torch.bool)
    runs = []
    for shortcut in (True, False):
        with pytest.MonkeyPatch.context() as mp:
            if not shortcut:
                mp.setattr(mt, "_all_live", lambda mask: False)
            s = sc.clone().requires_grad_(True)
            out = log_optimal_transport(s, torch.tensor(0.6), 10, ms, mq, impl="matvec")
            (out.clamp(min=-50) * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
            runs.append((out.detach(), s.grad, predict_matches(out.detach(), 0.0, ms, mq)))
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a, b)


def test_matvec_sinkhorn_equals_the_log_space_one_values_gradients_and_masks(monkeypatch):
    """``impl="matvec"`` (one exp, matrix-vector products) is the same assignment as SuperGlue's log-space
    iterations: values on live entries to float32 rounding, probability 0 where masked, the same gradients, the same
    mutual argmax; scores spread too far for it fall back to the log-space iterations (identical output)."""
    import trainer.model.matching as mt

    g = torch.Generator().manual_seed(2)
    s1 = (torch.randn(2, 5, 33, 29, generator=g) * 4).requires_grad_(True)
    s2 = s1.detach().clone().requires_grad_(True)
    a1, a2 = torch.tensor(0.8, requires_grad=True), torch.tensor(0.8, requires_grad=True)
    ms = torch.rand(2, 5, 33, generator=g) > 0.2
    mq = torch.rand(2, 5, 29, generator=g) > 0.3
    ms[0, 1] = False  # a pair without support points
    mq[1, 3] = False  # and one without query points
    o1 = log_optimal_transport(s1, a1, 20, ms, mq)
    o2 = log_optimal_transport(s2, a2, 20, ms, mq, impl="matvec")
    live = o1 > -1000
    assert torch.equal(live, o2 > -1000) and torch.isfinite(o2).all()
    torch.testing.assert_close(o2[live], o1[live], atol=1e-4, rtol=0)
    assert (o2[~live].exp() == 0).all()
    P1, P2 = o1.exp(), o2.exp()
    torch.testing.assert_close(P2.sum(-1), P1.sum(-1), atol=1e-4, rtol=1e-4)  # the marginals
    pred1 = predict_matches(o1.detach(), 0.0, ms, mq)
    pred2 = predict_matches(o2.detach(), 0.0, ms, mq)
    assert torch.equal(pred1, pred2)
    w = torch.randn(*o1.shape, generator=g)
    (o1.clamp(min=-50) * w).sum().backward()
    (o2.clamp(min=-50) * w).sum().backward()
    torch.testing.assert_close(s2.grad, s1.grad, atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(a2.grad, a1.grad, atol=1e-3, rtol=1e-3)
    # scores spread over ~200 nats (a confident model's): still the same assignment
    wide = torch.randn(1, 12, 10, generator=g) * 30
    lw, mw = log_optimal_transport(wide, torch.tensor(0.0), 10), log_optimal_transport(wide, torch.tensor(0.0), 10,
                                                                                        impl="matvec")
    assert torch.equal(predict_matches(lw, 0.0), predict_matches(mw, 0.0))
    torch.testing.assert_close(mw.exp(), lw.exp(), atol=1e-5, rtol=0)
    # a sum below the underflow guard: the log-space iterations' output, exactly
    assert mt._sinkhorn_matvec(*_sinkhorn_inputs(wide), 10) is not None
    monkeypatch.setattr(mt, "_MATVEC_MIN_SUM", 1e30)
    assert mt._sinkhorn_matvec(*_sinkhorn_inputs(wide), 10) is None
    assert torch.equal(log_optimal_transport(wide, torch.tensor(0.0), 10, impl="matvec"), lw)
    with pytest.raises(ValueError, match="impl"):
        log_optimal_transport(wide, torch.tensor(0.0), 10, impl="exp")


def test_matvec_sinkhorn_backward_is_autograd_through_the_log_space_iterations():
    """The analytic backward of the matrix-product iterations (``_MatvecSinkhorn``: one (M+1, 2T) x (2T, N+1)
    product instead of a stored matrix per iteration) is the gradient of SuperGlue's log-space iterations, in float64
    to 1e-9 on every live entry, with masked rows and columns (whose ``u``/``v`` depend on the other side through a
    soft-max)."""
    import trainer.model.matching as mt

    g = torch.Generator().manual_seed(5)
    B, M, N, T = 3, 7, 6, 6
    ms = torch.ones(B, M, dtype=torch.bool)
    mq = torch.ones(B, N, dtype=torch.bool)
    ms[0, 2] = ms[1, 5] = False
    mq[0, 1] = mq[2, 0] = mq[2, 4] = False
    one = torch.ones(B, 1, dtype=torch.bool)
    row_ok, col_ok = torch.cat([ms, one], -1), torch.cat([mq, one], -1)
    ok = row_ok[..., :, None] & col_ok[..., None, :]
    scores = torch.randn(B, M + 1, N + 1, generator=g, dtype=torch.float64) * 2
    Z0 = scores.masked_fill(~ok, mt.NEG)
    m, n = ms.sum(-1).double(), mq.sum(-1).double()
    norm = -torch.log(m + n)
    log_mu = torch.cat([torch.where(ms, norm[:, None], torch.full_like(norm[:, None], mt.NEG)),
                        (torch.log(n) + norm)[:, None]], -1)
    log_nu = torch.cat([torch.where(mq, norm[:, None], torch.full_like(norm[:, None], mt.NEG)),
                        (torch.log(m) + norm)[:, None]], -1)
    w_u, w_v = torch.randn(B, M + 1, generator=g, dtype=torch.float64), torch.randn(B, N + 1, generator=g,
                                                                                    dtype=torch.float64)
    Z1 = Z0.clone().requires_grad_(True)
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(T):
        u, v = mt._sinkhorn_step(Z1, u, v, log_mu, log_nu)
    ((u * w_u).sum() + (v * w_v).sum()).backward()
    Z2 = Z0.clone().requires_grad_(True)
    u2, v2 = mt._sinkhorn_matvec(Z2, ok, log_mu, log_nu, T)
    ((u2 * w_u).sum() + (v2 * w_v).sum()).backward()
    torch.testing.assert_close(u2, u.detach(), atol=1e-9, rtol=0)
    torch.testing.assert_close(v2, v.detach(), atol=1e-9, rtol=0)
    # Live entries: the same gradient. Masked ones are constants (``log_optimal_transport`` masked_fills them, so
    # no gradient reaches the scores there); the log-space iterations' gradient on them is that of a NEG row.
    torch.testing.assert_close(Z2.grad[ok], Z1.grad[ok], atol=1e-9, rtol=0)
    assert Z2.grad[~ok].abs().max() == 0 and Z2.grad[ok].abs().max() > 1e-3


def _sinkhorn_inputs(scores):
    """Z, mask and log-marginals as ``log_optimal_transport`` builds them, for a mask-free (1, M, N) problem."""
    M, N = scores.shape[-2:]
    Z = torch.cat([torch.cat([scores, torch.zeros(1, M, 1)], -1), torch.zeros(1, 1, N + 1)], -2)
    norm = -torch.log(torch.tensor(float(M + N)))
    log_mu = torch.cat([torch.full((1, M), float(norm)), (torch.log(torch.tensor(float(N))) + norm).reshape(1, 1)], -1)
    log_nu = torch.cat([torch.full((1, N), float(norm)), (torch.log(torch.tensor(float(M))) + norm).reshape(1, 1)], -1)
    return Z, torch.ones(1, M + 1, N + 1, dtype=torch.bool), log_mu, log_nu


def test_predict_matches_mutual_and_threshold():
    # 3 support x 3 query: 0<->1 confident, 1 -> 2 but 2's best is 2 (not mutual), 2<->2 weak.
    P = torch.full((4, 4), 1e-3)
    P[0, 1] = 0.9
    P[1, 2] = 0.5
    P[2, 2] = 0.6
    P[2, 3] = 0.3
    pred = predict_matches(P.log(), 0.2)
    assert pred.tolist() == [1, -1, 2]
    assert predict_matches(P.log(), 0.7).tolist() == [1, -1, -1]
    assert predict_matches(P.log(), 0.2, valid_support=torch.tensor([False, True, True])).tolist() == [-1, -1, 2]
    assert invert_matches(pred, 3).tolist() == [-1, 0, 2]
    assert predict_matches(torch.full((4, 4), NEG), 0.1).tolist() == [-1, -1, -1]
    # top_k keeps the most probable of the matches that pass the rule, per pair (here per batch row).
    assert predict_matches(P.log(), 0.2, top_k=1).tolist() == [1, -1, -1]
    assert predict_matches(P.log(), 0.2, top_k=5).tolist() == [1, -1, 2]
    assert predict_matches(torch.stack([P, P.flip(0)]).log(), 0.0, top_k=1).tolist() == [[1, -1, -1], [-1, 2, -1]]


def test_predict_matches_by_another_probability():
    """``query_prob`` (a probability per query point of its best support point, e.g. the views' consensus) replaces
    ``P_ij`` in the threshold and the top-k ranking; the mutual rule stays the assignment's."""
    P = torch.full((4, 4), 1e-3)
    P[0, 1], P[1, 2], P[2, 2], P[2, 3] = 0.9, 0.5, 0.6, 0.3  # mutual: 0 <-> 1 and 2 <-> 2, as above
    qp = torch.tensor([0.0, 0.1, 0.9])
    assert predict_matches(P.log(), 0.2, query_prob=qp).tolist() == [-1, -1, 2]
    assert predict_matches(P.log(), 0.05, query_prob=qp).tolist() == [1, -1, 2]
    assert predict_matches(P.log(), 0.0, top_k=1, query_prob=qp).tolist() == [-1, -1, 2]  # ranked by qp, not P


def _log(p):
    return torch.as_tensor(p, dtype=torch.float32).clamp(min=1e-30).log()


def test_view_consensus_worked_by_hand():
    """Two views in one object frame (x axis, metres), radius 1 cm. View 0's points at 0, 10, 20 cm, view 1's at
    0.5, 20, 50 cm. Query 0: view 0 puts 0.6 on 0 cm, view 1 0.5 on 0.5 cm -> both views' best partners are the same
    place, consensus (0.6 + 0.5) / 2. Query 1: view 0 puts 0.5 on 20 cm, view 1 0.4 on its 20 cm -> (0.5 + 0.4) / 2
    for both. A view's mass elsewhere (or on the dustbin) adds nothing; an invalid point holds no mass."""
    X = torch.tensor([[[0.0, 0, 0], [0.10, 0, 0], [0.20, 0, 0]], [[0.005, 0, 0], [0.20, 0, 0], [0.50, 0, 0]]])[None]
    A = torch.zeros(1, 2, 4, 3)  # (B, k, M+1, N+1), the dustbin row / column ignored
    A[0, 0, :3, 0] = torch.tensor([0.6, 0.1, 0.1])
    A[0, 1, :3, 0] = torch.tensor([0.5, 0.1, 0.1])
    A[0, 0, :3, 1] = torch.tensor([0.05, 0.05, 0.5])
    A[0, 1, :3, 1] = torch.tensor([0.0, 0.4, 0.0])
    partner, prob = view_consensus(_log(A), X, 0.01)
    assert partner.tolist() == [[[0, 2], [0, 1]]]
    assert torch.allclose(prob, torch.tensor([[[0.55, 0.45], [0.55, 0.45]]]), atol=1e-6)
    # One view alone: its own mass within the radius of its partner.
    p1 = view_consensus(_log(A[:, :1]), X[:, :1], 0.01)[1]
    assert torch.allclose(p1, torch.tensor([[[0.6, 0.5]]]), atol=1e-6)
    # View 1's point at 0.5 cm invalid: it is no partner and holds no mass (query 0 of view 1 -> its next best).
    vs = torch.tensor([[[True, True, True], [False, True, True]]])
    partner, prob = view_consensus(_log(A), X, 0.01, vs)
    assert partner[0, 0].tolist() == [0, 2] and partner[0, 1, 1] == 1 and partner[0, 1, 0] != 0
    assert prob[0, 0, 0] == pytest.approx(0.3, abs=1e-6) and prob[0, 0, 1] == pytest.approx(0.45, abs=1e-6)


def test_view_consensus_is_invariant_to_the_object_frame_and_the_view_order():
    """Distances in the object frame only: one rigid motion of every support point, or the views in another order
    (their results permuted alike), change nothing; a radius of 0 leaves each partner's own mass / k (points
    in general position)."""
    g = torch.Generator().manual_seed(0)
    B, k, M, N = 2, 5, 12, 9
    X = torch.rand(B, k, M, 3, generator=g) * 0.1
    logits = torch.randn(B, k, M + 1, N + 1, generator=g) * 2
    log_P = logits.log_softmax(dim=-2)  # each column sums to 1 over the support points and the dustbin
    r = torch.tensor([0.02, 0.03])
    partner, prob = view_consensus(log_P, X, r)
    th = torch.tensor(0.7)
    R = torch.tensor([[torch.cos(th), -torch.sin(th), 0.0], [torch.sin(th), torch.cos(th), 0.0], [0.0, 0.0, 1.0]])
    p2, q2 = view_consensus(log_P, X @ R.T + torch.tensor([0.3, -0.1, 2.0]), r)
    assert torch.equal(p2, partner) and torch.allclose(q2, prob, atol=1e-6)
    perm = torch.tensor([3, 0, 4, 1, 2])
    p3, q3 = view_consensus(log_P[:, perm], X[:, perm], r)
    assert torch.equal(p3, partner[:, perm]) and torch.allclose(q3, prob[:, perm], atol=1e-6)
    own = log_P[..., :M, :N].exp().gather(2, partner[:, :, None]).squeeze(2) / k
    assert torch.allclose(view_consensus(log_P, X, 0.0)[1], own, atol=1e-6)
    assert bool((prob >= own - 1e-7).all()) and bool((prob <= 1 + 1e-6).all())


def test_torch_ground_truth_equals_numpy_matcher():
    rng = np.random.default_rng(0)
    ps, pq = rng.normal(size=(2, 40, 3)), rng.normal(size=(2, 50, 3))
    vs, vq = rng.random((2, 40)) > 0.2, rng.random((2, 50)) > 0.3
    s2q, q2s = mutual_nearest_matches_torch(torch.tensor(ps), torch.tensor(pq), torch.tensor([0.4, 0.6]),
                                            torch.tensor(vs), torch.tensor(vq))
    for b, thr in enumerate((0.4, 0.6)):
        e_s2q, e_q2s = mutual_nearest_matches(ps[b], pq[b], thr, valid_support=vs[b], valid_query=vq[b])
        assert s2q[b].tolist() == e_s2q.tolist() and q2s[b].tolist() == e_q2s.tolist()
        assert (e_s2q >= 0).sum() > 3


def test_subset_ground_truth_and_metrics(cfg, datasets):
    _, test = datasets
    batch = collate([test[0], test[1]])  # no augmentation: the episode's ground truth is exact
    N = cfg.data.num_points
    s2q, _ = ground_truth_matches(batch, N)
    assert torch.equal(s2q, batch.match_s2q)
    M = N // 2
    sub, _ = ground_truth_matches(batch, M)
    q_obj = query_points_object_frame(batch).numpy()
    vq = (batch.query_valid & batch.query_on_obj).numpy()
    for b in range(2):
        for v in range(cfg.data.k_support):
            e, _ = mutual_nearest_matches(batch.support_points[b, v, :M].numpy(), q_obj[b, :M],
                                          float(batch.corr_threshold_m[b]),
                                          valid_support=batch.support_valid[b, v, :M].numpy(),
                                          valid_query=vq[b, :M])
            assert sub[b, v].tolist() == e.tolist()
    qo = query_points_object_frame(batch)
    perfect = match_counts(s2q, s2q, batch.support_points, qo, batch.corr_threshold_m)
    assert perfect.precision == 1.0 and perfect.recall == 1.0 and perfect.precision_exact == 1.0 and perfect.gt > 0
    none = match_counts(torch.full_like(s2q, -1), s2q, batch.support_points, qo, batch.corr_threshold_m)
    assert none.predicted == 0 and none.recall == 0.0


def test_balanced_loss_weights_matched_and_dustbin_terms(cfg, episodes):
    from trainer.geometry.correspondence import assignment_nll

    batch = collate(episodes[:2])
    with torch.no_grad():
        out = _model(cfg)(batch)
    plain, gt = matching_loss(out, batch)
    B, k, N = gt.shape
    vq = batch.query_valid[:, None].expand(B, k, N)
    torch.testing.assert_close(plain, assignment_nll(out.log_assign, batch.match_s2q, batch.match_q2s,
                                                     batch.support_valid, vq).mean())
    # By hand: gather every term's log-probability, average matched and dustbin terms separately.
    lp, s2q, q2s, vs = out.log_assign, batch.match_s2q, batch.match_q2s, batch.support_valid
    col = torch.where(s2q >= 0, s2q, torch.full_like(s2q, N))
    rows = lp[..., :N, :].gather(-1, col[..., None])[..., 0]  # (B, k, N)
    pos = -rows[vs & (s2q >= 0)].mean()
    neg = -torch.cat([rows[vs & (s2q < 0)], lp[..., N, :N][vq & (q2s < 0)]]).mean()
    torch.testing.assert_close(matching_loss(out, batch, 0.75)[0], 0.75 * pos + 0.25 * neg)


def test_unmatched_margin_leaves_the_ignore_band_out_of_the_loss(cfg, episodes):
    """SuperGlue's ignore band, checked against a KD-tree: unmatched points near the other view are no dustbin term."""
    from scipy.spatial import cKDTree

    from trainer.geometry.correspondence import assignment_nll

    batch = collate(episodes[:2])
    with torch.no_grad():
        out = _model(cfg)(batch)
    s2q, q2s = batch.match_s2q, batch.match_q2s
    B, k, N = s2q.shape
    none_s, none_q = ambiguous_unmatched(batch, s2q, q2s, N, 1.0)
    assert not none_s.any() and not none_q.any()
    torch.testing.assert_close(matching_loss(out, batch, 0.0, 1.0)[0], matching_loss(out, batch)[0])
    margin = 2.0
    amb_s, amb_q = ambiguous_unmatched(batch, s2q, q2s, N, margin)
    qo = query_points_object_frame(batch).numpy()
    on_q = (batch.query_valid & batch.query_on_obj).numpy()
    for b in range(B):
        r = margin * float(batch.corr_threshold_m[b])
        for v in range(k):
            sp, vs = batch.support_points[b, v].numpy(), batch.support_valid[b, v].numpy()
            d_s = cKDTree(qo[b][on_q[b]]).query(sp)[0]  # nearest on-object query point
            d_q = cKDTree(sp[vs]).query(qo[b])[0]  # nearest valid support point
            far_s, far_q = np.abs(d_s - r) > 1e-6, np.abs(d_q - r) > 1e-6  # float32 vs float64: skip the rim
            np.testing.assert_array_equal(amb_s[b, v].numpy()[far_s], ((s2q[b, v].numpy() < 0) & (d_s <= r))[far_s])
            np.testing.assert_array_equal(amb_q[b, v].numpy()[far_q],
                                          ((q2s[b, v].numpy() < 0) & on_q[b] & (d_q <= r))[far_q])
    assert amb_s.any() and amb_q.any(), "the episodes should have points in the band"
    assert not (amb_s & (s2q >= 0)).any() and not (amb_q & (q2s >= 0)).any()  # matches are never ignored
    vq = batch.query_valid[:, None].expand(B, k, N)
    want = assignment_nll(out.log_assign, s2q, q2s, batch.support_valid & ~amb_s, vq & ~amb_q).mean()
    torch.testing.assert_close(matching_loss(out, batch, 0.0, margin)[0], want)


def test_radius_positives_count_every_correct_partner(cfg, episodes):
    """``positives="radius"``: a matched support point's term is the assignment mass on the on-object query points
    within the correspondence radius of its true position (checked point by point with numpy distances)."""
    from trainer.model.net import radius_positive_rows

    batch = collate(episodes[:2])
    with torch.no_grad():
        out = _model(cfg)(batch)
    s2q = batch.match_s2q
    B, k, N = s2q.shape
    rows = radius_positive_rows(out, batch, s2q)
    qo = query_points_object_frame(batch).double().numpy()
    on_q = (batch.query_valid & batch.query_on_obj).numpy()
    lp = out.log_assign.double().numpy()
    more = 0
    for b in range(B):
        r = float(batch.corr_threshold_m[b])
        for v in range(k):
            sp = batch.support_points[b, v].double().numpy()
            for i in np.flatnonzero(s2q[b, v].numpy() >= 0):
                d = np.linalg.norm(qo[b] - sp[i], axis=-1)
                near = on_q[b] & (d <= r + 1e-6)
                near[int(s2q[b, v, i])] = True
                more += near.sum() > 1
                want = np.log(np.exp(lp[b, v, i, :N][near]).sum())
                assert abs(float(rows[b, v, i]) - want) < 1e-3
    assert more > 0, "some matched points should have more than one correct partner"
    # The loss: radius rows replace the partner's entry; mass on other correct partners lowers the loss.
    exact = matching_loss(out, batch, 0.5)[0]
    radius = matching_loss(out, batch, 0.5, positives="radius")[0]
    assert radius < exact
    pos = batch.support_valid & (s2q >= 0)
    neg = matching_loss(out, batch, 0.5)[0] * 2 - (-(out.log_assign[..., :N, :].gather(
        -1, s2q.clamp(min=0)[..., None])[..., 0])[pos].mean())
    torch.testing.assert_close(radius, 0.5 * (-rows[pos].mean()) + 0.5 * neg, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="positives"):
        matching_loss(out, batch, 0.5, positives="nearest")


def test_match_points_subset_model(cfg, episodes):
    c = load_config("tiny", {"model": {"match_points": 100}})
    model = _model(c)
    batch = collate(episodes[:2])
    out = model(batch)
    assert out.log_assign.shape[-2:] == (101, 101)
    loss, gt = matching_loss(out, batch)
    assert gt.shape == (2, c.data.k_support, 100) and torch.isfinite(loss)
    assert out.predict(0.2).shape == (2, c.data.k_support, c.data.num_points)


# ---------------------------------------------------------------------------------------------------- overfit
def test_overfits_one_episode(episodes):
    """The tiny network memorises one fixed episode: the loss falls >= 5x and match precision reaches >= 0.9.

    Attention and matching on 128 of the 256 points per view (``model.match_points``) halve the step time; the
    backbone still sees every point.
    """
    cfg = load_config("tiny", ["model.match_points=128"])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = collate(episodes[:1])
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    first = None
    for step in range(400):
        out = model(batch)
        loss, gt = matching_loss(out, batch)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        first = float(loss.detach()) if first is None else first
        if step >= 100 and step % 20 == 0:
            with torch.no_grad():
                out = model(batch)
                loss, gt = matching_loss(out, batch)
                c = batch_match_counts(out, batch, gt, cfg.model.match_threshold)
            if float(loss) * 5 <= first and c.precision >= 0.9 and c.recall >= 0.5:
                break
    assert c.gt >= 30, "the episode should have enough ground-truth matches to mean something"
    assert float(loss) * 5 <= first, (first, float(loss))
    assert c.precision >= 0.9, c.summary()
    assert math.isfinite(float(loss))


def test_match_precision_report_partitions_the_matches_and_ranks_them(datasets, cfg, capsys):
    """``python -m trainer.eval.match_precision``'s counts: categories partition the matches (primitive / other),
    the top-100 % row is every match, the thresholds keep nested subsets, and every precision is correct/predicted."""
    from trainer.eval.match_precision import PRIMITIVES, match_precision
    from trainer.model.net import build_model

    _, test = datasets
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    cats = {o: ("box" if o % 2 else "duck") for o in range(100)}
    r = match_precision(model, test, cats, episodes=4, thresholds=(0.0, 0.01, 0.5), fractions=(0.5, 1.0))
    by = r["by_category"]
    ok, n = by["all"]
    assert n > 0 and 0 <= ok <= n
    assert by.get("primitive", (0, 0))[1] + by.get("other", (0, 0))[1] == n
    assert sum(v[1] for c, v in by.items() if c not in ("all", "primitive", "other")) == n
    assert all((c in PRIMITIVES) == (c == "box") for c in by if c not in ("all", "primitive", "other"))
    (f_half, _, _, n_half), (f_all, pmin, prec_all, n_all) = r["top"]
    assert n_all == n and prec_all == pytest.approx(ok / n) and pmin >= 0 and n_half == round(n / 2)
    counts = [m for _, m, _ in r["above"]]
    assert counts[0] == n and counts[0] >= counts[1] >= counts[2]
    # Pooled over the partner's neighbours within the radius (the partner among them): never below the match's own
    # probability (more matches above every threshold), and a partner has itself at least within the radius.
    pooled = [m for _, m, _ in r["pooled_above"]]
    assert pooled[0] == n and pooled[0] >= pooled[1] >= pooled[2]
    assert all(a >= b for a, b in zip(pooled, counts, strict=True))
    # The k views' consensus of every mutual match: its own view gives it mass, so every match is above 0.
    cons = [m for _, m, _ in r["consensus_above"]]
    assert cons[0] == n and cons[0] >= cons[1] >= cons[2] and r["k"] == cfg.data.k_support
    med, mean = r["partners_within_radius"]
    assert 1 <= med and 1 <= mean


def test_consensus_probability_thresholds_the_same_mutual_matches(datasets, cfg):
    """``model.match_probability="consensus"``: the same network and mutual matches, thresholded by the views'
    consensus (``view_consensus`` of the episode's support points and radius) instead of each pair's own entry; at
    threshold 0 exactly the pair rule's matches (every mutual match's own view gives it mass), above it a subset."""
    from trainer.model.net import build_model

    train, _ = datasets
    b = collate([train[i] for i in range(2)])
    torch.manual_seed(0)
    pair = build_model(cfg).eval()
    cons_cfg = dataclasses.replace(cfg.model, match_probability="consensus")
    cons = build_model(cons_cfg).eval()
    cons.load_state_dict(pair.state_dict())
    with torch.no_grad():
        op, oc = pair(b), cons(b)
    assert torch.equal(op.log_assign, oc.log_assign)
    assert torch.equal(op.predict(0.0), oc.predict(0.0))
    M = oc.match_points
    want = predict_matches(oc.log_assign, 0.01, oc.support_valid, oc.query_valid[:, None].expand_as(oc.support_valid),
                           query_prob=view_consensus(oc.log_assign, b.support_points[:, :, :M], b.corr_threshold_m,
                                                     oc.support_valid)[1])
    got = oc.predict(0.01)
    assert torch.equal(got[..., :M], want) and bool(((got >= 0) <= (op.predict(0.0) >= 0)).all())
    with pytest.raises(ConfigError, match="match_probability"):
        dataclasses.replace(cfg.model, match_probability="views").validate()


def test_pooled_within_radius_sums_the_row_over_the_live_points_near_the_partner():
    """Worked by hand: query points at x = 0, 1, 2.5, 10 cm (the third not live), radius 1.5 cm. A match to the first
    pools points 0 and 1; to the second, 0 and 1 (2 is within 1.5 but not live); to the fourth, itself alone."""
    from trainer.eval.match_precision import pooled_within_radius

    q = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.025, 0, 0], [0.10, 0, 0]])
    live = torch.tensor([True, True, False, True])
    assign = torch.tensor([[[0.30, 0.20, 0.40, 0.05], [0.10, 0.50, 0.25, 0.05], [0.02, 0.03, 0.05, 0.60]]])
    partner = torch.tensor([[0, 1, 3]])
    pool, count = pooled_within_radius(assign, partner, q, live, 0.015)
    assert torch.allclose(pool, torch.tensor([[0.50, 0.60, 0.60]])) and count.tolist() == [[2, 2, 1]]
    pool0, count0 = pooled_within_radius(assign, partner, q, live, 0.0)  # radius 0: the match's own probability
    own = assign[0].gather(-1, partner[0, :, None])[:, 0][None]
    assert torch.allclose(pool0, own) and count0.tolist() == [[1, 1, 1]]
