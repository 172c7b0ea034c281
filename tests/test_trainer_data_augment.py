"""Online texture blending through the UV pass (FS6D §3.2) and box-cage deformation (``trainer.data.augment``)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from generator.core.conventions import make_T, quat_to_matrix, transform_points  # noqa: E402
from trainer.data.augment import (  # noqa: E402
    TextureBank,
    apply_uv_texture,
    blend_episode_textures,
    deform_camera_points,
    deform_normals,
    deform_object_points,
    denormalize_rgb,
    normalize_rgb,
    sample_axis_scales,
)

pytestmark = pytest.mark.torch

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _texture(Ht=4, Wt=5):
    # Texel (i, j) has colour (i / 10, j / 10, 0.5): distinct, easy to read back.
    i, j = np.meshgrid(np.arange(Ht), np.arange(Wt), indexing="ij")
    return torch.tensor(np.stack([i / 10, j / 10, np.full_like(i, 0.5, dtype=float)]), dtype=torch.float32)


def _texel_uv(i, j, Ht=4, Wt=5):
    """uv of texel (row i, column j)'s centre under the OBJ convention: v = 0 at the BOTTOM row."""
    return (j + 0.5) / Wt, 1.0 - (i + 0.5) / Ht


@pytest.mark.parametrize("device", DEVICES)
def test_outside_mask_unchanged_inside_from_texture_at_uv(device):
    g = torch.Generator().manual_seed(0)
    B, H, W = 2, 6, 7
    rgb = torch.rand(B, 3, H, W, generator=g)
    mask = torch.rand(B, H, W, generator=g) > 0.4
    ii = torch.randint(0, 4, (B, H, W), generator=g)
    jj = torch.randint(0, 5, (B, H, W), generator=g)
    u, v = _texel_uv(ii.double(), jj.double())
    uv = torch.stack([u, v], dim=-1).float()
    tex = _texture()[None].expand(B, -1, -1, -1).contiguous()
    out = apply_uv_texture(rgb.to(device), uv.to(device), mask.to(device), tex.to(device)).cpu()
    m = mask.unsqueeze(1).expand_as(rgb)
    assert torch.equal(out[~m], rgb[~m])  # bit for bit
    expected = torch.stack([ii / 10, jj / 10, torch.full_like(ii, 0.5, dtype=torch.float64)], dim=1).float()
    torch.testing.assert_close(out[m], expected[m], atol=1e-5, rtol=0)


def test_v_is_up_and_u_wraps():
    tex = _texture()[None]
    uv = torch.tensor([[[[0.1, 0.99], [0.1, 0.01], [1.1, 0.99], [-0.9, 0.01]]]])  # (1, 1, 4, 2)
    out = apply_uv_texture(torch.zeros(1, 3, 1, 4), uv, torch.ones(1, 1, 4, dtype=torch.bool), tex)
    rows = (out[0, 0, 0] * 10).round().tolist()  # red channel = texel row / 10
    cols = (out[0, 1, 0] * 10).round().tolist()
    assert rows == [0, 3, 0, 3]  # v near 1 -> top row (0); v near 0 -> bottom row (Ht - 1)
    assert cols == [0, 0, 0, 0]  # u = 0.1, 1.1 and -0.9 are the same column (tiling)


def test_matches_the_fake_renderers_texel_lookup():
    # generator.testing.fake_renderer looks textures up as texel (floor((1 - v) * Ht), floor(u * Wt)): same convention.
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(16, 16, 3), dtype=np.uint8)
    bank = TextureBank([img], size=16)
    i, j = rng.integers(0, 16, 30), rng.integers(0, 16, 30)
    u, v = (j + 0.5) / 16, 1 - (i + 0.5) / 16
    uv = torch.tensor(np.stack([u, v], -1), dtype=torch.float32).view(1, 1, 30, 2)
    out = apply_uv_texture(torch.zeros(1, 3, 1, 30), uv, torch.ones(1, 1, 30, dtype=torch.bool), bank.textures)
    py = np.floor((1.0 - v) * 16).astype(int)
    px = np.floor(u * 16).astype(int)
    np.testing.assert_allclose(out[0, :, 0].T.numpy() * 255, img[py, px], atol=1e-3)


def test_episode_blending_uses_one_texture_per_episode():
    g = torch.Generator().manual_seed(1)
    E, V, S = 3, 4, 8
    bank = TextureBank([np.full((8, 8, 3), c, np.uint8) for c in (10, 200, 90)], size=4)
    rgb = torch.rand(E, V, 3, S, S, generator=g)
    uv = torch.rand(E, V, S, S, 2, generator=g)
    mask = torch.rand(E, V, S, S, generator=g) > 0.5
    out = blend_episode_textures(rgb, uv, mask, bank, torch.tensor([2, 0, 1]), torch.tensor([True, True, False]))
    for e, c in ((0, 90), (1, 10)):
        m = mask[e].unsqueeze(1).expand(V, 3, S, S)
        torch.testing.assert_close(out[e][m], torch.full_like(out[e][m], c / 255), atol=1e-6, rtol=0)
        assert torch.equal(out[e][~m], rgb[e][~m])
    assert torch.equal(out[2], rgb[2])  # not applied
    assert torch.equal(blend_episode_textures(rgb, uv, mask, bank, torch.zeros(3, dtype=torch.long),
                                              torch.zeros(3, dtype=torch.bool)), rgb)


def test_texture_bank_from_arrays_and_pool(tmp_path):
    bank = TextureBank([np.zeros((30, 40, 3), np.uint8), np.full((7, 9, 3), 255, np.uint8)], size=16)
    assert bank.textures.shape == (2, 3, 16, 16) and len(bank) == 2
    assert float(bank.textures[1].min()) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        TextureBank([np.zeros((4, 4), np.uint8)])
    pytest.importorskip("generator.assets.textures")
    pool = TextureBank.from_pool(tmp_path, size=32, max_textures=3)
    assert pool.textures.shape == (3, 3, 32, 32)
    assert 0.0 <= float(pool.textures.min()) and float(pool.textures.max()) <= 1.0


def test_normalisation_round_trip():
    x = torch.rand(2, 3, 5, 5)
    torch.testing.assert_close(denormalize_rgb(normalize_rgb(x)), x)
    assert float(normalize_rgb(torch.full((3, 1, 1), 0.485))[0]) == pytest.approx(0.0, abs=1e-6)


# -------------------------------------------------------------------------------------------------- deformation
def test_deformation_is_consistent_between_frames():
    rng = np.random.default_rng(0)
    s = sample_axis_scales(rng, 0.2)
    assert np.all((0.8 <= s) & (s <= 1.2))
    q = rng.normal(size=4)
    T = make_T(quat_to_matrix(q / np.linalg.norm(q)), [0.1, -0.05, 0.7])
    p_obj = rng.uniform(-0.05, 0.05, size=(40, 3))
    p_cam = transform_points(T, p_obj)
    # camera-frame deformation == object-frame deformation seen through the (unchanged) pose
    np.testing.assert_allclose(deform_camera_points(p_cam, T, s), transform_points(T, deform_object_points(p_obj, s)),
                               atol=1e-12)
    # normals stay normal to the deformed surface: plane n.p = 0 -> (S^-1 n).(S p) = 0
    n = rng.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t1 = np.cross(n, rng.normal(size=(40, 3)))  # tangents
    n2 = deform_normals(n, s)
    np.testing.assert_allclose(np.linalg.norm(n2, axis=1), 1.0)
    np.testing.assert_allclose(np.einsum("ij,ij->i", n2, deform_object_points(t1, s)), 0.0, atol=1e-12)
    # pairs within r stay within r * max(s)
    a, b = p_obj, p_obj + rng.normal(scale=0.002, size=p_obj.shape)
    d0 = np.linalg.norm(a - b, axis=1)
    d1 = np.linalg.norm(deform_object_points(a, s) - deform_object_points(b, s), axis=1)
    assert np.all(d1 <= d0 * s.max() + 1e-15) and np.all(d1 >= d0 * s.min() - 1e-15)
