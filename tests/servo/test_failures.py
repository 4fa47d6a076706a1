"""Failure modes of servo runs (loop_core.servo.failures), on hand-made run records."""

import numpy as np
import pytest

from loop_core.servo.failures import MODES, failure_mode, failure_table, markdown_failures

TOL = {"tol_px": 4.0, "tol_deg": 5.0}


def run(e_t, theta_deg, success=False, converged=False, symmetric=False, part="glue"):
    theta = [None if t is None else float(np.radians(t)) for t in theta_deg]
    return {"part": part, "success": success, "converged": converged,
            "symmetric_law_used": symmetric, "trace": {"e_t_px": e_t, "theta_obs": theta}}


CASES = {
    "grasped": run([3.0, 2.0], [1.0, 1.0], success=True, converged=True),
    "grasp_missed": run([3.0, 2.0], [1.0, 1.0], converged=True),
    "never_detected": run([None] * 8, [None] * 8),
    "lost": run([30.0, 12.0] + [None] * 6, [40.0, 20.0] + [None] * 6),
    # a centre snapped 6 px off: the camera moves, the observed error does not go under 4 px
    "off_centre": run([6.0, 6.2, 5.9] * 5, [1.0] * 15),
    "heading": run([3.0, 2.0] * 5, [150.0, 40.0] * 5),
    "not_settled": run([3.0, 6.0] * 5, [8.0, 2.0] * 5),
}


@pytest.mark.parametrize("mode", list(CASES))
def test_each_mode_is_recognised(mode):
    assert failure_mode(CASES[mode], **TOL) == mode


def test_modes_are_the_documented_partition():
    assert set(CASES) == set(MODES)


def test_the_symmetric_law_accepts_a_half_turn():
    half_turn = run([3.0, 2.0] * 5, [180.0, 179.0] * 5)
    assert failure_mode(half_turn, **TOL) == "heading"
    assert failure_mode({**half_turn, "symmetric_law_used": True}, **TOL) == "not_settled"


def test_a_few_trailing_misses_are_not_lost_and_nan_counts_as_a_miss():
    blink = run([6.0] * 10 + [None] * 2, [1.0] * 10 + [None] * 2)
    assert failure_mode(blink, **TOL) == "off_centre"
    as_array = {**blink, "trace": {k: np.array([np.nan if v is None else v for v in vals])
                                   for k, vals in blink["trace"].items()}}
    assert failure_mode(as_array, **TOL) == "off_centre"
    assert failure_mode(blink, **TOL, lost_views=2) == "lost"


def test_only_the_last_window_of_views_counts():
    # aligned early (centre and heading), then drifting off-centre for the last 10 views
    early = run([2.0] * 3 + [7.0] * 10, [1.0] * 13)
    assert failure_mode(early, **TOL) == "off_centre"
    assert failure_mode(early, **TOL, window=13) == "not_settled"


def test_table_counts_per_part_and_overall_and_markdown():
    runs = [CASES["grasped"], CASES["off_centre"], {**CASES["off_centre"], "part": "clip"}]
    table = failure_table(runs, **TOL)
    assert table["glue"]["grasped"] == 1 and table["glue"]["off_centre"] == 1
    assert table["clip"]["off_centre"] == 1 and table["clip"]["grasped"] == 0
    assert table["overall"] == {**{m: 0 for m in MODES}, "grasped": 1, "off_centre": 2}
    md = markdown_failures({"plain": table})
    assert md.splitlines()[0].startswith("| law | runs | grasped")
    assert "| plain | 3 | 33.3% | 0.0% | 0.0% | 0.0% | 66.7% |" in md
