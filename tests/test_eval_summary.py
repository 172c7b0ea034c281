"""``python -m trainer.eval.summary``: the means of an evaluation's per-object rows, over all or some objects."""

import json

from trainer.eval.summary import main, summary_table


def _row(oid, v, n=10):
    keys = ("adds_auc", "add_auc", "add_s_auc", "adds_auc_exact", "add_auc_exact", "add_01d", "rot_median_deg",
            "rot_over_90")
    return {"obj_id": oid, "n": n, **dict.fromkeys(keys, float(v))}


def test_means_over_all_and_a_subset(tmp_path, capsys):
    res = {"objects": [1, 2, 3], "tables": {"m": [_row(1, 10), _row(2, 20), _row(3, 60), _row("mean", 30, 30)],
                                            "b": [_row(2, 50), _row("mean", 50)]}}
    t = summary_table(res).splitlines()
    assert t[2].startswith("| m | 3 | 30 | 30.0 | 30.0 | 30.0 |")  # the mean row itself is not averaged in
    assert t[3].startswith("| b | 1 | 10 | 50.0 |")
    sub = summary_table(res, {1, 2}).splitlines()
    assert sub[2].startswith("| m | 2 | 20 | 15.0 |") and sub[3].startswith("| b | 1 | 10 | 50.0 |")
    assert len(summary_table(res, {3}).splitlines()) == 3  # b has no row for object 3
    (tmp_path / "results.json").write_text(json.dumps(res))
    assert main([str(tmp_path), "--objects", "3"]) == 0 and "| m | 1 | 10 | 60.0 |" in capsys.readouterr().out
    assert main([str(tmp_path), "--objects", "x"]) == 2
    assert main([str(tmp_path / "nope")]) == 1
