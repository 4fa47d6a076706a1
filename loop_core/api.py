"""LOOP from Python: load a model and predict poses, train, label (issue 39).

::

    import loop_core

    model = loop_core.load("runs/mine/best.ckpt")      # or an exported runs/mine/model.onnx
    for pose in model.predict("frame.jpg"):            # a path, or a BGR uint8 array (H, W, 3)
        print(pose.class_name, pose.obb, pose.heading_deg, pose.score, pose.refined)
    cell = loop_core.load("best.ckpt", calibration="calib/calibration.yaml")  # + handeye=
    cell.predict("frame.jpg")[0].table                 # {x_mm, y_mm, heading_deg, ...}

    loop_core.label("videos/", "labels/", "data/mine")                  # = loop label
    best = loop_core.train("data/mine", "runs/mine", **{"train.epochs": 30})  # = loop train

The package exports these names lazily (``loop_core.load``, ``loop_core.train``,
``loop_core.label``, ``loop_core.Model``, ``loop_core.Pose``): ``import loop_core`` imports no
torch. Each function is the command of the same name, not a second implementation:

* :func:`load` + :meth:`Model.predict` do what ``loop predict`` does for one image: the
  checkpoint's score threshold (``score_threshold: auto``, :func:`loop_core.commands.predict.
  resolve_threshold`), the model's pose stage, refining only the detections that can be output
  (:func:`~loop_core.commands.predict.refine_only_output`). The OBBs are the ones ``loop predict``
  writes into ``predictions.jsonl`` for the same image.
* :func:`train` and :func:`label` compose the same Hydra configs as ``loop train`` and
  ``loop label`` (``conf/train.yaml``, ``conf/label.yaml``, every override the command line
  takes) and run the commands' own functions (:func:`loop_core.commands.train.run`,
  :func:`loop_core.commands.label.run`); what the commands print is printed.

A user error (a bad path, option or file) is a :class:`loop_core.errors.UserError` (the line
``loop <command>`` would print), never a ``SystemExit``.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["Model", "Pose", "load", "train", "label", "overrides_list"]


@dataclass(frozen=True)
class Pose:
    """One part found in an image.

    :ivar class_name: the part's name in the model's class table (:attr:`Model.class_names`).
    :ivar class_id: its index in that table.
    :ivar obb: ``(cx, cy, w, h, theta)``: pixels (continuous coordinates, the top-left pixel's
        centre at ``(0.5, 0.5)``, y down), ``w`` along the heading, ``theta`` the heading in
        radians, clockwise on screen, in ``[0, 2*pi)`` (:mod:`loop_core.geometry`).
    :ivar heading_deg: ``theta`` in degrees, ``[0, 360)``, clockwise on screen.
    :ivar score: the detector's score in ``[0, 1]``.
    :ivar refined: whether the pose stage aligned the part's template to it (``False`` for a
        model without a pose stage, a part whose stage is switched off, or a fit that failed).
    :ivar table: with a calibration (:func:`load`'s ``calibration=``), the part's pose on the
        table: ``{x_mm, y_mm, heading_deg, length_mm, width_mm}`` (``loop predict
        calibration=``'s ``"table"``); else ``None``.
    :ivar robot: with ``handeye=`` too, its pose in the robot's base frame: ``{x_m, y_m, z_m,
        yaw_deg}`` (``"robot"``); else ``None``.
    """

    class_name: str
    class_id: int
    obb: tuple[float, float, float, float, float]
    heading_deg: float
    score: float
    refined: bool
    table: dict | None = None
    robot: dict | None = None

    @property
    def center(self) -> tuple[float, float]:
        """``(cx, cy)`` in pixels."""
        return self.obb[0], self.obb[1]

    def as_dict(self) -> dict:
        """Plain values (JSON-ready)."""
        out = {"class": self.class_name, "class_id": self.class_id, "obb": list(self.obb),
               "heading_deg": self.heading_deg, "score": self.score, "refined": self.refined}
        out.update({k: v for k, v in (("table", self.table), ("robot", self.robot))
                    if v is not None})
        return out


@contextmanager
def _user_errors(command: str):
    """A command's ``SystemExit("message")`` (its "stop with this line") as a
    :class:`~loop_core.errors.UserError`: a library call must not end the caller's process."""
    from loop_core.errors import UserError

    try:
        yield
    except SystemExit as exc:
        if isinstance(exc.code, str):
            raise UserError(f"loop {command}: {exc.code}") from None
        raise


class Model:
    """A trained LOOP model that predicts the poses of the parts in one image.

    Made by :func:`load`. Not thread-safe (one :meth:`predict` at a time): a per-call
    ``score_threshold`` sets the pose stage's ``min_score`` for that call.

    :ivar class_names: the class table's names, in index order.
    :ivar score_threshold: the default threshold (``auto``: the checkpoint's validation-best one).
    :ivar threshold_source: where it comes from, in words (what ``loop predict`` prints).
    :ivar warning: the warning ``loop predict`` prints for a weak model (what its validation
        found, what helps), or ``None`` (:func:`loop_core.model_health.warning`).
    :ivar meta: the checkpoint's (or sidecar's) record: detector, codec, classes, wrapper, ...
    :ivar path: the file loaded.
    """

    def __init__(self, predictor, meta: dict, path: Path, score_threshold="auto",
                 calibration=None, handeye=None):
        from loop_core.commands.predict import resolve_threshold
        from loop_core.model_health import warning

        self._predictor, self.meta, self.path = predictor, meta, Path(path)
        self.calibration, self.handeye = _cell_frames(calibration, handeye)
        self.warning = warning(meta)
        self.class_names = [str(c["name"]) for c in meta["classes"]]
        with _user_errors("predict"):
            self.score_threshold, self.threshold_source = resolve_threshold(score_threshold, meta)
        refiner = getattr(predictor, "pose_refiner", None)
        self._pose_config = refiner.config if refiner is not None else None

    @property
    def refines_poses(self) -> bool:
        """Whether the model has a pose stage (switched on)."""
        return self._pose_config is not None

    def predict(self, image, score_threshold: float | str | None = None) -> list[Pose]:
        """The poses of the parts in ``image``, highest score first.

        :param image: a BGR ``uint8`` array ``(H, W, 3)`` (OpenCV's ``cv2.imread``; ``(H, W)``
            grey and ``(H, W, 4)`` BGRA are converted), or the path of an image file.
        :param score_threshold: keep detections scoring at least this (``[0, 1]``, or
            ``"auto"``); ``None``: :attr:`score_threshold`.
        :return: one :class:`Pose` a part.
        """
        from loop_core.commands.predict import refine_only_output, resolve_threshold

        threshold = self.score_threshold
        if score_threshold is not None:
            with _user_errors("predict"):
                threshold = resolve_threshold(score_threshold, self.meta)[0]
        bgr = _as_bgr(image)
        refiner = getattr(self._predictor, "pose_refiner", None)
        if refiner is not None:  # as `loop predict`: refine only what can be output
            refiner.config = self._pose_config
            refine_only_output(self._predictor, threshold)
        pred = self._predictor([bgr])[0]
        refined = pred.get("pose_ok", np.zeros(len(pred["score"]), bool))
        keep = np.flatnonzero(np.asarray(pred["score"]) >= threshold)
        cell = [{} for _ in keep]
        if self.calibration is not None and len(keep):
            from loop_core.cell.records import add_table_poses

            name = str(image) if isinstance(image, (str, Path)) else "image"
            add_table_poses(cell, np.asarray(pred["obb"])[keep], self.calibration, name,
                            bgr.shape, self.handeye)
        poses = []
        for k, frames in zip(keep, cell):
            obb = tuple(float(v) for v in pred["obb"][k])
            c = int(pred["cls"][k])
            poses.append(Pose(self.class_names[c], c, obb, math.degrees(obb[4]) % 360.0,
                              float(pred["score"][k]), bool(refined[k]), frames.get("table"),
                              frames.get("robot")))
        return poses

    __call__ = predict

    def __repr__(self) -> str:
        return (f"Model({str(self.path)!r}, classes={self.class_names}, "
                f"score_threshold={self.score_threshold:g})")


def _as_bgr(image) -> np.ndarray:
    """``image`` (a path or an array) as an ``(H, W, 3)`` uint8 BGR array."""
    import os

    if isinstance(image, (str, os.PathLike)):
        from loop_core.inference import read_image

        return read_image(Path(image))  # unreadable or over MAX_IMAGE_PIXELS: a FormatError
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise TypeError(f"image: a uint8 array (BGR, as cv2.imread gives), not {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 3:
        return array
    import cv2

    if array.ndim == 2:
        return cv2.cvtColor(array, cv2.COLOR_GRAY2BGR)
    if array.ndim == 3 and array.shape[2] == 4:
        return cv2.cvtColor(array, cv2.COLOR_BGRA2BGR)
    raise ValueError(f"image: an (H, W, 3) BGR array (or (H, W) grey, (H, W, 4) BGRA), not "
                     f"shape {array.shape}")


def _cell_frames(calibration, handeye):
    """``(Calibration or None, (R, t_m) or None)`` of :func:`load`'s arguments: a file of
    ``loop calibrate`` or a :class:`~loop_core.cell.calibration.Calibration`; easy_handeye's YAML
    or an ``(R, t_m)`` pair, which needs a calibration."""
    from loop_core.errors import UserError

    if calibration is not None and not hasattr(calibration, "poses"):
        from loop_core.cell.calibration import Calibration

        calibration = Calibration.load(calibration)
    if handeye is None:
        return calibration, None
    if calibration is None:
        shown = handeye if isinstance(handeye, (str, Path)) else "(R, t)"
        raise UserError(f"handeye={shown} needs calibration=... too (the camera's pose over "
                        f"the table comes from loop calibrate)")
    if isinstance(handeye, (str, Path)):
        from loop_core.cell.calibration import read_handeye

        handeye = read_handeye(handeye)
    R, t = handeye
    return calibration, (np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3))


def load(path: str | Path, score_threshold: float | str = "auto", device=None,
         batch_size: int = 1, calibration=None, handeye=None, wrapper=None) -> Model:
    """A :class:`Model` from a checkpoint written by ``loop train`` (``best.ckpt``), or from an
    ONNX graph written by ``loop export`` (``model.onnx``, with its sidecar
    ``model.loop.json`` and pose templates beside it; needs ``onnxruntime``, runs on the CPU).

    :param score_threshold: the default of :meth:`Model.predict`: a number in ``[0, 1]``, or
        ``"auto"`` (the threshold that maximised the F-score on the validation frames, stored by
        ``loop train``; every detection the wrapper keeps for a model that stores none).
    :param device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (default: the process's,
        ``$LOOP_DEVICE`` or auto); checkpoints only.
    :param calibration: a file written by ``loop calibrate`` (or its
        :class:`~loop_core.cell.calibration.Calibration`): each :class:`Pose` gets its ``table``
        pose in mm, as ``loop predict calibration=`` writes it.
    :param handeye: easy_handeye's YAML of the fixed camera (or an ``(R, t_m)`` pair, a camera
        point ``p`` at ``R @ p + t`` in the base frame), with ``calibration``: each pose's
        ``robot`` pose too.
    :param wrapper: wrapper options over the checkpoint's (as ``loop predict +wrapper...``), e.g.
        ``{"pose": {"on_fail": "keep"}}``; checkpoints only.
    :raises loop_core.errors.CheckpointError: the file is not a LOOP model.
    """
    path = Path(path)
    calibration, handeye = _cell_frames(calibration, handeye)  # a bad file before the model
    if path.suffix.lower() == ".onnx":
        from loop_core.export import onnx_predictor

        if wrapper:
            raise ValueError(f"{path}: wrapper= options apply to a checkpoint; an ONNX graph's "
                             f"wrapper is fixed when it is exported (loop export)")

        predictor, meta = onnx_predictor(path)
    else:
        from loop_core.methods import loop_predictor

        predictor, meta = loop_predictor(path, batch_size=int(batch_size), device=device,
                                         wrapper_overrides=wrapper or None)
    return Model(predictor, meta, path, score_threshold, calibration, handeye)


# -- commands --------------------------------------------------------------------------------

def _value(value) -> str:
    """A Python value as a Hydra override's value (``True`` -> ``true``, a path quoted)."""
    import re

    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ",".join(f"{k}:{_value(v)}" for k, v in value.items()) + "}"
    text = str(value)
    if re.fullmatch(r"[A-Za-z0-9_./+-]+", text) and not text.startswith(("+", "-")):
        return text
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def overrides_list(overrides=None, **kwargs) -> list[str]:
    """Hydra override strings of ``overrides`` (a mapping ``{"train.epochs": 2}``, or strings
    ``"train.epochs=2"``) and keyword options (``seed=1``), in that order."""
    out: list[str] = []
    if isinstance(overrides, str):
        overrides = [overrides]
    if isinstance(overrides, Mapping):
        kwargs = {**overrides, **kwargs}
    elif overrides:
        out += [str(o) for o in overrides]
    out += [f"{k}={_value(v)}" for k, v in kwargs.items()]
    return out


def _compose(command: str, overrides: Sequence[str]):
    """``(config, Hydra's choices)`` of ``loop <command> overrides``: the command line's checks
    (an unknown detector, ``+progress``, ``experiment=``) and the same composition."""
    from loop_core import cli
    from loop_core.config import compose, split_searchpath_override, unlocked
    from loop_core.errors import ConfigError

    user_dirs, rest = split_searchpath_override(list(overrides))
    error = (cli._check_detector_override(rest, user_dirs) or cli._check_common_options(rest)
             or cli._check_experiment(command, rest, user_dirs))
    if error:
        raise ConfigError(f"loop {command}: {error}")
    cfg = compose(command, list(overrides), return_hydra_config=True)
    choices = dict(cfg.hydra.runtime.choices)
    with unlocked(cfg):
        del cfg["hydra"]
    return cfg, choices


@contextmanager
def _device(cfg):
    """The run's ``device`` option as the process's device while the command runs (as
    ``loop <command>`` sets it), the caller's afterwards."""
    from loop_core import device as devices

    previous = devices._default
    devices.set_default(cfg.get("device"))
    try:
        yield
    finally:
        devices._default = previous


def train(dataset_root: str | Path, out: str | Path, detector: str = "yolov3_tiny",
          overrides=None, **options) -> Path:
    """Train a LOOP model as ``loop train dataset.root=<dataset_root> out=<out>
    detector=<detector> <overrides>`` does; the path of its ``best.ckpt``.

    :param dataset_root: a native dataset (``dataset.yaml``: what ``loop label`` writes).
    :param out: the run's folder (checkpoints, ``history.json``); ``resume=True`` continues it.
    :param detector: a detector preset or plugin (``loop plugins``).
    :param overrides: Hydra overrides, a mapping ``{"train.epochs": 2, "codec.angle_step": 20}``
        or strings ``["train=smoke", "train.epochs=2"]``; keyword ``options`` are overrides too
        (``seed=1``, ``progress=False``, ``resume=True``).
    :raises loop_core.errors.UserError: a bad option or dataset; or the run's safety cap
        (``train.time_budget_min``) stopped it before its last epoch (its ``best.ckpt`` is
        kept; rerun with ``resume=True`` and a larger cap).
    """
    from loop_core.errors import UserError

    args = [f"dataset.root={_value(str(dataset_root))}", f"out={_value(str(out))}",
            f"detector={_value(detector)}", *overrides_list(overrides, **options)]
    cfg, choices = _compose("train", args)
    from loop_core.commands.train import run

    with _user_errors("train"), _device(cfg):
        code, folder = run(cfg, preset=choices.get("detector"))
    best = Path(folder) / "best.ckpt"
    if code != 0:
        raise UserError(f"loop train: not done: the safety cap (train.time_budget_min) stopped "
                        f"it; {best} holds the best model so far (rerun with resume=True and a "
                        f"larger train.time_budget_min to finish it)")
    return best


def label(videos: str | Path, first_labels: str | Path, out: str | Path, overrides=None,
          **options) -> Path:
    """Label every frame of ``videos`` (a video file, an image folder, or a folder of them) from
    the hand-made labels of each one's frame 0, as ``loop label video=<videos>
    first=<first_labels> out=<out> <overrides>`` does; the path of the native dataset written.

    :param first_labels: a labelled dataset (native, original LOOP, DOTA, YOLO-OBB, CVAT XML) or
        a folder of exports, one per video, named after it.
    :param overrides: as :func:`train` (e.g. ``{"propagate.min_inliers": 30}``, ``force=True``).
    :raises loop_core.errors.UserError: a bad video, label file or option, or a video whose
        labelling failed (the others are in the dataset).
    """
    from loop_core.errors import UserError

    args = [f"video={_value(str(videos))}", f"first={_value(str(first_labels))}",
            f"out={_value(str(out))}", *overrides_list(overrides, **options)]
    cfg, _ = _compose("label", args)
    from loop_core.commands.label import run

    with _user_errors("label"), _device(cfg):
        try:
            result = run(cfg)
        except UserError:
            raise
        except (FileNotFoundError, ValueError, TypeError) as exc:  # what `loop label` prints
            raise UserError(f"loop label: {exc}") from exc
    if result["failed"]:
        failed = "; ".join(f"{f['name']}: {f['error']}" for f in result["failed"])
        raise UserError(f"loop label: {len(result['failed'])} video(s) failed ({failed}); the "
                        f"others are in {result['out']}")
    return Path(result["out"])
