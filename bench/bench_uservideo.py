"""A user's own videos (issue 36, item 2): real tools cut out of photographs, filmed on real
tables LOOP's generator never draws (:mod:`bench.uservideo` films them), run through
docs/guide.md's commands as written:

1. ``loop label video=videos/ first=labels/ out=data`` (frame 0 of the training video labelled
   as CVAT exports it; the labels it propagates are scored against the exact boxes too);
2. ``loop train dataset.root=data out=runs/<name>`` with ``loop train``'s defaults (or the
   options of ``LOOP_USERVIDEO_TRAIN``; several runs: ``name=options;name=options``);
3. ``loop predict checkpoint=runs/<name>/best.ckpt images=new_table/parts_b.mp4`` at its default
   threshold, on the second video: another table, another layout, another lamp;
4. recall, precision, F, heading flips, median heading and centre error of the true positives
   (IoU > 0.5) against the second video's exact boxes; recall per part.

Every step is resumable: a rerun skips what is on disk under ``LOOP_USERVIDEO_OUT``
(``runs/uservideo``). The benchmark exists when a checkout of ``congtongc/Rokey`` is at
``LOOP_ROKEY_CHECKOUT`` (``data/rokey_checkout``).
"""

from __future__ import annotations

import json
import os
import shlex
from pathlib import Path

from bench.bench_transfer import cached_json, run_logged
from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
CHECKOUT = Path(os.environ.get("LOOP_ROKEY_CHECKOUT", ROOT / "data" / "rokey_checkout")).resolve()
# absolute: its commands run in the work folder
WORK = Path(os.environ.get("LOOP_USERVIDEO_OUT", ROOT / "runs" / "uservideo")).resolve()
LOOP = str(ROOT / ".venv" / "bin" / "loop")


def runs() -> list[tuple[str, list[str]]]:
    """``[(name, extra loop train options), ...]`` from ``LOOP_USERVIDEO_TRAIN``."""
    spec = os.environ.get("LOOP_USERVIDEO_TRAIN", "").strip()
    if not spec:
        return [("default", [])]
    out = []
    for part in spec.split(";"):
        name, _, opts = part.partition("=")
        out.append((name.strip(), shlex.split(opts)))
    return out


def label_quality(work: Path) -> dict:
    """The labels ``loop label`` propagated over the training video against its exact boxes."""
    import numpy as np

    from loop_core.data.formats.native import read_dataset
    from loop_core.evaluation import evaluate

    ds = read_dataset(work / "data")
    truth = json.loads((work / "truth" / "parts_a.json").read_text())
    names = truth["classes"]
    gts, preds = [], []
    for frame in ds.scenes[0].frames:
        t = int(Path(frame.image).stem)
        gts.append({"obb": np.asarray(truth["frames"][t]), "cls": np.asarray(truth["cls"])})
        preds.append({"obb": frame.obb, "cls": np.array([names.index(ds.class_names[c])
                                                         for c in frame.cls], np.int64),
                      "score": np.ones(len(frame.cls))})
    res = evaluate(gts, preds, len(names), symmetry=[1] * len(names))
    pose = res["pose"]["global"]
    return {"frames_kept": len(gts), "recall": res["groups"]["global"]["recall"],
            "mean_iou": pose["mean_iou"], "median_heading_deg": pose["median_heading_deg"],
            "median_centre_px": pose["median_centre_px"]}


def ensure_end_of_training(work: Path, name: str, extra: list[str]) -> None:
    """The end of ``loop train`` for a run trained before it did all of it: its pose check when
    the check recorded no fits (:func:`loop_core.train.check_pose_stage`; ``loop predict``'s own
    check needs them), its threshold on other tables when the run's options (``loop train``'s
    defaults and ``extra``) say ``train.threshold=other_tables``
    (:func:`loop_core.train.threshold_on_other_tables`)."""
    from loop_core.config import compose
    from loop_core.data.formats.native import read_dataset
    from loop_core.model_io import read_checkpoint
    from loop_core.train import TrainConfig, check_pose_stage, threshold_on_other_tables

    out = work / "runs" / name
    cfg = compose("train", [f"dataset.root={work / 'data'}", f"out={out}", *extra])
    train_cfg = TrainConfig.from_mapping(cfg.train)
    ckpt = read_checkpoint(out / "best.ckpt")
    meta, dataset = ckpt["meta"], read_dataset(work / "data")
    if ckpt.get("pose") is not None and train_cfg.pose_check and \
            "fits" not in (meta.get("pose_check") or {}):
        check_pose_stage(out, dataset, train_cfg, seed=int(cfg.seed))
    if train_cfg.threshold == "other_tables" and \
            (meta.get("score_threshold") or {}).get("source") != "other tables":
        threshold_on_other_tables(out, dataset, train_cfg, int(cfg.seed))


def _round(d: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


if (CHECKOUT / "Calibration&Yolo_v11").is_dir() or (CHECKOUT / "data.yaml").is_file():
    @benchmark("uservideo", "a user's own videos: real tools cut from photographs on real "
                            "tables, frame 0 labelled, docs/guide.md's commands, predict on "
                            "another table; recall, precision, flips, heading, centre")
    def uservideo(quick: bool) -> dict:
        from bench.uservideo import make, score_predictions

        work = WORK / "work"
        if not (work / "truth" / "parts_b.json").is_file():
            make(CHECKOUT, work)
        figures = {}

        def label():
            cmd = [LOOP, "label", "video=videos/", "first=labels/", "out=data",
                   "progress=false", "preview_every=0"]
            return {**run_logged(cmd, work / "label.log", cwd=work), **label_quality(work)}
        figures.update({f"labels.{k}": v for k, v in _round(
            cached_json(work / "label.json", label)).items()})
        for name, extra in runs():
            out = work / "runs" / name

            def train():
                cmd = [LOOP, "train", "dataset.root=data", f"out=runs/{name}", "resume=true",
                       "progress=false", *extra]
                return {**run_logged(cmd, work / f"train_{name}.log", cwd=work), "args": extra}
            cost = cached_json(out.with_suffix(".train.json"), train)
            history = json.loads((out / "history.json").read_text())
            ensure_end_of_training(work, name, extra)

            def predict():
                cmd = [LOOP, "predict", f"checkpoint=runs/{name}/best.ckpt",
                       "images=new_table/parts_b.mp4", f"out=runs/{name}/predictions",
                       "render=false", "list_images=false"]
                cost = run_logged(cmd, work / f"predict_{name}.log", cwd=work)
                return {**cost, **score_predictions(work / "truth" / "parts_b.json",
                                                    out / "predictions" / "predictions.jsonl")}
            scored = cached_json(out.with_suffix(".predict.json"), predict)
            per_part = scored.pop("recall_per_part")
            figures.update({f"{name}.{k}": v for k, v in _round(scored).items()})
            figures[f"{name}.recall_per_part"] = ", ".join(f"{k} {v}" for k, v in per_part.items())
            figures[f"{name}.train_args"] = " ".join(extra) or "(loop train's defaults)"
            # the run's own clock (a run trained before the benchmark's command is not timed
            # by it): the last epoch's elapsed seconds
            figures[f"{name}.train_wall_min"] = round(history[-1]["elapsed_s"] / 60.0, 1)
            figures[f"{name}.epochs"] = len(history)
            figures[f"{name}.best_val_mAP"] = round(max(h.get("val_mAP", 0.0) for h in history), 4)
        figures["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
        return figures
