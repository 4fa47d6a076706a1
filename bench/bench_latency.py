"""Latency of the pose stage (issue 37): ms per refined detection, the default path (with
``align_many``'s compiled loop, and with its NumPy loop) against the reference one, on synthetic
640x480 frames, where the stage's time goes, and the compiled loop's first call (compiling, and
loading the compiled code from numba's cache).

Each frame has five parts on clutter (a printed part, a plain one with a dark cap, a near-square
one, a round one (symmetry order 0) and a striped bar (order 2)) and one detection per part
with a detector's errors: centre off by ~2 px, heading by ~4 degrees, size by up to 10%, one in
four flipped, the near-square part's one in four a quarter turn off (``one_each``); six of the
frames again with two more, lower-scoring detections of each part with other errors, as the
wrapper's score floor keeps them in evaluation mode (``three_each``); the other six likewise,
with ~2 px and ~5 degrees more error (``three_each_rough``). The templates are learnt
from 16 views of each part, as ``loop train`` learns them from labelled frames. Both paths
refine the same detections (:meth:`loop_core.pose.stage.PoseRefiner.refine`, one call per frame:
the default path searches coarse to fine (each end's headings ranked at quarter resolution, the
best few searched whole, :func:`loop_core.pose.align.search_peaks`), aligns the starts of all
the detections of a part together and does not finish the starts that lose the coarse level,
in ``align_many``'s compiled loop (``compiled``, numba) or its NumPy loop (``numpy``,
``loop_core.pose.align.COMPILED = False``); ``PoseRefiner(reference=True)`` searches every
heading whole and aligns the starts one by one), interleaved so that all see the same
load. The figures: the median over the frames of each
call's time over its detections, on 1 and 2 OpenCV threads; the largest gap between the two
paths' accepted fits; where each path's time goes, per phase (search, coarse level, finer
levels, the rest) and the functions with the most own time (cProfile; process time, on one
thread), on the ``one_each`` frames.

**Whole frames** (``frames.*``, when the demo's model exists: ``runs/demo/methods/loop_10/
best.ckpt`` after ``make demo``, or ``LOOP_LATENCY_CHECKPOINT`` with ``LOOP_LATENCY_DATASET``):
ms per 640x480 frame, batch 1, on 1 and 2 threads (torch, OpenCV and onnxruntime alike), on 20
held-out frames of each of the demo's Simple and Hard scenes, the median of two rounds (each
method over all the frames in turn, as a stream runs it; the second round in the opposite
order of methods): the detector alone
(``wrapper.pose.enabled=false``), the detector + the pose stage, the model exported by
``loop export`` run by onnxruntime + :func:`loop_core.export.postprocess`'s stage
(:func:`loop_core.export.onnx_predictor`), and SIFT; in deployment
mode (the checkpoint's threshold: the stage refines only what ``loop predict`` outputs,
:func:`loop_core.commands.predict.refine_only_output`) and in evaluation mode (every detection
over the wrapper's floor refined); the stage's ms per refined detection (the frames' time with
the stage less without, over the detections it refined); where the stage's time goes on those
frames, on one thread. The stage's threads are OpenCV's (:mod:`loop_core.pose.threads`).
Each method runs two ways: with the checkpoint's own views (``frames.views``: what its
training's views check kept; the keys without a suffix) and the other way (``_one_view``: the
frame alone, for a model that keeps views; ``_views``: the three quarter turns, for one that
runs alone).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
FRAME_CHECKPOINT = Path(os.environ.get("LOOP_LATENCY_CHECKPOINT",
                                       ROOT / "runs/demo/methods/loop_10/best.ckpt"))
FRAME_DATASET = Path(os.environ.get("LOOP_LATENCY_DATASET", ROOT / "data/demo"))
FRAMES_PER_SCENE = 20
W, H = 640, 480
PARTS = ("print", "plain", "square", "disc", "bar")
SYMMETRY = {"print": 1, "plain": 1, "square": 1, "disc": 0, "bar": 2}


def texture(kind: str) -> np.ndarray:
    """A BGR part texture (x along the heading)."""
    if kind == "print":
        tex = np.full((36, 90, 3), (40, 150, 220), np.uint8)
        cv2.putText(tex, "LOOP7", (4, 27), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (20, 20, 20), 2)
        cv2.circle(tex, (80, 10), 5, (200, 30, 30), -1)
    elif kind == "plain":
        tex = np.full((36, 90, 3), (60, 60, 200), np.uint8)
        tex[:, 72:] = (30, 30, 110)
    elif kind == "square":
        tex = np.full((50, 64, 3), (200, 200, 190), np.uint8)
        cv2.rectangle(tex, (6, 8), (40, 20), (40, 40, 40), -1)
        cv2.circle(tex, (50, 36), 7, (60, 60, 160), -1)
    elif kind == "disc":
        tex = np.full((56, 56, 3), (90, 170, 90), np.uint8)
        cv2.circle(tex, (28, 28), 16, (30, 60, 30), 4)
    elif kind == "bar":
        tex = np.full((24, 110, 3), (170, 120, 60), np.uint8)
        for x in (20, 45, 64, 89):
            tex[:, x:x + 4] = (60, 40, 20)
    else:
        raise ValueError(kind)
    return tex


def clutter(rng, width: int = W, height: int = H) -> np.ndarray:
    img = np.full((height, width, 3), 120, np.uint8)
    for _ in range(int(60 * width * height / (320 * 240))):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))),
                          c, -1)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, width)), int(rng.integers(0, height))), c, 2)
    return cv2.GaussianBlur(img, (3, 3), 0)


def paste(img: np.ndarray, tex: np.ndarray, obb: np.ndarray) -> np.ndarray:
    """``tex`` pasted at ``obb`` (the LOOP convention) on ``img`` (float32)."""
    cx, cy, w, h, th = obb
    h0, w0 = tex.shape[:2]
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    A = R @ np.diag([w / w0, h / h0])
    t = np.array([cx, cy]) - A @ np.array([w0 / 2.0, h0 / 2.0])
    size = (img.shape[1], img.shape[0])
    warped = cv2.warpAffine(tex, np.hstack([A, (A @ np.array([0.5, 0.5]) + t - 0.5)[:, None]]),
                            size, flags=cv2.INTER_LINEAR).astype(np.float32)
    mask = cv2.warpAffine(np.ones((h0 * 4, w0 * 4), np.float32),
                          np.hstack([A / 4, (A @ np.array([0.125, 0.125]) + t - 0.5)[:, None]]),
                          size, flags=cv2.INTER_LINEAR)[..., None]
    return img * (1 - mask) + warped * mask


def finish(img: np.ndarray, rng) -> np.ndarray:
    return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


def part_obb(kind: str, cx: float, cy: float, theta: float, scale: float = 1.0) -> np.ndarray:
    h, w = texture(kind).shape[:2]
    return np.array([cx, cy, w * scale, h * scale, theta])


def learn_templates(rng) -> list:
    from loop_core.pose.templates import TemplateConfig, crop_around, gray, learn_part_template

    templates = []
    for kind in PARTS:
        tex, views = texture(kind), []
        for _ in range(16):
            obb = part_obb(kind, rng.uniform(110, 210), rng.uniform(90, 150),
                           rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 1.1))
            img = paste(clutter(rng, 320, 240).astype(np.float32), tex, obb)
            img = finish(img * rng.uniform(0.8, 1.2), rng)
            noisy = obb + np.r_[rng.normal(0, 0.7, 2), 0, 0, rng.normal(0, np.radians(0.5))]
            views.append(crop_around(gray(img), noisy))
        templates.append(learn_part_template(views, TemplateConfig(),
                                             rotation=SYMMETRY[kind] != 0)[0])
    return templates


def frame(rng) -> tuple[np.ndarray, dict]:
    """A 640x480 frame with one of each part on a 3 x 2 grid of places, and the detector's
    detections of them."""
    img = clutter(rng).astype(np.float32)
    places = rng.permutation(6)[:len(PARTS)]
    dets = []
    for c, (kind, place) in enumerate(zip(PARTS, places)):
        cx, cy = 120 + 200 * (place % 3) + rng.uniform(-20, 20), 130 + 220 * (place // 3) + rng.uniform(-20, 20)
        true = part_obb(kind, cx, cy, rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 1.1))
        img = paste(img, texture(kind), true)
        det = true + np.r_[rng.normal(0, 2.0, 2), 0, 0, rng.normal(0, np.radians(4.0))]
        det[2:4] *= rng.uniform(0.9, 1.1)
        if SYMMETRY[kind] == 1 and rng.random() < 0.25:
            det[4] += np.pi
        if kind == "square" and rng.random() < 0.25:
            det[4] += np.pi / 2
        if SYMMETRY[kind] == 0:
            det[4] = 0.0
        dets.append(det)
    pred = {"obb": np.array(dets), "cls": np.arange(len(PARTS)),
            "score": rng.uniform(0.3, 0.95, len(PARTS))}
    return finish(img, rng), pred


def with_duplicates(pred: dict, rng, copies: int = 2) -> dict:
    """``pred`` with ``copies`` more detections of each part, lower-scoring and with other
    errors (centre ~3 px, heading ~6 degrees, size ~5%), as a detector's output kept down to
    the wrapper's score floor has them (evaluation mode): the stage refines them all."""
    k = len(pred["score"])
    obbs, scores = [pred["obb"]], [pred["score"]]
    for c in range(copies):
        jitter = np.c_[rng.normal(0, 3.0, (k, 2)), np.zeros((k, 2)), rng.normal(0, np.radians(6.0), k)]
        obb = pred["obb"] + jitter
        obb[:, 2:4] *= rng.uniform(0.95, 1.05, (k, 1))
        obbs.append(obb)
        scores.append(pred["score"] * rng.uniform(0.05, 0.4, k))
    return {"obb": np.concatenate(obbs), "cls": np.tile(pred["cls"], copies + 1),
            "score": np.concatenate(scores)}


def rougher(pred: dict, rng) -> dict:
    """``pred`` with more of a detector's errors: centre ~2 px and heading ~5 degrees more."""
    out = dict(pred, obb=pred["obb"].copy())
    out["obb"][:, :2] += rng.normal(0, 2.0, (len(out["obb"]), 2))
    out["obb"][:, 4] += rng.normal(0, np.radians(5.0), len(out["obb"]))
    return out


def first_call() -> dict:
    """Seconds of a fresh process's first ``align_many``, ``score_maps`` and ``search_peaks``
    (the compiled loop's entry points): with an empty numba cache (the compilation, paid once
    per machine) and again with the cache it left."""
    import tempfile

    code = ("import time; t = time.perf_counter(); import numpy as np; "
            "from loop_core.pose import align; from loop_core.pose.templates import "
            "learn_part_template, TemplateConfig; rng = np.random.default_rng(0); "
            "views = [(rng.uniform(0, 255, (60, 120)).astype(np.float32), "
            "np.array([60.0, 30.0, 60.0, 24.0, 0.0])) for _ in range(4)]; "
            "tmpl = learn_part_template(views, TemplateConfig())[0]; "
            "img = rng.uniform(0, 255, (240, 320)).astype(np.float32); t0 = time.perf_counter(); "
            "align.align_many(img, tmpl, [[1.0, 0.0, 160.0, 120.0]]); "
            "align.score_maps(img, tmpl, [[1.0, 0.0, 160.0, 120.0]], 8.0); "
            "align.search_peaks(img, tmpl, [[1.0, 0.0, 160.0, 120.0]] * 9, 8.0); "
            "print(time.perf_counter() - t0, t0 - t, align.COMPILED)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("compile", "cached"):
            run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                 text=True, check=True)
            first, setup, compiled = run.stdout.split()
            if compiled != "True":
                return {"first_call": "numba not installed: the NumPy loop"}
            out[f"first_call_s.{label}"] = round(float(first), 2)
    return out


def phase_shares(refiner, frames) -> dict:
    """The share of the stage's process time per phase: the exhaustive search, the coarse level
    of every start, the finer levels of the distinct ones, the rest (the detection's own
    correlation, the frame's grey and anti-aliased copies, NMS)."""
    from loop_core.pose import stage

    spent = {"search": 0.0, "coarse": 0.0, "finish": 0.0}
    real_search, real_align = stage.search, stage.PoseRefiner._align

    def timed_search(*args, **kw):
        start = time.process_time()
        try:
            return real_search(*args, **kw)
        finally:
            spent["search"] += time.process_time() - start

    def timed_align(self, image, template, starts, rotation, levels):
        start = time.process_time()
        try:
            return real_align(self, image, template, starts, rotation, levels)
        finally:
            spent["coarse" if levels == stage.COARSE else "finish"] += time.process_time() - start

    stage.search, stage.PoseRefiner._align = timed_search, timed_align
    try:
        start = time.process_time()
        for img, pred in frames:
            refiner.refine(img, pred)
        total = time.process_time() - start
    finally:
        stage.search, stage.PoseRefiner._align = real_search, real_align
    spent["rest"] = total - sum(spent.values())
    return {k: f"{100 * v / max(total, 1e-9):.0f}%" for k, v in spent.items()}


def profile_shares(refiner, frames, top: int = 5) -> dict:
    """The functions with the largest own process time (cProfile), as shares of the stage's."""
    import cProfile
    import pstats

    prof = cProfile.Profile(time.process_time)
    prof.enable()
    for img, pred in frames:
        refiner.refine(img, pred)
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(v[2] for v in stats.values()) or 1.0
    rows = sorted(stats.items(), key=lambda kv: -kv[1][2])[:top]
    out = {}
    for (path, line, name), v in rows:
        where = name.strip("<>").replace("built-in method ", "") if path == "~" else \
            f"{path.rsplit('/', 1)[-1]}:{name}"
        out[where] = f"{100 * v[2] / total:.0f}%"
    return out


@benchmark("latency", "Pose stage latency: ms per refined detection, the default path (the search "
                      "coarse to fine, search_peaks; the starts "
                      "of every detection of a part aligned together, align_many, in its "
                      "compiled loop and in its NumPy loop; starts that lose the coarse level "
                      "not finished) against the reference one-by-one path, synthetic 640x480 frames with five parts (orders 1, 1, 1, 0, 2), one "
                      "detection each and three each (evaluation mode's duplicates; also with "
                      "rougher errors), 1 and 2 OpenCV threads; the fits' largest gap; each "
                      "path's time by phase and by function; the compiled loop's first call")
def latency(quick: bool) -> dict:
    from loop_core.geometry import angle_difference
    from loop_core.pose.stage import PoseConfig, PoseRefiner

    rng = np.random.default_rng(37)
    templates = learn_templates(rng)
    symmetry = [SYMMETRY[k] for k in PARTS]
    single = [frame(rng) for _ in range(2 if quick else 12)]
    half = len(single) // 2
    sets = {"one_each": single,
            "three_each": [(img, with_duplicates(pred, rng)) for img, pred in single[:half]],
            "three_each_rough": [(img, rougher(with_duplicates(pred, rng), rng))
                                 for img, pred in single[half:]]}
    from loop_core.pose import align as align_module

    compiled = align_module._compiled is not None
    names = ("reference", "numpy") + (("compiled",) if compiled else ())
    paths = {name: PoseRefiner(templates, symmetry, PoseConfig(), reference=name == "reference")
             for name in names}
    fast = names[-1]  # the default path

    def refine(name, img, pred):
        """``paths[name]`` on one frame, with align_many's compiled loop for ``compiled``."""
        align_module.COMPILED = name == "compiled"
        try:
            return paths[name].refine(img, pred)
        finally:
            align_module.COMPILED = compiled
    figures = {"frames": len(single), "frames_three_each": len(sets["three_each"]),
               "frames_three_each_rough": len(sets["three_each_rough"])}
    threads_before = cv2.getNumThreads()
    outputs = {}
    try:
        for threads in ((1,) if quick else (1, 2)):
            cv2.setNumThreads(threads)
            for name in paths:
                refine(name, *single[0])  # warm-up (and the compiled loop loaded)
            for label, frames in sets.items():
                times = {name: [] for name in paths}
                for img, pred in frames:
                    for name in paths:  # interleaved: the same load on all
                        start = time.perf_counter()
                        outputs[name, label, id(img)] = refine(name, img, pred)
                        times[name].append(1000 * (time.perf_counter() - start) / len(pred["score"]))
                for name, ms in times.items():
                    figures[f"{threads}_threads.{label}.{name}.ms_per_detection"] = round(
                        float(np.median(ms)), 2)
                for base in names[:-1]:
                    figures[f"{threads}_threads.{label}.speedup_over_{base}"] = round(
                        float(np.median(times[base]) / np.median(times[fast])), 2)
    finally:
        cv2.setNumThreads(threads_before)
    gaps, same, compared = [], 0, 0
    for label, frames in sets.items():
        for img, _ in frames:
            ref, got = outputs["reference", label, id(img)], outputs[fast, label, id(img)]
            compared += 1
            alike = (np.array_equal(ref["cls"], got["cls"])
                     and np.array_equal(ref["pose_ok"], got["pose_ok"]))
            same += int(alike)
            if alike:
                for a, b in zip(ref["obb"][ref["pose_ok"]], got["obb"][got["pose_ok"]]):
                    gaps.append((float(np.hypot(*(a[:2] - b[:2]))),
                                 float(np.degrees(abs(angle_difference(a[4], b[4])))),
                                 abs(float(b[2] / a[2]) - 1.0)))
    gaps = np.array(gaps) if gaps else np.zeros((1, 3))
    figures["frames_with_the_same_detections_and_decisions"] = f"{same}/{compared}"
    figures["max_centre_gap_px"] = round(float(gaps[:, 0].max()), 4)
    figures["max_heading_gap_deg"] = round(float(gaps[:, 1].max()), 4)
    figures["max_size_gap"] = float(f"{gaps[:, 2].max():.2g}")
    figures["refined"] = int(sum(o["pose_ok"].sum() for (n, label, _), o in outputs.items()
                                 if n == fast and label == "one_each"))
    cv2.setNumThreads(1)  # process time per phase and function: meaningful on one thread
    for name in paths:
        align_module.COMPILED = name == "compiled"
        try:
            for phase, share in phase_shares(paths[name], single[:6]).items():
                figures[f"time.{name}.{phase}"] = share
            for where, share in profile_shares(paths[name], single[:4]).items():
                figures[f"profile.{name}.{where}"] = share
        finally:
            align_module.COMPILED = compiled
    cv2.setNumThreads(threads_before)
    if not quick:
        figures.update(first_call())
    if FRAME_CHECKPOINT.is_file() and (FRAME_DATASET / "dataset.yaml").is_file():
        figures.update(frame_latency(quick))
    else:
        figures["frames"] = f"not measured: no {FRAME_CHECKPOINT} (make demo)"
    return figures


def held_out_images(dataset, scene_names, count: int) -> list:
    """``count`` frames spread over the named scenes, read into memory (BGR uint8)."""
    from loop_core.inference import read_image
    from loop_core.methods import scene_frames

    frames = scene_frames(dataset, scene_names, 0.5)
    picks = np.linspace(0, len(frames) - 1, count).round().astype(int)
    return [read_image(dataset.image_path(frames[i])) for i in picks]


def export_for_latency(checkpoint: Path, folder: Path) -> Path:
    """``loop export`` of ``checkpoint`` to ``folder/<its sha256's first 12>/model.onnx`` (once
    per checkpoint: a rerun on the same one reuses it, another checkpoint is exported anew)."""
    import hashlib

    digest = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()[:12]
    out = Path(folder) / digest / "model.onnx"
    if not (out.is_file() and out.with_name(out.stem + ".loop.json").is_file()):
        out.parent.mkdir(parents=True, exist_ok=True)
        loop = Path(sys.executable).with_name("loop")
        subprocess.run([str(loop), "export", f"checkpoint={checkpoint}", f"out={out}",
                        "check=false"], check=True, capture_output=True, cwd=ROOT)
    return out


def onnx_runs_views(onnx_path: Path, views) -> bool:
    """Whether the exported graph can run ``views`` (``None``: its sidecar's own) exactly."""
    from loop_core.export import graph_views, load_sidecar, sidecar_wrapper

    meta = load_sidecar(onnx_path)
    views = tuple(sidecar_wrapper(meta, pose=False).config.views if views is None else views)
    return graph_views(meta, views) == views


def refined_count(refiner, pred: dict) -> int:
    """The detections of ``pred`` (the detector's, without the stage) that ``refiner`` fits."""
    return int((pred["score"] >= refiner.config.min_score).sum())


def frame_latency(quick: bool) -> dict:
    """The demo model's ms per whole frame (see the module's docstring)."""
    import torch

    from loop_core.commands.predict import refine_only_output
    from loop_core.data.formats.native import read_dataset
    from loop_core.export import onnx_predictor
    from loop_core.methods import baseline_predictor, first_frames, loop_predictor
    from loop_core.wrapper import WrapperConfig

    dataset = read_dataset(FRAME_DATASET)
    split = dataset.split()
    count = 4 if quick else FRAMES_PER_SCENE
    scenes = {"Simple": held_out_images(dataset, split["simple"], count),
              "Hard": held_out_images(dataset, split["hard"], count)}
    onnx_path = export_for_latency(FRAME_CHECKPOINT, ROOT / "runs/latency")
    sift = baseline_predictor("sift", None, first_frames(dataset, split.get("train", []), 0.5))
    figures = {"frames.checkpoint": str(FRAME_CHECKPOINT), "frames.per_scene": count}
    torch_threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    own_views = loop_predictor(FRAME_CHECKPOINT)[0].views
    other_way = ("_one_view", []) if own_views else ("_views", list(WrapperConfig().views))
    figures["frames.views"] = ",".join(own_views) or "-"
    try:
        for threads in ((2,) if quick else (1, 2)):
            torch.set_num_threads(threads)
            cv2.setNumThreads(threads)
            methods, alone_of = {}, {}
            # the checkpoint's own views (its training's views check decided them) and the
            # other way: the frame alone (wrapper.views=[]) for a model that has views, the
            # wrapper's default three quarter turns for one that runs alone; each with and
            # without the stage
            for suffix, views in (("", None), other_way):
                over = {} if views is None else {"views": views}
                alone, meta = loop_predictor(FRAME_CHECKPOINT, batch_size=1,
                                             wrapper_overrides={**over, "pose": {"enabled": False}})
                threshold = float((meta.get("score_threshold") or {}).get("value", 0.0))
                methods[f"detector{suffix}"] = alone_of[suffix] = alone
                # a graph known right only at its traced size cannot run the quarter turns
                # (export.graph_views: the torchvision plugins; yolov3 takes any size)
                runs_onnx = onnx_runs_views(onnx_path, views)
                if not runs_onnx:
                    figures[f"frames.onnx{suffix}"] = "not run: the quarter turns of a graph " \
                                                      "traced at another size"
                for mode in ("deployment", "evaluation"):
                    staged, _ = loop_predictor(FRAME_CHECKPOINT, batch_size=1,
                                               wrapper_overrides=over or None)
                    if mode == "deployment":
                        refine_only_output(staged, threshold)
                    methods[f"{mode}.stage{suffix}"] = staged
                    if runs_onnx:
                        onnx, _ = onnx_predictor(onnx_path, threads=threads, views=views)
                        if mode == "deployment":
                            refine_only_output(onnx, threshold)
                        methods[f"{mode}.onnx_stage{suffix}"] = onnx
                if runs_onnx:
                    onnx_alone, _ = onnx_predictor(onnx_path, threads=threads, views=views)
                    onnx_alone.pose_refiner.config = replace(onnx_alone.pose_refiner.config,
                                                             enabled=False)
                    methods[f"onnx{suffix}"] = onnx_alone
            methods["sift"] = sift
            for name, predict in methods.items():  # warm-up: the compiled loop, the graph
                predict([scenes["Simple"][0]])
            for label, images in scenes.items():
                times = {name: [] for name in methods}
                refined = {(mode, suffix): sum(
                    refined_count(methods[f"{mode}.stage{suffix}"].pose_refiner,
                                  alone_of[suffix]([image])[0]) for image in images)
                    for mode in ("deployment", "evaluation") for suffix in alone_of}
                # each method over all the frames in turn, as a camera's stream runs it (its
                # threads and caches warm), in two rounds of opposite order (a drift in the
                # machine's speed falls on all alike)
                rounds = (list(methods), list(methods)[::-1])
                for order in rounds:
                    for name in order:
                        predict = methods[name]
                        predict([images[0]])
                        for image in images:
                            start = time.perf_counter()
                            predict([image])
                            times[name].append(1000 * (time.perf_counter() - start))
                key = f"frames.{threads}_threads.{label}"
                for name, ms in times.items():
                    figures[f"{key}.{name}.ms_per_frame"] = round(float(np.median(ms)), 1)
                for (mode, suffix), n in refined.items():  # n: the detections refined in one round
                    figures[f"frames.{label}.{mode}.refined_per_frame{suffix}"] = round(
                        n / len(images), 1)
                    for base, staged in (("detector", "stage"), ("onnx", "onnx_stage")):
                        if f"{base}{suffix}" not in times:
                            continue
                        extra = (sum(times[f"{mode}.{staged}{suffix}"])
                                 - sum(times[f"{base}{suffix}"]))
                        figures[f"{key}.{mode}.{staged}_ms_per_detection{suffix}"] = round(
                            extra / max(len(rounds) * n, 1), 2)
                for suffix in alone_of:
                    figures[f"{key}.evaluation_over_sift{suffix}"] = round(
                        float(np.median(times[f"evaluation.stage{suffix}"])
                              / np.median(times["sift"])), 3)
            if threads == 1:  # process time per phase: meaningful on one thread
                refiner = methods["evaluation.stage"].pose_refiner
                alone = alone_of[""]
                coarse = [(image, alone([image])[0]) for image in scenes["Hard"][:8]]
                for phase, share in phase_shares(refiner, coarse).items():
                    figures[f"frames.time.{phase}"] = share
                for where, share in profile_shares(refiner, coarse).items():
                    figures[f"frames.profile.{where}"] = share
    finally:
        torch.set_num_threads(torch_threads)
        cv2.setNumThreads(cv_threads)
    return figures
