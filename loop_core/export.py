"""ONNX export of a LOOP model, and the small post-processing that completes it.

The exported graph is the detector plugin's module in eval mode: input ``image`` float32
``(3, H, W)`` RGB in ``[0, 1]``, any size for a detector whose module says its graph keeps the
size dynamic (``onnx_any_size``: yolov3), else the size it was traced at (``loop export height=
width=``, recorded in the sidecar as ``input_hw``: a resizing traced as constants gives wrong
boxes at other sizes, which :func:`predict_image` and :func:`onnx_predictor` refuse), outputs ``boxes (M,4)`` xyxy pixels,
``labels (M,)`` expanded classes and ``scores (M,)``. The LOOP decode stays outside the graph, in
:func:`postprocess`: bin-aware NMS, angle refinement and u2o, plain NumPy (no custom ONNX ops,
so any runtime runs the graph). ``<model>.loop.json`` beside the ``.onnx`` file holds what
:func:`postprocess` needs (codec, class table, wrapper options)::

    import onnxruntime as ort
    from loop_core.export import load_sidecar, postprocess
    session = ort.InferenceSession("model.onnx")
    meta = load_sidecar("model.onnx")
    boxes, labels, scores = session.run(None, {"image": image_chw_float32})
    pred = postprocess(boxes, labels, scores, meta, image=image_bgr)  # {"obb": (K,5), "cls", "score"}

With ``image=`` (the BGR uint8 frame the graph saw) the pose stage runs too, from the templates in
``<model>.pose.npz`` beside the sidecar (written when the model has a pose stage); without it,
the poses are the detector's coarse ones. The sidecar records which templates belong to the model
(``"pose_templates"``: the file's name and digest, or ``null`` for a model without a pose stage):
an export removes another model's ``.pose.npz`` at its path, and :func:`load_sidecar` reads only
the recorded file, refusing one whose bytes differ (:class:`~loop_core.errors.CheckpointError`).
The box stage (:mod:`loop_core.box_stage`), when the model has one, goes the same way: its
network's weights in ``<model>.boxes.npz``, recorded as ``"box_stage"``; with ``image=`` it moves
the boxes before the pose stage (it runs in PyTorch, on the CPU).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from loop_core.codec import AngleCodec
from loop_core.data.model import ClassInfo
from loop_core.io import atomic_open, atomic_write_json, read_record
from loop_core.model_io import make_wrapper

SIDECAR_SUFFIX = ".loop.json"
POSE_SUFFIX = ".pose.npz"
BOXES_SUFFIX = ".boxes.npz"


def sidecar_path(onnx_path: str | Path) -> Path:
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(onnx_path.stem + SIDECAR_SUFFIX)


class _ExportAdapter(torch.nn.Module):
    """One image in, ``(boxes, labels, scores)`` out, in that order (a detector's output dict
    has no fixed key order, and ONNX outputs are positional)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor):
        out = self.model([image])[0]
        return out["boxes"], out["labels"], out["scores"]


def export_onnx(model: torch.nn.Module, meta: dict, path: str | Path, height: int = 480,
                width: int = 640, opset: int = 17, pose: dict | None = None,
                boxes: dict | None = None) -> Path:
    """Export ``model`` (eval mode) to ``path`` (atomic), then the pose stage's templates
    (``pose``: its state, ``wrapper.pose.state()``; ``None``: the model has none, and a
    ``.pose.npz`` already at ``path``, another model's, is removed) and the box stage's weights
    (``boxes``: ``wrapper.boxes.state()``, likewise), then the sidecar that records
    them (written last: a killed export leaves no sidecar that names other files than its
    own, see :func:`load_sidecar`); returns ``path``."""
    path = Path(path)
    model.eval()
    from loop_core.device import model_device

    example = torch.rand(3, height, width).to(model_device(model))  # traced where the model is
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with atomic_open(path, "wb") as fh:
            torch.onnx.export(_ExportAdapter(model).eval(), (example,), fh, opset_version=opset, dynamo=False,
                              input_names=["image"], output_names=["boxes", "labels", "scores"],
                              dynamic_axes={"image": {1: "height", 2: "width"},
                                            "boxes": {0: "detections"}, "labels": {0: "detections"},
                                            "scores": {0: "detections"}})
    records = {POSE_RECORD: _write_beside(path, pose, write_pose_templates, pose_path),
               BOXES_RECORD: _write_beside(path, boxes, write_box_stage, boxes_path)}
    atomic_write_json(sidecar_path(path), {**meta, **records,
                                           INPUT_HW: traced_input_hw(model, height, width)})
    return path


def _write_beside(onnx_path: Path, state, write, file_path) -> dict | None:
    """The sidecar's record of a file written beside the graph: ``write(onnx_path, state)``'s
    name and digest; ``None`` without a ``state``, another model's file at ``file_path``
    removed."""
    if state is None:
        file_path(onnx_path).unlink(missing_ok=True)
        return None
    written = write(onnx_path, state)
    return {"file": written.name, "blake2b": _file_digest(written)}


def traced_input_hw(model: torch.nn.Module, height: int, width: int) -> list[int] | None:
    """The sidecar's :data:`INPUT_HW` of ``model`` traced at ``height x width``: ``None`` for a
    plugin whose graph keeps the size dynamic and says so (``onnx_any_size``); another's is
    known right at the traced size only."""
    return None if getattr(model, "onnx_any_size", False) else [int(height), int(width)]


#: The sidecar's key of the ``[H, W]`` the graph was traced at, the only input size it is known
#: to give the right boxes for, or ``null`` for a detector whose graph takes any size (its module's
#: ``onnx_any_size``, as yolov3's: tests/test_export.py checks its graph against PyTorch).
INPUT_HW = "input_hw"


def graph_input(image: np.ndarray, meta: dict, where: str = "the exported graph") -> np.ndarray:
    """:func:`chw_input` of a BGR uint8 image, refused (``UserError``, with the fix) when the
    sidecar ``meta`` records another traced size than the image's (a sidecar written before the
    size was recorded is not checked)."""
    traced = meta.get(INPUT_HW)
    h, w = image.shape[:2]
    if traced is not None and [h, w] != list(traced):
        from loop_core.errors import UserError

        th, tw = traced
        fix = (f"a quarter turn of wrapper.views ({h}x{w} of a {th}x{tw} frame): run the graph "
               f"with views=[rot180] or views=() (export.onnx_predictor, export.predict_image), "
               f"or predict with the checkpoint" if (h, w) == (tw, th) and h != w else
               f"export the model again at this size (loop export height={h} width={w}), or "
               f"predict with the checkpoint")
        raise UserError(f"{where}: traced at {th}x{tw} (H x W), it gives the right boxes only for "
                        f"images of that size; this image is {h}x{w}: {fix}")
    return chw_input(image)


def graph_views(meta: dict, views) -> tuple:
    """The ``views`` the graph of sidecar ``meta`` runs exactly: those that keep a frame of the
    traced size at that size (:func:`loop_core.views.view_size`: on a non-square graph, all but
    the quarter turns; every view on a graph of any size). What :func:`predict_image` and
    :func:`onnx_predictor` run when they are given no views; ``loop export`` says when it drops
    the model's own."""
    from loop_core.views import view_size

    traced = meta.get(INPUT_HW)
    return tuple(v for v in views if traced is None or list(view_size(v, *traced)) == traced)


def check_graph_views(meta: dict, views, where: str = "the exported graph") -> None:
    """Refuse (``UserError``) views that the graph cannot run (not in :func:`graph_views`)."""
    cannot = [v for v in views if v not in graph_views(meta, views)]
    if not cannot:
        return
    from loop_core.errors import UserError

    th, tw = meta[INPUT_HW]
    raise UserError(f"{where}: traced at {th}x{tw} (H x W), it gives the right boxes only for "
                    f"images of that size, and the views {', '.join(cannot)} of its wrapper turn a "
                    f"frame to {tw}x{th}: run it with views=[rot180] or views=() "
                    f"(export.onnx_predictor(..., views=...), export.predict_image(..., "
                    f"views=...)), or predict with the checkpoint (loop_core.load of best.ckpt)")


def run_views(meta: dict, own, asked, where: str = "the exported graph") -> tuple:
    """The views an exported graph runs: ``asked`` (refused by :func:`check_graph_views` when
    it cannot run them), or with ``asked=None`` the sidecar wrapper's ``own`` that it can run
    (:func:`graph_views`)."""
    if asked is None:
        return graph_views(meta, own)
    check_graph_views(meta, asked, where)
    return tuple(asked)


#: The sidecar's key naming the pose templates exported with the model (``null``: none).
POSE_RECORD = "pose_templates"
#: ... and the box stage's weights (``null``: none).
BOXES_RECORD = "box_stage"
#: The most bytes a ``.boxes.npz``'s arrays may hold (the network is 4.7 MB).
BOXES_FILE_LIMIT = 32 << 20


def _file_digest(path: Path) -> str:
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def pose_path(onnx_path: str | Path) -> Path:
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(onnx_path.stem + POSE_SUFFIX)


def write_pose_templates(onnx_path: str | Path, state: dict) -> Path:
    """The pose stage's templates beside the ONNX model, as a plain ``.npz`` (no pickle)."""
    arrays = {"version": np.asarray(state["version"]),
              "off": np.asarray(state.get("off", []), dtype=np.int64)}  # parts passed unrefined
    for c, part in enumerate(state["templates"]):
        if part is None:
            continue
        for key in ("intensity", "edges", "w_intensity", "w_edges"):
            arrays[f"{c}/{key}"] = np.asarray(part[key], dtype=np.float32)
        arrays[f"{c}/top"] = np.asarray([part["top_w"], part["top_h"]], dtype=np.float64)
        if part.get("length_px") is not None:  # the length start (``wrapper.pose.length_start``)
            arrays[f"{c}/length_px"] = np.asarray(float(part["length_px"]), dtype=np.float64)
    path = pose_path(onnx_path)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def read_pose_templates(onnx_path: str | Path, num_classes: int) -> dict | None:
    """The inverse of :func:`write_pose_templates` (``None`` when the model has none); a file
    that is not one (not a ``.npz``, members missing or of the wrong shape, values not finite:
    :func:`loop_core.model_io.pose_state_problem`) is a :class:`CheckpointError` naming it."""
    from loop_core.model_io import pose_state_problem

    path = pose_path(onnx_path)
    if not path.is_file():
        return None
    refuse = _refuser(path, onnx_path, "the pose templates")

    def parse(data) -> dict:
        names = set(data.files)
        wanted = ["version"] + [f"{c}/{k}" for c in range(num_classes) if f"{c}/top" in names
                                for k in ("intensity", "edges", "w_intensity", "w_edges")]
        missing = [k for k in wanted if k not in names]
        if missing:
            raise refuse(f"it has no member {', '.join(map(repr, missing[:4]))}")
        parts = []
        for c in range(num_classes):
            if f"{c}/top" not in names:
                parts.append(None)
                continue
            top = data[f"{c}/top"]
            part = {**{k: data[f"{c}/{k}"] for k in ("intensity", "edges", "w_intensity",
                                                     "w_edges")},
                    "top_w": float(top[0]), "top_h": float(top[1])}
            if f"{c}/length_px" in data:
                part["length_px"] = float(data[f"{c}/length_px"])
            parts.append(part)
        off = [int(c) for c in data["off"].ravel()] if "off" in names else []
        return {"version": int(data["version"]), "templates": parts, "off": off}

    state = _read_npz(path, pose_file_limit(num_classes), refuse, parse)
    problem = pose_state_problem(state, num_classes)
    if problem:
        raise refuse(f"its templates {problem}")
    return state


def pose_file_limit(num_classes: int) -> int:
    """The most bytes the arrays of a ``.pose.npz`` of ``num_classes`` classes may hold: one
    template a class, each of at most :data:`~loop_core.pose.options.MAX_TEMPLATE_SIDE` a side
    (its channels per level and its weights, float32), plus 1 MiB."""
    from loop_core.pose.align import LEVELS
    from loop_core.pose.options import MAX_TEMPLATE_SIDE

    per_class = (2 * len(LEVELS) + 2) * 4 * MAX_TEMPLATE_SIDE ** 2
    return max(1, int(num_classes)) * per_class + (1 << 20)


def _refuser(path: Path, onnx_path, what: str):
    """``refuse(problem) -> CheckpointError`` for a file beside an export: it names the file,
    the problem, ``what`` it should be and the fix."""
    from loop_core.errors import CheckpointError

    def refuse(problem: str) -> CheckpointError:
        return CheckpointError(f"{path}: {problem}: not {what} `loop export` writes; export the "
                               f"model again (loop export checkpoint=... out={Path(onnx_path)})")
    return refuse


def _read_npz(path: Path, limit: int, refuse, parse):
    """``parse(data)`` of the ``.npz`` at ``path`` (read without pickles, refused before it is
    decompressed when over ``limit`` bytes, :func:`check_npz_size`); a file that cannot be
    read so is ``refuse``'s error."""
    import zipfile

    from loop_core.errors import CheckpointError

    try:
        check_npz_size(path, limit, refuse)
        with np.load(path, allow_pickle=False) as data:
            return parse(data)
    except CheckpointError:
        raise
    except (KeyError, ValueError, TypeError, IndexError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise refuse(f"it cannot be read as one ({type(exc).__name__}: {exc})") from None


def check_npz_size(path: Path, limit: int, refuse) -> None:
    """Refuse (``raise refuse(problem)``) an ``.npz`` whose arrays would take more than
    ``limit`` bytes once read, before any is decompressed: the members' sizes the zip declares
    and the shapes their ``.npy`` headers declare (a deflate bomb of a few MB reached 6.7 GB)."""
    import zipfile

    with zipfile.ZipFile(path) as archive:
        members = archive.infolist()
        declared = sum(m.file_size for m in members)
        if declared > limit:
            raise refuse(f"its members hold {declared} bytes uncompressed, over the limit of "
                         f"{limit} for its classes (a deflate bomb?)")
        total = 0
        for member in members:
            with archive.open(member) as fh:
                version = np.lib.format.read_magic(fh)
                shape, _, dtype = (np.lib.format.read_array_header_1_0(fh) if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0(fh))
            total += int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
            if total > limit:
                raise refuse(f"its arrays' headers declare more than {limit} bytes, the limit "
                             f"for its classes (a deflate bomb?)")


def boxes_path(onnx_path: str | Path) -> Path:
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(onnx_path.stem + BOXES_SUFFIX)


def write_box_stage(onnx_path: str | Path, state: dict) -> Path:
    """The box stage's weights beside the ONNX model, as a plain ``.npz`` (no pickle)."""
    arrays = {"version": np.asarray(state["version"]), "crop": np.asarray(state["crop"]),
              "classes": np.asarray(int(state.get("classes", 0)))}
    for key, value in state["weights"].items():
        arrays[f"weights/{key}"] = torch.as_tensor(value).cpu().numpy()
    path = boxes_path(onnx_path)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def read_box_stage(onnx_path: str | Path) -> dict | None:
    """The inverse of :func:`write_box_stage` (``None`` when there is no file); one that is not
    such a file is a :class:`CheckpointError` naming it."""
    path = boxes_path(onnx_path)
    if not path.is_file():
        return None
    refuse = _refuser(path, onnx_path, "the box stage")

    def parse(data) -> dict:
        return {"version": int(data["version"]), "crop": [int(v) for v in data["crop"]],
                "classes": int(data["classes"]) if "classes" in data.files else 0,
                "weights": {k[len("weights/"):]: torch.from_numpy(data[k].copy())
                            for k in data.files if k.startswith("weights/")}}

    state = _read_npz(path, BOXES_FILE_LIMIT, refuse, parse)
    try:
        _built_box_stage(state)  # checked by building it, once: sidecar_wrapper reuses it
    except ValueError as exc:
        raise refuse(f"it {exc}") from None
    return state


def _recorded_file(meta: dict, key: str, path: Path, sidecar: Path, onnx_path) -> bool:
    """Whether the sidecar records a file under ``key`` (``False``: ``null``, the model has
    none); a recorded file that is missing or whose bytes differ is a :class:`CheckpointError`."""
    record = meta[key]
    if record is None:
        return False
    if not path.is_file() or _file_digest(path) != record.get("blake2b"):
        from loop_core.errors import CheckpointError

        what = "is missing" if not path.is_file() else "is not the one exported with it"
        raise CheckpointError(
            f"{path} {what} (its sidecar {sidecar} records its digest): export the model "
            f"again (loop export checkpoint=... out={Path(onnx_path)})")
    return True


def load_sidecar(onnx_path: str | Path) -> dict:
    """The sidecar of an exported model (with its pose templates, when it has them, under
    ``"pose"``, and its box stage under ``"boxes"``)."""
    path = sidecar_path(onnx_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: it is written by `loop export` beside the model")
    meta = read_record(path, f"export the model again (loop export checkpoint=... "
                             f"out={Path(onnx_path)})")
    if BOXES_RECORD in meta and _recorded_file(meta, BOXES_RECORD, boxes_path(onnx_path), path,
                                               onnx_path):
        meta["boxes"] = read_box_stage(onnx_path)
    # the templates exported with the model, and only those (an older sidecar: as found); no
    # pose stage: a .pose.npz beside it is another model's, not read
    if POSE_RECORD in meta and not _recorded_file(meta, POSE_RECORD, pose_path(onnx_path), path,
                                                  onnx_path):
        return meta
    pose = read_pose_templates(onnx_path, len(meta["classes"]))
    if pose is not None:
        meta["pose"] = pose
    return meta


def sidecar_wrapper(meta: dict, pose: bool = True):
    """The LOOP wrapper a sidecar describes (with its box and pose stages when ``pose`` and the
    sidecar carries them)."""
    classes = [ClassInfo(**c) for c in meta["classes"]]
    codec = AngleCodec(len(classes), step_deg=meta["codec"]["step_deg"],
                       symmetry=meta["codec"]["symmetry"])
    wrapper = make_wrapper(classes, codec, meta["wrapper"], shape_modes=meta.get("shape_modes"))
    if pose and meta.get("pose") is not None:
        wrapper.attach_pose(meta["pose"])
    if pose and meta.get("boxes") is not None:
        wrapper.boxes = _built_box_stage(meta["boxes"]).configured(wrapper.config.boxes)
    return wrapper


#: Box stages built from sidecars' states, by the state's identity, with the state itself (so
#: that its id is not reused while the entry lives): :func:`postprocess` and
#: :func:`predict_image` build a sidecar's wrapper for every image, and the network took 12 ms
#: to build, against 0.4 ms for the rest of the wrapper.
_BOX_STAGES: dict[int, tuple[dict, object]] = {}
_BOX_STAGES_KEPT = 4


def _built_box_stage(state: dict):
    """The :class:`~loop_core.box_stage.BoxStage` of a sidecar's box state, built once."""
    from loop_core.box_stage.stage import BoxStage

    entry = _BOX_STAGES.get(id(state))
    if entry is None or entry[0] is not state:
        while len(_BOX_STAGES) >= _BOX_STAGES_KEPT:
            _BOX_STAGES.pop(next(iter(_BOX_STAGES)))
        entry = _BOX_STAGES[id(state)] = (state, BoxStage.from_state(state))
    return entry[1]


def postprocess(boxes, labels, scores, meta: dict, image: np.ndarray | None = None) -> dict:
    """Raw ONNX outputs of one image -> oriented predictions (the LOOP wrapper's decode, and
    the box and pose stages when ``image`` is given and ``meta`` carries them). One view: the
    outputs of the image itself (:func:`onnx_predictor` runs the wrapper's ``views`` too)."""
    wrapper = sidecar_wrapper(meta, pose=image is not None)
    return wrapper.decode(np.asarray(boxes), np.asarray(labels), np.asarray(scores), image=image)


def chw_input(image: np.ndarray) -> np.ndarray:
    """A BGR uint8 ``(H, W, 3)`` image as the graph's input: float32 ``(3, H, W)`` RGB in [0, 1]."""
    return np.ascontiguousarray(image[:, :, ::-1].transpose(2, 0, 1), np.float32) / 255


def predict_image(run, meta: dict, image: np.ndarray, views=None) -> dict:
    """One BGR uint8 image's oriented predictions from an exported graph, as ``loop_core.load``
    gives them: the image and each of the sidecar wrapper's ``views`` of it through ``run``
    (``run(chw) -> (boxes, labels, scores)``, e.g. ``lambda x: session.run(None, {"image": x})``
    with :func:`chw_input`'s array), the views' boxes fused, then the pose stage on the image.

    :param views: view names over the sidecar's (``None``: the sidecar wrapper's that the graph
        can run, :func:`graph_views`; ``()``: the image alone, as :func:`postprocess`).
    """
    wrapper = sidecar_wrapper(meta)
    views = run_views(meta, wrapper.config.views, views)
    return wrapper.predict_views([image], lambda ims: [tuple(run(graph_input(im, meta)))
                                                       for im in ims], views)[True][0]


def onnx_predictor(onnx_path: str | Path, threads: int | None = None, views=None):
    """``(predictor, sidecar)`` of an exported model run by onnxruntime (CPU): the predictor
    has :func:`loop_core.methods.loop_predictor`'s interface (a list of BGR uint8 images in, one
    oriented prediction dict each out, ``pose_refiner`` the pose stage or ``None``), the graph
    plus :func:`postprocess` with the image (the pose stage included), the image also seen in
    the wrapper's ``views`` (as :func:`loop_core.inference.predict_oriented`). ``threads``: the
    session's intra-op threads (``None``: onnxruntime's default, one per core). ``views``:
    view names over the sidecar wrapper's (``()``: each image alone)."""
    from loop_core.errors import CheckpointError

    try:
        import onnxruntime as ort
    except ImportError:
        raise CheckpointError(f"{onnx_path}: running an ONNX model needs onnxruntime "
                              f"(pip install onnxruntime), or load the checkpoint") from None
    meta = load_sidecar(onnx_path)
    wrapper = sidecar_wrapper(meta)
    views = run_views(meta, wrapper.config.views, views, str(onnx_path))
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = int(threads)
    # no busy-waiting between runs: the pose stage's threads work on the same cores right after
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])

    def detect(images):
        return [tuple(session.run(None, {"image": graph_input(image, meta, str(onnx_path))}))
                for image in images]

    def predict(images):
        return wrapper.predict_views(list(images), detect, views)[True]

    predict.pose_refiner = wrapper.pose if wrapper.refines_poses else None
    predict.views = views  # the views each image is also seen in through the graph
    return predict, meta
