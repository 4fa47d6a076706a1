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
stage serves there can lose its detections on a new table (other light, other wood). So the check
is also run on the validation frames' parts moved onto tables the model never saw
(:mod:`loop_core.other_tables`, the views that pick ``loop predict``'s threshold), and a part
that the stage costs on either kind of frame is switched off.
"""

from __future__ import annotations

#: AP that the stage may cost a part on the validation frames before it is switched off for it
TOLERANCE = 0.01


def usable_ap(result: dict, c: int) -> float | None:
    """Class ``c``'s AP times the fraction of its true positives not flipped (``None`` without
    validation instances)."""
    ap = result["per_class"][c].get("ap")
    if ap is None:
        return None
    rows = (result.get("pose") or {}).get("per_class") or []
    flips = rows[c].get("flip_rate") if c < len(rows) else None
    return float(ap) * (1.0 - float(flips or 0.0))


def parts_off(with_stage: dict, without: dict, tolerance: float = TOLERANCE) -> list[int]:
    """The classes whose usable validation AP (:func:`usable_ap`) falls by more than
    ``tolerance`` with the stage; both arguments are results of
    :func:`loop_core.evaluation.evaluate` on the same frames."""
    off = []
    for c in range(len(with_stage["per_class"])):
        a, b = usable_ap(with_stage, c), usable_ap(without, c)
        if a is not None and b is not None and a < b - tolerance:
            off.append(c)
    return off


def _part_figures(with_stage: dict, without: dict, names: list[str]) -> dict:
    def r(v):
        return None if v is None else round(float(v), 4)

    return {names[c]: {"ap_with": r(a.get("ap")), "ap_without": r(b.get("ap")),
                       "usable_ap_with": r(usable_ap(with_stage, c)),
                       "usable_ap_without": r(usable_ap(without, c))}
            for c, (a, b) in enumerate(zip(with_stage["per_class"], without["per_class"]))}


def report(with_stage: dict, without: dict, off: list[int], names: list[str],
           other_tables: tuple[dict, dict] | None = None) -> dict:
    """What a checkpoint records of the check (``meta["pose_check"]``): per part its AP with and
    without the stage on the validation frames and whether the stage is on, the validation mAP
    both ways, and (``other_tables``: the results with and without the stage on the validation
    parts moved onto new tables) the same under ``"other_tables"``."""
    parts = {n: {**p, "on": c not in off}
             for c, (n, p) in enumerate(_part_figures(with_stage, without, names).items())}
    record = {"tolerance": TOLERANCE, "frames": int(with_stage.get("num_images", 0)),
              "mAP_with": with_stage.get("mAP"), "mAP_without": without.get("mAP"),
              "parts": parts}
    if other_tables is not None:
        moved_with, moved_without = other_tables
        record["other_tables"] = {"views": int(moved_with.get("num_images", 0)),
                                  "mAP_with": moved_with.get("mAP"),
                                  "mAP_without": moved_without.get("mAP"),
                                  "parts": _part_figures(moved_with, moved_without, names)}
    return record


def summary(record: dict) -> str:
    """One line for the training log."""
    off = [n for n, p in record["parts"].items() if not p["on"]]
    on = len(record["parts"]) - len(off)
    moved = record.get("other_tables")

    def fmt(v):
        return "-" if v is None else f"{v:.3f}"

    head = (f"pose stage checked on {record['frames']} validation frames (mAP "
            f"{fmt(record['mAP_without'])} without it, {fmt(record['mAP_with'])} with it)")
    if moved is not None:
        head += (f" and on {moved['views']} views of their parts on new tables (mAP "
                 f"{fmt(moved['mAP_without'])} without, {fmt(moved['mAP_with'])} with)")
    head += f": on for {on} parts"
    if not off:
        return head

    def cost(n):
        out = []
        for where, parts in (("validation", record["parts"]),
                             ("new tables", (moved or {}).get("parts", {}))):
            p = parts.get(n) or {}
            a, b = p.get("usable_ap_with"), p.get("usable_ap_without")
            if a is not None and b is not None and a < b - record["tolerance"]:
                out.append(f"{fmt(b)} -> {fmt(a)} {where}")
        return f"{n} {', '.join(out)}"

    return (f"{head}, off for {len(off)} whose usable AP (AP x unflipped) it cost "
            f"({'; '.join(cost(n) for n in off)}): their detections keep the detector's poses")
