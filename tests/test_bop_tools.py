"""``python -m generator stats`` and ``verify`` on BOP dataset folders (``generator.tools.stats.bop_stats``,
``generator.tools.verify_bop``): the LineMOD-shaped fixture (``generator.testing.linemod``, tolerant checks) and our
own export beside it (exact checks) pass; corrupted copies give exit 1 and a PROBLEM line naming the broken file,
never a traceback; ``--workers 2`` gives the report of one worker; incomplete and missing scenes as for shards."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from generator.errors import EXIT_INPUT, EXIT_OK, EXIT_PROBLEMS, EXIT_USAGE

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    from generator.testing.linemod import make_linemod_like_bop

    w = tmp_path_factory.mktemp("bop-tools")
    make_linemod_like_bop(w)  # WORK/lm (train, test), WORK/export (our export-bop of WORK/ds)
    return w


def cli(argv) -> tuple[int, str, str]:
    from generator.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def problems(out: str) -> list[str]:
    return [ln for ln in out.splitlines() if ln.startswith("PROBLEM  ")]


def _json(path: Path, edit) -> None:
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


# --------------------------------------------------------------------------------------------------------- stats
def test_stats_through_the_command_line(work):
    """A subprocess, as a user runs it: our export has one split, so no --split is needed."""
    r = subprocess.run([sys.executable, "-m", "generator", "stats", "--data", str(work / "export"), "--json"],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == EXIT_OK, r.stderr
    st = json.loads(r.stdout)
    src = json.loads(subprocess.run([sys.executable, "-m", "generator", "stats", "--data", str(work / "ds"),
                                     "--json"], capture_output=True, text=True, cwd=REPO, timeout=120).stdout)
    assert st["format"] == "bop" and st["split"] == "train_pbr" and st["scene_folders"] == 2
    for k in ("scenes", "frames", "image_size", "objects_in_table", "objects_seen", "instances",
              "instances_per_frame", "visib_fract_hist", "categories"):  # the export holds the same dataset
        assert st[k] == src[k], k


def test_stats_of_a_folder_with_several_splits(work):
    lm = work / "lm"
    rc, out, err = cli(["stats", "--data", lm])
    assert rc == EXIT_USAGE and "test, train" in err and "--split" in err and "Traceback" not in err
    for split in ("test", "train"):
        rc, out, err = cli(["stats", "--data", lm, "--split", split, "--json"])
        assert rc == EXIT_OK, err
        st = json.loads(out)
        n = sum(len(json.loads((d / "scene_camera.json").read_text())) for d in (lm / split).iterdir())
        assert st["frames"] == n and st["instances"] == n and st["scene_folders"] == 6 and st["image_size"] == [48, 64]
        assert st["instances_per_frame"]["max"] == 1 and sum(st["visib_fract_hist"]["counts"]) == n
    rc, out, _ = cli(["stats", "--data", lm / "test"])  # a split folder itself
    assert rc == EXIT_OK and "split test" in out and "frames" in out
    rc, _, err = cli(["stats", "--data", lm, "--split", "val"])
    assert rc == EXIT_INPUT and "test, train" in err
    rc, _, err = cli(["stats", "--data", work / "ds", "--split", "test"])  # --split is for BOP folders only
    assert rc == EXIT_USAGE and "BOP" in err


# -------------------------------------------------------------------------------------------------------- verify
@pytest.mark.parametrize("name", ["lm", "export"])
@pytest.mark.parametrize("depth", ["--deep", "--shallow"])
def test_verify_passes_on_the_fixture(work, name, depth):
    rc, out, err = cli(["verify", "--data", work / name, "--quiet"] + ([depth] if depth == "--shallow" else []))
    assert rc == EXIT_OK, out + err
    assert not problems(out) and "0 problem(s)" in out
    decoded = int(out.rsplit(", ", 1)[1].split()[0])
    assert (decoded > 0) == (depth == "--deep")


def test_verify_one_split(work):
    rc, out, _ = cli(["verify", "--data", work / "lm", "--split", "test", "--quiet"])
    assert rc == EXIT_OK and "split(s) test:" in out and "6 of 6 scene(s) OK" in out
    rc, out, _ = cli(["verify", "--data", work / "lm" / "train", "--quiet", "--shallow"])
    assert rc == EXIT_OK and "split(s) train:" in out
    rc, out, _ = cli(["verify", "--data", work / "lm", "--split", "val", "--quiet"])
    assert rc == EXIT_INPUT and "splits here: ['test', 'train']" in out


def _first(lm: Path) -> tuple[Path, int]:
    """The first test scene and its first im_id."""
    d = lm / "test" / "000001"
    return d, min(int(k) for k in json.loads((d / "scene_camera.json").read_text()))


def _missing_mask(root: Path) -> Path:
    d, im = _first(root)
    p = d / "mask_visib" / f"{im:06d}_000000.png"
    p.unlink()
    return p


def _wrong_px_count_visib(root: Path) -> Path:  # our export: exact; the mask says otherwise
    d = root / "train_pbr" / "000000"

    def edit(info):
        info["0"][0]["px_count_visib"] += 1
    _json(d / "scene_gt_info.json", edit)
    return d / "mask_visib" / "000000_000000.png"


def _far_px_count_visib(root: Path) -> Path:  # LineMOD-like: beyond the tolerance, visib_fract kept consistent
    d, im = _first(root)

    def edit(info):
        e = info[str(im)][0]
        e["px_count_visib"] += 40
        e["px_count_all"] = max(e["px_count_all"], e["px_count_visib"])
        e["visib_fract"] = e["px_count_visib"] / e["px_count_all"]
    _json(d / "scene_gt_info.json", edit)
    return d / "mask_visib" / f"{im:06d}_000000.png"


def _truncated_depth(root: Path) -> Path:
    d, im = _first(root)
    p = d / "depth" / f"{im:06d}.png"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return p


def _bad_cam_k(root: Path) -> Path:
    d, im = _first(root)

    def edit(cam):
        cam[str(im)]["cam_K"] = cam[str(im)]["cam_K"][:8]
    _json(d / "scene_camera.json", edit)
    return d / "scene_camera.json"


def _unknown_obj_id(root: Path) -> Path:
    d, im = _first(root)

    def edit(gt):
        gt[str(im)][0]["obj_id"] = 99
    _json(d / "scene_gt.json", edit)
    return d / "scene_gt.json"


def _wrong_image_size(root: Path) -> Path:
    d, im = _first(root)
    p = d / "rgb" / f"{im:06d}.png"
    Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(p)
    return p


def _wrong_depth_scale(root: Path) -> Path:
    d, _ = _first(root)

    def edit(cam):
        for c in cam.values():
            c["depth_scale"] = 1000.0
    _json(d / "scene_camera.json", edit)
    return d / "depth"


def _garbage_json(root: Path) -> Path:
    d, _ = _first(root)
    (d / "scene_gt.json").write_text('{"1": [{"obj_id": ')
    return d / "scene_gt.json"


def _odd_types(root: Path) -> Path:
    d, im = _first(root)
    _json(d / "scene_gt_info.json", lambda info: info[str(im)][0].update(bbox_visib="wide", px_count_all=-3))
    _json(d / "scene_gt.json", lambda gt: gt[str(im)].append("not a GT"))
    _json(d / "scene_camera.json", lambda cam: cam.update({"x": None}))
    return d / "scene_gt_info.json"


def _broken_model(root: Path) -> Path:
    p = root / "models" / "obj_000008.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n")
    return p


def _models_info_key(root: Path) -> Path:
    _json(root / "models" / "models_info.json", lambda info: info["1"].pop("diameter"))
    return root / "models" / "models_info.json"


def _stray_image(root: Path) -> Path:
    d, _ = _first(root)
    p = d / "mask_visib" / "000777_000000.png"
    shutil.copy(d / "rgb" / next(iter(sorted(x.name for x in (d / "rgb").iterdir()))), p)
    return p


CORRUPTIONS = {
    "a missing mask": ("lm", _missing_mask),
    "a wrong px_count_visib (our export: exact)": ("export", _wrong_px_count_visib),
    "px_count_visib beyond the tolerance": ("lm", _far_px_count_visib),
    "a truncated depth PNG": ("lm", _truncated_depth),
    "a bad cam_K length": ("lm", _bad_cam_k),
    "an obj_id not in models_info": ("lm", _unknown_obj_id),
    "a wrong image size": ("lm", _wrong_image_size),
    "a wrong depth_scale": ("lm", _wrong_depth_scale),
    "a truncated scene_gt.json": ("lm", _garbage_json),
    "odd JSON types": ("lm", _odd_types),
    "a PLY that does not parse": ("lm", _broken_model),
    "models_info without a diameter": ("lm", _models_info_key),
    "an image naming no im_id": ("lm", _stray_image),
}


@pytest.mark.parametrize("what", list(CORRUPTIONS))
def test_verify_names_the_broken_file(work, tmp_path, what):
    name, damage = CORRUPTIONS[what]
    root = tmp_path / name
    shutil.copytree(work / name, root)
    broken = damage(root)
    rc, out, err = cli(["verify", "--data", root, "--quiet"])
    assert rc == EXIT_INPUT, out + err
    assert "Traceback" not in out + err and not err.strip()
    assert any(str(broken) in ln for ln in problems(out)), (str(broken), out)
    assert not any("cannot check" in ln for ln in problems(out)), out  # each a problem found, not a checker failure


def test_shallow_reads_headers_only(work, tmp_path):
    root = tmp_path / "lm"
    shutil.copytree(work / "lm", root)
    _truncated_depth(root)  # its header is intact: only decoding finds it
    size = _wrong_image_size(root)
    rc, out, _ = cli(["verify", "--data", root, "--quiet", "--shallow"])
    assert rc == EXIT_INPUT and [str(size) in ln for ln in problems(out)] == [True]


def test_workers_give_the_same_report(work, tmp_path):
    root = tmp_path / "lm"
    shutil.copytree(work / "lm", root)
    for damage in (_missing_mask, _bad_cam_k, _wrong_image_size):
        damage(root)
    _json(root / "train" / "000013" / "scene_gt.json", lambda gt: gt[min(gt, key=int)][0].update(obj_id=77))
    one = cli(["verify", "--data", root, "--quiet"])
    two = cli(["verify", "--data", root, "--quiet", "--workers", "2"])
    assert one[0] == two[0] == EXIT_INPUT and one[1] == two[1] and len(problems(one[1])) >= 4
    assert cli(["verify", "--data", work / "lm", "--quiet", "--workers", "2"])[1] == \
        cli(["verify", "--data", work / "lm", "--quiet"])[1]


def test_incomplete_and_missing_scenes_of_an_export(work, tmp_path):
    root = tmp_path / "export"
    shutil.copytree(work / "export", root)
    rc, out, _ = cli(["verify", "--data", root, "--quiet", "--shallow", "--expect-shards", 3])
    assert rc == EXIT_OK and "MISSING  scene train_pbr/000002" in out
    assert cli(["verify", "--data", root, "--quiet", "--shallow", "--expect-shards", 3, "--strict"])[0] == EXIT_PROBLEMS
    shutil.rmtree(root / "train_pbr" / "000001")  # bop_export.json still records it
    (root / "train_pbr" / ".tmp-000001-123-abc").mkdir()  # what a crashed export leaves
    rc, out, _ = cli(["verify", "--data", root, "--quiet", "--shallow"])
    assert rc == EXIT_OK and "MISSING  scene train_pbr/000001: no scene folder, expected by bop_export.json" in out
    assert "INCOMPLETE  " in out and ".tmp-000001" in out
    assert cli(["verify", "--data", root, "--quiet", "--shallow", "--strict"])[0] == EXIT_PROBLEMS


def test_webdataset_splits(work, tmp_path):
    """A BOP-webdataset export (``export-bop --layout webdataset``): stats counts it, verify checks its tars
    (tests/test_verify_webdataset.py: the corruptions)."""
    web = tmp_path / "web"
    assert cli(["export-bop", "--data", work / "ds", "--out", web, "--layout", "webdataset", "--quiet"])[0] == EXIT_OK
    rc, out, err = cli(["stats", "--data", web, "--json"])
    assert rc == EXIT_OK, err
    assert json.loads(out)["frames"] == json.loads(cli(["stats", "--data", work / "ds", "--json"])[1])["frames"]
    rc, out, _ = cli(["verify", "--data", web, "--quiet"])
    assert rc == EXIT_OK and "1 of 1 tar(s) OK" in out and not problems(out)
