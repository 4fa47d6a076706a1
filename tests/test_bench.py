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
