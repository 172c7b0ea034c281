"""Dataset format v2 (``dataset.json`` v2, shard files v1): writer, reader and checks. See ``docs/FORMAT.md``.

This module is what dataset consumers import. It needs numpy, OpenEXR and the standard library only.

Completeness is recorded, never inferred: a shard is complete iff its folder is ``shards/shard-NNNNNN`` and holds a
``manifest.json``. The writer builds a shard in ``shards/.tmp-shard-NNNNNN-<token>/``, writes the manifest last
and then renames the whole folder into place (one atomic ``rename``; if another worker finished the same shard
first the rename fails because the target exists and is not empty, and the duplicate is discarded). A crash
leaves only a ``.tmp-*`` folder, which readers ignore and the next render removes.

Everything read from disk is untrusted: JSON files are size-capped and checked key by key for type and range,
paths in manifests must stay inside their folder (shard folders may not be symlinks out of the dataset), schema
versions are checked, file sizes are compared with the manifest before any decoder sees the bytes, ``annotations.npz``
members are checked by name, declared size, dtype and shape before anything is decompressed, and decoder failures
are re-raised as ``ShardFormatError`` naming the file. A shard whose ``config_hash`` differs from ``dataset.json``'s
is refused: a dataset never mixes configs.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import secrets
import shutil
import socket
import struct
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = 1  # manifest.json and scenes.json
DATASET_SCHEMA_VERSION = 2  # dataset.json; 2 added the checksums of dataset-level files (docs/FORMAT.md)
DATASET_SCHEMA_VERSIONS_READ = (1, 2)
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
}
REQUIRED_IMAGES = ("rgb", "depth", "instance", "uv")

FRAME_KEYS = ("scene_id", "view_id", "K", "T_world_cam")
INSTANCE_KEYS = (
    "inst_frame", "inst_id", "obj_id", "T_cam_obj", "bbox_obj", "bbox_visib",
    "px_count_all", "px_count_visib", "visib_fract",
)  # fmt: skip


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


def frame_file(frame: int) -> str:
    return f"{FRAMES_DIR}/{int(frame):06d}.exr"


# --------------------------------------------------------------------------------------------------- annotations
@dataclass
class InstanceAnnotation:
    """One object instance in one frame. Boxes are ``[x, y, w, h]`` in pixels (BOP layout); ``bbox_visib`` is
    ``[-1, -1, 0, 0]`` when nothing is visible; ``bbox_obj`` is the box of the projected mesh and may extend past
    the image."""

    inst_id: int
    obj_id: int
    T_cam_obj: np.ndarray  # (4, 4) float64, object -> OpenCV camera, metres
    bbox_obj: np.ndarray  # (4,) int32
    bbox_visib: np.ndarray  # (4,) int32
    px_count_all: int
    px_count_visib: int
    visib_fract: float


@dataclass
class FrameAnnotation:
    scene_id: int
    view_id: int
    K: np.ndarray  # (3, 3) float64
    T_world_cam: np.ndarray  # (4, 4) float64, OpenCV camera pose in the world
    instances: list[InstanceAnnotation] = field(default_factory=list)


@dataclass
class ShardAnnotations:
    """Columnar annotations of one shard (F frames, I instances over all frames); see docs/FORMAT.md."""

    scene_id: np.ndarray  # (F,) int64
    view_id: np.ndarray  # (F,) int32
    K: np.ndarray  # (F, 3, 3) float64
    T_world_cam: np.ndarray  # (F, 4, 4) float64
    inst_frame: np.ndarray  # (I,) int32 frame index of each instance row
    inst_id: np.ndarray  # (I,) int32
    obj_id: np.ndarray  # (I,) int32
    T_cam_obj: np.ndarray  # (I, 4, 4) float64
    bbox_obj: np.ndarray  # (I, 4) int32
    bbox_visib: np.ndarray  # (I, 4) int32
    px_count_all: np.ndarray  # (I,) int32
    px_count_visib: np.ndarray  # (I,) int32
    visib_fract: np.ndarray  # (I,) float32

    @property
    def num_frames(self) -> int:
        return int(len(self.scene_id))

    def frame(self, f: int) -> FrameAnnotation:
        if not 0 <= f < self.num_frames:
            raise IndexError(f"frame {f} out of range (shard has {self.num_frames})")
        rows = np.nonzero(self.inst_frame == f)[0]
        return FrameAnnotation(
            scene_id=int(self.scene_id[f]),
            view_id=int(self.view_id[f]),
            K=self.K[f].copy(),
            T_world_cam=self.T_world_cam[f].copy(),
            instances=[
                InstanceAnnotation(
                    inst_id=int(self.inst_id[r]),
                    obj_id=int(self.obj_id[r]),
                    T_cam_obj=self.T_cam_obj[r].copy(),
                    bbox_obj=self.bbox_obj[r].copy(),
                    bbox_visib=self.bbox_visib[r].copy(),
                    px_count_all=int(self.px_count_all[r]),
                    px_count_visib=int(self.px_count_visib[r]),
                    visib_fract=float(self.visib_fract[r]),
                )
                for r in rows
            ],
        )

    @staticmethod
    def from_frames(frames: list[FrameAnnotation]) -> ShardAnnotations:
        inst = [(f, i) for f, fr in enumerate(frames) for i in fr.instances]
        return ShardAnnotations(
            scene_id=np.array([fr.scene_id for fr in frames], dtype=np.int64),
            view_id=np.array([fr.view_id for fr in frames], dtype=np.int32),
            K=np.array([fr.K for fr in frames], dtype=np.float64).reshape(-1, 3, 3),
            T_world_cam=np.array([fr.T_world_cam for fr in frames], dtype=np.float64).reshape(-1, 4, 4),
            inst_frame=np.array([f for f, _ in inst], dtype=np.int32),
            inst_id=np.array([i.inst_id for _, i in inst], dtype=np.int32),
            obj_id=np.array([i.obj_id for _, i in inst], dtype=np.int32),
            T_cam_obj=np.array([i.T_cam_obj for _, i in inst], dtype=np.float64).reshape(-1, 4, 4),
            bbox_obj=np.array([i.bbox_obj for _, i in inst], dtype=np.int32).reshape(-1, 4),
            bbox_visib=np.array([i.bbox_visib for _, i in inst], dtype=np.int32).reshape(-1, 4),
            px_count_all=np.array([i.px_count_all for _, i in inst], dtype=np.int32),
            px_count_visib=np.array([i.px_count_visib for _, i in inst], dtype=np.int32),
            visib_fract=np.array([i.visib_fract for _, i in inst], dtype=np.float32),
        )

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in FRAME_KEYS + INSTANCE_KEYS}


_ANN_DTYPES = {
    "scene_id": ("int64", 1), "view_id": ("int32", 1), "K": ("float64", 3), "T_world_cam": ("float64", 3),
    "inst_frame": ("int32", 1), "inst_id": ("int32", 1), "obj_id": ("int32", 1), "T_cam_obj": ("float64", 3),
    "bbox_obj": ("int32", 2), "bbox_visib": ("int32", 2), "px_count_all": ("int32", 1),
    "px_count_visib": ("int32", 1), "visib_fract": ("float32", 1),
}  # fmt: skip


def _zip_entry_count(path: Path, f) -> int:
    """Number of entries in a zip's end-of-central-directory record, read before ``zipfile`` builds the whole
    directory in memory (a hostile file could list millions of entries)."""
    f.seek(0, os.SEEK_END)
    size = f.tell()
    tail_len = min(size, 22 + 65535)  # the record is 22 bytes plus a comment of at most 64 KiB
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        raise ShardFormatError(f"{path}: cannot read annotations: not a zip file (no end-of-directory record)")
    return struct.unpack("<H", tail[at + 10 : at + 12])[0]


def load_annotations(path: Path) -> ShardAnnotations:
    """Read ``annotations.npz`` (no pickles) and check keys, dtypes and shapes.

    The archive is untrusted: its members must be exactly the documented keys (``<key>.npy``, stored or deflated,
    at most ``MAX_NPZ_MEMBER_BYTES`` each), and each ``.npy`` header must declare the documented dtype and a shape
    whose byte size is what the member holds, all checked before any array data is decompressed.
    """
    path = Path(path)
    expected = {f"{k}.npy": k for k in _ANN_DTYPES}
    data: dict[str, np.ndarray] = {}
    try:
        with open(path, "rb") as f:
            nbytes = os.fstat(f.fileno()).st_size
            if nbytes > MAX_NPZ_BYTES:
                raise ShardFormatError(f"{path}: {nbytes} B exceeds the {MAX_NPZ_BYTES} B limit on annotations.npz")
            n_entries = _zip_entry_count(path, f)
            if n_entries > 4 * len(expected):  # before zipfile reads a directory of that many entries
                raise ShardFormatError(f"{path}: {n_entries} archive members, annotations.npz holds exactly "
                                       f"{len(expected)} ({sorted(_ANN_DTYPES)})")
            f.seek(0)
            with zipfile.ZipFile(f) as zf:
                infos = zf.infolist()
                names = [i.filename for i in infos]
                unknown = sorted(n for n in names if n not in expected)
                if unknown:
                    raise ShardFormatError(f"{path}: undocumented members {_short(unknown)} (annotations.npz holds "
                                           f"only {sorted(expected)})")
                if len(set(names)) != len(names):
                    raise ShardFormatError(f"{path}: duplicate members in the archive")
                missing = [k for k, _ in _ANN_DTYPES.items() if f"{k}.npy" not in names]
                if missing:
                    raise ShardFormatError(f"{path}: annotations lack keys {missing}")
                for info in infos:
                    if info.file_size > MAX_NPZ_MEMBER_BYTES:
                        raise ShardFormatError(f"{path}: member {info.filename} declares {info.file_size} B, more than "
                                               f"the {MAX_NPZ_MEMBER_BYTES} B limit")
                    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) or info.flag_bits & 0x1:
                        raise ShardFormatError(f"{path}: member {info.filename} is encrypted or uses an unsupported "
                                               "compression (only stored or deflated)")
                for info in infos:
                    key = expected[info.filename]
                    data[key] = _read_npy_member(path, zf, info, *_ANN_DTYPES[key])
    except ShardFormatError:
        raise
    except Exception as e:  # zipfile.BadZipFile (also CRC mismatch), OSError, EOFError, ValueError from headers...
        raise ShardFormatError(f"{path}: cannot read annotations: {type(e).__name__}: {e}") from e
    F, I = len(data["scene_id"]), len(data["inst_frame"])
    shapes = {"view_id": (F,), "K": (F, 3, 3), "T_world_cam": (F, 4, 4), "inst_id": (I,), "obj_id": (I,),
              "T_cam_obj": (I, 4, 4), "bbox_obj": (I, 4), "bbox_visib": (I, 4), "px_count_all": (I,),
              "px_count_visib": (I,), "visib_fract": (I,)}  # fmt: skip
    for k, s in shapes.items():
        if data[k].shape != s:
            raise ShardFormatError(f"{path}: annotation {k!r} has shape {data[k].shape}, expected {s}")
    if I and (data["inst_frame"].min() < 0 or data["inst_frame"].max() >= F):
        raise ShardFormatError(f"{path}: inst_frame refers to frames outside 0..{F - 1}")
    return ShardAnnotations(**{k: data[k] for k in _ANN_DTYPES})


def _read_npy_member(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, dt: str, ndim: int) -> np.ndarray:
    """One ``.npy`` member: header checked (dtype, ndim, byte size = what the member holds), then the data."""
    fmt = np.lib.format
    where = f"{path}: member {info.filename}"
    with zf.open(info) as fp:
        major, _minor = fmt.read_magic(fp)
        if major == 1:
            shape, fortran, dtype = fmt.read_array_header_1_0(fp, max_header_size=10000)
        elif major in (2, 3):
            shape, fortran, dtype = fmt.read_array_header_2_0(fp, max_header_size=10000)
        else:
            raise ShardFormatError(f"{where}: unsupported .npy version {major}")
        if dtype.hasobject or dtype != np.dtype(dt) or len(shape) != ndim:
            raise ShardFormatError(f"{path}: annotation {info.filename[:-4]!r} has dtype {dtype}/ndim {len(shape)}, "
                                   f"expected {dt}/{ndim}")
        if any(not _is_int(n) or n < 0 for n in shape):
            raise ShardFormatError(f"{where}: invalid shape {_short(shape)}")
        count = math.prod(shape)
        header_len = fp.tell()
        if header_len + count * dtype.itemsize != info.file_size:
            raise ShardFormatError(f"{where}: header declares shape {shape} ({count * dtype.itemsize} B of data) but "
                                   f"the member holds {info.file_size - header_len} B")
        buf = bytearray(count * dtype.itemsize)
        got = fp.readinto(buf) if buf else 0
        if got != len(buf) or fp.read(1):  # reading to the end also checks the member's CRC
            raise ShardFormatError(f"{where}: truncated data")
    a = np.frombuffer(buf, dtype=dtype)
    return a.reshape(shape, order="F" if fortran else "C")


# ------------------------------------------------------------------------------------------------------ EXR I/O
def write_frame_exr(path: Path, images: dict[str, np.ndarray]) -> None:
    """Write one frame's images as a single-part scanline EXR (ZIP compression).

    ``rgb`` (H, W, 3) uint8 is stored as HALF ``k / 255`` (exact: half has 11 significant bits, so rounding
    ``255 * value`` recovers k); ``depth`` FLOAT; ``instance`` UINT; ``uv`` FLOAT; ``normal`` HALF.
    """
    import OpenEXR

    channels: dict[str, np.ndarray] = {}
    H, W = images["depth"].shape
    for key, (names, _) in IMAGE_CHANNELS.items():
        if key not in images:
            if key in REQUIRED_IMAGES:
                raise ValueError(f"write_frame_exr: missing image {key!r}")
            continue
        a = np.asarray(images[key])
        if a.shape[:2] != (H, W):
            raise ValueError(f"write_frame_exr: {key} has shape {a.shape}, expected ({H}, {W}, ...)")
        a = a.reshape(H, W, -1)
        if a.shape[2] != len(names):
            raise ValueError(f"write_frame_exr: {key} needs {len(names)} channels, got {a.shape[2]}")
        for c, name in enumerate(names):
            x = a[:, :, c]
            if key == "rgb":
                if x.dtype != np.uint8:
                    raise ValueError("write_frame_exr: rgb must be uint8")
                x = (x.astype(np.float32) / 255.0).astype(np.float16)
            elif key == "instance":
                x = x.astype(np.uint32)
            elif key == "normal":
                x = x.astype(np.float16)
            else:
                x = x.astype(np.float32)
            channels[name] = np.ascontiguousarray(x)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


def exr_image_size(path: Path) -> tuple[int, int]:
    """``(H, W)`` of a single-part scanline EXR from its header's ``dataWindow``, read without decoding pixels (so
    a hostile header cannot make the decoder allocate a huge image)."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError as e:
        raise ShardFormatError(f"{path}: cannot read: {e}") from e
    if head[:4] != b"\x76\x2f\x31\x01" or len(head) < 8:
        raise ShardFormatError(f"{path}: not an EXR file")
    if struct.unpack("<I", head[4:8])[0] & 0x1800:  # multi-part or deep data: not what the writer makes
        raise ShardFormatError(f"{path}: a multi-part or deep EXR (frames are single-part scanline images)")
    pos = 8
    while True:
        end = head.find(b"\0", pos)
        if end < 0:
            break
        if end == pos:  # the empty name that ends the header
            break
        tend = head.find(b"\0", end + 1)
        if tend < 0 or tend + 5 > len(head):
            break
        size = struct.unpack("<i", head[tend + 1 : tend + 5])[0]
        v = tend + 5
        if size < 0 or v + size > len(head):
            break
        if head[pos:end] == b"dataWindow":
            if head[end + 1 : tend] != b"box2i" or size != 16:
                raise ShardFormatError(f"{path}: EXR dataWindow is not a box2i")
            x0, y0, x1, y1 = struct.unpack("<4i", head[v : v + 16])
            return y1 - y0 + 1, x1 - x0 + 1
        pos = v + size
    raise ShardFormatError(f"{path}: EXR header is truncated, too long or has no dataWindow")


def read_frame_exr(path: Path, keys: tuple[str, ...] | None = None, *,
                   image_size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """Decode a frame EXR into the arrays the writer took (see ``IMAGE_CHANNELS`` for dtypes).

    With ``image_size`` (the manifest's ``(H, W)``), the header is checked against it before any pixel is decoded.
    """
    import OpenEXR

    if image_size is not None:
        hw = exr_image_size(path)
        if hw != tuple(image_size):
            raise ShardFormatError(f"{path}: EXR is {hw[0]}x{hw[1]} (H x W), the manifest's image_size is "
                                   f"{image_size[0]}x{image_size[1]}")
    try:
        with OpenEXR.File(str(path)) as f:
            ch = _flat_channels({k: v.pixels for k, v in f.channels().items()})
    except Exception as e:
        raise ShardFormatError(f"{path}: cannot decode EXR: {type(e).__name__}: {e}") from e
    out: dict[str, np.ndarray] = {}
    for key, (names, dtype) in IMAGE_CHANNELS.items():
        if keys is not None and key not in keys:
            continue
        if not all(n in ch for n in names):
            if key in REQUIRED_IMAGES:
                raise ShardFormatError(f"{path}: EXR lacks channels {names} for {key!r}")
            continue
        a = np.stack([ch[n] for n in names], axis=-1)
        if key == "rgb":
            a = np.clip(np.rint(a.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
        else:
            a = a.astype(dtype)
            if len(names) == 1:
                a = a[..., 0]
        out[key] = a
    return out


def _flat_channels(ch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """OpenEXR's Python API groups ``R, G, B[, A]`` (optionally under a ``layer.`` prefix) into one (H, W, C)
    channel named ``RGB``/``RGBA``; split such groups back into single channels."""
    out: dict[str, np.ndarray] = {}
    for name, a in ch.items():
        base = name.rsplit(".", 1)[-1]
        prefix = name[: len(name) - len(base)]
        if a.ndim == 3 and base in ("RGB", "RGBA") and a.shape[2] == len(base):
            for c, letter in enumerate(base):
                out[prefix + letter] = a[:, :, c]
        else:
            out[name] = a
    return out


# ------------------------------------------------------------------------------------------------ small helpers
def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file in the same folder, fsync and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def fsync_dir(path: Path) -> None:
    """Make a folder's entries (created, renamed files) durable. Skipped where folders cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256_fsync(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file just written, and fsync it (one open: the writer reads each file back anyway)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
        os.fsync(f.fileno())
    return h.hexdigest()


def safe_relpath(base: Path, rel: str, what: Path) -> Path:
    """Resolve ``rel`` under ``base``; raise ``ShardFormatError`` (naming ``what``) if it is absolute or escapes."""
    if not isinstance(rel, str) or not rel or rel.startswith(("/", "\\")) or "\\" in rel or "\x00" in rel:
        raise ShardFormatError(f"{what}: unsafe path {rel!r} (must be relative, '/'-separated)")
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise ShardFormatError(f"{what}: unsafe path {rel!r} (no '..', '.' or empty components)")
    if len(rel) > 1024 or any(len(p.encode("utf-8", "surrogateescape")) > 255 for p in parts):
        raise ShardFormatError(f"{what}: unsafe path {_short(rel)} (longer than a file system allows)")
    p = (base / rel).resolve()
    b = base.resolve()
    if p != b and b not in p.parents:
        raise ShardFormatError(f"{what}: path {rel!r} escapes {base}")
    return base / rel


def read_json(path: Path, max_bytes: int | None = None) -> Any:
    """Parse an untrusted JSON file: at most ``max_bytes`` (``MAX_JSON_BYTES``) and ``MAX_JSON_DEPTH`` levels."""
    max_bytes = MAX_JSON_BYTES if max_bytes is None else max_bytes
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise ShardFormatError(f"{path}: {size} B exceeds the {max_bytes} B limit on JSON files")
            raw = f.read(max_bytes + 1)
        if len(raw) > max_bytes:
            raise ShardFormatError(f"{path}: exceeds the {max_bytes} B limit on JSON files")
        d = json.loads(raw.decode("utf-8"))
    except FileNotFoundError as e:
        raise ShardFormatError(f"{path}: missing") from e
    except RecursionError as e:
        raise ShardFormatError(f"{path}: not valid JSON: nested more than {MAX_JSON_DEPTH} levels") from e
    except (OSError, ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise ShardFormatError(f"{path}: not valid JSON: {e}") from e
    _check_depth(d, path)
    return d


def _check_depth(d: Any, path: Path) -> None:
    stack = [(d, 1)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, dict | list):
            if depth > MAX_JSON_DEPTH:
                raise ShardFormatError(f"{path}: not valid JSON: nested more than {MAX_JSON_DEPTH} levels")
            vals = x.values() if isinstance(x, dict) else x
            stack.extend((v, depth + 1) for v in vals if isinstance(v, dict | list))


def canonical_json_sha256(d: Any) -> str:
    """SHA-256 of the canonical JSON of ``d`` (sorted keys, no whitespace, ASCII): what ``self_sha256`` records."""
    return hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                                     allow_nan=False).encode()).hexdigest()  # fmt: skip


def software_versions() -> dict[str, str]:
    """Versions of what produced the data (bpy/pybullet are added by the stages that use them)."""
    import platform

    import OpenEXR

    from . import __version__

    return {
        "project": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "OpenEXR": getattr(OpenEXR, "__version__", "unknown"),
    }


# ------------------------------------------------------------------------------------------------------- writer
class ShardWriter:
    """Writes one shard into a temporary folder and publishes it atomically.

    Use as a context manager; an exception inside the block removes the temporary folder::

        with ShardWriter(dataset_dir, index, seed=seed) as w:
            w.add_frame(images, annotation)
            w.finalize(software=..., timings=...)
    """

    def __init__(self, dataset_dir: str | Path, shard_index: int, *, seed: int, config_hash: str | None = None) -> None:
        self.dataset_dir = Path(dataset_dir)
        self.shard_index = int(shard_index)
        self.seed = int(seed)
        # The shard belongs to the dataset's config: by default the one in dataset.json; checked again at publication.
        self.config_hash = read_dataset_info(self.dataset_dir)["config_hash"] if config_hash is None else config_hash
        shards = self.dataset_dir / SHARDS_DIR
        shards.mkdir(parents=True, exist_ok=True)
        self.final_dir = shards / shard_name(shard_index)
        # Name: .tmp-shard-<index>-<pid>-<random>-<host>: the host and pid let a later run on the same host tell
        # a dead writer's leftovers from a live writer's work in progress (see pipeline.clean_stale_tmp).
        host = "".join(c if c.isalnum() or c in "._" else "_" for c in socket.gethostname())[:64]
        self.tmp_dir = shards / f"{TMP_PREFIX}{shard_index:06d}-{os.getpid()}-{secrets.token_hex(4)}-{host}"
        (self.tmp_dir / FRAMES_DIR).mkdir(parents=True)
        self._frames: list[FrameAnnotation] = []
        self._scenes: list[dict[str, Any]] = []
        self._skipped: list[dict[str, Any]] = []
        self._t0 = time.time()
        self._done = False
        self._size: tuple[int, int] | None = None

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._done:
            self.abort()

    @property
    def num_frames(self) -> int:
        return len(self._frames)

    def add_frame(self, images: dict[str, np.ndarray], annotation: FrameAnnotation) -> int:
        """Write one frame's images now (so memory stays flat) and keep its annotation. Returns its index."""
        f = len(self._frames)
        size = tuple(int(v) for v in np.asarray(images["depth"]).shape[:2])
        if self._size is None:
            self._size = size
        elif size != self._size:
            raise ValueError(f"shard {self.shard_index}: frame {f} is {size}, earlier frames are {self._size}")
        write_frame_exr(self.tmp_dir / frame_file(f), images)
        self._frames.append(annotation)
        return f

    def add_scene(self, spec_dict: dict[str, Any]) -> None:
        """Record the scene spec a group of frames came from (scenes.json)."""
        self._scenes.append(spec_dict)

    def record_skip(self, what: str, reason: str, **extra: Any) -> None:
        """Record something left out (a resampled scene, a dropped object) and why, for the manifest."""
        self._skipped.append({"what": what, "reason": reason, **extra})

    def abort(self) -> None:
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        self._done = True

    def finalize(self, *, software: dict[str, str] | None = None, timings: dict[str, float] | None = None) -> Path:
        """Write annotations, scene specs and the manifest (last), then publish the folder atomically.

        Durability (power loss): every file and the ``frames/`` folder are fsynced before the manifest is written,
        the manifest before the rename, and the ``shards/`` folder after it, so a published manifest never lists
        data that is not on disk. A shard is published only if ``dataset.json`` still has this shard's config hash.

        Returns the final shard folder. If a complete shard with this index already exists (another worker won
        the race), this one is discarded and the existing folder is returned untouched.
        """
        if self._done:
            raise RuntimeError("ShardWriter already finalized or aborted")
        if not self._frames:
            raise ValueError(f"shard {self.shard_index}: no frames to write")
        ann = ShardAnnotations.from_frames(self._frames)
        np.savez_compressed(self.tmp_dir / ANNOTATIONS_FILE, **ann.to_npz_dict())
        with open(self.tmp_dir / SCENES_FILE, "w") as f:
            json.dump({"schema_version": SCHEMA_VERSION, "scenes": self._scenes}, f)
        files = []
        for p in sorted(self.tmp_dir.rglob("*")):
            if p.is_file():
                rel = p.relative_to(self.tmp_dir).as_posix()
                files.append({"path": rel, "size": p.stat().st_size, "sha256": _sha256_fsync(p)})
        fsync_dir(self.tmp_dir / FRAMES_DIR)
        fsync_dir(self.tmp_dir)
        manifest = {
            "schema": SHARD_SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "shard_index": self.shard_index,
            "seed": self.seed,
            "config_hash": self.config_hash,
            "num_frames": len(self._frames),
            "num_scenes": len({fr.scene_id for fr in self._frames}),
            "num_instances": int(len(ann.inst_id)),
            "image_size": list(self._size),
            "files": files,
            "skipped": self._skipped,
            "software": {**software_versions(), **(software or {})},
            "timings": {**(timings or {}), "total_s": round(time.time() - self._t0, 3)},
            "created_unix": time.time(),
        }
        try:
            dataset_hash = read_dataset_info(self.dataset_dir)["config_hash"]
        except ShardFormatError:
            self.abort()
            raise
        if dataset_hash != self.config_hash:
            self.abort()
            raise ShardFormatError(f"{self.dataset_dir / DATASET_FILE}: has config {dataset_hash[:12] or '(none)'}, "
                                   f"shard {self.shard_index} was rendered with {self.config_hash[:12] or '(none)'} "
                                   "(was dataset.json replaced meanwhile?); the shard is discarded, never mixed in")
        atomic_write_json(self.tmp_dir / MANIFEST_FILE, manifest)
        fsync_dir(self.tmp_dir)
        self._done = True
        try:
            os.rename(self.tmp_dir, self.final_dir)
        except OSError:
            if (self.final_dir / MANIFEST_FILE).exists():  # someone else published it first: theirs stands
                shutil.rmtree(self.tmp_dir, ignore_errors=True)
                return self.final_dir
            if self.final_dir.exists() and not (self.final_dir / MANIFEST_FILE).exists():
                # A manifest-less folder under the final name is not a complete shard (e.g. hand-copied debris):
                # move it aside rather than delete someone's files, then publish.
                self.final_dir.rename(self.final_dir.with_name(
                    f"{STALE_PREFIX}{self.final_dir.name}-{secrets.token_hex(3)}"))
                os.rename(self.tmp_dir, self.final_dir)
            else:
                raise
        fsync_dir(self.final_dir.parent)
        return self.final_dir


# ------------------------------------------------------------------------------------------------------- reader
@dataclass
class Frame:
    shard: int
    index: int
    annotation: FrameAnnotation
    images: dict[str, np.ndarray]


class Shard:
    """A complete shard: its manifest, annotations (loaded on first use) and frame images (read on demand)."""

    def __init__(self, path: Path, manifest: dict[str, Any], known_obj_ids: set[int] | None = None) -> None:
        self.path = path
        self.manifest = manifest
        self.index = int(manifest["shard_index"])
        self._files = {e["path"]: e for e in manifest["files"]}
        self._ann: ShardAnnotations | None = None
        self._known_obj_ids = known_obj_ids

    @property
    def num_frames(self) -> int:
        return int(self.manifest["num_frames"])

    @property
    def image_size(self) -> tuple[int, int]:
        h, w = self.manifest["image_size"]
        return int(h), int(w)

    def file(self, rel: str, *, verify: bool = False) -> Path:
        """Path of a listed file after safety, existence and size checks (and the checksum when ``verify``)."""
        mpath = self.path / MANIFEST_FILE
        if rel not in self._files:
            raise ShardFormatError(f"{mpath}: {rel!r} is not listed in the manifest")
        p = safe_relpath(self.path, rel, mpath)
        entry = self._files[rel]
        try:
            size = p.stat().st_size
        except FileNotFoundError as e:
            raise ShardFormatError(f"{p}: missing (listed in {mpath})") from e
        except OSError as e:
            raise ShardFormatError(f"{p}: cannot read: {e.strerror or e}") from e
        if size != entry["size"]:
            raise ShardFormatError(f"{p}: size {size} B differs from the manifest's {entry['size']} B "
                                   "(truncated or overwritten)")
        if verify and sha256_file(p) != entry["sha256"]:
            raise ShardFormatError(f"{p}: checksum mismatch (corrupted)")
        return p

    @property
    def annotations(self) -> ShardAnnotations:
        if self._ann is None:
            ann = load_annotations(self.file(ANNOTATIONS_FILE))
            if ann.num_frames != self.num_frames:
                raise ShardFormatError(f"{self.path / ANNOTATIONS_FILE}: {ann.num_frames} frames, manifest says "
                                       f"{self.num_frames}")
            if self._known_obj_ids is not None:
                unknown = sorted(set(np.unique(ann.obj_id).tolist()) - self._known_obj_ids)
                if unknown:
                    raise ShardFormatError(f"{self.path / ANNOTATIONS_FILE}: obj_id {_short(unknown)} not in "
                                           "dataset.json")
            self._ann = ann
        return self._ann

    def frame_annotation(self, f: int) -> FrameAnnotation:
        return self.annotations.frame(f)

    def read_images(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> dict[str, Any]:
        """One file read: the frame's EXR decoded into arrays (see ``IMAGE_CHANNELS``)."""
        if not 0 <= f < self.num_frames:
            raise IndexError(f"frame {f} out of range (shard {self.index} has {self.num_frames})")
        return read_frame_exr(self.file(frame_file(f), verify=verify), keys, image_size=self.image_size)

    def read_frame(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> Frame:
        return Frame(self.index, f, self.frame_annotation(f), self.read_images(f, keys, verify=verify))

    def scenes(self) -> list[dict[str, Any]]:
        p = self.file(SCENES_FILE)
        return check_scenes(read_json(p), p)


def _check_schema(d: Any, path: Path, schema: str, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> None:
    if not isinstance(d, dict):
        raise ShardFormatError(f"{path}: expected a JSON object")
    if d.get("schema") != schema:
        raise ShardFormatError(f"{path}: not a {schema} file (schema={_short(d.get('schema'))})")
    v = d.get("schema_version")
    if not _is_int(v) or v not in versions:
        readable = " or ".join(str(x) for x in versions)
        raise ShardFormatError(f"{path}: schema version {_short(v)} is not supported (this reader reads version "
                               f"{readable})")


def _want(d: dict[str, Any], key: str, ok, what: str, path: Path, where: str = "", *, required: bool = True) -> Any:
    """``d[key]`` if ``ok(value)``; otherwise a ``ShardFormatError`` naming the file, the key and the value."""
    if key not in d:
        if required:
            raise ShardFormatError(f"{path}: missing key '{where}{key}'")
        return None
    v = d[key]
    if not ok(v):
        raise ShardFormatError(f"{path}: '{where}{key}' must be {what}, got {_short(v)}")
    return v


def _is_sha(x: Any) -> bool:
    return isinstance(x, str) and _SHA256.fullmatch(x) is not None


def _is_vec3(x: Any) -> bool:
    return isinstance(x, list) and len(x) == 3 and all(_is_num(v) for v in x)


def _check_file_list(files: Any, base: Path, path: Path, key: str = "files") -> None:
    if not isinstance(files, list):
        raise ShardFormatError(f"{path}: {key!r} must be a list of {{path, size, sha256}}")
    seen = set()
    for i, e in enumerate(files):
        where = f"{key}[{i}]."
        if not isinstance(e, dict):
            raise ShardFormatError(f"{path}: '{key}' must be a list of {{path, size, sha256}}, item {i} is "
                                   f"{_short(e)}")
        rel = _want(e, "path", lambda x: isinstance(x, str), "a string", path, where)
        _want(e, "size", lambda x: _is_int(x) and x >= 0, "an integer >= 0", path, where)
        _want(e, "sha256", _is_sha, "64 lowercase hex digits", path, where)
        safe_relpath(base, rel, path)
        if rel in seen:
            raise ShardFormatError(f"{path}: {rel!r} is listed twice in {key!r}")
        seen.add(rel)


def check_dataset_info(d: Any, path: Path) -> dict[str, Any]:
    """Check a parsed ``dataset.json`` (version 1 or 2) key by key; returns it. Raises ``ShardFormatError``."""
    path = Path(path)
    root = path.parent
    _check_schema(d, path, DATASET_SCHEMA, DATASET_SCHEMA_VERSIONS_READ)
    _want(d, "config", lambda x: isinstance(x, dict), "an object", path)
    _want(d, "config_hash", lambda x: isinstance(x, str), "a string", path)
    for k in ("name", "units", "camera_convention", "pose_convention"):
        _want(d, k, lambda x: isinstance(x, str), "a string", path, required=False)
    _want(d, "created_unix", _is_num, "a number", path, required=False)
    objs = _want(d, "objects", lambda x: isinstance(x, list), "a list", path)
    seen: set[int] = set()
    for i, o in enumerate(objs):
        where = f"objects[{i}]."
        if not isinstance(o, dict):
            raise ShardFormatError(f"{path}: objects[{i}] must be an object, got {_short(o)}")
        oid = _want(o, "obj_id", lambda x: _is_int(x) and 1 <= x < 2**31, "an integer >= 1", path, where)
        if oid in seen:
            raise ShardFormatError(f"{path}: obj_id {oid} appears twice")
        seen.add(oid)
        _want(o, "name", lambda x: isinstance(x, str), "a string", path, where)
        for k in ("category", "source", "content_hash"):
            _want(o, k, lambda x: isinstance(x, str), "a string", path, where, required=False)
        safe_relpath(root, _want(o, "mesh", lambda x: isinstance(x, str), "a string", path, where), path)
        for k in ("collision", "texture"):
            rel = _want(o, k, lambda x: x is None or isinstance(x, str), "a string or null", path, where,
                        required=False)  # fmt: skip
            if rel is not None:
                safe_relpath(root, rel, path)
        _want(o, "diameter_m", lambda x: _is_num(x) and x > 0, "a number > 0", path, where)
        _want(o, "scale", lambda x: _is_num(x) and x > 0, "a number > 0", path, where, required=False)
        for k in ("bbox_min", "bbox_max"):
            _want(o, k, _is_vec3, "a list of 3 numbers", path, where, required=False)
        _want(o, "n_faces", lambda x: _is_int(x) and x >= 0, "an integer >= 0", path, where, required=False)
        _want(o, "symmetry", lambda x: x is None or isinstance(x, dict), "an object or null", path, where,
              required=False)  # fmt: skip
    if d["schema_version"] >= 2:
        if "files" not in d:
            raise ShardFormatError(f"{path}: missing key 'files'")
        _check_file_list(d["files"], root, path)
        _want(d, "self_sha256", _is_sha, "64 lowercase hex digits", path)
    return d


def read_dataset_info(root: str | Path) -> dict[str, Any]:
    """Read and check ``root/dataset.json``."""
    path = Path(root) / DATASET_FILE
    return check_dataset_info(read_json(path), path)


def check_manifest(m: Any, shard_dir: Path) -> dict[str, Any]:
    """Check a parsed ``manifest.json`` key by key (types, ranges, safe unique paths); returns it."""
    mpath = shard_dir / MANIFEST_FILE
    _check_schema(m, mpath, SHARD_SCHEMA)
    nonneg = (lambda x: _is_int(x) and x >= 0), "an integer >= 0"
    _want(m, "shard_index", lambda x: _is_int(x) and 0 <= x < 10**9, "an integer in [0, 1e9)", mpath)
    _want(m, "seed", _is_int, "an integer", mpath)
    _want(m, "config_hash", lambda x: isinstance(x, str), "a string", mpath)
    _want(m, "num_frames", *nonneg, mpath)
    for k in ("num_scenes", "num_instances"):
        _want(m, k, *nonneg, mpath, required=False)
    _want(m, "image_size", lambda x: isinstance(x, list) and len(x) == 2 and
          all(_is_int(v) and 1 <= v <= MAX_IMAGE_SIDE for v in x),
          f"[H, W] with integers in [1, {MAX_IMAGE_SIDE}]", mpath)  # fmt: skip
    if "files" not in m:
        raise ShardFormatError(f"{mpath}: missing key 'files'")
    _check_file_list(m["files"], shard_dir, mpath)
    if m["num_frames"] > len(m["files"]):  # every frame is a listed file: keeps loops over frames bounded
        raise ShardFormatError(f"{mpath}: num_frames {m['num_frames']} but only {len(m['files'])} files listed")
    _want(m, "skipped", lambda x: isinstance(x, list) and all(isinstance(e, dict) for e in x), "a list of objects",
          mpath, required=False)  # fmt: skip
    for k in ("software", "timings"):
        _want(m, k, lambda x: isinstance(x, dict), "an object", mpath, required=False)
    _want(m, "created_unix", _is_num, "a number", mpath, required=False)
    return m


def read_manifest(shard_dir: Path) -> dict[str, Any]:
    return check_manifest(read_json(shard_dir / MANIFEST_FILE), shard_dir)


def check_scenes(d: Any, path: Path) -> list[dict[str, Any]]:
    """Check a parsed ``scenes.json`` (the structure readers rely on) and return its scene list."""
    if not isinstance(d, dict):
        raise ShardFormatError(f"{path}: expected a JSON object")
    v = d.get("schema_version")
    if not _is_int(v) or v != SCHEMA_VERSION:
        raise ShardFormatError(f"{path}: schema version {_short(v)} is not supported (this reader reads version "
                               f"{SCHEMA_VERSION})")
    scenes = _want(d, "scenes", lambda x: isinstance(x, list), "a list", path)
    for i, sc in enumerate(scenes):
        where = f"scenes[{i}]."
        if not isinstance(sc, dict):
            raise ShardFormatError(f"{path}: scenes[{i}] must be an object, got {_short(sc)}")
        _want(sc, "scene_id", lambda x: _is_int(x) and x >= 0, "an integer >= 0", path, where)
        objs = _want(sc, "objects", lambda x: isinstance(x, list), "a list", path, where, required=False) or []
        for j, o in enumerate(objs):
            if not isinstance(o, dict):
                raise ShardFormatError(f"{path}: {where}objects[{j}] must be an object, got {_short(o)}")
            for k in ("inst_id", "obj_id"):
                _want(o, k, _is_int, "an integer", path, f"{where}objects[{j}].", required=False)
        cam = _want(sc, "camera", lambda x: isinstance(x, dict), "an object", path, where, required=False)
        for k in ("clip_near", "clip_far"):
            if cam is not None:
                _want(cam, k, _is_num, "a number", path, f"{where}camera.", required=False)
    return scenes


def dataset_files(root: str | Path) -> list[dict[str, Any]]:
    """``{path, size, sha256}`` of every file under ``root/models`` (sorted): the list ``dataset.json`` records."""
    root = Path(root)
    out = []
    for p in sorted((root / "models").rglob("*")):
        if p.is_file():
            out.append({"path": p.relative_to(root).as_posix(), "size": p.stat().st_size, "sha256": sha256_file(p)})
    return out


def check_inside(root: Path, p: Path, what: str = "shard folder") -> None:
    """Refuse ``p`` (e.g. a shard folder) if it resolves outside ``root`` (a symlink out of the dataset)."""
    r, q = Path(root).resolve(), Path(p).resolve()
    if r not in q.parents:
        raise ShardFormatError(f"{p}: {what} is a symlink out of the dataset (to {q}); copy it in instead")


def check_config_hash(m: dict[str, Any], shard_dir: Path, dataset_hash: str, dataset_json: Path) -> None:
    """Refuse a shard rendered with another config than the dataset's (a dataset never mixes configs)."""
    if m["config_hash"] != dataset_hash:
        raise ShardFormatError(
            f"{shard_dir}: shard {m['shard_index']} was rendered with config {m['config_hash'][:12] or '(none)'}, "
            f"but {dataset_json} has config {dataset_hash[:12] or '(none)'}: a dataset never mixes configs (move the "
            "shard out, or restore the dataset.json it was rendered with)"
        )


class DatasetAccess:
    """Frame-level access shared by every dataset reader (our shards, ``trainer.bop.BopDataset``): subclasses
    provide ``shards()`` (objects with ``index``, ``num_frames``, ``annotations``, ``read_frame``,
    ``frame_annotation``) and ``shard(index)``."""

    def shards(self) -> list[Any]:
        raise NotImplementedError

    def shard(self, index: int) -> Any:
        raise NotImplementedError

    @property
    def num_frames(self) -> int:
        return sum(s.num_frames for s in self.shards())

    def frames(self) -> Iterator[tuple[int, int]]:
        """All ``(shard_index, frame_index)`` pairs of complete shards, in order."""
        for s in self.shards():
            for f in range(s.num_frames):
                yield s.index, f

    def read_frame(self, shard: int, frame: int, keys: tuple[str, ...] | None = None, *,
                   verify: bool = False) -> Frame:  # fmt: skip
        return self.shard(shard).read_frame(frame, keys, verify=verify)

    def frame_annotation(self, shard: int, frame: int) -> FrameAnnotation:
        return self.shard(shard).frame_annotation(frame)

    def instance_table(self) -> dict[str, np.ndarray]:
        """All instances of all shards as columns, with ``shard`` and ``frame`` columns added."""
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("shard", "frame", *INSTANCE_KEYS[1:])}
        for s in self.shards():
            a = s.annotations
            cols["shard"].append(np.full(len(a.inst_id), s.index, dtype=np.int32))
            cols["frame"].append(a.inst_frame)
            for k in INSTANCE_KEYS[1:]:
                cols[k].append(getattr(a, k))
        return {k: (np.concatenate(v) if v else np.zeros((0,))) for k, v in cols.items()}


class Dataset(DatasetAccess):
    """A dataset folder: ``dataset.json``, canonical meshes and shards. Only complete shards are visible."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise ShardFormatError(f"{self.root}: not a dataset folder (does not exist)")
        self.info = read_dataset_info(self.root)
        self.objects: dict[int, dict[str, Any]] = {}
        for o in self.info["objects"]:
            self.objects[int(o["obj_id"])] = o
        self._shards: dict[int, Shard] | None = None

    # -- objects
    def object_mesh_path(self, obj_id: int) -> Path:
        o = self.objects[int(obj_id)]
        return safe_relpath(self.root, o["mesh"], self.root / DATASET_FILE)

    # -- shards
    def _scan(self) -> dict[int, Shard]:
        if self._shards is None:
            found: dict[int, Shard] = {}
            sdir = self.root / SHARDS_DIR
            known = set(self.objects)
            for p in sorted(sdir.glob("shard-*")) if sdir.is_dir() else []:
                if not (p / MANIFEST_FILE).exists():
                    continue
                check_inside(self.root, p)
                m = read_manifest(p)
                if p.name != shard_name(m["shard_index"]):
                    raise ShardFormatError(f"{p / MANIFEST_FILE}: shard_index {m['shard_index']} does not match "
                                           f"folder name {p.name}")
                check_config_hash(m, p, self.info["config_hash"], self.root / DATASET_FILE)
                found[int(m["shard_index"])] = Shard(p, m, known)
            self._shards = found
        return self._shards

    def refresh(self) -> None:
        self._shards = None

    @property
    def shard_indices(self) -> list[int]:
        return sorted(self._scan())

    def shards(self) -> list[Shard]:
        return [self._scan()[i] for i in self.shard_indices]

    def shard(self, index: int) -> Shard:
        s = self._scan()
        if index not in s:
            raise KeyError(f"{self.root}: no complete shard {index} (complete: {sorted(s)})")
        return s[index]

    def incomplete(self) -> list[Path]:
        """Folders that are not complete shards: unfinished ``.tmp-*`` writes and ``shard-*`` without manifest."""
        sdir = self.root / SHARDS_DIR
        if not sdir.is_dir():
            return []
        out = [p for p in sorted(sdir.glob(f"{TMP_PREFIX}*")) if p.is_dir()]
        out += [p for p in sorted(sdir.glob("shard-*")) if p.is_dir() and not (p / MANIFEST_FILE).exists()]
        return out



def open_dataset(root: str | Path) -> Dataset:
    """Open a dataset folder for reading (``dataset.json`` is checked; shards are scanned on first use)."""
    return Dataset(root)
