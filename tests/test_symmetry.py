"""generator.core.symmetry: symmetries detected from a mesh (issue 37, "Symmetries"): a cylinder's continuous axis, a
box's three flips, a cube's 24 rotations, a sphere's every rotation, none for an asymmetric mesh; every returned
symmetry leaves the mesh in place within the tolerance. numpy + scipy only (no trimesh, torch or bpy)."""

import json
import time

import numpy as np
import pytest

from generator.core.symmetry import (
    as_dataset_symmetry,
    detect_symmetries,
    rotation_about,
    surface_moments,
    symmetry_error,
)

TOL = 0.01


# ----------------------------------------------------------------------------------------------- test meshes
def cylinder(r=0.04, h=0.12, n=64):
    """A closed n-gon prism about z (strictly only n-fold symmetric: 1 % of the diameter must accept it as
    continuous)."""
    t = 2 * np.pi * np.arange(n) / n
    ring = np.stack([r * np.cos(t), r * np.sin(t)], 1)
    V = np.concatenate([np.c_[ring, np.full(n, -h / 2)], np.c_[ring, np.full(n, h / 2)],
                        [[0, 0, -h / 2], [0, 0, h / 2]]])
    F = []
    for i in range(n):
        j = (i + 1) % n
        F += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return V, np.array(F)


def box(extents=(0.10, 0.06, 0.03)):
    s = np.asarray(extents, float) / 2
    V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6],
                  [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def icosphere(r=0.05, sub=3):
    p = (1 + 5 ** 0.5) / 2
    V = [np.array(v, float) / np.linalg.norm(v) for v in
         ([-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p], [p, 0, -1],
          [p, 0, 1], [-p, 0, -1], [-p, 0, 1])]
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
         [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
         [8, 6, 7], [9, 8, 1]]
    for _ in range(sub):
        mids: dict = {}

        def mid(a, b, mids=mids):
            k = (min(a, b), max(a, b))
            if k not in mids:
                m = V[a] + V[b]
                V.append(m / np.linalg.norm(m))
                mids[k] = len(V) - 1
            return mids[k]

        F = [g for a, b, c in F for g in ([a, mid(a, b), mid(c, a)], [b, mid(b, c), mid(a, b)],
                                         [c, mid(c, a), mid(b, c)], [mid(a, b), mid(b, c), mid(c, a)])]
    return np.array(V) * r, np.array(F)


def tetra():
    """A scalene tetrahedron: no symmetry."""
    V = np.array([[0, 0, 0], [0.1, 0, 0], [0.013, 0.07, 0], [0.021, 0.034, 0.055]])
    return V, np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])


def potato(seed=4):
    """An icosphere with its vertices pushed in and out at random (a lumpy, asymmetric body)."""
    V, F = icosphere(sub=2)
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(6, 3))
    bump = 1 + 0.25 * np.tanh(np.sin(V @ k.T * 40.0).sum(1) / 2)
    return V * bump[:, None] * [1.0, 0.8, 0.6], F


def moved(V, R, t):
    return V @ np.asarray(R).T + t


def _is_rot(R, axis, angle_deg):
    return np.allclose(R, rotation_about(axis, np.deg2rad(angle_deg)), atol=1e-6)


def _check_applies(V, F, sym, tol=TOL):
    """Every returned symmetry moves the surface by less than tol * diameter (fresh samples, another seed); a
    continuous axis at arbitrary angles too."""
    for T in sym["discrete"]:
        T = np.asarray(T)
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-8) and np.linalg.det(T[:3, :3]) > 0
        assert symmetry_error(V, F, T, seed=7) < tol
    for c in sym["continuous"]:
        a, o = np.asarray(c["axis"]), np.asarray(c["offset"])
        assert np.linalg.norm(a) == pytest.approx(1.0)
        for ang in (13.0, 100.0, 222.0):
            T = np.eye(4)
            T[:3, :3] = rotation_about(a, np.deg2rad(ang))
            T[:3, 3] = o - T[:3, :3] @ o
            assert symmetry_error(V, F, T, seed=7) < tol


def _timed(V, F, **kw):
    t = time.perf_counter()
    s = detect_symmetries(V, F, details=True, **kw)
    return s, time.perf_counter() - t


# ------------------------------------------------------------------------------------------------------ shapes
def test_cylinder_continuous_axis():
    V, F = cylinder(n=64)
    s, dt = _timed(V, F)
    assert [c["axis"] for c in s["continuous"]] == [[0.0, 0.0, 1.0]]
    np.testing.assert_allclose(s["continuous"][0]["offset"], [0, 0, 0], atol=1e-9)
    # the end-over-end flip (one representative: flips about x and y differ by a turn about the axis)
    assert len(s["discrete"]) == 1
    R = np.asarray(s["discrete"][0])[:3, :3]
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1]) and np.allclose(np.abs(R), np.diag([1, 1, 1]))
    _check_applies(V, F, s)
    assert dt < 5.0, dt  # ~0.1-0.4 s on a loaded 2-core machine


def test_tilted_offset_cylinder_axis_through_its_centre():
    """Principal axes, not only the stored frame's: a cylinder turned and moved off the origin."""
    V, F = cylinder(n=48)
    R = rotation_about([1.0, 2.0, 0.5], 0.7)
    t = np.array([0.3, -0.1, 0.05])
    s = detect_symmetries(moved(V, R, t), F)
    assert len(s["continuous"]) == 1
    a, o = np.asarray(s["continuous"][0]["axis"]), np.asarray(s["continuous"][0]["offset"])
    assert abs(a @ (R @ [0, 0, 1])) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(o, t, atol=1e-9)  # the surface centroid, on the axis
    _check_applies(moved(V, R, t), F, s)


def test_box_three_flips_no_continuous_axis():
    V, F = box((0.10, 0.06, 0.03))
    s, dt = _timed(V, F)
    assert s["continuous"] == []
    Rs = [np.asarray(T)[:3, :3] for T in s["discrete"]]
    assert len(Rs) == 3
    for ax in np.eye(3):
        assert sum(_is_rot(R, ax, 180.0) for R in Rs) == 1
    for T in s["discrete"]:
        np.testing.assert_allclose(np.asarray(T)[:3, 3], 0, atol=1e-12)
    _check_applies(V, F, s)
    # moved off the origin: the flips rotate about the centre (t = c - R c)
    c = np.array([0.2, 0.1, -0.3])
    s2 = detect_symmetries(V + c, F)
    for T in s2["discrete"]:
        T = np.asarray(T)
        np.testing.assert_allclose(T[:3, 3], c - T[:3, :3] @ c, atol=1e-9)
    assert dt < 5.0, dt


def test_square_prism_eight_fold_group():
    V, F = box((0.05, 0.05, 0.10))
    s = detect_symmetries(V, F)
    Rs = [np.asarray(T)[:3, :3] for T in s["discrete"]]
    assert s["continuous"] == [] and len(Rs) == 7  # D4: 4 turns about z (3 non-identity) + 4 flips
    assert any(_is_rot(R, [0, 0, 1], 90.0) for R in Rs) and any(_is_rot(R, [1, 1, 0], 180.0) for R in Rs)


def test_cube_24_rotations():
    V, F = box((0.05, 0.05, 0.05))
    s, dt = _timed(V, F)
    assert s["continuous"] == []
    Rs = [np.asarray(T)[:3, :3] for T in s["discrete"]]
    assert len(Rs) == 23
    for ax in np.eye(3):
        for ang in (90.0, 180.0, 270.0):
            assert any(_is_rot(R, ax, ang) for R in Rs)
    assert any(_is_rot(R, [1, 1, 1], 120.0) for R in Rs)  # a body diagonal, found by the closure
    G = Rs + [np.eye(3)]  # closed under composition: a group
    for A in G:
        for B in G:
            assert any(np.allclose(A @ B, C, atol=1e-6) for C in G)
    _check_applies(V, F, s)
    assert dt < 5.0, dt


def test_sphere_every_axis():
    V, F = icosphere(sub=3)
    s, dt = _timed(V, F)
    assert [c["axis"] for c in s["continuous"]] == np.eye(3).tolist() and s["discrete"] == []
    assert s["details"]["sphere"] is True
    _check_applies(V, F, s)
    assert dt < 5.0, dt


@pytest.mark.parametrize("mesh", [tetra, potato])
def test_asymmetric_meshes_have_none(mesh):
    V, F = mesh()
    s, dt = _timed(V, F)
    assert s["continuous"] == [] and s["discrete"] == []
    assert as_dataset_symmetry(s) is None
    assert dt < 5.0, dt


def test_coarse_polygon_prisms():
    """A 24-gon prism is continuous at 1 % of the diameter; a triangular one is not (its 3-fold turns and flips); a
    flat hexagonal plate gets one cyclic group about its axis (6, not also 5 though the 72° turn alone passes)."""
    V, F = cylinder(n=24)
    assert len(detect_symmetries(V, F)["continuous"]) == 1
    V3, F3 = cylinder(r=0.05, h=0.05, n=3)
    s3 = detect_symmetries(V3, F3)
    Rs = [np.asarray(T)[:3, :3] for T in s3["discrete"]]
    assert s3["continuous"] == [] and len(Rs) == 5  # D3: 2 turns + 3 flips
    assert any(_is_rot(R, [0, 0, 1], 120.0) for R in Rs) and any(_is_rot(R, [1, 0, 0], 180.0) for R in Rs)
    _check_applies(V3, F3, s3)
    V6, F6 = cylinder(r=0.05, h=0.03, n=6)
    s6 = detect_symmetries(V6, F6)
    assert s6["continuous"] == [] and len(s6["discrete"]) == 11  # D6: 5 turns + 6 flips
    turns = [np.asarray(T)[:3, :3] for T in s6["discrete"] if np.allclose(np.asarray(T)[:3, 2], [0, 0, 1])]
    assert len(turns) == 5 and any(_is_rot(R, [0, 0, 1], 60.0) for R in turns)
    assert len(detect_symmetries(V3 @ rotation_about([1.0, 2.0, 0.5], 0.7).T, F3)["discrete"]) == 5  # tilted


def test_deterministic_and_json_ready():
    V, F = box((0.05, 0.05, 0.05))
    a, b = detect_symmetries(V, F, seed=3), detect_symmetries(V, F, seed=3)
    assert a == b
    assert json.loads(json.dumps(a)) == a
    assert set(a) == {"continuous", "discrete"}  # "details" only when asked
    for seed in (0, 1, 2):  # the same answer for other seeds
        assert len(detect_symmetries(V, F, seed=seed)["discrete"]) == 23


def test_surface_moments_exact():
    V, F = box((0.2, 0.1, 0.4))
    area, c, cov = surface_moments(V + [1.0, 2.0, 3.0], F)
    assert area == pytest.approx(2 * (0.2 * 0.1 + 0.1 * 0.4 + 0.2 * 0.4))
    np.testing.assert_allclose(c, [1.0, 2.0, 3.0], atol=1e-12)
    assert np.allclose(cov, np.diag(np.diag(cov)), atol=1e-12) and cov[2, 2] > cov[0, 0] > cov[1, 1]


def test_dataset_form_and_bop_mm():
    """The dataset.json form (BOP's keys, metres) and models_info.json's (mm) from the export's writer."""
    from generator.formats.bop_models import models_info_entry as _models_info_entry

    V, F = cylinder()
    V = V + [0.0, 0.0, 0.02]
    d = as_dataset_symmetry(detect_symmetries(V, F))
    assert set(d) == {"symmetries_continuous", "symmetries_discrete"}
    assert d["symmetries_continuous"][0]["offset"] == pytest.approx([0, 0, 0.02])
    info = _models_info_entry(V * 1000.0, d)
    assert info["symmetries_continuous"][0]["offset"] == pytest.approx([0, 0, 20.0])  # mm
    T = np.reshape(info["symmetries_discrete"][0], (4, 4))
    assert T[2, 3] == pytest.approx(40.0)  # the flip about z = 20 mm: t = c - R c


def test_scale_diameter_exact_small_hulls_close_on_large_ones():
    from generator.core.mesh import mesh_diameter
    from generator.core.symmetry import scale_diameter

    V, _ = box((0.1, 0.06, 0.03))
    assert scale_diameter(V) == mesh_diameter(V)  # 8 hull vertices: exact
    rng = np.random.default_rng(0)
    E = rng.normal(size=(6000, 3))
    E = E / np.linalg.norm(E, axis=1, keepdims=True) * [0.03, 0.02, 0.01]  # every point on the hull
    exact = mesh_diameter(E)
    assert exact * (1 - 1e-3) <= scale_diameter(E) <= exact


def test_bad_input():
    with pytest.raises(ValueError, match="faces"):
        detect_symmetries(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="no surface area"):
        detect_symmetries(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="diameter"):
        detect_symmetries(*box(), diameter=0.0)


# ------------------------------------------------------------------------------------- the eval's symmetric set
def _mesh_ds(root, meshes, symmetry=None):
    """A dataset-like object (ours: no ``split``) whose objects' CAD models are OBJ files under ``root``."""
    from types import SimpleNamespace

    from generator.core.meshio import write_obj

    root.mkdir(parents=True, exist_ok=True)
    objects, paths = {}, {}
    for k, (V, F) in meshes.items():
        paths[k] = root / f"obj_{k:06d}.obj"
        write_obj(paths[k], V, F)
        objects[k] = {"obj_id": k, "symmetry": (symmetry or {}).get(k)}
    return SimpleNamespace(root=root, objects=objects, object_mesh_path=lambda k: paths[k])


def test_eval_symmetric_set_detect_and_auto(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from generator.core import symmetry as gsym
    from trainer.config import EvalConfig
    from trainer.eval.sources import _symmetric_ids

    declared = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    ds = _mesh_ds(tmp_path / "ds", {1: box(), 2: tetra(), 3: cylinder(n=32), 4: potato()}, symmetry={2: declared})
    ids, why = _symmetric_ids(ds, [1, 2, 3, 4], "detect", None)
    assert ids == {1, 3} and "detected" in why  # the box, the cylinder; never the declared tetrahedron
    ids, why = _symmetric_ids(ds, [1, 2, 3, 4], "auto", None)  # ours: dataset.json's where set, else detected
    assert ids == {1, 2, 3} and why.startswith("dataset.json symmetry, else detected")
    assert _symmetric_ids(ds, [1, 2, 3, 4], "models_info", None)[0] == {2}
    # cached: in memory and in <root>/.cache/symmetries.json (a fresh process reads it back)
    cache = json.loads((tmp_path / "ds" / ".cache" / "symmetries.json").read_text())
    assert len(cache) == 4 and all(set(v) == {"continuous", "discrete"} for v in cache.values())
    monkeypatch.setattr(gsym, "detect_symmetries", lambda *a, **k: pytest.fail("detected again"))
    assert _symmetric_ids(ds, [1, 3, 4], "detect", None)[0] == {1, 3}
    gsym._CACHE.clear()
    assert _symmetric_ids(ds, [1, 3, 4], "detect", None)[0] == {1, 3}  # from the file
    # an unwritable cache place only costs the detection
    monkeypatch.undo()
    gsym._CACHE.clear()
    (tmp_path / "ro").mkdir()
    ro = _mesh_ds(tmp_path / "ro", {5: box((0.05, 0.05, 0.05))})
    (tmp_path / "ro" / ".cache").write_text("a file, not a folder")
    assert _symmetric_ids(ro, [5], "auto", None)[0] == {5}
    EvalConfig(symmetric_from="detect").validate()  # a valid choice of eval.symmetric_from
