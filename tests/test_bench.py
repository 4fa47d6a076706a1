"""The benchmark harness runs (smoke test of `--quick`; the figures are not checked)."""

from __future__ import annotations

from bench import harness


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
