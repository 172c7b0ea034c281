"""The Blender adapter: the only package that touches bpy (and only in ``blender_scenes.renderer``).

Importing ``blender_scenes`` does not import bpy: ``BlenderRenderer`` is loaded on first attribute access, and
the pure-numpy helpers (``box``, ``camera``, ``exr``) import without Blender.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from blender_scenes.renderer import BlenderRenderer

__all__ = ["BlenderRenderer"]


def __getattr__(name: str) -> Any:
    if name == "BlenderRenderer":
        from blender_scenes.renderer import BlenderRenderer

        return BlenderRenderer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
