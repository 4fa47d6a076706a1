"""Why a servo run failed: one mode per run, from its summary and its trace.

The modes partition the runs (the first that applies wins):

* ``grasped``: success.
* ``grasp_missed``: the loop converged, but the true part was not under the gripper (centre off by
  more than the jaw tolerance, heading off by more than the gripper's, or too wide).
* ``never_detected``: the target was never picked in any view.
* ``lost``: picked, then missed in the last ``lost_views`` views or more (neither the detector
  nor, with ``servo.verify``, the pose stage from the track's prediction found it again before
  the budget ran out).
* ``off_centre``: tracked to the end, but in none of its last ``window`` observed views was the
  observed centre within ``tol_px`` of the image centre (a detector whose centres snap to a
  grid cannot pass the test however the camera moves).
* ``heading``: the centre passed in some of those views, the observed heading in none.
* ``not_settled``: both passed at times, never together in ``settle`` consecutive views (noise
  larger than the tolerances).

Everything is computed on *observed* values, the ones the loop itself judged.
"""

from __future__ import annotations

from collections import Counter
from typing import Iterable, Mapping

import numpy as np

from loop_core.servo.control import heading_misalignment

MODES = ("grasped", "grasp_missed", "never_detected", "lost", "off_centre", "heading",
         "not_settled")


def _array(values) -> np.ndarray:
    """A trace (list with ``None`` for misses, or an array with ``nan``) as float64 with nan."""
    flat = np.ravel(np.asarray(values, dtype=object))
    return np.array([np.nan if v is None else v for v in flat], dtype=np.float64)


def failure_mode(run: Mapping, tol_px: float, tol_deg: float, lost_views: int = 5,
                 window: int = 10) -> str:
    """The mode of one run (see the module docstring).

    :param run: a run record as in ``servo.json`` (``success``, ``converged``,
        ``symmetric_law_used`` and ``trace`` with ``e_t_px`` and ``theta_obs``, ``None``/``nan``
        on misses), or :meth:`loop_core.servo.episode.Episode.summary` plus its ``trace``.
    :param tol_px, tol_deg: the alignment tolerances the run used.
    """
    if run["success"]:
        return "grasped"
    if run["converged"]:
        return "grasp_missed"
    e_t = _array(run["trace"]["e_t_px"])
    seen = np.isfinite(e_t)
    if not seen.any():
        return "never_detected"
    trailing_misses = len(seen) - 1 - int(np.flatnonzero(seen)[-1])
    if trailing_misses >= lost_views:
        return "lost"
    theta = _array(run["trace"]["theta_obs"])
    idx = np.flatnonzero(seen)[-window:]
    centre_ok = e_t[idx] <= tol_px
    miss_deg = np.degrees(heading_misalignment(theta[idx], bool(run.get("symmetric_law_used"))))
    heading_ok = miss_deg <= tol_deg
    if not centre_ok.any():
        return "off_centre"
    if not heading_ok.any():
        return "heading"
    return "not_settled"


def failure_table(runs: Iterable[Mapping], tol_px: float, tol_deg: float, **kwargs
                  ) -> dict[str, dict[str, int]]:
    """``{part: {mode: count}}`` over ``runs`` (records with a ``part`` name), plus ``overall``;
    every mode is present (0 where none)."""
    counts: dict[str, Counter] = {}
    for run in runs:
        mode = failure_mode(run, tol_px, tol_deg, **kwargs)
        counts.setdefault(str(run["part"]), Counter())[mode] += 1
    overall = sum(counts.values(), Counter())
    table = {part: {m: int(c[m]) for m in MODES} for part, c in counts.items()}
    table["overall"] = {m: int(overall[m]) for m in MODES}
    return table


def failure_tables(episodes: Mapping[str, Iterable], tol_px: float, tol_deg: float
                   ) -> dict[str, dict[str, dict[str, int]]]:
    """:func:`failure_table` per law of ``episodes`` (``{law: [Episode, ...]}``, as
    ``CellResult.episodes``)."""
    return {law: failure_table([{**ep.summary(), "trace": ep.trace} for ep in eps], tol_px, tol_deg)
            for law, eps in episodes.items()}


def markdown_failures(tables: Mapping[str, Mapping[str, Mapping[str, int]]]) -> str:
    """One row per law (its ``overall`` counts, as % of its runs), one column per mode."""
    head = ["law", "runs"] + list(MODES)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for law, table in tables.items():
        o = table["overall"]
        n = max(1, sum(o.values()))
        lines.append("| " + " | ".join([law, str(sum(o.values()))]
                                       + [f"{100 * o[m] / n:.1f}%" for m in MODES]) + " |")
    return "\n".join(lines) + "\n"


__all__ = ["MODES", "failure_mode", "failure_table", "failure_tables", "markdown_failures"]
