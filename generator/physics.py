"""Physics stage: drop a scene's objects into the box and let PyBullet settle them (drop poses in, rest poses out).

Frames and units follow ``generator.core.conventions``: metres, seconds, kilograms; world z up with the box floor the
plane
z = 0 centred on the origin; ``ObjectInstance.T_world_obj`` (4, 4) maps canonical-mesh points to world points.

PyBullet's frames, and why we convert
    A PyBullet body's base frame is its *inertial* frame (centre of mass, principal axes of inertia);
    ``getBasePositionAndOrientation`` reports that frame, not the frame the mesh was written in. Every object here
    is built in its own "body" frame ``b`` = the centre of mass and principal axes of its collision geometry, computed
    by us (``_ObjectGeometry.T_obj_body``): the hull vertices are handed to PyBullet already expressed in ``b``
    (or, for a convex-decomposition file, through ``collisionFramePosition`` / ``collisionFrameOrientation``), and
    the inertia diagonal is set explicitly. PyBullet's base frame is then exactly ``b``, and
    ``T_world_obj = T_world_body @ inv(T_obj_body)`` converts at the edge, in ``_Simulation.T_world_obj``. The test
    ``test_rest_pose_refers_to_mesh_origin`` pins this with meshes whose origin is far from their centre of mass.

PyBullet quaternions are (x, y, z, w); they are converted at the PyBullet calls (``quat_wxyz_to_xyzw``, and a tuple
swap in ``_Simulation.raw_state``) and never leave this module.

One ``BulletClient`` in DIRECT mode per simulation attempt (so a retry starts from a fresh engine and results do not
depend on earlier attempts), closed by ``_Simulation.__exit__`` / on a failed set-up: no global PyBullet state, at
most one client alive, nothing accumulates across scenes in a long-running worker.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from generator.quiet import quiet_c_output

with quiet_c_output():  # pybullet prints its build banner from C at import
    import pybullet
    from pybullet_utils import bullet_client

from generator.config import PhysicsConfig  # the settings: a typed section of the render config, checked at load
from generator.core.bodies import _geometry, _load_vertices, _ObjectGeometry, _read_obj  # noqa: F401
from generator.core.conventions import (
    invert_T,
    is_rotation,
    make_T,
    matrix_to_quat,
    quat_to_matrix,
    quat_wxyz_to_xyzw,
    random_rotation,
)
from generator.core.spec import BoxSpec, ObjectInstance, SceneSpec

__all__ = ["PhysicsConfig", "SettleResult", "sample_drop_poses", "settle"]


@dataclass
class SettleResult:
    """Outcome of ``settle``.

    ``spec``: a copy of the input spec whose objects hold their rest poses ``T_world_obj`` (4, 4) (canonical-mesh
    origin, see the module docstring), without the dropped objects. ``sim_time_s`` / ``steps``: simulated time and
    ``timestep_s`` steps of the attempt whose poses are returned; ``total_steps`` over all attempts. ``at_rest``:
    every returned object met the rest test. ``attempts``: simulations run (1 = the first drop worked).
    ``dropped``: ``(inst_id, reason)`` of each object removed from the scene. ``unsettled``: inst_ids returned but
    still moving at the time cap. ``max_penetration_m``: deepest contact penetration between any two bodies at the
    end (>= 0; a few tenths of a mm is normal). ``wall_time_s`` and ``timings`` (seconds per phase: ``load``,
    ``simulate``) measure the cost.
    """

    spec: SceneSpec
    sim_time_s: float
    steps: int
    at_rest: bool
    attempts: int
    dropped: list[tuple[int, str]] = field(default_factory=list)
    unsettled: list[int] = field(default_factory=list)
    total_steps: int = 0
    max_penetration_m: float = 0.0
    wall_time_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------- drop poses
def _sample_poses(
    geoms: list[_ObjectGeometry], box: BoxSpec, rng: np.random.Generator, cfg: PhysicsConfig
) -> list[np.ndarray]:
    """Drop poses T_world_obj (4, 4) for ``geoms``, in order (see ``sample_drop_poses``)."""
    hx, hy = box.size[0] / 2.0, box.size[1] / 2.0
    lo, hi = cfg.drop_height_m
    gap = cfg.drop_gap_m
    placed: list[tuple[np.ndarray, float]] = []  # (sphere centre (3,), radius) in the world
    poses = []
    for g in geoms:
        r = g.sphere_radius
        # Inner footprint shrunk by the radius and gap; an object wider than the box goes to the centre line.
        mx, my = max(hx - r - gap, 0.0), max(hy - r - gap, 0.0)
        c = np.array([rng.uniform(-mx, mx), rng.uniform(-my, my), r + rng.uniform(lo, hi)])
        # Lift until the sphere clears every placed sphere it overlaps: each lift rests it exactly on the offender,
        # z only grows and there are finitely many spheres, so this terminates.
        moved = True
        while moved:
            moved = False
            for c_j, r_j in placed:
                need = r + r_j + gap
                d = c - c_j
                if d @ d < need * need - 1e-12:
                    dxy2 = d[0] ** 2 + d[1] ** 2
                    c[2] = c_j[2] + math.sqrt(max(need * need - dxy2, 0.0)) + 1e-9
                    moved = True
        placed.append((c.copy(), r))
        R = random_rotation(rng)
        poses.append(make_T(R, c - R @ g.sphere_center))  # the sphere centre is at g.sphere_center in the object frame
    return poses


def sample_drop_poses(spec: SceneSpec, rng: np.random.Generator, cfg: PhysicsConfig | None = None) -> SceneSpec:
    """A copy of ``spec`` with collision-free random drop poses ``T_world_obj`` (4, 4) for every object.

    Rotation: uniform on SO(3) (a random unit quaternion, wxyz). Position: the bounding sphere of the canonical mesh
    lies inside the box's inner footprint at least ``cfg.drop_gap_m`` from the walls, its lowest point
    ``cfg.drop_height_m`` above the floor; objects whose spheres would overlap (within ``drop_gap_m``) are stacked
    on top of each other. The spheres never overlap, so no object starts interpenetrating another. Objects are
    placed in ``spec.objects`` order, so a seed gives the same poses every time.
    """
    cfg = cfg or PhysicsConfig()
    out = copy.deepcopy(spec)
    poses = _sample_poses([_geometry(o) for o in out.objects], out.box, rng, cfg)
    for o, T in zip(out.objects, poses, strict=True):
        o.T_world_obj = T
    return out


# ------------------------------------------------------------------------------------------------------ simulation
class _Simulation:
    """One PyBullet DIRECT client holding the box (floor half-space + four thick walls) and the objects.

    The only class that talks to PyBullet; use as a context manager so the client is always disconnected.
    """

    def __init__(self, box: BoxSpec, cfg: PhysicsConfig):
        self.cfg = cfg
        with quiet_c_output():  # "argv[0]=" on every connect would break the progress bars
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self._shapes: dict[str | int, int] = {}
        try:
            self._build_box(box)
        except BaseException:
            self.client.disconnect()  # __exit__ never runs when __init__ raises
            raise

    def _build_box(self, box: BoxSpec) -> None:
        cfg, c = self.cfg, self.client
        c.setGravity(0.0, 0.0, -cfg.gravity_mps2)
        # stepSimulation advances timestep_s in `substeps` solver steps of timestep_s / substeps.
        c.setPhysicsEngineParameter(
            fixedTimeStep=cfg.timestep_s, numSubSteps=cfg.substeps, numSolverIterations=cfg.solver_iterations
        )
        self.static_ids = [c.createMultiBody(0.0, c.createCollisionShape(pybullet.GEOM_PLANE))]
        hx, hy, hz = box.size[0] / 2.0, box.size[1] / 2.0, box.size[2] / 2.0
        t = cfg.wall_thickness_m / 2.0
        # Walls' inner faces lie on x = +-hx and y = +-hy; they overlap at the corners so no gap opens there.
        for pos, half in [
            ((hx + t, 0.0, hz), (t, hy + 2 * t, hz)),
            ((-hx - t, 0.0, hz), (t, hy + 2 * t, hz)),
            ((0.0, hy + t, hz), (hx + 2 * t, t, hz)),
            ((0.0, -hy - t, hz), (hx + 2 * t, t, hz)),
        ]:
            shape = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
            self.static_ids.append(c.createMultiBody(0.0, shape, basePosition=pos))
        for b in self.static_ids:
            self._set_contact(b)

    def __enter__(self) -> _Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.disconnect()

    def _set_contact(self, body: int) -> None:
        cfg = self.cfg
        kw = {}
        if cfg.contact_processing_threshold_m is not None:
            kw["contactProcessingThreshold"] = cfg.contact_processing_threshold_m
        self.client.changeDynamics(
            body,
            -1,
            lateralFriction=cfg.lateral_friction,
            rollingFriction=cfg.rolling_friction,
            spinningFriction=cfg.spinning_friction,
            restitution=cfg.restitution,
            **kw,
        )

    def _shape(self, g: _ObjectGeometry) -> int:
        """Collision shape in the body frame, shared between instances of the same geometry."""
        key = g.collision_path if g.collision_path is not None else id(g)
        if key not in self._shapes:
            c = self.client
            if g.hull_body is not None:
                # Vertices without indices: PyBullet builds their convex hull (btConvexHullShape), already centred.
                self._shapes[key] = c.createCollisionShape(pybullet.GEOM_MESH, vertices=g.hull_body.tolist())
            else:
                # PyBullet loads a multi-part OBJ (one `o`/`g` group per convex piece, as V-HACD writes it) as a
                # compound of convex hulls, one per part (checked: a ray through the gap between two parts misses).
                # The collision frame places the file's object frame in the body frame: T_body_obj.
                T_body_obj = invert_T(g.T_obj_body)
                q = quat_wxyz_to_xyzw(matrix_to_quat(T_body_obj[:3, :3]))
                self._shapes[key] = c.createCollisionShape(
                    pybullet.GEOM_MESH,
                    fileName=g.collision_path,
                    collisionFramePosition=T_body_obj[:3, 3].tolist(),
                    collisionFrameOrientation=q.tolist(),
                )
            if self._shapes[key] < 0:
                raise RuntimeError(f"PyBullet could not create a collision shape for {g.collision_path or 'a hull'}")
        return self._shapes[key]

    def add(self, g: _ObjectGeometry, T_world_obj: np.ndarray, mass_kg: float) -> int:
        c = self.client
        T_world_body = T_world_obj @ g.T_obj_body
        q = quat_wxyz_to_xyzw(matrix_to_quat(T_world_body[:3, :3]))
        body = c.createMultiBody(
            baseMass=mass_kg,
            baseCollisionShapeIndex=self._shape(g),
            basePosition=T_world_body[:3, 3].tolist(),
            baseOrientation=q.tolist(),
        )
        cfg = self.cfg
        self._set_contact(body)
        c.changeDynamics(
            body,
            -1,
            localInertiaDiagonal=(mass_kg * g.inertia_per_kg).tolist(),
            linearDamping=cfg.linear_damping,
            angularDamping=cfg.angular_damping,
            collisionMargin=cfg.collision_margin_m,
        )
        return body

    def remove(self, body: int) -> None:
        self.client.removeBody(body)

    def step(self) -> None:
        self.client.stepSimulation()

    def state(self, body: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Body-frame position (3,), quaternion wxyz (4,), linear (3,) and angular (3,) velocity in the world."""
        return tuple(np.array(x) for x in self.raw_state(body))  # type: ignore[return-value]

    def raw_state(self, body: int) -> tuple[tuple[float, ...], ...]:
        """``state`` as plain tuples: the per-step loop reads every body every step, and numpy's per-call overhead
        on 3-vectors cost a third of the wall time (profiled)."""
        pos, (x, y, z, w) = self.client.getBasePositionAndOrientation(body)
        lin, ang = self.client.getBaseVelocity(body)
        return pos, (w, x, y, z), lin, ang

    def T_world_obj(self, body: int, g: _ObjectGeometry) -> np.ndarray:
        """Pose (4, 4) of the canonical mesh origin: PyBullet reports the body (inertial) frame, convert back."""
        pos, quat, _, _ = self.state(body)
        return make_T(quat_to_matrix(quat), pos) @ invert_T(g.T_obj_body)

    def max_penetration(self, bodies: list[int]) -> float:
        """Deepest penetration (>= 0, metres) among the current contacts of ``bodies`` with anything."""
        deepest = 0.0
        for b in bodies:
            for cp in self.client.getContactPoints(bodyA=b):
                deepest = max(deepest, -float(cp[8]))  # cp[8]: contactDistance, negative when penetrating
        return deepest


@dataclass
class _Attempt:
    poses: dict[int, np.ndarray]  # inst_id -> rest pose T_world_obj (4, 4) of the objects still in the world
    failures: list[tuple[int, str]]  # (inst_id, reason), in the order they failed
    unsettled: list[int]
    steps: int
    max_penetration_m: float


class _RestTracker:
    """The two rest tests of ``PhysicsConfig`` for one object, updated once per step in O(1)."""

    def __init__(self, cfg: PhysicsConfig):
        self.cfg = cfg
        self.slow_steps = 0  # consecutive steps below both velocity thresholds
        self.anchor: tuple[Sequence[float], Sequence[float]] | None = None  # (pos, quat wxyz) it has stayed near
        self.anchor_steps = 0  # steps since the anchor was set

    def update(self, pos: Sequence[float], quat: Sequence[float], lin: Sequence[float], ang: Sequence[float]) -> None:
        """One step's state: position (3,), quaternion wxyz (4,), linear (3,) and angular (3,) velocity."""
        cfg = self.cfg
        slow = math.hypot(*lin) < cfg.rest_lin_vel_mps and math.hypot(*ang) < cfg.rest_ang_vel_radps
        self.slow_steps = self.slow_steps + 1 if slow else 0
        if self.anchor is not None:
            p0, q0 = self.anchor
            dot = abs(sum(a * b for a, b in zip(q0, quat, strict=True)))  # q and -q are the same rotation
            if math.dist(pos, p0) <= cfg.rest_drift_m and 2.0 * math.acos(min(1.0, dot)) <= cfg.rest_drift_rad:
                self.anchor_steps += 1
                return
        self.anchor, self.anchor_steps = (pos, quat), 0

    @property
    def at_rest(self) -> bool:
        return self.slow_steps >= self.cfg.rest_steps or self.anchor_steps >= self.cfg.rest_drift_steps


def _failure(pos: Sequence[float], quat: Sequence[float], lin: Sequence[float], ang: Sequence[float], box: BoxSpec,
             ceiling: float, cfg: PhysicsConfig) -> str | None:
    """Why an object's state is a failure (explosion, left the box), or None. Positions are the centre of mass."""
    if not all(math.isfinite(v) for x in (pos, quat, lin, ang) for v in x):
        return "exploded: non-finite state"
    speed, spin = math.hypot(*lin), math.hypot(*ang)
    if speed > cfg.explode_lin_vel_mps:
        return f"exploded: speed {speed:.1f} m/s"
    if spin > cfg.explode_ang_vel_radps:
        return f"exploded: angular speed {spin:.0f} rad/s"
    tol = cfg.leave_tolerance_m
    if abs(pos[0]) > box.size[0] / 2.0 + tol or abs(pos[1]) > box.size[1] / 2.0 + tol:
        return f"left the box: centre of mass at ({pos[0]:.3f}, {pos[1]:.3f}) m outside the footprint"
    if pos[2] < -tol:
        return f"left the box: fell through the floor (z = {pos[2]:.3f} m)"
    if pos[2] > ceiling:
        return f"left the box: above the ceiling (z = {pos[2]:.3f} m)"
    return None


def _simulate(
    objs: list[ObjectInstance], geoms: dict[int, _ObjectGeometry], poses: list[np.ndarray], box: BoxSpec,
    cfg: PhysicsConfig, final: bool,
) -> _Attempt:
    """Drop ``objs`` from ``poses`` and step until all rest or the time cap.

    Not ``final``: stop at the first failure (the attempt will be rerun anyway). ``final``: remove failing objects
    and carry on with the rest.
    """
    # Ceiling: well above the highest starting point, so only a real launch trips it.
    top = max((T[2, 3] + geoms[o.inst_id].sphere_radius for o, T in zip(objs, poses, strict=True)), default=0.0)
    ceiling = max(top, box.size[2]) + cfg.ceiling_margin_m
    failures: list[tuple[int, str]] = []
    with _Simulation(box, cfg) as sim:
        bodies = {o.inst_id: sim.add(geoms[o.inst_id], T, o.mass_kg) for o, T in zip(objs, poses, strict=True)}
        rest = {i: _RestTracker(cfg) for i in bodies}
        deadline = max(1, round(cfg.max_sim_time_s / cfg.timestep_s))
        extended = False
        step = 0
        while True:
            if all(r.at_rest for r in rest.values()):
                break
            if step >= deadline:
                moving = [i for i, r in rest.items() if not r.at_rest]
                if final and cfg.drop_unsettled and not extended:
                    # Remove what never settled and give the others time to settle without it.
                    for i in moving:
                        failures.append((i, f"not at rest after {step * cfg.timestep_s:.1f} s"))
                        sim.remove(bodies.pop(i))
                        del rest[i]
                    deadline += max(1, round(cfg.resettle_time_s / cfg.timestep_s))
                    extended = True
                    continue
                break
            sim.step()
            step += 1
            for i, b in list(bodies.items()):
                pos, quat, lin, ang = sim.raw_state(b)
                reason = _failure(pos, quat, lin, ang, box, ceiling, cfg)
                if reason is not None:
                    failures.append((i, reason))
                    if not final:
                        return _Attempt({}, failures, [], step, 0.0)
                    sim.remove(bodies.pop(i))
                    del rest[i]
                    continue
                rest[i].update(pos, quat, lin, ang)
        unsettled = [i for i, r in rest.items() if not r.at_rest]
        if unsettled and not final:
            failures += [(i, f"not at rest after {step * cfg.timestep_s:.1f} s") for i in unsettled]
        rest_poses = {i: sim.T_world_obj(b, geoms[i]) for i, b in bodies.items()}
        return _Attempt(rest_poses, failures, unsettled, step, sim.max_penetration(list(bodies.values())))


def settle(
    spec: SceneSpec, rng: np.random.Generator, cfg: PhysicsConfig | None = None, resample: bool = False
) -> SettleResult:
    """Settle ``spec``'s objects in its box: drop poses (``T_world_obj``) in, rest poses out.

    The first attempt drops the objects from the poses in ``spec`` (``resample=True``: from poses sampled with
    ``rng`` instead); a failed attempt (an object exploded, left the box or never came to rest) is rerun from new
    poses sampled with ``rng``, up to ``cfg.max_drop_attempts`` simulations; objects that keep failing are removed
    and recorded in ``SettleResult.dropped`` (see ``PhysicsConfig``). Collision shapes: the convex pieces of
    ``collision_path`` if given, else the convex hull of the canonical mesh; mass ``mass_kg``, centre of mass and
    inertia from the collision geometry at uniform density. The input spec is not modified.
    """
    cfg = cfg or PhysicsConfig()
    t_start = time.perf_counter()
    for o in spec.objects:
        T = np.asarray(o.T_world_obj, dtype=np.float64)
        valid = T.shape == (4, 4) and np.all(np.isfinite(T)) and is_rotation(T[:3, :3], atol=1e-4)
        if not (resample or valid):
            raise ValueError(f"settle: object {o.inst_id} has no valid drop pose T_world_obj")
        if o.mass_kg <= 0:
            raise ValueError(f"settle: object {o.inst_id} has mass_kg {o.mass_kg} <= 0")
    if len({o.inst_id for o in spec.objects}) != len(spec.objects):
        raise ValueError("settle: inst_id values are not unique")
    geoms = {o.inst_id: _geometry(o) for o in spec.objects}
    t_loaded = time.perf_counter()

    active = list(spec.objects)
    strikes = dict.fromkeys(geoms, 0)
    dropped: list[tuple[int, str]] = []
    total_steps = 0
    attempt = 0
    while True:
        attempt += 1
        final = attempt >= cfg.max_drop_attempts
        if attempt == 1 and not resample:
            poses = [np.asarray(o.T_world_obj, dtype=np.float64) for o in active]
        else:
            # Through the public sampler (one place to sample, and the one place tests patch).
            resampled = sample_drop_poses(dataclasses.replace(spec, objects=active), rng, cfg)
            poses = [o.T_world_obj for o in resampled.objects]
        result = _simulate(active, geoms, poses, spec.box, cfg, final)
        total_steps += result.steps
        if final or not result.failures:
            dropped += result.failures
            break
        last_reason: dict[int, str] = {}
        for i, reason in result.failures:
            strikes[i] += 1
            last_reason[i] = reason
        for i, reason in last_reason.items():
            if strikes[i] >= cfg.max_object_failures:
                dropped.append((i, f"{reason} (in {strikes[i]} attempts)"))
        gone = {i for i, _ in dropped}
        active = [o for o in active if o.inst_id not in gone]

    gone = {i for i, _ in dropped}
    out = copy.deepcopy(spec)
    out.objects = [o for o in out.objects if o.inst_id not in gone]
    for o in out.objects:
        o.T_world_obj = result.poses[o.inst_id]
    t_end = time.perf_counter()
    return SettleResult(
        spec=out,
        sim_time_s=result.steps * cfg.timestep_s,
        steps=result.steps,
        at_rest=not result.unsettled,
        attempts=attempt,
        dropped=dropped,
        unsettled=list(result.unsettled),
        total_steps=total_steps,
        max_penetration_m=result.max_penetration_m,
        wall_time_s=t_end - t_start,
        timings={"load": t_loaded - t_start, "simulate": t_end - t_loaded},
    )
