"""Where supports and queries come from: the splits of a BOP folder or the disjoint scenes of our shards, the query
candidates (seeded samples, BOP19 targets) and the symmetric set."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainer.data.episodes import EpisodeBuilder
from trainer.eval.settings import (
    EvalError,
    EvalSettings,
)


# ---------------------------------------------------------------------------------------------------- sources
@dataclass
class EvalSources:
    """Where supports and queries come from (``resolve_sources``); printed, in the table header and summary.json.

    kind: ``"shards"`` or ``"bop"``. rule: ``"two-splits"`` (supports from ``support_split``, queries from
    ``query_split``) or ``"disjoint-scenes"`` (one split or our shards). targets: ``"bop19"`` (the instances of
    ``targets_file``), ``"all"`` (every annotated instance with at least ``data.min_px_visib`` visible pixels) or
    ``"visible"`` (disjoint-scenes rule: instances with ``visib_fract >= data.query_visib_min``).
    """

    kind: str
    root: str
    protocol: str | None
    support_split: str | None
    query_split: str | None
    rule: str
    targets: str
    targets_file: str | None = None
    why: dict[str, str] = field(default_factory=dict)

    def describe(self) -> str:
        if self.kind == "shards":
            return ("supports and queries from our shards, disjoint scenes (half of each object's scenes, seeded, "
                    "hold the support candidates; the other scenes' frames are the queries)")
        q = {"bop19": f"the BOP19 targets ({self.targets_file})", "all": "every annotated instance",
             "visible": "the instances visible enough"}[self.targets]
        if self.rule == "disjoint-scenes":
            return (f"supports and queries from split {self.query_split!r} ({self.why.get('query', 'given')}), "
                    f"disjoint scenes; queries: {q}")
        return (f"supports from split {self.support_split!r} ({self.why.get('support', 'given')}), queries from split "
                f"{self.query_split!r} ({self.why.get('query', 'given')}): {q}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _protocol(root: Path, want: str, bop: bool) -> str | None:
    from trainer.eval.paper import PROTOCOLS, protocol_of

    if want == "none":
        return None
    if want == "auto":
        return protocol_of(root.name) if bop else None
    if want not in PROTOCOLS:
        raise EvalError(f"--protocol {want!r}: choose one of auto, none, {', '.join(PROTOCOLS)}")
    return want


def resolve_sources(root: str | Path, cfg: EvalSettings) -> EvalSources:
    """Which splits and targets an evaluation of ``root`` uses under ``cfg`` (raises ``EvalError`` /
    ``BopFormatError`` with what exists when a requested or default split is missing: never another split)."""
    from trainer.data.bop import TARGETS_BOP19, bop_splits, default_split, is_bop_folder

    root = Path(root)
    if cfg.targets not in ("auto", "bop19", "all"):
        raise EvalError(f"--targets {cfg.targets!r}: choose auto, bop19 or all")
    if not is_bop_folder(root):
        if cfg.support_split or cfg.query_split:
            raise EvalError(f"{root} is our shard dataset, which has no splits: --support-split / --query-split are "
                            "for BOP folders (shards use disjoint scenes)")
        if cfg.targets == "bop19":
            raise EvalError(f"--targets bop19: {root} is our shard dataset (no {TARGETS_BOP19})")
        return EvalSources("shards", str(root), _protocol(root, cfg.protocol, False), None, None, "disjoint-scenes",
                           "visible")
    protocol = _protocol(root, cfg.protocol, True)
    splits = bop_splits(root)
    why: dict[str, str] = {}
    chosen = {}
    for role, given in (("support", cfg.support_split), ("query", cfg.query_split)):
        if given is not None:
            if given not in splits:
                raise EvalError(f"--{role}-split {given}: {root} has no such split (splits: {splits})")
            chosen[role], why[role] = given, f"--{role}-split"
        else:
            chosen[role], why[role] = default_split(root, role, protocol)
    rule = "disjoint-scenes" if chosen["support"] == chosen["query"] else "two-splits"
    tfile = root / TARGETS_BOP19
    if cfg.targets == "bop19":
        if not tfile.is_file():
            raise EvalError(f"--targets bop19: {tfile} does not exist (--targets all evaluates every instance)")
        if chosen["query"] != "test":
            raise EvalError(f"--targets bop19: {TARGETS_BOP19} lists images of the test split, but the queries come "
                            f"from split {chosen['query']!r} (--query-split test, or --targets all)")
        targets = "bop19"
    elif cfg.targets == "all":
        targets = "all"
    else:  # BOP19 targets list test images: use them for the test split
        targets = "bop19" if tfile.is_file() and chosen["query"] == "test" else "all"
    if rule == "disjoint-scenes" and targets == "all":
        targets = "visible"
    return EvalSources("bop", str(root), protocol, chosen["support"], chosen["query"], rule, targets,
                       str(tfile) if targets == "bop19" else None, why)


def _image_ids(b: EpisodeBuilder) -> np.ndarray:
    """(I,) the BOP im_id (shards: the frame index) of every row of the builder's instance index."""
    from trainer.data.bop import BopDataset

    ix = b.index
    ds = b.dataset
    if not isinstance(ds, BopDataset):
        return ix.frame.copy()
    out = np.zeros(len(ix), dtype=np.int64)
    for s in np.unique(ix.shard):
        m = ix.shard == s
        out[m] = ds.shard(int(s)).im_ids[ix.frame[m]]
    return out


def _query_candidates(qb: EpisodeBuilder, src: EvalSources, obj_ids: list[int], min_px: int,
                      notes: list[str]) -> dict[int, np.ndarray]:
    """Query rows of ``qb``'s index per object: the BOP19 targets, every annotated instance, or (disjoint-scenes
    rule without targets) the builder's visible-enough query rows."""
    ix = qb.index
    want = set(int(o) for o in obj_ids)
    if src.targets == "visible":
        return {o: qb.query_rows[ix.obj_id[qb.query_rows] == o] for o in want}
    big = ix.px_count_visib >= min_px
    if src.targets == "all":
        out = {o: np.flatnonzero((ix.obj_id == o) & big) for o in want}
        for o in sorted(want):
            n_small = int(np.count_nonzero((ix.obj_id == o) & ~big))
            if n_small:
                notes.append(f"object {o}: {n_small} instance(s) with fewer than data.min_px_visib={min_px} visible "
                             "pixels not evaluated")
        return out
    from trainer.data.bop import read_bop19_targets

    im = _image_ids(qb)
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for r in range(len(ix)):
        by_key.setdefault((int(ix.shard[r]), int(im[r]), int(ix.obj_id[r])), []).append(r)
    rows: dict[int, list[int]] = {o: [] for o in want}
    missing, small = dict.fromkeys(want, 0), dict.fromkeys(want, 0)
    for t in read_bop19_targets(src.root):
        o = t["obj_id"]
        if o not in want:
            continue
        cand = by_key.get((t["scene_id"], t["im_id"], o), [])
        if not cand:
            missing[o] += 1
            continue
        cand = sorted(cand, key=lambda r: -float(ix.visib_fract[r]))[: max(1, t["inst_count"])]
        for r in cand:
            if big[r]:
                rows[o].append(r)
            else:
                small[o] += 1
    for o in sorted(want):
        if missing[o]:
            notes.append(f"object {o}: {missing[o]} BOP19 target(s) not annotated in split {src.query_split!r}")
        if small[o]:
            notes.append(f"object {o}: {small[o]} BOP19 target instance(s) with fewer than data.min_px_visib={min_px} "
                         "visible pixels not evaluated")
    return {o: np.asarray(sorted(r), dtype=np.int64) for o, r in rows.items()}


def _symmetric_ids(ds: Any, obj_ids: list[int], how: str, protocol: str | None) -> tuple[set[int], str]:
    """The objects whose ADD(S) metrics use ADD-S, and where that set comes from. ``detect``: detected from each
    object's CAD model (``generator.core.symmetry``, cached by mesh content in memory and in
    ``<root>/.cache/symmetries.json`` where writable); ``auto``: the paper's set for its datasets, else
    ``models_info.json`` for BOP folders, else (our shards) dataset.json's ``symmetry`` where set and detection for
    the objects where it is null."""
    from trainer.eval.paper import paper_symmetric

    if how == "auto":
        how = "paper" if protocol is not None else "models_info" if hasattr(ds, "split") else "declared+detect"
    if how in ("detect", "declared+detect"):
        from pathlib import Path

        from generator.core.symmetry import detect_cached, is_symmetric
        from trainer.eval.solve import _load_mesh

        declared = {o for o in obj_ids if how != "detect" and ds.objects.get(o, {}).get("symmetry") is not None}
        ids = {o for o in declared if (is_symmetric(ds.objects[o]["symmetry"]) if isinstance(
            ds.objects[o]["symmetry"], dict) else ds.objects[o]["symmetry"] not in ("", "none"))}
        ids |= {o for o in sorted(set(obj_ids) - declared)
                if is_symmetric(detect_cached(ds.object_mesh_path(o), lambda o=o: _load_mesh(ds, o),
                                              cache_dir=Path(ds.root) / ".cache"))}
        what = "detected from the CAD models (generator.core.symmetry: 1 % of the diameter)"
        return ids, what if how == "detect" or not declared else f"dataset.json symmetry, else {what}"
    if how == "paper":
        if protocol is None:
            raise EvalError("--symmetric-from paper: only for the paper's datasets (LineMOD, YCB-V; --protocol)")
        why = f"the FS6D protocol's set for {protocol} (trainer.eval.paper)"
        return set(paper_symmetric(protocol)) & set(obj_ids), why
    if how == "models_info":
        src = "models_info.json symmetries" if hasattr(ds, "split") else "dataset.json symmetry"
        return {o for o in obj_ids if ds.objects.get(o, {}).get("symmetry") not in (None, "", "none")}, src
    if how == "none":
        return set(), "none (--symmetric-from none)"
    raise EvalError(f"--symmetric-from {how!r}: choose auto, paper, models_info, detect or none")


