"""Evaluation: the FS6D protocol, its sources, the pose solver, baselines, metrics, reports, the paper's numbers,
and ``predict``."""
