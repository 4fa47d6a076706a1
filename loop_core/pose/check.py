"""Which parts the pose stage helps: measured on the validation frames at the end of
``loop train`` (:func:`loop_core.train.check_pose_stage`), so that a part whose template does
not fit its views (learnt under other light, on another table, from too few or mislabelled
views) keeps the detector's own poses instead of losing its detections to failed fits.

For each part, its average precision on the validation frames with the stage and without it
(:func:`loop_core.evaluation.evaluate`, the paper's protocol at IoU 0.5): a part whose AP with the
stage is more than :data:`TOLERANCE` below its AP without is switched off
(:attr:`loop_core.pose.stage.PoseRefiner.off`: its detections pass unrefined; its template is
kept). A part with no validation instance stays on (nothing says the stage costs it).
"""

from __future__ import annotations

#: AP that the stage may cost a part on the validation frames before it is switched off for it
TOLERANCE = 0.01


def parts_off(with_stage: dict, without: dict, tolerance: float = TOLERANCE) -> list[int]:
    """The classes whose validation AP falls by more than ``tolerance`` with the stage; both
    arguments are results of :func:`loop_core.evaluation.evaluate` on the same frames."""
    off = []
    for c, (a, b) in enumerate(zip(with_stage["per_class"], without["per_class"])):
        if a.get("ap") is None or b.get("ap") is None:
            continue
        if float(a["ap"]) < float(b["ap"]) - tolerance:
            off.append(c)
    return off


def report(with_stage: dict, without: dict, off: list[int], names: list[str]) -> dict:
    """What a checkpoint records of the check (``meta["pose_check"]``): per part its AP with and
    without the stage and whether the stage is on, and the validation mAP both ways."""
    parts = {}
    for c, (a, b) in enumerate(zip(with_stage["per_class"], without["per_class"])):
        parts[names[c]] = {"ap_with": None if a.get("ap") is None else round(float(a["ap"]), 4),
                           "ap_without": None if b.get("ap") is None else round(float(b["ap"]), 4),
                           "on": c not in off}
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
    costs = ", ".join(f"{n} AP {fmt(record['parts'][n]['ap_without'])} -> "
                      f"{fmt(record['parts'][n]['ap_with'])}" for n in off)
    return f"{head}, off for {len(off)} whose AP it cost ({costs}): their detections keep the detector's poses"
