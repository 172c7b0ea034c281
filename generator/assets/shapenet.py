"""ShapeNetCore's layout: the 55 synsets -> category names, a model folder's mesh file (v1 ``model.obj``, v2
``models/model_normalized.obj``), and telling a ShapeNet root (or a single synset folder) from a plain folder.
``generator.assets.meshes.ShapeNetSource`` lists the models."""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["SHAPENET_SYNSETS", "is_shapenet_root"]

#: The 55 ShapeNetCore (v1 and v2) synsets -> short category names (WordNet offsets of ShapeNet's taxonomy.json).
SHAPENET_SYNSETS: dict[str, str] = {
    "02691156": "airplane",
    "02747177": "trash_bin",
    "02773838": "bag",
    "02801938": "basket",
    "02808440": "bathtub",
    "02818832": "bed",
    "02828884": "bench",
    "02843684": "birdhouse",
    "02871439": "bookshelf",
    "02876657": "bottle",
    "02880940": "bowl",
    "02924116": "bus",
    "02933112": "cabinet",
    "02942699": "camera",
    "02946921": "can",
    "02954340": "cap",
    "02958343": "car",
    "02992529": "cellphone",
    "03001627": "chair",
    "03046257": "clock",
    "03085013": "keyboard",
    "03207941": "dishwasher",
    "03211117": "display",
    "03261776": "earphone",
    "03325088": "faucet",
    "03337140": "file_cabinet",
    "03467517": "guitar",
    "03513137": "helmet",
    "03593526": "jar",
    "03624134": "knife",
    "03636649": "lamp",
    "03642806": "laptop",
    "03691459": "loudspeaker",
    "03710193": "mailbox",
    "03759954": "microphone",
    "03761084": "microwave",
    "03790512": "motorbike",
    "03797390": "mug",
    "03928116": "piano",
    "03938244": "pillow",
    "03948459": "pistol",
    "03991062": "flowerpot",
    "04004475": "printer",
    "04074963": "remote",
    "04090263": "rifle",
    "04099429": "rocket",
    "04225987": "skateboard",
    "04256520": "sofa",
    "04330267": "stove",
    "04379243": "table",
    "04401088": "telephone",
    "04460130": "tower",
    "04468005": "train",
    "04530566": "watercraft",
    "04554684": "washer",
}

_SYNSET_RE = re.compile(r"^\d{8}$")


def _shapenet_model_file(model_dir: Path) -> tuple[Path, int] | None:
    """The mesh file of one ShapeNet model folder and its layout version, or None."""
    v2 = model_dir / "models" / "model_normalized.obj"
    if v2.is_file():
        return v2, 2
    v1 = model_dir / "model.obj"
    if v1.is_file():
        return v1, 1
    return None


def _is_synset_dir(path: Path, probe: int = 5) -> bool:
    """True when ``path`` is named like a synset and one of its first ``probe`` sub-folders holds a model."""
    if not (_SYNSET_RE.match(path.name) and path.is_dir()):
        return False
    subdirs = sorted(p for p in path.iterdir() if p.is_dir())[:probe]
    return any(_shapenet_model_file(d) is not None for d in subdirs)


def is_shapenet_root(path: str | os.PathLike) -> bool:
    """True when ``path`` is a ShapeNetCore root (synset folders of model folders) or a single synset folder."""
    p = Path(path)
    if not p.is_dir():
        return False
    if _is_synset_dir(p):
        return True
    return any(_is_synset_dir(c) for c in sorted(p.iterdir()) if _SYNSET_RE.match(c.name))
