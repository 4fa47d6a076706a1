"""Dataset model and on-disk formats (see ``loop_core.data.model`` and ``loop_core.data.formats``).

``load_labels(path, format=None, classes=None)`` reads labels in any supported format; the torch
view is ``loop_core.data.torch_dataset.OBBDataset`` (imported on demand: it needs torch).
"""

from loop_core.data.errors import FormatError
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.data.formats import CORE_FORMATS, load_labels, sniff_format  # noqa: E402
from loop_core.data.formats._common import read_image  # noqa: E402

__all__ = ["CORE_FORMATS", "ClassInfo", "Dataset", "FormatError", "Frame", "Scene", "load_labels",
           "read_image", "sniff_format"]
