"""Texture blending from any image folder (issue 17, item 5): ``data.texture_dir`` (jpg/png, recursive) is streamed
from disk into a byte-bounded cache per worker; the built-in pool stays the default."""

import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from generator.testing import make_fake_dataset  # noqa: E402
from trainer.config import ConfigError, load_config  # noqa: E402
from trainer.data.augment import FolderTextureBank, TextureBank, denormalize_rgb  # noqa: E402
from trainer.data.batch import make_episode_datasets, make_loader  # noqa: E402

pytestmark = pytest.mark.torch

# Solid colours far apart, so the colour of a blended pixel names the image it came from.
COLOURS = {"a/red.png": (230, 20, 20), "a/b/green.PNG": (20, 220, 30), "blue.jpg": (20, 30, 230),
           "c/yellow.jpeg": (240, 230, 20), "c/grey.png": (128, 128, 128)}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("texdir") / "fake", shards=1, width=96, height=72,
                             scenes_per_shard=2, views_per_scene=4, seed=1)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    from PIL import Image

    d = tmp_path_factory.mktemp("coco")
    for k, (rel, c) in enumerate(COLOURS.items()):
        p = d / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((40 + 7 * k, 60 - 5 * k, 3), c, np.uint8)).save(p, quality=95)
    (d / "notes.txt").write_text("not an image")
    (d / ".hidden").mkdir()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(d / ".hidden" / "black.png")
    return d


def test_episodes_blend_from_the_folder_within_the_cache_bound(root, images):
    tex_bytes = 3 * 32 * 32  # one 32 x 32 uint8 texture
    c = load_config("tiny", ["data.texture_blend_prob=1.0", "data.texture_size=32", f'data.texture_dir="{images}"',
                             f"data.texture_cache_mb={2.5 * tex_bytes / 2**20}"])
    train, test, _ = make_episode_datasets(root, c)
    bank = train.textures
    assert isinstance(bank, FolderTextureBank) and test.textures is None
    assert sorted(bank.files) == sorted(COLOURS) and len(bank) == 5  # recursive, jpg + png, no hidden / txt files

    seen = set()
    for i in range(min(len(train), 24)):
        ep = train[i]
        t = int(ep.texture_id)
        assert 0 <= t < len(bank)
        want = torch.tensor(COLOURS[bank.files[t]], dtype=torch.float32) / 255
        en = train.episode_np(i)  # the same draws (the crops' masks stay in the loader)
        masks = torch.from_numpy(np.stack([en.query.mask] + [v.mask for v in en.supports]))
        for rgb, mask in ((ep.query_rgb[None], masks[:1]), (ep.support_rgb, masks[1:])):
            px = denormalize_rgb(rgb).permute(0, 2, 3, 1)[mask]  # (n, 3) object pixels of every view
            assert len(px) and float((px - want).abs().max()) < 3 / 255  # every object pixel is that image's colour
        seen.add(t)
        assert 0 < bank.cache.nbytes <= 2.5 * tex_bytes and len(bank.cache.items) <= 2  # the byte bound holds
    assert len(seen) >= 3 and bank.decoded > 2  # several images used; evicted ones were decoded again
    again = train[3]  # a texture depends on its file only, never on what the cache held
    assert torch.equal(again.query_rgb, train[3].query_rgb)

    clone = pickle.loads(pickle.dumps(bank))  # what a DataLoader worker gets: the file list, an empty cache
    assert clone.files == bank.files and clone.cache.nbytes == 0 and not clone.cache.items
    torch.testing.assert_close(clone.take(torch.tensor([1, 4])), bank.take(torch.tensor([1, 4])))
    batch = next(iter(make_loader(train, batch_size=2, workers=1, seed=0, shuffle=False)))
    assert torch.equal(batch.query_rgb[0], train[0].query_rgb)


def test_the_built_in_pool_stays_the_default_and_bad_folders_say_so(root, tmp_path):
    c = load_config("tiny")
    assert c.data.texture_dir is None
    pool = TextureBank([np.full((8, 8, 3), 9, np.uint8)], size=8)
    np.testing.assert_array_equal(pool.take(torch.tensor([0, 0])).shape, (2, 3, 8, 8))
    with pytest.raises(FileNotFoundError, match=r"data.texture_dir: .*nope is not a folder"):
        FolderTextureBank(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "a.txt").write_text("x")
    with pytest.raises(FileNotFoundError, match=r"data.texture_dir: no .jpg/.jpeg/.png image under .*empty"):
        make_episode_datasets(root, load_config("tiny", [f'data.texture_dir="{tmp_path / "empty"}"',
                                                         "data.texture_blend_prob=1.0"]))
    with pytest.raises(ConfigError, match="data.texture_cache_mb"):
        load_config("tiny", ["data.texture_cache_mb=0"])


def test_an_unreadable_image_is_skipped_with_a_warning(tmp_path):
    from PIL import Image

    (tmp_path / "a_broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    Image.fromarray(np.full((10, 10, 3), 200, np.uint8)).save(tmp_path / "b_ok.png")
    bank = FolderTextureBank(tmp_path, size=4)
    with pytest.warns(UserWarning, match="a_broken.jpg"):
        t = bank.take(torch.tensor([0]))
    torch.testing.assert_close(t, torch.full((1, 3, 4, 4), 200 / 255))
