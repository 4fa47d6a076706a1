"""The grasp: from the aligned view to the part's table pose, and the parallel gripper's check.

Once the servo loop has stopped, the last detection of the target gives its table pose
(:func:`loop_core.servo.sim.obb_to_table`: the camera pose, the known height and the intrinsics).
The gripper (centre on the optical axis, see :mod:`loop_core.servo.sim`) moves to that centre,
turns to the estimated heading ``psi_hat`` and closes its jaws across the part's short side (the
jaws travel along the part's ``h`` axis).

Success is judged against the true pose ``(x, y, psi)``:

* ``grasped``: the true centre is within ``jaw_tol_mm`` of the gripper centre, the part's short
  side fits the opening (``h <= max_opening_mm``), and the heading error is within
  ``heading_tol_deg`` **modulo pi**. A parallel gripper is itself half-turn symmetric: closing at
  ``psi`` or ``psi + pi`` puts the same jaws on the same two faces, so for the grasp alone the
  period is ``pi`` whatever the part's symmetry order (all 12 parts have order 1).
* ``right_heading``: ``grasped`` and the heading error within ``heading_tol_deg`` **modulo the
  part's own period** (``2*pi / symmetry``; ``2*pi`` for all 12 parts). This is what a *place*
  step that must put the part down in a given orientation needs; with the symmetric law on a
  part whose detected heading flips it is the fraction of grasps that happen to be the right
  way round.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loop_core.geometry import angle_difference
from loop_core.schema import Num, check_values
from loop_core.synth.parts import PARTS


@dataclass(frozen=True)
class Gripper:
    """A parallel gripper: centre tolerance (mm), heading tolerance (degrees), opening (mm)."""

    jaw_tol_mm: float = 8.0
    heading_tol_deg: float = 10.0
    max_opening_mm: float = 80.0

    def __post_init__(self):
        check_values(self, "gripper", {"jaw_tol_mm": Num(0, lo_open=True),
                                       "heading_tol_deg": Num(0, 90, lo_open=True),
                                       "max_opening_mm": Num(0, lo_open=True)},
                     note={"heading_tol_deg": "the heading error is taken modulo 180 degrees"})


@dataclass(frozen=True)
class GraspResult:
    """Outcome of one grasp: errors in mm and degrees, and the two success flags."""

    centre_error_mm: float
    heading_error_deg: float        # modulo pi (the gripper's period)
    heading_error_full_deg: float   # modulo the part's period
    grasped: bool
    right_heading: bool

    def as_dict(self) -> dict:
        return {"centre_error_mm": self.centre_error_mm,
                "heading_error_deg": self.heading_error_deg,
                "heading_error_full_deg": self.heading_error_full_deg, "grasped": self.grasped,
                "right_heading": self.right_heading}


def judge_grasp(estimate, truth, part: int, gripper: Gripper = Gripper()) -> GraspResult:
    """Judge a grasp at ``estimate = (x_mm, y_mm, psi_hat)`` of the part ``part`` (index into
    ``PARTS``) whose true table pose is ``truth = (x_mm, y_mm, psi)``."""
    est = np.asarray(estimate, dtype=np.float64).reshape(3)
    tru = np.asarray(truth, dtype=np.float64).reshape(3)
    design = PARTS[int(part)]
    period = 2 * np.pi / design.symmetry if design.symmetry > 0 else 0.0
    centre = float(np.hypot(*(est[:2] - tru[:2])))
    d_grip = float(np.degrees(angle_difference(est[2], tru[2], np.pi)))
    d_full = float(np.degrees(angle_difference(est[2], tru[2], period)))
    ok = (centre <= gripper.jaw_tol_mm and d_grip <= gripper.heading_tol_deg
          and design.h_mm <= gripper.max_opening_mm)
    right = ok and d_full <= gripper.heading_tol_deg
    return GraspResult(centre, d_grip, d_full, bool(ok), bool(right))


__all__ = ["Gripper", "GraspResult", "judge_grasp"]
