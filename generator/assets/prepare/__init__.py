"""Raw mesh -> canonical object: metres, centred, vertex-aligned UVs, collision shape, cached by content hash.

The canonical object is what every pose in a dataset refers to (``generator.core.conventions``: the object frame is
the frame of the stored mesh after centring and scaling). Steps, for one ``MeshRecord``:

1. **Load** with trimesh (scenes concatenated, as ``force="mesh"`` does) after sniffing the bytes: empty files and
   binary garbage with a text suffix are rejected before trimesh sees them.
2. **Repair or reject**, every outcome recorded: faces touching NaN/inf vertices, out-of-range indices and
   zero-area faces are dropped (a note per repair); the mesh is rejected when nothing is left (``no_faces``,
   ``non_finite_vertices``, ``zero_area``), or when its *raw* extent (before any rescaling) is absurd
   (``too_large`` > ``max_raw_extent`` units, ``too_small`` < ``min_raw_extent``). More than ``max_faces`` faces:
   decimated by vertex clustering, rejected (``too_many_faces``) if that cannot get under the limit.
3. **Centre** at the bounding-box centre (``frame="canonical"``; ``frame="source"`` keeps the source's origin and
   axes, so poses refer to the user's own model) and **scale** (``scale_mode``): ``table`` to a metric diameter,
   ``CATEGORY_DIAMETER_M`` for known categories (+- ``size_jitter``), uniform in ``size_range_m`` for the others,
   drawn from ``make_rng(seed, object_id)`` so an object's size depends only on (seed, object id); ``keep`` takes
   the raw units as metres; ``auto`` reads them as millimetres when the raw diameter exceeds
   ``AUTO_MM_ABOVE_UNITS`` (BOP models), else as metres. ``keep`` / ``auto`` reject a physical diameter outside
   ``PHYSICAL_DIAMETER_RANGE_M`` (misread units). ``scale`` is the factor applied to the raw coordinates.
4. **UVs**: the source UVs when usable (finite, vertex-aligned, covering >= ``min_uv_coverage`` of the surface
   area with non-degenerate UV triangles), else an xatlas unwrap. Appearance the new UVs would lose is re-baked
   into a texture on them (``bake_texture``): a partially textured or colour-only multi-material OBJ (trimesh
   packs its materials into an atlas with degenerate UVs), per-vertex colours (BOP-style PLY) or face colours.
5. **Write** ``model.obj`` in ``generator.core.meshio``'s subset (metres, one ``vt`` per ``v``) + ``model.mtl`` and the
   texture image beside it when the source has one.
6. **Collision shape**: PyBullet's V-HACD (convex decomposition, one ``o`` per part) or the convex hull; V-HACD
   failures fall back to the hull, a flat mesh's hull to an inflated bounding box. Cached separately, keyed by
   the canonical mesh's hash and the collision parameters, so changing them never redoes step 1-5.

Cache layout (``<cache_dir>/objects/<hash[:20]>/``): ``model.obj``, ``model.mtl``, ``texture.*``,
``collision-<method>-<key>.obj`` (+ ``.json`` recording the method actually used), and ``prepared.json`` written
**last** by atomic rename, so a folder without it is incomplete and redone. Deterministic rejections are cached
as ``rejected.json``. The hash covers the source file's bytes, its sidecar files (MTL, textures, glTF buffers),
``PREPROCESS_VERSION``, the mesh parameters and the resolved target diameter: a second run does no work.
"""

from generator.assets.prepare import params
from generator.assets.prepare.clean import (
    clean_mesh,
    decimate_vertex_clustering,
    load_raw_mesh,
    max_pairwise_distance,
    mesh_diameter,
    uv_coverage,
)
from generator.assets.prepare.collision import make_collision
from generator.assets.prepare.library import objects_table, prepare_library, prepare_object, record_rejection
from generator.assets.prepare.params import *  # noqa: F403 (the parameters and results, re-exported whole)
from generator.assets.prepare.uv_bake import bake_texture

__all__ = [
    *params.__all__,
    "bake_texture",
    "clean_mesh",
    "decimate_vertex_clustering",
    "load_raw_mesh",
    "make_collision",
    "max_pairwise_distance",
    "mesh_diameter",
    "objects_table",
    "prepare_library",
    "prepare_object",
    "record_rejection",
    "uv_coverage",
]
