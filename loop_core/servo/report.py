"""The servo results as a Markdown table, a plot of the errors over the steps and an image strip."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from loop_core.servo.episode import Episode
from loop_core.synth.parts import PART_NAMES


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def _num(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def markdown_table(summary: dict) -> str:
    """One row per part (and ``overall``); for each law: grasp success, success with the right
    heading, mean steps to converge."""
    laws = list(summary)
    cols = ("success", "right heading", "steps")
    head = ["part"] + [f"{law} {col}" for law in laws for col in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    names = list(dict.fromkeys(n for law in laws for n in summary[law]["parts"]))
    for name in names + ["overall"]:
        row = [f"**{name}**" if name == "overall" else name]
        for law in laws:
            r = summary[law]["overall"] if name == "overall" else summary[law]["parts"].get(name)
            if r is None:
                row += ["-", "-", "-"]
                continue
            mark = " (sym)" if r.get("symmetric_law") else ""
            row += [_pct(r["success"]) + mark, _pct(r["right_heading"]), _num(r["steps_mean"])]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def plot_errors(episodes: dict[str, Sequence[Episode]], path, title: str = "") -> None:
    """Translation error (px) and heading misalignment (degrees, modulo the law's goal) of the
    true target over the steps, one line per run, one column per law (matplotlib Agg PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from loop_core.io import atomic_write_bytes

    laws = list(episodes)
    fig, axes = plt.subplots(2, len(laws), figsize=(5 * len(laws), 6), squeeze=False, sharex=True)
    for j, law in enumerate(laws):
        for ep in episodes[law]:
            colour = "tab:green" if ep.success else "tab:red"
            x = np.arange(len(ep.trace["true_e_t_px"]))
            axes[0, j].plot(x, ep.trace["true_e_t_px"], color=colour, alpha=0.5, lw=1)
            axes[1, j].plot(x, ep.trace["true_heading_deg"], color=colour, alpha=0.5, lw=1)
        axes[0, j].set_title(f"law: {law}")
        axes[0, j].set_ylabel("|e_t| (px)")
        axes[1, j].set_ylabel("heading error (deg)")
        axes[1, j].set_xlabel("control step")
        axes[0, j].set_yscale("symlog", linthresh=1.0)
        axes[1, j].set_ylim(0, 180)
    fig.suptitle(title + "  (green: grasped, red: failed)")
    fig.tight_layout()
    from io import BytesIO

    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def image_strip(episode: Episode, path, count: int = 5, height: int = 180) -> np.ndarray:
    """``count`` frames of a kept run (first, last and evenly between) side by side, each with the
    target's detected OBB and heading arrow, the image centre cross and the step number. Writes
    a PNG at ``path`` and returns the strip (BGR uint8)."""
    import cv2

    from loop_core.draw import draw_obbs
    from loop_core.io import atomic_write_bytes

    if not episode.frames:
        raise ValueError("image_strip: the episode kept no frames (run it with keep_frames=True)")
    n = len(episode.frames)
    picks = sorted(set(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist()))
    tiles = []
    for t in picks:
        image, obs = episode.frames[t]
        canvas = image.copy()
        h, w = canvas.shape[:2]
        if obs is not None:
            draw_obbs(canvas, obs[None], np.array([episode.part]), list(PART_NAMES),
                      colour=(0, 255, 0))
        c = (int(round(w / 2)), int(round(h / 2)))
        cv2.drawMarker(canvas, c, (0, 0, 255), cv2.MARKER_CROSS, max(12, w // 20), 2)
        cv2.line(canvas, (c[0], c[1]), (c[0] + w // 8, c[1]), (0, 0, 255), 1, cv2.LINE_AA)
        label = f"step {t}" + ("" if obs is not None else " (missed)")
        cv2.putText(canvas, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 3)
        cv2.putText(canvas, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 1)
        scale = height / h
        tiles.append(cv2.resize(canvas, (int(round(w * scale)), height),
                                interpolation=cv2.INTER_AREA))
    sep = np.full((height, 4, 3), 255, np.uint8)
    strip = tiles[0]
    for tile in tiles[1:]:
        strip = np.concatenate([strip, sep, tile], axis=1)
    ok, buf = cv2.imencode(".png", strip)
    if not ok:
        raise RuntimeError(f"could not encode the image strip for {path}")
    atomic_write_bytes(path, buf.tobytes())
    return strip


def episode_record(ep: Episode, scene: int) -> dict:
    """A JSON-ready record of one run: its summary and its trace (``nan`` -> ``None``)."""
    trace = {k: [None if not np.isfinite(x) else round(float(x), 4) for x in np.ravel(v)]
             if k != "pose" else np.round(v, 4).tolist() for k, v in ep.trace.items()}
    return {"scene": scene, **ep.summary(), "trace": trace}


def write_outputs(out, result, summary: dict, config: dict, plot_parts: Sequence[str] = ()) -> str:
    """Write ``servo.json`` (config, summary, failure modes, every run), ``servo.md`` (the success
    table and the failure modes, :mod:`loop_core.servo.failures`), ``errors_<part>.png`` per
    plotted part and ``strip.png`` (if a run was kept) under ``out``; return the Markdown of both
    tables."""
    from loop_core.io import atomic_write_json, atomic_write_text
    from loop_core.servo.episode import ServoConfig
    from loop_core.servo.failures import failure_tables, markdown_failures

    out = Path(out)
    n_targets = {law: len(eps) for law, eps in result.episodes.items()}
    runs = {}
    for law, eps in result.episodes.items():
        per_scene = n_targets[law] // max(len(result.scenes), 1)
        # the scene's own index (a cell run on chosen scenes, e.g. [4, 9], keeps their numbers)
        runs[law] = [episode_record(ep, int(result.scenes[i // max(per_scene, 1)]["scene"]))
                     for i, ep in enumerate(eps)]
    servo = config.get("servo") or {}
    failures = failure_tables(result.episodes, float(servo.get("tol_px", ServoConfig.tol_px)),
                              float(servo.get("tol_deg", ServoConfig.tol_deg)))
    table = (markdown_table(summary) + "\nWhy runs fail (share of the runs, "
             "`loop_core.servo.failures`):\n\n" + markdown_failures(failures))
    atomic_write_json(out / "servo.json", {"config": config, "summary": summary,
                                           "failures": failures, "scenes": result.scenes,
                                           "runs": runs})
    chosen = config.get("scenes")
    scenes = (f"scenes {chosen}" if isinstance(chosen, list) else f"{len(result.scenes)} scenes")
    head = (f"# loop servo: grasp success ({scenes} per part)\n\n"
            f"detector: `{config.get('detector')}`\n\n")
    atomic_write_text(out / "servo.md", head + table)
    for name in plot_parts:
        if name not in PART_NAMES:
            raise ValueError(f"plot_parts: unknown part {name!r}; parts are: "
                             f"{', '.join(PART_NAMES)}")
        sel = {law: [e for e in eps if e.part is not None and PART_NAMES[e.part] == name]
               for law, eps in result.episodes.items()}
        if any(sel.values()):
            plot_errors(sel, out / f"errors_{name}.png", f"{name}: true target errors")
    if result.strip is not None:
        image_strip(result.strip, out / "strip.png")
    return table


__all__ = ["markdown_table", "plot_errors", "image_strip", "episode_record", "write_outputs"]
