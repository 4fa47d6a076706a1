"""Parts LOOP was never shown, on data its generator did not draw (issue 36).

**Real photographs** (:mod:`bench.rokey`): the Roboflow "Tools segmentation 2" photographs of
``congtongc/Rokey`` (CC BY 4.0), trained on the shoots of 2023-08-14 and 2023-11-02, tested on
the shoot of 2023-08-17 (one version per photograph, symmetry order 2: the polygons carry no
head/tail). The steps, each resumable (a rerun skips what is on disk under ``runs/transfer``):

1. ``loop train dataset.root=data/rokey codec.angle_step=STEP`` as a user runs it (its defaults,
   or the options of ``LOOP_TRANSFER_TRAIN``), for each step of ``LOOP_TRANSFER_STEPS``
   (default ``10``; e.g. ``10,30``: the coarser bins give each class x bin more examples);
2. the model on the test shoot with the pose stage as ``loop predict`` runs it (the parts whose
   validation AP it cost switched off at the end of training, and those whose fits its check
   on the first test photographs finds failing far more often than on the validation frames,
   :mod:`loop_core.pose.shift`), without that check, with it on every part, and without it
   (``wrapper.pose.enabled=false``); each with the wrapper's views of every photograph (its
   default, :mod:`loop_core.views`), and the first and the last also on the photograph alone
   (``wrapper.views=[]``):
   mAP at IoU 0.5 over every prediction; P, R, F, mean IoU and median centre error of the true
   positives at the checkpoint's own threshold (what ``loop predict`` keeps); ms per image;
3. Ultralytics YOLO11n-OBB from scratch on the same training frames (the same validation frames
   held out) for the same CPU time as LOOP's training, in the bench-only venv
   ``.venv-ultralytics`` (``make ultralytics-venv``), scored by LOOP's evaluator at its own
   F-maximising threshold on the validation frames.

The benchmark exists when ``data/rokey`` does (``python -m bench.rokey CHECKOUT data/rokey``);
the Ultralytics rows when ``.venv-ultralytics`` does.
"""

from __future__ import annotations

import json
import os
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("LOOP_TRANSFER_DATA", ROOT / "data" / "rokey"))
WORK = Path(os.environ.get("LOOP_TRANSFER_OUT", ROOT / "runs" / "transfer")).resolve()  # commands run in it
TRAIN_ARGS = shlex.split(os.environ.get("LOOP_TRANSFER_TRAIN", ""))  # "": loop train's defaults
STEPS = [int(s) for s in os.environ.get("LOOP_TRANSFER_STEPS", "10").split(",")]
ULTRA_PY = ROOT / ".venv-ultralytics" / "bin" / "python"
ULTRA_SCRIPT = Path(__file__).resolve().parent / "ultralytics_obb.py"
TEST_SPLIT = "test"


def _children_cpu_s() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def run_logged(cmd: list[str], log: Path, cwd: Path = ROOT) -> dict:
    """Run ``cmd`` in ``cwd``, its output into ``log``; ``{"wall_s", "cpu_s"}`` of the child
    (raises on failure, naming the log)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    cpu0, wall0 = _children_cpu_s(), time.perf_counter()
    with log.open("w") as fh:
        code = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=cwd)
    if code:
        raise RuntimeError(f"{' '.join(cmd)} failed ({code}); see {log}")
    return {"wall_s": round(time.perf_counter() - wall0, 1),
            "cpu_s": round(_children_cpu_s() - cpu0, 1)}


def cached_json(path: Path, make) -> dict:
    """``path``'s JSON, or ``make()`` written there first (atomically)."""
    from loop_core.io import atomic_write_json

    if path.is_file():
        return json.loads(path.read_text())
    value = make()
    atomic_write_json(path, value)
    return value


def train_loop(out: Path, extra: list[str] = ()) -> dict:
    """``loop train`` on the training shoots, as a user runs it (resumable)."""
    def make():
        cmd = [str(ROOT / ".venv" / "bin" / "loop"), "train", f"dataset.root={DATA}",
               f"out={out}", "resume=true", "progress=false", *extra, *TRAIN_ARGS]
        cost = run_logged(cmd, out.with_suffix(".log"))
        history = json.loads((out / "history.json").read_text())
        return {**cost, "args": [*extra, *TRAIN_ARGS], "epochs": len(history),
                "best_val_mAP": max((h.get("val_mAP", 0.0) for h in history), default=0.0)}
    return cached_json(out.with_suffix(".train.json"), make)


def figures_of(result: dict, prefix: str) -> dict:
    """mAP, F, P, R, mean IoU, median centre error of the true positives."""
    g, pose = result["groups"]["global"], result["pose"]["global"]
    out = {"mAP": result["mAP"], "F": g["fscore"], "precision": g["precision"],
           "recall": g["recall"], "mean_iou_tp": pose["mean_iou"],
           "median_centre_px": pose["median_centre_px"], "tp": pose["tp"]}
    return {f"{prefix}.{k}": (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


def score_at(dataset, frames, preds, threshold: float) -> dict:
    from loop_core.methods import score

    return score(dataset, frames, preds, score_threshold=threshold)


def ensure_pose_check(out: Path, train_ds) -> None:
    """The end of ``loop train`` for a model trained before it checked its pose stage, or before
    the check recorded its fits (:func:`loop_core.train.check_pose_stage`, on the run's own
    validation frames)."""
    from loop_core.model_io import read_checkpoint
    from loop_core.train import TrainConfig, check_pose_stage

    meta = read_checkpoint(out / "best.ckpt")["meta"]
    if "fits" not in meta.get("pose_check", {}) and "schedule" in meta:
        check_pose_stage(out, train_ds, TrainConfig(val_max_frames=meta["schedule"]["val_frames"]))


def eval_loop(dataset, frames, checkpoint: Path, pose, views=None) -> tuple[dict, list]:
    """The model's predictions on ``frames``: with its pose stage (``True``: as ``loop predict``
    runs it, the parts the end of training found it costing off and those its check on the
    first ``self_check`` images finds shifted; ``"trained"``: without that check; ``"all"``: on
    every part), or without (``False``); each image also seen in the wrapper's views
    (``views=None``; ``()``: the image alone)."""
    from omegaconf import OmegaConf

    from loop_core.inference import read_image
    from loop_core.methods import loop_predictor, predict_frames
    from loop_core.model_io import classes_of
    from loop_core.paths import conf_dir
    from loop_core.pose.shift import self_checked

    over = {} if pose else {"pose": {"enabled": False}}
    if views is not None:
        over["views"] = list(views)
    predictor, meta = loop_predictor(checkpoint, wrapper_overrides=over or None)
    if pose == "all" and predictor.pose_refiner is not None:
        predictor.pose_refiner.off = frozenset()
    threshold = float((meta.get("score_threshold") or {}).get("value", 0.0))
    scored, check = predictor, None
    started = time.perf_counter()
    if pose is True:  # as loop predict: its first images, then every image after them
        first = int(OmegaConf.load(conf_dir() / "predict.yaml").self_check)
        scored, check = self_checked(
            predictor, (read_image(dataset.image_path(f)) for f in frames[:first]),
            (meta.get("pose_check") or {}).get("fits"), [c.name for c in classes_of(meta)],
            log=lambda _: None)
    preds = predict_frames(scored, dataset, frames)
    ms = 1000 * (time.perf_counter() - started) / max(1, len(frames))
    shifted = [] if check is None else [(dataset.class_names[c], check_at) for c, check_at in
                                        zip(check.shifted, check.shifted_at)]
    return {"threshold": threshold, "ms_per_image": round(ms, 1), "shifted": shifted}, preds


def _split_for_ultralytics(dataset):
    """The training shoots as ``<scene>_train`` / ``<scene>_val`` scenes: the validation frames
    are LOOP's own (:func:`loop_core.train.split_frames`)."""
    from loop_core.data.model import Dataset, Scene
    from loop_core.train import TrainConfig, split_frames

    cfg = TrainConfig()
    train_items, val_items = split_frames(dataset, cfg.val_fraction, 10 ** 9)
    scenes = []
    for part, items in (("train", train_items), ("val", val_items)):
        for si, scene in enumerate(dataset.scenes):
            frames = [scene.frames[fi] for s, fi in items if s == si]
            if frames:
                scenes.append(Scene(f"{scene.name}_{part}", frames, {"split": part}))
    return Dataset(dataset.classes, scenes, dataset.root, dataset.name)


def ultra_preds(rows: list[dict], frames) -> list[dict]:
    """Ultralytics' ``xywhr`` as LOOP OBBs (``w`` the long side: the ground truth's convention
    for these symmetric parts), in the order of ``frames``."""
    out = []
    for row in rows:
        b = np.asarray(row["xywhr"], float).reshape(-1, 5)
        swap = b[:, 2] < b[:, 3]
        b[swap, 2], b[swap, 3] = b[swap, 3].copy(), b[swap, 2].copy()
        b[swap, 4] += np.pi / 2
        b[:, 4] %= 2 * np.pi
        out.append({"obb": b, "cls": np.asarray(row["cls"], np.int64),
                    "score": np.asarray(row["score"], float)})
    assert len(out) == len(frames)
    return out


def run_ultralytics(dataset, train_ds, frames, cpu_s: float, out: Path) -> dict:
    """YOLO11n-OBB trained for about ``cpu_s`` seconds of CPU, its predictions scored."""
    from loop_core.data.formats.yolo_obb import write as write_yolo
    from loop_core.evaluation import best_score_threshold
    from loop_core.methods import score

    data = out / "data"
    if not (data / "data.yaml").is_file():
        write_yolo(_split_for_ultralytics(train_ds), data)
    # the same CPU time: a fixed number of epochs (LOOP_TRANSFER_ULTRA_EPOCHS, chosen from a
    # measured CPU time per epoch: its schedule then ends where its training does), or else
    # Ultralytics' own wall-clock cap at cpu_s over two cores (which a busy machine shortens)
    epochs = os.environ.get("LOOP_TRANSFER_ULTRA_EPOCHS")
    budget = (["--epochs", str(int(epochs))] if epochs else
              ["--epochs", "300", "--hours", f"{cpu_s / 2 / 3600:.4f}"])
    cost = cached_json(out / "train.json", lambda: run_logged(
        [str(ULTRA_PY), str(ULTRA_SCRIPT), "train", str(data / "data.yaml"), str(out / "yolo"),
         *budget], out / "train.log"))
    lists = {}
    for name, fr, ds in (("test", frames, dataset), ("val", None, None)):
        if name == "val":
            split = _split_for_ultralytics(train_ds)
            fr = [f for s in split.scenes if s.meta["split"] == "val" for f in s.frames]
            ds = split
        path = out / f"{name}_images.txt"
        path.write_text("".join(str(ds.image_path(f)) + "\n" for f in fr))
        pred = out / f"{name}_pred.jsonl"
        if not pred.is_file():
            run_logged([str(ULTRA_PY), str(ULTRA_SCRIPT), "predict",
                        str(out / "yolo" / "weights" / "best.pt"), str(path), str(pred)],
                       out / f"{name}_predict.log")
        rows = [json.loads(x) for x in pred.read_text().splitlines()]
        lists[name] = (ds, fr, ultra_preds(rows, fr))
    vds, vfr, vpred = lists["val"]
    best = best_score_threshold(score(vds, vfr, vpred)) or {"score_threshold": 0.0}
    ds, fr, pred = lists["test"]
    ms = json.loads((out / "test_pred.cost.json").read_text())["ms_per_image"]
    figures = figures_of(score_at(ds, fr, pred, best["score_threshold"]), "yolo11n_obb")
    figures.update({"yolo11n_obb.budget": f"{epochs} epochs" if epochs else
                    f"Ultralytics time={cpu_s / 2 / 3600:.4f} h",
                    "yolo11n_obb.threshold": best["score_threshold"],
                    "yolo11n_obb.train_cpu_s": cost["cpu_s"],
                    "yolo11n_obb.train_wall_s": cost["wall_s"],
                    "yolo11n_obb.ms_per_image": ms})
    return figures


if (DATA / "dataset.yaml").is_file():
    @benchmark("transfer", "real photographs LOOP's generator did not draw (congtongc/Rokey, "
                           "CC BY 4.0): train on two shoots, test on a third; LOOP with and "
                           "without the pose stage, Ultralytics YOLO11n-OBB from scratch for "
                           "the same CPU time")
    def transfer(quick: bool) -> dict:
        from loop_core.data.formats.native import read_dataset
        from loop_core.methods import scene_frames

        dataset = read_dataset(DATA)
        split = dataset.split()
        frames = scene_frames(dataset, split[TEST_SPLIT], 0.5, 4 if quick else 1)
        train_ds = dataset.subset(split["train"])
        figures = {"test_scenes": ",".join(split[TEST_SPLIT]), "test_images": len(frames),
                   "test_parts": int(sum(len(f) for f in frames)),
                   "train_frames": int(sum(len(s) for s in train_ds.scenes)),
                   "train_photographs": int(sum(s.meta.get("photographs", len(s))
                                                for s in train_ds.scenes))}
        budget_cpu_s = None
        for step in STEPS:
            name = f"loop_{step}"
            loop_out = WORK / name
            cost = train_loop(loop_out, [f"codec.angle_step={step}"])
            budget_cpu_s = budget_cpu_s or cost["cpu_s"]  # the first model's, for the peer
            figures.update({f"{name}.train_args": " ".join(cost["args"]),
                            f"{name}.epochs": cost["epochs"], f"{name}.train_cpu_s": cost["cpu_s"],
                            f"{name}.train_wall_s": cost["wall_s"],
                            f"{name}.best_val_mAP": round(cost["best_val_mAP"], 4)})
            ensure_pose_check(loop_out, train_ds)
            for pose, views, label in (
                    (True, None, name), ("trained", None, f"{name}_no_self_check"),
                    ("all", None, f"{name}_all_parts"), (False, None, f"{name}_no_pose"),
                    (True, (), f"{name}_one_view"), (False, (), f"{name}_no_pose_one_view")):
                info, preds = eval_loop(dataset, frames, loop_out / "best.ckpt", pose, views)
                figures.update(figures_of(score_at(dataset, frames, preds, info["threshold"]),
                                          label))
                figures[f"{label}.threshold"] = info["threshold"]
                figures[f"{label}.ms_per_image"] = info["ms_per_image"]
                if pose is True:  # each part the check switched off, after how many images
                    figures[f"{label}.self_check_off"] = ", ".join(
                        f"{n} after {k}" for n, k in info["shifted"]) or "-"
        figures["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
        if ULTRA_PY.is_file() and not quick:
            figures.update(run_ultralytics(dataset, train_ds, frames, budget_cpu_s,
                                           WORK / "yolo11n_obb"))
        return figures
