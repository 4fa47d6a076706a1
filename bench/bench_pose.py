"""The pose stage (issue 15): pose errors of the true positives with the stage off and on.

Same checkpoint, same frames (the demo's held-out Simple and Hard scenes, every 2nd frame): the
detector's coarse poses (``wrapper.pose.enabled=false``) against the pose stage with each way of
handling a failed fit (``on_fail: keep | lower | drop``), ``drop`` without aligning from the
detection's own pose (``search_only``: ``own_start: false``), and SIFT beside them. Per scene:
heading flips, median heading and centre errors of the true positives, their mean IoU, global
F-score and mAP, and the stage's cost per detection and per frame. The model is the demo's
LOOP_10 (``runs/demo/methods/loop_10/best.ckpt``, written by ``make demo``; a checkpoint trained
before the pose stage existed gets its templates from the demo labels first) or the file named
by ``LOOP_POSE_CHECKPOINT``; the benchmark exists only when it does.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = Path(os.environ.get("LOOP_POSE_CHECKPOINT",
                                 ROOT / "runs/demo/methods/loop_10/best.ckpt"))
DEMO = Path(os.environ.get("LOOP_POSE_DEMO", ROOT / "runs/demo"))
DATASET = Path(os.environ.get("LOOP_POSE_DATASET", ROOT / "data/demo"))
VARIANTS = {
    "off": {"pose": {"enabled": False}},
    "keep": {"pose": {"enabled": True, "on_fail": "keep"}},
    "lower": {"pose": {"enabled": True, "on_fail": "lower"}},
    "drop": {"pose": {"enabled": True, "on_fail": "drop"}},
    # the ablation of ``own_start``: drop, aligned from the search's starts only
    "search_only": {"pose": {"enabled": True, "on_fail": "drop", "own_start": False}},
    # the ablation of ``length_start``: drop, no start at the part's labelled length
    "no_length_start": {"pose": {"enabled": True, "on_fail": "drop", "length_start": 0.0}},
}
POSE_FIGURES = ("flip_rate", "median_heading_deg", "median_centre_px", "mean_iou")


def pose_table(result: dict, per_part: bool = False) -> dict:
    """The figures of one evaluation: pooled pose errors, global F, mAP (and, with
    ``per_part``, each part's flip rate among its true positives)."""
    pose = result["pose"]["global"]
    out = {k: (round(pose[k], 4) if pose[k] is not None else None) for k in POSE_FIGURES}
    out["fscore"] = round(result["groups"]["global"]["fscore"], 4)
    out["mAP"] = round(result["mAP"], 4)
    out["tp"] = pose["tp"]
    if per_part:
        for name, row in zip(result["class_names"], result["pose"]["per_class"]):
            if row["tp"]:
                out[f"flips.{name}"] = round(row["flip_rate"], 3)
    return out


def ensure_pose_stage(checkpoint: Path, labels_root: Path) -> Path:
    """``checkpoint`` itself when it carries templates, else a copy with templates learnt from
    the labels it was trained on (``runs/demo/labels``)."""
    from loop_core.model_io import read_checkpoint

    if "pose" in read_checkpoint(checkpoint):
        return checkpoint
    from loop_core.data.formats.native import read_dataset
    from loop_core.train import add_to_checkpoint

    out = checkpoint.with_name(checkpoint.stem + ".pose.ckpt")
    if not out.is_file():
        add_to_checkpoint(checkpoint, read_dataset(labels_root), out)
    return out


if CHECKPOINT.is_file() and (DATASET / "dataset.yaml").is_file():
    @benchmark("pose_stage", "pose stage off vs on (keep / lower / drop a failed fit; drop aligned "
                             "from the search only) on the demo "
                             "LOOP_10 model: heading flips, median heading and centre errors and "
                             "mean IoU of the true positives, global F, mAP, cost; SIFT beside")
    def pose_stage(quick: bool) -> dict:
        from loop_core.data.formats.native import read_dataset
        from loop_core.methods import (baseline_predictor, first_frames, loop_predictor,
                                       predict_frames, scene_frames, score)

        dataset = read_dataset(DATASET)
        split = dataset.split()
        every = 20 if quick else 2
        frames = {label: scene_frames(dataset, split[key], 0.5, every)
                  for label, key in (("Simple", "simple"), ("Hard", "hard"))}
        checkpoint = ensure_pose_stage(CHECKPOINT, DEMO / "labels")
        figures = {"checkpoint": str(CHECKPOINT.relative_to(ROOT) if CHECKPOINT.is_relative_to(ROOT)
                                     else CHECKPOINT), "every": every}
        seconds = {}
        for name, over in VARIANTS.items():
            predictor, _ = loop_predictor(checkpoint, wrapper_overrides=over)
            seconds[name], detections = 0.0, 0
            for label, fr in frames.items():
                start = time.perf_counter()
                preds = predict_frames(predictor, dataset, fr)
                seconds[name] += time.perf_counter() - start
                detections += sum(int((p["score"] >= 0.02).sum()) for p in preds)
                for k, v in pose_table(score(dataset, fr, preds), name in ("off", "keep")).items():
                    figures[f"{name}.{label}.{k}"] = v
            n_frames = sum(len(fr) for fr in frames.values())
            figures[f"{name}.ms_per_frame"] = round(1000 * seconds[name] / n_frames, 1)
            if name != "off":
                figures[f"{name}.stage_ms_per_frame"] = round(
                    1000 * (seconds[name] - seconds["off"]) / n_frames, 1)
                figures[f"{name}.stage_ms_per_detection"] = round(
                    1000 * (seconds[name] - seconds["off"]) / max(detections, 1), 2)
        fit = first_frames(dataset, split.get("train", []), 0.5)
        sift = baseline_predictor("sift", None, fit)
        for label, fr in frames.items():
            for k, v in pose_table(score(dataset, fr, predict_frames(sift, dataset, fr))).items():
                figures[f"sift.{label}.{k}"] = v
        return figures
