"""Benchmarks and memory checks (out of the library packages): ``python -m bench.<name>`` from the repository root."""

from __future__ import annotations

import argparse


def render_size_parser(
    doc: str, *, width: int, height: int, samples: int, objects: int, views: int
) -> argparse.ArgumentParser:
    """A render benchmark's parser (description: the first paragraph of ``doc``) with the arguments the render
    benchmarks share, at the given defaults: ``--width --height --samples --objects --views``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=width)
    ap.add_argument("--height", type=int, default=height)
    ap.add_argument("--samples", type=int, default=samples)
    ap.add_argument("--objects", type=int, default=objects)
    ap.add_argument("--views", type=int, default=views)
    return ap
