"""How each cost grows with its work, as one PNG plot (``bench/results/scaling.png``).

* ``iou_matrix``: seconds vs number of boxes N (N x N random boxes);
* ``evaluate``: seconds for a 477-frame scene vs boxes per image;
* labelling: milliseconds per frame vs video length (should stay flat: streaming, keyframes);
* generator: milliseconds per rendered frame vs image size.
"""

from __future__ import annotations

import time

import numpy as np

from bench.bench_evaluation import _best_of, synth_scene
from bench.bench_labeling import _scenes, run_scene
from bench.harness import RESULTS_DIR, benchmark


def _random_boxes(rng, n):
    return np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n),
                            rng.uniform(10, 80, n), rng.uniform(10, 80, n),
                            rng.uniform(0, 2 * np.pi, n)])


def _iou_curve(sizes, repeats):
    from loop_core.geometry import iou_matrix

    rng = np.random.default_rng(0)
    out = []
    for n in sizes:
        a, b = _random_boxes(rng, n), _random_boxes(rng, n)
        out.append(_best_of(repeats, lambda: iou_matrix(a, b))[0])
    return out


def _eval_curve(per_image, frames, repeats):
    from loop_core.evaluation import evaluate

    rng = np.random.default_rng(0)
    out = []
    for k in per_image:
        gts, preds = synth_scene(rng, frames, k)
        out.append(_best_of(repeats, lambda: evaluate(gts, preds, 12))[0])
    return out


def _label_curve(lengths):
    _, video = next(_scenes(["wood"], 1, max(lengths)))
    return [1e3 * run_scene(video, n)["cpu"] / n for n in lengths]


def _render_curve(sizes, frames):
    from loop_core.synth import Camera, Table, make_layout

    layout = make_layout(np.random.default_rng(0))
    out = []
    for w in sizes:
        h = w * 3 // 4
        table = Table(layout, "wood", px_per_mm=w / 640 * 1.25 * 1.3,
                      extent_mm=(-400, -300, 400, 300))
        cam = Camera.nominal(w, h, height_mm=480.0)
        table.render(cam)  # warm-up
        t0 = time.perf_counter()
        for t in range(frames):
            table.render(cam.with_pose(yaw=0.05 * t))
        out.append(1e3 * (time.perf_counter() - t0) / frames)
    return out


@benchmark("scaling", "how each cost grows with its work: IoU matrix vs boxes, evaluation vs "
                      "boxes per image, labelling vs video length, rendering vs image size (PNG)")
def scaling(quick: bool) -> dict:
    import cv2

    cv2.setNumThreads(1)
    iou_n = [50, 100] if quick else [100, 250, 500, 1000, 2000]
    per_image = [6, 12] if quick else [6, 12, 24, 48, 96]
    lengths = [10, 20] if quick else [50, 100, 200, 477]
    sizes = [320, 640] if quick else [320, 640, 960, 1280]
    curves = {
        "iou_matrix_s": (iou_n, _iou_curve(iou_n, 1 if quick else 3), "boxes N (N x N)"),
        "evaluate_s": (per_image, _eval_curve(per_image, 20 if quick else 477, 1 if quick else 2),
                       "boxes per image (477 frames)"),
        "label_ms_per_frame": (lengths, _label_curve(lengths), "video length (frames)"),
        "render_ms_per_frame": (sizes, _render_curve(sizes, 5 if quick else 40), "image width (px)"),
    }
    figures = {f"{name}@{x}": round(float(y), 5) for name, (xs, ys, _) in curves.items()
               for x, y in zip(xs, ys)}
    if not quick:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(10, 7))
        for i, (name, (xs, ys, label)) in enumerate(curves.items()):
            ax = fig.add_subplot(2, 2, i + 1)
            ax.plot(xs, ys, "o-")
            ax.set_xlabel(label)
            ax.set_ylabel(name.replace("_", " "))
            ax.grid(alpha=0.3)
        fig.tight_layout()
        RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        fig.savefig(RESULTS_DIR / "scaling.png", dpi=110)
        figures["plot"] = "bench/results/scaling.png"
    return figures
