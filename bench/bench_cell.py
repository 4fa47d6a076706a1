"""``loop calibrate`` against a known camera: checkerboard views rendered by the generator's
camera with a barrel-distorting lens (:mod:`loop_core.synth.boards`), calibrated, and held to the
truth: the intrinsics' relative errors, the table millimetres' error over the whole view, and the
servo cell's parts' poses in mm against their layout."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.harness import benchmark


@benchmark("calibration", "loop calibrate on rendered checkerboard views of a known camera "
                          "(k1 -0.08): intrinsics, table mm; the servo cell's part poses in mm (an ideal lens)")
def calibration(quick: bool) -> dict:
    import cv2

    from loop_core.cell.calibration import Board, calibrate
    from loop_core.servo.sim import EyeInHand, Pose
    from loop_core.synth.boards import calibration_views, distort, render_board
    from loop_core.synth.camera import Camera, project
    from loop_core.synth.parts import part_index
    from loop_core.synth.render import Layout

    camera, k1, n = Camera.nominal(), -0.08, 6 if quick else 15
    figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "views").mkdir()
        for i, view in enumerate(calibration_views(camera, 9, 6, 25.0, n=n, k1=k1, seed=3)):
            cv2.imwrite(str(root / "views" / f"v{i:02d}.png"), view)
        cell = Pose(90.0, 40.0, 0.3)
        cell_camera = camera.with_pose(x_mm=cell.x_mm, y_mm=cell.y_mm, yaw=cell.yaw)
        cv2.imwrite(str(root / "table.png"), render_board(cell_camera, 9, 6, 25.0, k1=k1, seed=9))
        started = time.perf_counter()
        calib = calibrate(root / "views", root / "table.png", Board(9, 6, 25.0))
        figures["calibrate_s"] = round(time.perf_counter() - started, 2)
    truth = camera.K.copy()
    truth[:2, 2] -= 0.5
    for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
        figures[f"{name}_error_pct"] = round(100 * abs(calib.K[i, j] - truth[i, j]) / truth[i, j], 3)
    figures["k1"] = round(float(calib.dist[0]), 4)
    figures["rms_px"] = round(calib.rms_px, 4)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-80, -60], [280, 190], (2000, 2))
    seen = distort(project(cell_camera.plane_to_image(0.0), pts), camera, k1)
    inside = np.all((seen > 0) & (seen < [camera.width, camera.height]), axis=1)
    err = np.linalg.norm(calib.to_table(seen[inside]) - pts[inside], axis=1)
    figures.update({"table_points": int(inside.sum()),
                    "table_mm_error_median": round(float(np.median(err)), 4),
                    "table_mm_error_max": round(float(err.max()), 4)})
    # the servo cell renders through an ideal lens: a second calibration, of views without one
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "views").mkdir()
        for i, view in enumerate(calibration_views(camera, 9, 6, 25.0, n=n, seed=4)):
            cv2.imwrite(str(root / "views" / f"v{i:02d}.png"), view)
        cv2.imwrite(str(root / "table.png"), render_board(cell_camera, 9, 6, 25.0, seed=10))
        ideal = calibrate(root / "views", root / "table.png", Board(9, 6, 25.0))
    layout = Layout([part_index(p) for p in ("glue", "box_brown", "clip", "screwdriver")],
                    [[20.0, 10.0, 0.4], [150.0, 60.0, 2.0], [60.0, 120.0, 4.0], [110.0, -20.0, 5.5]])
    sim = EyeInHand(layout, camera, cell, background="black", shadow=0.0)
    _, obb, _ = sim.view()
    got = ideal.poses(obb)
    true = sim.true_poses()
    centre = np.hypot(*(got[:, :2] - true[:, :2]).T)
    heading = np.abs((got[:, 2] - np.degrees(true[:, 2]) + 180) % 360 - 180)
    figures.update({"servo_parts": len(true), "servo_centre_mm_max": round(float(centre.max()), 3),
                    "servo_heading_deg_max": round(float(heading.max()), 3)})
    return figures
