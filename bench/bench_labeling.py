"""Video auto-labelling (issue 5, paper section 3.C) on the tabletop generator's videos.

Each scene is a full Rotate-and-Lift video (477 frames at 640x480 by default, the paper's
length) rendered by ``loop_core.synth`` with its nuisances (exposure drift, motion blur, noise,
JPEG); frame 0's ground truth is the hand label, every other frame is propagated and compared
with the generator's exact ground truth. Figures per background family:

* ``mean_iou``: mean polygon IoU of the accepted labels (boxes at least partly in view);
* ``pct_boxes_iou_below_0.8``: % of those boxes with IoU < 0.8;
* ``corner_err_last_px``: mean corner distance at the last frame (parts in view), pixels;
* ``pct_frames_accepted``;
* ``fps_cpu``: frames per CPU-second of the labeller alone (single-threaded OpenCV; decoding and
  rendering excluded), the load-independent speed; ``fps_wall`` the same in wall time, which
  depends on what else runs on the machine.

Two hypothesis-breaking scenes check the summary warnings: a tilted camera and a part that
slides mid-video.
"""

from __future__ import annotations

import time

import numpy as np

from bench.harness import benchmark

FAMILIES = ("homogeneous", "wood", "black", "clutter")


def _decoded(video, t: int):
    import cv2

    res = video.frame(t)
    return cv2.imdecode(np.frombuffer(res.jpeg, np.uint8), cv2.IMREAD_COLOR), res


def run_scene(video, n: int, options: dict | None = None) -> dict:
    """Label one generated scene and score it against its ground truth."""
    from loop_core.geometry import iou_pairs, obb_to_corners
    from loop_core.labeling import Options, Propagator, summarize

    opts, rules = Options.from_kwargs(**(options or {}))
    frame0, res0 = _decoded(video, 0)
    c0, w0 = time.process_time(), time.perf_counter()
    tracker = Propagator(frame0, res0.obb, res0.cls, opts, rules)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    records = [tracker.first_record]
    ious, accepted, last = [], 1, None
    for t in range(1, n):
        frame, res = _decoded(video, t)
        c0, w0 = time.process_time(), time.perf_counter()
        boxes, rec = tracker.step(frame)
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        records.append(rec)
        if boxes is None:
            continue
        accepted += 1
        seen = res.visibility > 0
        ious.append(iou_pairs(boxes[seen], res.obb[seen]))
        last = (t, boxes, res)
    ious = np.concatenate(ious) if ious else np.zeros(0)
    corner = float("nan")
    if last is not None:
        t, boxes, res = last
        seen = res.visibility > 0
        corner = float(np.linalg.norm(obb_to_corners(boxes[seen]) - obb_to_corners(res.obb[seen]),
                                      axis=2).mean())
    summary = summarize(records)
    return {"ious": ious, "accepted": accepted, "frames": n, "corner_last": corner,
            "last_index": last[0] if last else -1, "cpu": cpu, "wall": wall,
            "warnings": summary["warnings"], "reasons": summary["rejection_reasons"]}


def _scenes(families, per_family: int, frames: int, seed: int = 0, short: bool = False,
            **breaks):
    """Generated scenes; ``short`` slows the camera so a few frames make a plausible video."""
    from loop_core.synth.camera import PathConfig
    from loop_core.synth.presets import BreakConfig, SynthParams, plan_scenes
    from loop_core.synth.scenes import build_scene

    path = PathConfig(turns=(0.05, 0.08), lift=(0.95, 1.05)) if short else PathConfig()
    params = SynthParams(seed=seed, frames=frames, scenes={f: per_family for f in families},
                         held_out={}, path=path, breaks=BreakConfig(**breaks))
    for spec in plan_scenes(params):
        yield spec, build_scene(spec, params)


@benchmark("labeling", "ORB propagation of frame-0 labels over generated Rotate-and-Lift videos, "
                       "per background family")
def bench_labeling(quick: bool) -> dict:
    import cv2

    cv2.setNumThreads(1)
    frames = 30 if quick else 477
    per_family = 1 if quick else 2
    families = FAMILIES[1:2] if quick else FAMILIES
    figures: dict = {"frames_per_video": frames, "videos_per_family": per_family,
                     "resolution": "640x480"}
    all_ious, cpu, wall, n_frames = [], 0.0, 0.0, 0
    by_family: dict[str, list[dict]] = {}
    for spec, video in _scenes(families, per_family, frames, short=quick):
        r = run_scene(video, frames)
        by_family.setdefault(spec.family, []).append(r)
        print(f"  {spec.name}: IoU {r['ious'].mean():.4f}, accepted {r['accepted']}/{frames}, "
              f"corner {r['corner_last']:.2f} px, {frames / r['cpu']:.0f} fps cpu, "
              f"rejected {r['reasons']}, warnings {r['warnings']}", flush=True)
    for fam, rows in by_family.items():
        ious = np.concatenate([r["ious"] for r in rows])
        acc = sum(r["accepted"] for r in rows)
        tot = sum(r["frames"] for r in rows)
        c = sum(r["cpu"] for r in rows)
        w = sum(r["wall"] for r in rows)
        figures[f"{fam}.mean_iou"] = round(float(ious.mean()), 4)
        figures[f"{fam}.pct_boxes_iou_below_0.8"] = round(100 * float((ious < 0.8).mean()), 3)
        figures[f"{fam}.corner_err_last_px"] = round(float(np.mean([r["corner_last"]
                                                                     for r in rows])), 3)
        figures[f"{fam}.pct_frames_accepted"] = round(100 * acc / tot, 2)
        figures[f"{fam}.fps_cpu"] = round(tot / c, 1)
        figures[f"{fam}.fps_wall"] = round(tot / w, 1)
        figures[f"{fam}.warnings"] = sum(len(r["warnings"]) for r in rows)
        all_ious.append(ious)
        cpu, wall, n_frames = cpu + c, wall + w, n_frames + tot
    ious = np.concatenate(all_ious)
    figures["all.mean_iou"] = round(float(ious.mean()), 4)
    figures["all.pct_boxes_iou_below_0.8"] = round(100 * float((ious < 0.8).mean()), 3)
    figures["all.fps_cpu"] = round(n_frames / cpu, 1)
    figures["all.fps_wall"] = round(n_frames / wall, 1)
    if not quick:
        n_break = 160
        for label, breaks in (("tilt_10deg", {"tilt_deg": 10.0}),
                              ("moved_part", {"move_part": True, "move_frames": 8})):
            spec, video = next(_scenes(("clutter",), 1, n_break, seed=1, **breaks))
            r = run_scene(video, n_break, {"homography_every": 2})
            kind = "camera tilted" if label.startswith("tilt") else "part "
            figures[f"break.{label}.warned"] = any(kind in w for w in r["warnings"])
            figures[f"break.{label}.mean_iou"] = round(float(r["ious"].mean()), 4)
            print(f"  break {label}: warnings {r['warnings']}", flush=True)
    return figures
