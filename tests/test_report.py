"""Tests of loop_core.report: table layout, bold cells, LaTeX structure, CSV round trip, PNG."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from loop_core import report
from loop_core.evaluation import evaluate


def img(obb=(), cls=(), score=None):
    d = {"obb": np.asarray(obb, dtype=float).reshape(-1, 5), "cls": np.asarray(cls, dtype=int)}
    if score is not None:
        d["score"] = np.asarray(score, dtype=float)
    return d


NAMES = ["clip", "glue_stick", "box_brown", "pendrive"]
TEXTURED = [False, True, False, True]


def scene_result(found: list[int], extra_fp: int = 0, shift: float = 0.0):
    """Two GTs per class (4 classes); ``found[c]`` of them detected (shifted by ``shift`` px),
    plus ``extra_fp`` false positives of class 0 far away; scores spread over (0, 1]."""
    g, gc, p, pc = [], [], [], []
    for c in range(4):
        for k in range(2):
            b = [60.0 + 120 * k, 60.0 + 100 * c, 40.0, 20.0, 0.2]
            g.append(b), gc.append(c)
            if k < found[c]:
                p.append([b[0] + shift, *b[1:]]), pc.append(c)
    for _ in range(extra_fp):
        p.append([900.0, 900.0, 40.0, 20.0, 0.0]), pc.append(0)
    scores = np.linspace(1.0, 0.3, len(p)) if p else []
    return evaluate([img(g, gc)], [img(p, pc, scores)], 4, class_names=NAMES, textured=TEXTURED,
                    symmetry=[1, 1, 2, 1])


@pytest.fixture
def results():
    return {"SIFT": scene_result([1, 2, 0, 1], extra_fp=2, shift=3.0),
            "BOLD": scene_result([2, 1, 1, 0], shift=1.0),
            "LOOP_10": scene_result([2, 2, 2, 1], shift=0.0)}


def test_layout_follows_the_paper(results):
    t = report.metrics_table(results)
    labels = [r.label for r in t.rows]
    # untextured objects, their group, textured objects, their group, global
    assert labels == ["clip", "box_brown", "Untextured", "glue_stick", "pendrive", "Textured",
                      "global"]
    assert [r.kind for r in t.rows] == ["class", "class", "group", "class", "class", "group",
                                        "group"]
    assert [b.label for b in t.blocks] == ["Precision", "Recall", "FScore", "IOU", "OIOU"]
    assert all([c.label for c in b.columns] == ["SIFT", "BOLD", "LOOP_10"] for b in t.blocks)
    # values come from the right result and row
    recall_loop = t.columns.index(next(c for c in t.columns if c.key == "recall:LOOP_10"))
    assert t.rows[labels.index("pendrive")].values[recall_loop] == pytest.approx(0.5)
    assert t.rows[labels.index("global")].values[recall_loop] == pytest.approx(
        results["LOOP_10"]["groups"]["global"]["recall"])


def test_without_textured_flags_rows_are_objects_then_global():
    r = evaluate([img([[50, 50, 20, 10, 0]], [0])], [img([[50, 50, 20, 10, 0]], [0], [0.9])], 2)
    t = report.metrics_table({"A": r, "B": r})
    assert [row.label for row in t.rows] == ["class0", "class1", "global"]
    # every class textured: no empty "Untextured" row
    r = evaluate([img([[50, 50, 20, 10, 0]], [0])], [img([[50, 50, 20, 10, 0]], [0], [0.9])], 2,
                 textured=[True, True])
    t = report.metrics_table({"A": r, "B": r})
    assert [row.label for row in t.rows] == ["class0", "class1", "Textured", "global"]


def test_bold_marks_the_best_of_each_block(results):
    t = report.metrics_table(results)
    row = next(r for r in t.rows if r.label == "box_brown")
    keys = [c.key for c in t.columns]
    bold = {k for k, b in zip(keys, row.bold) if b}
    # box_brown recall: SIFT 0, BOLD 0.5, LOOP 1 -> only LOOP bold in the recall block
    assert {k for k in bold if k.startswith("recall:")} == {"recall:LOOP_10"}
    # clip precision: SIFT 1/3 (2 FPs), BOLD 1, LOOP 1 -> a tie: both bold
    clip = next(r for r in t.rows if r.label == "clip")
    assert {k for k, b in zip(keys, clip.bold) if b and k.startswith("precision:")} == \
        {"precision:BOLD", "precision:LOOP_10"}
    md = report.to_markdown(t)
    line = next(ln for ln in md.splitlines() if ln.startswith("| box_brown "))
    cells = [c.strip() for c in line.strip("|").split("|")]
    recall_cells = cells[1 + keys.index("recall:SIFT"): 1 + keys.index("recall:LOOP_10") + 1]
    assert recall_cells == ["0.00", "0.50", "**1.00**"]
    tex = report.to_latex(t)
    tex_line = next(ln for ln in tex.splitlines() if ln.startswith("box\\_brown"))
    tex_cells = [c.strip().rstrip("\\").strip() for c in tex_line.split("&")]
    assert tex_cells[1 + keys.index("recall:LOOP_10")] == r"\textbf{1.00}"
    assert tex_cells[1 + keys.index("recall:BOLD")] == "0.50"


def test_single_method_has_no_bold(results):
    t = report.metrics_table({"LOOP_10": results["LOOP_10"]})
    assert not any(any(r.bold) for r in t.rows)
    assert "**" not in report.to_markdown(t)


def test_latex_structure(results):
    t = report.metrics_table(results, method_labels={"LOOP_10": r"$\mathrm{LOOP}_{10}$"})
    tex = report.to_latex(t, caption="Simple scene", label="tab:simple")
    assert tex.count("{") == tex.count("}")
    depth = 0
    for ch in tex:
        depth += (ch == "{") - (ch == "}")
        assert depth >= 0
    for a, b in [(r"\begin{table*}", r"\end{table*}"), (r"\begin{tabular}", r"\end{tabular}")]:
        assert tex.count(a) == tex.count(b) == 1
    spec = re.search(r"\\begin\{tabular\}\{([^}]*)\}", tex).group(1).replace(" ", "")
    ncols = 1 + 5 * 3
    assert spec == "l" + "ccc" * 5 and len(spec) == ncols
    assert r"\toprule" in tex and r"\bottomrule" in tex and r"\midrule" in tex
    assert r"\cmidrule(lr){2-4}" in tex and r"\cmidrule(lr){14-16}" in tex
    body = tex.split(r"\midrule", 1)[1].split(r"\bottomrule")[0]
    rows = [ln for ln in body.splitlines() if ln.strip().endswith(r"\\")]
    assert len(rows) == 7
    assert all(ln.count("&") == ncols - 1 for ln in rows)
    header = [ln for ln in tex.splitlines() if ln.startswith("Method &")][0]
    assert header.count("&") == ncols - 1 and r"$\mathrm{LOOP}_{10}$" in header
    assert r"\multicolumn{3}{c}{Precision}" in tex
    assert "glue\\_stick" in tex and "glue_stick" not in tex.replace("glue\\_stick", "")
    assert r"\caption{Simple scene}" in tex and r"\label{tab:simple}" in tex
    bare = report.to_latex(t)
    assert bare.startswith(r"\begin{tabular}") and r"\caption" not in bare


def test_csv_round_trip(results):
    t = report.metrics_table(results, metrics=report.DEFAULT_METRICS + ("ap", "oiou_raw"))
    text = report.to_csv(t)
    back = report.read_csv(text)
    assert list(back) == [r.label for r in t.rows]
    for row in t.rows:
        for col, v in zip(t.columns, row.values):
            assert back[row.label][col.key] == v  # exact: full precision
    assert back["global"]["ap:LOOP_10"] == results["LOOP_10"]["mAP"]
    with pytest.raises(ValueError, match="row,kind"):
        report.read_csv("a,b\n1,2\n")


def test_csv_keeps_undefined_values_empty():
    # class 1 has neither GT nor predictions: undefined everywhere
    r = evaluate([img([[50, 50, 20, 10, 0]], [0])], [img([[50, 50, 20, 10, 0]], [0], [0.9])], 2)
    text = report.to_csv(report.metrics_table({"A": r, "B": r}))
    assert report.read_csv(text)["class1"]["precision:A"] is None
    assert "-" in report.to_markdown(report.metrics_table({"A": r, "B": r}))


def test_map_table_best_per_column(results):
    maps = {"LOOP_5": {"Simple": 0.96, "Hard": 0.96, "Overall": 0.96},
            "LOOP_10": {"Simple": results["LOOP_10"], "Hard": 0.98, "Overall": 0.99},
            "LOOP_45": {"Simple": 0.69, "Hard": None, "Overall": 0.69}}
    t = report.map_table(maps, model_labels={"LOOP_10": r"$\mathrm{LOOP}_{10}$"})
    assert [r.label for r in t.rows] == list(maps)
    simple_best = max(0.96, results["LOOP_10"]["mAP"], 0.69)
    assert [r.bold[0] for r in t.rows] == [v == simple_best for v in
                                          (0.96, results["LOOP_10"]["mAP"], 0.69)]
    assert [r.bold[1] for r in t.rows] == [False, True, False]
    md = report.to_markdown(t)
    assert md.splitlines()[0] == "| Model | Simple | Hard | Overall |"
    assert "| LOOP_45 | 0.69 | - | 0.69 |" in md
    tex = report.to_latex(t)
    assert r"$\mathrm{LOOP}_{10}$ & " in tex and r"\textbf{0.99}" in tex
    assert all(ln.count("&") == 3 for ln in tex.splitlines() if ln.endswith(r"\\"))
    back = report.read_csv(report.to_csv(t))
    assert back["LOOP_45"] == {"Simple": 0.69, "Hard": None, "Overall": 0.69}


def test_mismatched_class_tables_are_refused(results):
    other = evaluate([], [], 4, class_names=["a", "b", "c", "d"])
    with pytest.raises(ValueError, match="same class table"):
        report.metrics_table({"LOOP_10": results["LOOP_10"], "X": other})
    with pytest.raises(ValueError, match="unknown metric"):
        report.metrics_table(results, metrics=("precision", "mAP"))
    with pytest.raises(ValueError, match="non-empty"):
        report.metrics_table({})


def test_png_figures_written(results, tmp_path):
    fig = report.pr_figure_methods(results, title="Simple")
    png = report.figure_png(fig)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    path = report.write_figure(tmp_path / "pr.png", report.pr_figure_parts(results["LOOP_10"]))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000
    with pytest.raises(ValueError, match="group"):
        report.pr_figure_methods(results, group="Hard")
    grid = report.pr_figure_paper({"Simple": results, "Hard": results}, model="LOOP_10")
    assert len(grid.axes) == 4
    assert [ax.get_title() for ax in grid.axes] == ["(a) Simple", "(c) Simple: LOOP_10",
                                                    "(b) Hard", "(d) Hard: LOOP_10"]
    assert len(grid.axes[1].get_lines()) == 4  # one curve per part
    assert len(grid.axes[0].get_lines()) == 3  # one curve per method
    assert report.figure_png(grid)[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no result for model"):
        report.pr_figure_paper({"Simple": results}, model="YOLO")


def test_write_report_and_json(results, tmp_path):
    paths = report.write_report(tmp_path / "out", results, name="simple", caption="Simple scene")
    assert {"markdown", "latex", "csv", "json", "pr", "pr_SIFT", "pr_LOOP_10"} <= set(paths)
    for p in paths.values():
        assert p.exists() and p.stat().st_size > 0
    assert json.loads(paths["json"].read_text()) == json.loads(json.dumps(results))
    assert not list((tmp_path / "out").glob(".*.tmp"))  # atomic writes leave no temp files
    assert r"\label{tab:simple}" in paths["latex"].read_text()
    with pytest.raises(ValueError, match="NaN"):
        report.write_json(tmp_path / "bad.json", {"x": float("nan")})
    assert not (tmp_path / "bad.json").exists()
    report.write_json(tmp_path / "np.json", {"x": np.float32(0.5), "y": np.arange(3)})
    assert json.loads((tmp_path / "np.json").read_text()) == {"x": 0.5, "y": [0, 1, 2]}
