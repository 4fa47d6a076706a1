"""Stitched datasets: template crops of parts pasted over synthesized backgrounds.

* :func:`stitch_variant` rebuilds every scene of a dataset as the paper's LOOP^S (section 4.A):
  one template crop of each part, cut from one frame, pasted at the ground-truth pose of every
  frame over a synthesized background of the scene's family that moves with the camera (its
  motion is the similarity that carries frame 0's boxes to frame t's). Same arrangements, same
  labels, low variance of appearance.
* :func:`stitch_dataset` is the tool for users: from the labelled first frame of each of their
  scenes, stitch the crops at random poses over their backgrounds (photos or families) so that
  every angle bin of every part is covered.

A template is the part's OBB rectified to an axis-aligned crop. ``mask="auto"`` keeps only the
pixels that differ from the colour just outside the box (falls back to the whole box when that
is unreliable, e.g. on clutter); ``mask="box"`` keeps the whole box (feathered by a pixel).
"""

from __future__ import annotations

import importlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from loop_core.data.formats import native
from loop_core.data.model import Dataset, Frame, Scene
from loop_core.geometry import obb_to_corners
from loop_core.synth.backgrounds import FAMILIES, fit_image, make_background
from loop_core.synth.nuisance import encode_jpeg
from loop_core.synth.parts import Sprite
from loop_core.synth.render import _overlaps, _pose_matrix, composite_sprite, warp


@dataclass
class Template:
    """A part's crop: ``sprite`` (premultiplied BGRA, 1 'mm' = 1 source pixel), its class,
    and its size ``(w, h)`` in source pixels."""

    sprite: Sprite
    cls: int
    w: float
    h: float


def _auto_mask(crop: np.ndarray, ring: np.ndarray) -> np.ndarray | None:
    """Foreground of ``crop`` (uint8 0/255) against the colour of ``ring`` pixels, or None."""
    ring = ring.reshape(-1, 3).astype(np.float32)
    ref = np.median(ring, axis=0)
    spread = np.median(np.abs(ring - ref).sum(1)) + 1.0
    d = np.abs(crop.astype(np.float32) - ref).sum(2)
    ring_d = np.abs(ring - ref).sum(1)
    if np.percentile(ring_d, 90) > 60:  # a busy background: no reliable colour model
        return None
    fg = (d > max(30.0, 4.0 * spread)).astype(np.uint8) * 255
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    fg = cv2.morphologyEx(cv2.morphologyEx(fg, cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k, iterations=2)
    contours, _ = cv2.findContours(fg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    filled = np.zeros_like(fg)
    cv2.drawContours(filled, contours, -1, 255, -1)
    if filled.mean() / 255.0 < 0.3:
        return None
    return filled


def cut_template(image: np.ndarray, obb, cls: int, mask: str = "auto") -> Template:
    """Rectify the box ``obb`` (5,) of ``image`` (BGR uint8) into a :class:`Template`."""
    if mask not in ("auto", "box"):
        raise ValueError(f"mask must be 'auto' or 'box', got {mask!r}")
    cx, cy, w, h, th = (float(v) for v in obb)
    pad = 4
    cw, ch = int(round(w)) + 2 * pad, int(round(h)) + 2 * pad
    part_to_img = _pose_matrix(cx, cy, th)
    crop_to_part = np.array([[1, 0, -cw / 2], [0, 1, -ch / 2], [0, 0, 1.0]])
    crop = warp(image, np.linalg.inv(part_to_img @ crop_to_part), (cw, ch), cv2.BORDER_REFLECT)
    box = np.zeros((ch, cw), np.float32)
    box[pad:ch - pad, pad:cw - pad] = 1.0
    box = cv2.blur(box, (3, 3))
    alpha = box
    if mask == "auto":
        ring = np.concatenate([crop[:pad - 1].reshape(-1, 3), crop[ch - pad + 1:].reshape(-1, 3),
                               crop[:, :pad - 1].reshape(-1, 3), crop[:, cw - pad + 1:].reshape(-1, 3)])
        fg = _auto_mask(crop, ring)
        if fg is not None:
            alpha = np.minimum(cv2.GaussianBlur(fg.astype(np.float32) / 255.0, (0, 0), 0.7), box)
    rgba = np.dstack([crop.astype(np.float32) * alpha[..., None], alpha * 255.0]).astype(np.float32)
    return Template(Sprite(rgba, 1.0, np.array([cw / 2, ch / 2]), w, h), int(cls), w, h)


def paste(img: np.ndarray, template: Template, obb) -> None:
    """Paste ``template`` into ``img`` (in place) so that its box lands on ``obb`` (5,)."""
    cx, cy, w, h, th = (float(v) for v in obb)
    s = np.array([[w / template.w, 0, 0], [0, h / template.h, 0], [0, 0, 1.0]])
    m = _pose_matrix(cx, cy, th) @ s @ template.sprite.sprite_to_part()
    composite_sprite(img, template.sprite, m)


def _fully_inside(obb: np.ndarray, width: int, height: int) -> np.ndarray:
    c = obb_to_corners(obb)
    return ((c[..., 0] >= 0) & (c[..., 0] <= width) & (c[..., 1] >= 0) & (c[..., 1] <= height)).all(1)


def scene_templates(root: Path, scene: Scene, template_frame: int = 0, mask: str = "auto"
                    ) -> dict[tuple[int, int], Template]:
    """One template per instance key ``(class, occurrence in the frame)``, cut from the first frame
    at or after ``template_frame`` where that instance is fully inside the image."""
    out: dict[tuple[int, int], Template] = {}
    frames = scene.frames[template_frame:] + scene.frames[:template_frame]
    for frame in frames:
        keys = _keys(frame)
        inside = _fully_inside(frame.obb, frame.width, frame.height)
        need = [j for j, k in enumerate(keys) if k not in out and inside[j]]
        if not need:
            continue
        img = cv2.imread(str(Path(root) / frame.image), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"cannot read {Path(root) / frame.image}")
        for j in need:
            out[keys[j]] = cut_template(img, frame.obb[j], int(frame.cls[j]), mask)
    return out


def _keys(frame: Frame) -> list[tuple[int, int]]:
    seen: dict[int, int] = {}
    keys = []
    for c in frame.cls:
        c = int(c)
        keys.append((c, seen.get(c, 0)))
        seen[c] = seen.get(c, 0) + 1
    return keys


def _motion(f0: Frame, ft: Frame, previous: np.ndarray) -> np.ndarray:
    """3x3 similarity carrying frame 0's boxes onto frame t's (matched by key), or ``previous``."""
    k0 = {k: j for j, k in enumerate(_keys(f0))}
    src, dst = [], []
    for j, k in enumerate(_keys(ft)):
        if k in k0:
            src.append(obb_to_corners(f0.obb[k0[k]])[0])
            dst.append(obb_to_corners(ft.obb[j])[0])
    if len(src) < 1:
        return previous
    m, _ = cv2.estimateAffinePartial2D(np.concatenate(src).astype(np.float32),
                                       np.concatenate(dst).astype(np.float32), method=cv2.LMEDS)
    if m is None:
        return previous
    return np.vstack([m, [0, 0, 1.0]])


def _background_source(spec, rng: np.random.Generator, shape: tuple[int, int], px_per_mm: float
                       ) -> np.ndarray:
    if isinstance(spec, np.ndarray):
        return fit_image(spec, shape, rng)
    spec = str(spec)
    if spec in FAMILIES:
        return make_background(spec, rng, shape, px_per_mm)
    img = cv2.imread(spec, cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"background {spec!r} is neither a family ({', '.join(FAMILIES)}) "
                                f"nor a readable image file")
    return fit_image(img, shape, rng)


def _stitch_scene(source_root: str, scene: Scene, classes, out_root: str, fam, seed: int, si: int,
                  template_frame: int, mask: str, jpeg_quality: int) -> Scene:
    """Rebuild one scene (writes its images and labels); returns the new :class:`Scene`."""
    gen = importlib.import_module("loop_core.synth.generate")  # the package exports a function "generate"

    out_root = Path(out_root)
    shutil.rmtree(out_root / "scenes" / scene.name, ignore_errors=True)
    rng = np.random.default_rng([seed, si])
    templates = scene_templates(Path(source_root), scene, template_frame, mask)
    f0 = scene.frames[0]
    W, H = f0.width, f0.height
    big = (int(2.6 * H), int(2.6 * W))  # the background plane, in frame-0 pixels
    bg = _background_source(fam, rng, big, 1.25 * W / 640)
    centre = np.array([[1, 0, -(big[1] - W) / 2], [0, 1, -(big[0] - H) / 2], [0, 0, 1.0]])
    motion = np.eye(3)
    frames = []
    for t, frame in enumerate(scene.frames):
        motion = _motion(f0, frame, motion)
        img = warp(bg, motion @ centre, (frame.width, frame.height), cv2.BORDER_REFLECT)
        keep = []
        for j, k in enumerate(_keys(frame)):
            if k in templates:
                paste(img, templates[k], frame.obb[j])
                keep.append(j)
        keep = np.array(keep, int)
        rel = native.image_path(scene.name, t)
        gen.write_image(out_root / rel, encode_jpeg(img, jpeg_quality))
        frames.append(Frame(rel, frame.width, frame.height, frame.obb[keep], frame.cls[keep],
                            frame.visibility[keep]))
        if gen._COUNTER is not None:
            with gen._COUNTER.get_lock():
                gen._COUNTER.value += 1
    os.sync()  # images on disk before the labels mark the scene complete
    new = Scene(scene.name, frames, dict(scene.meta, variant="stitched",
                                         background="image" if isinstance(fam, np.ndarray) else str(fam)))
    native.write_scene(out_root, new, classes)
    return new


def stitch_variant(source: Dataset, out_root: str | Path, *, backgrounds: Sequence | None = None,
                   template_frame: int = 0, seed: int = 0, mask: str = "auto",
                   jpeg_quality: int = 92, overwrite: bool = False, progress: bool = True,
                   contact_sheets: bool = True, visibility_threshold: float = 0.5,
                   workers: int = 0) -> Dataset:
    """LOOP^S: rebuild every scene of ``source`` from template crops (see the module docstring).

    :param backgrounds: families or image files, used in turn per scene (default: each scene's
        ``meta["background"]``, or ``homogeneous`` when it has none).
    :param overwrite: redo scenes already stitched under ``out_root`` (else they are kept).
    :param workers: processes over scenes (0: one per CPU; 1: in this process).
    :return: the stitched :class:`Dataset`, written under ``out_root`` in the native format (same
        scene names, splits and labels; instances never fully visible in any frame have no
        template and are left out).
    """
    import multiprocessing as mp

    from tqdm import tqdm

    gen = importlib.import_module("loop_core.synth.generate")  # the package exports a function "generate"

    out_root = Path(out_root)
    if out_root.resolve() == Path(source.root).resolve():
        raise ValueError("stitch_variant: out_root must differ from the source dataset's root")
    done: dict[str, Scene] = {}
    tasks = []
    for si, scene in enumerate(source.scenes):
        if (out_root / native.labels_path(scene.name)).is_file() and not overwrite:
            frames = native.read_scene_labels(out_root, native.labels_path(scene.name),
                                              source.classes, check_images=False)
            done[scene.name] = Scene(scene.name, frames, dict(scene.meta, variant="stitched"))
            continue
        fam = (backgrounds[si % len(backgrounds)] if backgrounds else
               scene.meta.get("background", "homogeneous"))
        tasks.append((str(source.root), scene, source.classes, str(out_root), fam, int(seed), si,
                      int(template_frame), mask, int(jpeg_quality)))
    total = sum(len(t[1]) for t in tasks)
    bar = tqdm(total=total, desc="loop synth stitched", unit="frame", disable=not progress or not total)

    def finish(new: Scene) -> None:
        done[new.name] = new
        _sheet(out_root, new, source.classes, contact_sheets, visibility_threshold)

    n_workers = min(workers if workers > 0 else (os.cpu_count() or 1), max(len(tasks), 1))
    if n_workers <= 1:
        gen._COUNTER = gen._LocalCounter()
        try:
            for task in tasks:
                before = gen._COUNTER.value
                finish(_stitch_scene(*task))
                bar.update(gen._COUNTER.value - before)
        finally:
            gen._COUNTER = None
    else:
        import time

        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["loop_core.synth.stitch", "skimage.data"])
        counter = ctx.Value("q", 0)
        with ctx.Pool(n_workers, initializer=gen._init_worker, initargs=(counter,)) as pool:
            pending = [pool.apply_async(_stitch_scene, t) for t in tasks]
            while pending:
                time.sleep(0.05)
                still = []
                for job in pending:
                    if job.ready():
                        finish(job.get())
                    else:
                        still.append(job)
                pending = still
                bar.update(counter.value - bar.n)
    bar.close()
    ds = Dataset(source.classes, [done[s.name] for s in source.scenes], out_root,
                 f"{source.name}_stitched")
    native.write_meta(ds, out_root)
    return ds


def _sheet(root, scene, classes, enabled, threshold):
    if enabled and len(scene):
        from loop_core.synth.contact_sheet import contact_sheet, write_png

        write_png(Path(root) / "contact_sheets" / f"{scene.name}.png",
                  contact_sheet(root, scene, classes, threshold=threshold))


def stitch_dataset(dataset: Dataset, first_frame_labels: dict[str, Frame] | None = None,
                   backgrounds: Sequence | None = None, n: int = 200,
                   out_root: str | Path | None = None, *, angle_step_deg: float = 10.0,
                   scale_range: tuple[float, float] = (0.8, 1.25), size: tuple[int, int] | None = None,
                   seed: int = 0, mask: str = "auto", min_gap_px: float = 4.0,
                   scene_name: str = "stitched_random", jpeg_quality: int = 92,
                   density: float = 0.3, progress: bool = True,
                   contact_sheets: bool = True) -> Dataset:
    """Crops of the labelled first frames stitched at random poses: every angle bin covered.

    :param dataset: the user's dataset (its class table and images).
    :param first_frame_labels: ``{scene name: Frame}`` labelled frames to cut crops from
        (default: each scene's frame 0); only instances fully inside their image are used.
    :param backgrounds: background families and/or image files / BGR arrays, drawn at random per
        image (default: the four families).
    :param n: images to make. Each image takes the crops shown least so far, as many as cover
        ``density`` of its area; each crop visits its ``ceil(360 / angle_step_deg)`` bins in a
        shuffled order, one bin per appearance. So every bin of every crop is covered once each
        crop has appeared that many times (``n >= bins`` when all crops fit in one image).
    :param scale_range: per-image scale of every crop (the Lift).
    :param size: ``(width, height)`` of the images (default: the source frames').
    :param density: fraction of an image's area the crops' boxes may cover.
    :return: a one-scene :class:`Dataset` (split ``train``) written under ``out_root``; its
        ``meta["uncovered_bins"]`` counts the (crop, bin) pairs never shown (0 when n suffices).
    """
    from tqdm import tqdm

    if out_root is None:
        raise ValueError("stitch_dataset: pass out_root (the folder to write the new dataset to)")
    out_root = Path(out_root)
    rng = np.random.default_rng(seed)
    sources = first_frame_labels or {s.name: s.frames[0] for s in dataset.scenes if s.frames}
    templates: list[Template] = []
    for name, frame in sources.items():
        img = cv2.imread(str(dataset.root / frame.image), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"cannot read {dataset.root / frame.image} (scene {name})")
        inside = _fully_inside(frame.obb, frame.width, frame.height)
        templates += [cut_template(img, frame.obb[j], int(frame.cls[j]), mask)
                      for j in np.nonzero(inside)[0]]
    if not templates:
        raise ValueError("stitch_dataset: no instance is fully inside its labelled frame")
    first = next(iter(sources.values()))
    W, H = size or (first.width, first.height)
    backgrounds = list(backgrounds) if backgrounds else list(FAMILIES)
    k = int(np.ceil(360.0 / angle_step_deg - 1e-9))
    orders = [rng.permutation(k) for _ in templates]
    shown = np.zeros(len(templates), int)  # appearances of each crop so far
    seen = np.zeros((len(templates), k), bool)  # (crop, bin) pairs shown
    step = np.radians(angle_step_deg)
    shutil.rmtree(out_root / "scenes" / scene_name, ignore_errors=True)
    from loop_core.synth.generate import write_image

    # One large surface per background, made once; each image takes a random crop of it.
    surfaces = [_background_source(b, rng, (2 * H, 2 * W), 1.25 * W / 640) for b in backgrounds]
    frames = []
    for i in tqdm(range(n), desc="loop synth random", unit="image", disable=not progress):
        surf = surfaces[int(rng.integers(len(surfaces)))]
        y0, x0 = int(rng.integers(surf.shape[0] - H + 1)), int(rng.integers(surf.shape[1] - W + 1))
        img = np.ascontiguousarray(surf[y0:y0 + H, x0:x0 + W])
        if rng.random() < 0.5:
            img = np.ascontiguousarray(img[::-1, ::-1])
        scale = rng.uniform(*scale_range)
        placed = np.zeros((0, 4, 2))
        obbs, cls = [], []
        # the crops shown least so far first (random among equals), up to the area budget
        queue = np.lexsort((rng.random(len(templates)), shown))
        budget = density * W * H
        for j in queue:
            t = templates[j]
            area = t.w * t.h * scale ** 2
            if area > budget:
                continue
            theta = (orders[j][shown[j] % k] + rng.uniform(-0.49, 0.49)) * step % (2 * np.pi)
            w, h = t.w * scale, t.h * scale
            c, s = abs(np.cos(theta)), abs(np.sin(theta))
            hx, hy = 0.5 * (w * c + h * s), 0.5 * (w * s + h * c)
            if 2 * hx >= W or 2 * hy >= H:
                continue
            for _ in range(200):
                x, y = rng.uniform(hx, W - hx), rng.uniform(hy, H - hy)
                quad = obb_to_corners(np.array([[x, y, w + min_gap_px, h + min_gap_px, theta]]))[0]
                if not _overlaps(quad, placed).any():
                    obb = np.array([x, y, w, h, theta])
                    paste(img, t, obb)
                    placed = np.concatenate([placed, quad[None]])
                    obbs.append(obb)
                    cls.append(t.cls)
                    seen[j, orders[j][shown[j] % k]] = True
                    shown[j] += 1
                    budget -= area
                    break
        rel = native.image_path(scene_name, i)
        write_image(out_root / rel, encode_jpeg(img, jpeg_quality))
        frames.append(Frame(rel, W, H, np.array(obbs).reshape(-1, 5), np.array(cls, int),
                            np.ones(len(cls))))
    scene = Scene(scene_name, frames, {"background": "mixed", "split": "train", "variant": "random",
                                       "seed": int(seed), "uncovered_bins": int((~seen).sum())})
    native.write_scene(out_root, scene, dataset.classes)
    _sheet(out_root, scene, dataset.classes, contact_sheets, 0.5)
    ds = Dataset(dataset.classes, [scene], out_root, f"{dataset.name}_random")
    native.write_meta(ds, out_root)
    return ds
