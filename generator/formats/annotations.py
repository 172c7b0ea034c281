"""A shard's ``annotations.npz``: the per-frame / per-instance records and their checked, pickle-free loader."""

from __future__ import annotations

import math
import os
import struct
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generator.formats.layout import (
    FRAME_KEYS,
    INSTANCE_KEYS,
    MAX_NPZ_BYTES,
    MAX_NPZ_MEMBER_BYTES,
    ShardFormatError,
    _is_int,
    _short,
)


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
}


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
              "px_count_visib": (I,), "visib_fract": (I,)}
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


