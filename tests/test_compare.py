"""`loop compare` end to end on a reduced protocol (slow: a few minutes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

LOOP = Path(sys.executable).parent / "loop"


def test_plan_names_and_labels():
    from loop_core.compare import Plan, latex_label, method_label

    plan = Plan([5, 10], True, 10, ["sift", "bold"], None)
    assert plan.methods() == ["loop_5", "loop_10", "loop_10_S", "sift", "bold"]
    assert Plan([10], False, 10, ["sift"], ["sift"]).methods() == ["sift"]
    assert method_label("loop_10_S") == "LOOP_10^S" and method_label("bold") == "BOLD"
    assert latex_label("loop_10_S") == r"$\mathrm{LOOP}_{10}^S$"


def test_cells_skip_finished_work(tmp_path):
    from loop_core.compare import Cells

    calls = []
    cells = Cells(tmp_path, log=lambda *_: None)
    assert cells.run("a", lambda: calls.append(1) or {"x": 1})["x"] == 1
    assert cells.run("a", lambda: calls.append(2) or {"x": 2})["x"] == 1
    assert Cells(tmp_path, rerun=["a"], log=lambda *_: None).run("a", lambda: {"x": 3})["x"] == 3
    assert calls == [1]


@pytest.mark.slow
def test_reduced_compare_end_to_end(tmp_path):
    out = tmp_path / "smoke"
    args = [str(LOOP), "compare", "experiment=smoke", f"out={out}",
            f"dataset.root={tmp_path / 'data'}", "progress=false"]
    run = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    report = out / "report"
    for name in ("table1_simple.md", "table1_simple.tex", "table1_simple.csv", "table2_hard.md",
                 "table3_map.md", "pr_steps_simple.png", "pr_parts_hard.png", "labels.md",
                 "summary.md", "results.json", "qualitative_simple_0.jpg"):
        assert (report / name).is_file(), name
    results = json.loads((report / "results.json").read_text())
    assert set(results["methods"]) == {"loop_30", "loop_30_S", "sift", "bold"}
    for method in results["methods"].values():
        for scene in ("Simple", "Hard", "Overall"):
            res = method["results"][scene]
            assert len(res["per_class"]) == 12
            assert res["mAP"] is None or 0.0 <= res["mAP"] <= 1.0
    quality = results["labels"]["quality"]
    assert quality and all(q["mean_iou"] is None or q["mean_iou"] > 0.8 for q in quality.values())
    assert results["config"]["steps"] == [30]
    # a rerun skips every finished cell
    again = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0
    assert again.stdout.count("skipped") >= 5
