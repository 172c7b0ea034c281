"""What an evaluation writes: the BOP results CSV, the Markdown tables in the layout of the paper (with its
numbers beside ours), summary.json and the accuracy-threshold curves."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from trainer.eval.metrics import METRIC_KEYS, METRIC_LABELS, format_table
from trainer.eval.sources import (
    EvalSources,
)


def _per_image_time(predictions: list[dict[str, Any]]) -> None:
    """BOP's ``time``: the whole time spent on an image, i.e. the sum over its instances; set on every row."""
    tot: dict[tuple[int, int], float] = {}
    for p in predictions:
        key = (int(p["scene_id"]), int(p["im_id"]))
        tot[key] = tot.get(key, 0.0) + float(p["time_instance"])
    for p in predictions:
        p["time"] = tot[(int(p["scene_id"]), int(p["im_id"]))]


def write_bop_csv(path: Path, predictions: list[dict[str, Any]]) -> None:
    """BOP results format: ``scene_id,im_id,obj_id,score,R,t,time`` with R row-major (9 numbers) and t in mm,
    space-separated (bop_toolkit ``inout.save_bop_results``); one row per (image, object instance). ``scene_id`` and
    ``im_id`` are the source's own (a BOP folder's; for our shards the shard index and the frame index, the mapping
    of ``generator.formats.bop_export``'s export, docs/FORMAT.md); ``time`` is the image's whole time in seconds (every
    row of an
    image carries the same value, as BOP requires)."""
    with open(path, "w", newline="") as f:
        f.write("scene_id,im_id,obj_id,score,R,t,time\n")
        for p in predictions:
            R = " ".join(f"{v:.8f}" for v in np.asarray(p["R"]).reshape(-1))
            t = " ".join(f"{1000.0 * v:.4f}" for v in np.asarray(p["t"]).reshape(-1))
            f.write(f"{p['scene_id']},{p['im_id']},{p['obj_id']},{p['score']:.6f},{R},{t},{p['time']:.6f}\n")


# ------------------------------------------------------------------------------------------------------ outputs
def _label(oid: Any, names: dict[int, str], symmetric: bool) -> str:
    s = f"{oid} {names.get(oid, '')}".strip()
    return f"**{s}**" if symmetric else s  # symmetric objects in bold, as the paper's tables


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def _method_table_md(tables: dict[str, list[dict[str, Any]]], names: dict[int, str]) -> str:
    """Datasets without a paper layout: a row per object, the five metric columns per method."""
    methods = list(tables)
    head = ["object"] + [f"{m} {METRIC_LABELS[k]}" for m in methods for k in METRIC_KEYS]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    by_obj: dict[Any, dict[str, dict[str, Any]]] = {}
    for m, rows in tables.items():
        for r in rows:
            by_obj.setdefault(r["obj_id"], {})[m] = r
    keys = [k for k in by_obj if k != "mean"] + (["mean"] if "mean" in by_obj else [])
    for k in keys:
        sym = any(r.get("symmetric") for r in by_obj[k].values())
        cells = ["**mean**" if k == "mean" else _label(k, names, sym)]
        for m in methods:
            r = by_obj[k].get(m)
            cells += [f"{r[c]:.1f}" for c in METRIC_KEYS] if r else ["-"] * len(METRIC_KEYS)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _paper_table_md(protocol: str, tables: dict[str, list[dict[str, Any]]], names: dict[int, str],
                    method: str) -> tuple[str, dict[str, Any]]:
    """The layout of FS6D's Table 2 (YCB-V: ADD-S and ADD AUC per object) or Table 3 / ``tab:lm_details``
    (LineMOD: ADD(S)-0.1d per object and per group), a "paper" column of FS6D-DPM's own numbers beside ours.
    Returns the Markdown and the paper numbers shown (for summary.json)."""
    from trainer.data.splits import GROUP_PRESETS
    from trainer.eval import paper

    if protocol == "linemod":
        cols = ["add_s_01d"]
        per_obj = {"add_s_01d": paper.LINEMOD_ADD01D}
        groups = GROUP_PRESETS["linemod"]
    else:
        cols = ["adds_auc", "add_auc"]
        per_obj = {"adds_auc": paper.YCBV_ADDS_AUC, "add_auc": paper.YCBV_ADD_AUC}
        groups = GROUP_PRESETS["ycbv"]
    short = {"add_s_01d": "ADD(S)-0.1d", "adds_auc": "ADD-S AUC", "add_auc": "ADD AUC"}
    methods = list(tables)
    rows_of = {m: {r["obj_id"]: r for r in tables[m]} for m in methods}
    objs = sorted(o for o in rows_of[methods[0]] if o != "mean") if methods else []
    group_of = {o: g for g, grp in enumerate(groups) for o in grp}
    head = ["group", "object"]
    for m in methods:
        for c in cols:
            head.append(f"{m} {short[c]}")
            if m == method:
                head.append(f"paper {short[c]}")
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    shown: dict[str, Any] = {"objects": {}, "groups": {}}

    def cells(vals: dict[str, dict[str, float | None]], paper_vals: dict[str, float | None]) -> list[str]:
        out = []
        for m in methods:
            for c in cols:
                out.append(_f(vals[m][c]))
                if m == method:
                    out.append(_f(paper_vals[c]))
        return out

    present = sorted({group_of.get(o, -1) for o in objs})
    group_means: dict[int, tuple[dict[str, dict[str, float | None]], dict[str, float | None]]] = {}
    for g in present:
        members = [o for o in objs if group_of.get(o, -1) == g]
        for o in members:
            sym = bool(rows_of[methods[0]][o]["symmetric"])
            vals = {m: {c: (rows_of[m][o][c] if o in rows_of[m] else None) for c in cols} for m in methods}
            pv = {c: per_obj[c].get(o) for c in cols}
            shown["objects"][str(o)] = pv
            lines.append(f"| {g if g >= 0 else '-'} | {_label(o, names, sym)} | " + " | ".join(cells(vals, pv)) + " |")
        if g < 0:
            continue
        vals = {m: {c: _mean([rows_of[m][o][c] for o in members if o in rows_of[m]]) for c in cols} for m in methods}
        complete = set(members) == set(groups[g])
        if protocol == "linemod" and complete:
            pv = {"add_s_01d": paper.LINEMOD_GROUP_ADD01D[g]}  # Table 3
        else:
            pv = {c: _mean([per_obj[c][o] for o in members if o in per_obj[c]]) for c in cols}
        shown["groups"][str(g)] = {**pv, "complete": complete}
        group_means[g] = (vals, pv)
        lines.append(f"| {g} | **mean** | " + " | ".join(cells(vals, pv)) + " |")
    real = [g for g in present if g >= 0]
    if protocol == "linemod" and len(real) > 1:  # Table 3's "Mean": the mean of the groups
        vals = {m: {c: _mean([group_means[g][0][m][c] for g in real]) for c in cols} for m in methods}
        full = len(real) == 3 and all(shown["groups"][str(g)]["complete"] for g in real)
        pv = {"add_s_01d": paper.LINEMOD_GROUP_MEAN_ADD01D if full else _mean([group_means[g][1]["add_s_01d"]
                                                                              for g in real])}
        shown["mean_of_groups"] = pv
        lines.append("| all | **mean of the groups** | " + " | ".join(cells(vals, pv)) + " |")
    if protocol == "ycbv" and len(real) > 1:  # Table 2's "MEAN": over the objects
        vals = {m: {c: rows_of[m]["mean"][c] if "mean" in rows_of[m] else None for c in cols} for m in methods}
        full = set(objs) == set(paper.YCBV_ADDS_AUC)
        pv = ({"adds_auc": paper.YCBV_MEAN[0], "add_auc": paper.YCBV_MEAN[1]} if full else
              {c: _mean([per_obj[c][o] for o in objs if o in per_obj[c]]) for c in cols})
        shown["mean"] = pv
        lines.append("| all | **MEAN** | " + " | ".join(cells(vals, pv)) + " |")
    return "\n".join(lines), shown


def _mean(v: list[float]) -> float | None:
    return float(np.mean(v)) if v else None


def _paper_note(protocol: str) -> str:
    from trainer.eval import paper

    if protocol == "linemod":
        pre = " / ".join(f"{paper.LINEMOD_GROUP_ADD01D_PRETRAINED_ONLY[g]:.1f}" for g in range(3))
        return ("paper = FS6D-DPM's own ADD(S)-0.1d (%): per object from the appendix's `tab:lm_details`, per group "
                "from Table 3 (`tab:linemod_result`; pretrained on ShapeNet6D, fine-tuned on the two other groups for "
                f"5 epochs); without fine-tuning the paper has {pre} for groups 0 / 1 / 2 (`tab:linemod_cross_domain"
                "+effect_of_pretrain`). A group's paper mean over part of its objects is the mean of their values.")
    return ("paper = FS6D-DPM's own ADD-S AUC and ADD AUC (%) from Table 2 (`tab:ycb_result`); a group's paper mean is "
            "the mean of its objects' values (Table 2 gives only the overall MEAN, 88.4 / 42.1).")


def _write_outputs(out: Path, summary: dict[str, Any], records: dict[str, list[dict[str, Any]]],
                   predictions: list[dict[str, Any]], icp_predictions: list[dict[str, Any]],
                   ds: Any) -> None:
    names = {int(k): str(v.get("name", "")) for k, v in ds.objects.items()}
    tables = summary["tables"]
    sp = summary["splits"]
    protocol = summary["protocol"]
    method = summary["method"]
    paper_shown = None
    if protocol in ("linemod", "ycbv") and method in tables:
        table_md, paper_shown = _paper_table_md(protocol, tables, names, method)
    else:
        table_md = _method_table_md(tables, names)
    src = EvalSources(**sp)
    timing = ", ".join(f"{k} {v['mean']:.1f} mean / {v['median']:.1f} median" for k, v in summary["timing_ms"].items())
    sym = summary["symmetric"]
    sym_txt = ", ".join(_label(o, names, False) for o in sym["obj_ids"]) or "none"
    layout = {"linemod": "FS6D Table 3 / appendix `tab:lm_details` (LineMOD)",
              "ycbv": "FS6D Table 2 (YCB-V)"}.get(protocol or "", "per object, every metric")
    icp = [m for m in tables if m.endswith("+icp")]
    md = ["# Evaluation", "",
          f"- dataset `{summary['dataset']}`, protocol: {protocol or 'none'} (table layout: {layout})",
          f"- splits: {src.describe()}",
          f"- {summary['queries']} queries over {len(summary['objects'])} object(s) {summary['objects']}, k = "
          f"{summary['settings']['k_support']} support views per object (farthest rotation sampling)",
          "- no iterative refinement in any compared row (FS6D §4.3)" + (
              f"; {', '.join(icp)}: the same poses refined by ICP, reported apart" if icp else ""),
          f"- symmetric objects (ADD-S in the ADD(S) columns, bold): {sym_txt} ({sym['source']})",
          "- AUC of the accuracy-threshold curve up to 10 cm (%); ADD-0.1d recall (%); ADD = plain ADD for every "
          "object, ADD(S) = ADD-S for the symmetric ones", "",
          table_md, ""]
    if paper_shown is not None:
        md += [_paper_note(protocol), ""]
        summary["paper"] = paper_shown
    md += ["Timing per query (ms): " + timing]
    if summary["skipped"]:
        md += ["", "Skipped: " + "; ".join(summary["skipped"])]
    for m, rows in tables.items():
        md += ["", f"## {m}", "", format_table(rows)]
    (out / "results.md").write_text("\n".join(md) + "\n")
    (out / "results.json").write_text(json.dumps(summary, indent=1, default=float))
    brief = {k: summary[k] for k in ("dataset", "protocol", "splits", "objects", "queries", "symmetric", "skipped",
                                     "timing_ms", "support_prepare_ms_per_object", "method")}
    brief["means"] = {m: {k: r[-1][k] for k in METRIC_KEYS} for m, r in tables.items() if r}
    if paper_shown is not None:
        brief["paper"] = paper_shown
    (out / "summary.json").write_text(json.dumps(brief, indent=1, default=float))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "obj_id", "name", "n", "symmetric", *METRIC_KEYS])
        for m, rows in tables.items():
            for r in rows:
                name = names.get(r["obj_id"], "") if r["obj_id"] != "mean" else ""
                w.writerow([m, r["obj_id"], name, r["n"], r["symmetric"], *(f"{r[k]:.3f}" for k in METRIC_KEYS)])
    write_bop_csv(out / "predictions_bop.csv", predictions)
    if icp_predictions:
        write_bop_csv(out / "predictions_bop_icp.csv", icp_predictions)
    _plot_curves(out / "accuracy_threshold.png", records)


def _plot_curves(path: Path, records: dict[str, list[dict[str, Any]]], max_threshold: float = 0.1) -> None:
    """Accuracy-threshold curves (ADD-S and ADD(S)), one line per method, all queries pooled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    th = np.linspace(0, max_threshold, 201)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, key in zip(axes, ("adds", "add_s"), strict=True):
        for m, rs in records.items():
            if not rs:
                continue
            e = np.array([r["adds"] if (key == "adds" or r["symmetric"]) else r["add"] for r in rs])
            acc = (e[None, :] < th[:, None]).mean(1) * 100
            ax.plot(th * 100, acc, label=f"{m} ({len(e)})")
        ax.set_xlabel("threshold (cm)")
        ax.set_ylabel("accuracy (%)")
        ax.set_title("ADD-S" if key == "adds" else "ADD(S)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


