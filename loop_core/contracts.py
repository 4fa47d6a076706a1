"""The typed contracts of what a plugin provides: a detector, a baseline, a dataset format.

Each contract is a :class:`typing.Protocol` of the **required** members. The **optional** members
are listed in :data:`DETECTOR_OPTIONAL`, :data:`BASELINE_OPTIONAL` and :data:`FORMAT_OPTIONAL`
with the default that applies when a plugin leaves them out, and they are read only through the
accessors of this module (never ``getattr(obj, name, default)`` elsewhere), so the default of each
is stated once, here, and is the same for the bundled plugins and a third party's.

:func:`check_detector`, :func:`check_baseline` and :func:`check_format` say what a plugin object
lacks (``loop_core.kit.testing`` uses them in a plugin's own tests).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence, runtime_checkable


# -- detector ------------------------------------------------------------------------------------

@runtime_checkable
class Detector(Protocol):
    """An axis-aligned detector: what a ``kind="detector"`` factory returns.

    Required: a ``torch.nn.Module`` (``train()``, ``eval()``, ``parameters()``,
    ``state_dict()``) that follows torchvision's detection contract:

    * train mode: ``model(images, targets) -> {loss_name: scalar tensor}`` (the losses are summed);
    * eval mode: ``model(images) -> [{"boxes": (N,4) xyxy, "labels": (N,) int64, "scores": (N,)}]``.

    ``images`` is a list of float tensors ``(3,H,W)`` in ``[0,1]``, RGB; ``targets`` a list of
    ``{"boxes": (N,4) float xyxy pixels, "labels": (N,) int64}`` with labels
    ``0..num_classes-1`` (LOOP's expanded classes; no background index is reserved).

    Optional (default when absent):

    * ``backbone_parameters() -> Iterable[Parameter]``: the parameters frozen during the first
      ``train.freeze_backbone_epochs`` epochs. Default: none (nothing is frozen).
    * ``backbone_is_pretrained: bool``: whether the backbone starts from trained weights; only
      then is it frozen. Default: **False** (a backbone the model does not declare pretrained
      is random, and freezing random features would only hurt).
    * ``prepare(boxes_wh: np.ndarray) -> None``: called once before training with the ``(N,2)``
      widths and heights of the training AABBs (e.g. YOLOv3's anchors by k-means). Default: not
      called.
    * ``training_note(device_type: str) -> str | None``: what a user must know before training
      this model on that kind of device (``"cpu"``, ``"cuda"``), e.g. that it is a GPU detector
      on a CPU; ``loop train`` prints it as a warning. Default: nothing to say.
    """

    def __call__(self, images: Sequence[Any], targets: Sequence[Mapping] | None = None) -> Any: ...

    def train(self, mode: bool = True) -> Any: ...

    def eval(self) -> Any: ...

    def parameters(self, recurse: bool = True) -> Iterable[Any]: ...

    def state_dict(self, *args, **kwargs) -> dict: ...


#: The optional members of a detector and their defaults.
DETECTOR_OPTIONAL = {
    "backbone_parameters": "none: nothing is frozen",
    "backbone_is_pretrained": False,
    "prepare": "not called",
    "training_note": "nothing to say",
}


def backbone_parameters(model) -> list:
    """The model's backbone parameters (``[]`` when it declares none)."""
    fn = getattr(model, "backbone_parameters", None)
    return list(fn()) if callable(fn) else []


def backbone_is_pretrained(model) -> bool:
    """The model's ``backbone_is_pretrained`` (default **False**: a backbone not declared
    pretrained is not frozen)."""
    value = getattr(model, "backbone_is_pretrained", DETECTOR_OPTIONAL["backbone_is_pretrained"])
    return bool(value)


def has_prepare(model) -> bool:
    """Whether the model has ``prepare(boxes_wh)``."""
    return callable(getattr(model, "prepare", None))


def prepare(model, boxes_wh) -> bool:
    """Call the model's ``prepare(boxes_wh)`` when it has one; whether it was called."""
    fn = getattr(model, "prepare", None)
    if not callable(fn):
        return False
    fn(boxes_wh)
    return True


def training_note(model, device_type: str) -> str | None:
    """The model's ``training_note(device_type)`` (``None`` when it has none or nothing to say)."""
    fn = getattr(model, "training_note", None)
    note = fn(str(device_type)) if callable(fn) else None
    return str(note) if note else None


def check_detector(model) -> list[str]:
    """What ``model`` lacks of the detector contract (an empty list when it meets it)."""
    problems = [f"missing {name}()" for name in ("train", "eval", "parameters", "state_dict")
                if not callable(getattr(model, name, None))]
    if not callable(model):
        problems.append("not callable: model(images, targets) / model(images)")
    for name in ("backbone_parameters", "prepare", "training_note"):
        if hasattr(model, name) and not callable(getattr(model, name)):
            problems.append(f"{name} must be a method")
    flag = getattr(model, "backbone_is_pretrained", False)
    if not isinstance(flag, bool):
        problems.append(f"backbone_is_pretrained must be a bool, got {type(flag).__name__}")
    return problems


# -- baseline ------------------------------------------------------------------------------------

@runtime_checkable
class Baseline(Protocol):
    """A handcrafted method that predicts oriented boxes itself: what a ``kind="baseline"``
    factory returns.

    Required:

    * ``fit(dataset, cfg) -> None``: build its models from labelled frames (``dataset`` a
      :class:`loop_core.data.Dataset` of the frames to learn from, ``cfg`` its options);
    * ``predict(images) -> [{"obb": (N,5), "cls": (N,), "score": (N,)}]``: per BGR uint8 image,
      in LOOP's OBB convention.

    Optional (default when absent):

    * ``save(path) -> None`` and ``load(path) -> None``: a cache of what ``fit`` built, so that a
      rerun does not fit again. Default: no cache (``fit`` runs every time). Both or neither.
    """

    def fit(self, dataset: Any, cfg: Any) -> None: ...

    def predict(self, images: Sequence[Any]) -> list[dict]: ...


BASELINE_OPTIONAL = {"save": "no cache: fit runs every time", "load": "no cache"}


def can_cache(baseline) -> bool:
    """Whether the baseline has both ``save(path)`` and ``load(path)``."""
    return callable(getattr(baseline, "save", None)) and callable(getattr(baseline, "load", None))


def check_baseline(obj) -> list[str]:
    """What ``obj`` lacks of the baseline contract (an empty list when it meets it)."""
    problems = [f"missing {name}()" for name in ("fit", "predict")
                if not callable(getattr(obj, name, None))]
    if callable(getattr(obj, "save", None)) != callable(getattr(obj, "load", None)):
        problems.append("save() and load() go together (a cache needs both)")
    return problems


# -- dataset format ------------------------------------------------------------------------------

@runtime_checkable
class DatasetFormat(Protocol):
    """A reader/writer of an on-disk dataset format (hook ``loop_dataset_formats``).

    Required:

    * ``name: str``: the name users pass as ``format=`` / ``first_format=``;
    * ``read(path, classes=None) -> Dataset``: ``classes`` a class table to read against (a
      Dataset, ClassInfo rows, names or a class file; instances of other classes are a
      :class:`~loop_core.data.FormatError`);
    * ``write(dataset, path) -> None``.

    Optional (default when absent):

    * ``description: str``: one line for listings. Default: ``""``.
    * ``sniff(path) -> bool``: whether ``path`` (a folder or a label file) is in this format, for
      :func:`loop_core.data.formats.sniff_format`. Default: never claims a path (the format is
      used only when named).
    * a ``check_images`` keyword of ``read``: when the format holds image sizes in its labels and
      can read them without the images (first-frame labels of a video). Default: not passed.
    """

    name: str

    def read(self, path: str | Path, classes: Any = None) -> Any: ...

    def write(self, dataset: Any, path: str | Path) -> None: ...


FORMAT_OPTIONAL = {"description": "", "sniff": "never claims a path",
                   "check_images": "not passed"}


def format_description(fmt) -> str:
    return str(getattr(fmt, "description", FORMAT_OPTIONAL["description"]) or "")


def format_sniffs(fmt, path: Path) -> bool:
    """``fmt.sniff(path)``; False for a format without ``sniff``."""
    fn = getattr(fmt, "sniff", None)
    return bool(fn(path)) if callable(fn) else False


def reads_without_images(fmt) -> bool:
    """Whether ``fmt.read`` takes the ``check_images`` keyword."""
    import inspect

    try:
        return "check_images" in inspect.signature(fmt.read).parameters
    except (TypeError, ValueError):  # pragma: no cover - a builtin
        return False


def check_format(fmt) -> list[str]:
    """What ``fmt`` lacks of the dataset-format contract (an empty list when it meets it)."""
    problems = []
    if not isinstance(getattr(fmt, "name", None), str):
        problems.append("missing name (a str)")
    problems += [f"missing {name}()" for name in ("read", "write")
                 if not callable(getattr(fmt, name, None))]
    if hasattr(fmt, "sniff") and not callable(fmt.sniff):
        problems.append("sniff must be a function of a path")
    return problems


#: A detector factory: ``factory(num_classes, cfg) -> Detector``; a baseline's the same.
Factory = Callable[[int, Any], Any]

__all__ = ["BASELINE_OPTIONAL", "Baseline", "DETECTOR_OPTIONAL", "DatasetFormat", "Detector",
           "FORMAT_OPTIONAL", "Factory", "backbone_is_pretrained", "backbone_parameters",
           "can_cache", "check_baseline", "check_detector", "check_format", "format_description",
           "format_sniffs", "has_prepare", "prepare", "reads_without_images", "training_note"]
