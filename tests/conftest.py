"""Imported before every test module: the generator package first, so that its BLAS kernel pin
(``generator._pin_blas_kernels``) precedes numpy's import, as in the CLIs."""

import pytest  # pytest does not import numpy

import generator  # noqa: F401


@pytest.fixture
def pose_found(monkeypatch):
    """For tests of what ``trainer predict`` writes with a barely trained checkpoint: its matches are random, so
    RANSAC finds no valid pose and ``predict`` exits 1 without writing one (``tests/test_predict_no_pose.py``); with
    this fixture the solver's pose counts as found."""
    import trainer.eval.solve as solve

    real = solve._solve

    def solve_valid(*args, **kwargs):
        T, info = real(*args, **kwargs)
        return T, {**info, "valid": True}

    monkeypatch.setattr(solve, "_solve", solve_valid)
