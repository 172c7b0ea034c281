"""The dataset reader and writer's public names (``docs/FORMAT.md``): what dataset consumers import.

``from generator.shards import open_dataset`` is the stable entry point for our shards, ``open_any`` for a folder
that is ours or a BOP dataset (LineMOD, YCB-V, our ``export-bop``). The code lives in ``generator.formats``
(``shards``: writer, reader; ``annotations``, ``frames_v2``, ``exr_frames``, ``checks``, ``files``, ``layout``,
``remote``; ``index``: the dataset index; ``bop_read`` / ``bop_scene``: BOP folders; ``bop_tar``: BOP-webdataset
shards; ``ply``: BOP's models).
Consumers (the trainer among them, ``tests/test_layout.py``) import these names from here, never from
``generator.formats`` itself. Needs numpy, OpenEXR, Pillow and the standard library (fsspec for dataset URLs).
"""

import types as _types

from generator.formats import bop_read as _bop
from generator.formats import bop_tar as _bop_tar
from generator.formats import shards as _impl
from generator.formats.bop_read import *  # noqa: F403 (BOP folders through the same interface)
from generator.formats.bop_tar import *  # noqa: F403 (BOP-webdataset shards, read without unpacking)
from generator.formats.index import INDEX_FILE, ensure_index  # noqa: F401 (the dataset index)
from generator.formats.shards import *  # noqa: F403 (every public name of the format)


def _public(mod: _types.ModuleType) -> list[str]:
    """A format module's own public names: classes, functions and constants defined in ``generator.formats``."""
    names = getattr(mod, "__all__", None) or [n for n in vars(mod) if not n.startswith("_")]
    return [n for n in names if not isinstance(getattr(mod, n), _types.ModuleType)
            and getattr(getattr(mod, n), "__module__", "generator.formats").startswith("generator.formats")]


__all__ = sorted({*_public(_impl), *_public(_bop), *_public(_bop_tar), "INDEX_FILE", "ensure_index"})
