"""Fuzz: a small dataset's JSON and npz files, mutated a few hundred times (seeded, bounded in time).

Whatever the mutation, the reader (``open_dataset`` and everything a consumer calls on it), ``verify`` and the
resume path (``is_complete``, ``open_or_create_dataset``, ``load_dataset_config``) either succeed or raise one of the
project's error types; ``verify`` never raises at all. Half of the mutated shard files are "re-signed" (the manifest
updated to the new size and checksum) so that the decoders, not only the checksums, see the damage.
"""

import io
import json
import time
import zipfile

import numpy as np
import pytest

from generator.errors import UserError
from generator.formats.shards import ShardFormatError, open_dataset, sha256_file
from generator.run.dataset import load_dataset_config, open_or_create_dataset
from generator.run.shard import is_complete
from generator.testing import fake_config, make_fake_dataset
from generator.tools.verify import verify_dataset

PROJECT_ERRORS = (ShardFormatError, UserError)
N_MUTATIONS = 300
BUDGET_S = 8.0  # the loop stops early past this (a slow machine); it needs well under half of it here

_POOL = [None, True, False, 0, -1, 1, 7, 2**63, 10**30, 1.5, -0.0, 1e308, float("nan"), float("inf"), "", "x",
         "2", "../../etc/passwd", "/abs/path", "a\\b", "frames/../../x", "x" * 300, "\u00e9\x00", [], {}, [1, 2, 3],
         [[1, 2], [3]], {"a": 1}, {"path": "x", "size": 1, "sha256": "0" * 64}, [None] * 4]


def _nodes(x, path=()):
    yield path, x
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _nodes(v, (*path, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _nodes(v, (*path, i))


def _get(x, path):
    for p in path:
        x = x[p]
    return x


def _mutate_json(data: bytes, rng) -> bytes:
    op = rng.integers(0, 10)
    if op == 0:  # bytes: flip, truncate, insert
        b = bytearray(data)
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(0, len(b))] = int(rng.integers(0, 256))
        return bytes(b)
    if op == 1:
        return data[: rng.integers(0, len(data))]
    if op == 2:
        return ("[" * int(rng.integers(20, 3000))).encode() + data
    d = json.loads(data)
    nodes = list(_nodes(d))
    path, node = nodes[rng.integers(0, len(nodes))]
    value = _POOL[rng.integers(0, len(_POOL))]
    if not path or op in (3, 4, 5):  # replace a value (or the whole document)
        if not path:
            d = value
        else:
            _get(d, path[:-1])[path[-1]] = value
    elif op == 6 and path:  # delete a key / element
        parent = _get(d, path[:-1])
        del parent[path[-1]]
    elif op == 7 and isinstance(node, dict):  # add a key
        node[str(_POOL[rng.integers(0, len(_POOL))])] = value
    elif op == 8 and isinstance(node, list):  # duplicate or append
        node.append(node[0] if node and rng.random() < 0.5 else value)
    else:  # wrap a value in a list
        _get(d, path[:-1])[path[-1]] = [node]
    return json.dumps(d).encode()


def _npy(a, *, lie_shape=None, pickle=False) -> bytes:
    b = io.BytesIO()
    if lie_shape is not None:
        np.lib.format.write_array_header_1_0(b, {"descr": a.dtype.str, "fortran_order": False, "shape": lie_shape})
        b.write(a.tobytes())
    else:
        np.lib.format.write_array(b, a, allow_pickle=pickle)
    return b.getvalue()


def _mutate_npz(data: bytes, rng) -> bytes:
    op = rng.integers(0, 8)
    if op == 0:
        b = bytearray(data)
        for _ in range(rng.integers(1, 6)):
            b[rng.integers(0, len(b))] = int(rng.integers(0, 256))
        return bytes(b)
    if op == 1:
        return data[: rng.integers(0, len(data))]
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    keys = sorted(arrays)
    k = keys[rng.integers(0, len(keys))]
    members = {f"{n}.npy": _npy(a) for n, a in arrays.items()}
    compression = zipfile.ZIP_DEFLATED
    if op == 2:
        del members[f"{k}.npy"]
    elif op == 3:
        name = ["extra.npy", "../escape.npy", "K.npy/../x.npy", "x" * 300][rng.integers(0, 4)]
        members[name] = _npy(np.zeros(int(rng.integers(0, 100))))
    elif op == 4:  # another dtype, shape or an object array
        a = arrays[k]
        choice = rng.integers(0, 4)
        if choice == 0:
            a = a.astype([np.float16, np.int8, np.uint64, np.complex64][rng.integers(0, 4)])
        elif choice == 1:
            a = np.concatenate([a.ravel(), a.ravel()])
        elif choice == 2:
            a = a.reshape(-1) if a.ndim > 1 else a.reshape(-1, 1)
        members[f"{k}.npy"] = _npy(np.array([None, 1], dtype=object), pickle=True) if choice == 3 else _npy(a)
    elif op == 5:  # a header that lies about the shape
        members[f"{k}.npy"] = _npy(arrays[k], lie_shape=(int(rng.choice([0, 3, 10**6, 10**12])),))
    elif op == 6:
        compression = [zipfile.ZIP_STORED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA][rng.integers(0, 3)]
    else:  # values out of range (still the right dtype and shape)
        a = arrays[k].copy()
        if a.size:
            a.flat[rng.integers(0, a.size)] = [-1, 10**6, np.nan][rng.integers(0, 3)] if a.dtype.kind == "f" else -7
        members[f"{k}.npy"] = _npy(a)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=compression) as zf:
        for name, b in members.items():
            zf.writestr(name, b)
    return out.getvalue()


def _resign(shard_dir, rel):
    mpath = shard_dir / "manifest.json"
    try:
        m = json.loads(mpath.read_text())
        for e in m["files"]:
            if e["path"] == rel:
                e["size"], e["sha256"] = (shard_dir / rel).stat().st_size, sha256_file(shard_dir / rel)
        mpath.write_text(json.dumps(m))
    except (ValueError, KeyError, TypeError):  # the manifest itself is not ours to fix here
        pass


def _read_everything(root) -> None:
    """What a consumer does with a dataset: every call may raise only ShardFormatError."""
    ds = open_dataset(root)
    for oid in ds.objects:
        ds.object_mesh_path(oid)
    for s in ds.shards():
        s.scenes()
        a = s.annotations
        for f in range(s.num_frames):
            s.read_frame(f)
        assert a.num_frames == s.num_frames
    ds.instance_table()
    list(ds.frames())


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz") / "ds"
    make_fake_dataset(root, shards=1, seed=11, width=32, height=24, num_objects=3, scenes_per_shard=1,
                      views_per_scene=2)
    return root


def test_mutated_datasets_give_only_project_errors(small):
    cfg = fake_config(seed=11, width=32, height=24, scenes_per_shard=1, views_per_scene=2)
    sdir = small / "shards" / "shard-000000"
    targets = {"dataset.json": small / "dataset.json", "manifest.json": sdir / "manifest.json",
               "scenes.json": sdir / "scenes.json", "annotations.npz": sdir / "annotations.npz"}
    originals = {name: p.read_bytes() for name, p in targets.items()}
    _read_everything(small)  # the unmutated dataset reads cleanly
    assert verify_dataset(small).ok
    rng = np.random.default_rng(2024)
    names = sorted(targets)
    t0, done, refused = time.monotonic(), 0, 0
    for it in range(N_MUTATIONS):
        if time.monotonic() - t0 > BUDGET_S:
            break
        name = names[rng.integers(0, len(names))]
        p = targets[name]
        mutated = (_mutate_npz if name.endswith(".npz") else _mutate_json)(originals[name], rng)
        p.write_bytes(mutated)
        if name in ("scenes.json", "annotations.npz") and rng.random() < 0.5:
            _resign(sdir, name)
        what = f"mutation {it} of {name}: {mutated[:120]!r}"
        try:
            try:
                _read_everything(small)
            except PROJECT_ERRORS:
                refused += 1
            rep = verify_dataset(small)  # reports, never raises
            assert all(isinstance(x, str) for x in rep.problems)
            for call in (lambda: is_complete(small, 0), lambda: load_dataset_config(small),
                         lambda: open_or_create_dataset(small, cfg, progress=False, prepared=[], pools=([], []))):
                try:
                    call()
                except PROJECT_ERRORS:
                    pass
        except Exception as e:  # anything else is a bug: say which mutation found it
            raise AssertionError(f"{what}\nraised {type(e).__name__}: {e}") from e
        finally:
            for n, q in targets.items():
                q.write_bytes(originals[n])
        done += 1
    assert done >= 100, f"only {done} mutations in {BUDGET_S} s"
    assert refused >= done // 3, (refused, done)  # most mutations are caught, not silently read
    assert verify_dataset(small).ok  # restored
