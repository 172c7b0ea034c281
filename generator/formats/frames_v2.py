"""Version-2 frames: one uncompressed zip archive per frame holding lossless standard images, and the frame I/O
that dispatches on the shard's format version (1: ``exr_frames``).

Members (``FRAME_MEMBERS_V2``, stored in this order, no zip compression: the images are compressed already). WebP
here is always lossless (VP8L), 8-bit RGB; integers wider than 8 bits are split into its channels:

================  ===================================================================================================
``rgb.webp``      the 8-bit sRGB colour (H, W, 3): exactly version 1's RGB
``depth.webp``    ``q = round(z / 0.1 mm)`` (0 = no surface; within 0.05 mm of the render; at most 2**24 - 1, 1677 m)
                  as a 24-bit pixel (below)
``instance.png``  the instance ids, exact: 8-bit grey PNG when every id is < 256, else 16-bit
``uv.webp``       ``U, V = round(u * 4096) mod 4096`` (within 1/8192, a quarter texel of a 2048 texture; 1.0 wraps
                  to 0, the same texel) as the 24-bit pixel ``U | V << 12``
``normal.png``    optional (``output.normals``): 16-bit grey PNG (3H, W) of X, Y, Z stacked, ``round(n * 32767) +
                  32768`` (0 stays 0)
================  ===================================================================================================

``depth_sensor.webp`` (optional, last; with a ``sensor.model``): the simulated sensor's depth
(``generator.core.sensor``; 0 = no depth), encoded as ``depth.webp``.

A 24-bit pixel ``w`` is ``R = w >> 16``, ``G = (w >> 8) & 255``, ``B = w & 255``. WebP's lossless coder (spatial
predictors, colour transforms, a colour cache) compresses these smooth fields about a third better than PNG and
decodes them two to three times faster (``make bench-io``).
"""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path

import numpy as np

from generator.formats.exr_frames import read_frame_exr, write_frame_exr
from generator.formats.layout import (
    DEPTH_STEP_M,
    FRAME_MEMBERS_V2,
    MAX_FRAME_BYTES,
    NORMAL_STEPS,
    REQUIRED_IMAGES,
    SHARD_SCHEMA_VERSIONS_READ,
    UV_STEPS,
    ShardFormatError,
)

__all__ = ["decode_frame_v2", "encode_frame_v2", "read_frame", "write_frame"]

#: Which member carries which reader key.
_KEY_MEMBERS = {"rgb": "rgb.webp", "depth": "depth.webp", "instance": "instance.png", "uv": "uv.webp",
                "normal": "normal.png", "depth_sensor": "depth_sensor.webp"}
_DEPTH_KEYS = ("depth", "depth_sensor")  # the same encoding
_REQUIRED_MEMBERS = ("rgb.webp", "depth.webp", "instance.png", "uv.webp")
MAX_WEBP_SIDE = 16383  # WebP's limit
WEBP_METHOD = 2  # libwebp's effort, 0..6: 2 is within 3 % of 6's size at a tenth of its encoding time


# ------------------------------------------------------------------------------------------------------- encode
def _png(a: np.ndarray) -> bytes:
    from PIL import Image

    b = io.BytesIO()
    Image.fromarray(a).save(b, format="PNG", compress_level=6)
    return b.getvalue()


def _webp(a: np.ndarray) -> bytes:
    from PIL import Image

    b = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(a, dtype=np.uint8)).save(b, format="WEBP", lossless=True, quality=100,
                                                                  method=WEBP_METHOD, exact=True)
    return b.getvalue()


def _rgb24(w: np.ndarray) -> np.ndarray:
    """24-bit integers (H, W) -> (H, W, 3) uint8 ``R = w >> 16, G = (w >> 8) & 255, B = w & 255``."""
    return np.stack([w >> 16, (w >> 8) & 255, w & 255], axis=-1).astype(np.uint8)


def encode_frame_v2(images: dict[str, np.ndarray]) -> bytes:
    """The frame file's bytes for ``images`` (the arrays ``ShardWriter.add_frame`` takes)."""
    for k in REQUIRED_IMAGES:
        if k not in images:
            raise ValueError(f"write_frame: missing image {k!r}")
    depth = np.asarray(images["depth"])
    H, W = depth.shape
    shapes = {"rgb": (H, W, 3), "depth": (H, W), "instance": (H, W), "uv": (H, W, 2), "normal": (H, W, 3),
              "depth_sensor": (H, W)}
    for k, a in images.items():
        if k in shapes and np.asarray(a).shape != shapes[k]:
            raise ValueError(f"write_frame: {k} has shape {np.asarray(a).shape}, expected {shapes[k]}")
    rgb = np.asarray(images["rgb"])
    if rgb.dtype != np.uint8:
        raise ValueError("write_frame: rgb must be uint8")
    if max(H, W) > MAX_WEBP_SIDE:
        raise ValueError(f"write_frame: version 2 stores images up to {MAX_WEBP_SIDE} px a side, got {H}x{W}")
    members: dict[str, bytes] = {"rgb.webp": _webp(rgb)}
    for key in _DEPTH_KEYS:
        if key not in images:
            continue
        d = np.asarray(images[key]).astype(np.float64)
        if not np.all(np.isfinite(d)) or d.min(initial=0) < 0 or d.max(initial=0) > (2**24 - 1) * DEPTH_STEP_M:
            raise ValueError(f"write_frame: {key} must be finite and in [0, {(2**24 - 1) * DEPTH_STEP_M:.1f}] m")
        members[_KEY_MEMBERS[key]] = _webp(_rgb24(np.rint(d / DEPTH_STEP_M).astype(np.int64)))
    inst = np.asarray(images["instance"])
    if inst.min(initial=0) < 0 or inst.max(initial=0) > 0xFFFF:
        raise ValueError("write_frame: instance ids must be in [0, 65535]")
    members["instance.png"] = _png(inst.astype(np.uint8 if inst.max(initial=0) < 256 else np.uint16))
    uv = np.asarray(images["uv"], dtype=np.float64)
    if not np.all(np.isfinite(uv)) or uv.min(initial=0) < 0 or uv.max(initial=0) > 1:
        raise ValueError("write_frame: uv must be in [0, 1]")
    quv = np.rint(uv * UV_STEPS).astype(np.int64) % UV_STEPS
    members["uv.webp"] = _webp(_rgb24(quv[..., 0] | (quv[..., 1] << 12)))
    if "normal" in images:
        n = np.clip(np.nan_to_num(np.asarray(images["normal"], dtype=np.float64)), -1, 1)
        qn = (np.rint(n * NORMAL_STEPS) + 32768).astype(np.uint16)
        members["normal.png"] = _png(np.concatenate([qn[..., c] for c in range(3)], axis=0))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as z:
        for name in FRAME_MEMBERS_V2:
            if name in members:
                info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))  # no time stamps: same bytes
                z.writestr(info, members[name])
    return out.getvalue()


# ------------------------------------------------------------------------------------------------------- decode
def _image_header_size(name: str, data: bytes, path: Path) -> tuple[int, int, int]:
    """``(width, height, bits per sample)`` from a PNG's IHDR or a WebP's VP8L/VP8X header, without decoding."""
    if name.endswith(".png"):
        if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR" or len(data) < 33:
            raise ShardFormatError(f"{path}: {name} is not a PNG image")
        w, h, bits, color = struct.unpack(">IIBB", data[16:26])
        if color != 0:
            raise ShardFormatError(f"{path}: {name} is not a grey PNG (colour type {color})")
        return w, h, bits
    if data[:4] != b"RIFF" or data[8:12] != b"WEBP" or len(data) < 30:
        raise ShardFormatError(f"{path}: {name} is not a WebP image")
    if data[12:16] == b"VP8L" and data[20] == 0x2F:
        v = int.from_bytes(data[21:25], "little")
        return (v & 0x3FFF) + 1, ((v >> 14) & 0x3FFF) + 1, 8
    if data[12:16] == b"VP8X":
        return int.from_bytes(data[24:27], "little") + 1, int.from_bytes(data[27:30], "little") + 1, 8
    raise ShardFormatError(f"{path}: {name} is not a lossless WebP image")


def _decode(name: str, data: bytes, path: Path) -> np.ndarray:
    """A member's pixels: ``rgb.webp`` (H, W, 3) uint8 RGB; the other WebPs (H, W) uint32 24-bit pixels; PNGs as
    stored."""
    try:
        import cv2
    except ImportError:
        cv2 = None
    try:
        if cv2 is not None:
            a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if a is None:
                raise ValueError("OpenCV could not decode it")
            if a.ndim == 3 and a.shape[2] == 3:
                if name == "rgb.webp":
                    return cv2.cvtColor(a, cv2.COLOR_BGR2RGB)
                w = cv2.cvtColor(a, cv2.COLOR_BGR2BGRA).view("<u4")[..., 0]  # bytes B, G, R, 255
                w &= 0xFFFFFF
                return w
            return a
        from PIL import Image

        with Image.open(io.BytesIO(data)) as im:
                a = np.asarray(im.convert("RGB") if name.endswith(".webp") else im)
        if name.endswith(".webp") and name != "rgb.webp":
            return (a[..., 0].astype(np.uint32) << 16) | (a[..., 1].astype(np.uint32) << 8) | a[..., 2]
        return a.astype(np.uint16) if a.dtype.kind == "i" else a  # Pillow reads 16-bit grey as int32 ("I")
    except Exception as e:
        raise ShardFormatError(f"{path}: cannot decode {name}: {type(e).__name__}: {e}") from e


def decode_frame_v2(data: bytes, path: Path, keys: tuple[str, ...] | None = None, *,
                    image_size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """The arrays of a version-2 frame file's bytes: the keys, dtypes and shapes version 1's reader returns."""
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
        infos = z.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as e:
        raise ShardFormatError(f"{path}: not a version-2 frame (zip archive): {e}") from e
    names = [i.filename for i in infos]
    order = [n for n in FRAME_MEMBERS_V2 if n in names]
    if names != order or len(set(names)) != len(names):
        raise ShardFormatError(f"{path}: members {names[:8]} are not a version-2 frame's (allowed, in order: "
                               f"{list(FRAME_MEMBERS_V2)})")
    missing = [n for n in _REQUIRED_MEMBERS if n not in names]
    if missing:
        raise ShardFormatError(f"{path}: lacks {missing[0]}")
    for i in infos:
        if i.compress_type != zipfile.ZIP_STORED or i.file_size > MAX_FRAME_BYTES or i.file_size != i.compress_size:
            raise ShardFormatError(f"{path}: member {i.filename} is compressed or too large (frames store images "
                                   "uncompressed in the archive)")
    want = [k for k in _KEY_MEMBERS if (keys is None or k in keys) and _KEY_MEMBERS[k] in names]
    blobs: dict[str, tuple[bytes, int, int]] = {}
    for key in want:  # every header is checked before any pixel is decoded
        name = _KEY_MEMBERS[key]
        try:
            blob = z.read(name)
        except (zipfile.BadZipFile, OSError) as e:
            raise ShardFormatError(f"{path}: cannot read {name}: {e}") from e
        w, h, bits = _image_header_size(name, blob, path)
        rows = 3 if name == "normal.png" else 1
        if image_size is not None and (h, w) != (image_size[0] * rows, image_size[1]):
            raise ShardFormatError(f"{path}: {name} is {h}x{w} (H x W), the manifest's image_size is "
                                   f"{image_size[0]}x{image_size[1]}" + (" (3 planes stacked)" if rows > 1 else ""))
        if name.endswith(".png") and bits not in ((8, 16) if name == "instance.png" else (16,)):
            raise ShardFormatError(f"{path}: {name} has {bits}-bit samples")
        blobs[key] = blob, h, w
    raw: dict[str, np.ndarray] = {}
    for key, (blob, h, w) in blobs.items():
        name = _KEY_MEMBERS[key]
        a = _decode(name, blob, path)
        if a.shape[:2] != (h, w) or (name == "rgb.webp") != (a.ndim == 3 and a.shape[2] == 3):
            raise ShardFormatError(f"{path}: {name} decodes to {a.shape}, its header says {h}x{w}")
        raw[key] = a
    out: dict[str, np.ndarray] = {}
    if "rgb" in raw:
        out["rgb"] = raw["rgb"].astype(np.uint8, copy=False)
    for key in _DEPTH_KEYS:
        if key in raw:
            d = raw[key].astype(np.float32)
            d *= np.float32(DEPTH_STEP_M)
            out[key] = d
    if "instance" in raw:
        out["instance"] = raw["instance"].astype(np.uint16, copy=False)
    if "uv" in raw:
        w = raw["uv"]
        uv = np.empty(w.shape + (2,), np.float32)
        uv[..., 0] = w & 4095
        uv[..., 1] = w >> 12
        uv *= np.float32(1 / UV_STEPS)
        out["uv"] = uv
    if "normal" in raw:
        n = (raw["normal"].astype(np.float32) - np.float32(32768)) * np.float32(1 / NORMAL_STEPS)
        h = n.shape[0] // 3
        out["normal"] = np.stack([n[:h], n[h : 2 * h], n[2 * h :]], axis=-1)
    return out


# ------------------------------------------------------------------------------------------- version dispatch
def write_frame(path: Path, images: dict[str, np.ndarray], version: int) -> None:
    """Write one frame's file in shard format ``version`` (1: ``write_frame_exr``; 2: ``encode_frame_v2``)."""
    if version not in SHARD_SCHEMA_VERSIONS_READ:
        raise ValueError(f"write_frame: unknown shard format version {version!r}")
    if version == 1:
        write_frame_exr(path, images)
        return
    Path(path).write_bytes(encode_frame_v2(images))


def read_frame(path: Path, keys: tuple[str, ...] | None = None, *, image_size: tuple[int, int] | None = None,
               version: int) -> dict[str, np.ndarray]:
    """Decode a frame file of shard format ``version`` (one file read either way)."""
    if version == 1:
        return read_frame_exr(path, keys, image_size=image_size)
    try:
        size = Path(path).stat().st_size
        if size > MAX_FRAME_BYTES:
            raise ShardFormatError(f"{path}: {size} B is more than a frame may have ({MAX_FRAME_BYTES} B)")
        data = Path(path).read_bytes()
    except OSError as e:
        raise ShardFormatError(f"{path}: cannot read: {e.strerror or e}") from e
    return decode_frame_v2(data, path, keys, image_size=image_size)
