"""Tests of the physics stage (``generator.physics``): free fall against the integrator's closed form, rest poses that
refer to the canonical mesh origin, piles that end inside the box and at rest, determinism, and the handling of
objects that leave the box or explode. Meshes are built with trimesh (5-15 cm) and written as OBJ into tmp_path."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pybullet = pytest.importorskip("pybullet")

import trimesh  # noqa: E402

from generator import physics  # noqa: E402
from generator.core.conventions import (  # noqa: E402
    is_rotation,
    make_rng,
    make_T,
    random_rotation,
    rotation_angle,
    transform_points,
)
from generator.core.spec import BoxSpec, CameraSpec, ObjectInstance, SceneSpec, WorldSpec  # noqa: E402
from generator.physics import PhysicsConfig, sample_drop_poses, settle  # noqa: E402

pytestmark = pytest.mark.pybullet

BOX = BoxSpec(size=(0.6, 0.6, 0.3))


# --------------------------------------------------------------------------------------------------------- helpers
def _write(mesh: trimesh.Trimesh, path) -> str:
    mesh.export(str(path))
    return str(path)


def _write_parts(parts: list[trimesh.Trimesh], path) -> str:
    """An OBJ with one ``o`` group per part, the layout V-HACD writes."""
    lines, base = [], 1
    for k, m in enumerate(parts):
        lines.append(f"o convex_{k}")
        lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in m.vertices]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in m.faces]
        base += len(m.vertices)
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _shapes(tmp_path) -> dict[str, str]:
    """Test meshes (metres, object frame). ``offset_box`` and ``ell`` have their origin far from the centre of mass,
    which is what the pose-convention test needs."""
    ell = trimesh.util.concatenate([  # an L (two overlapping bars) with its origin ~6 cm from its centre of mass
        trimesh.creation.box((0.12, 0.04, 0.04), transform=make_T(np.eye(3), [0.07, 0.02, -0.04])),
        trimesh.creation.box((0.04, 0.04, 0.10), transform=make_T(np.eye(3), [0.03, 0.02, 0.03])),
    ])
    meshes = {
        "box": trimesh.creation.box((0.10, 0.06, 0.05)),
        "sphere": trimesh.creation.icosphere(subdivisions=2, radius=0.04),
        "cylinder": trimesh.creation.cylinder(radius=0.03, height=0.12, sections=24),
        "offset_box": trimesh.creation.box((0.08, 0.05, 0.03), transform=make_T(np.eye(3), [0.06, -0.04, 0.05])),
        "ell": ell,
    }
    return {name: _write(m, tmp_path / f"{name}.obj") for name, m in meshes.items()}


def _spec(objs: list[ObjectInstance], box: BoxSpec = BOX) -> SceneSpec:
    K = np.array([[100.0, 0.0, 39.5], [0.0, 100.0, 29.5], [0.0, 0.0, 1.0]])
    cam = CameraSpec(K=K, width=80, height=60, T_world_cam=np.eye(4)[None])
    return SceneSpec(scene_id=0, seed=0, objects=objs, box=box, world=WorldSpec(), lights=[], camera=cam)


def _inst(i: int, path: str, T: np.ndarray | None = None, **kw) -> ObjectInstance:
    return ObjectInstance(inst_id=i, obj_id=i, mesh_path=path, T_world_obj=np.eye(4) if T is None else T, **kw)


def _world_vertices(o: ObjectInstance) -> np.ndarray:
    return transform_points(o.T_world_obj, physics._load_vertices(o.mesh_path))


def _pile(tmp_path, n: int = 8) -> SceneSpec:
    paths = list(_shapes(tmp_path).values())
    return _spec([_inst(i + 1, paths[i % len(paths)], mass_kg=0.1 + 0.05 * i) for i in range(n)])


# ------------------------------------------------------------------------------------------------------- free fall
def test_free_fall_matches_semi_implicit_euler(tmp_path):
    # Bullet integrates v += g h, then x += v h (semi-implicit Euler) with h = timestep / substeps, so after n
    # substeps from rest the drop is exactly g h^2 n (n + 1) / 2 = g t^2 / 2 + g t h / 2: the closed form plus a
    # bias of g t h / 2 (1.3 mm at t = 0.25 s, h = 1/960 s). We check both: the discrete formula to 1e-6 m (double
    # precision, no damping) and 1/2 g t^2 within that bias. The 5 cm cube's mesh origin is 4 cm off its centre and
    # the drop pose is rotated, so the returned pose also checks the centre-of-mass conversion both ways: a free
    # fall only translates the drop pose down.
    offset = make_T(np.eye(3), [0.02, -0.01, 0.03])
    cube = _write(trimesh.creation.box((0.05, 0.05, 0.05), transform=offset), tmp_path / "cube.obj")
    R = random_rotation(make_rng(0, "fall"))
    T0 = make_T(R, [0.05, -0.02, 1.0])
    cfg = PhysicsConfig(
        linear_damping=0.0, angular_damping=0.0, max_sim_time_s=0.25, max_drop_attempts=1, drop_unsettled=False
    )
    res = settle(_spec([_inst(1, cube, T0)]), make_rng(0), cfg)
    assert res.steps == 60 and not res.at_rest and res.unsettled == [1] and res.dropped == []
    T = res.spec.objects[0].T_world_obj
    g, h = cfg.gravity_mps2, cfg.timestep_s / cfg.substeps
    n = res.steps * cfg.substeps
    t = res.sim_time_s
    drop = T0[2, 3] - T[2, 3]
    assert drop == pytest.approx(g * h * h * n * (n + 1) / 2.0, abs=1e-6)
    assert abs(drop - 0.5 * g * t * t) <= 0.5 * g * t * h + 1e-6
    np.testing.assert_allclose(T[:2, 3], T0[:2, 3], atol=1e-7)  # no sideways drift
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-7)  # no spin


# ------------------------------------------------------------------------------------------ geometry and frames
def test_mass_properties_of_an_offset_box(tmp_path):
    # Hand values: a solid box a x b x c centred at p has its centre of mass at p and principal moments per kg
    # (b^2 + c^2) / 12 etc.
    a, b, c, p = 0.08, 0.05, 0.03, np.array([0.06, -0.04, 0.05])
    path = _write(trimesh.creation.box((a, b, c), transform=make_T(np.eye(3), p)), tmp_path / "b.obj")
    g = physics._geometry(_inst(1, path))
    np.testing.assert_allclose(g.T_obj_body[:3, 3], p, atol=1e-9)
    assert is_rotation(g.T_obj_body[:3, :3])
    expected = np.sort([(b * b + c * c) / 12, (a * a + c * c) / 12, (a * a + b * b) / 12])
    np.testing.assert_allclose(np.sort(g.inertia_per_kg), expected, rtol=1e-6)
    np.testing.assert_allclose(g.sphere_center, p, atol=1e-9)
    assert g.sphere_radius == pytest.approx(np.linalg.norm([a, b, c]) / 2)


def test_read_obj_parts_and_index_forms(tmp_path):
    path = tmp_path / "parts.obj"
    path.write_text(
        "# two parts, v/vt/vn faces and a negative index\n"
        "o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n"
        "g b\nv 0 0 1\nv 1 0 1\nv 0 1 1\nf -3//1 -2//1 -1//1\n"
    )
    v, parts = physics._read_obj(str(path))
    assert v.shape == (6, 3)
    assert [p.tolist() for p in parts] == [[0, 1, 2], [3, 4, 5]]


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", ["box", "sphere", "cylinder", "offset_box", "ell"])
def test_rest_pose_refers_to_mesh_origin(tmp_path, name, seed):
    # Alone on the floor, the returned pose applied to the canonical mesh must put its lowest vertex on z = 0: this
    # fails by centimetres if the pose were PyBullet's centre-of-mass frame (offset_box, ell) and by ~1 mm with
    # PyBullet's default 1 mm collision margin. We measure 0.18 mm (the 0.2 mm margin) and assert 0.5 mm, which
    # pins the margin too (the brief's ~2 mm would let the default margin through).
    path = _shapes(tmp_path)[name]
    res = settle(_spec([_inst(1, path)]), make_rng(seed, name), resample=True)
    assert res.at_rest and res.dropped == [] and res.attempts == 1
    o = res.spec.objects[0]
    assert is_rotation(o.T_world_obj[:3, :3])
    zmin = _world_vertices(o)[:, 2].min()
    assert abs(zmin) < 0.0005, f"{name}: lowest vertex at {zmin * 1000:.2f} mm"


def test_convex_decomposition_file_is_a_compound(tmp_path):
    # Two 5 cm cubes 4 cm apart, written as two V-HACD-style parts. A 3 cm ball dropped over the gap must fall
    # through to the floor when the parts are used as a compound; with the hull of the mesh it rests on top. The
    # pair sits off its mesh origin and is turned 90 degrees, so the gap is only under the ball if the compound's
    # collision frame (centre of mass and principal axes) is placed right.
    c = np.array([0.03, 0.02, 0.01])  # centre of the pair in its object frame
    cubes = [trimesh.creation.box((0.05,) * 3, transform=make_T(np.eye(3), c + [x, 0, 0])) for x in (-0.045, 0.045)]
    mesh = _write(trimesh.util.concatenate(cubes), tmp_path / "pair.obj")
    coll = _write_parts(cubes, tmp_path / "pair_vhacd.obj")
    ball = _write(trimesh.creation.icosphere(subdivisions=2, radius=0.015), tmp_path / "ball.obj")
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_pair = make_T(Rz, [0.0, 0.0, 0.0255] - Rz @ c)
    T_ball = make_T(np.eye(3), [0.0, 0.0, 0.12])
    cfg = PhysicsConfig(max_drop_attempts=1)
    for collision_path, ball_z in [(coll, 0.015), (None, 0.05 + 0.015)]:
        spec = _spec([_inst(1, mesh, T_pair, collision_path=collision_path), _inst(2, ball, T_ball, mass_kg=0.05)])
        res = settle(spec, make_rng(2), cfg)
        assert res.at_rest and res.dropped == []
        pair, b = res.spec.objects
        assert b.T_world_obj[2, 3] == pytest.approx(ball_z, abs=0.003), collision_path
        assert abs(_world_vertices(pair)[:, 2].min()) < 0.0005
        np.testing.assert_allclose(pair.T_world_obj[:2, 3], T_pair[:2, 3], atol=0.003)  # it did not move sideways


# --------------------------------------------------------------------------------------------------- drop poses
def test_sample_drop_poses_are_rotations_inside_and_apart(tmp_path):
    spec = _pile(tmp_path, n=10)
    cfg = PhysicsConfig()
    out = sample_drop_poses(spec, make_rng(3), cfg)
    assert np.all([np.array_equal(o.T_world_obj, np.eye(4)) for o in spec.objects])  # input not modified
    centres, radii = [], []
    for o in out.objects:
        T = o.T_world_obj
        assert T.shape == (4, 4) and is_rotation(T[:3, :3])
        g = physics._geometry(o)
        c = transform_points(T, g.sphere_center[None])[0]
        r = g.sphere_radius
        assert abs(c[0]) <= BOX.size[0] / 2 - r - cfg.drop_gap_m + 1e-9
        assert abs(c[1]) <= BOX.size[1] / 2 - r - cfg.drop_gap_m + 1e-9
        assert c[2] - r >= cfg.drop_height_m[0] - 1e-9
        assert _world_vertices(o)[:, 2].min() > 0.0
        centres.append(c)
        radii.append(r)
    for i in range(len(centres)):
        for j in range(i):
            assert np.linalg.norm(centres[i] - centres[j]) >= radii[i] + radii[j] + cfg.drop_gap_m - 1e-9
    again = sample_drop_poses(spec, make_rng(3), cfg)
    assert all(np.array_equal(a.T_world_obj, b.T_world_obj) for a, b in zip(out.objects, again.objects, strict=True))


def test_random_rotations_are_uniform():
    # Uniform on SO(3): the rotated x axis is uniform on the sphere, so its z component is uniform on [-1, 1]
    # (mean 0, variance 1/3); 4000 samples give standard errors 0.009 and 0.004.
    rng = make_rng(4)
    z = np.array([random_rotation(rng)[2, 0] for _ in range(4000)])
    assert abs(z.mean()) < 0.04 and abs(z.var() - 1 / 3) < 0.02


# --------------------------------------------------------------------------------------------------------- piles
def test_pile_ends_inside_box_at_rest_and_stays(tmp_path):
    spec = _pile(tmp_path, n=8)
    cfg = PhysicsConfig()
    res = settle(spec, make_rng(5), cfg, resample=True)
    assert res.at_rest and res.unsettled == [] and res.dropped == []
    assert [o.inst_id for o in res.spec.objects] == [o.inst_id for o in spec.objects]
    assert res.max_penetration_m < 0.002
    hx, hy, hz = BOX.size[0] / 2, BOX.size[1] / 2, BOX.size[2]
    tol = 0.002
    for o in res.spec.objects:
        assert is_rotation(o.T_world_obj[:3, :3])
        v = _world_vertices(o)
        assert np.all(np.abs(v[:, 0]) <= hx + tol) and np.all(np.abs(v[:, 1]) <= hy + tol)
        assert v[:, 2].min() >= -tol and v[:, 2].max() <= hz
    # At rest means it stays: simulate the rest poses 1 s longer (neither rest test can pass before 1 s) and check
    # nothing moves more than 1 mm / 1 degree.
    cfg_more = dataclasses.replace(
        cfg, rest_steps=240, rest_drift_steps=240, max_sim_time_s=1.0, max_drop_attempts=1, drop_unsettled=False
    )
    more = settle(res.spec, make_rng(0), cfg_more)
    assert more.dropped == []
    for a, b in zip(res.spec.objects, more.spec.objects, strict=True):
        assert np.linalg.norm(a.T_world_obj[:3, 3] - b.T_world_obj[:3, 3]) < 0.001
        assert np.degrees(rotation_angle(a.T_world_obj[:3, :3], b.T_world_obj[:3, :3])) < 1.0


def test_velocities_below_threshold_after_settle(tmp_path):
    # Read the velocities directly: rebuild the world at the rest poses and step once.
    spec = _pile(tmp_path, n=5)
    cfg = PhysicsConfig()
    res = settle(spec, make_rng(6), cfg, resample=True)
    assert res.at_rest
    with physics._Simulation(BOX, cfg) as sim:
        bodies = [sim.add(physics._geometry(o), o.T_world_obj, o.mass_kg) for o in res.spec.objects]
        for _ in range(cfg.rest_steps):
            sim.step()
        for b in bodies:
            _, _, lin, ang = sim.state(b)
            assert np.linalg.norm(lin) < cfg.rest_lin_vel_mps and np.linalg.norm(ang) < cfg.rest_ang_vel_radps


def test_rest_tracker_accepts_jitter_in_place_but_not_motion():
    # Velocities that oscillate above the thresholds (as a compound object in a contact limit cycle does) while the
    # pose stays put count as rest after rest_drift_steps; the same velocities with the pose moving do not.
    cfg = PhysicsConfig()
    q = np.array([1.0, 0.0, 0.0, 0.0])
    jitter, creep = physics._RestTracker(cfg), physics._RestTracker(cfg)
    for k in range(cfg.rest_drift_steps + 1):
        lin = np.array([0.0, 0.0, 0.004 if k % 2 else 0.0])
        ang = np.array([0.12 if k % 3 else 0.02, 0.0, 0.0])
        jitter.update(np.array([0.0, 0.0, 0.02 + 1e-5 * (k % 2)]), q, lin, ang)
        creep.update(np.array([0.004 * k * cfg.timestep_s, 0.0, 0.02]), q, lin, ang)  # 4 mm/s sideways
        assert not creep.at_rest
        assert jitter.at_rest == (k >= cfg.rest_drift_steps)
    still = physics._RestTracker(cfg)
    for k in range(cfg.rest_steps):
        assert not still.at_rest
        still.update(np.array([0.001 * k, 0.0, 0.0]), q, np.zeros(3), np.zeros(3))  # moving pose, zero velocity
    assert still.at_rest  # the velocity test alone


def test_same_seed_same_rest_poses(tmp_path):
    spec = _pile(tmp_path, n=6)
    a = settle(spec, make_rng(7), resample=True)
    b = settle(spec, make_rng(7), resample=True)
    c = settle(spec, make_rng(8), resample=True)
    assert a.steps == b.steps
    for oa, ob in zip(a.spec.objects, b.spec.objects, strict=True):
        assert np.array_equal(oa.T_world_obj, ob.T_world_obj)
    assert not all(
        np.allclose(oa.T_world_obj, oc.T_world_obj) for oa, oc in zip(a.spec.objects, c.spec.objects, strict=True)
    )


# ------------------------------------------------------------------------------------------------ failure paths
def test_failure_reasons():
    cfg = PhysicsConfig()
    ok = (np.array([0.0, 0.0, 0.05]), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3))

    def reason(i: int, value) -> str | None:
        state = list(ok)
        state[i] = np.asarray(value, dtype=float)
        return physics._failure(*state, BOX, 2.0, cfg)

    assert physics._failure(*ok, BOX, 2.0, cfg) is None
    assert reason(0, [np.nan, 0, 0]).startswith("exploded")
    assert reason(2, [0, 0, -11.0]).startswith("exploded: speed")
    assert reason(3, [0, 400.0, 0]).startswith("exploded: angular")
    assert reason(0, [0.4, 0, 0.05]).startswith("left the box")
    assert reason(0, [0, -0.35, 0.05]).startswith("left the box")
    assert "floor" in reason(0, [0, 0, -0.05])
    assert "ceiling" in reason(0, [0, 0, 2.5])


def test_object_leaving_the_box_is_redropped(tmp_path):
    # The first drop pose is outside the box: the object falls past the wall, the attempt fails, the resampled
    # drop lands inside and nothing is lost.
    path = _shapes(tmp_path)["box"]
    spec = _spec([_inst(1, path, make_T(np.eye(3), [0.6, 0.0, 0.2])), _inst(2, _shapes(tmp_path)["sphere"])])
    spec.objects[1].T_world_obj = make_T(np.eye(3), [0.0, 0.0, 0.1])
    res = settle(spec, make_rng(9), PhysicsConfig())
    assert res.attempts == 2 and res.dropped == [] and res.at_rest
    assert res.total_steps > res.steps
    for o in res.spec.objects:
        v = _world_vertices(o)
        assert np.all(np.abs(v[:, :2]) <= 0.302) and v[:, 2].min() > -0.002


def test_object_that_keeps_failing_is_dropped(tmp_path, monkeypatch):
    # Instance 2 is always dropped outside the box: after max_object_failures failed attempts it is removed and
    # recorded, and the scene settles without it.
    shapes = _shapes(tmp_path)
    spec = _spec([_inst(1, shapes["box"]), _inst(2, shapes["cylinder"]), _inst(3, shapes["sphere"])])
    real = physics.sample_drop_poses

    def outside_for_2(s, rng, cfg=None):
        out = real(s, rng, cfg)
        for o in out.objects:
            if o.inst_id == 2:
                o.T_world_obj = make_T(np.eye(3), [0.0, 0.8, 0.2])
        return out

    monkeypatch.setattr(physics, "sample_drop_poses", outside_for_2)
    cfg = PhysicsConfig(max_drop_attempts=3, max_object_failures=2)
    res = settle(spec, make_rng(10), cfg, resample=True)
    assert [i for i, _ in res.dropped] == [2]
    assert res.dropped[0][1].startswith("left the box") and "2 attempts" in res.dropped[0][1]
    assert res.attempts == 3 and res.at_rest
    assert [o.inst_id for o in res.spec.objects] == [1, 3]
    assert [o.inst_id for o in spec.objects] == [1, 2, 3]  # input untouched


def test_explosion_on_last_attempt_removes_only_that_object(tmp_path, monkeypatch):
    # A speed limit below what a 0.3 m fall reaches makes the falling box "explode" every attempt (the resampler is
    # patched to repeat the same drop); on the last attempt it is removed mid-simulation and the sphere that was
    # already lying on the floor is kept.
    shapes = _shapes(tmp_path)
    spec = _spec([
        _inst(1, shapes["box"], make_T(np.eye(3), [0.1, 0.0, 0.35])),
        _inst(2, shapes["sphere"], make_T(np.eye(3), [-0.15, 0.0, 0.0402])),
    ])
    monkeypatch.setattr(physics, "sample_drop_poses", lambda s, rng, cfg=None: s)
    cfg = PhysicsConfig(explode_lin_vel_mps=1.5, max_drop_attempts=2, max_object_failures=5)
    res = settle(spec, make_rng(11), cfg)
    assert res.attempts == 2
    assert [i for i, _ in res.dropped] == [1] and res.dropped[0][1].startswith("exploded: speed")
    assert [o.inst_id for o in res.spec.objects] == [2] and res.at_rest


def test_never_at_rest_is_dropped_on_last_attempt(tmp_path):
    path = _shapes(tmp_path)["box"]
    spec = _spec([_inst(1, path, make_T(np.eye(3), [0.0, 0.0, 0.2]))])
    res = settle(spec, make_rng(12), PhysicsConfig(max_sim_time_s=0.05, max_drop_attempts=1))
    assert res.dropped and res.dropped[0][0] == 1 and res.dropped[0][1].startswith("not at rest")
    assert res.spec.objects == [] and res.at_rest


def test_clients_are_disconnected_even_on_errors(tmp_path, monkeypatch):
    # Keep the BulletClient objects alive: their __del__ would disconnect them and hide a missing disconnect.
    clients = []
    real_init = physics._Simulation.__init__

    def recording_init(self, box, cfg):
        real_init(self, box, cfg)
        clients.append((self.client, self.client._client))

    monkeypatch.setattr(physics._Simulation, "__init__", recording_init)
    spec = _spec([_inst(1, _shapes(tmp_path)["box"], make_T(np.eye(3), [0.6, 0.0, 0.2]))])
    settle(spec, make_rng(13))  # two attempts: the first leaves the box
    assert len(clients) == 2

    def broken_add(self, g, T, mass):
        raise RuntimeError("boom")

    monkeypatch.setattr(physics._Simulation, "add", broken_add)
    with pytest.raises(RuntimeError, match="boom"):
        settle(spec, make_rng(13))
    assert len(clients) == 3
    for client, cid in clients:
        assert client._client == -1  # BulletClient marks itself disconnected
        assert not pybullet.isConnected(physicsClientId=cid)


def test_empty_scene(tmp_path):
    res = settle(_spec([]), make_rng(0), resample=True)
    assert res.at_rest and res.steps == 0 and res.spec.objects == [] and res.dropped == []


def test_invalid_drop_pose_is_rejected(tmp_path):
    path = _shapes(tmp_path)["box"]
    bad = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection, not a rotation
    with pytest.raises(ValueError, match="drop pose"):
        settle(_spec([_inst(1, path, bad)]), make_rng(0))
