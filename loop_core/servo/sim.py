"""The simulated eye-in-hand cell: a camera looking straight down at a table scene.

The robot's state is the camera pose ``(x_mm, y_mm, yaw)`` over the table (the frames of
:mod:`loop_core.synth.camera`: table mm, x right, y down seen from above; a part of table heading
``psi`` has image heading ``psi - yaw``). The camera height and intrinsics are fixed and known,
and the image plane stays parallel to the table (the paper's set-up). Each view is rendered by the
generator's renderer (:class:`loop_core.synth.render.Table`, built once per scene over an extent
that covers every pose the camera can reach), with the generator's realism effects when given
(lighting fixed in the room, relief, per-instance variation, defocus and vignetting: the views a
real cell sees, :mod:`loop_core.synth.realism`) and optional sensor noise.

The gripper is mounted on the same flange: its centre is on the camera's optical axis and its
jaws close along the camera's image y axis, so a camera centred on a part at image heading 0
holds the gripper ready to close across the part's short side (hand-eye calibration assumed
exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loop_core.geometry import obb_to_corners
from loop_core.synth.camera import Camera, project
from loop_core.synth.realism import (THICKNESS_MM, RealismConfig, apply_vignetting, defocus, defocus_sigma_px,
                                     vignetting_map)
from loop_core.synth.render import Layout, ShadowConfig, Table


@dataclass(frozen=True)
class Pose:
    """Camera pose over the table: ``x_mm, y_mm`` where the optical axis meets the table, ``yaw``
    radians (the :class:`Camera` convention)."""

    x_mm: float
    y_mm: float
    yaw: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x_mm, self.y_mm, self.yaw])


def image_to_table(camera: Camera, xy_px) -> np.ndarray:
    """Pixels ``(..., 2)`` on the table plane -> table mm ``(..., 2)`` through ``camera``."""
    return project(camera.image_to_plane(0.0), np.asarray(xy_px, dtype=np.float64))


def table_to_image(camera: Camera, xy_mm) -> np.ndarray:
    """Table mm ``(..., 2)`` -> pixels ``(..., 2)`` through ``camera``."""
    return project(camera.plane_to_image(0.0), np.asarray(xy_mm, dtype=np.float64))


def camera_to_table_velocity(v_cam, yaw: float) -> np.ndarray:
    """A displacement ``(2,)`` mm along the camera's image axes -> the same in table axes."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]]) @ np.asarray(v_cam, dtype=np.float64)


def obb_to_table(camera: Camera, obb_px) -> np.ndarray:
    """Image OBBs ``(N, 5)`` -> table poses ``(N, 3)`` ``(x_mm, y_mm, psi)`` with
    ``psi = theta + yaw`` mod ``2*pi`` (a camera with no tilt)."""
    obb = np.asarray(obb_px, dtype=np.float64).reshape(-1, 5)
    xy = image_to_table(camera, obb[:, :2])
    return np.column_stack([xy, np.mod(obb[:, 4] + camera.yaw, 2 * np.pi)])


class EyeInHand:
    """A camera on the robot's flange over one table scene.

    :param layout: the parts on the table (:func:`loop_core.synth.render.make_layout`).
    :param camera: intrinsics and height (``Camera.nominal(...)``); its pose is replaced by
        ``start``.
    :param start: the initial camera pose (:meth:`reset` starts a new run in the same scene).
    :param background: a background family or BGR image (see :class:`Table`).
    :param reach_mm: how far beyond the layout the camera's footprint may go; the table canvas
        covers the layout plus this margin plus the footprint's half-diagonal.
    :param noise_sigma: Gaussian sensor noise (grey levels) added to each view; 0 for none.
    :param rng: the noise generator (required when ``noise_sigma > 0``).
    :param realism: the generator's appearance effects (``None`` or all strengths 0: the flat,
        template-like parts); the instances' variation is drawn from ``background_seed``.
    """

    def __init__(self, layout: Layout, camera: Camera, start: Pose = Pose(0.0, 0.0, 0.0),
                 background="homogeneous",
                 background_seed: int = 0, reach_mm: float = 150.0, shadow: float = 0.3,
                 noise_sigma: float = 0.0, rng: np.random.Generator | None = None,
                 realism: RealismConfig | None = None):
        if any(abs(t) > 1e-12 for t in camera.tilt):
            raise ValueError("EyeInHand: the image plane is parallel to the table; use tilt=(0, 0)")
        self.layout = layout
        self.base = camera
        self.pose = start
        self.noise_sigma = float(noise_sigma)
        if self.noise_sigma > 0 and rng is None:
            raise ValueError("EyeInHand: noise_sigma > 0 needs an rng")
        self.rng = rng
        corners = (obb_to_corners(layout.obb_mm()).reshape(-1, 2) if len(layout)
                   else np.zeros((1, 2)))
        half_diag = 0.5 * np.hypot(camera.width, camera.height) / camera.scale(0.0)
        pad = reach_mm + half_diag + 20.0
        lo = np.floor(np.minimum(corners.min(0), [start.x_mm, start.y_mm]) - pad)
        hi = np.ceil(np.maximum(corners.max(0), [start.x_mm, start.y_mm]) + pad)
        rz = realism if realism is not None and realism.active else None
        top = float(layout.heights.max()) if len(layout) else 0.0
        if rz is not None and rz.relief > 0:  # the top faces are raised by the parts' thickness
            top += max(THICKNESS_MM.values()) * rz.relief
        r = float(np.ceil(camera.scale(top) * 20) / 20)  # as the generator: >= the view's scale
        self.table = Table(layout, background, r, (*lo, *hi),
                           shadow=ShadowConfig(strength=shadow) if shadow > 0 else None,
                           background_seed=background_seed, realism=rz,
                           instance_seed=background_seed)
        self.realism = rz
        self._vignetting = (None if rz is None else
                            vignetting_map(camera.width, camera.height, camera.fx, rz.vignetting))
        self._defocus_px = (0.0 if rz is None else
                            defocus_sigma_px(camera.height_mm, camera.fx, rz, camera.height_mm))

    def reset(self, pose: Pose, rng: np.random.Generator | None = None) -> None:
        """Put the camera at ``pose`` (and, if given, use ``rng`` for the sensor noise)."""
        self.pose = pose
        if rng is not None:
            self.rng = rng

    @property
    def camera(self) -> Camera:
        return self.base.with_pose(x_mm=self.pose.x_mm, y_mm=self.pose.y_mm, yaw=self.pose.yaw)

    @property
    def centre(self) -> np.ndarray:
        """The principal point ``(c_x, c_y)`` pixels (where the optical axis meets the image)."""
        return np.array([self.base.cx, self.base.cy])

    @property
    def px_per_mm(self) -> float:
        return self.base.scale(0.0)

    def view(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(image BGR uint8 (H, W, 3), ground-truth obb (N, 5) px, visibility (N,))``."""
        image, obb, vis = self.table.render(self.camera)
        if self.realism is not None:  # the lens: the camera height is fixed, so is the blur
            image = apply_vignetting(defocus(image, self._defocus_px), self._vignetting)
        if self.noise_sigma > 0:
            noisy = image.astype(np.float32) + self.rng.normal(0, self.noise_sigma, image.shape)
            image = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
        return image, obb, vis

    def move(self, v_cam_mm, omega: float) -> Pose:
        """Apply one control step: translate by ``v_cam_mm`` (camera axes, mm), then turn the yaw
        by ``omega`` radians. Returns the new pose."""
        dx, dy = camera_to_table_velocity(v_cam_mm, self.pose.yaw)
        self.pose = Pose(self.pose.x_mm + dx, self.pose.y_mm + dy,
                         float(np.mod(self.pose.yaw + omega, 2 * np.pi)))
        return self.pose

    def true_poses(self) -> np.ndarray:
        """``(N, 3)`` table poses ``(x_mm, y_mm, psi)`` of the parts (the layout's)."""
        return self.layout.poses.copy()


__all__ = ["Pose", "EyeInHand", "image_to_table", "table_to_image", "obb_to_table",
           "camera_to_table_velocity"]
