"""Scene sampling: determinism, constraints, cameras that see objects over (never through) the walls."""

import numpy as np

from generator.core.conventions import is_rotation, make_rng, project_points, transform_points
from generator.core.scene import (
    SceneSamplingError,
    _walls_block,
    kelvin_to_linear_rgb,
    mesh_vertices,
    place_on_floor,
    sample_cameras,
    sample_scene,
)
from generator.testing import fake_config, procedural_objects


def _objects(tmp_path):
    from generator.core.scene import DatasetObject

    return [DatasetObject(k + 1, p.object_id, p.category, "procedural", p.mesh_path, p.diameter_m)
            for k, p in enumerate(procedural_objects(tmp_path, n=6))]


def test_walls_block_hand_cases():
    half = np.array([0.25, 0.25])
    pts = np.array([[0.0, 0.0, 0.05], [0.2, 0.0, 0.05]])
    assert _walls_block(np.array([0.5, 0, 0.1]), pts, half, 0.25).all()  # low, outside: through the +x wall
    assert not _walls_block(np.array([0.5, 0, 0.9]), pts[:1], half, 0.25).any()  # high enough: over the wall
    assert not _walls_block(np.array([0.1, 0, 0.6]), pts, half, 0.25).any()  # inside the box


def test_scene_sampling_deterministic_and_valid(tmp_path):
    cfg = fake_config(seed=0, views_per_scene=6)
    objs = _objects(tmp_path)
    a = sample_scene(cfg, objs, make_rng(0, 1), scene_id=3, seed=11)
    b = sample_scene(cfg, objs, make_rng(0, 1), scene_id=3, seed=11)
    assert a.to_dict() == b.to_dict()
    lo, hi = cfg.scene.objects_per_scene
    assert lo <= len(a.objects) <= hi
    assert [o.inst_id for o in a.objects] == list(range(1, len(a.objects) + 1))
    for attempt in range(10):  # crowded floors are resampled, as the pipeline does
        try:
            placed = place_on_floor(a, make_rng(0, 2, attempt))
            break
        except SceneSamplingError:
            continue
    spec = sample_cameras(placed, cfg, make_rng(0, 3))
    assert spec.camera.T_world_cam.shape == (6, 4, 4)
    half = np.array(spec.box.size[:2]) / 2
    for o in spec.objects:
        V = transform_points(o.T_world_obj, mesh_vertices(o.mesh_path))
        assert abs(V[:, 2].min()) < 1e-9  # resting on the floor
        assert (np.abs(V[:, :2]) <= half + 1e-9).all()  # inside the footprint
    centres = np.array([transform_points(o.T_world_obj, mesh_vertices(o.mesh_path)).mean(0) for o in spec.objects])
    for T in spec.camera.T_world_cam:
        assert is_rotation(T[:3, :3])
        p = transform_points(np.linalg.inv(T), centres)
        uv = project_points(spec.camera.K, p)
        inside = (p[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= 63) & (uv[:, 1] >= 0) & (uv[:, 1] <= 47)
        assert (inside & ~_walls_block(T[:3, 3], centres, half, spec.box.size[2])).sum() >= 1
    # Round trip through JSON.
    from generator.core.spec import SceneSpec

    back = SceneSpec.from_dict(spec.to_dict())
    np.testing.assert_array_equal(back.camera.T_world_cam, spec.camera.T_world_cam)
    assert back.to_dict() == spec.to_dict()


def test_colour_temperature():
    warm, cool = kelvin_to_linear_rgb(2500), kelvin_to_linear_rgb(9000)
    assert warm[0] == 1.0 and warm[2] < 0.3  # warm light is red-heavy
    assert cool[2] == 1.0 and cool[0] < 1.0
    np.testing.assert_allclose(kelvin_to_linear_rgb(6600), (1.0, 1.0, 1.0), atol=0.05)
