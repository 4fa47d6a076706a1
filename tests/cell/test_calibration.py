"""loop_core.cell.calibration and `loop calibrate`: on checkerboard views rendered by the
generator's camera (loop_core.synth.boards) with a known lens, the intrinsics, the table's
millimetres and a part's pose in mm come back within the issue's tolerances; bad input is refused
with one line naming the file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from loop_core.cell.calibration import Board, Calibration, CalibrationError, calibrate
from loop_core.synth.boards import calibration_views, distort, render_board
from loop_core.synth.camera import Camera, project

BOARD = Board(9, 6, 25.0)
K1 = -0.08  # a visible barrel distortion: 4 px at the image's corners


def _write(folder, images):
    folder.mkdir(parents=True, exist_ok=True)
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"view_{i:02d}.png"), image)
    return folder


@pytest.fixture(scope="module")
def camera():
    return Camera.nominal()


@pytest.fixture(scope="module")
def cell(tmp_path_factory, camera):
    """Views of the board, the board on the table under the cell camera (turned and shifted), and
    the calibration of them."""
    root = tmp_path_factory.mktemp("calib")
    views = _write(root / "views", calibration_views(camera, 9, 6, 25.0, n=10, k1=K1))
    table_cam = camera.with_pose(x_mm=110.0, y_mm=55.0, yaw=0.3)
    table = root / "table.png"
    cv2.imwrite(str(table), render_board(table_cam, 9, 6, 25.0, k1=K1, seed=7))
    return views, table, table_cam, calibrate(views, table, BOARD)


def test_intrinsics_within_one_percent_of_the_camera(cell, camera):
    _, _, _, calib = cell
    truth = camera.K.copy()
    truth[:2, 2] -= 0.5  # OpenCV's pixel centres
    for (i, j) in ((0, 0), (1, 1), (0, 2), (1, 2)):
        assert calib.K[i, j] == pytest.approx(truth[i, j], rel=0.01)
    assert calib.dist[0] == pytest.approx(K1, abs=0.02)
    assert calib.rms_px < 0.2 and calib.table_rms_mm < 0.1 and calib.views == 10


def test_table_millimetres_within_half_a_millimetre(cell, camera):
    _, _, table_cam, calib = cell
    rng = np.random.default_rng(0)
    # points all over the view, on and off the board, seen through the lens
    truth = rng.uniform([-80, -60], [280, 190], (200, 2))
    seen = distort(project(table_cam.plane_to_image(0.0), truth), camera, K1)
    inside = np.all((seen > 0) & (seen < [camera.width, camera.height]), axis=1)
    error = np.linalg.norm(calib.to_table(seen[inside]) - truth[inside], axis=1)
    assert inside.sum() > 150 and error.max() < 0.5


def test_a_part_pose_in_mm_and_degrees(cell, camera):
    """A part's OBB as the cell camera sees it (no lens here, so the box is exact) -> its table
    pose: centre within 0.5 mm, heading within 0.2 deg, sides within 0.5 mm."""
    _, _, table_cam, calib = cell
    plain = Calibration(calib.K, np.zeros(5), calib.image_size, calib.table_from_pixels,
                        calib.rms_px, calib.table_rms_mm, calib.board, calib.views)
    h = table_cam.plane_to_image(0.0)
    scale = table_cam.scale(0.0)
    for x, y, psi, length, width in ((60.0, 40.0, 10.0, 80.0, 30.0), (150.0, 100.0, 250.0, 40.0, 20.0)):
        centre = project(h, np.array([[x, y]]))[0]
        theta = np.radians(psi) - table_cam.yaw  # camera.py: psi on the table is psi - yaw on screen
        obb = np.array([[centre[0], centre[1], length * scale, width * scale, theta % (2 * np.pi)]])
        got = plain.poses(obb)[0]
        assert np.hypot(got[0] - x, got[1] - y) < 0.5
        assert abs((got[2] - psi + 180) % 360 - 180) < 0.2
        assert got[3] == pytest.approx(length, abs=0.5) and got[4] == pytest.approx(width, abs=0.5)


def test_the_table_frame_is_read_from_the_board_not_from_the_camera(cell, camera, tmp_path):
    """The same board seen by a camera turned by 160 deg (OpenCV then lists its corners from
    the other end) gives the same table coordinates."""
    views, _, _, calib = cell
    turned = camera.with_pose(x_mm=100.0, y_mm=62.5, yaw=np.radians(160))
    path = tmp_path / "turned.png"
    cv2.imwrite(str(path), render_board(turned, 9, 6, 25.0, k1=K1, seed=3))
    other = calibrate(views, path, BOARD)
    truth = np.array([[0.0, 0.0], [200.0, 0.0], [50.0, 100.0]])
    seen = distort(project(turned.plane_to_image(0.0), truth), camera, K1)
    assert np.abs(other.to_table(seen) - truth).max() < 0.5


def test_save_and_load_give_the_same_calibration(cell, tmp_path):
    calib = cell[3]
    calib.save(tmp_path / "c.yaml")
    again = Calibration.load(tmp_path / "c.yaml")
    pts = np.array([[10.5, 20.5], [600.0, 400.0]])
    assert np.allclose(again.to_table(pts), calib.to_table(pts), atol=1e-9)
    assert again.board == calib.board and again.image_size == calib.image_size


@pytest.mark.parametrize("text, says", [("K: [1, 2\n", "not YAML at line 2"), ("a: 1\n", "'K'"),
                                        ("", "not a calibration file")])
def test_a_file_that_is_not_a_calibration_is_named(tmp_path, text, says):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError) as err:
        Calibration.load(path)
    assert str(path) in str(err.value) and says in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(CalibrationError, match="no such file"):
        Calibration.load(tmp_path / "none.yaml")


def test_a_calibration_with_nan_is_refused(cell, tmp_path):
    import yaml

    data = cell[3].as_dict()
    data["K"][0][0] = float("nan")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(CalibrationError, match="not a finite camera"):
        Calibration.load(tmp_path / "c.yaml")


def test_bad_boards_and_folders_are_refused_with_the_fix(cell, tmp_path):
    views, table, _, _ = cell
    with pytest.raises(CalibrationError, match=r"found in [0-2] of 10 images .*inner corners"):
        calibrate(views, table, Board(8, 6, 25.0))
    with pytest.raises(CalibrationError, match="no such folder"):
        calibrate(tmp_path / "none", table, BOARD)
    few = _write(tmp_path / "few", [cv2.imread(str(next(views.iterdir())))] * 2)
    with pytest.raises(CalibrationError, match="2 images; .*at least 3"):
        calibrate(few, table, BOARD)
    with pytest.raises(CalibrationError, match="reprojection error .* over max_rms_px=0.001"):
        calibrate(views, table, BOARD, max_rms_px=0.001)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    with pytest.raises(CalibrationError, match=f"table_image={blank}: .*not found"):
        calibrate(views, blank, BOARD)
    with pytest.raises(CalibrationError, match="looks the same turned half a turn"):
        from loop_core.cell.calibration import board_grid

        board_grid(np.zeros((8 * 6, 2)), Board(8, 6, 25.0), np.zeros((4, 4)))
    for bad in ({"cols": 1}, {"square_mm": 0.0}, {"square_mm": float("nan")}):
        with pytest.raises(CalibrationError):
            Board(**{"cols": 9, "rows": 6, "square_mm": 25.0, **bad})


def test_loop_calibrate_writes_the_file_predict_reads(cell, camera, compose, tmp_path, capsys):
    from loop_core.commands import calibrate as command
    from loop_core.cell.records import add_table_poses

    views, table, table_cam, calib = cell
    out = tmp_path / "calibration.yaml"
    cfg = compose("calibrate", [f"images={views}", f"table_image={table}", f"out={out}",
                                "progress=false"])
    assert command.main(cfg) == 0
    said = capsys.readouterr().out
    assert "10 views: reprojection error" in said and str(out) in said
    loaded = Calibration.load(out)
    centre = distort(project(table_cam.plane_to_image(0.0), np.array([[100.0, 50.0]])), camera, K1)
    instances = [{"class": "part", "obb": [0.0] * 5, "score": 0.9}]
    add_table_poses(instances, np.array([[*centre[0], 40.0, 20.0, 0.0]]), loaded, "f.jpg", (480, 640, 3))
    pose = instances[0]["table"]
    assert set(pose) == {"x_mm", "y_mm", "heading_deg", "length_mm", "width_mm"}
    assert abs(pose["x_mm"] - 100.0) < 0.5 and abs(pose["y_mm"] - 50.0) < 0.5
    add_table_poses(instances, np.array([[*centre[0], 40.0, 20.0, 0.0]]), loaded, "f.jpg",
                    (480, 640, 3), (np.eye(3), np.zeros(3)))
    assert set(instances[0]["robot"]) == {"x_m", "y_m", "z_m", "yaw_deg"}
    with pytest.raises(CalibrationError, match="f.jpg: 320x240 pixels, the calibration's camera 640x480"):
        add_table_poses(instances, np.zeros((1, 5)), loaded, "f.jpg", (240, 320, 3))
    predict_cfg = compose("predict", ["checkpoint=x.ckpt", "images=x", "out=y",
                                      f"calibration={out}"])
    assert predict_cfg.calibration == str(out)


def test_the_servo_cells_parts_in_mm_against_their_ground_truth(tmp_path, camera):
    """The simulated cell (loop_core.servo.sim) calibrated with the board laid at the table's
    origin: each part's ground-truth box in the cell camera's view comes back at its layout pose
    (centre within 0.5 mm, heading within 0.3 deg)."""
    from loop_core.servo.sim import EyeInHand, Pose
    from loop_core.synth.parts import part_index
    from loop_core.synth.render import Layout

    views = _write(tmp_path / "views", calibration_views(camera, 9, 6, 25.0, n=10, seed=1))
    pose = Pose(90.0, 40.0, 0.3)
    table = tmp_path / "table.png"
    cv2.imwrite(str(table), render_board(camera.with_pose(x_mm=pose.x_mm, y_mm=pose.y_mm,
                                                          yaw=pose.yaw), 9, 6, 25.0, seed=2))
    calib = calibrate(views, table, BOARD)
    layout = Layout([part_index("glue"), part_index("box_brown"), part_index("clip")],
                    [[20.0, 10.0, 0.4], [150.0, 60.0, 2.0], [60.0, 120.0, 4.0]])
    cell = EyeInHand(layout, camera, pose, background="black", shadow=0.0)
    _, obb, visible = cell.view()
    got = calib.poses(obb)
    truth = cell.true_poses()
    assert visible.min() > 0.95
    assert np.hypot(*(got[:, :2] - truth[:, :2]).T).max() < 0.5
    heading = (got[:, 2] - np.degrees(truth[:, 2]) + 180) % 360 - 180
    assert np.abs(heading).max() < 0.3


def _handeye_yaml(path, R, t, on_hand=False):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    path.write_text(f"eye_on_hand: {str(on_hand).lower()}\nrobot_base_frame: base_link\n"
                    f"tracking_base_frame: camera_color_optical_frame\ntransformation:\n"
                    f"  qw: {w}\n  qx: {x}\n  qy: {y}\n  qz: {z}\n"
                    f"  x: {t[0]}\n  y: {t[1]}\n  z: {t[2]}\n")
    return path


def test_the_cameras_pose_over_the_table_and_poses_in_the_robots_base_frame(cell, camera, tmp_path):
    """The camera's pose from the board on the table against the generator's camera, and a
    part's pose in the robot's base frame through an easy_handeye file against the composed
    truth (within 0.5 mm and 0.3 deg)."""
    from loop_core.cell.calibration import read_handeye

    _, _, table_cam, calib = cell
    R_true = table_cam.rotation().T  # camera.py: the camera's axes are R's columns in the table
    t_true = -R_true @ np.array([table_cam.x_mm, table_cam.y_mm, -table_cam.height_mm])
    R, t = calib.camera_from_table
    assert np.degrees(np.arccos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1))) < 0.1
    assert np.abs(t - t_true).max() < 1.0
    # a camera 0.9 m over the robot's base, looking down, turned 30 deg about the vertical
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    R_bc = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    t_bc = np.array([0.45, -0.10, 0.90])
    R_he, t_he = read_handeye(_handeye_yaml(tmp_path / "he.yaml", R_bc, t_bc))
    assert np.allclose(R_he, R_bc, atol=1e-9) and np.allclose(t_he, t_bc)
    x, y, psi = 100.0, 50.0, np.radians(40.0)
    centre = distort(project(table_cam.plane_to_image(0.0), np.array([[x, y]])), camera, K1)[0]
    obb = np.array([[*centre, 60.0, 20.0, (psi - table_cam.yaw) % (2 * np.pi)]])
    got = calib.robot_poses(obb, (R_he, t_he))[0]
    truth = R_bc @ ((R_true @ [x, y, 0.0] + t_true) / 1000.0) + t_bc
    assert np.abs(got[:3] - truth).max() < 0.0005
    d = R_bc @ R_true @ [np.cos(psi), np.sin(psi), 0.0]
    assert abs((got[3] - np.degrees(np.arctan2(d[1], d[0])) + 180) % 360 - 180) < 0.3
    calib.save(tmp_path / "c.yaml")
    again = Calibration.load(tmp_path / "c.yaml")
    assert np.allclose(again.camera_from_table[0], R) and np.allclose(again.camera_from_table[1], t)


def test_a_camera_on_the_hand_and_bad_handeye_files_are_refused(tmp_path):
    from loop_core.cell.calibration import read_handeye

    with pytest.raises(CalibrationError, match="eye_on_hand is true"):
        read_handeye(_handeye_yaml(tmp_path / "hand.yaml", np.eye(3), [0, 0, 0], on_hand=True))
    (tmp_path / "q.yaml").write_text("transformation: {qw: 2, qx: 0, qy: 0, qz: 0, x: 0, y: 0, z: 0}\n")
    with pytest.raises(CalibrationError, match="norm 2.0000, not 1"):
        read_handeye(tmp_path / "q.yaml")
    (tmp_path / "k.yaml").write_text("transformation: {qw: 1}\n")
    with pytest.raises(CalibrationError, match="not an easy_handeye calibration"):
        read_handeye(tmp_path / "k.yaml")
    with pytest.raises(CalibrationError, match="no such file"):
        read_handeye(tmp_path / "none.yaml")
