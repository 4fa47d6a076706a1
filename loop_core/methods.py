"""Methods under evaluation, behind one interface: a trained LOOP model or a baseline plugin.

A *predictor* maps a list of BGR uint8 images to one oriented prediction dict per image
(``{"obb": (N,5), "cls": (N,), "score": (N,)}``; LOOP models add the detector's unoriented
``"aabb"``). :func:`evaluate_scenes` runs one over held-out scenes and scores it with the
paper's protocol (``loop_core.evaluation``): the one evaluation loop of ``loop eval`` and
``loop compare``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from loop_core import contracts
from loop_core.data.model import Dataset, Frame
from loop_core.evaluation import evaluate

Predictor = Callable[[Sequence[np.ndarray]], list]


def loop_predictor(checkpoint: str | Path, batch_size: int = 8, wrapper_overrides=None,
                   device=None):
    """``(predictor, meta)`` of a checkpoint written by ``loop train`` (wrapper options may be
    overridden, e.g. ``{"nms": "per_expanded_class"}``), its model on ``device`` (default: the
    process's device, :mod:`loop_core.device`)."""
    import torch

    from loop_core.model_io import load_model
    from loop_core.inference import predict_oriented

    model, wrapper, meta = load_model(checkpoint, wrapper_overrides, device=device)

    def predict(images):
        with torch.inference_mode():
            return predict_oriented(model, wrapper, images, batch_size)

    # the model's pose stage (None without one, or when switched off), for a caller that has a
    # predicted pose to check against the image (the servo's track, loop_core.servo.detectors)
    predict.pose_refiner = wrapper.pose if wrapper.refines_poses else None
    predict.views = wrapper.config.views  # the views each image is also seen in (loop_core.views)
    # the model's box stage (None without one, or when switched off: loop_core.box_stage)
    predict.box_stage = wrapper.boxes if wrapper.refines_boxes else None
    return predict, meta


def baseline_predictor(name: str, cfg, fit_dataset: Dataset, cache: str | Path | None = None):
    """A baseline plugin fitted on ``fit_dataset`` (its templates cached at ``cache``)."""
    from loop_core.model_io import to_plain
    from loop_core.plugins import default_registry

    entry = default_registry().get(name)
    if entry.kind != "baseline":
        raise ValueError(f"{name!r} is a {entry.kind}; train it with `loop train detector={name}`")
    config = {**entry.config, **to_plain(cfg or {})}
    baseline = entry.factory(fit_dataset.num_classes, config)
    cached = cache is not None and contracts.can_cache(baseline)  # optional: save + load
    if cached and Path(cache).is_file():
        baseline.load(cache)
    else:
        baseline.fit(fit_dataset, config)
        if cached:
            baseline.save(cache)
    return baseline.predict


def first_frames(dataset: Dataset, scene_names: Sequence[str], visibility: float = 0.5) -> Dataset:
    """One labelled frame per scene (its first): what a user labels by hand."""
    from loop_core.data.model import Scene

    scenes = [Scene(s.name, [s.frames[0].visible(visibility)], dict(s.meta))
              for s in (dataset.scene(n) for n in scene_names)]
    return Dataset(dataset.classes, scenes, dataset.root, dataset.name)


def scene_frames(dataset: Dataset, scene_names: Sequence[str], visibility: float,
                 every: int = 1) -> list[Frame]:
    """Frames of the named scenes, every ``every``-th, instances filtered by visibility."""
    frames = []
    for name in scene_names:
        frames += [f.visible(visibility) for f in dataset.scene(name).frames[::every]]
    return frames


def predict_frames(predictor: Predictor, dataset: Dataset, frames: Sequence[Frame],
                   batch: int = 8, progress: str | None = None) -> list[dict]:
    """Run ``predictor`` over frames (images read from ``dataset.root``), ``batch`` at a time."""
    from tqdm.auto import tqdm

    from loop_core.inference import read_image

    out = []
    bar = tqdm(total=len(frames), desc=progress, disable=progress is None, leave=False,
               dynamic_ncols=True)
    for start in range(0, len(frames), batch):
        chunk = frames[start:start + batch]
        out += predictor([read_image(dataset.image_path(f)) for f in chunk])
        bar.update(len(chunk))
    bar.close()
    return out


@dataclass
class SceneResult:
    """One group of held-out scenes evaluated: its frames, the predictions, the protocol's
    result (``loop_core.evaluation.evaluate``) and the prediction time per frame."""

    frames: list
    preds: list
    result: dict
    seconds_per_frame: float


def evaluate_scenes(predictor: Predictor, dataset: Dataset, groups: Mapping[str, Sequence[str]],
                    visibility: float = 0.5, every: int = 1, iou_threshold: float = 0.5,
                    score_threshold: float = 0.0, name: str = "method",
                    progress: bool = False) -> dict[str, SceneResult]:
    """Run ``predictor`` over each group of scenes (``{label: [scene, ...]}``) and score it.

    :param every: every ``every``-th frame; :param visibility: ground truth less visible than
        this is not counted; :param progress: a progress bar per group (``<name> on <label>``).
    :return: ``{label: SceneResult}`` in the order of ``groups`` (empty groups left out).
    """
    out = {}
    for label, names in groups.items():
        if not names:
            continue
        frames = scene_frames(dataset, list(names), visibility, int(every))
        start = time.perf_counter()
        preds = predict_frames(predictor, dataset, frames,
                               progress=f"{name} on {label}" if progress else None)
        seconds = (time.perf_counter() - start) / max(1, len(frames))
        result = score(dataset, frames, preds, iou_threshold=iou_threshold,
                       score_threshold=score_threshold)
        out[label] = SceneResult(frames, preds, result, seconds)
    return out


def score(dataset: Dataset, frames: Sequence[Frame], preds: Sequence[dict], **kwargs) -> dict:
    """The paper's protocol on aligned frames and predictions."""
    gts = [{"obb": f.obb, "cls": f.cls} for f in frames]
    return evaluate(gts, [{"obb": p["obb"], "cls": p["cls"], "score": p["score"]} for p in preds],
                    dataset.num_classes, symmetry=dataset.symmetry,
                    class_names=dataset.class_names, textured=dataset.textured, **kwargs)


def predictions_to_json(frames: Sequence[Frame], preds: Sequence[dict]) -> list[dict]:
    """Per-frame predictions as JSON-ready records (image path, obb, cls, score, aabb)."""
    rows = []
    for f, p in zip(frames, preds):
        row = {"image": f.image, "obb": np.asarray(p["obb"]).tolist(),
               "cls": np.asarray(p["cls"]).tolist(), "score": np.asarray(p["score"]).tolist()}
        if "aabb" in p:
            row["aabb"] = np.asarray(p["aabb"]).tolist()
        rows.append(row)
    return rows
