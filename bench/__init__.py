"""Benchmarks and memory checks (out of the library packages): ``python -m bench.<name>`` from the repository root."""
