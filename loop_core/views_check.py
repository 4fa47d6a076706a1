"""The check of a model's views at the end of ``loop train``: are they worth their time?

Seeing each frame in ``wrapper.views`` (:mod:`loop_core.views`) costs the detector's time once
more per view. The check measures what they buy on the validation frames: the detector's mAP
(without the pose stage, which refines the fused boxes alike) on each frame alone and with its
views. When the views raise it by less than ``train.views_min_gain``, the checkpoint's wrapper
runs on the frame alone (its ``views`` set to ``[]``); ``+wrapper.views=[...]`` at prediction
still asks for them. ``meta["views_check"]`` keeps the record (:func:`record`); ``loop train``
logs :func:`summary` and ``loop predict`` prints :func:`note`.
"""
from __future__ import annotations

from collections.abc import Sequence

DEFAULT_MIN_GAIN = 0.02
"""The validation mAP the views must add to be kept: four times the detector's time (the default
three views) pays where the gain is large (Rokey photographs: +0.086 on validation, 0.553 ->
0.672 on the test shoot), not for the +0.014 of the demo's generated tables or the +0.001 of the
user video's own table (docs/codec.md, "Views of one frame")."""


def record(views: Sequence[str], alone_map: float, views_map: float, frames: int,
           min_gain: float = DEFAULT_MIN_GAIN) -> dict:
    """The check's record: the views measured, the validation mAP on each frame alone and with
    them, the gain, the rule and whether the views are kept (``gain >= min_gain``)."""
    gain = float(views_map) - float(alone_map)
    return {"views": list(views), "frames": int(frames), "alone_mAP": round(float(alone_map), 4),
            "views_mAP": round(float(views_map), 4), "gain": round(gain, 4),
            "min_gain": float(min_gain), "kept": bool(gain >= min_gain)}


def summary(record: dict) -> str:
    """The line ``loop train`` logs about the check."""
    views = ", ".join(record["views"])
    head = (f"views checked on {record['frames']} validation frames: mAP "
            f"{record['alone_mAP']:.3f} on each frame alone, {record['views_mAP']:.3f} also seen "
            f"{views} ({record['gain']:+.3f}")
    if record["kept"]:
        return (f"{head} >= {record['min_gain']:g}): kept, at {len(record['views']) + 1}x the "
                f"detector's time (+wrapper.views=[] at prediction for the frame alone)")
    return (f"{head} < train.views_min_gain {record['min_gain']:g}): the model runs on the frame "
            f"alone (+wrapper.views=[{','.join(record['views'])}] at prediction to use them)")


def note(views: Sequence[str], check: dict | None) -> str:
    """The line ``loop predict`` prints about the views each image is also seen in: ``views``
    the predictor's, ``check`` the checkpoint's ``views_check`` record (``None`` without one)."""
    if views:
        why = ""
        if check and check.get("kept") and list(check["views"]) == list(views):
            why = f" (validation mAP {check['gain']:+.3f} with them)"
        return (f"views: each image also seen {', '.join(views)} (wrapper.views){why}, its boxes "
                f"fused: {len(views) + 1}x the detector's time; +wrapper.views=[] for the image "
                f"alone")
    if check and not check.get("kept"):
        return (f"views: each image alone: its views ({', '.join(check['views'])}) added "
                f"{check['gain']:+.3f} validation mAP at training, under "
                f"{check['min_gain']:g}; +wrapper.views=[{','.join(check['views'])}] to use them")
    return "views: each image alone (wrapper.views=[])"


def training_overrides(overrides: dict | None, check: dict | None) -> dict:
    """The wrapper options that a caller which trained the model (``loop compare``) evaluates it
    with: ``overrides`` (its whole wrapper config, the one the training ran with) less their
    ``views`` when those are the views the training's check decided on (``check``, the
    checkpoint's ``views_check``): the checkpoint's views then rule, as they do for ``loop
    predict``. Other views than the check's still override it."""
    out = dict(overrides or {})
    if check and "views" in out and list(out["views"]) == list(check["views"]):
        del out["views"]
    return out
