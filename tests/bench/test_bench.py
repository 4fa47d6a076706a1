"""The benchmark harness runs (smoke test of `--quick`; the figures are not checked)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench import harness
from tests import ROOT


def test_every_benchmark_is_discovered_with_a_description():
    found = harness.discover()
    for name in ("iou_matrix", "u2o_methods", "codec_throughput", "evaluate_scene", "labeling",
                 "synth_frames_per_s", "detectors", "baselines_runtime", "servo_oracle", "scaling"):
        assert name in found, name
        assert found[name].description


def test_quick_run_returns_figures_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(harness, "RESULTS_DIR", tmp_path / "results")
    monkeypatch.setattr(harness, "BENCHMARKS_MD", tmp_path / "BENCHMARKS.md")
    rows = harness.run(["codec_throughput", "evaluate_scene", "scaling"], quick=True)
    assert [r["name"] for r in rows] == ["codec_throughput", "evaluate_scene", "scaling"]
    assert all(r["figures"] and r["machine"]["cpus"] for r in rows)
    assert not (tmp_path / "results").exists() and not (tmp_path / "BENCHMARKS.md").exists()


def test_markdown_block_is_rewritten_between_markers(tmp_path, monkeypatch):
    results = tmp_path / "results"
    results.mkdir()
    monkeypatch.setattr(harness, "RESULTS_DIR", results)
    md = tmp_path / "BENCHMARKS.md"
    md.write_text(f"# Benchmarks\n\nprose kept\n\n{harness.BEGIN}\nold\n{harness.END}\n\ntail kept\n")
    monkeypatch.setattr(harness, "BENCHMARKS_MD", md)
    (results / "x.json").write_text(
        '{"name": "x", "topic": "t", "description": "d", "command": "python -m bench x", '
        '"date": "now", "seconds": 1, "machine": {"cpus": 2}, "figures": {"ratio": 5.5}}')
    harness.write_markdown()
    text = md.read_text()
    assert "prose kept" in text and "tail kept" in text and "old" not in text
    assert "| ratio | 5.5 |" in text and "`python -m bench x`" in text


def test_unknown_benchmark_is_an_error():
    import pytest

    with pytest.raises(SystemExit, match="unknown benchmark"):
        harness.run(["no_such_bench"], quick=True)


def test_centre_sweep_sees_a_grid_snapping_detector():
    import numpy as np

    from bench.bench_servo import centre_figures, centre_sweep
    from loop_core.servo.oracle import OracleDetector, OracleNoise
    from loop_core.servo.run import CellConfig

    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown"), region_mm=(260.0, 200.0),
                      backgrounds=("black",))
    exact = OracleDetector(OracleNoise(position_px=0.0, angle_deg=0.0),
                           np.random.default_rng(0))
    centre = np.array([cell.width / 2, cell.height / 2])

    def snapping(image, truth):  # centres on a 12 px grid whose lines cross the image centre
        det = exact(image, truth)
        det["obb"] = det["obb"].copy()
        cell_xy = np.floor((det["obb"][:, :2] - centre) / 12.0)
        det["obb"][:, :2] = centre + 12.0 * (cell_xy + 0.5)
        return det

    offsets = [-3.0, -1.0, 1.0, 3.0]
    good = centre_figures(centre_sweep(exact, cell, 1, offsets), tol_px=4.0)
    bad = centre_figures(centre_sweep(snapping, cell, 1, offsets), tol_px=4.0)
    assert good["views"] == 2 * 2 * len(offsets) and good["detected"] == 1.0
    assert good["centre_err_px.p90"] < 0.01 and good["pass_rate"] == 1.0
    # every snapped centre is at least 6 px (half a cell) from the image centre in x and y
    assert bad["pass_rate"] == 0.0 and bad["centre_err_px.mean"] > 3.0


def test_device_check_reads_the_cells_paths_relative_to_the_run_folder(tmp_path, monkeypatch):
    """Cells record their files relative to ``out``: the figures step found the checkpoint only
    when run from the folder above it (``bench/device_check.sh --dry-run`` failed there)."""
    import loop_core.model_io
    from bench import device_check

    run = tmp_path / "work"
    (run / "methods" / "loop_10").mkdir(parents=True)
    (run / "methods" / "loop_10" / "best.ckpt").write_bytes(b"model")
    (run / "cells").mkdir()
    history = [{"epoch": 1, "images_per_s": 10.0, "val_mAP": 0.5}]
    (run / "cells" / "loop_10.json").write_text(json.dumps(
        {"checkpoint": "methods/loop_10/best.ckpt", "paths": ["checkpoint"], "history": history,
         "train_minutes": 1.0}))
    (run / "cells" / "eval_loop_10.json").write_text(json.dumps({"mAP": {"Simple": 0.4}}))
    read = []
    monkeypatch.setattr(loop_core.model_io, "read_checkpoint",
                        lambda path: read.append(Path(path).read_bytes()) or {"meta": {}})
    monkeypatch.setattr(device_check, "latency", lambda checkpoint, *a: {
        "detector_ms": 1.0, "loop_ms": 2.0, "frames": 1, "read": Path(checkpoint).read_bytes()})
    monkeypatch.chdir(tmp_path / "work" / "methods")  # anywhere but the run folder's parent
    figures = device_check.figures(run, tmp_path / "data", "cpu", 1, 0)
    assert read == [b"model"] and figures["latency"]["read"] == b"model"
    assert figures["heldout_mAP"] == {"Simple": 0.4}


@pytest.mark.slow
def test_device_check_dry_run(tmp_path):
    """``bench/device_check.sh --dry-run``: the GPU machine's prepared check, on the CPU and
    tiny data (needs ``make wheels``)."""
    if not list((ROOT / ".wheels").glob("*.whl")):
        pytest.skip("no .wheels/: run `make wheels` first")
    out = tmp_path / "out"
    env = {**os.environ, "OUT": str(out), "PY": sys.executable}
    run = subprocess.run(["bash", "bench/device_check.sh", "--dry-run"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=1800)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    figures = json.loads((out / "device_check.json").read_text())
    assert figures["epochs"] == 1 and figures["latency"]["frames"] == 3
    assert (out / "history.json").is_file()


def test_the_latency_benchmark_exports_each_checkpoint_anew(tmp_path, monkeypatch):
    """The ONNX model it times is the checkpoint's own: an export of another checkpoint (another
    model, other views in its sidecar) is not reused; the same checkpoint's is."""
    from bench import bench_latency

    runs = []

    def fake_run(cmd, **_):
        out = Path(next(a for a in cmd if a.startswith("out="))[4:])
        out.write_bytes(b"onnx")
        out.with_name(out.stem + ".loop.json").write_text("{}")
        runs.append(out)

    monkeypatch.setattr(bench_latency.subprocess, "run", fake_run)
    a, b = tmp_path / "a.ckpt", tmp_path / "b.ckpt"
    a.write_bytes(b"one model")
    b.write_bytes(b"another model")
    first = bench_latency.export_for_latency(a, tmp_path / "latency")
    assert bench_latency.export_for_latency(a, tmp_path / "latency") == first and len(runs) == 1
    other = bench_latency.export_for_latency(b, tmp_path / "latency")
    assert other != first and len(runs) == 2 and other.name == "model.onnx"
