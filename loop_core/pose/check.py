"""Which parts the pose stage helps: measured on the validation frames at the end of
``loop train`` (:func:`loop_core.train.check_pose_stage`), so that a part whose template does
not fit its views (learnt under other light, on another table, from too few or mislabelled
views) keeps the detector's own poses instead of losing its detections to failed fits.

For each part, the AP of the poses a gripper can use on the validation frames, with the stage
and without it: its average precision (:func:`loop_core.evaluation.evaluate`, the paper's
protocol at IoU 0.5) times the fraction of its true positives whose heading is not flipped (more
than 90 degrees off modulo its period; a part of symmetry order 2 or more cannot flip). A part
whose usable AP with the stage is more than :data:`TOLERANCE` below its usable AP without is
switched off (:attr:`loop_core.pose.stage.PoseRefiner.off`: its detections pass unrefined; its
template is kept). So a stage that drops a few detections of a part but turns its flipped
headings round stays on; one that loses a part's detections and fixes no heading goes off. A part
with no validation instance stays on (nothing says the stage costs it).

The validation frames come from the training videos, where the templates were learnt; a part the
stage serves there can lose its detections on a new table (other light, other wood). With
``train.pose_check_other_tables`` (off by default) the check is also run on the validation
frames' parts moved onto tables the model never saw (:mod:`loop_core.other_tables`, the views
that pick ``loop predict``'s threshold), and a part that the stage costs on either kind of frame
is switched off: on the validation frames by more than :data:`TOLERANCE`, on the new tables by
more than the fraction :data:`OTHER_TABLES_TOLERANCE` of its usable AP without the stage. The
moved views are pasted (a cut edge, the augment's light on a generated or photographed table):
a harsher test of a template than a real table, so a small cost there is not taken for a
failure (on the demo model the stage cost two parts 1.8% there while it served them on the
held-out tables). Why it is off by default: the moved views foretold the next table on the
Rokey photographs (mAP 0.489 -> 0.553) and not on the user video, where the stage serves the two
parts they turned off (docs/pose.md, BENCHMARKS.md).
"""

from __future__ import annotations

#: AP that the stage may cost a part on the validation frames before it is switched off for it
TOLERANCE = 0.01
#: the fraction of a part's usable AP without the stage that the stage may cost it on the
#: validation parts moved onto new tables before it is switched off for it
OTHER_TABLES_TOLERANCE = 0.10


def usable_ap(result: dict, c: int) -> float | None:
    """Class ``c``'s AP times the fraction of its true positives not flipped (``None`` without
    validation instances)."""
    ap = result["per_class"][c].get("ap")
    if ap is None:
        return None
    rows = (result.get("pose") or {}).get("per_class") or []
    flips = rows[c].get("flip_rate") if c < len(rows) else None
    return float(ap) * (1.0 - float(flips or 0.0))


def costs(a: float | None, b: float | None, tolerance: float = TOLERANCE,
          fraction: float = 0.0) -> bool:
    """Whether a usable AP of ``a`` with the stage against ``b`` without it is a cost: ``a``
    below ``b - tolerance`` and below ``b * (1 - fraction)``; never when either is ``None``."""
    return a is not None and b is not None and a < b - tolerance and a < b * (1.0 - fraction)


def parts_off(with_stage: dict, without: dict, tolerance: float = TOLERANCE,
              fraction: float = 0.0) -> list[int]:
    """The classes whose usable AP (:func:`usable_ap`) the stage costs (:func:`costs`: lower by
    more than ``tolerance`` and by more than ``fraction`` of it); both arguments are results of
    :func:`loop_core.evaluation.evaluate` on the same frames."""
    return [c for c in range(len(with_stage["per_class"]))
            if costs(usable_ap(with_stage, c), usable_ap(without, c), tolerance, fraction)]


def parts_off_on_other_tables(with_stage: dict, without: dict) -> list[int]:
    """:func:`parts_off` on the validation parts moved onto new tables: a cost of more than
    :data:`OTHER_TABLES_TOLERANCE` of the part's usable AP without the stage."""
    return parts_off(with_stage, without, 0.0, OTHER_TABLES_TOLERANCE)


def _part_figures(with_stage: dict, without: dict, names: list[str]) -> dict:
    def r(v):
        return None if v is None else round(float(v), 4)

    return {names[c]: {"ap_with": r(a.get("ap")), "ap_without": r(b.get("ap")),
                       "usable_ap_with": r(usable_ap(with_stage, c)),
                       "usable_ap_without": r(usable_ap(without, c))}
            for c, (a, b) in enumerate(zip(with_stage["per_class"], without["per_class"]))}


def report(with_stage: dict, without: dict, off: list[int], names: list[str],
           other_tables: tuple[dict, dict] | None = None, off_other_tables=()) -> dict:
    """What a checkpoint records of the check (``meta["pose_check"]``): per part its AP with and
    without the stage on the validation frames and whether the stage is on, the validation mAP
    both ways, and (``other_tables``: the results with and without the stage on the validation
    parts moved onto new tables) the same under ``"other_tables"``; ``off_by``: for each part
    switched off, where the stage cost it (``off``: on the validation frames,
    ``off_other_tables``: on the new tables)."""
    where = {c: [w for w, cs in (("validation", off), ("new tables", off_other_tables))
                 if c in cs] for c in range(len(names))}
    parts = {n: {**p, "on": not where[c]}
             for c, (n, p) in enumerate(_part_figures(with_stage, without, names).items())}
    record = {"tolerance": TOLERANCE, "frames": int(with_stage.get("num_images", 0)),
              "mAP_with": with_stage.get("mAP"), "mAP_without": without.get("mAP"),
              "parts": parts, "off_by": {names[c]: w for c, w in where.items() if w}}
    if other_tables is not None:
        moved_with, moved_without = other_tables
        record["other_tables"] = {"views": int(moved_with.get("num_images", 0)),
                                  "tolerance_fraction": OTHER_TABLES_TOLERANCE,
                                  "mAP_with": moved_with.get("mAP"),
                                  "mAP_without": moved_without.get("mAP"),
                                  "parts": _part_figures(moved_with, moved_without, names)}
    return record


def summary(record: dict) -> str:
    """One line for the training log."""
    off_by = record["off_by"]
    on = len(record["parts"]) - len(off_by)
    moved = record.get("other_tables")

    def fmt(v):
        return "-" if v is None else f"{v:.3f}"

    head = (f"pose stage checked on {record['frames']} validation frames (mAP "
            f"{fmt(record['mAP_without'])} without it, {fmt(record['mAP_with'])} with it)")
    if moved is not None:
        head += (f" and on {moved['views']} views of their parts on new tables (mAP "
                 f"{fmt(moved['mAP_without'])} without, {fmt(moved['mAP_with'])} with)")
    head += f": on for {on} parts"
    if not off_by:
        return head
    sections = {"validation": record["parts"], "new tables": (moved or {}).get("parts", {})}

    def cost(n):
        return f"{n} " + ", ".join(
            f"{fmt(sections[w][n]['usable_ap_without'])} -> "
            f"{fmt(sections[w][n]['usable_ap_with'])} {w}" for w in off_by[n])

    return (f"{head}, off for {len(off_by)} whose usable AP (AP x unflipped) it cost "
            f"({'; '.join(cost(n) for n in off_by)}): their detections keep the detector's poses")


def off_note(off, names: list[str]) -> str | None:
    """What ``loop predict`` says of the parts the check switched off (``None`` when none is):
    their poses are the detector's, coarser than the stage's."""
    off = sorted(int(c) for c in off)
    if not off:
        return None
    which = "every part" if len(off) == len(names) else ", ".join(names[c] for c in off)
    return (f"pose stage off for {len(off)} of {len(names)} parts ({which}): the check at the "
            f"end of training found it costing them detections (meta pose_check), so their "
            f"poses are the detector's, coarser in heading and centre than the stage's; more "
            f"labelled frames on other tables and under other light give templates that fit")
