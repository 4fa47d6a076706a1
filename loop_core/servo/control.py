"""The paper's proportional control laws (section 4.E), as pure vectorised functions.

Conventions
-----------
* ``theta`` is LOOP's heading of the target in the image (``loop_core.geometry``: the angle of the
  box's first edge from the image x axis, y down, so a positive theta is a clockwise turn on
  screen), radians, any real value (the laws are ``2*pi``-periodic).
* The camera's ``yaw`` is the one of :class:`loop_core.synth.camera.Camera`: a part of table
  heading ``psi`` appears with image heading ``theta = psi - yaw``. The angular velocity
  ``omega`` is the rate of the camera's yaw (radians per control step), so a step changes the
  target's image heading by ``-omega``: a positive ``omega`` reduces ``theta`` and with it
  ``e_theta`` (both laws are increasing functions of theta around their fixed points).
* ``v`` is a translation of the camera in its own frame (image axes, millimetres): moving the
  camera by ``+x`` moves the scene by ``-x`` in the image, so ``v = K_t e_t`` (pixels turned into
  mm with the known height and focal length) reduces ``e_t``.

The laws
--------
* plain: ``e_theta = -sign(sin t) (cos t - 1)`` with ``sign(0) = 1``; its only zero on the circle is
  ``t = 0`` (``t = pi`` is the discontinuity where it jumps from +2 to -2). Near 0 it is quadratic,
  ``e ~ t |t| / 2``, so the last degrees converge slowly (about ``2 / (K_theta * t)`` steps to
  reach ``t``).
* symmetric: ``e_theta_sym = sign(tan t) |sin t|``; ``pi``-periodic with zeros at ``0`` and ``pi``,
  linear near both, so the camera turns to the nearest horizontal pose of the part (0 or 180
  degrees indifferently) and a half-turn flip of the detector does not change the command.
"""

from __future__ import annotations

import numpy as np

from loop_core.geometry import angle_difference

LAWS = ("plain", "symmetric")


def sign1(x) -> np.ndarray:
    """The paper's sign with ``sign(0) = 1``: ``+1`` where ``x >= 0``, ``-1`` elsewhere (float64,
    shape of ``x``)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x >= 0, 1.0, -1.0)


def rotational_error(theta) -> np.ndarray:
    """Plain rotational error ``-sign(sin t)(cos t - 1)``, shape of ``theta``, in ``[-2, 2]``."""
    t = np.asarray(theta, dtype=np.float64)
    return -sign1(_clean(np.sin(t))) * (np.cos(t) - 1.0)


def rotational_error_sym(theta) -> np.ndarray:
    """Symmetric rotational error ``sign(tan t) |sin t|``, shape of ``theta``, in ``[-1, 1]``."""
    t = np.asarray(theta, dtype=np.float64)
    return sign1(_clean(np.tan(t))) * np.abs(np.sin(t))


def _clean(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Zero out rounding residues (``sin(pi) = 1.2e-16``) so that ``sign(0) = 1`` also holds at
    the angles that are zero in exact arithmetic."""
    return np.where(np.abs(v) < eps, 0.0, v)


def translational_error(xy, centre) -> np.ndarray:
    """``e_t = (x - c_x, y - c_y)`` pixels: ``xy (..., 2)``, ``centre (2,)`` -> ``(..., 2)``."""
    return np.asarray(xy, dtype=np.float64) - np.asarray(centre, dtype=np.float64)


def pixels_to_mm(e_px, px_per_mm: float) -> np.ndarray:
    """Image offsets in pixels ``(..., 2)`` -> the same offsets on the table plane in mm, for a
    camera looking straight down: ``px_per_mm = f / distance`` (``Camera.scale()``)."""
    if px_per_mm <= 0:
        raise ValueError(f"px_per_mm must be > 0, got {px_per_mm}")
    return np.asarray(e_px, dtype=np.float64) / float(px_per_mm)


def mm_to_pixels(e_mm, px_per_mm: float) -> np.ndarray:
    """Inverse of :func:`pixels_to_mm`."""
    if px_per_mm <= 0:
        raise ValueError(f"px_per_mm must be > 0, got {px_per_mm}")
    return np.asarray(e_mm, dtype=np.float64) * float(px_per_mm)


def velocity_command(xy, theta, centre, px_per_mm: float, k_t: float, k_theta: float,
            symmetric=False) -> tuple[np.ndarray, np.ndarray]:
    """One step of the proportional law: ``(v (..., 2) mm in the camera frame, omega (...) rad)``.

    :param xy: target centre(s) in pixels ``(..., 2)``; ``theta``: image heading(s) ``(...)``.
    :param centre: ``(c_x, c_y)``, the image centre (the principal point).
    :param symmetric: bool or bool array broadcasting with ``theta``: use ``e_theta_sym``.
    """
    v = k_t * pixels_to_mm(translational_error(xy, centre), px_per_mm)
    e = np.where(symmetric, rotational_error_sym(theta), rotational_error(theta))
    return v, k_theta * e


def heading_misalignment(theta, symmetric=False) -> np.ndarray:
    """How far the target is from the law's goal, radians: ``|theta|`` modulo ``2*pi`` (plain)
    or modulo ``pi`` (symmetric: 0 and 180 degrees are both goals), in ``[0, pi]``."""
    period = np.where(symmetric, np.pi, 2 * np.pi)
    return angle_difference(theta, 0.0, period)


def is_aligned(e_t_px, theta, tol_px: float, tol_rad: float, symmetric=False) -> np.ndarray:
    """Stop condition: ``|e_t| <= tol_px`` and the heading within ``tol_rad`` of the goal."""
    dist = np.linalg.norm(np.asarray(e_t_px, dtype=np.float64), axis=-1)
    return (dist <= tol_px) & (heading_misalignment(theta, symmetric) <= tol_rad)


__all__ = ["LAWS", "sign1", "rotational_error", "rotational_error_sym", "translational_error",
           "pixels_to_mm", "mm_to_pixels", "velocity_command", "heading_misalignment", "is_aligned"]
