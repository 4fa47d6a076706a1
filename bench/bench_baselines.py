"""Handcrafted baselines (SIFT, BOLD; paper section 4.D): accuracy on the demo data's held-out
Simple scene, the tuning on training scenes that fixed their configs, and runtime per frame.

* ``baselines_simple``: templates from the *training* scenes' first frames, predictions on every
  ``frame_step``-th frame of the held-out Simple scene, scored with
  :func:`loop_core.evaluation.evaluate` (the paper's protocol); per-class F-score and AP, group
  rows (Textured / Untextured / global). The full paper-style table (P, R, F, IoU, OIoU per
  class) is printed and written to ``bench/results/baselines_simple.md``.
* ``baselines_tuning``: the small grid searched for each baseline on *training* frames (frames
  that are not template frames), never on the held-out scenes; the chosen values are the
  baselines' defaults (``loop_sift.baseline.CONFIG``, ``loop_bold.baseline.CONFIG``).
* ``baselines_runtime``: wall time per 640x480 frame of ``predict`` (features + matching +
  voting + RANSAC + NMS), both baselines measured in the same run on the same frames.

The demo data is read from ``data/demo`` (the ``demo`` dataset preset); if it is missing it is
generated first with ``loop synth`` (the tabletop generator).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from bench.harness import RESULTS_DIR, benchmark

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "data" / "demo"
VISIBILITY = 0.5  # ground truths at least this visible are counted (as for the LOOP detectors)


def demo_dataset():
    """The demo dataset (``loop synth`` first: it generates ``data/demo`` when missing and
    regenerates scenes made by an older generator; complete scenes are skipped)."""
    from loop_core.data.formats.native import read_dataset

    loop = Path(sys.executable).with_name("loop")
    subprocess.run([str(loop), "synth", "progress=false"], cwd=ROOT, check=True)
    return read_dataset(DEMO)


def factories() -> dict:
    from loop_bold.baseline import CONFIG as BOLD, build_bold
    from loop_sift.baseline import CONFIG as SIFT, build_sift

    return {"sift": (build_sift, SIFT), "bold": (build_bold, BOLD)}


def frames_of(dataset, scenes: list[str], step: int, skip_first: bool = False):
    """``(images, gts)`` of every ``step``-th frame of ``scenes`` (from frame ``step`` when
    ``skip_first``: the first frame is a template frame)."""
    if not scenes:
        raise SystemExit(f"no scene to evaluate in {dataset.root}; is it the demo dataset?")
    images, gts = [], []
    for name in scenes:
        frames = dataset.scene(name).frames
        for frame in frames[(step if skip_first else 0)::step]:
            img = cv2.imread(str(dataset.image_path(frame)), cv2.IMREAD_COLOR)
            if img is None:
                raise FileNotFoundError(f"{dataset.image_path(frame)}: unreadable image")
            vis = frame.visible(VISIBILITY)
            images.append(img)
            gts.append({"obb": vis.obb, "cls": vis.cls})
    return images, gts


def run_baseline(name: str, dataset, images, gts, overrides=None):
    """Fit ``name`` on ``dataset``'s training scenes, predict ``images``, evaluate."""
    from loop_core.evaluation import class_table_kwargs, evaluate

    factory, config = factories()[name]
    detector = factory(dataset.num_classes, {**config, **(overrides or {})})
    detector.fit(dataset)
    start = time.perf_counter()
    preds = detector.predict(images)
    seconds = time.perf_counter() - start
    result = evaluate(gts, preds, **class_table_kwargs(dataset.classes))
    return result, seconds / max(1, len(images)), detector


def _r(v):
    return None if v is None else round(float(v), 3)


@benchmark("baselines_simple", "SIFT and BOLD on the demo data's held-out Simple scene "
           "(templates from training scenes; paper protocol, per-class F and AP)")
def simple(quick: bool) -> dict:
    from loop_core import report

    dataset = demo_dataset()
    images, gts = frames_of(dataset, dataset.split().get("simple", []), 40 if quick else 4)
    if quick:
        images, gts = images[:2], gts[:2]
    results, figures = {}, {"frames": len(images)}
    for name in ("sift", "bold"):
        result, per_frame, _ = run_baseline(name, dataset, images, gts)
        results[name.upper()] = result
        for group in ("Textured", "Untextured", "global"):
            row = result["groups"][group]
            for metric in ("precision", "recall", "fscore", "oiou"):
                figures[f"{name}.{group}.{metric}"] = _r(row[metric])
        figures[f"{name}.mAP"] = _r(result["mAP"])
        for row in result["per_class"]:
            figures[f"{name}.F.{row['name']}"] = _r(row["fscore"])
    table = report.to_markdown(report.metrics_table(results))
    print(table)
    if not quick:
        report.write_text(RESULTS_DIR / "baselines_simple.md", table + "\n")
    return figures


#: Tuning protocol (training scenes only): templates from the first frames of the training
#: scenes *not* in TUNE_SCENES, predictions on every 15th frame of TUNE_SCENES (one scene of
#: each light family; clutter is the Hard scene's family and is left to the templates), so the
#: templates never come from the scene they are scored on, as on the held-out scenes.
TUNE_SCENES = ["wood_00", "homogeneous_01", "black_01"]

#: The grid: one axis at a time around each baseline's defaults.
GRID = {
    "sift": {"ratio": [0.7, 0.9], "min_inliers": [5, 6], "hough_angle_deg": [20.0, 45.0],
             "ransac_px": [2.0, 6.0], "sift_contrast_threshold": [0.015, 0.03]},
    "bold": {"ratio": [0.95, 1.0], "min_inliers": [5], "ransac_px": [6.0, 8.0],
             "bold_k": [[3, 6, 10], [5, 10]], "bold_min_contrast": [0.0, 10.0],
             "bold_upscale": [1.0]},
}


@benchmark("baselines_tuning", "the grid searched for SIFT and BOLD on training scenes, "
           "templates from the other training scenes (global F-score; never the held-out scenes)")
def tuning(quick: bool) -> dict:
    dataset = demo_dataset()
    train = dataset.split().get("train", [])
    tune = [n for n in TUNE_SCENES if n in train]
    templates = dataset.subset([n for n in train if n not in tune])
    images, gts = frames_of(dataset, tune, 60 if quick else 15, skip_first=True)
    if quick:
        images, gts = images[:1], gts[:1]
    figures = {"frames": len(images), "tune_scenes": ",".join(tune)}
    for name, grid in GRID.items():
        settings = [({}, "default")] + [({key: v}, f"{key}={'-'.join(map(str, v)) if isinstance(v, list) else v}")
                                        for key, values in grid.items() for v in values]
        for over, label in settings[: 1 if quick else None]:
            res, _, _ = run_baseline(name, templates, images, gts, over)
            g = res["groups"]
            figures[f"{name}.{label}.F"] = _r(g["global"]["fscore"])
            figures[f"{name}.{label}.F_untextured"] = _r(g["Untextured"]["fscore"])
        if quick:
            break
    return figures


@benchmark("baselines_runtime", "SIFT and BOLD predict() time per 640x480 frame (templates of "
           "the 12 demo parts), same frames, same run")
def runtime(quick: bool) -> dict:
    dataset = demo_dataset()
    images, _ = frames_of(dataset, dataset.split().get("simple", []), 40 if quick else 8)
    images = [cv2.resize(im, (640, 480)) if im.shape[:2] != (480, 640) else im for im in images]
    if quick:
        images = images[:1]
    figures = {"frames": len(images), "resolution": "640x480"}
    for name, (factory, config) in factories().items():
        det = factory(dataset.num_classes, config).fit(dataset)
        det.predict(images[:1])  # warm-up
        times, feats = [], []
        for im in images:
            start = time.perf_counter()
            det.predict([im])
            times.append(time.perf_counter() - start)
            feats.append(len(det.extractor(im)))
        figures[f"{name}.ms_per_frame_median"] = round(1000 * float(np.median(times)), 1)
        figures[f"{name}.ms_per_frame_mean"] = round(1000 * float(np.mean(times)), 1)
        figures[f"{name}.features_per_frame"] = int(np.median(feats))
        figures[f"{name}.template_features"] = int(len(det.templates.features))
    figures["bold_over_sift_time"] = round(figures["bold.ms_per_frame_median"]
                                           / max(figures["sift.ms_per_frame_median"], 1e-9), 3)
    return figures
