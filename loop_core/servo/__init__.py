"""Robot guidance: the paper's visual-servo pick-and-place (section 4.E), simulated.

``control`` (the laws, pure functions), ``sim`` (the eye-in-hand cell over the generator's
renderer), ``oracle`` (a noisy ground-truth detector), ``detectors`` (trained LOOP models and
baseline plugins), ``episode`` (one servo run), ``grasp`` (the parallel gripper's check), ``run``
(many scenes, both laws), ``report`` (table, plot, image strip). See docs/servo.md.
"""

from loop_core.servo.control import (LAWS, is_aligned, pixels_to_mm, rotational_error,
                                     rotational_error_sym, sign1, translational_error,
                                     velocity_command)
from loop_core.servo.episode import Episode, ServoConfig, run_episode, select_target
from loop_core.servo.grasp import GraspResult, Gripper, judge_grasp
from loop_core.servo.oracle import OracleDetector, OracleNoise
from loop_core.servo.run import CellConfig, run_cell, summarize
from loop_core.servo.sim import EyeInHand, Pose, image_to_table, obb_to_table, table_to_image

__all__ = ["LAWS", "is_aligned", "pixels_to_mm", "rotational_error", "rotational_error_sym",
           "sign1", "translational_error", "velocity_command", "Episode", "ServoConfig",
           "run_episode", "select_target", "GraspResult", "Gripper", "judge_grasp",
           "OracleDetector", "OracleNoise", "CellConfig", "run_cell", "summarize", "EyeInHand",
           "Pose", "image_to_table", "obb_to_table", "table_to_image"]
