"""A LOOP-like tabletop video generator with exact ground truth (command ``loop synth``).

It makes the data of ``make demo``, of the tests and of the benchmarks: videos of 12 flat parts
(named as in the paper, :data:`CLASSES`) lying without overlap on a planar table, filmed by a camera
that looks straight down, rotates about its optical axis and lifts (the paper's *Rotate and Lift*,
section 3.C), with mild nuisances; backgrounds of the paper's four families. Every frame carries the
exact OBB of every part in LOOP's convention (``loop_core.geometry``) and its visible fraction.

Rendering API (reused by other modules, e.g. an eye-in-hand robot simulator)::

    import numpy as np
    from loop_core.synth import Camera, make_layout, render_view, Table, CLASSES

    rng = np.random.default_rng(0)
    layout = make_layout(rng)                      # all 12 parts, poses in table mm
    cam = Camera.nominal(640, 480, height_mm=480)  # fx = fy = 600 px, looking straight down
    cam = cam.with_pose(yaw=0.3, x_mm=20, y_mm=-10, height_mm=400)
    bgr, obb, vis = render_view(layout, cam, "wood")   # (480,640,3) uint8, (12,5), (12,)
    # obb rows follow layout.parts; CLASSES[layout.parts[k]] is the class of row k

    table = Table(layout, "clutter", px_per_mm=2.0, extent_mm=(-500, -400, 500, 400))
    bgr, obb, vis = table.render(cam)              # one warp per frame: ~1-3 ms at 640x480

* :class:`Layout` ``(parts (N,), poses (N,3) = x_mm, y_mm, psi, heights (N,) mm)``: table frame
  in millimetres, x right, y down seen from above; ``psi`` follows the OBB angle convention.
* :class:`Camera` ``(fx, fy, cx, cy, width, height, height_mm, yaw, x_mm, y_mm, tilt)``:
  intrinsics in pixels, height above the table, in-plane rotation (a part of table heading
  ``psi`` has image heading ``psi - yaw``) and where the optical axis meets the table.
  ``Camera.plane_to_image(h)`` is the homography of the plane ``h`` mm above the table.
* Pixel coordinates are continuous: pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)``.
* Backgrounds: ``"homogeneous"``, ``"wood"``, ``"black"``, ``"clutter"`` or a BGR image.

Datasets: :func:`generate` (``SynthParams``, the ``synth:`` node of ``conf/dataset/*.yaml``)
writes the native format; :func:`stitch_variant` builds LOOP^S; :func:`stitch_dataset` stitches a
user's first-frame crops at random poses. See ``docs/synth.md``.
"""

from loop_core.synth.backgrounds import FAMILIES, make_background
from loop_core.synth.camera import Camera, CameraPath, PathConfig, rotate_and_lift
from loop_core.synth.generate import generate
from loop_core.synth.nuisance import NuisanceConfig
from loop_core.synth.parts import CLASSES, PART_NAMES, PARTS, part_sprite
from loop_core.synth.presets import BreakConfig, SceneSpec, SynthParams, plan_scenes
from loop_core.synth.render import Layout, ShadowConfig, Table, make_layout, render_view
from loop_core.synth.scenes import SceneVideo, build_scene
from loop_core.synth.stitch import stitch_dataset, stitch_variant


def ensure_dataset(dataset_cfg, progress: bool = True, workers: int = 0):
    """Generate the dataset of a preset (``cfg.dataset``) when its root is missing or incomplete;
    returns the root as a ``Path``. A preset without ``synth:`` is a user's dataset: left as is."""
    from pathlib import Path

    from loop_core.config import to_container

    root = Path(dataset_cfg.root)
    node = dataset_cfg.get("synth") if hasattr(dataset_cfg, "get") else None
    if node is None:
        return root
    params = SynthParams.from_dict(to_container(node, resolve=True))
    generate(params, root, str(dataset_cfg.name), workers=workers, progress=progress,
             visibility_threshold=float(dataset_cfg.get("visibility_threshold", 0.5)))
    return root


__all__ = ["FAMILIES", "make_background", "Camera", "CameraPath", "PathConfig", "rotate_and_lift",
           "generate", "NuisanceConfig", "CLASSES", "PART_NAMES", "PARTS", "part_sprite",
           "BreakConfig", "SceneSpec", "SynthParams", "plan_scenes", "Layout", "ShadowConfig",
           "Table", "make_layout", "render_view", "SceneVideo", "build_scene", "stitch_dataset",
           "stitch_variant", "ensure_dataset"]
