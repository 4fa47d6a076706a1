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


def report(with_stage: dict, without: dict, off: list[int], names: list[str]) -> dict:
    """What a checkpoint records of the check (``meta["pose_check"]``): per part its AP with and
    without the stage and whether the stage is on, and the validation mAP both ways."""
    def r(v):
        return None if v is None else round(float(v), 4)

    parts = {}
    for c, (a, b) in enumerate(zip(with_stage["per_class"], without["per_class"])):
        parts[names[c]] = {"ap_with": r(a.get("ap")), "ap_without": r(b.get("ap")),
                           "usable_ap_with": r(usable_ap(with_stage, c)),
                           "usable_ap_without": r(usable_ap(without, c)), "on": c not in off}
    return {"tolerance": TOLERANCE, "frames": int(with_stage.get("num_images", 0)),
            "mAP_with": with_stage.get("mAP"), "mAP_without": without.get("mAP"), "parts": parts}


def summary(record: dict) -> str:
    """One line for the training log."""
    off = [n for n, p in record["parts"].items() if not p["on"]]
    on = len(record["parts"]) - len(off)
    def fmt(v):
        return "-" if v is None else f"{v:.3f}"
    head = (f"pose stage checked on {record['frames']} validation frames: validation mAP "
            f"{fmt(record['mAP_without'])} without it, {fmt(record['mAP_with'])} with it; on for "
            f"{on} parts")
    if not off:
        return head
    costs = ", ".join(f"{n} {fmt(record['parts'][n]['usable_ap_without'])} -> "
                      f"{fmt(record['parts'][n]['usable_ap_with'])}" for n in off)
    return (f"{head}, off for {len(off)} whose usable AP (AP x unflipped) it cost ({costs}): "
            f"their detections keep the detector's poses")
