"""Writing a generated dataset in LOOP's native format, resumable and in parallel.

Per scene the images are written first (``scenes/<scene>/images/000000.jpg``, each atomically),
then ``labels.jsonl`` (atomic), then the stamp ``scenes/<scene>/synth.json`` (the recipe digest,
atomic) and the contact sheet; ``dataset.yaml`` is rewritten after every finished scene and lists
only finished scenes. A scene whose stamp matches the recipe is complete and skipped, so a killed
run resumes where it stopped; a stamp from another recipe is an error unless ``overwrite=True``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from loop_core.data.formats import native
from loop_core.data.model import Dataset, Frame, Scene
from loop_core.io import atomic_write_json
from loop_core.synth.parts import CLASSES
from loop_core.synth.presets import SceneSpec, SynthParams, plan_scenes

STAMP = "synth.json"
# Bump when the renderer changes what a recipe produces: scenes stamped by another version are
# stale and get regenerated (the data are derived from recipe + generator, nothing is lost).
# 3: the realism effects (``synth.realism``: lighting, relief, per-instance variation, defocus,
# vignetting); the recipe gained the ``realism`` node, so its digest changed for every recipe.
GENERATOR_VERSION = 3
_COUNTER = None  # shared frame counter of the worker processes (set by the pool initializer)
_SCENE_CACHE: dict = {}


def stamp_path(root: Path, scene: str) -> Path:
    return Path(root) / "scenes" / scene / STAMP


def scene_status(root: Path, spec: SceneSpec, params: SynthParams) -> str:
    """``"complete"``, ``"missing"`` (nothing or a killed run), ``"stale"`` (same recipe, older
    generator) or ``"different"`` (another recipe)."""
    path = stamp_path(root, spec.name)
    labels = Path(root) / native.labels_path(spec.name)
    if not path.is_file() or not labels.is_file():
        return "missing"
    try:
        stamp = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return "missing"
    if not isinstance(stamp, dict):  # not a stamp: the scene is generated again
        return "missing"
    if stamp.get("scene") != spec.name or stamp.get("seed") != spec.seed:
        return "different"
    if stamp.get("generator") == GENERATOR_VERSION:
        return "complete" if stamp.get("digest") == params.digest() else "different"
    # an older generator: its recipe had fewer keys (the digests cannot be compared); the same
    # recipe means the same value for every key it had
    return "stale" if _same_keys(stamp.get("params"), params.to_dict()) else "different"


def _same_keys(old, new) -> bool:
    """``old`` (a recipe written by an older generator) agrees with ``new`` on all its keys."""
    if isinstance(old, dict):
        return isinstance(new, dict) and all(k in new and _same_keys(v, new[k])
                                             for k, v in old.items())
    return old == new


def dataset_fingerprint(root: str | Path) -> str | None:
    """A digest of what generated the dataset under ``root`` (every scene's stamp: recipe digest,
    seed, generator version), or ``None`` when it is not a generated dataset. Results derived
    from a generated dataset (labels, models, evaluations) can keep it to notice new data."""
    import hashlib

    stamps = sorted((Path(root) / "scenes").glob(f"*/{STAMP}"))
    if not stamps:
        return None
    h = hashlib.sha1()
    for path in stamps:
        try:
            st = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        if not isinstance(st, dict):
            continue
        h.update(json.dumps([st.get("scene"), st.get("seed"), st.get("generator"),
                             st.get("digest")]).encode())
    return h.hexdigest()[:16]


class _LocalCounter:
    def __init__(self):
        self.value = 0

    def get_lock(self):
        import contextlib

        return contextlib.nullcontext()


def _init_worker(counter) -> None:
    import cv2

    global _COUNTER
    cv2.setNumThreads(1)
    _COUNTER = counter


def _scene(spec: SceneSpec, params: SynthParams):
    from loop_core.synth.scenes import build_scene

    key = (spec.name, spec.seed, params.digest())
    if key not in _SCENE_CACHE:
        _SCENE_CACHE.clear()
        _SCENE_CACHE[key] = build_scene(spec, params)
    return _SCENE_CACHE[key]


def write_image(path: Path, data: bytes) -> None:
    """Write an image file atomically with respect to a kill (temporary name, then rename).

    Unlike ``loop_core.io.atomic_write_bytes`` it does not fsync each of thousands of frames; a
    scene's images are flushed with one ``os.sync()`` before its labels (fsynced) mark it
    complete, so a crash never leaves a complete-looking scene with missing images.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def render_chunk(spec: SceneSpec, params: SynthParams, root: str, t0: int, t1: int):
    """Render frames ``t0..t1-1`` of a scene, write their JPEGs under ``root``; returns
    ``(scene name, t0, [(obb, cls, vis), ...])``."""
    video = _scene(spec, params)
    out = []
    for t in range(t0, t1):
        fr = video.frame(t)
        write_image(Path(root) / native.image_path(spec.name, t), fr.jpeg)
        out.append((fr.obb, fr.cls, fr.visibility))
        if _COUNTER is not None:
            with _COUNTER.get_lock():
                _COUNTER.value += 1
    return spec.name, t0, out


def _frames_of(spec: SceneSpec, params: SynthParams, results: list) -> list[Frame]:
    frames = []
    for t, (obb, cls, vis) in enumerate(results):
        keep = vis > 0
        frames.append(Frame(native.image_path(spec.name, t), params.width, params.height,
                            obb[keep], cls[keep], vis[keep]))
    return frames


def generate(params: SynthParams, root: str | Path, name: str = "synth", *, overwrite: bool = False,
             workers: int = 0, progress: bool = True, contact_sheets: bool = True,
             visibility_threshold: float = 0.5) -> Dataset:
    """Generate (or complete) the dataset described by ``params`` under ``root``.

    :param workers: processes (0: one per CPU, at most one per chunk; 1: in this process).
    :param contact_sheets: write ``<root>/contact_sheets/<scene>.png`` for each new scene.
    :return: the :class:`Dataset` (also readable with ``native.read_dataset(root)``).
    """
    global _COUNTER
    from tqdm import tqdm

    root = Path(root)
    specs = plan_scenes(params)
    status = {s.name: scene_status(root, s, params) for s in specs}
    different = [n for n, st in status.items() if st == "different"]
    if different and not overwrite:
        raise FileExistsError(
            f"{root}: scenes {different} were generated with another recipe (seed or parameters); "
            f"regenerate them with `loop synth dataset={name} out={root} overwrite=true`, or "
            f"choose another out=PATH (dataset.root=PATH)")
    stale = [n for n, st in status.items() if st == "stale"]
    if stale:  # always said: the data change under whatever was derived from them
        print(f"loop synth: regenerating {stale} in {root}: made by an older version of the "
              f"generator (version {GENERATOR_VERSION} now)", file=sys.stderr)
    todo = [s for s in specs if overwrite or status[s.name] != "complete"]
    for s in todo:  # start clean: no stale frames from an older, longer scene
        shutil.rmtree(root / "scenes" / s.name, ignore_errors=True)
    scenes: dict[str, Scene] = {}
    for s in specs:
        if s not in todo:
            scenes[s.name] = Scene(s.name, native.read_scene_labels(
                root, native.labels_path(s.name), CLASSES, check_images=False), s.meta)

    n_workers = workers if workers > 0 else (os.cpu_count() or 1)
    n_workers = max(1, min(n_workers, len(todo) * 4 if todo else 1))
    pieces = 1 if len(todo) >= n_workers or not todo else int(np.ceil(n_workers / len(todo)))
    tasks = []
    for s in todo:
        bounds = np.linspace(0, params.frames, pieces + 1).round().astype(int)
        tasks += [(s, params, str(root), int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    results: dict[str, dict[int, list]] = {s.name: {} for s in todo}
    expected = {s.name: sum(1 for t in tasks if t[0].name == s.name) for s in todo}
    by_name = {s.name: s for s in specs}

    def finish(scene_name: str, t0: int, out: list) -> None:
        results[scene_name][t0] = out
        if len(results[scene_name]) < expected[scene_name]:
            return
        spec = by_name[scene_name]
        ordered = [r for k in sorted(results[scene_name]) for r in results[scene_name][k]]
        scene = Scene(scene_name, _frames_of(spec, params, ordered), spec.meta)
        os.sync()  # the scene's images reach the disk before its labels mark it complete
        native.write_scene(root, scene, CLASSES)
        atomic_write_json(stamp_path(root, scene_name), {"scene": scene_name, "seed": spec.seed,
                                                         "generator": GENERATOR_VERSION,
                                                   "digest": params.digest(),
                                                   "frames": params.frames,
                                                   "params": params.to_dict()})
        scenes[scene_name] = scene
        if contact_sheets:
            from loop_core.synth.contact_sheet import contact_sheet, write_png

            write_png(root / "contact_sheets" / f"{scene_name}.png",
                      contact_sheet(root, scene, CLASSES, threshold=visibility_threshold))
        _write_meta(root, name, specs, scenes)

    total = len(todo) * params.frames
    bar = tqdm(total=total, desc=f"loop synth {name}", unit="frame", disable=not progress or total == 0)
    if n_workers == 1 or len(tasks) <= 1:
        _COUNTER = _LocalCounter()
        try:
            for task in tasks:
                before = _COUNTER.value
                finish(*render_chunk(*task))
                bar.update(_COUNTER.value - before)
        finally:
            _COUNTER = None
    else:
        ctx = mp.get_context("forkserver")  # fork after OpenCV started its threads can deadlock
        # workers fork from a server that has imported the renderer once (missing ones are skipped)
        ctx.set_forkserver_preload(["loop_core.synth.scenes", "skimage.data"])
        counter = ctx.Value("q", 0)
        with ctx.Pool(n_workers, initializer=_init_worker, initargs=(counter,)) as pool:
            pending = [pool.apply_async(render_chunk, t) for t in tasks]
            while pending:
                time.sleep(0.05)
                still = []
                for job in pending:
                    if job.ready():
                        finish(*job.get())
                    else:
                        still.append(job)
                pending = still
                bar.update(counter.value - bar.n)
    bar.close()
    dataset = Dataset(CLASSES, [scenes[s.name] for s in specs], root, name)
    native.write_meta(dataset, root)
    return dataset


def _write_meta(root: Path, name: str, specs: list[SceneSpec], scenes: dict[str, Scene]) -> None:
    done = [scenes[s.name] for s in specs if s.name in scenes]
    native.write_meta(Dataset(CLASSES, done, root, name), root)
