"""The typed method of a comparison (loop_core.compare.method): one parser, one labeller."""

from __future__ import annotations

import pytest

from loop_core.compare.method import Method


@pytest.mark.parametrize("text,kind,step,synthetic,detector,label", [
    ("loop_10", "loop", 10.0, False, None, "LOOP_10"),
    ("loop_10_S", "loop", 10.0, True, None, "LOOP_10^S"),
    ("loop_7.5@ssdlite", "loop", 7.5, False, "ssdlite", "LOOP_7.5 ssdlite"),
    ("loop_30_S@yolov3_tiny", "loop", 30.0, True, "yolov3_tiny", "LOOP_30^S yolov3_tiny"),
    ("sift", "baseline", None, False, None, "SIFT"),
])
def test_parse_id_and_labels_round_trip(text, kind, step, synthetic, detector, label):
    m = Method.parse(text)
    assert (m.kind, m.step, m.synthetic, m.detector) == (kind, step, synthetic, detector)
    assert m.id == text and str(m) == text and m.label == label
    assert Method.parse(m.id) == m


def test_latex_and_the_old_helpers_agree():
    from loop_core.compare import latex_label, loop_method, method_label, parse_loop_method

    m = Method.loop(10, True, "ssd_lite")
    assert m.latex == r"$\mathrm{LOOP}_{10}^S$ ssd\_lite" == latex_label(m.id)
    assert method_label(m.id) == m.label
    assert loop_method(10, True, "ssd_lite") == m.id
    assert parse_loop_method(m.id) == (10.0, True, "ssd_lite")
    with pytest.raises(ValueError, match="not a LOOP method"):
        parse_loop_method("sift")


def test_bad_methods_are_refused():
    with pytest.raises(ValueError, match="loop_<step>"):
        Method.parse("loop_ten")
    with pytest.raises(ValueError, match="kind must be one of"):
        Method("segmenter")


def test_plan_lists_typed_methods():
    from loop_core.compare import Plan

    plan = Plan([5, 10], True, 10.0, ["sift"], None, ["a", "b"])
    assert [m.id for m in plan.typed()] == plan.methods()
    assert plan.methods()[:3] == ["loop_5@a", "loop_10@a", "loop_10_S@a"]
    assert plan.typed()[-1] == Method.baseline("sift")
