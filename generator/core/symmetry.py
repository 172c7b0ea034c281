"""Symmetries of a rigid object, detected from its canonical mesh (issue 37, "Symmetries").

``detect_symmetries(V, F)`` returns the object's rotational symmetries in BOP's conventions ([BOP-fmt],
bop_toolkit's ``docs/bop_datasets_format.md`` and ``misc.get_symmetry_transformations``), in the mesh's units
(metres for our canonical meshes):

* ``"continuous"``: ``[{"axis": [x, y, z], "offset": [x, y, z]}]``, a unit axis and a point on it (the surface
  centroid); the object is unchanged by any rotation about that line.
* ``"discrete"``: ``[4x4 row-major nested lists]``, rigid transforms ``p -> R p + t`` (``t`` in mesh units) that leave
  the object unchanged, non-identity, deduplicated, and without the ones a continuous axis implies (rotations about
  it, and of two elements differing by such a rotation only one is listed), as bop_toolkit composes them:
  every discrete element (and the identity) times the rotations about the continuous axes.

``detect_cached`` caches detections by mesh file content (in memory, optionally in a JSON file);
``as_dataset_symmetry`` turns that into the ``symmetry`` value of a ``dataset.json`` object row (BOP's key names,
metres; ``docs/FORMAT.md``), which ``generator.formats.bop_export`` writes to ``models_info.json`` in mm.

Method (numpy + ``scipy.spatial.cKDTree``):

1. The surface's centroid and second moments, exact from the triangles (``A/12 (a aᵀ + b bᵀ + c cᵀ + s sᵀ)``,
   ``s = a + b + c``); candidate axes through the centroid = the principal axes of the surface's inertia; where
   eigenvalues tie (relative gap < ``TIE_REL``) the eigenvectors of the tie are arbitrary, and the stored frame's
   x / y / z axes (canonical meshes have their symmetry axes there) and directions from the shape (the farthest
   vertex's, projected onto the tied plane, and its perpendicular) replace them. Axes within ``SAME_DEG``: one.
2. Area-weighted surface samples, seeded: a reference set ``R`` (``n_samples``) and an independent query set ``Q``
   (``n_samples // 4``), drawn the same way.
3. The accept test of a transform ``T``: ``mean_q min_r |T q - r| - baseline < tol * diameter`` (the issue's rule:
   mean closest-point distance, 1 % of the diameter by default), where ``baseline`` is the same mean for the
   identity. Even an exact symmetry has a nonzero mean distance between two finite sample sets (about half the
   sample spacing, ~0.6 % of the diameter for a sphere at 20000 samples: most of the tolerance); since ``T Q`` of an
   exact symmetry is distributed as ``Q``, its score equals the identity's up to noise, so the test measures only
   the displacement ``T`` causes. ``diameter`` is BOP's (``generator.core.mesh.mesh_diameter``, exact; for convex
   hulls of more than 4000 vertices a lower bound within ~0.1 %, ``scale_diameter``: the exact one is all-pairs).
4. Continuous: an axis passes when the rotations by ``CONTINUOUS_ANGLES_DEG`` (7 angles, none a multiple of another
   nor of 360° / n for small n) all pass. Two non-parallel continuous axes: every rotation (a sphere); then the
   stored frame's three axes are reported and no discrete elements.
5. Discrete: rotations by 360° / n (n = 2..6) about each candidate axis not a continuous axis, the axis's order
   the largest n whose turn and its divisors' turns pass (an n-gon is not also taken as 5-fold where the tolerance
   lets that turn pass alone); then the closure of the accepted turns under composition (each product tested too:
   the turns' powers, and a cube's 90° turns give its 24 rotations), at most ``MAX_GROUP`` elements; elements
   within ``SAME_DEG`` of each other count as one. (If a turn's power ``R^k``, k coprime to n, were a symmetry, so
   would be ``R`` itself: testing the 360° / n turn alone finds every cyclic subgroup of these orders.)

Values are rounded (``ROUND_DECIMALS``) and axes within ``SNAP`` of a frame axis snapped to it, so the output is
stable across platforms. Deterministic by ``seed``. Time at 20000 samples (measured on a 2-core machine shared with
a training run): 0.1-0.4 s per object (boxes, cylinders, capsules, ellipsoids, a sphere, asymmetric meshes), 0.3-0.9 s
for a cube (its 24-element group's products are each tested), 0.7-1.5 s for 80000-face meshes.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CONTINUOUS_ANGLES_DEG",
    "as_dataset_symmetry",
    "detect_cached",
    "detect_symmetries",
    "is_symmetric",
    "rotation_about",
    "scale_diameter",
    "surface_moments",
    "symmetry_error",
]

#: Rotation angles a continuous axis must pass (degrees): none divides another or 360° for small orders.
CONTINUOUS_ANGLES_DEG = (37.0, 71.0, 113.0, 151.0, 197.0, 239.0, 283.0)
#: Discrete orders tried about each candidate axis (the rotation by 360° / n).
DISCRETE_ORDERS = (2, 3, 4, 5, 6)
#: Two inertia eigenvalues closer than this (relative to the largest) count as a tie.
TIE_REL = 0.05
#: Largest group kept (the closure stops there; a cube has 24 rotations, an icosahedron 60).
MAX_GROUP = 60
#: Candidate axes and group elements closer than this (degrees) count as one.
SAME_DEG = 5.0
#: An axis within this (sine of the angle) of a frame axis is snapped onto it.
SNAP = 1e-6
ROUND_DECIMALS = 10


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` (radians) about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def surface_moments(V: np.ndarray, F: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(area, centroid (3,), covariance (3, 3) about the centroid) of the triangle surface, exact."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    A = float(area.sum())
    if not A > 0:
        raise ValueError("detect_symmetries: the mesh has no surface area")
    s = a + b + c
    centroid = (area[:, None] * s).sum(0) / (3.0 * A)
    M = np.einsum("f,fi,fj->ij", area / 12.0, a, a) + np.einsum("f,fi,fj->ij", area / 12.0, b, b)
    M += np.einsum("f,fi,fj->ij", area / 12.0, c, c) + np.einsum("f,fi,fj->ij", area / 12.0, s, s)
    cov = M / A - np.outer(centroid, centroid)
    return A, centroid, 0.5 * (cov + cov.T)


def _sample(V: np.ndarray, F: np.ndarray, area: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    f = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    a, b, c = V[F[f, 0]], V[F[f, 1]], V[F[f, 2]]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


class _Tester:
    """The accept test on one mesh: reference tree, query samples, the identity's baseline."""

    def __init__(self, V: np.ndarray, F: np.ndarray, centroid: np.ndarray, n_samples: int, seed: int) -> None:
        from scipy.spatial import cKDTree

        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        rng = np.random.default_rng(seed)
        self.c = centroid
        self.R = _sample(V, F, area, n_samples, rng)
        self.Q = _sample(V, F, area, max(n_samples // 4, 1), rng) - centroid
        self.tree = cKDTree(self.R)
        self.calls = 0
        self.baseline = self.score(np.eye(3))

    def score(self, R: np.ndarray) -> float:
        """Mean closest-point distance from the query samples rotated by ``R`` about the centroid to the reference."""
        self.calls += 1
        d, _ = self.tree.query(self.Q @ R.T + self.c, k=1)
        return float(d.mean())

    def passes(self, R: np.ndarray, limit: float) -> bool:
        """``score(R) - baseline < limit``, decided exactly but cheaply: the queries go in chunks with distances
        capped at ``cap`` (capped ones count ``cap``, a lower bound), stopping as soon as the lower bound of the
        mean reaches the threshold; a pass with capped distances is recomputed uncapped."""
        self.calls += 1
        thr = self.baseline + limit
        cap = 4.0 * thr
        P = self.Q @ R.T + self.c
        n = len(P)
        total, capped = 0.0, False
        for lo in range(0, n, self.CHUNK):
            d, _ = self.tree.query(P[lo:lo + self.CHUNK], k=1, distance_upper_bound=cap)
            far = ~np.isfinite(d)
            capped |= bool(far.any())
            total += float(np.where(far, cap, d).sum())
            if total / n >= thr:
                return False
        if capped:
            total = float(self.tree.query(P, k=1)[0].sum())
        return total / n < thr

    CHUNK = 1024


def symmetry_error(V: np.ndarray, F: np.ndarray, T: np.ndarray, *, n_samples: int = 20000, seed: int = 1) -> float:
    """How far the rigid transform ``T`` (4x4, mesh units) moves the surface, as a fraction of the diameter: the mean
    closest-point distance from ``T`` applied to surface samples to other samples, minus the same for the identity
    (the accept test of ``detect_symmetries``; a symmetry gives about 0, below ``tol``)."""
    from scipy.spatial import cKDTree

    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    R, Q = _sample(V, F, area, n_samples, rng), _sample(V, F, area, max(n_samples // 4, 1), rng)
    tree = cKDTree(R)
    moved = tree.query(Q @ T[:3, :3].T + T[:3, 3], k=1)[0].mean()
    return float((moved - tree.query(Q, k=1)[0].mean()) / scale_diameter(V))


def _canonical_axis(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = int(np.argmax(np.abs(a)))
    if a[k] < 0:
        a = -a
    if np.linalg.norm(np.delete(a, k)) < SNAP:
        a = np.eye(3)[k]
    return a


def _parallel(a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> bool:
    return float(np.linalg.norm(np.cross(a, b))) < eps


def _candidate_axes(cov: np.ndarray, V: np.ndarray, c: np.ndarray) -> list[np.ndarray]:
    """Principal axes with distinct eigenvalues; where eigenvalues tie (their eigenvectors are then arbitrary) the
    stored frame's axes, and directions from the shape instead: in a tied plane the farthest vertex's direction
    projected onto it and its perpendicular there, for a full tie the farthest vertex's direction."""
    w, U = np.linalg.eigh(cov)
    scale = max(float(w.max()), 1e-300)
    tie01, tie12 = w[1] - w[0] < TIE_REL * scale, w[2] - w[1] < TIE_REL * scale
    axes: list[np.ndarray] = []
    if not (tie01 or tie12):
        axes = [U[:, k] for k in range(3)]
    else:
        if tie01 != tie12:
            axes.append(U[:, 2] if tie01 else U[:, 0])  # the unique axis
        axes += [np.eye(3)[k] for k in range(3)]
        D = V - c
        far = D[int(np.argmax(np.einsum("ij,ij->i", D, D)))]
        if tie01 != tie12:
            n = axes[0]
            p = far - (far @ n) * n
            if np.linalg.norm(p) > 1e-12 * np.sqrt(scale):
                axes += [p, np.cross(n, p)]
        elif np.linalg.norm(far) > 0:
            axes.append(far)
    out: list[np.ndarray] = []
    for a in axes:
        a = _canonical_axis(a)
        if not any(abs(float(a @ b)) > np.cos(np.deg2rad(SAME_DEG)) for b in out):
            out.append(a)
    return out


def _angle(R1: np.ndarray, R2: np.ndarray) -> float:
    """The angle of the rotation ``R1ᵀ R2`` (radians)."""
    return float(np.arccos(np.clip((np.trace(R1.T @ R2) - 1.0) / 2.0, -1.0, 1.0)))


def _same(R1: np.ndarray, R2: np.ndarray) -> bool:
    """Within ``SAME_DEG``: one element (an object passing both is symmetric under the small turn between them)."""
    return _angle(R1, R2) < np.deg2rad(SAME_DEG)


def _about(R: np.ndarray, axis: np.ndarray) -> bool:
    """``R`` is a rotation about ``axis`` (it fixes the axis)."""
    return float(np.linalg.norm(R @ axis - axis)) < 1e-6


def _clean(x: np.ndarray) -> list[Any]:
    y = np.round(np.asarray(x, dtype=np.float64), ROUND_DECIMALS) + 0.0  # + 0.0: no -0.0
    return y.tolist()


def scale_diameter(V: np.ndarray, exact_up_to: int = 4000) -> float:
    """The diameter the tolerance is relative to: ``generator.core.mesh``'s exact one (all pairs of convex-hull
    vertices) when the hull has at most ``exact_up_to`` vertices, else a lower bound within about 0.1 % (a sphere of
    40000 hull vertices): the farthest pair among the ``exact_up_to / 2`` hull vertices farthest from the centroid
    and as many spread over the rest, and a few rounds of "the vertex farthest from the last one"."""
    from generator.core.mesh import hull_vertices, max_pairwise_distance

    H = hull_vertices(np.asarray(V, dtype=np.float64))
    if len(H) <= exact_up_to:
        return max_pairwise_distance(H)
    r = np.linalg.norm(H - H.mean(0), axis=1)
    order = np.argsort(-r, kind="stable")
    half = exact_up_to // 2
    rest = order[half:]
    pick = np.concatenate([order[:half], rest[np.linspace(0, len(rest) - 1, half).astype(int)]])
    best = max_pairwise_distance(H[pick])
    i = int(order[0])
    for _ in range(4):
        d = np.linalg.norm(H - H[i], axis=1)
        i = int(np.argmax(d))
        best = max(best, float(d[i]))
    return best


def detect_symmetries(V: np.ndarray, F: np.ndarray, *, tol: float = 0.01, n_samples: int = 20000, seed: int = 0,
                      diameter: float | None = None, details: bool = False) -> dict[str, Any]:
    """The rotational symmetries of the triangle mesh ``(V, F)`` (module docstring: method, conventions).

    Args:
        V: (N, 3) vertices, any unit (the output's offsets and translations are in the same unit).
        F: (M, 3) triangles.
        tol: accept a transform when the mean closest-point distance it adds is below ``tol * diameter``.
        n_samples: reference surface samples (the query set has a quarter of them).
        seed: sampling seed; the result is a function of ``(V, F, tol, n_samples, seed, diameter)``.
        diameter: the object's diameter when the caller has it (dataset.json's ``diameter_m``); default
            ``scale_diameter(V)``.
        details: also return ``"details"``: centroid, diameter, baseline, candidate axes, tests run, seconds.

    Returns:
        ``{"continuous": [{"axis", "offset"}], "discrete": [4x4 nested lists]}`` (both empty: asymmetric).
    """
    t0 = time.perf_counter()
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    if not (len(V) and len(F)) or not np.isfinite(V).all():
        raise ValueError("detect_symmetries: needs a finite triangle mesh with faces")
    _, c, cov = surface_moments(V, F)
    diameter = float(diameter) if diameter is not None else scale_diameter(V)
    if not (np.isfinite(diameter) and diameter > 0):
        raise ValueError(f"detect_symmetries: invalid diameter {diameter!r}")
    limit = float(tol) * diameter
    test = _Tester(V, F, c, int(n_samples), int(seed))
    axes = _candidate_axes(cov, V, c)

    def ok(R: np.ndarray) -> bool:
        return test.passes(R, limit)

    continuous: list[np.ndarray] = []
    for a in axes:
        if all(ok(rotation_about(a, np.deg2rad(t))) for t in CONTINUOUS_ANGLES_DEG):
            continuous.append(a)
            if len(continuous) == 2:  # two axes: every rotation
                break
    sphere = len(continuous) >= 2
    if sphere:
        continuous = [np.eye(3)[k] for k in range(3)]

    group: list[np.ndarray] = []  # accepted non-identity rotations (about the centroid)

    def implied(R: np.ndarray) -> bool:
        return any(_about(R, a) for a in continuous)

    def known(R: np.ndarray) -> bool:
        return _same(R, np.eye(3)) or any(_same(R, G) for G in group)

    if not sphere:
        for a in axes:
            if any(_parallel(a, b) for b in continuous):
                continue
            # The 360° / n turns that pass; the axis's order: the largest n all of whose divisors > 1 passed too
            # (one cyclic group per axis: an n-gon is not also taken as (n-1)-fold when the tolerance allows that
            # turn alone). Its powers come from the closure below.
            passed = {n for n in DISCRETE_ORDERS if ok(rotation_about(a, 2.0 * np.pi / n))}
            orders = [n for n in sorted(passed) if all(d in passed for d in DISCRETE_ORDERS if n % d == 0)]
            if orders:
                R = rotation_about(a, 2.0 * np.pi / orders[-1])
                if not known(R):
                    group.append(R)
        # Closure under composition (every product tested as well), bounded.
        rejected: list[np.ndarray] = []
        frontier = list(group)
        while frontier and len(group) < MAX_GROUP:
            new = []
            for A in frontier:
                for B in list(group):
                    for P in (A @ B, B @ A):
                        if len(group) >= MAX_GROUP or known(P) or implied(P) or any(_same(P, X) for X in rejected):
                            continue
                        if ok(P):
                            group.append(P)
                            new.append(P)
                        else:
                            rejected.append(P)
            frontier = new
        # Without the ones a continuous axis implies: rotations about it, and one per coset of its rotations.
        # Of equivalent elements the one closest to a signed permutation (a flip about a frame axis) is listed.
        kept: list[np.ndarray] = []
        for R in sorted(group, key=lambda R: float(np.minimum(np.abs(R), np.abs(1.0 - np.abs(R))).sum())):
            if implied(R):
                continue
            if any(any(_about(K.T @ R, a) for a in continuous) for K in kept):
                continue
            kept.append(R)
        group = kept

    def rigid(R: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ c
        return T

    out: dict[str, Any] = {
        "continuous": [{"axis": _clean(a), "offset": _clean(c)} for a in continuous],
        "discrete": [_clean(rigid(R)) for R in group],
    }
    if details:
        out["details"] = {
            "centroid": c.tolist(), "diameter": diameter, "tol": float(tol), "baseline": test.baseline,
            "baseline_rel": test.baseline / diameter, "candidate_axes": [a.tolist() for a in axes],
            "sphere": sphere, "tests": test.calls, "n_samples": int(n_samples),
            "seconds": time.perf_counter() - t0,
        }
    return out


def as_dataset_symmetry(sym: dict[str, Any] | None) -> dict[str, Any] | None:
    """``detect_symmetries``' result -> a ``dataset.json`` object's ``symmetry`` value (``docs/FORMAT.md``):
    ``{"symmetries_discrete": [4x4 nested, t in metres], "symmetries_continuous": [{"axis", "offset" (m)}]}`` with
    only the non-empty keys, or None for an object without symmetries."""
    if not sym:
        return None
    out: dict[str, Any] = {}
    if sym.get("discrete"):
        out["symmetries_discrete"] = [np.asarray(T, dtype=np.float64).reshape(4, 4).tolist() for T in sym["discrete"]]
    if sym.get("continuous"):
        out["symmetries_continuous"] = [{"axis": [float(v) for v in s["axis"]],
                                         "offset": [float(v) for v in s.get("offset", (0.0, 0.0, 0.0))]}
                                        for s in sym["continuous"]]
    return out or None


_CACHE: dict[str, dict[str, Any]] = {}  # in memory: key (mesh content + settings) -> detect_symmetries' result
CACHE_FILE = "symmetries.json"


def detect_cached(mesh_path: str | os.PathLike[str], load: Callable[[], tuple[np.ndarray, np.ndarray]], *,
                  cache_dir: str | os.PathLike[str] | None = None, **kw: Any) -> dict[str, Any]:
    """``detect_symmetries(*load(), **kw)`` for the mesh file ``mesh_path``, cached by the file's content (SHA-256)
    and the settings: in memory, and in ``cache_dir/symmetries.json`` when ``cache_dir`` is given (read when there,
    written when the folder can be written; a read-only or missing dataset folder only costs the detection)."""
    digest = hashlib.sha256(Path(mesh_path).read_bytes()).hexdigest()
    key = f"{digest}:{json.dumps(kw, sort_keys=True)}"
    if key in _CACHE:
        return _CACHE[key]
    disk: dict[str, Any] = {}
    path = Path(cache_dir) / CACHE_FILE if cache_dir is not None else None
    if path is not None:
        try:
            loaded = json.loads(path.read_text())
            disk = loaded if isinstance(loaded, dict) else {}
        except (OSError, ValueError):
            disk = {}
        hit = disk.get(key)
        if isinstance(hit, dict) and isinstance(hit.get("continuous"), list) and isinstance(hit.get("discrete"), list):
            _CACHE[key] = {"continuous": hit["continuous"], "discrete": hit["discrete"]}
            return _CACHE[key]
    V, F = load()
    sym = detect_symmetries(V, F, **{k: v for k, v in kw.items() if k != "details"})
    _CACHE[key] = sym
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{CACHE_FILE}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({**disk, key: sym}, sort_keys=True))
            os.replace(tmp, path)
        except OSError:
            pass
    return sym


def is_symmetric(sym: dict[str, Any] | None) -> bool:
    """A ``detect_symmetries`` result (or dataset.json's form) lists at least one symmetry."""
    return bool(sym) and any(sym.get(k) for k in ("continuous", "discrete", "symmetries_continuous",
                                                   "symmetries_discrete"))
