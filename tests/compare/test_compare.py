"""loop_core.compare and `loop compare`: the plan, the cells, links and recorded paths refused,
one evaluation loop with `loop eval`, and end to end on a reduced protocol (slow: a few minutes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

LOOP = Path(sys.executable).parent / "loop"


def test_plan_names_and_labels():
    from loop_core.compare import Plan, latex_label, method_label

    plan = Plan([5, 10], True, 10, ["sift", "bold"], None)
    assert plan.methods() == ["loop_5", "loop_10", "loop_10_S", "sift", "bold"]
    assert Plan([10], False, 10, ["sift"], ["sift"]).methods() == ["sift"]
    assert method_label("loop_10_S") == "LOOP_10^S" and method_label("bold") == "BOLD"
    assert latex_label("loop_10_S") == r"$\mathrm{LOOP}_{10}^S$"


def test_cells_ignore_inputs_that_do_not_change_the_result(tmp_path):
    """A fixed amount of work's safety cap: raising it keeps a finished or a started cell;
    any other change still makes the cell stale."""
    from loop_core.cells import Cells, StaleCell

    quiet = lambda *_: None  # noqa: E731
    ignore = ("train.time_budget_min",)
    first = {"train": {"epochs": 2, "time_budget_min": 60}}
    raised = {"train": {"epochs": 2, "time_budget_min": 180}}
    cells = Cells(tmp_path / "a", log=quiet)
    assert cells.run("m", lambda: {"x": 1}, first, kind="train", ignore=ignore)["x"] == 1
    assert cells.run("m", lambda: pytest.fail("recomputed"), raised, kind="train",
                     ignore=ignore)["x"] == 1
    with pytest.raises(StaleCell, match="time_budget_min"):
        cells.run("m", lambda: {"x": 2}, raised, kind="train")
    with pytest.raises(StaleCell, match="epochs"):
        cells.run("m", lambda: {"x": 2}, {"train": {"epochs": 3, "time_budget_min": 180}},
                  kind="train", ignore=ignore)
    # a started cell (killed, or stopped by its cap) is continued, its outputs kept
    started = Cells(tmp_path / "b", log=quiet)
    output = tmp_path / "b" / "model"
    output.mkdir(parents=True)
    (output / "last.ckpt").write_text("epoch 1")

    def stopped():
        raise SystemExit("capped")

    with pytest.raises(SystemExit, match="capped"):
        started.run("m", stopped, first, kind="train", outputs=[output], ignore=ignore)
    assert started.run("m", lambda: {"resumed": (output / "last.ckpt").read_text()}, raised,
                       kind="train", outputs=[output], ignore=ignore)["resumed"] == "epoch 1"


def test_cells_skip_finished_work(tmp_path):
    from loop_core.cells import Cells

    calls = []
    cells = Cells(tmp_path, log=lambda *_: None)
    assert cells.run("a", lambda: calls.append(1) or {"x": 1})["x"] == 1
    assert cells.run("a", lambda: calls.append(2) or {"x": 2})["x"] == 1
    assert Cells(tmp_path, rerun=["a"], log=lambda *_: None).run("a", lambda: {"x": 3})["x"] == 3
    assert calls == [1]


def test_cells_resume_after_the_run_folder_moved(tmp_path):
    """A cell records the files it wrote relative to ``out``: a moved run folder resumes (it
    used to hold absolute paths, and the report of a moved folder failed on a missing file)."""
    import shutil

    from loop_core.cells import Cells

    def evaluate(out):
        (out / "methods").mkdir(parents=True, exist_ok=True)
        (out / "methods" / "results.json").write_text('{"mAP": 0.5}')
        return {"results": str((out / "methods" / "results.json").resolve()),
                "relative": str(out / "methods"), "elsewhere": str(tmp_path), "name": "loop_10"}

    first = tmp_path / "first"
    mark = Cells(first, log=_quiet).run("eval", lambda: evaluate(first), {"a": 1})
    assert Path(mark["results"]).read_text() == '{"mAP": 0.5}'
    recorded = json.loads((first / "cells" / "eval.json").read_text())
    assert recorded["results"] == "methods/results.json" and recorded["relative"] == "methods"
    assert recorded["elsewhere"] == str(tmp_path) and recorded["name"] == "loop_10"
    moved = tmp_path / "moved"
    shutil.move(first, moved)
    again = Cells(moved, log=_quiet).run("eval", lambda: pytest.fail("recomputed"), {"a": 1})
    assert again["results"] == str(moved / "methods" / "results.json")
    assert Path(again["results"]).read_text() == '{"mAP": 0.5}'
    assert again["relative"] == str(moved / "methods") and again["name"] == "loop_10"


@pytest.mark.slow
def test_reduced_compare_end_to_end(tmp_path):
    out = tmp_path / "smoke"
    args = [str(LOOP), "compare", "experiment=smoke", f"out={out}",
            f"dataset.root={tmp_path / 'data'}", "progress=false"]
    run = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    # on this 2-core machine the baselines are evaluated beside the LOOP models (baselines_beside)
    assert "in a second process beside the LOOP models' evaluation" in run.stdout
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


# -- cells that know what they were computed from (issue 21) ---------------------------------

def _quiet(*_):
    pass


def test_baselines_beside_is_on_with_a_second_core_and_checked(monkeypatch):
    from omegaconf import OmegaConf

    from loop_core.compare import _beside
    from loop_core.errors import ConfigError

    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert not _beside(OmegaConf.create({"baselines_beside": "auto"}))
    assert _beside(OmegaConf.create({"baselines_beside": True}))
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert _beside(OmegaConf.create({"baselines_beside": "auto"}))
    assert not _beside(OmegaConf.create({"baselines_beside": False}))
    with pytest.raises(ConfigError, match="baselines_beside='yes'"):
        _beside(OmegaConf.create({"baselines_beside": "yes"}))


def test_a_cell_is_reused_only_with_the_same_inputs(tmp_path):
    from loop_core.cells import Cells, StaleCell

    calls = []
    cells = Cells(tmp_path, log=_quiet)
    first = cells.run("loop_10", lambda: calls.append(1) or {"x": 1}, {"detector": {"name": "a"}},
                      kind="train")
    assert cells.run("loop_10", lambda: calls.append(2) or {"x": 2}, {"detector": {"name": "a"}},
                     kind="train")["id"] == first["id"]
    (tmp_path / "methods").mkdir()
    (tmp_path / "methods" / "best.ckpt").write_text("old model")
    with pytest.raises(StaleCell) as err:
        cells.run("loop_10", lambda: calls.append(3) or {"x": 3}, {"detector": {"name": "b"}},
                  kind="train", outputs=[tmp_path / "methods"])
    message = str(err.value)
    assert 'detector.name: "a" -> "b"' in message
    assert "out=" in message and "rerun=[loop_10]" in message and "on_change=recompute" in message
    assert (tmp_path / "methods" / "best.ckpt").is_file()  # nothing removed when stopping
    assert calls == [1]
    again = Cells(tmp_path, log=_quiet, on_change="recompute").run(
        "loop_10", lambda: calls.append(4) or {"x": 4}, {"detector": {"name": "b"}}, kind="train",
        outputs=[tmp_path / "methods"])
    assert again["x"] == 4 and again["id"] != first["id"] and calls == [1, 4]
    assert not (tmp_path / "methods").exists()  # the old model's outputs went with it


def test_auto_recomputes_evaluations_and_stops_for_costly_cells(tmp_path):
    from loop_core.cells import Cells, StaleCell

    cells = Cells(tmp_path, log=_quiet)  # on_change=auto
    cells.run("eval_loop_10", lambda: {"x": 1}, {"wrapper": {"nms": "per_base_class"}})
    assert cells.run("eval_loop_10", lambda: {"x": 2}, {"wrapper": {"nms": "per_base_class",
                                                                    "pose": {"iters": 2}}})["x"] == 2
    for kind in ("labels", "train", "stitched"):
        cells.run(kind, lambda: {"x": 1}, {"seed": 0}, kind=kind)
        with pytest.raises(StaleCell):
            cells.run(kind, lambda: {"x": 2}, {"seed": 1}, kind=kind)
    with pytest.raises(StaleCell):
        Cells(tmp_path, log=_quiet, on_change="stop").run("eval_loop_10", lambda: {}, {"other": 1})
    with pytest.raises(SystemExit):
        Cells(tmp_path, on_change="sometimes")


def test_new_option_counts_as_a_change_and_marks_without_inputs_are_not_trusted(tmp_path):
    from loop_core.cells import Cells, StaleCell, differences

    assert differences({"wrapper": {"nms": "x"}}, {"wrapper": {"nms": "x", "pose": {"on": True}}}) \
        == ["wrapper.pose.on: (absent) -> true"]
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / "loop_10.json").write_text(  # an older mark: an absolute path
        json.dumps({"checkpoint": str(tmp_path / "methods" / "loop_10" / "best.ckpt")}))
    with pytest.raises(StaleCell, match="recorded before cells kept their inputs"):
        Cells(tmp_path, log=_quiet).run("loop_10", lambda: {}, {"seed": 0}, kind="train")


def test_consumers_follow_a_recomputed_upstream_cell_whatever_the_policy(tmp_path):
    from loop_core.cells import Cells

    cells = Cells(tmp_path, log=_quiet, on_change="stop")
    up = cells.run("labels", lambda: {}, {"seed": 0}, kind="labels")
    cells.run("loop_10", lambda: {"x": 1}, {"upstream": {"labels": up["id"]}, "seed": 0}, kind="train")
    up2 = Cells(tmp_path, rerun=["labels"], log=_quiet).run("labels", lambda: {}, {"seed": 0},
                                                            kind="labels")
    assert up2["id"] != up["id"]
    assert cells.run("loop_10", lambda: {"x": 2}, {"upstream": {"labels": up2["id"]}, "seed": 0},
                     kind="train")["x"] == 2


def test_an_interrupted_cell_resumes_only_with_its_inputs(tmp_path):
    from loop_core.cells import Cells, StaleCell

    def killed():
        raise KeyboardInterrupt

    cells = Cells(tmp_path, log=_quiet)
    with pytest.raises(KeyboardInterrupt):
        cells.run("loop_10", killed, {"seed": 0}, kind="train")
    assert (tmp_path / "cells" / "loop_10.started.json").is_file()
    with pytest.raises(StaleCell, match="was started from other inputs"):
        cells.run("loop_10", lambda: {}, {"seed": 1}, kind="train")
    assert cells.run("loop_10", lambda: {"x": 1}, {"seed": 0}, kind="train")["x"] == 1
    assert not (tmp_path / "cells" / "loop_10.started.json").exists()


def test_dataset_fingerprint_follows_labels_and_image_bytes(tmp_path):
    import numpy as np

    from loop_core.cells import dataset_fingerprint
    from loop_core.data.model import ClassInfo, Dataset, Frame, Scene

    root = tmp_path / "ds"
    for scene in ("a", "b"):
        (root / "scenes" / scene / "images").mkdir(parents=True)
        (root / "scenes" / scene / "images" / "000000.jpg").write_bytes(b"pixels " + scene.encode())
    frames = {s: [Frame(f"scenes/{s}/images/000000.jpg", 64, 48, np.array([[10, 10, 8, 4, 0.5]]),
                        np.array([0]))] for s in ("a", "b")}
    ds = Dataset([ClassInfo("glue", 2.0)], [Scene(s, f, {"split": "train"}) for s, f in frames.items()],
                 root, "t")
    base = dataset_fingerprint(ds)
    assert dataset_fingerprint(ds) == base and set(base["scenes"]) == {"a", "b"}
    (root / "scenes" / "a" / "images" / "000000.jpg").write_bytes(b"pixels A")
    changed = dataset_fingerprint(ds)
    assert changed["scenes"]["a"] != base["scenes"]["a"] and changed["scenes"]["b"] == base["scenes"]["b"]
    ds.scene("b").frames[0].obb[0, 4] = 0.6
    assert dataset_fingerprint(ds)["scenes"]["b"] != base["scenes"]["b"]


def _compare_cfg(*overrides):
    from loop_core.config import compose

    return compose("compare", list(overrides))


def test_training_cells_ignore_inference_options_and_evaluations_do_not():
    from omegaconf import open_dict

    from loop_core.compare import eval_inputs, train_inputs

    def train(c):
        return train_inputs(c, c.detector, 10, {})

    def ev(c):
        return eval_inputs(c, {}, wrapper=dict(c.wrapper))

    cfg = _compare_cfg()
    inference = _compare_cfg("wrapper.nms=per_expanded_class", "wrapper.pose.min_ncc=0.5",
                             "wrapper.pose.on_fail=drop", "train.num_workers=3", "label.workers=2")
    with open_dict(inference):
        inference.wrapper.new_inference_option = 3  # an option added later to the wrapper
        inference.wrapper.pose.new_fit_option = True
    assert train(cfg) == train(inference)
    assert ev(cfg) != ev(inference)
    assert train(cfg)["wrapper"] == {"pose": {"enabled": True, "learn": dict(cfg.wrapper.pose.learn)},
                                     "views": ["rot90", "rot180", "rot270"], "view_iou": 0.4}
    # the views are the training's too: its views check decides them for the checkpoint
    for override in ("detector=ssdlite", "train.lr=0.01", "seed=1", "codec.use_symmetry=false",
                     "train=smoke", "wrapper.pose.enabled=false", "wrapper.pose.learn.max_len=32",
                     "wrapper.views=[rot180]", "wrapper.view_iou=0.5"):
        other = _compare_cfg(override)
        assert train(other) != train(cfg), override
    assert train_inputs(cfg, cfg.detector, 20, {}) != train(cfg)
    assert train(cfg)["plugin"].startswith("loop-yolov3")


def test_detectors_compose_each_preset_with_the_runs_other_overrides():
    from loop_core.compare import detector_choices

    cfg = _compare_cfg("detectors=[yolov3_tiny,ssdlite]")
    choices = detector_choices(cfg)
    assert [n for n, _ in choices] == ["yolov3_tiny", "ssdlite"]
    assert choices[0][1].name == "yolov3" and choices[1][1].variant == "ssdlite320_mobilenet_v3_large"
    assert detector_choices(_compare_cfg())[0][0] is None
    with pytest.raises(SystemExit, match="twice"):
        detector_choices(_compare_cfg("detectors=[ssdlite,ssdlite]"))


def test_cross_detector_report_has_a_column_per_model(tmp_path):
    from loop_core.compare import Plan
    from loop_core.compare.report import main_loop_methods, models_rows, models_table, summary_table

    def result(m):
        group = {k: m for k in ("precision", "recall", "fscore", "iou", "oiou")}
        return {"mAP": m, "groups": {"global": group, "Textured": group, "Untextured": group}}

    plan = Plan([10, 20], False, 10, ["sift"], None, ["yolov3_tiny", "ssdlite"])
    maps = {"loop_10@yolov3_tiny": 0.5, "loop_20@yolov3_tiny": 0.6, "loop_10@ssdlite": 0.3,
            "loop_20@ssdlite": 0.7, "sift": 0.4}
    assert list(maps) == plan.methods()
    results = {m: {s: result(v) for s in ("Simple", "Hard", "Overall")} for m, v in maps.items()}
    for m in results:
        results[m]["Overall"]["pose"] = {"global": {"median_centre_px": 1.5, "median_heading_deg": 2.0,
                                                    "flip_rate": 0.25}}
    evals = {m: {"seconds_per_frame": 0.05,
                 **({"train": {"train_minutes": 3.0, "epochs": 4}, "detector": m.split("@")[1]}
                    if "@" in m else {})} for m in maps}
    assert main_loop_methods(results) == ["loop_10@yolov3_tiny", "loop_10@ssdlite"]
    rows = models_rows(results, evals)
    table = models_table(rows)
    assert "| LOOP_20 ssdlite | ssdlite | 20 | 0.70 |" in table
    assert "| SIFT | sift | - |" in table and "| 1.5 | 2.0 | 0.25 | 50 | 20.0 | 3.0 | 4 |" in table
    summary = summary_table(results, ["sift", "loop_10@yolov3_tiny", "loop_10@ssdlite"], "Simple")
    assert "| SIFT | LOOP_10 yolov3_tiny | LOOP_10 ssdlite |" in summary


def test_rerun_of_a_cell_that_does_not_exist_is_refused():
    from loop_core.compare import run

    with pytest.raises(SystemExit, match=r"rerun=\['loop_7'\]: no such cell.*loop_30"):
        run(_compare_cfg("experiment=smoke", "rerun=[loop_7]"), log=_quiet)


def test_a_model_trained_before_an_option_existed_is_not_taken_for_a_new_one(tmp_path):
    from loop_core.cells import Cells, StaleCell
    from loop_core.compare import train_inputs

    cfg = _compare_cfg()
    new = train_inputs(cfg, cfg.detector, 10, {})
    before_pose = {k: v for k, v in new.items() if k != "wrapper"}  # a model without templates
    cells = Cells(tmp_path, log=_quiet)
    cells.run("loop_10", lambda: {}, before_pose, kind="train")
    with pytest.raises(StaleCell, match="wrapper.pose.enabled: \\(absent\\) -> true"):
        cells.run("loop_10", lambda: {}, new, kind="train")


# -- hostile run folders (issue 38) ------------------------------------------------------------

def _elsewhere(tmp_path):
    """A folder outside the run folder holding files a link inside it could expose."""
    other = tmp_path / "elsewhere"
    (other / "loop_30").mkdir(parents=True)
    for name in ("best.ckpt", "results.json", "predictions_Simple.json"):
        (other / "loop_30" / name).write_text("not LOOP's")
    return other


def _untouched(other):
    assert sorted(p.name for p in (other / "loop_30").iterdir()) == [
        "best.ckpt", "predictions_Simple.json", "results.json"]
    assert all((other / "loop_30" / n).read_text() == "not LOOP's"
               for n in ("best.ckpt", "results.json", "predictions_Simple.json"))


@pytest.mark.parametrize("link", ["methods", "methods/loop_30", "cells"])
def test_reruns_never_delete_or_write_through_a_link_inside_out(tmp_path, link):
    """``methods/``, ``methods/loop_30`` or ``cells/`` a symbolic link to another folder: a
    rerun of the model or of its evaluation is refused with one line naming the link and the
    fix, and the link's target keeps every file (it used to lose them, and get checkpoints)."""
    from loop_core.cells import Cells
    from loop_core.errors import PathError

    out, other = tmp_path / "run", _elsewhere(tmp_path)
    out.mkdir()
    target = {"methods": other, "methods/loop_30": other / "loop_30", "cells": other}[link]
    (out / link).parent.mkdir(parents=True, exist_ok=True)
    (out / link).symlink_to(target, target_is_directory=True)
    mdir = out / "methods" / "loop_30"

    def train():
        (mdir / "best.ckpt").write_text("new model")
        return {"checkpoint": str(mdir / "best.ckpt")}

    for name, outputs in (("loop_30", [mdir]), ("eval_loop_30", [mdir / "results.json",
                                                                 mdir / "predictions_Simple.json"])):
        cells = Cells(out, rerun=[name], log=_quiet)
        with pytest.raises(PathError) as err:
            cells.run(name, train, {"seed": 0}, kind="train", outputs=outputs)
        message = str(err.value)
        assert "\n" not in message and str(out / link) in message
        assert "symbolic link" in message and f"rm {out / link}" in message and "out=" in message
        _untouched(other)
    assert not list(other.glob("*.json")) and not (other / "loop_30.json").exists()


def test_compare_refuses_a_linked_folder_before_touching_anything(tmp_path):
    from loop_core.compare import run
    from loop_core.errors import PathError

    out, other = tmp_path / "run", _elsewhere(tmp_path)
    out.mkdir()
    (out / "report").symlink_to(other, target_is_directory=True)
    cfg = _compare_cfg(f"out={out}", f"dataset.root={tmp_path / 'no_data'}")
    with pytest.raises(PathError, match="report is a symbolic link"):
        run(cfg, log=_quiet)
    _untouched(other)
    assert sorted(p.name for p in out.iterdir()) == ["report"]


def test_compare_refuses_a_linked_file_and_allows_its_own_scene_links(tmp_path):
    """A file link (another run's ``results.json``) would be read into the report: refused;
    ``videos/<scene>``, the links ``loop compare`` makes to the scenes' images, are not."""
    from loop_core.cells import refuse_links_inside
    from loop_core.errors import PathError

    out, other = tmp_path / "run", _elsewhere(tmp_path)
    (out / "videos").mkdir(parents=True)
    (out / "videos" / "scene_0").symlink_to(other, target_is_directory=True)
    refuse_links_inside(out, allowed=["videos"])
    (out / "methods" / "loop_30").mkdir(parents=True)
    (out / "methods" / "loop_30" / "results.json").symlink_to(other / "loop_30" / "results.json")
    with pytest.raises(PathError, match="loop_30/results.json is a symbolic link"):
        refuse_links_inside(out, allowed=["videos"])


@pytest.mark.parametrize("recorded", [
    {"checkpoint": "OTHER/best.ckpt", "paths": ["checkpoint"]},  # absolute
    {"checkpoint": "../elsewhere/loop_30/best.ckpt", "paths": ["checkpoint"]},
    {"checkpoint": "methods/../../elsewhere/loop_30/best.ckpt", "paths": ["checkpoint"]},
    {"results": "OTHER/results.json"},  # absolute, not listed: an older cell outside out
    {"checkpoint": "methods/loop_30/best.ckpt", "paths": "checkpoint"},
    {"checkpoint": 3, "paths": ["checkpoint"]},
])
def test_a_recorded_path_outside_out_is_refused_not_followed(tmp_path, recorded):
    """A cell's record names files it wrote inside ``out``: one absolute or climbing out with
    ``..`` is refused with the cell's file and the fix (it used to be followed: another run's
    results went into the report, a LOOP_10 checkpoint was reported as LOOP_30)."""
    from loop_core.cells import Cells
    from loop_core.errors import PathError

    out, other = tmp_path / "run", _elsewhere(tmp_path)
    (out / "cells").mkdir(parents=True)
    recorded = {k: v.replace("OTHER", str(other / "loop_30")) if isinstance(v, str) else v
                for k, v in recorded.items()}
    cell = out / "cells" / "loop_30.json"
    cell.write_text(json.dumps({**recorded, "inputs": {"seed": 0}, "id": "x"}))
    cells = Cells(out, log=_quiet)
    with pytest.raises(PathError) as err:
        cells.run("loop_30", lambda: pytest.fail("recomputed"), {"seed": 0}, kind="train")
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{cell}: ")
    assert "rerun=[loop_30]" in message
    with pytest.raises(PathError):
        cells.id("loop_30")
    # the fix the message names: the cell is computed again, its record replaced
    again = Cells(out, rerun=["loop_30"], log=_quiet).run("loop_30", lambda: {"x": 1}, {"seed": 0},
                                                          kind="train")
    assert again["x"] == 1 and "checkpoint" not in again
    _untouched(other)


@pytest.mark.parametrize("content,why", [
    ('{"inputs": {"seed": 0}, "id": "x", "checkpoint": "meth', "truncated JSON"),
    ("", "truncated JSON"),
    ('{"inputs": {"seed": 0}, id: 1}', "not JSON"),
    ('["inputs", "id"]', "a JSON list, not the object"),
    ("null", "a JSON NoneType"),
    (b'{"id": "\xff\xfe"}', "not UTF-8"),
])
@pytest.mark.parametrize("which", ["finished", "started"])
def test_a_truncated_or_mistyped_cell_record_names_its_file_and_the_fix(tmp_path, content, why,
                                                                        which):
    """A cell's record (finished, or its ``.started.json``) cut short by a full disk or edited
    by hand is one ``RecordError`` naming the file and the fix (it was a ``JSONDecodeError``
    or an ``AttributeError`` traceback); ``rerun=`` does not read it and replaces it."""
    from loop_core.cells import Cells
    from loop_core.errors import RecordError, UserError

    out = tmp_path / "run"
    (out / "cells").mkdir(parents=True)
    cells = Cells(out, log=_quiet)
    cell = cells.path("loop_30") if which == "finished" else cells.started_path("loop_30")
    cell.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(RecordError) as err:
        cells.run("loop_30", lambda: pytest.fail("computed"), {"seed": 0}, kind="train")
    message = str(err.value)
    assert isinstance(err.value, UserError) and "\n" not in message
    assert message.startswith(f"{cell}: {why}") and "rerun=[loop_30]" in message
    again = Cells(out, rerun=["loop_30"], log=_quiet).run("loop_30", lambda: {"x": 1},
                                                          {"seed": 0}, kind="train")
    assert again["x"] == 1 and Cells(out, log=_quiet).load("loop_30")["x"] == 1


def test_recorded_paths_inside_out_still_load(tmp_path):
    """Relative paths (today's cells) and absolute ones inside ``out`` (older cells) load."""
    from loop_core.cells import Cells

    out = tmp_path / "run"
    (out / "cells").mkdir(parents=True)
    (out / "cells" / "a.json").write_text(json.dumps(
        {"checkpoint": "methods/a/best.ckpt", "paths": ["checkpoint"], "id": "1"}))
    (out / "cells" / "b.json").write_text(json.dumps(
        {"checkpoint": str(out / "methods" / "b" / "best.ckpt"), "results": {"mAP": 1}, "id": "2"}))
    cells = Cells(out, log=_quiet)
    assert cells.load("a")["checkpoint"] == str(out / "methods" / "a" / "best.ckpt")
    assert cells.load("b")["checkpoint"] == str(out / "methods" / "b" / "best.ckpt")


def test_qualitative_images_come_only_from_inside_the_dataset(tmp_path):
    """A predictions file naming an image by an absolute path or one climbing out with ``..``
    is refused with the file's name (its image used to be copied into the report)."""
    from types import SimpleNamespace

    import cv2
    import numpy as np

    from loop_core.compare.report import qualitative
    from loop_core.errors import PathError

    root, report = tmp_path / "data", tmp_path / "report"
    (root / "scenes").mkdir(parents=True)
    report.mkdir()
    secret = tmp_path / "secret.png"
    cv2.imwrite(str(secret), np.full((8, 8, 3), 255, np.uint8))
    cv2.imwrite(str(root / "scenes" / "0.png"), np.zeros((8, 8, 3), np.uint8))
    dataset = SimpleNamespace(root=root, class_names=["a"])
    row = {"score": [0.9], "obb": [4, 4, 2, 2, 0], "cls": [0]}
    predictions = tmp_path / "predictions_Simple.json"
    predictions.write_text(json.dumps([{**row, "image": "scenes/0.png"}]))
    assert qualitative(dataset, predictions, report, "Simple", 1) == ["qualitative_simple_0.jpg"]
    for image in (str(secret), "../secret.png", "scenes/../../secret.png"):
        predictions.write_text(json.dumps([{**row, "image": image}]))
        with pytest.raises(PathError, match=f"^{predictions}: image .*not inside the dataset"):
            qualitative(dataset, predictions, tmp_path / "report2", "Simple", 1)
    assert not (tmp_path / "report2").exists()


def test_gather_reads_each_method_from_the_gathered_folder_as_it_is_now(tmp_path, monkeypatch):
    """A gathered run moved after its comparison: its methods' folders are found where it is
    now (the recorded ``dir`` pointed at the old place, and its qualitative images were lost)."""
    from types import SimpleNamespace

    import loop_core.cells
    import loop_core.compare as compare
    import loop_core.compare.report

    cfg = _compare_cfg(f"out={tmp_path / 'gathered'}")
    reference = compare.eval_inputs(cfg, {})
    moved = tmp_path / "moved"
    (moved / "report").mkdir(parents=True)
    (moved / "report" / "results.json").write_text(json.dumps({"methods": {"loop_30": {
        "results": {}, "dir": str(tmp_path / "before" / "methods" / "loop_30"),
        "detector": "yolov3_tiny",
        "inputs": {"data": "held", "protocol": reference["protocol"]}}}}))
    monkeypatch.setattr(compare, "ensure_data",
                        lambda cfg, log: SimpleNamespace(split=lambda: {}))
    monkeypatch.setattr(loop_core.cells, "dataset_fingerprint", lambda dataset, names: "held")
    seen = {}
    monkeypatch.setattr(loop_core.compare.report, "write_compare_report",
                        lambda out, dataset, plan, labels, evals, cfg, log: seen.update(evals))
    cfg = _compare_cfg(f"out={tmp_path / 'gathered'}", f"gather=[{moved}]")
    compare.gather(cfg, log=_quiet)
    assert seen["loop_30@yolov3_tiny"]["dir"] == str(moved / "methods" / "loop_30")


def test_a_link_is_found_whether_out_and_outputs_are_spelt_relative_or_absolute(tmp_path,
                                                                                monkeypatch):
    from loop_core.cells import Cells
    from loop_core.errors import PathError

    other = _elsewhere(tmp_path)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "methods").symlink_to(other, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    cells = Cells(Path("run"), rerun=["loop_30"], log=_quiet)  # out=run, outputs absolute
    with pytest.raises(PathError, match="methods is a symbolic link"):
        cells.run("loop_30", dict, {}, kind="train",
                  outputs=[tmp_path / "run" / "methods" / "loop_30"])
    _untouched(other)


def test_eval_and_compare_share_one_evaluation_loop(toy, tmp_path, compose, monkeypatch):
    """`loop eval` and a comparison's evaluation cell score a method through one evaluation loop
    (``methods.evaluate_scenes``): the same predictions on the same held-out scene give the same
    result, every figure of it."""
    from loop_core import methods
    from loop_core.commands import eval as eval_command
    from loop_core.compare import eval_cell
    from loop_core.inference import read_image

    truth = {read_image(toy.image_path(f)).tobytes(): f for _, f in toy.frames()}

    def predictor(images):
        """Each frame's parts but its first, scored in order, and a box on nothing."""
        out = []
        for image in images:
            frame = truth[image.tobytes()]
            out.append({"obb": np.concatenate([frame.obb[1:], [[5.0, 5.0, 6.0, 3.0, 0.0]]]),
                        "cls": np.concatenate([frame.cls[1:], [0]]),
                        "score": np.linspace(0.9, 0.2, len(frame.cls))})
        return out

    monkeypatch.setattr(methods, "baseline_predictor", lambda *a, **k: predictor)
    cfg = compose("eval", [f"dataset.root={toy.root}", "method=fake", f"out={tmp_path / 'eval'}",
                           "progress=false"])
    assert eval_command.main(cfg) == 0
    evaluated = json.loads((tmp_path / "eval" / "toy_01" / "toy_01.json").read_text())["fake"]
    cell = eval_cell(predictor, toy, tmp_path / "cell", "fake", cfg)
    compared = json.loads(Path(cell["results"]).read_text())["Simple"]  # toy_01: split simple
    assert 0 < evaluated["mAP"] < 1
    assert json.dumps(evaluated, sort_keys=True) == json.dumps(compared, sort_keys=True)
