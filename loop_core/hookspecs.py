"""The hook specifications of LOOP: everything a plugin can contribute.

A LOOP plugin is any Python distribution that declares an entry point in the group
``loop.plugins`` pointing at a module (or object) with functions marked ``@hookimpl``::

    # pyproject.toml of your package
    [project.entry-points."loop.plugins"]
    mydet = "my_package.plugin"

    # my_package/plugin.py
    from loop_core.hookspecs import hookimpl

    @hookimpl
    def loop_register_plugins(registry):
        registry.add("mydet", build_mydet, {"lr": 1e-3}, kind="detector")

The bundled detectors (``plugins/yolov3``, ``plugins/ssd``, ``plugins/fasterrcnn``) and baselines
(``baselines/sift``, ``baselines/bold``) are registered exactly this way. Every hook carries the
project prefix ``loop_``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:  # pragma: no cover - typing only
    from loop_core.registry import Registry

PROJECT_NAME = "loop"
ENTRY_POINT_GROUP = "loop.plugins"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def loop_register_plugins(registry: "Registry") -> None:
    """Register the detectors and baselines that this plugin provides.

    Called once per process, when the plugin manager is created, before any configuration is
    composed. Call ``registry.add(name, factory, config, kind=...)`` once per model:

    :param registry: the :class:`loop_core.registry.Registry` to fill.

    ``kind="detector"``: ``factory(num_classes: int, cfg) -> torch.nn.Module`` returns an
    *axis-aligned* detector that follows torchvision's detection contract: in training mode
    ``model(images, targets)`` returns a dict of scalar losses; in eval mode ``model(images)``
    returns per image ``{"boxes": (N,4) xyxy, "labels": (N,) int64, "scores": (N,)}``. Labels are
    LOOP's expanded classes ``0..num_classes-1`` (no background index is reserved for you). The
    module may define ``backbone_parameters()`` so that training can freeze the backbone during
    the first epochs. The LOOP wrapper turns it oriented; the detector never sees an angle.

    ``kind="baseline"``: ``factory(num_classes: int, cfg)`` returns an object with
    ``fit(dataset, cfg)`` (build its models from labelled frames) and ``predict(images)``
    returning per image ``{"obb": (N,5), "cls": (N,), "score": (N,)}`` in LOOP's OBB convention.

    ``config`` (a dict or dataclass instance) is stored in Hydra's ConfigStore as the option
    ``detector=<name>``; it is passed back to the factory as ``cfg`` (with any user overrides).
    One key is special: a detector option ``class_groups`` whose value is ``"loop"`` reaches the
    factory as LOOP's structure of the expanded classes, ``[base_class, bin]`` (two lists of
    ``num_classes`` ints: the part and the angle bin of each label), for a detector that wants
    to share what it learns across the bins of a part or the parts of a bin
    (``loop_core.model_io.resolve_class_groups``; ``loop_yolov3`` uses it).
    """


@hookspec
def loop_dataset_formats() -> dict | None:
    """Contribute readers/writers of dataset formats, e.g. a labelling tool's export.

    :return: a mapping ``{format_name: format_object}``; each object has ``name``,
        ``read(path, classes=None) -> loop_core.data.Dataset`` (``classes``: a class table to
        read against, see ``loop_core.data.formats``) and ``write(dataset, path) -> None``.
        Return ``None`` to contribute nothing. Bad input should raise
        ``loop_core.data.FormatError`` (file, line, problem, fix).
    """
