"""One generated scene: its layout, table, camera path and nuisances, and its frames.

:func:`build_scene` draws every random choice of a scene from its seed, in a fixed order, so any
process can rebuild the same scene and render any frame range (:meth:`SceneVideo.frame`); a
frame's own randomness (noise crop, blur, JPEG quality) comes from ``(scene seed, frame index)``.
Frames are therefore identical however the work is split between processes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loop_core.geometry import obb_to_corners
from loop_core.synth.camera import Camera, CameraPath, PathConfig, project, rotate_and_lift
from loop_core.synth.nuisance import (add_noise, apply_gain, drift, encode_jpeg, motion_blur,
                                      noise_bank)
from loop_core.synth.parts import part_index
from loop_core.synth.presets import SceneSpec, SynthParams
from loop_core.synth.realism import apply_vignetting, defocus, defocus_sigma_px, vignetting_map
from loop_core.synth.render import Layout, ShadowConfig, Table, _overlaps, make_layout


@dataclass
class FrameResult:
    """A rendered frame: ``jpeg`` bytes (or ``image`` BGR when not encoded), ``obb (N, 5)``,
    ``cls (N,)`` and ``visibility (N,)`` for every part of the layout (visibility may be 0)."""

    index: int
    jpeg: bytes | None
    image: np.ndarray | None
    obb: np.ndarray
    cls: np.ndarray
    visibility: np.ndarray


class SceneVideo:
    """A scene ready to render: see :func:`build_scene`."""

    def __init__(self, spec: SceneSpec, params: SynthParams, layout: Layout, path: CameraPath,
                 table: Table, pose_track: np.ndarray, gains: np.ndarray, bank: list):
        self.spec, self.params, self.layout, self.path, self.table = spec, params, layout, path, table
        self.pose_track = pose_track  # (n, N, 3) per-frame poses
        self.gains = gains  # (n, 3) BGR gains
        self.bank = bank
        rz = params.realism
        self.vignetting = vignetting_map(params.width, params.height, path.base.fx, rz.vignetting)

    def lens(self, img: np.ndarray, t: int) -> np.ndarray:
        """The lens's effects on a rendered frame: defocus at this camera height, vignetting."""
        rz = self.params.realism
        if rz.defocus > 0:
            img = defocus(img, defocus_sigma_px(float(self.path.height_mm[t]), self.path.base.fx,
                                                rz, self.path.base.height_mm))
        return apply_vignetting(img, self.vignetting)

    def __len__(self) -> int:
        return len(self.path)

    def frame(self, t: int, encode: bool = True, nuisances: bool = True) -> FrameResult:
        """Render frame ``t`` (with the nuisances, JPEG-encoded unless ``encode=False``)."""
        cam = self.path.camera(t)
        img, obb, vis = self.table.render(cam, self.pose_track[t])
        nz = self.params.nuisance
        rng = np.random.default_rng([self.spec.seed, t])
        img = self.lens(img, t)
        if nuisances:
            img = apply_gain(img, self.gains[t])
            if nz.motion_blur > 0 and rng.random() < nz.motion_blur:
                img = motion_blur(img, self._motion_direction(t), rng.uniform(*nz.motion_blur_px))
            img = add_noise(img, self.bank, rng)
        quality = int(rng.integers(nz.jpeg_quality[0], nz.jpeg_quality[1] + 1))
        jpeg = encode_jpeg(img, quality) if encode else None
        return FrameResult(t, jpeg, None if encode else img, obb, self.layout.parts.copy(), vis)

    def _motion_direction(self, t: int) -> float:
        """Direction (radians) in which the image moves at a point off-centre between frames."""
        a, b = max(t - 1, 0), min(t + 1, len(self) - 1)
        if a == b:
            return 0.0
        p = np.array([[0.5 * self.path.base.width, 0.3 * self.path.base.height]])
        ca, cb = self.path.camera(a), self.path.camera(b)
        table_pt = project(ca.image_to_plane(0.0), p)
        d = project(cb.plane_to_image(0.0), table_pt) - p
        return float(np.arctan2(d[0, 1], d[0, 0]))


def _moved_track(rng, layout: Layout, n: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame poses ``(n, N, 3)`` where one part slides to a new free pose mid-video, and the
    dynamic mask ``(N,)``."""
    track = np.repeat(layout.poses[None], n, axis=0)
    dynamic = np.zeros(len(layout), bool)
    if len(layout) == 0 or n < 3:
        return track, dynamic
    k = int(rng.integers(len(layout)))
    box = layout.obb_mm()
    others = obb_to_corners(np.delete(box, k, axis=0) + [0, 0, 8, 8, 0])
    new = layout.poses[k].copy()
    for _ in range(500):
        ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(30, 70)
        cand = layout.poses[k] + [dist * np.cos(ang), dist * np.sin(ang), rng.uniform(0.5, 1.5)]
        # free all along the slide, not only at its end
        way = layout.poses[k] + np.linspace(0, 1, 6)[:, None] * (cand - layout.poses[k])
        quads = obb_to_corners(np.column_stack([way[:, :2], np.tile(box[k, 2:4] + 8, (6, 1)),
                                                way[:, 2]]))
        if not any(_overlaps(q, others).any() for q in quads):
            new = cand
            break
    t0 = int(rng.integers(n // 3, max(n // 3 + 1, 2 * n // 3)))
    t1 = min(n - 1, t0 + max(int(frames), 1))
    u = np.clip((np.arange(n) - t0) / max(t1 - t0, 1), 0, 1)[:, None]
    track[:, k] = layout.poses[k] * (1 - u) + new * u
    dynamic[k] = True
    return track, dynamic


def build_scene(spec: SceneSpec, params: SynthParams) -> SceneVideo:
    """Every random choice of a scene from ``spec.seed``: layout, path, background, drifts."""
    rng = np.random.default_rng(spec.seed)
    p = params
    parts = [part_index(n) for n in p.parts]
    heights = (0.0, p.breaks.uneven_heights_mm) if p.breaks.uneven_heights_mm > 0 else 0.0
    layout = make_layout(rng, parts, p.region_mm, p.min_gap_mm, heights)
    base = Camera.nominal(p.width, p.height, p.focal_per_width, p.height_mm)
    pcfg = PathConfig(**{**p.path.__dict__, "tilt_deg": p.breaks.tilt_deg})
    path = rotate_and_lift(rng, p.frames, base, pcfg)
    if p.breaks.move_part:
        track, dynamic = _moved_track(rng, layout, p.frames, p.breaks.move_frames)
    else:
        track, dynamic = np.repeat(layout.poses[None], p.frames, axis=0), None
    # The canvas covers everything any frame sees, at the finest scale any frame needs.
    foot = np.concatenate([path.camera(t).footprint_mm(0.0) for t in range(len(path))])
    lay_c = obb_to_corners(layout.obb_mm()).reshape(-1, 2)
    pts = np.concatenate([foot, lay_c])
    lo, hi = np.floor(pts.min(0) - 30), np.ceil(pts.max(0) + 30)
    hmax = float(layout.heights.max()) if len(layout) else 0.0
    r = max(path.camera(t).scale(hmax) for t in range(len(path)))
    r = float(np.ceil(r * 20) / 20)
    shadow = ShadowConfig(strength=p.shadow) if p.shadow > 0 else None
    table = Table(layout, spec.family, r, (*lo, *hi), dynamic=dynamic, shadow=shadow,
                  background_seed=int(rng.integers(2 ** 31)), realism=p.realism,
                  instance_seed=spec.seed)
    nz = p.nuisance
    gains = drift(rng, p.frames, nz.exposure, 1) * drift(rng, p.frames, nz.white_balance, 3)
    bank = noise_bank(rng, (p.height, p.width), nz.noise_sigma)
    # table.layout: with relief, the parts' top faces are raised by their thickness
    return SceneVideo(spec, params, table.layout, path, table, track, gains, bank)
