"""Servo runs with the noisy oracle (loop_core.servo.episode/run/report/detectors)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loop_core.servo.detectors import PredictorDetector
from loop_core.servo.episode import ServoConfig, run_episode, select_target
from loop_core.servo.oracle import OracleDetector, OracleNoise
from loop_core.servo.report import image_strip, markdown_table, write_outputs
from loop_core.servo.run import CellConfig, run_cell, scene_indices, start_pose, summarize
from loop_core.servo.sim import EyeInHand, Pose, image_to_table
from loop_core.synth.camera import Camera
from loop_core.synth.parts import part_index
from loop_core.synth.render import Layout

CAM = Camera.nominal(320, 240)
GLUE, BOX, CLIP = part_index("glue"), part_index("box_brown"), part_index("clip")
NOISE = OracleNoise(position_px=1.0, angle_deg=1.0, miss_prob=0.05)
FLIPPY = OracleNoise(position_px=1.0, angle_deg=1.0, flip_prob=0.4)
HEADINGS = np.arange(8) * np.pi / 4 + 0.1  # 8 start headings (0.1 off the grid: not exactly 180)


@pytest.fixture(scope="module")
def sim():
    layout = Layout([GLUE, BOX, CLIP], [[-60.0, -30.0, 0.7], [70.0, 40.0, 2.2], [80.0, -70.0, 4.0]])
    return EyeInHand(layout, CAM, background="black", shadow=0.0)


def _start(sim, k, heading, offset=(25.0, -15.0)):
    """A camera pose that sees part ``k`` at image heading ``heading``, off-centre by ``offset``
    mm in table axes."""
    x, y, psi = sim.layout.poses[k]
    return Pose(x + offset[0], y + offset[1], float(np.mod(psi - heading, 2 * np.pi)))


def _run(sim, k, heading, law, noise, seed):
    sim.reset(_start(sim, k, heading))
    det = OracleDetector(noise, np.random.default_rng(seed))
    return run_episode(sim, det, ServoConfig.paper(law=law), int(sim.layout.parts[k]), k)


@pytest.mark.parametrize("heading", HEADINGS, ids=[f"{np.degrees(h):.0f}deg" for h in HEADINGS])
def test_plain_law_converges_from_any_start_heading(sim, heading):
    ep = _run(sim, 0, heading, "plain", NOISE, seed=int(10 * heading))
    assert ep.converged and ep.success and ep.right_heading, ep.summary()
    assert ep.steps <= ServoConfig.paper().max_steps
    assert ep.trace["true_heading_deg"][-1] < 6.0 and ep.trace["true_e_t_px"][-1] < 6.0
    assert ep.grasp.centre_error_mm < 4.0


def test_plain_law_fails_on_a_flipping_symmetric_part_where_the_symmetric_law_succeeds(sim):
    plain = [_run(sim, 1, h, "plain", FLIPPY, seed=i) for i, h in enumerate(HEADINGS)]
    sym = [_run(sim, 1, h, "symmetric", FLIPPY, seed=i) for i, h in enumerate(HEADINGS)]
    assert all(e.success for e in sym)
    assert all(e.symmetric for e in sym) and not any(e.symmetric for e in plain)
    assert np.mean([e.success for e in plain]) <= 0.25
    # it oscillates: the true heading error keeps swinging by large amounts until the budget ends
    failed = [e for e in plain if not e.converged]
    assert failed and all(e.steps == ServoConfig.paper().max_steps for e in failed)
    swings = np.abs(np.diff(failed[0].trace["true_heading_deg"]))
    assert np.sum(swings > 60) >= 5
    # without flips the plain law does fine on the same part: the flips are the cause
    assert all(_run(sim, 1, h, "plain", NOISE, seed=i).success for i, h in enumerate(HEADINGS[:4]))


def test_symmetric_law_leaves_other_parts_on_the_plain_law(sim):
    a = _run(sim, 0, 2.0, "plain", NOISE, seed=3)
    b = _run(sim, 0, 2.0, "symmetric", NOISE, seed=3)
    assert not b.symmetric and a.steps == b.steps
    np.testing.assert_array_equal(a.trace["pose"], b.trace["pose"])


def test_most_confident_target_and_tracking_gate():
    cam = CAM.with_pose(x_mm=0.0, y_mm=0.0, yaw=0.0)
    det = {"obb": np.array([[100.0, 100, 40, 20, 0], [200.0, 120, 40, 20, 0], [160.0, 60, 40, 20, 0]]),
           "cls": np.array([GLUE, BOX, GLUE]), "score": np.array([0.5, 0.9, 0.7])}
    assert select_target(det, cam, None, None, 40.0) == 1
    assert select_target(det, cam, GLUE, None, 40.0) == 2
    near0 = image_to_table(cam, [102.0, 98.0])
    assert select_target(det, cam, GLUE, near0, 40.0) == 0
    assert select_target(det, cam, GLUE, near0 + 100.0, 40.0) is None
    assert select_target(det, cam, CLIP, None, 40.0) is None


def test_a_new_target_needs_acquire_score_a_tracked_one_track_score():
    cam = CAM.with_pose(x_mm=0.0, y_mm=0.0, yaw=0.0)
    det = {"obb": np.array([[100.0, 100, 40, 20, 0], [160.0, 60, 40, 20, 0]]),
           "cls": np.array([GLUE, GLUE]), "score": np.array([0.05, 0.08])}
    assert select_target(det, cam, GLUE, None, 40.0, acquire_score=0.1) is None
    assert select_target(det, cam, GLUE, None, 40.0, acquire_score=0.07) == 1
    near0 = image_to_table(cam, [102.0, 98.0])
    assert select_target(det, cam, GLUE, near0, 40.0, acquire_score=0.1, track_score=0.03) == 0
    assert select_target(det, cam, GLUE, near0, 40.0, acquire_score=0.1, track_score=0.06) is None
    assert ServoConfig.paper(acquire_score=0.1, track_score=0.03).score_floor == 0.03
    with pytest.raises(ValueError, match="track_score"):
        ServoConfig.paper(track_score=1.5)


def test_a_weak_first_pick_needs_a_good_template_fit():
    """servo.confirm_below / confirm_ncc: before the first pick, a detection scoring under
    ``confirm_below`` counts only when its pose-stage fit correlates at least ``confirm_ncc``
    (the servo's wrong-part picks: score 0.05-0.12, correlation 0.36-0.39); a confident one, a
    tracked target's, and one without a fit (``nan``, a baseline's) are not held to it."""
    cam = CAM.with_pose(x_mm=0.0, y_mm=0.0, yaw=0.0)
    det = {"obb": np.array([[100.0, 100, 40, 20, 0], [160.0, 60, 40, 20, 0]]),
           "cls": np.array([GLUE, GLUE]), "score": np.array([0.08, 0.12]),
           "pose_ncc": np.array([0.6, 0.38])}
    gate = dict(acquire_score=0.05, confirm_below=0.2, confirm_ncc=0.42)
    assert select_target(det, cam, GLUE, None, 40.0, acquire_score=0.05) == 1  # no gate
    assert select_target(det, cam, GLUE, None, 40.0, **gate) == 0  # the weaker, but a good fit
    assert select_target({**det, "pose_ncc": np.array([0.3, 0.38])}, cam, GLUE, None, 40.0,
                         **gate) is None
    assert select_target({**det, "score": np.array([0.08, 0.25])}, cam, GLUE, None, 40.0,
                         **gate) == 1  # confident: the fit is not asked
    assert select_target({**det, "pose_ncc": np.array([0.3, np.nan])}, cam, GLUE, None, 40.0,
                         **gate) == 1  # no fit ran: no evidence against it
    no_fits = {k: v for k, v in det.items() if k != "pose_ncc"}
    assert select_target(no_fits, cam, GLUE, None, 40.0, **gate) == 1
    tracked = image_to_table(cam, [162.0, 58.0])
    assert select_target({**det, "pose_ncc": np.array([0.3, 0.3])}, cam, GLUE, tracked, 40.0,
                         track_score=0.03, confirm_below=0.2, confirm_ncc=0.42) == 1
    with pytest.raises(ValueError, match="confirm_ncc"):
        ServoConfig.paper(confirm_ncc=1.5)


def test_weak_views_of_a_tracked_target_are_not_misses(sim):
    """A detector whose score drops under the acquire threshold once the camera is close (as a
    LOOP model's does in some views): with one threshold the run is lost, with a lower track
    threshold it converges."""
    oracle = OracleDetector(OracleNoise(position_px=0.5, angle_deg=0.5), np.random.default_rng(0))

    def fading(image, truth):
        det = oracle(image, truth)
        h, w = image.shape[:2]
        off = np.hypot(det["obb"][:, 0] - w / 2, det["obb"][:, 1] - h / 2)
        det["score"] = np.where(off < 10.0, 0.05, det["score"])  # the start is 18 px off
        return det

    eps = {}
    for track in (0.1, 0.03):
        sim.reset(_start(sim, 0, 0.3))
        cfg = ServoConfig.paper(acquire_score=0.1, track_score=track, max_steps=30)
        eps[track] = run_episode(sim, fading, cfg, GLUE, 0)
    assert not eps[0.1].converged and eps[0.1].misses > 10
    assert eps[0.03].success and eps[0.03].misses == 0


def test_grey_view_is_the_luma_in_three_channels():
    from loop_core.servo.episode import grey_view

    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[0, 0] = (255, 0, 0)  # pure blue
    bgr[1, 2] = (0, 0, 255)  # pure red
    grey = grey_view(bgr)
    assert grey.shape == bgr.shape and grey.dtype == np.uint8
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
    assert grey[0, 0, 0] == 29 and grey[1, 2, 0] == 76 and grey[0, 1, 0] == 0  # 0.114, 0.299


def test_a_view_missed_in_colour_is_looked_at_again_in_grey(sim):
    """servo.grey_retry: a detector that has the part only in grey views (as the demo model a
    tinted metal part on a coloured table) never finds it in colour; with the retry the run
    converges on the grey looks (source 4). A detector that reads the truth is asked once."""
    oracle = OracleDetector(OracleNoise(position_px=0.5, angle_deg=0.5), np.random.default_rng(0))
    calls = []

    def colour_blind(image, truth):
        calls.append(1)
        det = oracle(image, truth)
        grey = bool((image[..., 0] == image[..., 1]).all() and (image[..., 1] == image[..., 2]).all())
        return det if grey else {k: v[:0] for k, v in det.items()}

    eps = {}
    for retry in (False, True):
        sim.reset(_start(sim, 0, 0.3))
        eps[retry] = run_episode(sim, colour_blind, ServoConfig.paper(max_steps=20, grey_retry=retry),
                                 GLUE, 0)
    assert not eps[False].converged and eps[False].misses == 21
    assert eps[True].success and eps[True].misses == 0
    assert set(eps[True].trace["source"]) == {4.0} and np.isfinite(eps[True].trace["score"]).all()

    class CountedOracle(OracleDetector):
        def __call__(self, image, truth):
            calls.append(1)
            return super().__call__(image, truth)

    calls.clear()
    sim.reset(_start(sim, 0, 0.3))
    noisy = OracleNoise(position_px=1.0, angle_deg=1.0, miss_prob=0.3)
    ep = run_episode(sim, CountedOracle(noisy, np.random.default_rng(1)),
                     ServoConfig.paper(max_steps=20, grey_retry=True), GLUE, 0)
    assert ep.misses > 0 and len(calls) == len(ep.trace["source"])  # a miss is not asked twice
    assert 4.0 not in set(ep.trace["source"])


def test_search_turns_the_camera_until_the_target_is_found(sim):
    """A detector that sees the part only at some image headings (as a model that misses a part
    in some views): holding still never finds it, the yaw search does, then converges."""
    oracle = OracleDetector(OracleNoise(position_px=0.5, angle_deg=0.5), np.random.default_rng(0))

    def picky(image, truth):
        det = oracle(image, truth)
        ok = np.cos(det["obb"][:, 4] - 2.5) > 0.8  # only near image heading 2.5 rad
        return {k: v[ok] for k, v in det.items()}

    eps = {}
    for search in (0.0, 30.0):
        sim.reset(_start(sim, 0, 0.3))
        cfg = ServoConfig.paper(search_deg=search, max_steps=40)
        eps[search] = run_episode(sim, picky, cfg, GLUE, 0)
    assert not eps[0.0].converged and eps[0.0].misses == 41
    assert eps[30.0].misses >= 1 and eps[30.0].trace["pose"][1, 2] != eps[30.0].trace["pose"][0, 2]
    # found after turning (not in the first view), and the search stops once it is found:
    # the views before the find are one yaw step apart
    seen = ~np.isnan(eps[30.0].trace["e_t_px"])
    first = int(np.argmax(seen))
    assert seen.any() and first >= 1
    yaws = eps[30.0].trace["pose"][: first + 1, 2]
    np.testing.assert_allclose(np.mod(np.diff(yaws), 2 * np.pi), np.radians(30.0), atol=1e-9)


def test_unknown_target_picks_the_most_confident_part_and_grasps_it(sim):
    sim.reset(_start(sim, 2, 0.5, offset=(0.0, 0.0)))
    det = OracleDetector(OracleNoise(position_px=0.5, angle_deg=0.5), np.random.default_rng(0))
    ep = run_episode(sim, det, ServoConfig.paper(), target_class=None)
    assert ep.part is not None and ep.success


def test_step_budget_and_bad_config(sim):
    sim.reset(_start(sim, 0, 2.5))
    ep = run_episode(sim, OracleDetector(NOISE), ServoConfig.paper(max_steps=3), GLUE, 0)
    assert not ep.converged and not ep.success and ep.steps == 3 and ep.grasp is None
    with pytest.raises(ValueError, match="law"):
        ServoConfig.paper(law="nope")
    with pytest.raises(ValueError, match="unknown parts"):
        ServoConfig.paper(symmetric_parts=("nope",))
    with pytest.raises(ValueError, match="unknown parts"):
        ServoConfig.paper(symmetric_parts="nope")


def test_symmetric_law_for_all_parts(sim):
    """``symmetric_parts="all"``: every part gets the symmetric law under law=symmetric (the
    glue too), and it settles at either end of the part."""
    from loop_core.synth.parts import PART_NAMES

    cfg = ServoConfig.paper(law="symmetric", symmetric_parts="all")
    assert cfg.symmetric_parts == PART_NAMES
    sim.reset(_start(sim, 0, 2.9))  # the glue seen nearly upside down
    ep = run_episode(sim, OracleDetector(NOISE), cfg, GLUE, 0)
    assert ep.symmetric and ep.success
    # the camera settled at the part's far end (image heading near pi, no half turn made), and
    # the grasp pose still has the part's full heading (the estimate is the detection's)
    last = ep.trace["theta_obs"][np.isfinite(ep.trace["theta_obs"])][-1]
    assert abs(last - np.pi) < np.radians(5.0) and ep.right_heading
    sim.reset(_start(sim, 0, 2.9))
    default = run_episode(sim, OracleDetector(NOISE), ServoConfig.paper(law="symmetric"), GLUE, 0)
    assert not default.symmetric  # the default list has the two symmetric-looking parts only


def test_start_pose_sees_the_target_near_the_centre():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = start_pose(rng, (30.0, -40.0), CAM, 0.5)
        cam = CAM.with_pose(x_mm=pose.x_mm, y_mm=pose.y_mm, yaw=pose.yaw)
        from loop_core.servo.sim import table_to_image

        u = table_to_image(cam, [30.0, -40.0]) - [160.0, 120.0]
        assert abs(u[0]) <= 80.0 + 1e-9 and abs(u[1]) <= 60.0 + 1e-9


def test_a_runs_start_is_one_place_for_the_cell_and_its_probes():
    """``run_start`` and ``scene_simulator`` are what ``run_cell`` and the benchmarks' probes
    start from: the same scene, target and start pose for the same (seed, scene, part); a probe
    changes one simulator argument; a target that is not on the table is named with the parts."""
    from loop_core.servo.run import run_start, scene_simulator, sensor_rng
    from loop_core.synth.parts import part_index

    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown"), region_mm=(300.0, 220.0),
                      backgrounds=("black",), noise_sigma=1.0)
    sim, family, bseed = scene_simulator(0, 3, cell)
    again, _, _ = scene_simulator(0, 3, cell)
    k, start = run_start(0, 3, sim.layout, "box_brown", cell)
    assert sim.layout.parts[k] == part_index("box_brown") and run_start(0, 3, again.layout, "box_brown", cell)[1] == start
    sim.reset(start, sensor_rng(0, 3, "box_brown"))
    again.reset(start, sensor_rng(0, 3, "box_brown"))
    assert np.array_equal(sim.view()[0], again.view()[0])
    homogeneous, _, _ = scene_simulator(0, 3, cell, background="homogeneous")
    homogeneous.reset(start, sensor_rng(0, 3, "box_brown"))
    assert family == "black" and not np.array_equal(homogeneous.view()[0], again.view()[0])
    with pytest.raises(ValueError, match="clip is not among the cell's parts.*glue"):
        run_start(0, 3, sim.layout, "clip", cell)


def test_run_cell_summary_and_outputs(tmp_path):
    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown", "clip"),
                      targets=("glue", "box_brown"), region_mm=(300.0, 220.0),
                      backgrounds=("black",), noise_sigma=1.0)
    result = run_cell(lambda rng: OracleDetector(FLIPPY, rng), cell,
                      ServoConfig.paper(max_steps=25), scenes=2, seed=1, strip=(0, "box_brown"),
                      progress=False)
    assert [len(v) for v in result.episodes.values()] == [4, 4]
    summary = summarize(result, ServoConfig.paper().symmetric_parts)
    assert set(summary) == {"plain", "symmetric"}
    assert summary["symmetric"]["parts"]["box_brown"]["symmetric_law"]
    assert summary["symmetric"]["parts"]["box_brown"]["success"] == 1.0
    assert summary["plain"]["parts"]["glue"] == {**summary["symmetric"]["parts"]["glue"]}
    over = summary["plain"]["overall"]
    assert over["success"] == pytest.approx(np.mean([p["success"] for p in summary["plain"]["parts"].values()]))
    table = markdown_table(summary)
    assert "| box_brown |" in table and "(sym)" in table and "**overall**" in table
    write_outputs(tmp_path, result, summary, {"scenes": 2}, ["box_brown"])
    data = json.loads((tmp_path / "servo.json").read_text())
    assert len(data["runs"]["plain"]) == 4 and data["runs"]["plain"][3]["scene"] == 1
    for name in ("servo.md", "errors_box_brown.png", "strip.png"):
        assert (tmp_path / name).stat().st_size > 100
    fails = data["failures"]["symmetric"]
    assert sum(fails["overall"].values()) == 4
    assert fails["box_brown"]["grasped"] == 2  # the flipping oracle grasps it with the sym law
    assert "| symmetric | 4 |" in (tmp_path / "servo.md").read_text()
    strip = image_strip(result.strip, tmp_path / "s.png", count=3, height=90)
    assert strip.shape[0] == 90 and strip.shape[1] > 3 * 100


def test_predictor_detector_maps_classes_by_name():
    def predictor(images):
        return [{"obb": np.array([[10.0, 10, 5, 3, 0], [20.0, 20, 5, 3, 0], [30.0, 30, 5, 3, 0]]),
                 "cls": np.array([0, 1, 2]), "score": np.array([0.9, 0.8, 0.1])} for _ in images]

    det = PredictorDetector(predictor, ["box_brown", "not_a_part", "glue"], score_threshold=0.3)
    out = det(np.zeros((4, 4, 3), np.uint8))
    np.testing.assert_array_equal(out["cls"], [BOX])
    np.testing.assert_allclose(out["obb"][0, :2], [10.0, 10.0])
    assert "pose_ncc" not in out
    with pytest.raises(ValueError, match="share no name"):
        PredictorDetector(predictor, ["a", "b"])

    def fitted(images):  # a LOOP model's predictions carry their template fits' correlations
        return [{**p, "pose_ncc": np.array([0.7, 0.5, 0.4])} for p in predictor(images)]

    out = PredictorDetector(fitted, ["box_brown", "not_a_part", "glue"], 0.05)(np.zeros((4, 4, 3)))
    np.testing.assert_array_equal(out["pose_ncc"], [0.7, 0.4])


def test_run_cell_on_chosen_scenes_repeats_those_scenes_run_for_run(tmp_path):
    """``scenes=[1]`` is scene 1 of a two-scene cell, run for run, and the report keeps its
    number (re-running the scenes of earlier failures alone)."""
    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown"), region_mm=(300.0, 220.0),
                      backgrounds=("black", "homogeneous"), noise_sigma=1.0)
    servo = ServoConfig.paper(max_steps=12)
    both = run_cell(lambda rng: OracleDetector(NOISE, rng), cell, servo, ("symmetric",), scenes=2,
                    seed=3, progress=False)
    alone = run_cell(lambda rng: OracleDetector(NOISE, rng), cell, servo, ("symmetric",),
                     scenes=[1, 1], seed=3, progress=False)
    assert [s["scene"] for s in alone.scenes] == [1]
    assert alone.scenes[0] == both.scenes[1]
    for a, b in zip(alone.episodes["symmetric"], both.episodes["symmetric"][2:]):
        assert (a.part, a.steps, a.success, a.misses) == (b.part, b.steps, b.success, b.misses)
        np.testing.assert_allclose(a.trace["pose"], b.trace["pose"])
    write_outputs(tmp_path, alone, summarize(alone), {"scenes": [1]}, [])
    data = json.loads((tmp_path / "servo.json").read_text())
    assert {r["scene"] for r in data["runs"]["symmetric"]} == {1}
    assert "(scenes [1] per part)" in (tmp_path / "servo.md").read_text()
    with pytest.raises(ValueError, match="start at 0"):
        scene_indices([2, -1])
    assert scene_indices(3) == [0, 1, 2]


def test_run_cell_simulates_a_non_symmetric_part_once_for_both_laws():
    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown"), region_mm=(300.0, 220.0),
                      backgrounds=("black",), noise_sigma=1.0)
    calls = []

    def make(rng):
        calls.append(1)
        return OracleDetector(NOISE, rng)

    result = run_cell(make, cell, ServoConfig.paper(max_steps=15), scenes=1, seed=2, progress=False)
    assert len(calls) == 3  # glue once, box_brown (symmetric) once per law
    plain, sym = (result.episodes[k] for k in ("plain", "symmetric"))
    assert sym[0].law == "symmetric" and not sym[0].symmetric
    assert sym[0].steps == plain[0].steps and sym[0].success == plain[0].success
    assert sym[1].symmetric and not plain[1].symmetric
    # that the symmetric law leaves glue's run unchanged is
    # test_symmetric_law_leaves_other_parts_on_the_plain_law


def _glue_refiner(sim):
    """The pose stage of a model that knows the glue only: its template learnt from 12 views of
    the simulated cell (the labels of a propagated video: exact here), other parts without one."""
    from loop_core.pose.stage import PoseConfig, PoseRefiner
    from loop_core.pose.templates import TemplateConfig, crop_around, gray, learn_part_template
    from loop_core.synth.parts import PART_NAMES

    rng = np.random.default_rng(3)
    x, y, psi = sim.layout.poses[0]
    crops = []
    for _ in range(12):
        sim.reset(Pose(x + rng.uniform(-30, 30), y + rng.uniform(-20, 20), rng.uniform(0, 2 * np.pi)))
        image, gt, _ = sim.view()
        crops.append(crop_around(gray(image), gt[0]))
    template, _ = learn_part_template(crops, TemplateConfig())
    templates = [template if name == "glue" else None for name in PART_NAMES]
    return PoseRefiner(templates, [1] * len(PART_NAMES), PoseConfig(min_score=0.0))


def _shy_glue_detector(sim, refiner=None):
    """A LOOP-like detector (PredictorDetector over the oracle) that never detects the glue
    within 12 px of the image centre, as a model that misses a part in the views it meets once
    the camera is close; ``refiner`` gives it ``verify``."""
    from loop_core.synth.parts import PART_NAMES

    oracle = OracleDetector(OracleNoise(position_px=0.5, angle_deg=0.5), np.random.default_rng(0))

    def predictor(images):
        h, w = images[0].shape[:2]
        layout = sim.layout
        det = oracle(images[0], (sim.table.render(sim.camera)[1], layout.parts,
                                 np.ones(len(layout))))
        off = np.hypot(det["obb"][:, 0] - w / 2, det["obb"][:, 1] - h / 2)
        keep = ~((det["cls"] == GLUE) & (off < 12.0))
        return [{k: v[keep] for k, v in det.items()}]

    return PredictorDetector(predictor, list(PART_NAMES), 0.1, refiner=refiner)


def test_predicted_pose_follows_the_camera(sim):
    """The track's table pose seen through a moved camera is where the renderer draws the part."""
    from loop_core.servo.episode import predicted_obb
    from loop_core.servo.sim import obb_to_table

    sim.reset(_start(sim, 0, 0.4))
    _, gt, _ = sim.view()
    track = np.r_[obb_to_table(sim.camera, gt[:1])[0], gt[0, 2:4]]
    sim.move(np.array([12.0, -7.0]), 0.9)
    _, moved, _ = sim.view()
    guess = predicted_obb(sim.camera, track)
    np.testing.assert_allclose(guess[:4], moved[0, :4], atol=1e-6)
    assert abs(np.angle(np.exp(1j * (guess[4] - moved[0, 4])))) < 1e-9


def test_verify_recovers_a_tracked_target_the_detector_misses(sim):
    """The detector loses the glue once it is near the centre: the paper's loop (hold still) and
    coasting alone stay lost; the pose stage fitted from the track's prediction finds it in the
    image, and the run converges and grasps, each recovered view within a pixel of the truth."""
    refiner = _glue_refiner(sim)
    runs = {}
    for name, verify, coast in (("hold", False, False), ("coast", False, True),
                                ("verify", True, True)):
        sim.reset(_start(sim, 0, 0.3))
        det = _shy_glue_detector(sim, refiner)
        cfg = ServoConfig.paper(max_steps=30, verify=verify, coast=coast, search_deg=30.0)
        runs[name] = run_episode(sim, det, cfg, GLUE, 0)
    hold, coast, verify = runs["hold"], runs["coast"], runs["verify"]
    assert not hold.converged and hold.verified == 0
    assert not coast.converged and coast.verified == 0
    # holding still keeps the part where the detector lost it; coasting brings it to the centre
    assert np.ptp(hold.trace["true_e_t_px"][-10:]) < 1e-6
    assert coast.trace["true_e_t_px"][-1] < hold.trace["true_e_t_px"][-1]
    assert verify.success and verify.right_heading and verify.verified >= 2, verify.summary()
    src = verify.trace["source"]
    assert set(np.unique(src)) <= {1.0, 2.0} and src[-1] == 2.0
    recovered = src == 2.0
    assert np.all(verify.trace["true_e_t_px"][recovered] - verify.trace["e_t_px"][recovered]
                  < 1.0)
    # without a pose stage `verify` is ignored (the baselines' case), not an error
    sim.reset(_start(sim, 0, 0.3))
    bare = run_episode(sim, _shy_glue_detector(sim), ServoConfig.paper(max_steps=10, verify=True),
                       GLUE, 0)
    assert not bare.converged and bare.verified == 0


def test_verify_refuses_a_pose_where_the_part_is_not(sim):
    """``verify`` is the pose stage's acceptance test: a predicted pose over empty table fails."""
    refiner = _glue_refiner(sim)
    det = _shy_glue_detector(sim, refiner)
    sim.reset(_start(sim, 0, 0.3))
    image, gt, _ = sim.view()
    near = det.verify(image, gt[0] + np.r_[3.0, -2.0, 0, 0, np.radians(6)], GLUE)
    assert near is not None and np.hypot(*(near[:2] - gt[0, :2])) < 1.0
    empty = gt[0].copy()
    empty[:2] = (20.0, 20.0)  # a corner of black table
    assert det.verify(image, empty, GLUE) is None
    assert det.verify(image, gt[0], CLIP) is None  # no template for that part


def test_verify_keeps_the_prediction_when_the_fit_falls_short_of_it():
    """A refused fit that correlates less than its start: the start (the track's prediction) is
    the better pose, confirmed when it reaches min_ncc; below min_ncc nothing is returned."""
    from types import SimpleNamespace

    from loop_core.pose.stage import Fit, PoseConfig
    from loop_core.synth.parts import PART_NAMES

    guess = np.array([100.0, 80.0, 60.0, 20.0, 0.3])

    def refiner(start_ncc):
        fit = Fit(guess + 4.0, 0.5, False, False, start_ncc)
        return SimpleNamespace(config=PoseConfig(min_ncc=0.35), fit_pose=lambda *a: fit)

    det = PredictorDetector(lambda images: [], list(PART_NAMES), refiner=refiner(0.6))
    np.testing.assert_array_equal(det.verify(np.zeros((10, 10, 3), np.uint8), guess, GLUE), guess)
    det.refiner = refiner(0.3)
    assert det.verify(np.zeros((10, 10, 3), np.uint8), guess, GLUE) is None


def _blind_glue_detector(sim, refiner):
    """A LOOP-like detector that never detects the glue anywhere (the other parts it sees), with
    the glue's template for ``verify`` and ``find``."""
    from loop_core.synth.parts import PART_NAMES

    oracle = OracleDetector(OracleNoise(position_px=0.5, angle_deg=0.5), np.random.default_rng(0))

    def predictor(images):
        layout = sim.layout
        det = oracle(images[0], (sim.table.render(sim.camera)[1], layout.parts,
                                 np.ones(len(layout))))
        keep = det["cls"] != GLUE
        return [{k: v[keep] for k, v in det.items()}]

    return PredictorDetector(predictor, list(PART_NAMES), 0.1, refiner=refiner)


def test_find_acquires_a_target_the_detector_never_sees(sim):
    """The detector never returns the glue: without ``find_after`` the run never picks it; with
    it, after ``find_after`` missed search views the template found over the whole view is the
    first pick (source 3), then the track goes on with the pose stage, and the grasp succeeds."""
    from loop_core.synth.parts import PARTS

    refiner = _glue_refiner(sim)
    sim.reset(_start(sim, 0, 1.2))
    blind = run_episode(sim, _blind_glue_detector(sim, refiner),
                        ServoConfig.paper(max_steps=12, verify=True, coast=True, search_deg=35.0),
                        GLUE, 0)
    assert not blind.converged and not blind.found
    assert np.all(blind.trace["source"] == 0)
    sim.reset(_start(sim, 0, 1.2))
    cfg = ServoConfig.paper(max_steps=30, verify=True, coast=True, search_deg=35.0, find_after=3)
    ep = run_episode(sim, _blind_glue_detector(sim, refiner), cfg, GLUE, 0)
    src = ep.trace["source"]
    assert list(src[:3]) == [0.0, 0.0, 0.0] and src[3] == 3.0  # found on the 4th view
    assert ep.found and ep.success and ep.right_heading, ep.summary()
    assert set(np.unique(src[4:])) <= {2.0}  # then tracked by the pose stage's fits
    assert ep.summary()["found"] is True
    # the find itself: within a pixel of the truth; no template, no find
    det = _blind_glue_detector(sim, refiner)
    image, gt, _ = sim.view()
    length = PARTS[GLUE].w_mm * sim.px_per_mm
    obb = det.find(image, GLUE, length, 0.6)
    assert obb is not None and np.hypot(*(obb[:2] - gt[0, :2])) < 1.0
    assert det.find(image, CLIP, length, 0.6) is None
    with pytest.raises(ValueError, match="find_after"):
        ServoConfig.paper(find_after=-2)


def test_find_records_score_the_target_above_every_wrong_place(sim):
    """bench servo_find's records: in the start views of two scenes the glue's template
    correlates far more at the glue than anywhere else; a detector that returns nothing never
    counts as having the target."""
    from bench.bench_servo import find_records
    from loop_core.synth.parts import PART_NAMES

    det = PredictorDetector(lambda images: [{"obb": np.zeros((0, 5)), "cls": np.zeros(0, int),
                                             "score": np.zeros(0)}], list(PART_NAMES), 0.1,
                            refiner=_glue_refiner(sim))
    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown", "clip"),
                      targets=("glue",), region_mm=(300.0, 220.0), backgrounds=("black",),
                      noise_sigma=1.0)
    records = find_records(det, cell, range(2))
    assert [r["scene"] for r in records] == [0, 1] and not any(r["detected"] for r in records)
    for r in records:
        assert r["at_target"] > 0.8 and r["elsewhere"] < r["at_target"] - 0.2, r


def test_confirm_records_and_figures_split_weak_candidates_by_place():
    """bench servo_confirm: the first pick's candidates of each start view, at the target or
    elsewhere, with their scores and fit correlations; the figures count the weak ones the
    fit test refuses, at the target and elsewhere."""
    from bench.bench_servo import confirm_figures, confirm_records
    from loop_core.servo.run import run_start, scene_simulator, sensor_rng

    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown", "clip"),
                      targets=("glue",), region_mm=(300.0, 220.0), backgrounds=("black",),
                      noise_sigma=1.0)
    views = []

    def two_glues(image):  # one at the glue (a good fit), a weak one 60 px off (a poor one)
        sim, _, _ = scene_simulator(0, len(views), cell)
        k, start = run_start(0, len(views), sim.layout, "glue", cell)
        sim.reset(start, sensor_rng(0, len(views), "glue"))
        g = sim.view()[1][k]
        views.append(1)
        return {"obb": np.array([g, g + [60.0, 0, 0, 0, 0]]), "cls": np.array([GLUE, GLUE]),
                "score": np.array([0.1, 0.06]), "pose_ncc": np.array([0.6, 0.3])}

    records = confirm_records(two_glues, cell, range(2))
    assert [(r["scene"], r["at_target"]) for r in records] == [(0, True), (0, False), (1, True),
                                                              (1, False)]
    fig = confirm_figures(records, 0.2, 0.42)
    assert fig["at_target.candidates"] == fig["at_target.weak"] == 2
    assert fig["at_target.refused"] == 0 and fig["elsewhere.refused"] == 2
    assert fig["elsewhere.weak_ncc_max"] == 0.3
    assert confirm_figures(records, 0.05, 0.42)["elsewhere.refused"] == 0  # not weak then


def test_miss_records_count_the_views_a_detector_has_the_target(tmp_path):
    """bench servo_miss's records: per case and variant, the views (of ``views`` turned ones)
    in which the detector has the target. A detector that fires everywhere has it in every
    view of every variant, one that returns nothing in none; ``never_detected_runs`` reads the
    never-detected runs of a servo.json."""
    import json

    from bench.bench_servo import MISS_VARIANTS, miss_records, never_detected_runs

    ys, xs = np.mgrid[0:240:8, 0:320:8]
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    everywhere = lambda image: {"obb": np.hstack([grid, np.tile([40.0, 10.0, 0.0], (len(grid), 1))]),
                                "cls": np.full(len(grid), GLUE), "score": np.full(len(grid), 0.5)}
    nothing = lambda image: {"obb": np.zeros((0, 5)), "cls": np.zeros(0, int), "score": np.zeros(0)}
    cell = CellConfig(width=320, height=240, parts=("glue", "box_brown", "clip"),
                      targets=("glue",), region_mm=(300.0, 220.0), backgrounds=("black",),
                      noise_sigma=1.0)
    for det, expected in ((everywhere, 3), (nothing, 0)):
        records = miss_records(det, cell, [(0, "glue"), (1, "glue")], views=3)
        assert [(r["scene"], r["part"]) for r in records] == [(0, "glue"), (1, "glue")]
        for r in records:
            assert {v: r[v]["views_detected"] for v in MISS_VARIANTS} == dict.fromkeys(
                MISS_VARIANTS, expected), r
    in_grey_only = lambda image: everywhere(image) if (image[..., 0] == image[..., 2]).all() \
        else nothing(image)
    for r in miss_records(in_grey_only, cell, [(0, "glue")], views=2):
        assert {v: r[v]["views_detected"] for v in MISS_VARIANTS} == {
            **dict.fromkeys(MISS_VARIANTS, 0), "grey": 2}, r
    run = {"scene": 3, "part": "clip", "success": False, "converged": False,
           "trace": {"e_t_px": [None, None], "theta_obs": [None, None]}}
    seen = {**run, "scene": 4, "trace": {"e_t_px": [None, 30.0], "theta_obs": [None, 0.2]}}
    path = tmp_path / "servo.json"
    path.write_text(json.dumps({"config": {"servo": {"tol_px": 4.0, "tol_deg": 5.0}},
                                "runs": {"symmetric": [run, seen]}}))
    assert never_detected_runs(path) == [(3, "clip")]


def _misfit_glue_detector(sim, refiner):
    """A LOOP-like detector whose glue pose is 8 degrees off in every other view, with the low
    template correlation of a fit stuck in a wrong optimum (the servo's glue in scene 7), and
    right in the others."""
    from loop_core.synth.parts import PART_NAMES

    oracle = OracleDetector(OracleNoise(position_px=0.3, angle_deg=0.3), np.random.default_rng(0))
    views = [0]

    def predictor(images):
        det = oracle(images[0], (sim.table.render(sim.camera)[1], sim.layout.parts,
                                 np.ones(len(sim.layout))))
        glue = det["cls"] == GLUE
        wrong = views[0] % 2 == 1
        views[0] += 1
        det["obb"][glue, 4] += np.radians(8.0) if wrong else 0.0
        det["pose_ncc"] = np.where(glue, 0.40 if wrong else 0.95, np.nan)
        return [det]

    return PredictorDetector(predictor, list(PART_NAMES), 0.1, refiner=refiner)


def test_a_better_fit_from_the_track_replaces_a_detection_stuck_off(sim):
    """Every other view's detection is 8 degrees off (beyond the 5-degree test): the camera
    turns back and forth and never settles. With ``track_fit`` the pose stage's fit from the
    last view's pose correlates better than those detections and replaces them: it converges."""
    refiner = _glue_refiner(sim)
    runs = {}
    for track_fit in (False, True):
        sim.reset(_start(sim, 0, 0.3))
        cfg = ServoConfig.paper(max_steps=30, verify=True, track_fit=track_fit)
        runs[track_fit] = run_episode(sim, _misfit_glue_detector(sim, refiner), cfg, GLUE, 0)
    assert not runs[False].converged and 5.0 not in runs[False].trace["source"]
    fitted = runs[True]
    assert fitted.success and fitted.right_heading, fitted.summary()
    assert 5.0 in fitted.trace["source"]
    # a detector without correlations (the baselines, the oracle) keeps its detections
    sim.reset(_start(sim, 0, 0.3))
    plain = run_episode(sim, _shy_glue_detector(sim, refiner),
                        ServoConfig.paper(max_steps=30, verify=True, track_fit=True), GLUE, 0)
    assert 5.0 not in plain.trace["source"]
