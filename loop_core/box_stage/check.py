"""The check of a model's box stage at the end of ``loop train``: does it place the boxes better?

The stage is learnt from the training frames' labels; the check measures the detector's mAP on
the validation frames (without the pose stage, with the checkpoint's views) with the boxes as
the detector places them and as the stage moves them. Where the stage adds less than
``train.box_stage_min_gain``, the checkpoint keeps it switched off (``wrapper.boxes.enabled:
false``; ``+wrapper.boxes.enabled=true`` at prediction still runs it). ``meta["box_check"]``
keeps the record (:func:`record`); ``loop train`` logs :func:`summary`, ``loop predict`` prints
:func:`note`.
"""

from __future__ import annotations

DEFAULT_MIN_GAIN = 0.0
"""The validation mAP the box stage must add to be kept on: none, it must only not cost any.
The validation frames are the training scenes' own, where the detector's boxes are already
good: on the Rokey photographs the stage added +0.060 there and +0.21 on the test shoot's other
table (docs/boxes.md)."""


def record(without_map: float | None, with_map: float | None, frames: int,
           min_gain: float = DEFAULT_MIN_GAIN, learnt: dict | None = None) -> dict:
    """The check's record: the validation mAP without and with the stage, the gain, the rule
    and whether the stage is kept (``gain >= min_gain``; kept unmeasured without validation
    frames), with the learning's own record (``learnt``)."""
    out = {"frames": int(frames), "min_gain": float(min_gain), "learnt": dict(learnt or {})}
    if without_map is None or with_map is None:
        return {**out, "without_mAP": None, "with_mAP": None, "gain": None, "kept": True}
    gain = float(with_map) - float(without_map)
    return {**out, "without_mAP": round(float(without_map), 4),
            "with_mAP": round(float(with_map), 4), "gain": round(gain, 4),
            "kept": bool(gain >= min_gain)}


def summary(record: dict) -> str:
    """The line ``loop train`` logs about the check."""
    if record["gain"] is None:
        return "box stage: no validation frames to check it on: kept"
    head = (f"box stage checked on {record['frames']} validation frames: mAP "
            f"{record['without_mAP']:.3f} with the detector's boxes, {record['with_mAP']:.3f} "
            f"with the stage's ({record['gain']:+.3f}")
    if record["kept"]:
        return f"{head} >= {record['min_gain']:g}): kept (+wrapper.boxes.enabled=false to skip it)"
    return (f"{head} < train.box_stage_min_gain {record['min_gain']:g}): kept off "
            f"(+wrapper.boxes.enabled=true at prediction to use it)")


def note(runs: bool, check: dict | None) -> str | None:
    """The line ``loop predict`` prints about the box stage: ``runs`` whether the predictor
    runs it, ``check`` the checkpoint's ``box_check`` record (``None``: the model has no box
    stage, and nothing is said)."""
    if check is None:
        return None
    measured = "" if check.get("gain") is None else \
        f" ({check['gain']:+.3f} validation mAP at training)"
    if runs:
        return (f"box stage: each detection moved onto its part{measured}; "
                f"+wrapper.boxes.enabled=false to skip it")
    return f"box stage: off{measured}; +wrapper.boxes.enabled=true to use it"


def training_overrides(overrides: dict | None, check: dict | None) -> dict:
    """The wrapper options a caller that trained the model (``loop compare``) evaluates it with:
    ``overrides`` less their ``boxes.enabled: true`` (the default it trained with) when the
    training's check (``check``, the checkpoint's ``box_check``) decided it, as
    :func:`loop_core.views_check.training_overrides` does for the views; ``false`` still
    switches the stage off."""
    out = dict(overrides or {})
    if check and isinstance(out.get("boxes"), dict) and out["boxes"].get("enabled") is True:
        out["boxes"] = {k: v for k, v in out["boxes"].items() if k != "enabled"}
    return out
