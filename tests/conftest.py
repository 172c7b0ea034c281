"""Imported before every test module: the generator package first, so that its BLAS kernel pin
(``generator._pin_blas_kernels``) precedes numpy's import, as in the CLIs."""

import generator  # noqa: F401
