"""Which realism effect costs which method what (issue 19): the demo comparison per renderer.

For each variant of the demo preset's ``synth.realism`` (every effect off, every effect on,
each effect alone, and with ``LOOP_REALISM_ROWS=both`` every effect on but one) the demo data
are generated into ``runs/realism_ablation/<variant>/data`` and ``loop compare experiment=demo``
runs on them (``loop_core.compare.run``, the protocol of ``make demo``): the labels propagated
over the training scenes from their first frames (mean IoU against the exact ground truth,
frames accepted), then SIFT and BOLD fitted on the training scenes' first frames and scored on
the held-out Simple and Hard scenes (every ``LOOP_REALISM_EVERY``-th frame, default 4; the
demo uses 2). LOOP_10 (10 CPU minutes of training per variant) joins with ``LOOP_REALISM_LOOP=1``;
it is off by default. Everything is resumable (compare's cells): a rerun only does what is
missing, e.g. the LOOP rows after the baselines.

    python -m bench realism_ablation                          # SIFT, BOLD, labels
    LOOP_REALISM_LOOP=1 python -m bench realism_ablation      # + LOOP_10 (10 CPU min a row)
    LOOP_REALISM_LOOP=1 LOOP_REALISM_ONLY=off,all python -m bench realism_ablation
    python -m bench realism_ablation_loop                     # LOOP_10 rows, own results file

``realism_ablation_loop`` is the same protocol with LOOP_10 in every row, over off, all on and
each effect alone (seven rows, about 12 idle CPU minutes of training each; the "all but" rows
are the baselines' only), into ``bench/results/realism_ablation_loop.{json,md}``, so the
baselines-only table keeps its twelve rows. LOOP_10 trains as in ``make demo``: 10 fixed epochs (``train.schedule_on=steps``), with
the demo's 20-minute safety cap raised to 90 minutes here so that a loaded machine gives the same
model, only later.

``LOOP_REALISM_ONLY`` picks variants (``off,all,only_<effect>,all_but_<effect>``). Another
``LOOP_REALISM_EVERY`` gets folders of its own (``runs/realism_ablation/every<N>/``), so the
methods of one table are always scored on the same frames.

The table is printed and written to ``bench/results/realism_ablation.md``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from bench.harness import RESULTS_DIR, benchmark

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "runs" / "realism_ablation"
EFFECTS = ("lighting", "relief", "instance", "defocus", "vignetting")


def variants(rows: str = "alone") -> dict[str, dict]:
    """``name -> realism overrides`` (strengths; other keys keep the demo preset's values)."""
    from loop_core.synth.presets import preset_params

    on = preset_params("demo").realism
    strength = {e: getattr(on, e) for e in EFFECTS}
    off = {e: 0.0 for e in EFFECTS}
    out = {"off": off, "all": dict(strength)}
    if rows in ("alone", "both"):
        out.update({f"only_{e}": {**off, e: strength[e]} for e in EFFECTS})
    if rows in ("minus", "both"):
        out.update({f"all_but_{e}": {**strength, e: 0.0} for e in EFFECTS})
    return out


def compose(overrides: list[str]):
    from loop_core.config import compose as loop_compose

    return loop_compose("compare", overrides)


def run_variant(name: str, realism: dict, every: int, loop: bool, quick: bool = False) -> dict:
    from loop_core.compare import run

    # compare's cells do not record `every`: another frame step gets folders of its own
    base = OUT if every == 4 else OUT / f"every{every}"
    base = base / ("quick_" + name if quick else name)
    only = ["sift", "bold"] + (["loop_10"] if loop else [])
    over = ["experiment=demo", f"out={base / 'runs'}", f"dataset.root={base / 'data'}",
            f"every={every}", f"only=[{','.join(only)}]", "progress=false", "qualitative=0"]
    if loop:  # the demo's fixed 10 epochs; the clock only as a cap a loaded machine cannot hit
        over += ["train.time_budget_min=90"]
    over += [f"dataset.synth.realism.{k}={v}" for k, v in realism.items()]
    if quick:
        over += ["dataset.synth.frames=8"]
    cfg = compose(over)
    start = time.perf_counter()
    summary = run(cfg, log=lambda m: print(f"  [{name}] {m}", flush=True))
    return {"summary": summary, "seconds": time.perf_counter() - start, "out": base}


def _figures(name: str, res: dict) -> dict:
    import json

    runs = res["out"] / "runs"
    cells = runs / "cells"
    labels = json.loads((cells / "labels.json").read_text())
    q = [v for v in labels["quality"].values() if v["mean_iou"] is not None]
    w = [v["frames"] for v in q]
    fig = {
        "labels.mean_iou": round(sum(v["mean_iou"] * n for v, n in zip(q, w)) / max(sum(w), 1), 4),
        "labels.mean_iou_worst_scene": round(min(v["mean_iou"] for v in q), 4),
        "labels.accepted_pct": round(100 * sum(v["accepted"] for v in q)
                                     / max(sum(v["frames"] for v in q), 1), 2),
        "labels.under_0.8_pct": round(100 * sum(v["under_0.8"] * n for v, n in zip(q, w))
                                      / max(sum(w), 1), 3),
        "labels.warnings": len(labels.get("warnings", [])),
        "labels.last_frame_corner_px": round(sum(v["last_frame_corner_error_px"] for v in q)
                                             / max(len(q), 1), 3),
    }
    for method in ("sift", "bold", "loop_10"):
        path = runs / "methods" / method / "results.json"
        if not path.is_file():
            continue
        results = json.loads(path.read_text())
        for scene in ("Simple", "Hard"):
            if scene not in results:
                continue
            g = results[scene]["groups"]["global"]
            fig[f"{method}.{scene}.F"] = round(float(g["fscore"]), 3)
            fig[f"{method}.{scene}.mAP"] = round(float(results[scene]["mAP"]), 3)
            fig[f"{method}.{scene}.OIoU"] = round(float(g["oiou"]), 3)
            pose = (results[scene].get("pose") or {}).get("global") or {}  # evaluate()'s
            for key in ("flip_rate", "median_heading_deg", "median_centre_px"):
                if pose.get(key) is not None:
                    fig[f"{method}.{scene}.{key}"] = round(float(pose[key]), 4)
    return {f"{name}.{k}": v for k, v in fig.items()}


def _table(figs: dict, names: list[str]) -> str:
    cols = [("labels mean IoU", "labels.mean_iou"), ("labels accepted %", "labels.accepted_pct"),
            ("labels corner px, last frame", "labels.last_frame_corner_px"),
            ("SIFT F S/H", ("sift.Simple.F", "sift.Hard.F")),
            ("SIFT mAP S/H", ("sift.Simple.mAP", "sift.Hard.mAP")),
            ("BOLD F S/H", ("bold.Simple.F", "bold.Hard.F")),
            ("BOLD mAP S/H", ("bold.Simple.mAP", "bold.Hard.mAP")),
            ("LOOP_10 F S/H", ("loop_10.Simple.F", "loop_10.Hard.F")),
            ("LOOP_10 mAP S/H", ("loop_10.Simple.mAP", "loop_10.Hard.mAP")),
            ("LOOP_10 flips S/H", ("loop_10.Simple.flip_rate", "loop_10.Hard.flip_rate")),
            ("LOOP_10 heading deg S/H", ("loop_10.Simple.median_heading_deg",
                                         "loop_10.Hard.median_heading_deg")),
            ("LOOP_10 centre px S/H", ("loop_10.Simple.median_centre_px",
                                       "loop_10.Hard.median_centre_px"))]

    def cell(name, key):
        if isinstance(key, tuple):
            vals = [figs.get(f"{name}.{k}") for k in key]
            return " / ".join("-" if v is None else f"{v:.3f}" for v in vals)
        v = figs.get(f"{name}.{key}")
        if v is None:
            return "-"
        return f"{v:.4f}" if "iou" in key else f"{v:.2f}" if "px" in key else f"{v:.1f}"

    def measured(key):
        keys = key if isinstance(key, tuple) else (key,)
        return any(figs.get(f"{n}.{k}") is not None for n in names for k in keys)

    cols = [(c, k) for c, k in cols if not c.startswith("LOOP_10") or measured(k)]
    lines = ["| renderer | " + " | ".join(c for c, _ in cols) + " |",
             "| --- |" + " --- |" * len(cols)]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(cell(n, k) for _, k in cols) + " |")
    return "\n".join(lines)


def _ablation(quick: bool, loop: bool, default_only: str | None, table_name: str) -> dict:
    import cv2

    cv2.setNumThreads(1)
    rows = os.environ.get("LOOP_REALISM_ROWS", "alone")
    every = int(os.environ.get("LOOP_REALISM_EVERY", "4"))
    chosen = variants(rows)
    only = os.environ.get("LOOP_REALISM_ONLY") or default_only
    if only:
        chosen = {k: v for k, v in chosen.items() if k in only.split(",")}
    if quick:
        chosen = {k: chosen[k] for k in ("off", "all")}
        every, loop = 6, False
    figures: dict = {"every": every, "loop_10": loop, "rows": rows}
    for name, realism in chosen.items():
        res = run_variant(name, realism, every, loop, quick)
        figures.update(_figures(name, res))
        figures[f"{name}.seconds"] = round(res["seconds"], 1)
        print(_table(figures, [name]).splitlines()[-1], flush=True)
    table = _table(figures, list(chosen))
    print(table)
    if not quick:
        from loop_core import report

        report.write_text(RESULTS_DIR / f"{table_name}.md", table + "\n")
    figures["load_avg_1min"] = round(os.getloadavg()[0], 2)
    return figures


@benchmark("realism_ablation", "demo comparison per renderer: realism effects off, all on, each "
                               "alone: label propagation, SIFT, BOLD (LOOP_10 with "
                               "LOOP_REALISM_LOOP=1)")
def realism_ablation(quick: bool) -> dict:
    loop = os.environ.get("LOOP_REALISM_LOOP", "0") not in ("0", "", "false")
    return _ablation(quick, loop, None, "realism_ablation")


LOOP_ROWS = "off,all," + ",".join(f"only_{e}" for e in EFFECTS)  # every effect alone


@benchmark("realism_ablation_loop", "the realism ablation with LOOP_10 (10 fixed epochs) in every "
                                    "row: off, all on, each effect alone; labels, "
                                    "SIFT, BOLD in the same run")
def realism_ablation_loop(quick: bool) -> dict:
    return _ablation(quick, True, LOOP_ROWS, "realism_ablation_loop")
