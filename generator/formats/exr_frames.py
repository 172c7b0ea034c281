"""One frame's images in one multi-channel EXR: write, read its size from the header, read (some) channels."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from generator.formats.layout import (
    IMAGE_CHANNELS,
    REQUIRED_IMAGES,
    ShardFormatError,
)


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
                   image_size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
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


