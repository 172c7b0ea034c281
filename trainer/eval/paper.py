"""FS6D's experiment protocol and its own numbers, transcribed from the paper's LaTeX source.

He, Huang, Fan, Chen, Sun, "FS6D: Few-Shot 6D Pose Estimation of Novel Objects", CVPR 2022. Every constant below
cites the table (by its LaTeX label) or section it comes from; ``tests/test_trainer_paper.py`` pins them to the
paper's words (object names written out) and, when the LaTeX text is at hand, to the LaTeX itself.

What the experiments section says, and where this project implements it:

* §4.1 "Benchmark Datasets": 16 support views per object; the objects of each dataset are split into three groups,
  one is the novel (test) group, the two others are for training (``trainer.data.splits.GROUP_PRESETS``, from the
  appendix tables ``tab:linemod_group_info`` and ``tab:ycb_group_info``).
* Appendix "Support views selection": "We select support views from the training set", by farthest rotation
  sampling (``trainer.data.support``); queries come from the test images (``trainer.eval.protocol``:
  ``--support-split`` /
  ``--query-split``, defaults in ``DEFAULT_SPLITS``).
* §4.2 "Evaluation Metrics": YCB-V reports the ADD-S and ADD AUC (Table 2), LineMOD the ADD-0.1d recall (Table 3;
  the symmetric objects eggbox and glue, in bold in ``tab:lm_details``, use ADD-S).
* §4.3 "Baselines": "all baselines and the proposed one are not equipped with iterative refinement, e.g., ICP"
  (``trainer.eval.protocol``: no ICP in any compared row; ``--icp`` adds a separate "+ICP" row, as the appendix's
  ``tab:lm_gt_seg`` reports "Ours+ICP" beside "Ours").
* §4.4 "Training and Implementation": pretrained on ShapeNet6D for two epochs, "fine-tuned on benchmark datasets for
  five epochs" (``trainer fit --data <BOP folder> --init ...``, ``FINETUNE_EPOCHS``).
"""

from __future__ import annotations

__all__ = [
    "DEFAULT_SPLITS",
    "FINETUNE_EPOCHS",
    "LINEMOD_ADD01D",
    "LINEMOD_GROUP_ADD01D",
    "LINEMOD_GROUP_ADD01D_PRETRAINED_ONLY",
    "LINEMOD_GROUP_MEAN_ADD01D",
    "LINEMOD_SYMMETRIC",
    "PRETRAIN_EPOCHS",
    "PROTOCOLS",
    "YCBV_ADD_AUC",
    "YCBV_ADDS_AUC",
    "YCBV_MEAN",
    "YCBV_SYMMETRIC",
    "paper_symmetric",
    "protocol_of",
]

#: Protocol names: the BOP folder names (``lm``, ``ycbv``) they are recognised by in ``protocol_of``.
PROTOCOLS = ("linemod", "ycbv")

#: §4.4: "we pretrained all models on ShapeNet6D [...] for two epochs and fine-tuned on benchmark datasets for five
#: epochs".
FINETUNE_EPOCHS = 5
PRETRAIN_EPOCHS = 2

#: Which BOP split the support views and the queries come from, per protocol, in order of preference (the appendix
#: "Support views selection": "We select support views from the training set"; the queries are the test images).
#: BOP's LineMOD (``lm``) has ``train`` (its training images) and ``test``; YCB-V has ``train_real``, ``train_synt``,
#: ``train_pbr`` and ``test``. Only a listed split is used: a missing one is an error, never another split.
DEFAULT_SPLITS: dict[str, dict[str, tuple[str, ...]]] = {
    "linemod": {"support": ("train", "train_real"), "query": ("test",)},
    "ycbv": {"support": ("train_real",), "query": ("test",)},
}

# --------------------------------------------------------------------------------------------------- LineMOD
#: LineMOD objects evaluated with ADD-S: eggbox (BOP id 10) and glue (11), "Symmetry objects are in bold" in the
#: captions of ``tab:lm_gt_seg`` and ``tab:lm_details`` (the usual LineMOD convention, Hinterstoisser et al. 2012).
LINEMOD_SYMMETRIC: frozenset[int] = frozenset({10, 11})

#: FS6D-DPM's ADD-0.1d (%) per LineMOD object, BOP ids, from the appendix table ``tab:lm_details`` ("Detailed results
#: of our method on the LineMOD dataset"; pretrained on ShapeNet6D and fine-tuned on the two other groups).
LINEMOD_ADD01D: dict[int, float] = {
    1: 70.5,  # ape            (group 0)
    2: 82.5,  # benchvise
    4: 72.5,  # camera
    5: 46.5,  # can
    6: 78.0,  # cat
    8: 87.0,  # driller        (group 1)
    9: 60.5,  # duck
    10: 100.0,  # eggbox (symmetric)
    11: 99.5,  # glue (symmetric)
    12: 94.0,  # holepuncher   (group 2)
    13: 88.0,  # iron
    14: 94.5,  # lamp
    15: 97.0,  # phone
}

#: FS6D-DPM's ADD-0.1d (%) per LineMOD group, Table 3 (``tab:linemod_result``; = the "pretrained + finetuned" column
#: of ``tab:linemod_cross_domain+effect_of_pretrain``). ``tab:lm_details`` prints group 2's mean as 83.4, the overall
#: mean; its four per-object values average to 93.4, Table 3's number.
LINEMOD_GROUP_ADD01D: dict[int, float] = {0: 70.0, 1: 86.8, 2: 93.4}
LINEMOD_GROUP_MEAN_ADD01D = 83.4  # Table 3, "Mean" row (the mean of the three groups)

#: The "pretrained" column of ``tab:linemod_cross_domain+effect_of_pretrain``: trained on ShapeNet6D only, no
#: fine-tuning on LineMOD (mean 79.3).
LINEMOD_GROUP_ADD01D_PRETRAINED_ONLY: dict[int, float] = {0: 73.9, 1: 77.9, 2: 86.1}

# ------------------------------------------------------------------------------------------------------ YCB-V
#: YCB-V objects evaluated with ADD-S in ADD(S) metrics: PoseCNN's symmetric set (Xiang et al., RSS 2018), which the
#: AUC numbers of PoseCNN, PVN3D, FFB6D and FS6D follow: 024 bowl (BOP id 13), 036 wood block (16), 051 large clamp
#: (19), 052 extra large clamp (20), 061 foam brick (21). (BOP's ``models_info.json`` marks more objects symmetric.)
YCBV_SYMMETRIC: frozenset[int] = frozenset({13, 16, 19, 20, 21})

#: FS6D-DPM's ADD-S AUC and ADD AUC (%) per YCB-V object, BOP ids, Table 2 (``tab:ycb_result``, columns
#: "FS6D-DPM ADDS" and "ADD"; ADD is plain ADD for every object, e.g. 024 bowl 74.7 vs 0.9).
YCBV_ADDS_AUC: dict[int, float] = {
    1: 92.6, 2: 83.9, 3: 95.1, 4: 93.0, 5: 97.0, 6: 94.5, 7: 94.9,  # group 0: 002 master chef can .. 008 pudding box
    8: 98.3, 9: 87.6, 10: 94.0, 11: 91.1, 12: 89.4, 13: 74.7, 14: 86.5,  # group 1: 009 gelatin box .. 025 mug
    15: 73.0, 16: 94.7, 17: 74.2, 18: 97.4, 19: 82.7, 20: 65.7, 21: 95.7,  # group 2: 035 power drill .. 061 foam brick
}
YCBV_ADD_AUC: dict[int, float] = {
    1: 36.8, 2: 24.5, 3: 43.9, 4: 54.2, 5: 71.1, 6: 53.9, 7: 79.6,
    8: 32.1, 9: 54.9, 10: 69.1, 11: 40.4, 12: 44.1, 13: 0.9, 14: 39.2,
    15: 19.8, 16: 27.9, 17: 27.7, 18: 74.2, 19: 34.7, 20: 10.1, 21: 45.8,
}
#: Table 2's "MEAN" row for FS6D-DPM: (ADD-S AUC, ADD AUC).
YCBV_MEAN = (88.4, 42.1)


def protocol_of(root_name: str) -> str | None:
    """The paper protocol a BOP dataset folder is recognised as, from its folder name (BOP's own names): ``lm`` ->
    ``"linemod"``, ``ycbv`` -> ``"ycbv"``; anything else (``lmo``, ``tless``, our exports) -> None."""
    return {"lm": "linemod", "ycbv": "ycbv"}.get(str(root_name).lower())


def paper_symmetric(protocol: str) -> frozenset[int]:
    """The symmetric objects (BOP ids) of a protocol's ADD(S) metrics (see the constants above)."""
    if protocol == "linemod":
        return LINEMOD_SYMMETRIC
    if protocol == "ycbv":
        return YCBV_SYMMETRIC
    raise ValueError(f"no paper symmetric set for protocol {protocol!r} (protocols: {PROTOCOLS})")
