"""The review loop of propagated labels: out to CVAT, corrected frames back in.

``loop label`` writes, for every video it labelled, ``labeling/<video>/review.xml``: CVAT for
images 1.1 of every kept frame's boxes, each image named by its file name
(``scenes/<video>/images/000123.jpg`` is ``000123.jpg``), so the XML uploads as the annotations
of a CVAT task made from that images folder. A person corrects the frames that need it and
exports the task again (CVAT for images 1.1); ``loop label ... corrections=FIXED`` then puts each
corrected frame's boxes in the dataset in place of the propagated ones. ``FIXED`` is that XML, or
a folder of them named after their videos (``FIXED/<video>.xml`` or ``FIXED/<video>/
annotations.xml``). A frame is corrected when its boxes differ from the dataset's (another count,
class, or a box moved by more than :data:`TOLERANCE`); the others are left as they are, so an
export of the whole task changes only what the person changed. The corrections are applied
after labelling, to videos labelled before too, and again after a ``force=true`` relabelling:
the folder of corrections is the person's work, kept; ``labeling/<video>/corrections.json`` lists
the frames taken from it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loop_core.data.errors import FormatError
from loop_core.data.model import Dataset, Frame, Scene
from loop_core.geometry import angle_difference

REVIEW_FILE = "review.xml"
CORRECTIONS_FILE = "corrections.json"
#: a box of the corrections within this of the dataset's is the same box: (pixels, degrees)
TOLERANCE = (0.5, 0.5)


def review_xml(dataset: Dataset, scene: Scene) -> str:
    """CVAT for images 1.1 XML of ``scene``'s frames, images named by their file names."""
    from loop_core.data.formats import cvat

    one = Dataset(list(dataset.classes), [scene], dataset.root, scene.name)
    return cvat.document(one, [[Path(f.image).name for f in scene.frames]], scene_folders=False)


def write_review(out: str | Path, scene_name: str) -> Path:
    """``labeling/<scene>/review.xml`` of the dataset at ``out`` (atomically); its path."""
    from loop_core.data.formats.native import read_dataset
    from loop_core.io import atomic_write_text
    from loop_core.labeling.runner import report_dir

    dataset = read_dataset(out, check_images=False)
    path = report_dir(Path(out), scene_name) / REVIEW_FILE
    atomic_write_text(path, review_xml(dataset, dataset.scene(scene_name)))
    return path


def correction_files(corrections: str | Path, scenes: list[str]) -> dict[str, Path]:
    """``{scene: XML}`` of ``corrections``: one XML (the dataset's only scene, or the scene its
    file is named after), or a folder of ``<scene>.xml`` / ``<scene>/annotations.xml``."""
    path = Path(corrections)
    if path.is_file():
        name = path.stem if path.stem in scenes else path.parent.name
        if name not in scenes and len(scenes) == 1:
            name = scenes[0]
        if name not in scenes:
            raise FormatError(path, None, f"which video does it correct? scenes: "
                              f"{', '.join(scenes)}", "name the file after its video "
                              "(<video>.xml), or give a folder of them")
        return {name: path}
    if not path.is_dir():
        raise FormatError(path, None, "no such file or folder",
                          "give corrections= the XML CVAT exported, or a folder of them")
    found = {}
    for scene in scenes:
        for candidate in (path / f"{scene}.xml", path / scene / "annotations.xml"):
            if candidate.is_file():
                found[scene] = candidate
                break
    if not found:
        raise FormatError(path, None, f"no <video>.xml or <video>/annotations.xml for any of "
                          f"the videos ({', '.join(scenes)})", "name each export after its video")
    return found


def _same_boxes(a: Frame, b: Frame) -> bool:
    """Whether two frames hold the same boxes (any order) within :data:`TOLERANCE`."""
    if len(a) != len(b) or sorted(a.cls.tolist()) != sorted(b.cls.tolist()):
        return False
    px, deg = TOLERANCE
    free = list(range(len(b)))
    for box, c in zip(a.obb, a.cls):
        match = next((j for j in free if b.cls[j] == c
                      and np.all(np.abs(b.obb[j, :4] - box[:4]) <= px)
                      and abs(float(angle_difference(b.obb[j, 4], box[4]))) <= np.radians(deg)),
                     None)
        if match is None:
            return False
        free.remove(match)
    return True


def apply_corrections(out: str | Path, corrections: str | Path) -> dict:
    """Put the corrected frames of ``corrections`` into the dataset at ``out``.

    :returns: ``{scene: {"file", "corrected": [image names], "unchanged": n, "not_in_dataset":
        [image names]}}``; each scene's labels are rewritten atomically when a frame changed.
    :raises FormatError: a file that is not CVAT for images 1.1, a class the dataset does not
        have (named with its file), or a file that matches no video.
    """
    from loop_core.data.formats import cvat
    from loop_core.data.formats.native import read_dataset, write_scene
    from loop_core.io import atomic_write_json
    from loop_core.labeling.runner import report_dir

    out = Path(out)
    dataset = read_dataset(out, check_images=False)
    names = [c.name for c in dataset.classes]
    result = {}
    for scene_name, path in correction_files(corrections, [s.name for s in dataset.scenes]).items():
        fixed = cvat.read(path, check_images=False)
        unknown = sorted({c.name for c in fixed.classes} - set(names))
        if unknown:
            raise FormatError(path, None, f"label(s) {', '.join(unknown)} are not classes of the "
                              f"dataset ({', '.join(names)})",
                              "correct the boxes with the task's own labels")
        to_dataset = np.array([names.index(c.name) for c in fixed.classes], np.int64)
        scene = dataset.scene(scene_name)
        by_name = {Path(f.image).name: k for k, f in enumerate(scene.frames)}
        corrected, missing, unchanged = [], [], 0
        for s in fixed.scenes:
            for f in s.frames:
                name = Path(f.image).name
                if name not in by_name:
                    missing.append(name)
                    continue
                k = by_name[name]
                old = scene.frames[k]
                new = Frame(old.image, old.width, old.height, f.obb,
                            to_dataset[f.cls] if len(f.cls) else f.cls, f.visibility)
                if _same_boxes(old, new):
                    unchanged += 1
                    continue
                scene.frames[k] = new
                corrected.append(name)
        if corrected:
            write_scene(out, scene, list(dataset.classes))
        record = {"file": str(path), "corrected": sorted(corrected), "unchanged": unchanged,
                  "not_in_dataset": sorted(missing)}
        atomic_write_json(report_dir(out, scene_name) / CORRECTIONS_FILE, record)
        result[scene_name] = record
    return result
