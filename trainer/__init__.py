"""FS6D-DPM trainer: ``python -m trainer fit|eval|predict`` on shards or BOP folders (torch)."""

import generator  # noqa: F401  (first: pins numpy's BLAS kernels before numpy loads, see generator._pin_blas_kernels)
