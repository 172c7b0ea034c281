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


def test_rgb_is_antialiased_by_default():
    """Every preset renders RGB with Blender's 1.5 px Blackman-Harris filter unless told otherwise; 0 is allowed
    (point-sampled RGB) and changes the config hash (the RGB bytes differ)."""
    for name in preset_names():
        assert load_config(name).render.filter_width == 1.5, name
    point = load_config("tiny", ["render.filter_width=0"])
    assert point.render.filter_width == 0 and point.hash() != load_config("tiny").hash()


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
    assert cfg.physics.max_sim_time_s == 2.0 and cfg.physics.substeps == 4  # a typed section over its defaults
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
        ("render.filter_width=-0.5", "render.filter_width must be a width in pixels in [0, 10]"),
        ("render.filter_width=12", "render.filter_width must be a width in pixels in [0, 10]"),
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


@pytest.mark.parametrize(
    "override, message",
    [
        # physics is a typed section: unknown keys, types and ranges fail at load, naming the key
        ("physics.bogus=1", "unknown config key(s) in physics: ['bogus']"),
        ("physics.substeps=2.5", "physics.substeps must be an integer, got 2.5"),
        ("physics.timestep_s=0", "physics.timestep_s must be > 0, got 0.0"),
        ("physics.restitution=1.5", "physics.restitution must be in [0, 1], got 1.5"),
        ("physics.drop_height_m=[0.3, 0.1]", "physics.drop_height_m is a [min, max] range but min > max"),
        ('physics.drop_unsettled="yes"', "physics.drop_unsettled must be true or false"),
        # every [min, max] range and every number of every section
        ("lighting.temperature_k=[500, 6000]", "lighting.temperature_k must be >= 1000, got [500.0, 6000.0]"),
        ("lighting.strength_w=[60, 5]", "lighting.strength_w is a [min, max] range but min > max: [60.0, 5.0]"),
        ("lighting.world_strength=[-1, 1]", "lighting.world_strength must be >= 0"),
        ("lighting.area_light_fraction=2", "lighting.area_light_fraction must be a probability in [0, 1], got 2.0"),
        ("materials.roughness=[0.2, 1.5]", "materials.roughness must be <= 1, got [0.2, 1.5]"),
        ("materials.specular=[0.9, 0.1]", "materials.specular is a [min, max] range but min > max"),
        ("camera.elevation_deg=[-20, 60]", "camera.elevation_deg must be >= 0, got [-20.0, 60.0]"),
        ("camera.elevation_deg=[0, 60]", "camera.elevation_deg must be > 0, got [0.0, 60.0]"),
        ("camera.min_objects_in_view=-1", "camera.min_objects_in_view must be >= 0, got -1"),
        ("camera.cx=700", "camera.cx must lie in the image, [-0.5, 63.5] px, got 700.0"),
        ("render.max_bounces=-1", "render.max_bounces must be in [0, 1024], got -1"),
        ("render.adaptive_threshold=2", "render.adaptive_threshold must be in [0, 1], got 2.0"),
        ("camera.fx=NaN", "camera.fx must be a finite number, got nan"),
        ("camera.distance_m=[0.5, Infinity]", "camera.distance_m must be a finite number"),
        ('assets.cache=""', "assets.cache must not be empty"),
    ],
)
def test_every_section_is_checked_at_load(override, message):
    with pytest.raises(ConfigError) as e:
        load_config("tiny", [override])
    assert message in str(e.value)


def _number_fields():
    """(key, annotation) of every number (int, float, optional, [min, max] pair) of every config section."""
    import dataclasses
    import typing

    from generator.config import GeneratorConfig

    out = []
    for sec in dataclasses.fields(GeneratorConfig):
        cls = typing.get_type_hints(GeneratorConfig)[sec.name]
        if not dataclasses.is_dataclass(cls):
            continue
        for f in dataclasses.fields(cls):
            tp = typing.get_type_hints(cls)[f.name]
            leaves = set(typing.get_args(tp)) | {tp}
            if leaves & {int, float}:
                out.append((f"{sec.name}.{f.name}", tp))
    return out


def test_every_number_of_every_section_has_bounds():
    from generator.config import _ELSEWHERE, BOUNDS

    keys = {k for k, _ in _number_fields()}
    assert len(keys) > 60 and "physics.timestep_s" in keys and "lighting.temperature_k" in keys
    assert keys - set(BOUNDS) - _ELSEWHERE == set()  # no unchecked number
    assert set(BOUNDS) <= keys  # and no stale entry


def test_every_bound_is_enforced_at_load():
    """Just outside each bound of the table: the load fails with a message naming the key."""
    from generator.config import BOUNDS, GeneratorConfig

    defaults = GeneratorConfig().to_dict()
    checked = 0
    for key, b in BOUNDS.items():
        sec, name = key.split(".")
        default = defaults[sec][name]
        is_int = isinstance(default[0] if isinstance(default, list) else default, int)
        outside = []
        if b.lo is not None:
            outside.append(b.lo if b.lo_open else b.lo - (1 if is_int else 0.01))
        if b.hi is not None:
            outside.append(b.hi + (1 if is_int else 0.01))
        for v in outside:
            value = [v, max(v, default[1])] if isinstance(default, list) else v
            if isinstance(default, list) and v == outside[-1] and b.hi is not None and v > b.hi:
                value = [default[0], v]
            with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
                load_config("default", [f"{key}={json.dumps(value)}"])
            checked += 1
        if isinstance(default, list):  # [min, max] pairs: min > max
            with pytest.raises(ConfigError, match="min > max"):
                load_config("default", [f"{key}={json.dumps([default[1] + 1, default[1]])}"])
    assert checked >= len(BOUNDS)
