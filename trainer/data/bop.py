"""BOP dataset folders for the trainer: the reader is ``generator.shards`` (``open_any``, ``BopDataset``, ...;
the conversions BOP -> ours are listed in ``generator.formats.bop_read``); this module adds what belongs to the
paper's protocols: the split each role's views come from by default."""

from __future__ import annotations

import os
from pathlib import Path

from generator.shards import (  # noqa: F401 (re-exported: the trainer's BOP names)
    KNOWN_OBJECT_NAMES,
    TARGETS_BOP19,
    BopDataset,
    BopFormatError,
    BopScene,
    PlyMesh,
    bbox_from_bop,
    bop_splits,
    image_ids,
    is_bop_folder,
    load_ply,
    open_any,
    read_bop19_targets,
    read_ply,
)

__all__ = ["BopDataset", "BopFormatError", "BopScene", "KNOWN_OBJECT_NAMES", "PlyMesh", "TARGETS_BOP19",
           "bbox_from_bop", "bop_splits", "default_split", "image_ids", "is_bop_folder", "load_ply", "open_any",
           "read_bop19_targets", "read_ply"]


def default_split(root: str | os.PathLike, role: str, protocol: str | None) -> tuple[str, str]:
    """The split a BOP folder's ``role`` views come from when none is given: ``(split, why)``.

    ``role``: ``"support"`` (support views; also what ``trainer fit`` trains on: the training images) or ``"query"``.
    For the paper's protocols (``trainer.eval.paper.DEFAULT_SPLITS``: LineMOD supports from ``train`` or else
    ``train_real``, YCB-V from ``train_real``, queries from ``test``) the first listed split present; a folder
    without any of them is an error, never another split. Other datasets: the folder's only split, else an error
    asking for one.
    """
    from trainer.eval.paper import DEFAULT_SPLITS

    root = Path(root)
    splits = bop_splits(root)
    if role not in ("support", "query"):
        raise ValueError(f"default_split: role must be 'support' or 'query', got {role!r}")
    flag = "--support-split (trainer fit: --split)" if role == "support" else "--query-split"
    if protocol in DEFAULT_SPLITS:
        names = DEFAULT_SPLITS[protocol][role]
        for name in names:
            if name in splits:
                return name, f"the {protocol} protocol's {role} split"
        raise BopFormatError(f"{root}: no {' or '.join(repr(n) for n in names)} split for the {role} views of the "
                             f"{protocol} protocol (splits here: {splits}); add it or pass {flag}")
    if len(splits) == 1:
        return splits[0], "the folder's only split"
    raise BopFormatError(f"{root}: several splits {splits} and no default for this dataset: pass {flag}")
