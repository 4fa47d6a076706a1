"""The box stage (issue 36): what it buys and what it costs, on the Rokey test photographs.

The checkpoint (``LOOP_BOX_CHECKPOINT``, default the transfer benchmark's
``runs/transfer/loop_10/best.ckpt``: a model whose end of training learnt a box stage) predicts
the test shoot once with its own views; then the fused detections are scored as they are, moved
by the stage with one read and with two (``wrapper.boxes.iterations``), and moved without the
class head's rescoring (``class_weight: 0``), each without the pose stage (the stage's own
share). Its time is measured on the same detections: ms per photograph and
per detection on 1 and 2 threads (the median of three passes over the photographs). The benchmark
exists only when the checkpoint carries a box stage and the Rokey data is converted
(``LOOP_TRANSFER_DATA``, default ``data/rokey``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = Path(os.environ.get("LOOP_BOX_CHECKPOINT", ROOT / "runs/transfer/loop_10/best.ckpt"))
DATA = Path(os.environ.get("LOOP_TRANSFER_DATA", ROOT / "data" / "rokey"))


def _has_box_stage(path: Path) -> bool:
    if not path.is_file():
        return False
    from loop_core.model_io import read_checkpoint

    return read_checkpoint(path).get("boxes") is not None


if _has_box_stage(CHECKPOINT) and (DATA / "dataset.yaml").is_file():
    @benchmark("box_stage", "the box stage on the Rokey test photographs: mAP without it, with one "
                            "read and two, without rescoring; ms per photograph and per "
                            "detection on 1 and 2 threads")
    def box_stage(quick: bool) -> dict:
        import numpy as np
        import torch

        from loop_core.data.formats.native import read_dataset
        from loop_core.inference import predict_oriented, read_image
        from loop_core.methods import scene_frames, score
        from loop_core.model_io import load_model

        dataset = read_dataset(DATA)
        frames = scene_frames(dataset, dataset.split()["test"], 0.5, 4 if quick else 1)
        images = [read_image(dataset.image_path(f)) for f in frames]
        model, wrapper, meta = load_model(CHECKPOINT, {"boxes": {"enabled": True}})
        stage, wrapper.boxes = wrapper.boxes, None
        own = predict_oriented(model, wrapper, images, refine=False)
        wrapper.boxes = stage
        figures = {"checkpoint": str(CHECKPOINT.relative_to(ROOT) if CHECKPOINT.is_relative_to(ROOT)
                                     else CHECKPOINT),
                   "photographs": len(frames), "views": ",".join(wrapper.config.views) or "-",
                   "detections_per_photograph": round(float(np.mean([len(p["obb"]) for p in own])), 1),
                   "check": meta.get("box_check", {}).get("gain"),
                   "mAP.detector": round(score(dataset, frames, own)["mAP"], 4)}
        weight = stage.config.class_weight
        for name, reads, rescore in (("reads_1", 1, weight), ("reads_2", 2, weight),
                                     ("reads_1_not_rescored", 1, 0.0)):
            stage.config.iterations, stage.config.class_weight = reads, rescore
            moved = [wrapper.move_boxes(p, im) for p, im in zip(own, images)]
            figures[f"mAP.{name}"] = round(score(dataset, frames, moved)["mAP"], 4)
        stage.config.iterations, stage.config.class_weight = 1, weight
        detections = sum(len(p["obb"]) for p in own)
        before = torch.get_num_threads()
        try:
            for threads in (1, 2):
                torch.set_num_threads(threads)
                passes = []
                for _ in range(1 if quick else 3):
                    started = time.perf_counter()
                    for p, im in zip(own, images):
                        wrapper.move_boxes(p, im)
                    passes.append(time.perf_counter() - started)
                seconds = float(np.median(passes))
                figures[f"ms_per_photograph.{threads}_threads"] = round(1000 * seconds / len(images), 2)
                figures[f"ms_per_detection.{threads}_threads"] = round(1000 * seconds / max(detections, 1), 3)
        finally:
            torch.set_num_threads(before)
        figures["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
        return figures
