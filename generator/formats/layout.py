"""The shard format's names, versions, limits and channel table (``docs/FORMAT.md``), and its error type."""

from __future__ import annotations

import math
import re
from typing import Any

SCHEMA_VERSION = 1  # scenes.json (and manifest.json of version-1 shards)
SHARD_SCHEMA_VERSION = 2  # manifest.json of new shards; 2: the compact frame encoding (docs/FORMAT.md)
SHARD_SCHEMA_VERSIONS_READ = (1, 2)  # a shard's manifest version is its frames' encoding version
DEPTH_STEP_M = 1e-4  # version-2 depth unit: depth.webp holds round(z / DEPTH_STEP_M) (tenths of a millimetre)
UV_STEPS = 4096  # version-2 UV unit: uv.webp holds round(u * UV_STEPS) (a quarter texel of a 2048 texture)
NORMAL_STEPS = 32767  # version-2 normals: normal.png holds round(n * NORMAL_STEPS) + 32768
MAX_FRAME_BYTES = 1 << 30  # a version-2 frame file on disk (and any one of its members)
DATASET_SCHEMA_VERSION = 3  # dataset.json; 2: checksums of dataset-level files; 3: objects.json (docs/FORMAT.md)
DATASET_SCHEMA_VERSIONS_READ = (1, 2, 3)
DATASET_SCHEMA = "shapenet6d-dataset"
SHARD_SCHEMA = "shapenet6d-shard"
DATASET_FILE = "dataset.json"
MANIFEST_FILE = "manifest.json"
ANNOTATIONS_FILE = "annotations.npz"
SCENES_FILE = "scenes.json"
SHARDS_DIR = "shards"
FRAMES_DIR = "frames"
TMP_PREFIX = ".tmp-shard-"
STALE_PREFIX = ".stale-"

# Limits on untrusted input (docs/FORMAT.md, "Limits"): far above what the generator writes, low enough that a
# hostile file cannot make a reader allocate gigabytes or recurse without bound.
MAX_JSON_BYTES = 64 << 20  # any JSON file of a dataset
MAX_JSON_DEPTH = 32  # nesting of objects/lists; the generator writes at most ~8
MAX_NPZ_BYTES = 1 << 30  # annotations.npz on disk
MAX_NPZ_MEMBER_BYTES = 256 << 20  # one uncompressed annotations.npz member
MAX_IMAGE_SIDE = 16384  # image_size [H, W] and an EXR's data window

#: Image keys of a frame, their EXR channels and the in-memory dtype the reader returns.
IMAGE_CHANNELS: dict[str, tuple[list[str], str]] = {
    "rgb": (["R", "G", "B"], "uint8"),
    "depth": (["depth.Z"], "float32"),
    "instance": (["instance.id"], "uint16"),
    "uv": (["uv.U", "uv.V"], "float32"),
    "normal": (["normal.X", "normal.Y", "normal.Z"], "float32"),
    "depth_sensor": (["depth_sensor.Z"], "float32"),  # optional: simulated sensor depth (config sensor.model)
}
REQUIRED_IMAGES = ("rgb", "depth", "instance", "uv")
#: Version-2 frames (``docs/FORMAT.md``): members of the frame's zip archive, in this order; ``normal.png`` only
#: when the config keeps normals, ``depth_sensor.webp`` only with a sensor model (``sensor.model``).
FRAME_MEMBERS_V2 = ("rgb.webp", "depth.webp", "instance.png", "uv.webp", "normal.png", "depth_sensor.webp")

FRAME_KEYS = ("scene_id", "view_id", "K", "T_world_cam")
INSTANCE_KEYS = (
    "inst_frame", "inst_id", "obj_id", "T_cam_obj", "bbox_obj", "bbox_visib",
    "px_count_all", "px_count_visib", "visib_fract",
)


class ShardFormatError(Exception):
    """A dataset or shard file is missing, corrupt, of the wrong version or unsafe. The message names the file."""


def _short(x: Any, n: int = 60) -> str:
    r = repr(x)
    return r if len(r) <= n else r[: n - 3] + "..."


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    """A finite JSON number (not a bool)."""
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


_SHA256 = re.compile(r"[0-9a-f]{64}")


def shard_name(index: int) -> str:
    return f"shard-{int(index):06d}"


def frame_file(frame: int, version: int = 1) -> str:
    """A frame's file in a shard of format ``version``: ``frames/NNNNNN.exr`` (1) or ``frames/NNNNNN.zip`` (2)."""
    return f"{FRAMES_DIR}/{int(frame):06d}.{'exr' if version == 1 else 'zip'}"


