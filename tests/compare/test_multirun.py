"""`loop compare` and `loop train` through the console script at smoke sizes (issue 21): Hydra
multirun, per-job output folders, the stale-cell refusal, the cross-detector report and the
gathering of multirun jobs. Slow (minutes of CPU training): `make test-slow`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

LOOP = Path(sys.executable).parent / "loop"

pytestmark = pytest.mark.slow

# the smoke experiment's own batch size: an epoch's last batch may hold one image (SSDlite trains on it)
SMOKE = ["experiment=smoke", "progress=false", "synthetic=false"]


def loop(*args, timeout=1500):
    run = subprocess.run([str(LOOP), *map(str, args)], capture_output=True, text=True,
                         timeout=timeout)
    return run, run.stdout[-3000:] + run.stderr[-3000:]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    run, log = loop("synth", "dataset=tiny", f"dataset.root={root}", "progress=false",
                    "contact_sheets=false", timeout=600)
    assert run.returncode == 0, log
    return root


def test_a_rerun_with_other_inputs_stops_and_says_how_to_keep_both(tiny, tmp_path):
    out = tmp_path / "cmp"
    base = ["compare", *SMOKE, f"dataset.root={tiny}", f"out={out}", f"runs_dir={tmp_path}",
            "only=[sift]"]
    run, log = loop(*base)
    assert run.returncode == 0, log
    labels = json.loads((out / "cells" / "labels.json").read_text())
    assert labels["inputs"]["label"]["propagate"] == {}
    run, log = loop(*base, "+label.propagate.nfeatures=500")
    assert run.returncode == 2, log
    assert "labels in" in run.stderr and "label.propagate.nfeatures: (absent) -> 500" in run.stderr
    assert f"out={out}_2" in run.stderr and "rerun=[labels]" in run.stderr
    assert json.loads((out / "cells" / "labels.json").read_text())["id"] == labels["id"]
    run, log = loop(*base)  # the same inputs again: every cell reused
    assert run.returncode == 0, log
    assert "labels: done earlier with the same inputs" in run.stdout
    assert "eval_sift: done earlier with the same inputs" in run.stdout


def test_train_multirun_gives_each_job_its_own_folder(tiny, tmp_path):
    out = tmp_path / "models"
    run, log = loop("train", "-m", "codec.angle_step=30,45", "train=smoke", "dataset=tiny",
                    f"dataset.root={tiny}", f"out={out}", f"runs_dir={tmp_path}", "progress=false")
    assert run.returncode == 0, log
    for step in (30, 45):
        job = out / f"codec.angle_step={step}"
        assert (job / "best.ckpt").is_file() or (job / "last.ckpt").is_file(), log
        assert (job / "done.json").is_file()
    assert "unrecognized arguments" not in run.stderr


def test_compare_multirun_jobs_do_not_share_cells_and_gather_into_one_report(tiny, tmp_path):
    out = tmp_path / "sweep"
    run, log = loop("compare", "-m", "detector=yolov3_tiny,ssdlite", *SMOKE, "only=[loop_30]",
                    f"dataset.root={tiny}", f"out={out}", f"runs_dir={tmp_path}")
    assert run.returncode == 0, log
    assert "skipped" not in run.stdout  # the second job did not take the first one's cells
    cells = {d: json.loads((out / f"detector={d}" / "cells" / "loop_30.json").read_text())
             for d in ("yolov3_tiny", "ssdlite")}
    assert cells["yolov3_tiny"]["inputs"]["detector"]["name"] == "yolov3"
    assert cells["ssdlite"]["inputs"]["detector"]["name"] == "ssd"
    gathered = tmp_path / "all"
    run, log = loop("compare", *SMOKE, f"gather={out}", f"dataset.root={tiny}", f"out={gathered}",
                    f"runs_dir={tmp_path}")
    assert run.returncode == 0, log
    models = (gathered / "report" / "models.md").read_text()
    assert "| LOOP_30 ssdlite | ssdlite | 30 |" in models
    assert "| LOOP_30 yolov3_tiny | yolov3_tiny | 30 |" in models
    results = json.loads((gathered / "report" / "results.json").read_text())
    assert set(results["methods"]) == {"loop_30@ssdlite", "loop_30@yolov3_tiny"}
    run, log = loop("compare", *SMOKE, f"gather={out}", f"dataset.root={tiny}", "every=2",
                    f"out={gathered}", f"runs_dir={tmp_path}")
    assert run.returncode == 2 and "protocol.every: 1 -> 2" in run.stderr, log


def test_one_run_compares_detectors_in_one_report(tiny, tmp_path):
    out = tmp_path / "cmp"
    run, log = loop("compare", *SMOKE, "detectors=[yolov3_tiny,ssdlite]", "baselines=[sift]",
                    f"dataset.root={tiny}", f"out={out}", f"runs_dir={tmp_path}")
    assert run.returncode == 0, log
    report = out / "report"
    summary = (report / "summary.md").read_text()
    assert "| SIFT | LOOP_30 yolov3_tiny | LOOP_30 ssdlite |" in summary
    rows = {r["method"]: r for r in json.loads((report / "results.json").read_text())["models"]}
    assert set(rows) == {"loop_30@yolov3_tiny", "loop_30@ssdlite", "sift"}
    for name in ("loop_30@yolov3_tiny", "loop_30@ssdlite"):
        assert rows[name]["ms_per_frame"] > 0 and rows[name]["train_minutes"] is not None
        assert rows[name]["epochs"] == 2
    assert rows["sift"]["train_minutes"] is None
    for name in ("table1_simple.md", "table3_map.md", "models.md", "models.csv"):
        assert (report / name).is_file(), name
    assert "LOOP_30 ssdlite" in (report / "table3_map.md").read_text()
