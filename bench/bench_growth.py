"""How a user's figures grow with the number of labelled frames (issue 36, item 4).

The user's own videos of :mod:`bench.uservideo` (real tools cut from photographs, real tables),
the training video filmed with ``max(LOOP_GROWTH_FRAMES)`` frames (default 400) and labelled
from its frame 0 by ``loop label``; then, for each N of ``LOOP_GROWTH_FRAMES`` (default
``25,50,100,200,400``), a dataset of every ``max/N``-th labelled frame (the whole turn of the
camera, fewer views of it), ``loop train`` with its defaults but the same amount of work for
every N (``train.auto_images``: ``LOOP_GROWTH_IMAGES``, default 3000 augmented samples, a quarter
of the default's, so that the five trainings take about an hour on 2 cores), and ``loop predict``
at its default threshold on the second video (another table, layout and lamp; 150 frames),
scored against its exact boxes. Writes the table ``bench/results/frames_growth.md`` and the
plot ``bench/results/frames_growth.png``. Every step is resumable (a rerun skips what is on
disk under ``runs/growth``).

The benchmark exists when a checkout of ``congtongc/Rokey`` does (``data/rokey_checkout``, or
``LOOP_ROKEY_CHECKOUT``).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from bench.bench_transfer import cached_json, run_logged
from bench.harness import RESULTS_DIR, benchmark

ROOT = Path(__file__).resolve().parents[1]
CHECKOUT = Path(os.environ.get("LOOP_ROKEY_CHECKOUT", ROOT / "data" / "rokey_checkout")).resolve()
# absolute: its commands run in the work folder (a relative LOOP_GROWTH_OUT would name another)
WORK = Path(os.environ.get("LOOP_GROWTH_OUT", ROOT / "runs" / "growth")).resolve()
COUNTS = [int(n) for n in os.environ.get("LOOP_GROWTH_FRAMES", "25,50,100,200,400").split(",")]
IMAGES = int(os.environ.get("LOOP_GROWTH_IMAGES", "3000"))
TEST_FRAMES = 150
LOOP = str(ROOT / ".venv" / "bin" / "loop")


def subset(data: Path, out: Path, count: int) -> Path:
    """A dataset at ``out`` of ``count`` of ``data``'s labelled frames, evenly spread over its
    one scene (every ``len/count``-th frame); the images are ``data``'s (a symlink)."""
    import yaml

    (scene,) = yaml.safe_load((data / "dataset.yaml").read_text())["scenes"]
    rows = (data / scene["labels"]).read_text().splitlines()
    if count > len(rows):
        raise ValueError(f"{count} frames asked, {data} has {len(rows)}")
    keep = sorted({round(i * len(rows) / count) for i in range(count)})
    labels = out / scene["labels"]
    labels.parent.mkdir(parents=True, exist_ok=True)
    images = labels.parent / "images"
    if not images.exists():
        images.symlink_to((data / scene["labels"]).parent.resolve() / "images")
    shutil.copy(data / "dataset.yaml", out / "dataset.yaml")
    labels.write_text("".join(rows[i] + "\n" for i in keep))
    return out


def plot(rows: list[dict], path: Path) -> None:
    """Recall, precision and F on the new table against the labelled frames (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["frames"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for key, style in (("recall", "o-"), ("precision", "s-"), ("F", "^--")):
        ax.plot(n, [r[key] for r in rows], style, label=key)
    ax.axhline(0.9, color="grey", lw=0.8, ls=":", label="target 0.9")
    ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(n, [str(v) for v in n])
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("labelled frames of the user's video (from one labelled frame)")
    ax.set_ylabel("on another table")
    ax.set_title(f"loop predict on a table it never saw ({IMAGES} training samples each)",
                 fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def table(rows: list[dict]) -> str:
    head = ("| labelled frames | epochs | training (min) | recall | precision | F | flips | "
            "heading (deg) | centre (px) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n")
    return head + "".join(
        f"| {r['frames']} | {r['epochs']} | {r['train_min']} | {r['recall']:.3f} | "
        f"{r['precision']:.3f} | {r['F']:.3f} | {100 * r['flip_rate']:.1f}% | "
        f"{r['median_heading_deg']:.2f} | {r['median_centre_px']:.2f} |\n" for r in rows)


if (CHECKOUT / "Calibration&Yolo_v11").is_dir() or (CHECKOUT / "data.yaml").is_file():
    @benchmark("frames_growth", "a user's figures on another table against the number of "
                                "labelled frames (25-400, from one labelled frame), the same "
                                "training work for each: table and plot")
    def frames_growth(quick: bool) -> dict:
        from bench.uservideo import make, score_predictions
        from loop_core.io import atomic_write_text

        counts = COUNTS[:2] if quick else COUNTS
        work = WORK / "work"
        if not (work / "truth" / "parts_b.json").is_file():
            make(CHECKOUT, work, frames=max(COUNTS), test_frames=TEST_FRAMES)
        cached_json(work / "label.json", lambda: run_logged(
            [LOOP, "label", "video=videos/", "first=labels/", "out=data", "progress=false",
             "preview_every=0"], work / "label.log", cwd=work))
        rows, figures = [], {"train_images": IMAGES}
        for count in counts:
            name = f"n{count}"
            subset(work / "data", work / f"data_{name}", count)

            def train(name=name):
                cmd = [LOOP, "train", f"dataset.root=data_{name}", f"out=runs/{name}",
                       "resume=true", "progress=false", f"train.auto_images={IMAGES}"]
                return run_logged(cmd, work / f"train_{name}.log", cwd=work)
            cost = cached_json(work / "runs" / f"{name}.train.json", train)

            def predict(name=name):
                out = work / "runs" / name / "predictions"
                cost = run_logged([LOOP, "predict", f"checkpoint=runs/{name}/best.ckpt",
                                   "images=new_table/parts_b.mp4", f"out={out}",
                                   "render=false", "list_images=false"],
                                  work / f"predict_{name}.log", cwd=work)
                return {**cost, **score_predictions(work / "truth" / "parts_b.json",
                                                    out / "predictions.jsonl")}
            scored = cached_json(work / "runs" / f"{name}.predict.json", predict)
            history = json.loads((work / "runs" / name / "history.json").read_text())
            row = {"frames": count, "epochs": len(history),
                   "train_min": round(cost["wall_s"] / 60.0, 1),
                   **{k: scored[k] for k in ("recall", "precision", "F", "flip_rate",
                                             "median_heading_deg", "median_centre_px")}}
            rows.append(row)
            figures.update({f"{name}.{k}": (round(v, 4) if isinstance(v, float) else v)
                            for k, v in row.items() if k != "frames"})
            figures[f"{name}.recall_per_part"] = ", ".join(
                f"{k} {v}" for k, v in scored["recall_per_part"].items())
        atomic_write_text(RESULTS_DIR / "frames_growth.md", table(rows))
        plot(rows, RESULTS_DIR / "frames_growth.png")
        figures["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
        return figures
