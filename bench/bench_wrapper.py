"""The ablation that the LOOP wrapper's choices earn their place (issue 6), on a trained model.

Same checkpoint, same frames (the demo's held-out Simple and Hard scenes, every 2nd frame), four
post-processings of the detector's output: LOOP's bin-aware NMS with angle refinement, without
the refinement, with the noisy-or score, and the paper's original NMS per expanded class. The
model is the demo's LOOP_10 (``runs/demo/methods/loop_10/best.ckpt``, written by ``make demo``)
or the file named by ``LOOP_ABLATION_CHECKPOINT``; the benchmark exists only when it does.
"""

from __future__ import annotations

import os
from pathlib import Path

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = Path(os.environ.get("LOOP_ABLATION_CHECKPOINT",
                                 ROOT / "runs/demo/methods/loop_10/best.ckpt"))
DATASET = ROOT / "data/demo"
VARIANTS = {
    "loop": {},
    "no_refine": {"refine": False},
    "noisy_or": {"score": "noisy_or"},
    "paper_nms": {"nms": "per_expanded_class", "refine": False},
}


if CHECKPOINT.is_file() and (DATASET / "dataset.yaml").is_file():
    @benchmark("wrapper_ablation", "LOOP wrapper ablation on the demo LOOP_10 model: bin-aware NMS "
                                   "+ refinement vs no refinement vs noisy-or score vs the paper's "
                                   "per-expanded-class NMS (global precision, F, IoU, OIoU, mAP)")
    def wrapper_ablation(quick: bool) -> dict:
        from loop_core.data.formats.native import read_dataset
        from loop_core.methods import loop_predictor, predict_frames, scene_frames, score

        dataset = read_dataset(DATASET)
        split = dataset.split()
        every = 20 if quick else 2
        frames = {label: scene_frames(dataset, split[key], 0.5, every)
                  for label, key in (("Simple", "simple"), ("Hard", "hard"))}
        figures = {"checkpoint": str(CHECKPOINT.relative_to(ROOT) if CHECKPOINT.is_relative_to(ROOT)
                                     else CHECKPOINT), "every": every}
        for name, over in VARIANTS.items():
            predictor, _ = loop_predictor(CHECKPOINT, wrapper_overrides=over)
            for label, fr in frames.items():
                result = score(dataset, fr, predict_frames(predictor, dataset, fr))
                g = result["groups"]["global"]
                for metric in ("precision", "fscore", "iou", "oiou"):
                    figures[f"{name}.{label}.{metric}"] = round(g[metric], 4)
                figures[f"{name}.{label}.mAP"] = round(result["mAP"], 4)
        return figures
