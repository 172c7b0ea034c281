"""``python -m generator verify`` on BOP-webdataset splits (``generator.tools.verify_bop_tar``): our export passes
(deep, ``--shallow``, ``--workers 2`` with the same report); corrupted copies fail with one line naming the tar and
member, exit 1, never a traceback."""

import io
import json
import shutil
import tarfile

import pytest

from generator.cli import main as cli_main
from generator.errors import EXIT_INPUT, EXIT_OK, EXIT_PROBLEMS
from generator.formats.bop_webdataset import KEY_TO_SHARD, export_webdataset
from generator.testing import make_fake_dataset

WEB = "train_pbr_web"


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    src = make_fake_dataset(tmp_path_factory.mktemp("vw-src") / "ds", shards=2, width=64, height=48,
                            scenes_per_shard=2, views_per_scene=2, objects_per_scene=(2, 4), seed=3)
    o = tmp_path_factory.mktemp("vw-out") / "bop"
    export_webdataset(src, o, images_per_shard=3, progress=False)
    return o


def _verify(capsys, path, *flags):
    rc = cli_main(["verify", "--data", str(path), "--quiet", *flags])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out


def _problems(text):
    return [ln for ln in text.splitlines() if ln.startswith("PROBLEM")]


def _copy(out, tmp_path, name="c"):
    d = tmp_path / name
    shutil.copytree(out, d, ignore=shutil.ignore_patterns(".tar_index"))
    return d


def _rewrite(tar, edit):
    """Write ``tar`` again with each member's bytes ``edit(name, data)`` (None drops the member)."""
    with tarfile.open(tar) as tf:
        members = [(m, tf.extractfile(m).read()) for m in tf.getmembers()]
    with tarfile.open(tar, "w", format=tarfile.USTAR_FORMAT) as tf:
        for m, data in members:
            data = edit(m.name, data)
            if data is not None:
                m.size = len(data)
                tf.addfile(m, io.BytesIO(data))


def _first_key(tar):
    with tarfile.open(tar) as tf:
        return tf.getnames()[0].split(".", 1)[0]


def test_our_export_passes_deep_shallow_workers(out, capsys):
    rc, text = _verify(capsys, out)
    assert rc == EXIT_OK and not _problems(text) and "SKIPPED" not in text
    assert f"split(s) {WEB}: 3 of 3 tar(s) OK, 0 problem(s), 0 incomplete, 8 image(s) decoded" in text
    rc, shallow = _verify(capsys, out, "--shallow")
    assert rc == EXIT_OK and "3 of 3 tar(s) OK" in shallow and "0 image(s) decoded" in shallow
    rc, split_dir = _verify(capsys, out / WEB)  # the folder of tars itself (models beside it)
    assert rc == EXIT_OK and "3 of 3 tar(s) OK" in split_dir


def test_corrupted_copies_fail_naming_the_tar_and_member(out, tmp_path, capsys):
    c = _copy(out, tmp_path)
    d = c / WEB
    t0, t1, t2 = (d / f"shard-00000{i}.tar" for i in range(3))
    k0, k1, k2 = _first_key(t0), _first_key(t1), _first_key(t2)

    def px(name, data):  # a wrong px_count_visib for GT 0 of k1
        if name == f"{k1}.gt_info.json":
            info = json.loads(data)
            info[0]["px_count_visib"] += 5
            return json.dumps(info).encode()
        return data

    _rewrite(t0, lambda n, b: None if n == f"{k0}.depth.png" else b)  # a missing member
    _rewrite(t1, px)

    def cam(name, data):
        if name == f"{k2}.camera.json":
            c = json.loads(data)
            c["cam_K"] = c["cam_K"][:8]
            return json.dumps(c).encode()
        return data

    _rewrite(t2, cam)
    k2s = json.loads((d / KEY_TO_SHARD).read_text())
    gone = sorted(k for k in k2s if k2s[k] == 2)[-1]
    del k2s[gone]
    (d / KEY_TO_SHARD).write_text(json.dumps(k2s))
    rc, text = _verify(capsys, c)
    bad = _problems(text)
    assert rc == EXIT_INPUT and "0 of 3 tar(s) OK" in text, text
    assert any(f"{t0}:{k0}.depth.png: missing" in ln for ln in bad), bad
    assert any(f"{t1}:{k1}.mask_visib.json: GT 0:" in ln and "px_count_visib=" in ln for ln in bad), bad
    assert any(f"{t2}:{k2}.camera.json:" in ln and "cam_K has 8 values, need 9" in ln for ln in bad), bad
    assert any(f"{t2}: image(s) {gone} not in {d / KEY_TO_SHARD}" in ln for ln in bad), bad
    rc2, text2 = _verify(capsys, c, "--workers", "2")  # the same report from two processes
    assert rc2 == rc and text2 == text


def test_truncated_and_damaged_tars(out, tmp_path, capsys):
    c = _copy(out, tmp_path)
    d = c / WEB
    t0, t1 = d / "shard-000000.tar", d / "shard-000001.tar"
    t0.write_bytes(t0.read_bytes()[:5000])  # cut inside a member
    with tarfile.open(t1) as tf:
        ms = tf.getmembers()
    t1.write_bytes(t1.read_bytes()[:ms[7].offset])  # cut at a member boundary: tarfile alone sees no error
    rc, text = _verify(capsys, c, "--shallow")
    bad = _problems(text)
    assert rc == EXIT_INPUT, text
    assert any(ln.startswith(f"PROBLEM  {t0}: ") and "truncated" in ln for ln in bad), bad
    assert any(ln.startswith(f"PROBLEM  {t1}: truncated or damaged: it ends at byte") for ln in bad), bad
    assert "1 of 3 tar(s) OK" in text
    assert any(ln.startswith(f"PROBLEM  {t0}: 5000 bytes, bop_export.json records") for ln in bad), bad
    (d / "shard-000000.tar").write_bytes(b"not a tar" * 200)
    rc, text = _verify(capsys, c)
    assert rc == EXIT_INPUT and any(f"{t0}: " in ln for ln in _problems(text))


def test_wrong_tar_stray_member_and_key_to_shard(out, tmp_path, capsys):
    c = _copy(out, tmp_path)
    d = c / WEB
    t1 = d / "shard-000001.tar"
    k1 = _first_key(t1)

    with tarfile.open(t1, "a") as tf:  # a member that is none of BOP's
        ti = tarfile.TarInfo(f"{k1}.normals.png")
        ti.size = 3
        tf.addfile(ti, io.BytesIO(b"abc"))
    k2s = json.loads((d / KEY_TO_SHARD).read_text())
    k2s[k1] = 2  # listed in another tar
    k2s["999999_000000"] = 0  # an image no tar holds
    (d / KEY_TO_SHARD).write_text(json.dumps(k2s))
    rc, text = _verify(capsys, c, "--shallow")
    bad = _problems(text)
    assert rc == EXIT_INPUT
    assert any(f"{t1}:{k1}.normals.png: stray member" in ln for ln in bad), bad
    assert any(f"{t1}: image(s) {k1} are in this tar, {d / KEY_TO_SHARD} puts them in shard 2" in ln for ln in bad)
    assert any(f"{d / KEY_TO_SHARD}: image(s) 999999_000000 -> shard 0, but" in ln for ln in bad), bad


def test_missing_tar_and_unfinished_export(out, tmp_path, capsys):
    c = _copy(out, tmp_path)
    (c / WEB / "shard-000002.tar").unlink()
    rc, text = _verify(capsys, c)
    assert rc == EXIT_OK and f"MISSING  tar {WEB}/shard-000002.tar" in text and not _problems(text)
    assert cli_main(["verify", "--data", str(c), "--quiet", "--strict"]) == EXIT_PROBLEMS
    rec = json.loads((c / "bop_export.json").read_text())
    rec["splits"][WEB]["complete"] = False
    (c / "bop_export.json").write_text(json.dumps(rec))
    (c / WEB / KEY_TO_SHARD).unlink()
    (c / WEB / ".tmp-shard-000002.tar-1-abc").write_bytes(b"half")
    rc, text = _verify(capsys, c)
    assert rc == EXIT_OK and text.count("INCOMPLETE") == 2 and not _problems(text), text
