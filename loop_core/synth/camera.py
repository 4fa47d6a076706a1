"""The camera: a pinhole over a planar table, and the paper's *Rotate and Lift* video path.

Frames and units
----------------
* Table frame: millimetres, ``x`` right, ``y`` down as seen from above (the image convention),
  ``z`` into the table, so a point on a part's top face at height ``hp`` above the table is
  ``(X, Y, -hp)``.
* Image: continuous pixel coordinates, pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)`` (the
  convention of COCO and torchvision boxes); the centre of the top-left pixel is ``(0.5, 0.5)``.
* The camera sits at ``(x_mm, y_mm, -height_mm)``. With no tilt its axes are the table's axes
  turned by ``yaw`` about the optical axis: it looks straight down (the paper's hypotheses 1-2),
  and a part with heading ``psi`` on the table has heading ``psi - yaw`` in the image. ``tilt``
  (radians, about the camera's x then y axis) breaks hypothesis 1 on purpose.

A plane at height ``hp`` maps to the image by the homography
``H = K R^T [[1, 0, -x], [0, 1, -y], [0, 0, height - hp]]``
(:meth:`Camera.plane_to_image`); with no tilt it is a similarity of scale ``f / (height - hp)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A pinhole camera above the table (see the module docstring for the frames).

    :param fx, fy, cx, cy: intrinsics in pixels (continuous coordinates; ``cx = width / 2`` is
        the image centre).
    :param width, height: image size in pixels.
    :param height_mm: distance from the camera centre to the table plane.
    :param yaw: in-plane rotation about the optical axis, radians (clockwise on the table seen
        from above turns the image content anticlockwise).
    :param x_mm, y_mm: where the optical axis meets the table.
    :param tilt: ``(about x, about y)`` radians; ``(0, 0)`` looks straight down.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    height_mm: float
    yaw: float = 0.0
    x_mm: float = 0.0
    y_mm: float = 0.0
    tilt: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def nominal(cls, width: int = 640, height: int = 480, focal_per_width: float = 0.9375,
                height_mm: float = 480.0, **kw) -> "Camera":
        """A camera of focal ``focal_per_width * width`` pixels centred on the image."""
        f = focal_per_width * width
        return cls(f, f, width / 2.0, height / 2.0, int(width), int(height), height_mm, **kw)

    def with_pose(self, **kw) -> "Camera":
        return replace(self, **kw)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def rotation(self) -> np.ndarray:
        """Camera-to-table rotation ``R`` (3x3): yaw about z, then the tilts."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        ax, ay = self.tilt
        rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        return rz @ rx @ ry

    def plane_to_image(self, plane_height_mm: float = 0.0) -> np.ndarray:
        """3x3 homography: table mm ``(X, Y, 1)`` on the plane ``hp`` above the table -> image
        pixels (continuous). Raises if the plane is at or above the camera."""
        depth = self.height_mm - plane_height_mm
        if depth <= 0:
            raise ValueError(f"plane at {plane_height_mm} mm is not below the camera "
                             f"({self.height_mm} mm)")
        d = np.array([[1, 0, -self.x_mm], [0, 1, -self.y_mm], [0, 0, depth]])
        h = self.K @ self.rotation().T @ d
        return h / h[2, 2]

    def scale(self, plane_height_mm: float = 0.0) -> float:
        """Pixels per mm on a plane (exact with no tilt, at the image centre otherwise)."""
        return float(np.sqrt(self.fx * self.fy) / (self.height_mm - plane_height_mm))

    def image_to_plane(self, plane_height_mm: float = 0.0) -> np.ndarray:
        return np.linalg.inv(self.plane_to_image(plane_height_mm))

    def footprint_mm(self, plane_height_mm: float = 0.0) -> np.ndarray:
        """The image corners projected onto a plane: ``(4, 2)`` mm."""
        corners = np.array([[0, 0, 1], [self.width, 0, 1], [self.width, self.height, 1],
                            [0, self.height, 1]], float)
        p = corners @ self.image_to_plane(plane_height_mm).T
        return p[:, :2] / p[:, 2:3]


def project(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to points ``(..., 2)`` -> ``(..., 2)``."""
    pts = np.asarray(pts, float)
    q = pts @ h[:2, :2].T + h[:2, 2]
    w = pts @ h[2, :2] + h[2, 2]
    return q / w[..., None]


@dataclass(frozen=True)
class PathConfig:
    """Parameters of the Rotate-and-Lift path (angles in degrees, lengths in mm).

    :param turns: range of the total rotation over the video, in turns (>= 1 shows every heading).
    :param lift: range of the image scale relative to the nominal height: ``(0.8, 1.25)`` moves
        the camera between ``height_mm / 0.8`` (parts look smaller) and ``height_mm / 1.25``.
    :param lift_cycles: how many up-down cycles over the video.
    :param jitter_mm: amplitude of the slow translation wander of the camera over the table.
    :param shake_mm: per-frame hand shake (white) on top of the wander.
    :param tilt_deg: camera tilt amplitude (0 = hypotheses hold); the tilt wanders smoothly.
    """

    turns: tuple[float, float] = (1.0, 1.4)
    lift: tuple[float, float] = (0.8, 1.25)
    lift_cycles: tuple[float, float] = (1.0, 2.0)
    jitter_mm: float = 6.0
    shake_mm: float = 0.4
    tilt_deg: float = 0.0


@dataclass
class CameraPath:
    """Per-frame camera poses: arrays of shape ``(n,)`` (``tilt`` is ``(n, 2)``), radians and mm."""

    base: Camera
    yaw: np.ndarray
    height_mm: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    tilt: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.yaw)

    def camera(self, t: int) -> Camera:
        tilt = (float(self.tilt[t, 0]), float(self.tilt[t, 1])) if len(self.tilt) else (0.0, 0.0)
        return self.base.with_pose(yaw=float(self.yaw[t]), height_mm=float(self.height_mm[t]),
                                   x_mm=float(self.x_mm[t]), y_mm=float(self.y_mm[t]), tilt=tilt)


def _wander(rng: np.random.Generator, u: np.ndarray, n_waves: int = 3) -> np.ndarray:
    """A smooth random signal in about ``[-1, 1]`` over ``u in [0, 1]``: a sum of sines."""
    out = np.zeros_like(u)
    for k in range(1, n_waves + 1):
        out += rng.normal() / k * np.sin(2 * np.pi * (k * rng.uniform(0.5, 1.5) * u + rng.uniform()))
    return out / 1.5


def rotate_and_lift(rng: np.random.Generator, n: int, base: Camera, cfg: PathConfig = PathConfig()
                    ) -> CameraPath:
    """The paper's camera motion: a rotation about the optical axis of ``cfg.turns`` turns and a
    lift that moves the image scale through ``cfg.lift``, plus a slow wander and hand shake."""
    u = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    turns = rng.uniform(*cfg.turns) * (1 if rng.random() < 0.5 else -1)
    ease = u + 0.04 * np.sin(2 * np.pi * u) * rng.uniform(-1, 1)  # not perfectly uniform speed
    yaw = rng.uniform(0, 2 * np.pi) + 2 * np.pi * turns * ease
    lo, hi = np.log(cfg.lift[0]), np.log(cfg.lift[1])
    cycles = rng.uniform(*cfg.lift_cycles)
    phase = rng.uniform(0, 2 * np.pi)
    log_scale = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(2 * np.pi * cycles * u + phase)
    height = base.height_mm / np.exp(log_scale)
    x = cfg.jitter_mm * _wander(rng, u) + rng.normal(0, cfg.shake_mm, n)
    y = cfg.jitter_mm * _wander(rng, u) + rng.normal(0, cfg.shake_mm, n)
    if cfg.tilt_deg > 0:
        tilt = np.radians(cfg.tilt_deg) * np.column_stack([_wander(rng, u), _wander(rng, u)])
        tilt = np.clip(tilt, -np.radians(cfg.tilt_deg), np.radians(cfg.tilt_deg))
    else:
        tilt = np.zeros((0, 2))
    return CameraPath(base, yaw, height, x, y, tilt)
