"""The ranges of the pose stage's options (``wrapper.pose``, ``wrapper.pose.learn``).

:func:`check_pose_config` refuses a value of the wrong type, not finite or out of range with a
:class:`~loop_core.errors.ConfigError` naming the option and its range (``fail_score=nan`` gave
NaN scores, ``max_scale=0`` a ZeroDivisionError, ``search_radius=1e4`` a 331 GB allocation and
``enabled='false'``, a string, ran the stage).
"""

from __future__ import annotations

from loop_core.schema import Each, Flag, Num, check_values

#: The search radius is at most this many part widths (its cost grows with its square).
MAX_SEARCH_RADIUS = 5.0
#: The longest side of a learnt template's top face, pixels (its cost per detection grows with
#: its area).
MAX_TEMPLATE_LEN = 512
#: The widest margin around the top face, as a fraction of its width.
MAX_MARGIN = 1.0
#: The longest side of a whole template (top face and margins), pixels: the most that
#: ``wrapper.pose.learn`` can make; a template read from a file beyond it is refused.
MAX_TEMPLATE_SIDE = int(MAX_TEMPLATE_LEN * (1 + 2 * MAX_MARGIN))

POSE_RULES = {
    "enabled": Flag(),
    "min_score": Num(0, 1),
    "flip": Flag(),
    "quarter_ratio": Num(0, 100),
    "search_deg": Each(Num(-180, 180), 1, 73),
    "search_radius": Num(0, MAX_SEARCH_RADIUS, lo_open=True),
    "end_margin": Num(0, 2),
    "ruled_out_lead": Num(0, 2),
    "own_start": Flag(),
    "length_start": Num(0, 1),
    "heading_prior": Num(0, 2),
    "min_ncc": Num(-1, 1),
    "max_shift": Num(0, 10, lo_open=True),
    "max_scale": Num(1, 100),
    "fail_score": Num(0, 1),
    "keep_score": Num(0, 2),
    "nms_iou": Num(0, 1),
    "place_iou": Num(0, 1),
}
NOTES = {
    "search_radius": "part widths; its cost grows with its square",
    "max_scale": "a factor either way: 1 accepts no change of size",
    "fail_score": "the factor of a failed fit's score with on_fail=lower",
    "keep_score": "a detection's score; above 1: every failed fit follows on_fail",
    "heading_prior": "a correlation",
    "ruled_out_lead": "a correlation",
    "end_margin": "a correlation",
    "place_iou": "an oriented IoU; 1: parts never compete for a place",
}
LEARN_RULES = {
    "max_len": Num(8, MAX_TEMPLATE_LEN, whole=True),
    "margin": Num(0, MAX_MARGIN),
    "max_views": Num(1, 10000, whole=True),
    "congeal": Num(0, 20, whole=True),
    "min_visibility": Num(0, 1),
    "edge_weight": Num(0, 100),
}


def check_pose_config(cfg) -> None:
    """Raise :class:`~loop_core.errors.ConfigError` for the first option of ``cfg`` (a
    :class:`~loop_core.pose.stage.PoseConfig`) out of :data:`POSE_RULES` or :data:`LEARN_RULES`."""
    check_values(cfg, "wrapper.pose", POSE_RULES, note=NOTES)
    check_values(dict(cfg.learn), "wrapper.pose.learn", LEARN_RULES)
