"""Helpers for testing plugins (ours and third parties'): tiny detection data, a toy dataset
on disk, the detection contract, the typed contracts of ``loop_core.contracts``, a format's round
trip.

Importing this module has no side effects; it needs torch (a detector plugin's own dependency;
:func:`make_toy_dataset` and :func:`toy_frame` do not).
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

if TYPE_CHECKING:
    from loop_core.data.model import Dataset, Frame


def registry_entry(plugin_module, name: str):
    """The registry entry ``name`` as ``plugin_module`` registers it through the
    ``loop_register_plugins`` hook, without loading the other installed plugins' entry points."""
    from loop_core.plugins import build_registry, make_plugin_manager

    pm = make_plugin_manager(load_entry_points=False)
    pm.register(plugin_module)
    return build_registry(pm, store_configs=False).get(name)


def installed_entry(name: str):
    """The registry entry ``name`` as the installed entry points provide it (``loop plugins``)."""
    from loop_core.plugins import build_registry, make_plugin_manager

    return build_registry(make_plugin_manager(), store_configs=False).get(name)


@contextmanager
def torch_threads(count: int = 1) -> Iterator[None]:
    """Run the block with ``count`` torch threads (one by default: on a loaded 2-core machine two
    OpenMP threads spin-wait and run many times slower), then restore the previous count."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


#: BGR, one per class: of the ``random`` layout's glue, clip and nut; of the ``pair``'s plate and
#: tile.
TOY_COLOURS = ((40, 160, 230), (200, 90, 40), (60, 200, 90))
PAIR_COLOURS = ((40, 90, 220), (200, 160, 30))
#: The image size of each layout (the ``pair``'s parts have their places in it).
TOY_SIZE, PAIR_SIZE = (64, 48), (128, 96)


def toy_classes(layout: str = "random") -> list:
    """The class table of :func:`make_toy_dataset`'s ``layout``: ``random``: glue (ratio 2.5,
    textured), clip (1.0, symmetry 4) and nut (1.0, round); ``pair``: plate (2.0) and tile
    (1.0, textured)."""
    from loop_core.data.model import ClassInfo

    if layout == "random":
        return [ClassInfo("glue", 2.5, symmetry=1, textured=True),
                ClassInfo("clip", 1.0, symmetry=4, textured=False),
                ClassInfo("nut", 1.0, symmetry=0, textured=False)]
    if layout == "pair":
        return [ClassInfo("plate", 2.0, 1, False), ClassInfo("tile", 1.0, 1, True)]
    raise ValueError(f"layout must be 'random' or 'pair', got {layout!r}")


def _write_image(root: Path, rel: str, image: np.ndarray) -> None:
    import cv2

    from loop_core.io import atomic_write_bytes

    ok, data = cv2.imencode(Path(rel).suffix, image)
    if not ok:
        raise RuntimeError(f"OpenCV cannot encode {Path(rel).suffix} images")
    atomic_write_bytes(root / rel, data.tobytes())


def toy_frame(root: str | Path, scene: str, index: int, image: np.ndarray,
              rng: np.random.Generator, left=(32.0, 48.0), right=(92.0, 48.0),
              jitter=(4.0, 4.0), ext: str = "jpg") -> "Frame":
    """A frame of :func:`make_toy_dataset`'s ``pair`` layout on a table of one's own: a plate near
    ``left`` and a tile near ``right`` (centres jittered by up to ``jitter`` px, headings
    uniform, a white notch towards each heading) drawn on ``image`` (the table, BGR uint8, drawn
    on in place), written as frame ``index`` of ``scene`` under ``root``; its
    :class:`~loop_core.data.model.Frame` (classes of ``toy_classes("pair")``)."""
    import cv2

    from loop_core.data.formats import native
    from loop_core.data.model import Frame
    from loop_core.geometry import obb_to_corners

    jx, jy = jitter
    obb = np.array([[left[0] + rng.uniform(-jx, jx), left[1] + rng.uniform(-jy, jy), 40, 20,
                     rng.uniform(0, 2 * np.pi)],
                    [right[0] + rng.uniform(-jx, jx), right[1] + rng.uniform(-jy, jy), 24, 24,
                     rng.uniform(0, 2 * np.pi)]])
    for box, colour in zip(obb, PAIR_COLOURS):
        cv2.fillPoly(image, [np.round(obb_to_corners(box)[0]).astype(np.int32)], colour)
        tip = np.round(box[:2] + 0.35 * box[2] * np.array([np.cos(box[4]), np.sin(box[4])]))
        cv2.circle(image, tuple(int(v) for v in tip), 3, (255, 255, 255), -1)
    rel = native.image_path(scene, index, ext)
    _write_image(Path(root), rel, image)
    return Frame(rel, image.shape[1], image.shape[0], obb, [0, 1])


def make_toy_dataset(root: str | Path, scenes: int = 2, frames: int = 3, size=None,
                     instances: int = 3, seed: int = 0, ext: str | None = None,
                     layout: str = "random", train_scenes: int = 1) -> "Dataset":
    """A small native dataset written under ``root`` in a blink (already saved as
    ``root/dataset.yaml``) and returned: for tests, examples and smoke runs. Deterministic for a
    given seed. Scenes are ``toy_00``, ``toy_01``, ...: the first ``train_scenes`` have
    ``split: train``, the others ``split: simple``.

    :param layout: ``"random"``: ``instances`` parts a frame of the three classes of
        :func:`toy_classes` (one filled oriented box each, anywhere, one in three marked partly
        visible: 0.3) on a noisy grey table: every symmetry and a visibility, for formats and
        data tests. ``"pair"``: a plate and a tile a frame, each on its own side of a plain pale
        table with a white notch towards its heading (:func:`toy_frame`; ``instances`` is not
        used): what a tiny detector learns in a few epochs, for training tests.
    :param frames: frames per scene.
    :param size: image ``(width, height)`` in pixels (default: 64x48 for ``random``, 128x96 for
        ``pair``).
    :param ext: image file extension (default: ``png``, lossless, for ``random``; ``jpg`` for
        ``pair``).
    """
    import cv2

    from loop_core.data.formats import native
    from loop_core.data.model import Dataset, Frame, Scene
    from loop_core.geometry import obb_to_corners

    classes = toy_classes(layout)
    root = Path(root)
    rng = np.random.default_rng(seed)
    pair = layout == "pair"
    width, height = size or (PAIR_SIZE if pair else TOY_SIZE)
    ext = ext or ("jpg" if pair else "png")
    out = []
    for si in range(scenes):
        name = f"toy_{si:02d}"
        scene = Scene(name, meta={"split": "train" if si < train_scenes else "simple",
                                  "background": "homogeneous" if pair else "grey"})
        for fi in range(frames):
            if pair:
                image = np.full((height, width, 3), 235, np.uint8)
                scene.frames.append(toy_frame(root, name, fi, image, rng, ext=ext))
                continue
            cls = rng.integers(0, len(classes), instances)
            h = rng.uniform(4.0, 10.0, instances)
            w = h * np.array([classes[c].ratio for c in cls])
            cx = rng.uniform(0.2, 0.8, instances) * width
            cy = rng.uniform(0.2, 0.8, instances) * height
            theta = rng.uniform(0.0, 2.0 * np.pi, instances)
            obb = np.column_stack([cx, cy, w, h, theta])
            vis = np.where(np.arange(instances) % 3 == 2, 0.3, 1.0)
            img = np.full((height, width, 3), 128, np.uint8)
            img += rng.integers(0, 20, img.shape, dtype=np.uint8)
            for box, c in zip(obb_to_corners(obb), cls):
                cv2.fillConvexPoly(img, np.round(box).astype(np.int32), TOY_COLOURS[c])
            rel = native.image_path(name, fi, ext)
            _write_image(root, rel, img)
            scene.frames.append(Frame(rel, width, height, obb, cls, vis))
        out.append(scene)
    dataset = Dataset(classes, out, root, "toy")
    native.write_dataset(dataset, root)
    return dataset


def rectangles(n: int, h: int = 96, w: int = 128, num_classes: int = 3, seed: int = 0,
               size: tuple[int, int] = (20, 48)):
    """``n`` grey images with 1-2 coloured rectangles each; the colour is the class.

    :param size: ``(low, high)`` side lengths of the rectangles in pixels.
    :return: ``(images, targets)`` in torchvision's detection contract: float32 ``(3,h,w)``
        tensors in ``[0,1]`` and ``{"boxes": (N,4) xyxy, "labels": (N,) int64}`` dicts.
    """
    import torch

    rng = np.random.default_rng(seed)
    colours = np.random.default_rng(99).uniform(0, 1, (num_classes, 3))
    images, targets = [], []
    for _ in range(n):
        img = np.full((3, h, w), 0.4)
        boxes, labels = [], []
        for _ in range(rng.integers(1, 3)):
            c = int(rng.integers(num_classes))
            bw, bh = rng.integers(size[0], size[1], 2)
            x, y = rng.integers(0, w - bw), rng.integers(0, h - bh)
            img[:, y:y + bh, x:x + bw] = colours[c][:, None, None]
            boxes.append([x, y, x + bw, y + bh])
            labels.append(c)
        images.append(torch.tensor(img, dtype=torch.float32))
        targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32),
                        "labels": torch.tensor(labels, dtype=torch.int64)})
    return images, targets


def check_detections(outputs, images, num_classes: int, max_detections: int,
                     require_detections: bool = True) -> None:
    """Assert that eval-mode outputs follow LOOP's detection contract (``loop_core.hookspecs``).

    Per image: ``boxes (n,4)`` float32 xyxy inside the input image (``x2 >= x1``, ``y2 >= y1``),
    ``labels (n,)`` int64 in ``0..num_classes-1``, ``scores (n,)``, and ``n <= max_detections``
    (``n > 0`` too when ``require_detections``).
    """
    import torch

    assert len(outputs) == len(images), f"{len(outputs)} outputs for {len(images)} images"
    for det, img in zip(outputs, images):
        n = len(det["boxes"])
        assert n <= max_detections, f"{n} detections, more than {max_detections}"
        assert n > 0 or not require_detections, "no detection"
        assert det["boxes"].shape == (n, 4) and det["boxes"].dtype == torch.float32
        assert det["labels"].shape == (n,) and det["labels"].dtype == torch.int64
        assert det["scores"].shape == (n,)
        if n:
            assert det["labels"].min() >= 0 and det["labels"].max() < num_classes
            h, w = img.shape[-2:]
            b = det["boxes"]
            assert b[:, 0].min() >= 0 and b[:, 1].min() >= 0
            assert b[:, 2].max() <= w and b[:, 3].max() <= h
            assert torch.all(b[:, 2:] >= b[:, :2])


def check_backbone_freezes(model, images, targets) -> None:
    """Assert that ``model.backbone_parameters()`` is a proper subset of the parameters and that
    one SGD step with those frozen moves the rest but not them (the paper's frozen epochs)."""
    import torch

    ids = {id(p) for p in model.backbone_parameters()}
    assert ids and ids < {id(p) for p in model.parameters()}
    for p in model.backbone_parameters():
        p.requires_grad_(False)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    sum(model(images, targets).values()).backward()
    opt.step()
    named = dict(model.named_parameters())
    assert all(torch.equal(before[n], p) for n, p in named.items() if id(p) in ids)
    assert any(not torch.equal(before[n], p) for n, p in named.items() if id(p) not in ids)


def check_contract(obj, kind: str = "detector") -> None:
    """Assert that ``obj`` meets the typed contract of its kind (``loop_core.contracts``):
    ``detector``, ``baseline`` or ``format``; the message lists what it lacks."""
    from loop_core import contracts

    checks = {"detector": contracts.check_detector, "baseline": contracts.check_baseline,
              "format": contracts.check_format}
    if kind not in checks:
        raise ValueError(f"kind must be one of {sorted(checks)}, got {kind!r}")
    problems = checks[kind](obj)
    assert not problems, f"{type(obj).__name__} does not meet the {kind} contract: {problems}"


def check_format_round_trip(fmt, dataset, folder) -> None:
    """Assert that a dataset format writes ``dataset`` into ``folder``, claims that folder with
    its ``sniff`` (when it has one), and reads back the same classes, frames and boxes."""
    from pathlib import Path

    from loop_core import contracts

    check_contract(fmt, "format")
    fmt.write(dataset, folder)
    if callable(getattr(fmt, "sniff", None)):
        assert contracts.format_sniffs(fmt, Path(folder)), f"{fmt.name} does not claim {folder}"
    back = fmt.read(folder)
    assert back.class_names == dataset.class_names
    assert [s.name for s in back.scenes] == [s.name for s in dataset.scenes]
    for a, b in zip(dataset.scenes, back.scenes):
        assert len(a) == len(b), f"scene {a.name}: {len(a)} frames written, {len(b)} read"
        for fa, fb in zip(a.frames, b.frames):
            assert np.array_equal(fa.cls, fb.cls) and np.allclose(fa.obb, fb.obb, atol=1e-6)
