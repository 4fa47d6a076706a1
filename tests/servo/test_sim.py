"""The eye-in-hand cell, the oracle and the grasp check (loop_core.servo.sim/oracle/grasp)."""

from __future__ import annotations

import numpy as np
import pytest

from loop_core.geometry import angle_difference
from loop_core.servo.control import rotational_error
from loop_core.servo.grasp import Gripper, judge_grasp
from loop_core.servo.oracle import OracleDetector, OracleNoise
from loop_core.servo.sim import (EyeInHand, Pose, camera_to_table_velocity, image_to_table,
                                 obb_to_table, table_to_image)
from loop_core.synth.camera import Camera
from loop_core.synth.parts import PARTS, part_index
from loop_core.synth.render import Layout

CAM = Camera.nominal(320, 240)  # 300 px focal at 480 mm: 0.625 px/mm


@pytest.fixture(scope="module")
def sim():
    layout = Layout([part_index("glue"), part_index("box_brown")],
                    [[0.0, 0.0, 0.4], [150.0, 60.0, 2.0]])
    return EyeInHand(layout, CAM, Pose(10.0, -5.0, 0.0), background="black", shadow=0.0)


def test_pixel_table_conversion_uses_height_and_focal():
    cam = CAM.with_pose(x_mm=20.0, y_mm=-10.0, yaw=0.0)
    np.testing.assert_allclose(image_to_table(cam, [160.0, 120.0]), [20.0, -10.0], atol=1e-9)
    # 10 px right of the centre is 10 / (300 / 480) = 16 mm along the camera's x axis.
    np.testing.assert_allclose(image_to_table(cam, [170.0, 120.0]), [36.0, -10.0], atol=1e-9)
    turned = cam.with_pose(yaw=np.pi / 2)  # the camera's x axis is the table's y axis now
    np.testing.assert_allclose(image_to_table(turned, [170.0, 120.0]), [20.0, 6.0], atol=1e-9)
    pts = np.array([[0.0, 0.0], [319.0, 17.5], [44.0, 239.0]])
    np.testing.assert_allclose(table_to_image(turned, image_to_table(turned, pts)), pts, atol=1e-9)
    np.testing.assert_allclose(camera_to_table_velocity([1.0, 0.0], np.pi / 2), [0.0, 1.0], atol=1e-12)


def test_ground_truth_maps_back_to_the_layout(sim):
    for pose in (Pose(10.0, -5.0, 0.0), Pose(60.0, 30.0, 2.5), Pose(-20.0, 10.0, 5.9)):
        sim.reset(pose)
        _, obb, vis = sim.view()
        back = obb_to_table(sim.camera, obb)
        np.testing.assert_allclose(back[:, :2], sim.layout.poses[:, :2], atol=1e-6)
        assert np.all(angle_difference(back[:, 2], sim.layout.poses[:, 2]) < 1e-9)
        # image heading = table heading - yaw
        assert angle_difference(obb[0, 4], 0.4 - pose.yaw) < 1e-9


def test_moving_by_the_translation_error_centres_the_target(sim):
    sim.reset(Pose(30.0, -20.0, 1.0))
    _, obb, _ = sim.view()
    e = obb[0, :2] - sim.centre
    assert np.hypot(*e) > 10
    sim.move(e / sim.px_per_mm, 0.0)
    _, obb, _ = sim.view()
    np.testing.assert_allclose(obb[0, :2], sim.centre, atol=1e-6)


def test_positive_omega_reduces_the_heading_and_the_error(sim):
    sim.reset(Pose(0.0, 0.0, 0.4 - 0.3))  # glue seen at image heading 0.3
    _, obb, _ = sim.view()
    assert obb[0, 4] == pytest.approx(0.3)
    e0 = rotational_error(obb[0, 4])
    sim.move([0.0, 0.0], +0.1)
    _, obb, _ = sim.view()
    assert obb[0, 4] == pytest.approx(0.2)
    assert 0 < rotational_error(obb[0, 4]) < e0


def test_view_renders_the_scene(sim):
    sim.reset(Pose(0.0, 0.0, 0.0))
    image, obb, vis = sim.view()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert vis[0] == pytest.approx(1.0)
    x, y = np.round(obb[0, :2]).astype(int)
    assert image[y - 3:y + 3, x - 3:x + 3].mean() > image[5:15, 5:15].mean() + 10  # a part, not the table


def test_realism_lights_the_parts_and_keeps_the_ground_truth():
    """With the generator's lamp and lens (no relief: the top face stays on the table) the views
    are the flat scene's, shaded: the part's pixels differ, the corners darken, and the ground
    truth is the flat scene's, whatever the camera's yaw."""
    from loop_core.synth.realism import RealismConfig

    layout = Layout([part_index("box_yellow")], [[0.0, 0.0, 0.0]])
    rz = RealismConfig(lighting=1.0, vignetting=0.3)
    flat = EyeInHand(layout, CAM, background="homogeneous", shadow=0.0)
    lit = EyeInHand(layout, CAM, background="homogeneous", shadow=0.0, realism=rz)
    for yaw in (0.0, 2.0):
        flat.reset(Pose(0.0, 0.0, yaw))
        lit.reset(Pose(0.0, 0.0, yaw))
        (fi, fo, fv), (li, lo, lv) = flat.view(), lit.view()
        np.testing.assert_allclose(lo, fo, atol=1e-9)
        np.testing.assert_allclose(lv, fv, atol=1e-9)
        part = np.abs(li[105:135, 145:175].astype(float) - fi[105:135, 145:175]).mean()
        assert part > 2.0  # shaded by the lamp
        assert li[:8, :8].mean() < 0.85 * fi[:8, :8].mean()  # vignetting


def test_relief_raises_the_top_face_and_stays_in_the_canvas_scale():
    from loop_core.synth.realism import RealismConfig

    layout = Layout([part_index("glue")], [[0.0, 0.0, 0.3]])
    flat = EyeInHand(layout, CAM, background="black", shadow=0.0)
    raised = EyeInHand(layout, CAM, background="black", shadow=0.0,
                       realism=RealismConfig(relief=1.0))
    assert raised.table.r >= CAM.scale(8.0) - 1e-9  # the canvas is fine enough for the top face
    a, b = flat.view()[1][0], raised.view()[1][0]
    assert b[2] > a[2] and b[3] > a[3]  # nearer the camera: larger
    np.testing.assert_allclose(b[[0, 1, 4]], a[[0, 1, 4]], atol=1e-6)


def test_tilted_camera_is_refused():
    with pytest.raises(ValueError, match="parallel"):
        EyeInHand(Layout([0], [[0, 0, 0]]), CAM.with_pose(tilt=(0.1, 0.0)))


def _truth(n=3):
    obb = np.array([[100.0, 80.0, 50, 20, 0.3], [200.0, 150.0, 60, 40, 1.0],
                    [50.0, 200.0, 40, 20, 5.0]])[:n]
    parts = np.array([part_index("glue"), part_index("box_brown"), part_index("clip")])[:n]
    return obb, parts, np.array([1.0, 0.9, 0.3])[:n]


def test_oracle_without_noise_is_the_ground_truth_of_visible_parts():
    det = OracleDetector(OracleNoise(position_px=0, angle_deg=0), np.random.default_rng(0))
    obb, parts, vis = _truth()
    out = det(None, (obb, parts, vis))
    np.testing.assert_allclose(out["obb"], obb[:2])  # the clip is 30% visible: not detected
    np.testing.assert_array_equal(out["cls"], parts[:2])
    assert np.all(out["score"] <= vis[:2]) and np.all(out["score"] >= 0.6 * vis[:2])


def test_oracle_flips_only_the_declared_parts_and_misses():
    obb, parts, vis = _truth(2)
    det = OracleDetector(OracleNoise(position_px=0, angle_deg=0, flip_prob=0.5,
                                     flip_parts=("box_brown",)), np.random.default_rng(1))
    flips = []
    for _ in range(200):
        out = det(None, (obb, parts, vis))
        assert out["obb"][0, 4] == pytest.approx(0.3)
        flips.append(angle_difference(out["obb"][1, 4], 1.0) > 3.0)
    assert 0.35 < np.mean(flips) < 0.65
    gone = OracleDetector(OracleNoise(miss_prob=1.0), np.random.default_rng(0))(None, (obb, parts, vis))
    assert len(gone["obb"]) == 0 and gone["obb"].shape == (0, 5)
    noisy = OracleDetector(OracleNoise(position_px=2.0, angle_deg=2.0), np.random.default_rng(0))
    d = np.array([noisy(None, (obb, parts, vis))["obb"][0] - obb[0] for _ in range(400)])
    assert 1.6 < d[:, 0].std() < 2.4 and 1.6 < np.degrees(d[:, 4]).std() < 2.4


def test_oracle_rejects_bad_settings():
    with pytest.raises(ValueError, match="flip_prob"):
        OracleNoise(flip_prob=1.5)
    with pytest.raises(ValueError, match="unknown parts"):
        OracleNoise(flip_parts=("no_such_part",))


def test_grasp_success_modulo_pi_and_the_right_heading():
    part = part_index("box_brown")
    truth = (10.0, 20.0, 1.0)
    ok = judge_grasp((11.0, 21.0, 1.05), truth, part)
    assert ok.grasped and ok.right_heading and ok.centre_error_mm == pytest.approx(np.sqrt(2))
    flipped = judge_grasp((10.0, 20.0, 1.0 + np.pi), truth, part)
    assert flipped.grasped and not flipped.right_heading
    assert flipped.heading_error_deg == pytest.approx(0.0, abs=1e-9)
    assert flipped.heading_error_full_deg == pytest.approx(180.0)
    assert not judge_grasp((10.0, 20.0, 1.0 + np.radians(15)), truth, part).grasped
    assert not judge_grasp((19.0, 20.0, 1.0), truth, part).grasped
    assert not judge_grasp((10.0, 20.0, 1.0), truth, part, Gripper(max_opening_mm=PARTS[part].h_mm - 1)).grasped
