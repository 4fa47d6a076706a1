"""The report folder of ``loop compare``: the paper's tables and figures, from the cells' results.

``<out>/report/``::

    table1_simple.{md,tex,csv}   per-part P/R/F/IoU/OIoU, LOOP vs baselines, Simple scene
    table2_hard.{md,tex,csv}     the same on the Hard scene
    table3_map.{md,tex,csv}      mAP per LOOP model: Simple, Hard, Overall
    models.{md,csv}              one row per method (each LOOP model: detector x step): mAP, F,
                                 OIoU, pose errors, ms per frame, img/s, training minutes
    pr_steps_<scene>.png         precision/recall per angle step (the paper's figure, left column)
    pr_parts_<scene>.png         precision/recall per part of the best model (right column)
    qualitative_<scene>_<i>.jpg  the detector's unoriented boxes beside the oriented result
    labels.md                    label-propagation quality of the training scenes
    summary.md                   the terminal table: LOOP vs SIFT vs BOLD, per group
    results.json                 every number and the resolved config
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from loop_core import report
from loop_core.compare.method import Method
from loop_core.data.model import Dataset
from loop_core.draw import draw_aabbs, draw_obbs
from loop_core.errors import PathError
from loop_core.io import atomic_write_bytes, atomic_write_json, atomic_write_text, read_record

GROUP_METRICS = ("precision", "recall", "fscore", "iou", "oiou")


def _load(evals: dict) -> dict[str, dict]:
    """Each method's results: the file a cell names, or the dict a gathered report holds."""
    return {name: e["results"] if isinstance(e["results"], dict)
            else read_record(e["results"], f"add rerun=[eval_{name}] (it is evaluated again)")
            for name, e in evals.items()}


def main_loop_methods(results: dict[str, dict]) -> list[str]:
    """One LOOP model per detector (in the order of the results): its LOOP_10 if present, else
    its best overall mAP. Models ``loop_<step>@<detector>``; ``loop_<step>`` when one detector."""
    by_detector: dict[str, list[str]] = {}
    for m in results:
        method = Method.parse(m)
        if method.is_loop and not method.synthetic:
            by_detector.setdefault(method.detector or "", []).append(m)
    mains = []
    for det, loops in by_detector.items():
        ten = Method.loop(10, False, det or None).id
        mains.append(ten if ten in loops else
                     max(loops, key=lambda m: results[m]["Overall"]["mAP"] or 0))
    return mains


def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def models_rows(results: dict[str, dict], evals: dict) -> list[dict]:
    """One row per method: what a user picks a detector from (accuracy, pose, speed, cost)."""
    rows = []
    for m in results:
        ev = evals.get(m, {})
        overall = results[m].get("Overall", {})
        glob = overall.get("groups", {}).get("global", {})
        pose = overall.get("pose", {}).get("global", {})  # evaluate()'s, over the true positives
        spf = ev.get("seconds_per_frame")
        train = ev.get("train") or {}
        method = Method.parse(m)
        step = method.step
        rows.append({
            "method": m, "detector": ev.get("detector", None if method.is_loop else m),
            "angle_step": step,
            "mAP_simple": results[m].get("Simple", {}).get("mAP"),
            "mAP_hard": results[m].get("Hard", {}).get("mAP"),
            "mAP_overall": overall.get("mAP"),
            "fscore": glob.get("fscore"), "oiou": glob.get("oiou"),
            "centre_px": pose.get("median_centre_px"), "angle_deg": pose.get("median_heading_deg"),
            "flip_rate": pose.get("flip_rate"),
            "ms_per_frame": None if spf is None else 1000 * spf,
            "img_per_s": None if not spf else 1 / spf,
            "train_minutes": train.get("train_minutes"), "epochs": train.get("epochs"),
        })
    return rows


MODEL_COLUMNS = (("method", "method", None), ("detector", "detector", None),
                 ("angle_step", "step", "g"), ("mAP_simple", "mAP Simple", 2),
                 ("mAP_hard", "mAP Hard", 2), ("mAP_overall", "mAP Overall", 2),
                 ("fscore", "F (global)", 2), ("oiou", "OIoU (global)", 2),
                 ("centre_px", "centre err px", 1), ("angle_deg", "heading err deg", 1),
                 ("flip_rate", "flipped", 2),
                 ("ms_per_frame", "ms/frame", 0), ("img_per_s", "img/s", 1),
                 ("train_minutes", "train min", 1), ("epochs", "epochs", "g"))


def models_table(rows: list[dict]) -> str:
    """The rows of :func:`models_rows` as Markdown (pose errors: medians over the true
    positives of all held-out frames)."""
    from loop_core.compare import method_label

    def cell(key, value, digits):
        if value is None:
            return "-"
        if key == "method":
            return method_label(value)
        if digits is None:
            return str(value)
        return f"{value:g}" if digits == "g" else f"{value:.{digits}f}"

    lines = ["| " + " | ".join(h for _, h, _ in MODEL_COLUMNS) + " |",
             "|" + " --- |" * len(MODEL_COLUMNS)]
    for row in rows:
        lines.append("| " + " | ".join(cell(k, row[k], d) for k, _, d in MODEL_COLUMNS) + " |")
    return "\n".join(lines)


def models_csv(rows: list[dict]) -> str:
    import csv
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[k for k, _, _ in MODEL_COLUMNS], lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row[k] is None else row[k]) for k, _, _ in MODEL_COLUMNS})
    return buf.getvalue()


def summary_table(results: dict[str, dict], methods: list[str], scene: str) -> str:
    """Group rows (Untextured, Textured, global) x metrics, one column per method (Markdown)."""
    from loop_core.compare import method_label

    head = "| group | metric | " + " | ".join(method_label(m) for m in methods) + " |"
    lines = [f"**{scene} scene**", "", head, "|" + " --- |" * (len(methods) + 2)]
    for group in ("Untextured", "Textured", "global"):
        for metric in GROUP_METRICS:
            vals = [results[m][scene]["groups"].get(group, {}).get(metric) for m in methods]
            best = max((v for v in vals if v is not None), default=None)
            cells = ["-" if v is None else (f"**{v:.2f}**" if v == best and len(methods) > 1
                                            else f"{v:.2f}") for v in vals]
            lines.append(f"| {group} | {report.METRIC_LABELS[metric]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def label_quality_table(quality: dict) -> str:
    lines = ["| scene | background | accepted | mean IoU | IoU < 0.8 | last-frame corner error (px) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, q in quality.items():
        fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
        lines.append(f"| {name} | {q['background']} | {q['accepted']}/{q['frames']} | "
                     f"{fmt(q['mean_iou'])} | {fmt(q['under_0.8'] and 100 * q['under_0.8'], 2)}% | "
                     f"{fmt(q['last_frame_corner_error_px'], 2)} |")
    return "\n".join(lines)


def qualitative(dataset: Dataset, prediction_file: Path, out: Path, scene: str, count: int,
                score_threshold: float = 0.3) -> list[str]:
    """Side-by-side images: detector's unoriented boxes | oriented predictions (paper's last figure)."""
    if not prediction_file.is_file() or count <= 0:
        return []
    rows = json.loads(prediction_file.read_text())
    written, root = [], Path(dataset.root).resolve()
    for i in np.linspace(0, len(rows) - 1, min(count, len(rows))).round().astype(int):
        row = rows[i]
        source = Path(dataset.root) / str(row["image"])
        if not source.resolve().is_relative_to(root):  # absolute, or climbing out with ..
            raise PathError(
                f"{prediction_file}: image {row['image']!r} is not inside the dataset "
                f"{dataset.root}; a predictions file names its frames relative to the dataset: "
                f"remove it (its evaluation is computed again) or set qualitative=0")
        image = cv2.imread(str(source))
        if image is None:
            continue
        score = np.asarray(row["score"])
        keep = score >= score_threshold
        left = image.copy()
        if "aabb" in row:
            draw_aabbs(left, np.asarray(row["aabb"]).reshape(-1, 4)[keep], (0, 220, 255), 2)
        right = draw_obbs(image.copy(), np.asarray(row["obb"]).reshape(-1, 5)[keep],
                          np.asarray(row["cls"])[keep], dataset.class_names, score[keep])
        ok, buf = cv2.imencode(".jpg", np.hstack([left, right]), [cv2.IMWRITE_JPEG_QUALITY, 88])
        path = out / f"qualitative_{scene.lower()}_{len(written)}.jpg"
        atomic_write_bytes(path, buf.tobytes())
        written.append(path.name)
    return written


def write_compare_report(out: Path, dataset: Dataset, plan, labels: dict, evals: dict, cfg,
                         log: Callable[[str], None] = print) -> dict:
    from loop_core.compare import latex_label, method_label
    from loop_core.config import to_container

    rdir = Path(out) / "report"
    results = _load(evals)
    mains = main_loop_methods(results)
    main = mains[0] if mains else None
    synthetic = [m for m in results if Method.parse(m).synthetic]
    table_methods = [m for m in [*plan.baselines, *mains, *synthetic] if m in results]
    labels_by = {method_label(m): latex_label(m) for m in results}
    summaries = []
    for number, scene in ((1, "Simple"), (2, "Hard")):
        if not table_methods or scene not in results[table_methods[0]]:
            continue
        per = {method_label(m): results[m][scene] for m in table_methods}
        table = report.metrics_table(per, method_labels=labels_by)
        stem = f"table{number}_{scene.lower()}"
        report.write_text(rdir / f"{stem}.md", report.to_markdown(table) + "\n")
        report.write_text(rdir / f"{stem}.tex", report.to_latex(
            table, caption=f"Per-part results on the {scene} scene.", label=f"tab:{stem}") + "\n")
        report.write_text(rdir / f"{stem}.csv", report.to_csv(table))
        summaries.append(summary_table(results, table_methods, scene))
    loops = [m for m in results if Method.parse(m).is_loop]
    if loops:
        table3 = report.map_table({method_label(m): results[m] for m in loops},
                                  model_labels=labels_by)
        report.write_text(rdir / "table3_map.md", report.to_markdown(table3) + "\n")
        report.write_text(rdir / "table3_map.tex", report.to_latex(table3) + "\n")
        report.write_text(rdir / "table3_map.csv", report.to_csv(table3))
    figures, images = [], []
    for scene in ("Simple", "Hard", "Overall"):
        if not results or scene not in next(iter(results.values())):
            continue
        if loops:
            fig = report.pr_figure_methods({method_label(m): results[m][scene] for m in loops},
                                           title=f"{scene}: LOOP models")
            report.write_figure(rdir / f"pr_steps_{scene.lower()}.png", fig)
            figures.append(f"pr_steps_{scene.lower()}.png")
        if main:
            fig = report.pr_figure_parts(results[main][scene], title=f"{scene}: {method_label(main)} per part")
            report.write_figure(rdir / f"pr_parts_{scene.lower()}.png", fig)
            figures.append(f"pr_parts_{scene.lower()}.png")
        if main and scene != "Overall":
            mdir = Path(evals[main].get("dir") or Path(out) / "methods" / main)
            images += qualitative(dataset, mdir / f"predictions_{scene}.json",
                                  rdir, scene, int(cfg.qualitative))
    label_md = label_quality_table(labels.get("quality", {}))
    report.write_text(rdir / "labels.md", label_md + "\n")
    rows = models_rows(results, evals)
    models_md = models_table(rows)
    report.write_text(rdir / "models.md", models_md + "\n")
    report.write_text(rdir / "models.csv", models_csv(rows))
    summaries.append("**Every method on the held-out scenes** (pose errors: medians over the "
                     "true positives; ms/frame: prediction only, on this machine)\n\n" + models_md)
    summary = "\n\n".join(summaries)
    report.write_text(rdir / "summary.md", summary + "\n")
    everything = {
        "methods": {m: {"results": results[m], **{k: v for k, v in evals[m].items() if k != "results"}}
                    for m in results},
        "main_loop_model": main, "main_loop_models": mains, "models": rows, "labels": labels,
        "config": to_container(cfg, resolve=True),
        "files": {"figures": figures, "qualitative": images},
    }
    atomic_write_json(rdir / "results.json", everything)
    log("\n" + summary + "\n")
    log(f"label propagation on the training scenes:\n{label_md}\n")
    log(f"report: {rdir}")
    return everything
