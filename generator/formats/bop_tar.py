"""Read BOP-webdataset shards (``shard-NNNNNN.tar``: MegaPose-GSO, MegaPose-ShapeNetCore, our ``export-bop --layout
webdataset``) through the interface of ``generator.formats.shards.Dataset``, by random access into the tars::

    from generator.shards import open_any

    ds = open_any("data/bop/megapose-gso")        # a BopWebDataset (a folder of shard-*.tar, or ROOT/SPLIT)
    fr = ds.read_frame(shard, frame)              # shard = tar number, frame = rank of the image key in the tar

The layout (members ``KEY.rgb.jpg|png``, ``KEY.depth.png``, ``KEY.camera.json``, ``KEY.gt.json``,
``KEY.gt_info.json``, ``KEY.mask_visib.json``, ...; ``key_to_shard.json``) is bop_toolkit's
``bop_toolkit_lib/dataset/bop_webdataset.py``, summarised in ``generator.formats.bop_webdataset``. Nothing is
unpacked and no tar is streamed: each tar's member offsets are found once by a header scan (``tarfile``; only the
512-byte headers are read, the data is seeked over) and cached in ``.tar_index/shard-NNNNNN.json`` beside the
shards (in memory only where that folder cannot be written; a tar that changed size or time is scanned again); a
member is then one ``seek`` + ``read``. ``key_to_shard.json``, where present, gives the frame counts without a scan.

Conversions are those of the scenewise reader (``generator.formats.bop_read``, ``bop_scene``): mm -> m,
``depth_m = stored * depth_scale / 1000`` with the image's ``camera.json`` ``depth_scale``, boxes by
``bbox_from_bop``, inst_id = GT index + 1, the instance mask composed from ``mask_visib.json`` (COCO RLE, lower GT
index wins). Frames of a tar are its image keys in sorted order. Our ``scene_id`` / ``view_id`` come from our
export's ``bop_export.json``; for other datasets they are the key's ``SSSSSS`` / ``IIIIII`` numbers. Models: the
folder's ``models/``, else its parent's (``ROOT/models`` beside ``ROOT/train_pbr_web``).

At a URL (``BopWebDataset("s3://bucket/megapose-gso/train_pbr_web")``, ``open_any(url)``; any fsspec URL) the
small files are mirrored into a local read cache folder, which becomes ``root``, and the tars are read where they
are: the index by a header scan through ranged reads, a frame by one ranged read (``generator.formats.bop_remote``).
"""

from __future__ import annotations

import io
import json
import os
import re
import tarfile
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from generator.formats.bop_info import BOP_FORMAT_DOC, EXPORT_MARKER, bop_objects
from generator.formats.bop_remote import SCAN_BLOCK, RemoteTars, remote_webdataset_url, scan_tar
from generator.formats.bop_scene import IMAGE_KEYS, _read_json, bop_annotations, compose_instance
from generator.formats.files import atomic_write_bytes
from generator.formats.ply import BopFormatError, load_ply
from generator.formats.remote import is_url
from generator.formats.shards import DatasetAccess, Frame, FrameAnnotation, ShardAnnotations

__all__ = ["TAR_INDEX_DIR", "BopTarShard", "BopWebDataset", "rle_to_mask", "tar_member_index"]

TAR_INDEX_DIR = ".tar_index"
_INDEX_VERSION = 1
_TAR = re.compile(r"^shard-(\d+)\.tar$")
_KEY_IDS = re.compile(r"^(\d+)_(\d+)$")
_RGB_EXTS = ("rgb.jpg", "rgb.png", "rgb.jpeg", "gray.tiff", "gray.png")


def tar_member_index(path: str | os.PathLike) -> dict[str, tuple[int, int]]:
    """``member name -> (data offset, size)`` of the regular files of an uncompressed tar, by a header scan."""
    out: dict[str, tuple[int, int]] = {}
    try:
        with tarfile.open(path, mode="r:") as tf:
            for m in tf:
                if m.isfile():
                    out[m.name] = (int(m.offset_data), int(m.size))
    except (tarfile.TarError, OSError) as e:
        raise BopFormatError(f"{path}: not a readable tar ({type(e).__name__}: {e})") from e
    return out


def rle_to_mask(rle: Any, where: str = "mask") -> np.ndarray:
    """COCO's uncompressed RLE ``{"counts": [...], "size": [H, W]}`` (column-major runs, background first; bop_toolkit
    ``pycoco_utils.rle_to_binary_mask``) -> (H, W) bool."""
    try:
        H, W = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as e:
        raise BopFormatError(f"{where}: not an RLE mask ({e!r})") from e
    if isinstance(counts, str):
        raise BopFormatError(f"{where}: compressed (string) RLE counts are not supported; expected a list of runs")
    c = np.asarray(counts, dtype=np.int64)
    if c.ndim != 1 or (c < 0).any() or int(c.sum()) != H * W:
        raise BopFormatError(f"{where}: RLE runs sum to {int(c.sum()) if c.ndim == 1 else '?'}, not {H} x {W}")
    flat = np.repeat((np.arange(len(c)) % 2).astype(bool), c)
    return flat.reshape((H, W), order="F")


def _decode(data: bytes, where: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im)
    except Exception as e:
        raise BopFormatError(f"{where}: cannot decode image: {type(e).__name__}: {e}") from e


def _json(data: bytes, where: str) -> Any:
    try:
        return json.loads(data)
    except ValueError as e:
        raise BopFormatError(f"{where}: not JSON ({e})") from e


class BopTarShard:
    """One ``shard-NNNNNN.tar`` of a ``BopWebDataset`` as a pseudo-shard with the interface of
    ``generator.formats.shards.Shard``: ``index`` is the tar's number, frame ``f`` the ``f``-th image key
    (``keys``, sorted). Annotations are read from the tar's JSON members on first use, images per frame."""

    def __init__(self, dataset: BopWebDataset, path: Path | str, index: int, keys: list[str] | None = None,
                 remote: tuple[int, str] | None = None) -> None:
        self.dataset = dataset
        self.path = path  # a URL (str) when ``remote`` = (size, version stamp) of the tar at the dataset's URL
        self.index = int(index)
        self._keys_hint = sorted(keys) if keys is not None else None
        self._ann: ShardAnnotations | None = None
        self._remote = remote
        self._inline: dict[str, bytes] = {}  # small JSON members kept with the index (remote tars)

    def __repr__(self) -> str:
        return f"BopTarShard({self.path})"

    # -- the member index
    @cached_property
    def members(self) -> dict[str, dict[str, tuple[int, int]]]:
        """key -> {member suffix (``rgb.jpg``, ``gt.json``, ...) -> (offset, size)}: cached beside the shards."""
        flat = self._cached_index()
        out: dict[str, dict[str, tuple[int, int]]] = {}
        for name, where in flat.items():
            base = name.rsplit("/", 1)[-1]
            if "." not in base:
                continue
            stem, ext = base.split(".", 1)  # webdataset's rule: the key ends at the name's first dot
            out.setdefault(name[: len(name) - len(base)] + stem, {})[ext] = where
        if self._keys_hint is not None and self._keys_hint != sorted(out):
            raise BopFormatError(f"{self.path}: its images differ from what {self.dataset.key_file} lists for shard "
                                 f"{self.index} ({len(out)} here, {len(self._keys_hint)} there)")
        return out

    @property
    def tar_name(self) -> str:
        return str(self.path).rsplit("/", 1)[-1]

    def _open(self) -> Any:
        """The tar for seek + read: the local file, or ranged reads of the tar at the URL."""
        if self._remote is None:
            return open(self.path, "rb")
        return self.dataset.remote.open(self.tar_name, self._remote[0])

    def _cached_index(self) -> dict[str, tuple[int, int]]:
        cache = self.dataset.root / TAR_INDEX_DIR / f"{Path(self.tar_name).stem}.json"
        if self._remote is None:
            st = self.path.stat()
            stamp = {"version": _INDEX_VERSION, "tar_bytes": st.st_size, "tar_mtime_ns": st.st_mtime_ns}
        else:
            stamp = {"version": _INDEX_VERSION, "tar_bytes": self._remote[0], "tar_stamp": self._remote[1]}
        try:
            d = json.loads(cache.read_text())
            if {k: d.get(k) for k in stamp} == stamp:
                self._inline = {n: t.encode() for n, t in (d.get("inline") or {}).items()}
                return {n: (int(o), int(s)) for n, o, s in d["members"]}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass
        texts: dict[str, str] = {}
        if self._remote is None:
            idx = tar_member_index(self.path)
        else:
            with self.dataset.remote.open(self.tar_name, self._remote[0], SCAN_BLOCK) as f:
                idx, texts = scan_tar(f, str(self.path))
            self._inline = {n: t.encode() for n, t in texts.items()}
        try:
            cache.parent.mkdir(exist_ok=True)
            body = {**stamp, "members": [[n, o, s] for n, (o, s) in idx.items()]}
            if texts:
                body["inline"] = texts
            atomic_write_bytes(cache, json.dumps(body, separators=(",", ":")).encode(), fsync=False)
        except OSError:
            pass  # a read-only folder: the index lives in memory
        return idx

    @property
    def keys(self) -> list[str]:
        return self._keys_hint if self._keys_hint is not None else sorted(self.members)

    def key(self, f: int) -> str:
        return self.keys[f]

    def frame_of(self, key: str) -> int:
        """Frame index of an image key (``KeyError`` when this tar has no such image)."""
        try:
            return self.keys.index(key)
        except ValueError:
            raise KeyError(f"{self.path}: no image {key!r}") from None

    @property
    def num_frames(self) -> int:
        return len(self.keys)

    def _read(self, fh: Any, key: str, ext: str, limit: int | None = None) -> bytes:
        """The member's bytes (its first ``limit`` bytes)."""
        off, size = self.members[key][ext]
        if f"{key}.{ext}" in self._inline:
            return self._inline[f"{key}.{ext}"]
        size = size if limit is None else min(size, int(limit))
        fh.seek(off)
        data = fh.read(size)
        if len(data) != size:
            raise BopFormatError(f"{self.path}: member {key}.{ext} is truncated")
        return data

    def _member(self, key: str, exts: tuple[str, ...]) -> str | None:
        have = self.members.get(key, {})
        return next((e for e in exts if e in have), None)

    # -- annotations
    @property
    def cameras(self) -> list[dict[str, Any]]:
        """The ``KEY.camera.json`` of every frame."""
        return self._json_members[0]

    @cached_property
    def _json_members(self) -> tuple[list[Any], list[Any], list[Any]]:
        """(camera, GT list, GT-info list) per frame, from one pass over the tar's JSON members."""
        cams: list[Any] = []
        gts: list[Any] = []
        infos: list[Any] = []
        with self._open() as fh:
            for key in self.keys:
                if self._member(key, ("camera.json",)) is None:
                    raise BopFormatError(f"{self.path}: image {key} has no {key}.camera.json")
                cam = _json(self._read(fh, key, "camera.json"), f"{self.path}:{key}.camera.json")
                if not isinstance(cam, dict):
                    raise BopFormatError(f"{self.path}:{key}.camera.json: expected a JSON object")
                cams.append(cam)
                for ext, into in (("gt.json", gts), ("gt_info.json", infos)):
                    d = _json(self._read(fh, key, ext), f"{self.path}:{key}.{ext}") if self._member(key, (ext,)) \
                        else []
                    if not isinstance(d, list):
                        raise BopFormatError(f"{self.path}:{key}.{ext}: expected a JSON list (one entry per GT)")
                    into.append(d)
        return cams, gts, infos

    @property
    def annotations(self) -> ShardAnnotations:
        if self._ann is None:
            cams, gts, infos = self._json_members
            scene_id, view_id = self.dataset._our_ids(self)
            self._ann = bop_annotations(cams, gts, infos, scene_id, view_id,
                                        [f"{self.path}:{k}.camera.json" for k in self.keys],
                                        [f"{self.path}:{k}.gt.json" for k in self.keys])
        return self._ann

    def frame_annotation(self, f: int) -> FrameAnnotation:
        return self.annotations.frame(f)

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(H, W), from the first image's header."""
        from PIL import Image

        if not self.num_frames:
            raise BopFormatError(f"{self.path}: no images to tell the image size")
        key = self.key(0)
        ext = self._member(key, (*_RGB_EXTS, "depth.png"))
        if ext is None:
            raise BopFormatError(f"{self.path}: image {key} has no rgb or depth member")
        with self._open() as fh:
            for limit in ((1 << 12, None) if self._remote is not None else (None,)):  # a URL: the header alone
                try:
                    with Image.open(io.BytesIO(self._read(fh, key, ext, limit))) as im:
                        w, h = im.size
                    break
                except Exception as e:  # noqa: BLE001 (Pillow raises many types for bad data)
                    if limit is None:
                        raise BopFormatError(f"{self.path}:{key}.{ext}: cannot read the image header: "
                                             f"{type(e).__name__}: {e}") from e
        return int(h), int(w)

    @property
    def manifest(self) -> dict[str, Any]:
        """A stand-in for our shard manifest (BOP has none): index, frame count and image size."""
        return {"shard_index": self.index, "num_frames": self.num_frames, "image_size": list(self.image_size),
                "files": [], "source": "bop-webdataset"}

    def scenes(self) -> list[dict[str, Any]]:
        return []

    # -- images
    def read_images(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> dict[str, Any]:
        """As ``bop_scene.BopScene.read_images``: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres,
        ``instance`` (H, W) uint16 (GT index + 1, from ``mask_visib.json``). ``verify`` is ignored."""
        del verify
        if not 0 <= f < self.num_frames:
            raise IndexError(f"frame {f} out of range (shard {self.index} has {self.num_frames})")
        want = IMAGE_KEYS if keys is None else tuple(k for k in IMAGE_KEYS if k in keys)
        key = self.key(f)
        out: dict[str, np.ndarray] = {}
        with self._open() as fh:
            if hasattr(fh, "prefetch"):  # a tar at a URL: the frame's members in one ranged read
                have = self.members.get(key, {})
                exts = [self._member(key, _RGB_EXTS) if "rgb" in want else None,
                        "depth.png" if "depth" in want else None, "mask_visib.json" if "instance" in want else None]
                fh.prefetch([have[e] for e in exts if e in have])
            if "rgb" in want:
                ext = self._member(key, _RGB_EXTS)
                if ext is None:
                    raise BopFormatError(f"{self.path}: image {key} has no {key}.rgb.jpg|png (or gray)")
                a = _decode(self._read(fh, key, ext), f"{self.path}:{key}.{ext}")
                if a.ndim == 2:
                    a = np.repeat(a[:, :, None], 3, axis=2)
                if a.dtype != np.uint8:
                    a = np.clip(a, 0, 255).astype(np.uint8)
                out["rgb"] = np.ascontiguousarray(a[:, :, :3])
            if "depth" in want:
                if self._member(key, ("depth.png",)) is None:
                    raise BopFormatError(f"{self.path}: image {key} has no {key}.depth.png")
                d = _decode(self._read(fh, key, "depth.png"), f"{self.path}:{key}.depth.png").astype(np.float64)
                scale = float(self.cameras[f].get("depth_scale", 1.0))
                out["depth"] = (d * (scale / 1000.0)).astype(np.float32)  # stored * scale = mm
            if "instance" in want:
                out["instance"] = self._instance(fh, f, key)
        return out

    def _instance(self, fh: Any, f: int, key: str) -> np.ndarray:
        n_gt = int(np.count_nonzero(self.annotations.inst_frame == f))
        H, W = self.image_size
        if not n_gt:
            return np.zeros((H, W), dtype=np.uint16)
        where = f"{self.path}:{key}.mask_visib.json"
        if self._member(key, ("mask_visib.json",)) is None:
            raise BopFormatError(f"{where}: missing (the instance mask is composed from it)")
        rles = _json(self._read(fh, key, "mask_visib.json"), where)
        masks = []
        for gt_id in range(n_gt):
            if not isinstance(rles, dict) or str(gt_id) not in rles:
                raise BopFormatError(f"{where}: no mask for GT {gt_id}")
            m = rle_to_mask(rles[str(gt_id)], f"{where} GT {gt_id}")
            if m.shape != (H, W):
                raise BopFormatError(f"{where} GT {gt_id}: shape {m.shape} differs from the image's {(H, W)}")
            masks.append(m)
        return compose_instance(masks, (H, W))

    def read_frame(self, f: int, keys: tuple[str, ...] | None = None, *, verify: bool = False) -> Frame:
        return Frame(self.index, f, self.frame_annotation(f), self.read_images(f, keys, verify=verify))


class BopWebDataset(DatasetAccess):
    """A folder of BOP-webdataset shards with the interface of ``generator.formats.shards.Dataset`` (module
    docstring). ``root``: the folder of ``shard-*.tar`` (``split`` = its name); ``models``: the model folder's name,
    looked up in ``root`` and then in its parent. ``objects`` as ``bop_read.BopDataset``'s (metres).

    ``root`` may be the URL of a folder of tars (``url``; ``remote``: its ``bop_remote.RemoteTars``): ``root`` is
    then its local read cache folder (``cache_dir``, default ``$SHAPENET6D_CACHE/<hash>/``), and opening that folder
    reads the same URL."""

    def __init__(self, root: str | os.PathLike, *, models: str = "models",
                 cache_dir: str | os.PathLike | None = None) -> None:
        self.url: str | None = None
        self.remote: RemoteTars | None = None
        if is_url(root):
            from generator.formats.bop_remote import mirror_webdataset

            local = mirror_webdataset(str(root), models=str(models), cache_dir=cache_dir)
            if local is None or remote_webdataset_url(local) is None:
                raise BopFormatError(f"{root}: not a folder of BOP-webdataset shards ("
                                     + ("our dataset: open_dataset" if local is None else "a BOP root with split "
                                        "folders: open_any(url, split) or the split's URL") + ")")
            root = local
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopFormatError(f"{self.root}: not a folder of BOP-webdataset shards (does not exist)")
        url = remote_webdataset_url(self.root)
        if url is not None:
            self.url, self.remote = url, RemoteTars(url)
        self.split = self.root.name
        self.models_name = str(models)
        base = next((d for d in (self.root, self.root.parent) if (d / self.models_name / "models_info.json").is_file()),
                    None)
        if base is None:
            raise BopFormatError(f"{self.url or self.root}: no {self.models_name}/models_info.json here or in "
                                 f"{self.root.parent if self.url is None else 'its parent'}")
        self.models_dir = base / self.models_name
        self.key_file = self.root / "key_to_shard.json"
        self.export_record: dict[str, Any] | None = None
        if (base / EXPORT_MARKER).is_file():
            try:
                self.export_record = json.loads((base / EXPORT_MARKER).read_text())
            except (OSError, ValueError):
                self.export_record = None
        ours = (self.export_record or {}).get("objects") or {}
        rel = os.path.relpath(self.models_dir, self.root)
        name = base.name
        self.objects: dict[int, dict[str, Any]] = bop_objects(
            _read_json(self.models_dir / "models_info.json"), self.models_dir / "models_info.json", dataset=name,
            mesh_dir=Path(rel).as_posix(), ours=ours)
        self.camera: dict[str, Any] | None = None
        self.info: dict[str, Any] = {
            "schema": "bop-webdataset", "name": name, "split": self.split, "models": self.models_name,
            "units": "metres (converted from BOP millimetres)", "format_doc": BOP_FORMAT_DOC,
            "objects": list(self.objects.values()),
        }
        self._shards: dict[int, BopTarShard] | None = None

    def __repr__(self) -> str:
        return f"BopWebDataset({self.url or str(self.root)!r})"

    def object_mesh_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{int(obj_id):06d}.ply"

    def load_object_mesh(self, obj_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(V (N, 3) float64 metres, F (M, 3) int64, uv (N, 2) | None)``."""
        V, F, uv = load_ply(self.object_mesh_path(obj_id))
        return V / 1000.0, F, uv

    def _scan(self) -> dict[int, BopTarShard]:
        if self._shards is None:
            by_tar: dict[int, list[str]] | None = None
            if self.key_file.is_file():
                k2s = _read_json(self.key_file)
                if not isinstance(k2s, dict):
                    raise BopFormatError(f"{self.key_file}: expected a JSON object (image key -> shard number)")
                by_tar = {}
                for k, v in k2s.items():
                    by_tar.setdefault(int(v), []).append(str(k))
            found: dict[int, BopTarShard] = {}
            if self.remote is not None:  # the tars at the URL: one listing
                for name, (size, stamp) in self.remote.tars().items():
                    i = int(_TAR.match(name).group(1))
                    found[i] = BopTarShard(self, f"{self.url}/{name}", i, None if by_tar is None else by_tar.get(i, []),
                                           remote=(size, stamp))
            for p in sorted(self.root.glob("shard-*.tar")) if self.remote is None else []:
                m = _TAR.match(p.name)
                if m and p.is_file():
                    i = int(m.group(1))
                    found[i] = BopTarShard(self, p, i, None if by_tar is None else by_tar.get(i, []))
            self._shards = found
        return self._shards

    def _no_shard(self, index: int, known: list[int]) -> str:
        return f"{self.url or self.root}: no shard-{index:06d}.tar (shards: {known})"

    def build_index(self, threads: int = 8) -> int:
        """Scan every tar not yet indexed (cached in ``.tar_index/``), ``threads`` at a time (for tars at a URL:
        the scans wait on the network); returns how many were scanned. Reading needs no call: a tar is indexed on
        first use."""
        todo = [t for t in self.shards() if "members" not in t.__dict__]
        if len(todo) > 1 and threads > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(min(int(threads), len(todo))) as pool:
                list(pool.map(lambda t: t.members, todo))
        for t in todo:
            t.members  # noqa: B018 (builds, or re-raises a scan's error)
        return len(todo)

    def shard(self, index: int) -> BopTarShard:
        return super().shard(int(index))

    def incomplete(self) -> list[Path | str]:
        """Tars being written (``.tmp-*`` of an unfinished export; for a URL, their URLs)."""
        if self.remote is not None:
            return [f"{self.url}/{n}" for n in sorted(self.remote.entries()) if n.startswith(".tmp-")]
        return sorted(self.root.glob(".tmp-*"))

    def _our_ids(self, t: BopTarShard) -> tuple[np.ndarray, np.ndarray]:
        """(scene_id (F,) int64, view_id (F,) int32) of a tar's frames: our export's record, else the key's numbers
        (else the tar number and the frame)."""
        rec = (((self.export_record or {}).get("splits") or {}).get(self.split) or {}).get("sources") or {}
        sid, vid = [], []
        for f, key in enumerate(t.keys):
            m = _KEY_IDS.match(key)
            src = rec.get(f"{int(m.group(1)):06d}") if m else None
            if m and isinstance(src, dict) and int(m.group(2)) < len(src.get("scene_id") or []):
                sid.append(int(src["scene_id"][int(m.group(2))]))
                vid.append(int(src["view_id"][int(m.group(2))]))
            elif m:
                sid.append(int(m.group(1)))
                vid.append(int(m.group(2)))
            else:
                sid.append(t.index)
                vid.append(f)
        return np.array(sid, dtype=np.int64), np.array(vid, dtype=np.int32)

    def bop_image_ids(self, shard: int, frame: int) -> tuple[int, int]:
        """``(scene_id, im_id)`` of a frame as BOP results files address it: the numbers of its key ``SSSSSS_IIIIII``
        (else the tar number and the frame)."""
        key = self.shard(int(shard)).key(int(frame))
        m = _KEY_IDS.match(key)
        return (int(m.group(1)), int(m.group(2))) if m else (int(shard), int(frame))
