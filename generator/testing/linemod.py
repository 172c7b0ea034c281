"""Test and demo helpers: a small BOP dataset folder laid out like BOP's LineMOD (``lm``), made from a fake render.

``make_linemod_like_bop`` renders a tiny dataset with the ``FakeRenderer`` (``generator.testing``), exports it with
``python -m generator export-bop`` (``generator.formats.bop_export.export_bop``) and reorganises the export the way BOP
ships
LineMOD: one scene per object (``scene_id`` = ``obj_id``) holding the images that show it, with only that object
annotated (``scene_gt.json`` lists one instance, its masks renamed ``IMID_000000.png``), a ``train`` and a ``test``
split (the object's images alternate between them), sparse ``im_id``s (``test``: 1, 3, 5, ...; ``train``: 2, 4,
6, ...), ``test_targets_bop19.json`` listing every test image but the last of each object, object ids renumbered to
LineMOD's (``FAKE_TO_LINEMOD``) and no ``cam_R_w2c`` (LineMOD has none). The folder is named ``lm``, so the trainer
recognises the LineMOD protocol (names, groups, symmetric set, the paper's numbers). Nothing is downloaded.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

__all__ = ["FAKE_TO_LINEMOD", "make_linemod_like_bop"]

#: Fake objects 1..6 -> LineMOD BOP ids: two objects of each of the paper's three groups (``trainer.data.splits``):
#: 1 ape, 2 benchvise (group 0); 8 driller, 10 eggbox (group 1, eggbox symmetric); 12 holepuncher, 13 iron (group 2).
FAKE_TO_LINEMOD = {1: 1, 2: 2, 3: 8, 4: 10, 5: 12, 6: 13}


def _write_json(path: Path, content: Any) -> None:
    from generator.formats.bop_export import bop_json_text

    path.write_text(bop_json_text(content))


def make_linemod_like_bop(work: str | Path, *, shards: int = 2, scenes_per_shard: int = 3, views_per_scene: int = 4,
                          width: int = 64, height: int = 48, seed: int = 2,
                          min_visib: float = 0.3) -> Path:
    """Build ``WORK/lm`` (see the module docstring) and return its path. ``WORK/ds`` (the fake render) and
    ``WORK/export`` (its BOP export) are kept beside it. Instances with ``visib_fract < min_visib`` are left out
    (LineMOD's images show their object)."""
    from generator.formats.bop_export import export_bop
    from generator.testing import make_fake_dataset

    work = Path(work)
    src = make_fake_dataset(work / "ds", shards=shards, num_objects=len(FAKE_TO_LINEMOD), width=width, height=height,
                            scenes_per_shard=scenes_per_shard, views_per_scene=views_per_scene,
                            objects_per_scene=(3, 5), seed=seed)
    exp = work / "export"
    export_bop(src, exp, progress=False, symmetries="dataset")  # no detected symmetries: LineMOD's set is the paper's
    lm = work / "lm"
    if lm.exists():
        shutil.rmtree(lm)
    (lm / "models").mkdir(parents=True)
    shutil.copy(exp / "camera.json", lm / "camera.json")
    info = json.loads((exp / "models" / "models_info.json").read_text())
    _write_json(lm / "models" / "models_info.json", {str(FAKE_TO_LINEMOD[int(k)]): v for k, v in info.items()})
    for old, new in FAKE_TO_LINEMOD.items():
        shutil.copy(exp / "models" / f"obj_{old:06d}.ply", lm / "models" / f"obj_{new:06d}.ply")

    # Every (export scene, image, GT) showing an object enough, per object, in export order (a "video").
    views: dict[int, list[tuple[Path, int, int, dict[str, Any], dict[str, Any], dict[str, Any]]]] = {}
    for scene in sorted(p for p in (exp / "train_pbr").iterdir() if p.is_dir() and p.name.isdigit()):
        cams = json.loads((scene / "scene_camera.json").read_text())
        gts = json.loads((scene / "scene_gt.json").read_text())
        infos = json.loads((scene / "scene_gt_info.json").read_text())
        for im in sorted(cams, key=int):
            for g, (gt, gi) in enumerate(zip(gts[im], infos[im], strict=True)):
                if gi["visib_fract"] >= min_visib:
                    views.setdefault(FAKE_TO_LINEMOD[int(gt["obj_id"])], []).append(
                        (scene, int(im), g, {**gt, "obj_id": FAKE_TO_LINEMOD[int(gt["obj_id"])]}, gi, cams[im]))
    targets = []
    for obj, vs in sorted(views.items()):
        parts = {"test": vs[0::2], "train": vs[1::2]}
        for split, items in parts.items():
            out = lm / split / f"{obj:06d}"
            for sub in ("rgb", "depth", "mask", "mask_visib"):
                (out / sub).mkdir(parents=True)
            cam_j, gt_j, info_j = {}, {}, {}
            for k, (scene, im, g, gt, gi, cam) in enumerate(items):
                new = 2 * k + 1 if split == "test" else 2 * k + 2  # sparse, test from 1, train from 2
                for sub, name_from, name_to in (("rgb", f"{im:06d}.png", f"{new:06d}.png"),
                                                ("depth", f"{im:06d}.png", f"{new:06d}.png"),
                                                ("mask", f"{im:06d}_{g:06d}.png", f"{new:06d}_000000.png"),
                                                ("mask_visib", f"{im:06d}_{g:06d}.png", f"{new:06d}_000000.png")):
                    shutil.copy(scene / sub / name_from, out / sub / name_to)
                cam_j[str(new)] = {"cam_K": cam["cam_K"], "depth_scale": cam["depth_scale"]}
                gt_j[str(new)] = [gt]
                info_j[str(new)] = [gi]
                if split == "test" and k < len(items) - 1:  # the last test image of each object is not a target
                    targets.append({"im_id": new, "inst_count": 1, "obj_id": obj, "scene_id": obj})
            _write_json(out / "scene_camera.json", cam_j)
            _write_json(out / "scene_gt.json", gt_j)
            _write_json(out / "scene_gt_info.json", info_j)
    _write_json(lm / "test_targets_bop19.json", targets)
    return lm
