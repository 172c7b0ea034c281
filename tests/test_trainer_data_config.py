"""Trainer config presets/overrides and object splits (no torch needed)."""

import json

import pytest

from trainer.config import ConfigError, DataConfig, TrainerConfig, config_from_dict, load_config, preset_names
from trainer.data.splits import GROUP_PRESETS, Split, make_groups, make_split


def test_presets_load_and_differ():
    assert {"tiny", "default", "paper"} <= set(preset_names())
    tiny, default, paper = (load_config(n) for n in ("tiny", "default", "paper"))
    assert (tiny.data.crop_size, tiny.data.num_points) == (64, 256)
    assert (default.data.crop_size, default.data.num_points, default.data.k_support) == (128, 1024, 16)
    assert (paper.data.crop_size, paper.data.num_points, paper.data.k_support) == (255, 12800, 16)
    assert tiny.name == "tiny" and tiny.data.bbox_enlarge == default.data.bbox_enlarge  # inherited from base
    small = load_config("small")  # the CPU demo: tiny's network, the radius and loss of a run that learns
    assert (small.name, small.model.feat_dim, small.data.corr_threshold, small.model.unmatched_margin) == (
        "small", tiny.model.feat_dim, 0.12, 1.5)
    assert (small.data.bbox_enlarge, tiny.data.bbox_enlarge) == (1.05, 1.25)  # the demo's tighter crop (README)
    # The JSON presets spell out every data key of the defaults they document.
    assert load_config("default").data == DataConfig()


def test_saved_configs_keep_what_their_run_had():
    """A run saved before ``data.estimate_normals`` existed trained on zero normals: its config reads as false, a
    config of today reads as saved, and a fresh preset gets the default (true)."""
    from trainer.config import SAVED_BEFORE_KEY, saved_config

    now = load_config("small").to_dict()
    old = json.loads(json.dumps(now))
    del old["data"]["estimate_normals"]
    assert saved_config(old).data.estimate_normals is False
    assert saved_config(now) == load_config("small") and load_config("small").data.estimate_normals is True
    assert ("data", "estimate_normals") in SAVED_BEFORE_KEY
    assert "estimate_normals" not in old["data"]  # the input is not modified


def test_file_with_base_and_overrides(tmp_path):
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"base": "tiny", "data": {"crop_size": 96}, "split": {"test_group": 2}}))
    cfg = load_config(f, ["data.num_points=128", "split.mode=random"])
    assert (cfg.data.crop_size, cfg.data.num_points, cfg.data.k_support) == (96, 128, 4)
    assert (cfg.split.mode, cfg.split.test_group) == ("random", 2)
    assert load_config("tiny", {"data": {"k_support": 2}}).data.k_support == 2
    # round trip through the resolved dict (what runs save beside themselves)
    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    "override,match",
    [
        ({"data": {"crop_sise": 64}}, r"unknown config key.*crop_sise.*did you mean 'data.crop_size'"),
        ({"modle": {}}, r"unknown config key.*modle"),
        ({"data": {"crop_size": "big"}}, r"data.crop_size must be an integer"),
        ({"data": {"texture_blend_prob": 1.5}}, r"data.texture_blend_prob must be in \[0, 1\]"),
        ({"data": {"bbox_enlarge": 0.5}}, r"bbox_enlarge must be >= 1"),
        ({"data": {"frame_cache_mb": -1}}, r"data.frame_cache_mb must be >= 0 \(0: no frame cache\), got -1.0"),
        ({"split": {"mode": "lists"}}, r"split.groups"),
        ({"split": {"mode": "sorted"}}, r"split.mode must be one of"),
    ],
)
def test_bad_configs_are_rejected_with_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("tiny", override)


def test_unknown_preset_and_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown trainer config preset"):
        load_config("huge")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(bad)


def test_sections_are_extensible():
    # A later stage adds a section as a dataclass field; the loader needs no change (see trainer.config).
    import dataclasses

    from trainer import config as trainer_config

    @dataclasses.dataclass
    class ModelConfig:
        width: int = 32

    Ext = dataclasses.make_dataclass("Ext", [("model", ModelConfig, dataclasses.field(default_factory=ModelConfig))],
                                     bases=(TrainerConfig,))
    cfg = trainer_config._build(Ext, {"data": {"crop_size": 32}, "model": {"width": 8}})
    assert cfg.model.width == 8 and cfg.data.crop_size == 32
    with pytest.raises(ConfigError, match="unknown config key"):
        trainer_config._build(Ext, {"model": {"depth": 3}})


# ------------------------------------------------------------------------------------------------------ splits
def test_modulo_random_and_list_groups():
    ids = list(range(1, 13))
    g = make_groups(ids, "modulo", 3)
    assert g == [(3, 6, 9, 12), (1, 4, 7, 10), (2, 5, 8, 11)]
    r = make_groups(ids, "random", 3, seed=4)
    assert sorted(i for grp in r for i in grp) == ids and [len(x) for x in r] == [4, 4, 4]
    assert r == make_groups(ids, "random", 3, seed=4) and r != make_groups(ids, "random", 3, seed=5)
    lg = make_groups(ids, "lists", groups=[[1, 2], [3, 99]], unlisted="train")
    assert lg == [(1, 2), (3,), tuple(range(4, 13))]
    with pytest.raises(ValueError, match="in no group"):
        make_groups(ids, "lists", groups=[[1, 2]], unlisted="error")
    with pytest.raises(ValueError, match="groups 0 and 1"):
        make_groups(ids, "lists", groups=[[1, 2], [2]])


def test_linemod_groups_are_expressible():
    # The preset itself is pinned to the paper's table in tests/test_trainer_paper.py.
    lm = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
    groups = make_groups(lm, "preset", preset="linemod")
    assert groups == [tuple(g) for g in GROUP_PRESETS["linemod"]]
    assert sum(len(g) for g in GROUP_PRESETS["linemod"]) == 13
    cfg = load_config("tiny", {"split": {"mode": "preset", "preset": "linemod", "test_group": 2}}).split
    s = make_split(lm, cfg)
    assert s.test_obj_ids == (12, 13, 14, 15) and 3 not in s.train_obj_ids and 7 not in s.train_obj_ids


def test_split_is_disjoint_and_all_test():
    with pytest.raises(ValueError, match="both"):
        Split((1, 2), (2, 3))
    s = make_split([1, 2, 3, 4, 5, 6], load_config("tiny").split)
    tr, va, te = set(s.train_obj_ids), set(s.val_obj_ids), set(s.test_obj_ids)
    assert not tr & te and not va & te and not tr & va
    assert tr | va | te == {1, 2, 3, 4, 5, 6} and te == {3, 6} and len(va) == 1  # 0.25 of 4, at least one
    assert s.obj_ids("train") == s.train_obj_ids and s.obj_ids("test") == s.test_obj_ids
    assert s.obj_ids("val") == s.val_obj_ids
    a = make_split([4, 2], load_config("tiny", ["split.mode=all_test"]).split)
    assert a == Split((), (2, 4))
    with pytest.raises(ConfigError, match="no objects"):
        make_split([3, 6], load_config("tiny", ["split.test_group=1"]).split)  # group 1 (id % 3 == 1) is empty


def test_three_object_sets_validation_fraction_and_images():
    """train / validation / test: disjoint, validation a seeded fraction of the training side (never the last
    training object), none with val_fraction 0; on BOP folders (val_mode auto) the training objects' images are cut
    instead, by a seeded hash that is the same in every call."""
    import numpy as np

    from trainer.data.splits import ValImages, val_image_mask

    ids = list(range(1, 61))
    s = make_split(ids, load_config("tiny").split)
    assert (len(s.train_obj_ids), len(s.val_obj_ids), len(s.test_obj_ids)) == (30, 10, 20)
    assert set(s.test_obj_ids) == {i for i in ids if i % 3 == 0}
    assert not set(s.val_obj_ids) & set(s.train_obj_ids)
    assert make_split(ids, load_config("tiny").split) == s  # seeded
    other = make_split(ids, load_config("tiny", ["split.seed=1"]).split)
    assert other.test_obj_ids == s.test_obj_ids and other.val_obj_ids != s.val_obj_ids
    none = make_split(ids, load_config("tiny", ["split.val_fraction=0"]).split)
    assert none.val_obj_ids == () and len(none.train_obj_ids) == 40
    two = make_split([1, 2, 3], load_config("tiny").split)  # one test object, two training ones: one validates
    assert len(two.train_obj_ids) == 1 and len(two.val_obj_ids) == 1
    one = make_split([1, 3], load_config("tiny").split)  # a single training object is never taken
    assert one.train_obj_ids == (1,) and one.val_obj_ids == ()
    b = make_split(ids, load_config("tiny").split, bop=True)
    assert b.val_images == ValImages(0.25, 0) and b.val_obj_ids == b.train_obj_ids and len(b.train_obj_ids) == 40
    assert make_split(ids, load_config("tiny", ['split.val_mode="objects"']).split, bop=True).val_images is None
    shard, frame = np.repeat(np.arange(20), 50), np.tile(np.arange(50), 20)
    m = val_image_mask(shard, frame, b.val_images)
    assert 0.2 < m.mean() < 0.3 and np.array_equal(m, val_image_mask(shard, frame, ValImages(0.25, 0)))
    assert not np.array_equal(m, val_image_mask(shard, frame, ValImages(0.25, 1)))
    with pytest.raises(ConfigError, match="val_fraction"):
        load_config("tiny", ["split.val_fraction=1.0"])
    with pytest.raises(ValueError, match="validation and the test"):
        Split((1,), (2,), (2,))
