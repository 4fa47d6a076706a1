"""Frames written per second by the tabletop generator at 640x480 (goal: >= 100/s on 2 cores)."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from bench.harness import benchmark


def _stage_times(video, n: int) -> dict:
    """Per-frame milliseconds of each stage, in this process."""
    import numpy as np

    from loop_core.synth.nuisance import add_noise, apply_gain, encode_jpeg

    t_render = t_nuis = t_jpeg = 0.0
    for t in range(n):
        a = time.perf_counter()
        img, _, _ = video.table.render(video.path.camera(t), video.pose_track[t])
        b = time.perf_counter()
        img = add_noise(apply_gain(video.lens(img, t), video.gains[t]), video.bank,
                        np.random.default_rng(t))
        c = time.perf_counter()
        encode_jpeg(img, 90)
        d = time.perf_counter()
        t_render, t_nuis, t_jpeg = t_render + b - a, t_nuis + c - b, t_jpeg + d - c
    return {"render_ms": 1e3 * t_render / n, "lens_and_nuisances_ms": 1e3 * t_nuis / n,
            "jpeg_ms": 1e3 * t_jpeg / n}


@benchmark("synth_frames_per_s", "tabletop generator: frames written per second at 640x480 "
                                 "(the demo preset end to end, pool over scenes), and per stage")
def synth_frames_per_s(quick: bool) -> dict:
    return _frames_per_s(quick, realism=True)


@benchmark("synth_frames_per_s_plain", "the same with every realism effect off (the renderer "
                                       "before synth.realism), for the cost of the effects")
def synth_frames_per_s_plain(quick: bool) -> dict:
    return _frames_per_s(quick, realism=False)


def _frames_per_s(quick: bool, realism: bool) -> dict:
    import dataclasses

    from loop_core.synth import build_scene, generate, plan_scenes
    from loop_core.synth.generate import render_chunk
    from loop_core.synth.presets import preset_params
    from loop_core.synth.realism import RealismConfig

    # the demo preset (conf/dataset/demo.yaml: 9 scenes x 110 frames at 640x480), whole
    params = preset_params("demo")
    if not realism:
        params = dataclasses.replace(params, realism=RealismConfig())
    if quick:
        params = dataclasses.replace(params, frames=10, scenes={"wood": 1},
                                     held_out={"simple": None, "hard": None})
    frames = params.frames
    specs = plan_scenes(params)
    with tempfile.TemporaryDirectory() as tmp:
        # one process, one scene: build once, then frames (render + nuisances + JPEG + write)
        a = time.perf_counter()
        video = build_scene(specs[-1], params)
        build_s = time.perf_counter() - a
        stages = _stage_times(video, min(frames, 40))
        import cv2

        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # as in a pool worker: one core
        render_chunk(specs[-1], params, str(Path(tmp) / "one"), 0, 1)  # builds (cached) the scene
        a, cpu = time.perf_counter(), time.process_time()
        render_chunk(specs[-1], params, str(Path(tmp) / "one"), 1, frames)
        one = (frames - 1) / (time.perf_counter() - a)
        cpu_ms = 1e3 * (time.process_time() - cpu) / (frames - 1)
        cv2.setNumThreads(threads)
        figures = {"frames_per_s_one_process": one, "cpu_ms_per_frame": cpu_ms,
                   "frames_per_cpu_s": 1e3 / cpu_ms, "scene_build_s": build_s, **stages,
                   "load_avg_1min": os.getloadavg()[0]}
        if not quick:
            a = time.perf_counter()
            ds = generate(params, Path(tmp) / "pool", "bench", workers=0, progress=False)
            total = sum(len(s) for s in ds.scenes)
            wall = time.perf_counter() - a
            size = sum(p.stat().st_size for p in (Path(tmp) / "pool").rglob("*.jpg"))
            figures = {"synth_frames_per_s": total / wall, "frames": total,
                       "workers": os.cpu_count(), "wall_s": wall,
                       "kb_per_frame": size / total / 1024, **figures}
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in figures.items()}
