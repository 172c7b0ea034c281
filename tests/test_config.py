"""Config presets, files, overrides and the errors a user sees for bad values."""

import json

import pytest

from generator.config import ConfigError, load_config, preset_names


def test_presets_load_and_hash_stable():
    assert {"default", "tiny", "paper", "fake"} <= set(preset_names())
    for name in preset_names():
        cfg = load_config(name)
        assert cfg.hash() == load_config(name).hash()
    assert load_config("tiny").hash() != load_config("default").hash()
    assert load_config("fake").render.renderer == "fake" and load_config("fake").camera.width == 64  # base chain
    small = load_config("small")  # the CPU training demo: tiny's physics and assets, larger frames, 60 objects
    assert (small.camera.width, small.assets.max_objects, small.render.samples) == (128, 60, 8)
    assert small.assets.collision == load_config("tiny").assets.collision  # base chain; its "comment" is dropped


def test_comment_is_dropped_and_not_hashed(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"base": "tiny", "comment": "why this file exists"}))
    assert load_config(str(f)).hash() == load_config("tiny").hash()


def test_file_with_base_and_overrides(tmp_path):
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"base": "tiny", "camera": {"width": 80}, "physics": {"max_sim_time_s": 2.0}}))
    cfg = load_config(str(f), ["render.samples=9", "scene.objects_per_scene=[1, 2]"])
    assert (cfg.camera.width, cfg.camera.height, cfg.render.samples) == (80, 48, 9)
    assert cfg.scene.objects_per_scene == (1, 2)
    assert cfg.physics == {"max_sim_time_s": 2.0}
    assert cfg.to_dict()["camera"]["width"] == 80


@pytest.mark.parametrize(
    "override, message",
    [
        ("scene.views_per_scene=-1", "scene.views_per_scene must be > 0"),
        ("scene.objects_per_scene=[5, 2]", "min > max"),
        ("camera.widht=3", "unknown config key(s) in camera: ['widht']"),
        ("camera.width=\"wide\"", "camera.width must be an integer"),
        ("render.denoise=3", "render.denoise must be true or false"),
        ("render.renderer=\"eevee\"", "render.renderer must be one of"),
        ("materials.p_texture=1.5", "probability"),
        ("bogus=1", "unknown config key(s): ['bogus']"),
        ("camera.distance_m=[0.5]", "camera.distance_m must be a list of 2 values"),
    ],
)
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError) as e:
        load_config("tiny", [override])
    assert message in str(e.value)


def test_unknown_preset_and_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown config preset 'nope'"):
        load_config("nope")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(str(bad))
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(str(tmp_path / "missing.json"))
