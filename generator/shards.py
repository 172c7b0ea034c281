"""The dataset reader and writer's public names (``docs/FORMAT.md``): what dataset consumers import.

``from generator.shards import open_dataset`` is the stable entry point; the code lives in ``generator.formats``
(``shards``: writer, reader; ``annotations``, ``frames_v2``, ``exr_frames``, ``checks``, ``files``, ``layout``,
``remote``). Needs numpy, OpenEXR, Pillow and the standard library (fsspec for dataset URLs).
"""

import types as _types

from generator.formats import shards as _impl
from generator.formats.shards import *  # noqa: F403 (every public name of the format)

#: The format's own public names: classes, functions and constants defined in ``generator.formats``.
__all__ = sorted(n for n, v in vars(_impl).items() if not n.startswith("_") and not isinstance(v, _types.ModuleType)
                 and getattr(v, "__module__", "generator.formats").startswith("generator.formats"))
