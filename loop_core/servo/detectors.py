"""Detectors the servo loop can drive: a trained LOOP model, a baseline plugin, or the oracle.

Every detector is a callable ``detector(image_bgr, truth) -> {"obb" (M,5), "cls" (M,),
"score" (M,)}`` (a LOOP model's also ``"pose_ncc"`` (M,), its template fits' correlations)
whose classes are indices into :data:`loop_core.synth.parts.PARTS` (the simulator's class
table). Real detectors ignore ``truth``; the oracle reads only it.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from loop_core.synth.parts import PART_NAMES


class PredictorDetector:
    """Adapts a LOOP predictor (``list of BGR images -> list of {"obb","cls","score"}``, see
    :mod:`loop_core.methods`) whose class ``i`` is called ``class_names[i]``.

    Predicted classes whose name is not a simulator part are dropped; predictions below
    ``score_threshold`` too. With a ``refiner`` (the model's pose stage,
    :class:`loop_core.pose.stage.PoseRefiner`) it can also :meth:`verify` a pose predicted by the
    servo's track.
    """

    needs_truth = False

    def __init__(self, predictor: Callable, class_names: Sequence[str],
                 score_threshold: float = 0.1, refiner=None):
        self.predictor = predictor
        self.names = list(class_names)
        self.to_part = np.array([PART_NAMES.index(n) if n in PART_NAMES else -1
                                 for n in self.names], dtype=np.int64)
        if len(self.to_part) == 0 or (self.to_part < 0).all():
            raise ValueError(f"the detector's classes {self.names} share no name with the "
                             f"simulator's parts ({', '.join(PART_NAMES)})")
        self.score_threshold = float(score_threshold)
        self.refiner = refiner

    def model_class(self, part: int) -> int | None:
        """The model's class index of the simulator part ``part``, ``None`` when it has none."""
        where = np.flatnonzero(self.to_part == int(part))
        return int(where[0]) if len(where) else None

    @property
    def can_verify(self) -> bool:
        return self.refiner is not None

    def verify(self, image, obb, part: int) -> np.ndarray | None:
        """Align the part ``part`` (a simulator class) to its template in ``image`` from the
        predicted pose ``obb`` ``(5,)`` px: the fitted OBB ``(5,)`` when the pose stage accepts
        the fit (the same tests as for a detection: correlation, shift, scale); the prediction
        itself when the fit was refused only for correlating less than it (the prediction is
        then the better pose and the template confirms it, correlation >= ``min_ncc``); else
        ``None``.

        The servo calls it when the detector missed a part it was tracking: the part has not
        moved on the table and the camera's motion is known, so its pose in the new view is
        predicted well, and the template, not the prediction, decides whether it is there.
        """
        fit = self.fit(image, obb, part)
        if fit is None:
            return None
        if fit.ok:
            return np.asarray(fit.obb, dtype=np.float64)
        if fit.start_ncc >= max(self.refiner.config.min_ncc, fit.ncc):
            return np.asarray(obb, dtype=np.float64)
        return None

    def fit(self, image, obb, part: int):
        """The pose stage's :class:`loop_core.pose.stage.Fit` of the part ``part`` (a simulator
        class) from the pose ``obb`` ``(5,)`` px, or ``None`` (no template, no such class)."""
        cls = self.model_class(part)
        if self.refiner is None or cls is None:
            return None
        return self.refiner.fit_pose(image, obb, cls)

    def find(self, image, part: int, length_px: float, min_ncc: float) -> np.ndarray | None:
        """The part ``part`` (a simulator class) looked for over the whole ``image`` with the
        pose stage's template (:meth:`loop_core.pose.stage.PoseRefiner.find`), for when the
        detector has not found it: the best fit's OBB ``(5,)`` px when it correlates at least
        ``min_ncc`` and has the part's size (``length_px`` long), else ``None``."""
        cls = self.model_class(part)
        if self.refiner is None or cls is None:
            return None
        found = self.refiner.find(image, cls, length_px, min_ncc)
        if not found or not found[0]["ok"]:
            return None
        return np.asarray(found[0]["obb"], dtype=np.float64)

    def __call__(self, image, truth=None) -> dict:
        p = self.predictor([image])[0]
        cls = np.asarray(p["cls"], dtype=np.int64).reshape(-1)
        score = np.asarray(p["score"], dtype=np.float64).reshape(-1)
        obb = np.asarray(p["obb"], dtype=np.float64).reshape(-1, 5)
        part = self.to_part[cls] if len(cls) else cls
        keep = (part >= 0) & (score >= self.score_threshold)
        out = {"obb": obb[keep], "cls": part[keep], "score": score[keep]}
        if "pose_ncc" in p:  # the pose stage's fit correlation (nan where no fit ran)
            out["pose_ncc"] = np.asarray(p["pose_ncc"], dtype=np.float64).reshape(-1)[keep]
        return out


def checkpoint_detector(checkpoint, score_threshold: float = 0.1,
                        wrapper_overrides=None) -> PredictorDetector:
    """A trained LOOP model (``loop train``'s checkpoint), classes mapped by name; its wrapper
    options overridden by ``wrapper_overrides`` (as ``loop eval``'s ``wrapper``, e.g.
    ``{"pose": {"on_fail": "lower"}}``)."""
    from pathlib import Path

    from loop_core.methods import loop_predictor
    from loop_core.model_io import classes_of

    if not Path(checkpoint).is_file():
        raise SystemExit(f"checkpoint={checkpoint}: no such file (train one with `loop train`, "
                         f"e.g. `make demo` writes runs/demo/methods/loop_10/best.ckpt)")
    predictor, meta = loop_predictor(checkpoint, batch_size=1,
                                     wrapper_overrides=wrapper_overrides or None)
    refiner = getattr(predictor, "pose_refiner", None)
    return PredictorDetector(predictor, [c.name for c in classes_of(meta)], score_threshold,
                             refiner=refiner)


def baseline_detector(method: str, dataset_root, visibility: float = 0.5,
                      score_threshold: float = 0.1) -> PredictorDetector:
    """A baseline plugin (e.g. ``sift``) fitted, as ``loop eval`` does, on the first frame of each
    training scene of the dataset at ``dataset_root``."""
    from loop_core.data.formats.native import read_dataset
    from loop_core.methods import baseline_predictor, first_frames

    dataset = read_dataset(dataset_root)
    fit = first_frames(dataset, dataset.split().get("train", []), visibility)
    predictor = baseline_predictor(method, None, fit)
    return PredictorDetector(predictor, dataset.class_names, score_threshold)


__all__ = ["PredictorDetector", "checkpoint_detector", "baseline_detector"]
