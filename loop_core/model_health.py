"""Is a trained model good enough to use? One judgement from what its checkpoint records, for
``loop train`` (at the end) and ``loop predict`` (before the first image) to say the same thing.

A checkpoint's ``meta`` carries its validation's F-maximising threshold (``score_threshold``:
``value``, ``fscore``, ``precision``, ``recall``, ``epoch``; written by :mod:`loop_core.train`)
and its schedule (``schedule``: ``epochs`` planned, ``train_frames``, ``val_frames``). A model is
**weak** when

* its validation found no part right (no stored threshold), or
* its validation F-score is under :data:`WEAK_FSCORE`, or
* the best threshold is at most :data:`LOW_THRESHOLD`: its scores do not separate right
  detections from wrong ones, so every detection is kept.

The validation frames are every fifth frame of the training videos: a weak validation is a
floor for what the model does on a new table, not a ceiling. The advice names what helps:
more labelled frames and tables, and a longer schedule when training was cut short.
"""

from __future__ import annotations

#: validation F-score under which a model is called weak
WEAK_FSCORE = 0.8
#: a best validation threshold at or under this means the scores do not separate right from wrong
LOW_THRESHOLD = 0.02


def problems(meta: dict) -> list[str]:
    """What is wrong with the model of ``meta`` (a checkpoint's meta), as short phrases; empty
    when nothing is."""
    stored = meta.get("score_threshold") or {}
    found = []
    if "value" not in stored:
        return ["its validation found no part right"]
    f = float(stored.get("fscore", 0.0))
    if f < WEAK_FSCORE:
        where = ("validation F-score on tables it never saw (its validation frames' parts moved "
                 "onto new tables)" if stored.get("source") == "other tables"
                 else "validation F-score")
        found.append(f"its {where} is {f:.2f} (precision "
                     f"{float(stored.get('precision', 0.0)):.2f}, recall "
                     f"{float(stored.get('recall', 0.0)):.2f}; under {WEAK_FSCORE:g})")
    if float(stored["value"]) <= LOW_THRESHOLD:
        found.append(f"its best validation threshold is score >= {float(stored['value']):g}: "
                     f"its scores do not tell right detections from wrong ones, so every "
                     f"detection is kept")
    return found


def advice(meta: dict, epochs_done: int | None = None) -> list[str]:
    """What to do about a weak model: the remedies that apply to how it was trained."""
    schedule = meta.get("schedule") or {}
    planned = schedule.get("epochs")
    epoch = epochs_done if epochs_done is not None else (meta.get("score_threshold") or {}).get("epoch")
    out = []
    if planned and epoch and int(epoch) < int(planned):
        out.append(f"train longer: this model is from epoch {epoch} of the {planned} planned "
                   f"(a larger train.time_budget_min, or train.epochs=auto with "
                   f"train.schedule_on=steps, and resume=true continues it)")
    frames = schedule.get("train_frames")
    out.append("label more frames: a second or third video of the parts, each on another table "
               "and under other light (`loop label`), then train on all of them"
               + (f" (this model saw {frames} training frames)" if frames else ""))
    out.append("check it on frames of a table it never saw: `loop eval checkpoint=... "
               "dataset.root=... scenes=[...]`")
    return out


def warning(meta: dict, epochs_done: int | None = None) -> str | None:
    """The multi-line warning for a weak model, or ``None`` for a model that is not weak."""
    found = problems(meta)
    if not found:
        return None
    other = (meta.get("score_threshold") or {}).get("source") == "other tables"
    caveat = ("Those tables are made from the validation frames, so a real new table may differ"
              if other else "The validation frames come from the training videos, so on another "
              "table expect less")
    lines = ["WARNING: this model is weak: " + "; ".join(found) + f". {caveat}. What helps:"]
    lines += [f"  - {a}" for a in advice(meta, epochs_done)]
    return "\n".join(lines)
