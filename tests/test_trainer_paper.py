"""FS6D's protocol constants pinned to the paper's own words (He et al., CVPR 2022, LaTeX source).

The group tables, symmetric sets and FS6D-DPM's numbers are written out here as the paper prints them (object names,
not only ids), and -- when the LaTeX source is at hand (``../shared/seeds/000_22dc49b98dab02f8.txt`` beside the
repository, or ``$FS6D_LATEX``) -- parsed from the LaTeX tables themselves.
"""

import os
import re
from pathlib import Path

import pytest

from trainer.config import ConfigError, load_config
from trainer.data.bop import KNOWN_OBJECT_NAMES
from trainer.data.splits import GROUP_PRESETS, make_groups, make_split, split_from_groups
from trainer.eval import paper

# The paper's appendix, "Group information of the LineMOD dataset" (tab:linemod_group_info), word for word.
LINEMOD_GROUPS_PAPER = [
    ["ape", "benchvise", "camera", "can", "cat"],
    ["driller", "duck", "eggbox", "glue"],
    ["holepuncher", "iron", "lamp", "phone"],
]
# ... and their BOP obj_ids (BOP's LineMOD: 1 ape, 2 benchvise, 3 bowl, 4 camera, 5 can, 6 cat, 7 cup, 8 driller,
# 9 duck, 10 eggbox, 11 glue, 12 holepuncher, 13 iron, 14 lamp, 15 phone).
LINEMOD_GROUP_IDS = [(1, 2, 4, 5, 6), (8, 9, 10, 11), (12, 13, 14, 15)]

# "Group information of the YCB-Video dataset" (tab:ycb_group_info), word for word.
YCBV_GROUPS_PAPER = [
    ["002 master chef can", "003 cracker box", "004 sugar box", "005 tomato soup can", "006 mustard bottle",
     "007 tuna fish can", "008 pudding box"],
    ["009 gelatin box", "010 potted meat can", "011 banana", "019 pitcher base", "021 bleach cleanser", "024 bowl",
     "025 mug"],
    ["035 power drill", "036 wood block", "037 scissors", "040 large marker", "051 large clamp",
     "052 extra large clamp", "061 foam brick"],
]


def _bop_name(dataset, obj_id):
    return KNOWN_OBJECT_NAMES[dataset][obj_id].replace("_", " ")


def _latex():
    for p in (os.environ.get("FS6D_LATEX"),
              Path(__file__).resolve().parents[2] / "shared" / "seeds" / "000_22dc49b98dab02f8.txt"):
        if p and Path(p).is_file():
            return Path(p).read_text()
    return None


def test_linemod_preset_is_the_papers_group_table():
    assert GROUP_PRESETS["linemod"] == tuple(LINEMOD_GROUP_IDS)
    named = [[_bop_name("lm", i) for i in grp] for grp in GROUP_PRESETS["linemod"]]
    assert named == LINEMOD_GROUPS_PAPER
    lm = list(range(1, 16))
    groups = make_groups(lm, "preset", preset="linemod")
    assert 3 not in sum(groups, ()) and 7 not in sum(groups, ())  # bowl and cup: in no group, never evaluated
    s = split_from_groups(groups, 1)
    assert s.test_obj_ids == (8, 9, 10, 11) and s.train_obj_ids == (1, 2, 4, 5, 6, 12, 13, 14, 15)


def test_ycbv_preset_is_the_papers_group_table():
    named = [[_bop_name("ycbv", i) for i in grp] for grp in GROUP_PRESETS["ycbv"]]
    assert named == YCBV_GROUPS_PAPER


def test_preset_alone_selects_it_as_in_the_fine_tuning_command():
    # `--set split.preset='"linemod"' --set split.test_group=0` (docs/bop.md): no split.mode needed.
    cfg = load_config("tiny", ['split.preset="linemod"', "split.test_group=0"]).split
    s = make_split(range(1, 16), cfg)
    assert s.test_obj_ids == (1, 2, 4, 5, 6) and set(s.train_obj_ids) | set(s.val_obj_ids) == set(range(8, 16))
    b = make_split(range(1, 16), cfg, bop=True)  # a BOP folder: validation on held-out images, all 8 train
    assert b.test_obj_ids == (1, 2, 4, 5, 6) and b.train_obj_ids == (8, 9, 10, 11, 12, 13, 14, 15)
    cfg = load_config("tiny", {"split": {"mode": "preset", "preset": "linemod", "test_group": 2}}).split
    assert make_split(range(1, 16), cfg).test_obj_ids == (12, 13, 14, 15)
    with pytest.raises(ConfigError, match="contradicts"):
        load_config("tiny", ['split.preset="linemod"', 'split.mode="random"'])


def test_symmetric_sets_by_name():
    assert sorted(_bop_name("lm", i) for i in paper.LINEMOD_SYMMETRIC) == ["eggbox", "glue"]  # bold in tab:lm_details
    assert sorted(_bop_name("ycbv", i) for i in paper.YCBV_SYMMETRIC) == [
        "024 bowl", "036 wood block", "051 large clamp", "052 extra large clamp", "061 foam brick"]  # PoseCNN's set


def test_paper_numbers_are_consistent_with_the_papers_means():
    # Table 2's MEAN row is the mean of its 21 per-object values (88.4 / 42.1).
    assert len(paper.YCBV_ADDS_AUC) == len(paper.YCBV_ADD_AUC) == 21
    assert sum(paper.YCBV_ADDS_AUC.values()) / 21 == pytest.approx(paper.YCBV_MEAN[0], abs=0.05)
    assert sum(paper.YCBV_ADD_AUC.values()) / 21 == pytest.approx(paper.YCBV_MEAN[1], abs=0.05)
    assert (paper.YCBV_ADDS_AUC[13], paper.YCBV_ADD_AUC[13]) == (74.7, 0.9)  # 024 bowl, the example
    # tab:lm_details per object average to Table 3's group numbers (70.0, 86.8, 93.4), and those to 83.4.
    for g, grp in enumerate(GROUP_PRESETS["linemod"]):
        mean = sum(paper.LINEMOD_ADD01D[i] for i in grp) / len(grp)
        assert mean == pytest.approx(paper.LINEMOD_GROUP_ADD01D[g], abs=0.051)
    assert sum(paper.LINEMOD_GROUP_ADD01D.values()) / 3 == pytest.approx(paper.LINEMOD_GROUP_MEAN_ADD01D, abs=0.05)
    assert paper.FINETUNE_EPOCHS == 5 and paper.PRETRAIN_EPOCHS == 2  # §4.4
    assert paper.DEFAULT_SPLITS["linemod"]["support"][0] == "train" and paper.DEFAULT_SPLITS["ycbv"]["support"] == (
        "train_real",)


def _rows_before(tex, label, n=4000):
    i = tex.index(f"\\label{{{label}}}")
    return tex[max(0, i - n):i]


def _clean(cell):
    return re.sub(r"\\textbf\{([^}]*)\}", r"\1", cell).strip()


def test_constants_match_the_latex_tables():
    tex = _latex()
    if tex is None:
        pytest.skip("the FS6D LaTeX source is not beside the repository (set FS6D_LATEX to its path)")
    # Group tables.
    for label, want in (("tab:linemod_group_info", LINEMOD_GROUPS_PAPER), ("tab:ycb_group_info", YCBV_GROUPS_PAPER)):
        block = _rows_before(tex, label, 1500)
        got = {int(m.group(1)): [c.strip() for c in m.group(2).split(",")]
               for m in re.finditer(r"^\s*(\d)\s*&\s*(.+?)\s*\\\\", block, re.M)}
        assert [got[g] for g in range(3)] == want, label
    # Table 2 (tab:ycb_result): FS6D-DPM is the last pair of columns.
    block = _rows_before(tex, "tab:ycb_result", 12000)
    seen = {}
    for line in block.splitlines():
        cells = [_clean(c) for c in line.split("\\\\")[0].split("&")]
        name = next((c for c in cells if re.match(r"^\d{3} ", c)), None)
        if name is not None:
            seen[name] = (float(cells[-2]), float(cells[-1]))
        elif any("MEAN" in c for c in cells):
            assert (float(cells[-2]), float(cells[-1])) == paper.YCBV_MEAN
    assert len(seen) == 21
    for i in range(1, 22):
        assert seen[_bop_name("ycbv", i)] == (paper.YCBV_ADDS_AUC[i], paper.YCBV_ADD_AUC[i]), i
    # Table 3 (tab:linemod_result): FS6D-DPM is the last column.
    block = _rows_before(tex, "tab:linemod_result", 1500)
    t3 = {m.group(1): float(_clean(m.group(2).split("&")[-1])) for m in
          re.finditer(r"^\s*(\d|Mean)\s*&(.+?)\\\\", block, re.M)}
    assert {int(k): v for k, v in t3.items() if k != "Mean"} == paper.LINEMOD_GROUP_ADD01D
    assert t3["Mean"] == paper.LINEMOD_GROUP_MEAN_ADD01D
    # tab:lm_details: a header row of names and a row of values (group means included).
    block = _rows_before(tex, "tab:lm_details", 1500)
    lines = [ln for ln in block.splitlines() if ln.count("&") >= 15]
    header = [_clean(c) for c in lines[-2].split("\\\\")[0].split("&")]
    values = [float(_clean(c)) for c in lines[-1].split("\\\\")[0].split("&")]
    per_obj = {h: v for h, v in zip(header, values, strict=True) if h != "mean"}
    assert {i: per_obj[_bop_name("lm", i)] for i in paper.LINEMOD_ADD01D} == paper.LINEMOD_ADD01D
    # Pretraining table (tab:linemod_cross_domain+effect_of_pretrain): "pretrained" = no fine-tuning.
    block = _rows_before(tex, "tab:linemod_cross_domain+effect_of_pretrain", 1200)
    rows = {int(m.group(1)): [float(_clean(c)) for c in m.group(2).split("&")]
            for m in re.finditer(r"^\s*(\d)\s*&(.+?)\\\\", block, re.M)}
    assert {g: r[1] for g, r in rows.items()} == paper.LINEMOD_GROUP_ADD01D_PRETRAINED_ONLY
    assert {g: r[2] for g, r in rows.items()} == paper.LINEMOD_GROUP_ADD01D
    # The words behind the protocol constants.
    assert "fine-tuned on benchmark datasets for five epochs" in tex
    assert "We select support views from the training set" in tex
    assert "all baselines and the proposed one are not equipped with iterative refinement" in tex
