"""Benchmark of loop_core.evaluation on a synthesized held-out scene.

A scene like the paper's test scenes: 477 frames of a 640x480 table with 12 parts each (sizes
and symmetry orders of a LOOP-like class table). Predictions are the ground truth with detector
noise (a few pixels, a few degrees), ~4% missed, ~3% turned by half a turn, ~2% of the wrong
class, ~3% duplicated, and one or two false positives per frame, with scores that rank true
detections above most false ones. Everything is synthesized here from a fixed seed.
"""

from __future__ import annotations

import time

import numpy as np

from bench.harness import benchmark
from loop_core.evaluation import OBBEvaluator, evaluate

FRAMES = 477
PARTS = 12
SYMMETRY = [1, 1, 2, 1, 1, 1, 1, 1, 2, 1, 1, 1]
TEXTURED = [False] * 6 + [True] * 6


def synth_scene(rng: np.random.Generator, frames: int, per_image: int,
                width: float = 640.0, height: float = 480.0):
    """Ground truths and noisy predictions for ``frames`` images of ``per_image`` parts each."""
    sizes = np.column_stack([rng.uniform(40, 120, PARTS), rng.uniform(20, 60, PARTS)])
    gts, preds = [], []
    for _ in range(frames):
        cls = np.arange(per_image) % PARTS
        n = per_image
        g = np.column_stack([rng.uniform(0, width, n), rng.uniform(0, height, n),
                             sizes[cls] * rng.uniform(0.97, 1.03, (n, 1)),
                             rng.uniform(0, 2 * np.pi, n)])
        keep = rng.random(n) > 0.04
        p = g[keep].copy()
        pc = cls[keep].copy()
        m = len(p)
        p[:, :2] += rng.normal(0, 2.0, (m, 2))
        p[:, 2:4] *= rng.normal(1.0, 0.03, (m, 2))
        p[:, 4] = np.mod(p[:, 4] + rng.normal(0, np.radians(3), m)
                         + np.pi * (rng.random(m) < 0.03), 2 * np.pi)
        wrong = rng.random(m) < 0.02
        pc[wrong] = rng.integers(0, PARTS, wrong.sum())
        score = np.clip(rng.normal(0.85, 0.1, m), 0.05, 1.0)
        dup = rng.random(m) < 0.03
        p = np.vstack([p, p[dup] + rng.normal(0, 2.0, (dup.sum(), 5)) * [1, 1, 0, 0, 0.05]])
        pc = np.concatenate([pc, pc[dup]])
        score = np.concatenate([score, score[dup] * 0.7])
        fp = rng.integers(1, 3)
        fc = rng.integers(0, PARTS, fp)
        p = np.vstack([p, np.column_stack([rng.uniform(0, width, fp), rng.uniform(0, height, fp),
                                           sizes[fc], rng.uniform(0, 2 * np.pi, fp)])])
        pc = np.concatenate([pc, fc])
        score = np.concatenate([score, rng.uniform(0.05, 0.6, fp)])
        gts.append({"obb": g, "cls": cls})
        preds.append({"obb": p, "cls": pc, "score": score})
    return gts, preds


def _best_of(repeats: int, fn):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


@benchmark("evaluate_scene", "evaluate() on a full held-out scene (477 frames x 12 parts, noisy "
           "predictions with FPs), and its growth with boxes per image")
def evaluate_scene(quick: bool) -> dict:
    rng = np.random.default_rng(0)
    frames = 20 if quick else FRAMES
    repeats = 1 if quick else 5
    kw = dict(num_classes=PARTS, symmetry=SYMMETRY, textured=TEXTURED)
    gts, preds = synth_scene(rng, frames, PARTS)
    seconds, result = _best_of(repeats, lambda: evaluate(gts, preds, **kw))

    def streamed():
        ev = OBBEvaluator(**kw)
        for g, p in zip(gts, preds):
            ev.process([g], [p])
        return ev.evaluate()

    stream_seconds, stream_result = _best_of(repeats, streamed)
    assert stream_result == result, "streaming and functional evaluation disagree"
    figures = {
        "frames": frames,
        "predictions": int(sum(len(p["cls"]) for p in preds)),
        "seconds_scene": round(seconds, 4),
        "ms_per_frame": round(1000 * seconds / frames, 3),
        "seconds_streamed_frame_by_frame": round(stream_seconds, 4),
        "streamed_over_batch_time_ratio": round(stream_seconds / seconds, 2),
        "mAP_of_synth_scene": round(result["mAP"], 4),
        "global_fscore_of_synth_scene": round(result["groups"]["global"]["fscore"], 4),
    }
    sizes = (12, 24) if quick else (12, 48, 192)
    for per_image in sizes:
        g, p = synth_scene(np.random.default_rng(per_image), frames, per_image)
        s, _ = _best_of(repeats, lambda: evaluate(g, p, **kw))
        figures[f"growth_seconds_{per_image}_per_image"] = round(s, 4)
        figures[f"growth_predictions_{per_image}_per_image"] = int(sum(len(x["cls"]) for x in p))
    figures[f"growth_time_ratio_{sizes[-1]}_vs_{sizes[0]}_per_image"] = round(
        figures[f"growth_seconds_{sizes[-1]}_per_image"]
        / figures[f"growth_seconds_{sizes[0]}_per_image"], 2)
    return figures
