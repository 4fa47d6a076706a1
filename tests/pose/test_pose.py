"""The pose stage on synthetic views with a known pose: flipped, offset, turned by a fraction
of a bin, scaled, partly occluded, on clutter, under other lighting; and its contract (fits that
fail are reported and handled as configured, state round trip, symmetric and round parts)."""

import cv2
import numpy as np
import pytest

from loop_core.geometry import angle_difference, iou_matrix
from loop_core.pose.align import align
from loop_core.pose.stage import PoseConfig, PoseRefiner, templates_from_state
from loop_core.pose.templates import TemplateConfig, crop_around, gray, learn_part_template
from loop_core.pose.warp import obb_from_params, params_from_obb, sample

W, H = 320, 240


def part_texture(kind: str, rng) -> np.ndarray:
    """A 90x36 BGR part: ``print`` has an asymmetric printed pattern, ``plain`` is one colour
    with a darker cap at one end (its only heading cue), ``round`` a disc's bounding square."""
    if kind == "print":
        tex = np.full((36, 90, 3), (40, 150, 220), np.uint8)
        cv2.putText(tex, "LOOP7", (4, 27), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (20, 20, 20), 2)
        cv2.circle(tex, (80, 10), 5, (200, 30, 30), -1)
        return tex
    if kind == "plain":
        tex = np.full((36, 90, 3), (60, 60, 200), np.uint8)
        tex[:, 72:] = (30, 30, 110)
        return tex
    raise ValueError(kind)


def clutter(rng) -> np.ndarray:
    """A busy background: random rectangles and lines, blurred a little."""
    img = np.full((H, W, 3), 120, np.uint8)
    for _ in range(60):
        x, y = rng.integers(0, W), rng.integers(0, H)
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), c, -1)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, W)), int(rng.integers(0, H))), c, 2)
    return cv2.GaussianBlur(img, (3, 3), 0)


def render(tex, obb, rng, background=None, gain=1.0, occlude=0.0):
    """``tex`` pasted at ``obb`` (the LOOP convention; texture x along the heading) on a
    background, times ``gain``, with an optional occluding grey square over ``occlude`` of it."""
    bg = clutter(rng) if background is None else background.copy()
    cx, cy, w, h, th = obb
    h0, w0 = tex.shape[:2]
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    A = R @ np.diag([w / w0, h / h0])
    t = np.array([cx, cy]) - A @ np.array([w0 / 2.0, h0 / 2.0])
    M = np.hstack([A, (A @ np.array([0.5, 0.5]) + t - 0.5)[:, None]])  # index -> index
    warped = cv2.warpAffine(tex, M, (W, H), flags=cv2.INTER_LINEAR)
    mask = cv2.warpAffine(np.ones((h0 * 4, w0 * 4), np.float32),
                          np.hstack([A / 4, (A @ np.array([0.125, 0.125]) + t - 0.5)[:, None]]),
                          (W, H), flags=cv2.INTER_LINEAR)[..., None]
    img = bg * (1 - mask) + np.clip(warped.astype(np.float32) * gain, 0, 255) * mask
    if occlude > 0:
        side = int(np.sqrt(occlude * w * h))
        x0, y0 = int(cx - side * 0.2), int(cy - side * 0.5)
        img[max(0, y0):y0 + side, max(0, x0):x0 + side] = 90
    noise = rng.normal(0, 2.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def random_obb(rng, scale=1.0):
    return np.array([rng.uniform(110, 210), rng.uniform(90, 150), 90.0 * scale, 36.0 * scale,
                     rng.uniform(0, 2 * np.pi)])


def learnt(kind: str, seed: int = 0, views: int = 16, gains=(0.8, 1.2)):
    rng = np.random.default_rng(seed)
    tex = part_texture(kind, rng)
    data = []
    for _ in range(views):
        obb = random_obb(rng, rng.uniform(0.9, 1.1))
        img = render(tex, obb, rng, gain=rng.uniform(*gains))
        # the labels of a propagated video are not exact: jitter them by ~0.7 px and 0.5 degree
        noisy = obb + np.r_[rng.normal(0, 0.7, 2), 0, 0, rng.normal(0, np.radians(0.5))]
        data.append(crop_around(gray(img), noisy))
    template, used = learn_part_template(data, TemplateConfig())
    return tex, template, used


@pytest.fixture(scope="module")
def printed():
    return learnt("print")


@pytest.fixture(scope="module")
def plain():
    return learnt("plain", seed=1)


def refine_once(tex, template, true_obb, detection, seed=5, symmetry=1, **render_kw):
    rng = np.random.default_rng(seed)
    img = render(tex, true_obb, rng, **render_kw)
    refiner = PoseRefiner([template], [symmetry], PoseConfig(min_score=0.0))
    pred = {"obb": detection[None].astype(float), "cls": np.array([0]), "score": np.array([0.9])}
    return refiner.refine(img, pred)


def errors(obb, true_obb, period=2 * np.pi):
    centre = float(np.hypot(*(obb[:2] - true_obb[:2])))
    heading = float(np.degrees(np.abs(angle_difference(obb[4], true_obb[4], period))))
    return centre, heading, float(iou_matrix(obb[None], true_obb[None])[0, 0])


TRUE = np.array([160.0, 120.0, 95.0, 38.0, np.radians(33.0)])
CASES = {
    "exact": np.zeros(5),
    "offset": np.array([4.0, -3.0, 0, 0, 0]),
    "sub-bin turn": np.array([0, 0, 0, 0, np.radians(4.5)]),
    "flipped": np.array([1.5, 1.0, 0, 0, np.pi + np.radians(3.0)]),
    "scaled": np.array([0, 0, 9.0, 3.6, 0]),
    "all at once": np.array([3.0, 2.5, -8.0, -3.0, np.pi - np.radians(4.0)]),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("kind", ["print", "plain"])
def test_refines_a_coarse_detection(case, kind, printed, plain):
    tex, template, _ = printed if kind == "print" else plain
    out = refine_once(tex, template, TRUE, TRUE + CASES[case])
    assert out["pose_ok"][0], out["pose_ncc"]
    centre, heading, iou = errors(out["obb"][0], TRUE)
    assert centre < 0.6 and heading < 0.6 and iou > 0.95, (centre, heading, iou)


def test_other_lighting_and_partial_occlusion(printed):
    tex, template, _ = printed
    out = refine_once(tex, template, TRUE, TRUE + CASES["all at once"], gain=0.6, occlude=0.25)
    assert out["pose_ok"][0]
    centre, heading, iou = errors(out["obb"][0], TRUE)
    assert centre < 1.0 and heading < 1.0 and iou > 0.93, (centre, heading, iou)


def test_nothing_there_fails_and_on_fail_is_honoured(printed):
    """On a background with no part the fit fails: ``keep`` keeps the detector's pose,
    ``lower`` lowers the score, ``drop`` drops the detection; a detection scoring at least
    ``keep_score`` keeps its pose and score whatever ``on_fail`` says."""
    tex, template, _ = printed
    rng = np.random.default_rng(9)
    img = clutter(rng)
    pred = {"obb": TRUE[None].copy(), "cls": np.array([0]), "score": np.array([0.8])}
    kept = lambda o: np.allclose(o["obb"][0], TRUE) and o["score"][0] == 0.8  # noqa: E731
    for mode, keep_score, check in [
            ("keep", 1.01, kept), ("lower", 1.01, lambda o: np.isclose(o["score"][0], 0.4)),
            ("drop", 1.01, lambda o: len(o["score"]) == 0),
            ("drop", 0.8, kept), ("lower", 0.3, kept), ("drop", 0.81, lambda o: len(o["score"]) == 0)]:
        config = PoseConfig(min_score=0.0, on_fail=mode, keep_score=keep_score)
        out = PoseRefiner([template], [1], config).refine(img, pred)
        if len(out["score"]):
            assert not out["pose_ok"][0] and out["pose_ncc"][0] < 0.35
        assert check(out), (mode, keep_score, out)


def test_symmetric_part_keeps_its_period(plain):
    """Symmetry order 2: no half turn is tried, and the heading stays within the period of
    the detector's (the codec's convention)."""
    tex, template, _ = plain
    det = TRUE + CASES["sub-bin turn"]
    out = refine_once(tex, template, TRUE, det, symmetry=2)
    assert abs(angle_difference(out["obb"][0][4], det[4])) < np.radians(10)


def near_square():
    """A 64x50 printed part (length / width 1.28, as artifact_white's 1.25) and its template."""
    tex = np.full((50, 64, 3), (200, 200, 190), np.uint8)
    cv2.rectangle(tex, (6, 8), (40, 20), (40, 40, 40), -1)
    cv2.circle(tex, (50, 36), 7, (60, 60, 160), -1)
    rng = np.random.default_rng(2)
    data = []
    for _ in range(16):
        obb = np.array([rng.uniform(110, 210), rng.uniform(90, 150), 64.0, 50.0,
                        rng.uniform(0, 2 * np.pi)])
        data.append(crop_around(gray(render(tex, obb, rng, gain=rng.uniform(0.8, 1.2))), obb))
    return tex, learn_part_template(data, TemplateConfig())[0]


def test_end_turns():
    from loop_core.pose.stage import end_turns

    assert end_turns(1, True, False) == [0.0, np.pi]
    assert end_turns(1, True, True) == [0.0, np.pi, np.pi / 2, 3 * np.pi / 2]
    assert end_turns(2, True, True) == [0.0, np.pi / 2]
    assert end_turns(4, True, True) == [0.0] and end_turns(0, True, True) == [0.0]


@pytest.mark.parametrize("quarter", [1.5, 0.0])
def test_near_square_part_a_quarter_turn_off(quarter):
    """A detector can take a near-square part's width for its length: its bin a quarter turn
    off. The quarter turns are searched for parts less elongated than ``quarter_ratio``; with
    0 they are not, and the fit stays a quarter turn off (or fails)."""
    tex, template = near_square()
    true = np.array([160.0, 120.0, 64.0, 50.0, np.radians(21.0)])
    det = true + np.array([2.0, -1.5, 0.0, 0.0, np.pi / 2 + np.radians(3.0)])
    rng = np.random.default_rng(8)
    img = render(tex, true, rng)
    pred = {"obb": det[None], "cls": np.array([0]), "score": np.array([0.9])}
    out = PoseRefiner([template], [1], PoseConfig(min_score=0.0, quarter_ratio=quarter,
                                                   on_fail="keep")).refine(img, pred)
    centre, heading, _ = errors(out["obb"][0], true)
    if quarter:
        assert out["pose_ok"][0] and centre < 0.6 and heading < 0.6, (centre, heading)
    else:
        assert heading > 45, heading


def test_round_part_moves_centre_only(printed):
    """Symmetry order 0: the heading is the detector's (the codec's 0 for a round part), only
    centre and scale are fitted."""
    tex, template, _ = printed
    det = TRUE + np.array([3.0, -2.0, 4.0, 1.6, 0.0])
    out = refine_once(tex, template, TRUE, det, symmetry=0)
    assert out["pose_ok"][0] and out["obb"][0][4] == det[4]
    assert np.hypot(*(out["obb"][0][:2] - TRUE[:2])) < 0.6


def test_duplicates_that_converge_are_merged(printed):
    tex, template, _ = printed
    rng = np.random.default_rng(5)
    img = render(tex, TRUE, rng)
    dets = np.stack([TRUE + CASES["offset"], TRUE + CASES["flipped"]])
    pred = {"obb": dets, "cls": np.array([0, 0]), "score": np.array([0.9, 0.6])}
    out = PoseRefiner([template], [1], PoseConfig(min_score=0.0)).refine(img, pred)
    assert len(out["score"]) == 1 and out["score"][0] == 0.9


def test_one_part_per_place_the_better_fit_stays(printed, plain):
    """Two parts called at one place (a screwdriver also called a ratchet): the part whose
    template correlates best there stays, whatever the scores; ``place_iou: 1`` keeps both, and
    a detection without a fit (its part's stage off) takes no part."""
    tex, template, _ = printed
    img = render(tex, TRUE, np.random.default_rng(5))
    pred = {"obb": np.stack([TRUE + CASES["scaled"], TRUE + CASES["offset"]]),
            "cls": np.array([1, 0]), "score": np.array([0.9, 0.5])}  # the wrong part scores higher
    templates = [template, plain[1]]
    out = PoseRefiner(templates, [1, 1], PoseConfig()).refine(img, pred)
    assert list(out["cls"]) == [0] and out["score"][0] == 0.5 and out["pose_ok"][0]
    both = PoseRefiner(templates, [1, 1], PoseConfig(place_iou=1.0)).refine(img, pred)
    assert list(both["cls"]) == [1, 0] and both["pose_ncc"][1] > both["pose_ncc"][0]
    off = PoseRefiner(templates, [1, 1], PoseConfig(), off={1}).refine(img, pred)
    assert list(off["cls"]) == [1, 0] and np.isnan(off["pose_ncc"][0])
    apart = {**pred, "obb": np.stack([np.array([60.0, 50.0, 95.0, 38.0, 0.3]), TRUE])}
    out = PoseRefiner(templates, [1, 1], PoseConfig(keep_score=0.0)).refine(img, apart)
    assert sorted(out["cls"]) == [0, 1]  # apart: no competition


def test_one_part_per_place_is_the_greedy_nms_on_the_correlations():
    """:func:`one_part_per_place` keeps what :func:`loop_core.geometry.greedy_nms` on
    ``pose_ncc`` keeps among the fitted detections, ties and unfitted detections included, in
    the input order."""
    from loop_core.geometry import greedy_nms
    from loop_core.pose.stage import one_part_per_place

    for seed in range(200):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 25))
        pred = {"obb": np.c_[rng.uniform(0, 300, (n, 2)), rng.uniform(20, 120, n),
                             rng.uniform(10, 40, n), rng.uniform(0, 6, n)],
                "cls": rng.integers(0, 4, n), "score": np.sort(rng.random(n))[::-1],
                "pose_ncc": np.where(rng.random(n) < 0.2, np.nan, np.round(rng.random(n), 1))}
        fitted = np.flatnonzero(np.isfinite(pred["pose_ncc"]))
        keep = np.ones(n, dtype=bool)
        if len(fitted) >= 2:
            won, _ = greedy_nms(pred["obb"][fitted], pred["pose_ncc"][fitted], 0.5)
            keep[fitted] = False
            keep[fitted[won]] = True
        out = one_part_per_place(pred, 0.5)
        for k in pred:
            assert np.array_equal(out[k], pred[k][keep], equal_nan=k == "pose_ncc"), (seed, k)
        assert one_part_per_place(pred, 1.0) is pred


def test_low_scores_are_passed_through(printed):
    tex, template, _ = printed
    rng = np.random.default_rng(5)
    img = render(tex, TRUE, rng)
    det = TRUE + CASES["offset"]
    pred = {"obb": det[None], "cls": np.array([0]), "score": np.array([0.01])}
    out = PoseRefiner([template], [1], PoseConfig(min_score=0.05)).refine(img, pred)
    assert np.allclose(out["obb"][0], det) and np.isnan(out["pose_ncc"][0])


def test_template_frame_is_the_labels_frame(printed):
    """Congealing removes the labels' jitter but not their frame: aligning the template to a
    clean view at the true pose stays at the true pose."""
    tex, template, used = printed
    assert used >= 12
    rng = np.random.default_rng(3)
    img = gray(render(tex, TRUE, rng))
    fit = align(img, template, params_from_obb(TRUE, template.top_w))
    centre, heading, iou = errors(obb_from_params(fit.params, template.top_w, template.top_h), TRUE)
    assert centre < 0.3 and heading < 0.3 and iou > 0.97


def test_state_round_trip_is_weights_only_loadable(printed, tmp_path):
    import torch

    _, template, _ = printed
    refiner = PoseRefiner([template, None], [1, 2])
    torch.save({"pose": refiner.state()}, tmp_path / "p.ckpt")
    state = torch.load(tmp_path / "p.ckpt", weights_only=True)["pose"]
    back = templates_from_state(state)
    assert back[1] is None
    assert np.array_equal(back[0].edges[-1], template.edges[-1])
    assert back[0].top_w == template.top_w
    assert back[0].length_px == template.length_px
    old = {**state, "templates": [{k: v for k, v in state["templates"][0].items()
                                   if k != "length_px"}, None]}
    assert templates_from_state(old)[0].length_px is None  # a model saved without lengths
    with pytest.raises(ValueError, match="pose-template state"):
        templates_from_state({"version": 99})


def test_config_errors_name_the_option():
    with pytest.raises(ValueError, match="on_fail"):
        PoseConfig(on_fail="maybe")
    with pytest.raises(ValueError, match="wrapper.pose option"):
        PoseConfig.from_mapping({"nope": 1})
    with pytest.raises(ValueError, match="learn option"):
        PoseConfig.from_mapping({"learn": {"nope": 1}})


def test_sampling_follows_the_pixel_convention():
    """A template-sized sample of an image at the identity pose is the image itself."""
    img = np.random.default_rng(0).random((20, 30)).astype(np.float32)
    p = np.array([1.0, 0.0, 15.0, 10.0])
    assert np.allclose(sample(img, p, (30, 20)), img, atol=1e-5)


def test_on_the_realistic_renderer_another_instance_another_light(tmp_path):
    """Templates learnt from one generated scene (the demo preset: a lamp fixed in the room,
    relief, per-instance colour, wear and print offset, defocus, vignetting) refine coarse
    detections of *other instances* of the parts in another scene: the template is never the
    frame's exact appearance."""
    from loop_core.data.formats.native import read_dataset
    from loop_core.pose.stage import learn_refiner
    from loop_core.synth.generate import generate
    from loop_core.synth.presets import preset_params
    from loop_core.train import read_image

    params = preset_params("demo")
    params = type(params).from_dict({**params.to_dict(), "scenes": {"wood": 2}, "held_out": {},
                                     "frames": 12, "parts": ["battery_green", "box_yellow",
                                                             "artifact_white", "clip"]})
    generate(params, tmp_path, "t", workers=1, progress=False, contact_sheets=False)
    data = read_dataset(tmp_path)
    train = data.subset([data.scenes[0].name])
    refiner = learn_refiner(train, [(0, i) for i in range(len(train.scenes[0].frames))],
                            PoseConfig(min_score=0.0, on_fail="keep"), log=lambda *_: None)
    rng = np.random.default_rng(0)
    centre, heading, flips, accepted = [], [], 0, []
    for frame in data.scenes[1].frames[::3]:
        image = read_image(data.image_path(frame))
        det = frame.obb.copy()
        k = len(det)
        det[:, :2] += rng.normal(0, 4.0, (k, 2))
        det[:, 4] += rng.uniform(-np.radians(5), np.radians(5), k) + np.pi * (np.arange(k) % 2)
        out = refiner.refine(image, {"obb": det, "cls": frame.cls.copy(),
                                     "score": np.linspace(0.9, 0.5, k)})
        for o, c, ok in zip(out["obb"], out["cls"], out["pose_ok"]):
            accepted.append(ok)
            if not ok:  # a failed fit keeps the detector's pose (on_fail: keep)
                continue
            j = np.flatnonzero(frame.cls == c)[0]
            e = errors(o, frame.obb[j])
            centre.append(e[0]), heading.append(e[1])
            flips += e[1] > 90
    assert flips == 0 and np.mean(accepted) >= 0.85, (flips, np.mean(accepted))
    assert np.median(centre) < 1.0 and np.median(heading) < 1.0, (np.median(centre),
                                                                  np.median(heading))



@pytest.mark.parametrize("own_start", [True, False])
def test_a_search_that_prefers_a_wrong_place_does_not_lose_a_good_detection(
        own_start, printed, monkeypatch):
    """The search scores places at half resolution by another measure than the fit's, and can
    prefer a wrong place near the part (seen on a glossy part in the servo: the fit from the
    search's start landed 7 px and 8 degrees off while the detection was right, and failed).
    ``own_start`` also aligns from the detection itself, so a good detection stays good; without
    it the fit is only as good as the search's start. The search is made to propose a place a
    part-length away here."""
    import loop_core.pose.stage as stage

    tex, template, _ = printed
    real_search = stage.search

    def misled(image, tmpl, p0, headings, radius, **how):
        found = real_search(image, tmpl, p0, headings, radius, **how)
        for f in found:
            f.params = f.params.copy()
            f.params[2:] += (95.0, -60.0)  # far from the part, on the background
        return found

    monkeypatch.setattr(stage, "search", misled)
    rng = np.random.default_rng(5)
    img = render(tex, TRUE, rng)
    detection = TRUE + np.array([1.0, -0.5, 0, 0, np.radians(1.5)])
    pred = {"obb": detection[None], "cls": np.array([0]), "score": np.array([0.9])}
    out = PoseRefiner([template], [1], PoseConfig(min_score=0.0, own_start=own_start)
                      ).refine(img, pred)
    if own_start:
        assert out["pose_ok"][0], out["pose_ncc"]
        centre, heading, _ = errors(out["obb"][0], TRUE)
        assert centre < 0.6 and heading < 0.6, (centre, heading)
    else:  # dropped (on_fail: drop): the search's start was all the fit had
        assert len(out["score"]) == 0 or not out["pose_ok"][0]


def test_distinct_poses_keeps_the_best_of_starts_that_met():
    """Starts that the coarse level brought to one pose are finished once (the best one); a
    pose half a degree, half a pixel or 1% of scale away from it is another."""
    from loop_core.pose.align import AlignResult
    from loop_core.pose.stage import distinct_poses

    def result(theta_deg, tx, ty, ncc, s=2.0):
        t = np.radians(theta_deg)
        return AlignResult(np.array([s * np.cos(t), s * np.sin(t), tx, ty]), ncc, ncc, ncc, 8)

    near = [(result(30.0, 100.0, 50.0, 0.6), False), (result(30.2, 100.3, 50.1, 0.7), True),
            (result(210.0, 100.0, 50.0, 0.5), False)]  # the third: the other end
    kept = distinct_poses(near)
    assert [(round(r.ncc, 2), flag) for r, flag in kept] == [(0.7, True), (0.5, False)]
    apart = [(result(30.0, 100.0, 50.0, 0.6), False), (result(31.0, 100.0, 50.0, 0.7), False),
             (result(30.0, 101.0, 50.0, 0.5), False), (result(30.0, 100.0, 50.0, 0.4, s=2.1), False)]
    assert len(distinct_poses(apart)) == 4


def test_clear_winners_finishes_the_starts_near_the_best():
    """After the coarse level, the default path finishes the starts within ``LOSING`` of the
    best correlation, and always the best start of an end the search did not rule out."""
    from loop_core.pose.align import AlignResult
    from loop_core.pose.stage import LOSING, clear_winners

    def result(ncc):
        return AlignResult(np.array([1.0, 0.0, 10.0, 10.0]), ncc, ncc, ncc, 8)

    # (flipped, ruled_out) flags; best first, as distinct_poses gives them
    starts = [(result(0.8), (True, True)), (result(0.7), (False, False)),
              (result(0.8 - LOSING - 0.01), (False, False)), (result(0.2), (True, True))]
    assert [r.ncc for r, _ in clear_winners(starts, LOSING)] == [0.8, 0.7]
    far = [starts[0], (result(0.3), (False, False)), (result(0.1), (False, False))]
    assert [r.ncc for r, _ in clear_winners(far, LOSING)] == [0.8, 0.3]
    assert clear_winners([], LOSING) == []


def test_channels_and_gradients_are_those_of_the_channels():
    from loop_core.pose.align import channels, channels_and_gradients, gradients

    patch = np.random.default_rng(0).uniform(0, 255, (24, 40)).astype(np.float32)
    for sigma in (0.0, 1.5):
        p, gu, gv, e = channels_and_gradients(patch, sigma)
        i2, e2 = channels(patch, sigma)
        # cv2.magnitude's last bit depends on the arrays' memory alignment (its SIMD path), so
        # two calls on equal inputs may differ by one ulp: equal to float32 precision
        assert np.array_equal(p, i2) and np.allclose(e, e2, rtol=1e-6, atol=0)
        assert all(np.array_equal(a, b) for a, b in zip((gu, gv), gradients(p)))


def shaft_part() -> np.ndarray:
    """A 160x20 BGR screwdriver: a printed handle at one end, then a long uniform shaft."""
    tex = np.full((20, 160, 3), (150, 150, 160), np.uint8)
    tex[:, :50] = (30, 60, 200)
    cv2.putText(tex, "S", (15, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (250, 250, 250), 2)
    tex[8:12, 50:] = (180, 180, 190)
    return tex


@pytest.fixture(scope="module")
def shaft():
    rng = np.random.default_rng(0)
    tex = shaft_part()
    views, lengths = [], []
    for _ in range(16):
        length = rng.uniform(155.0, 165.0)
        obb = np.array([rng.uniform(140, 180), rng.uniform(100, 140), length, length / 8.0,
                        rng.uniform(0, 2 * np.pi)])
        img = render(tex, obb, rng, gain=rng.uniform(0.8, 1.2))
        views.append(crop_around(gray(img), obb + np.r_[rng.normal(0, 0.7, 2), 0, 0, 0]))
        lengths.append(length)
    template, _ = learn_part_template(views, TemplateConfig())
    return tex, template, lengths


def test_template_knows_the_labelled_length(shaft):
    _, template, lengths = shaft
    assert template.top_w == 64.0  # downsampled: the template alone does not say 160 px
    assert template.length_px == pytest.approx(float(np.median(lengths)))


@pytest.mark.parametrize("length_start", [0.0, 0.05])
def test_a_short_box_on_a_long_part_is_fitted_at_its_labelled_length(length_start, shaft):
    """A detector's box 20% short and 8 px along a uniform shaft (the servo's screwdriver in
    scene 18 had one 14% short): scale is the weak direction of a long, self-similar part, and
    from the box the fit slides along the shaft or fails. ``length_start`` also aligns from the
    box's centre at the part's labelled length, which converges."""
    tex, template, _ = shaft
    true = np.array([160.0, 120.0, 160.0, 20.0, np.radians(25.0)])
    box = true * np.array([1, 1, 0.8, 0.8, 1])
    box[:2] += 8.0 * np.array([np.cos(true[4]), np.sin(true[4])])
    img = render(tex, true, np.random.default_rng(5))
    pred = {"obb": box[None], "cls": np.array([0]), "score": np.array([0.9])}
    out = PoseRefiner([template], [1], PoseConfig(min_score=0.0, length_start=length_start)
                      ).refine(img, pred)
    good = len(out["score"]) == 1 and out["pose_ok"][0]
    centre = errors(out["obb"][0], true)[0] if good else np.inf
    if length_start:
        assert good and centre < 1.0, (out["pose_ncc"], centre)  # 0.6-0.71 px seen
    else:  # the fit from the box alone: dropped or off along the shaft
        assert centre > 2.0, centre


def test_length_start_only_where_the_box_is_off():
    from loop_core.pose.align import Template
    from loop_core.pose.stage import _at_length

    t = Template([], [], np.ones((4, 4)), np.ones((4, 4)), 64.0, 8.0, length_px=160.0)
    p0 = params_from_obb(np.array([10.0, 20.0, 128.0, 16.0, 0.3]), 64.0)
    at = _at_length(p0, t, 0.05)
    assert obb_from_params(at, 64.0, 8.0) == pytest.approx([10.0, 20.0, 160.0, 20.0, 0.3])
    near = params_from_obb(np.array([10.0, 20.0, 155.0, 19.4, 0.3]), 64.0)
    assert _at_length(near, t, 0.05) is None
    assert _at_length(p0, t, 0.0) is None
    t.length_px = None
    assert _at_length(p0, t, 0.05) is None


def flipped_with_right_end_ruled_out(monkeypatch, tex):
    """``(true obb, image, detection)``: a flipped detection of ``tex`` whose right end (the
    opposite of the detector's, the second half of the searched headings) the search scores
    0.5 lower than it is, so ``end_margin`` rules it out."""
    from loop_core.pose import stage

    real_search = stage.search

    def misled(image, tmpl, p0, headings, radius, **how):
        found = real_search(image, tmpl, p0, headings, radius, **how)
        for f in found[len(found) // 2:]:
            f.score -= 0.5
        return found

    monkeypatch.setattr(stage, "search", misled)
    true = np.array([160.0, 120.0, 90.0, 36.0, np.radians(40.0)])
    img = render(tex, true, np.random.default_rng(5))
    return true, img, true + np.array([1.0, -1.0, 0, 0, np.pi + np.radians(3.0)])


def test_an_end_the_search_rules_out_is_still_aligned(monkeypatch, printed):
    """A flipped detection whose right end the half-resolution search scores far below the
    wrong one (the demo's battery at score 0.79: its right end correlated 0.83 at full
    resolution against the flipped end's 0.58): that end is aligned from its search start all
    the same, so the full-resolution fit decides and the heading comes back."""
    tex, template, _ = printed
    true, img, detection = flipped_with_right_end_ruled_out(monkeypatch, tex)
    pred = {"obb": detection[None], "cls": np.array([0]), "score": np.array([0.9])}
    out = PoseRefiner([template], [1], PoseConfig(quarter_ratio=0.0)).refine(img, pred)
    assert len(out["score"]) == 1 and out["pose_ok"][0], out["pose_ncc"]
    centre, heading, _ = errors(out["obb"][0], true)
    assert heading < 1.0 and centre < 1.0, (centre, heading)


def test_a_box_found_too_narrow_may_move_by_the_parts_own_width(printed):
    """``max_shift`` is a fraction of the part's width, the larger of the detection's and the
    fit's (the demo's battery box, 0.8 of its width and 21 px off, was refused with the
    detection's width). Here a box at 0.8 of the part's size, 0.25 of its own width off: with
    ``max_shift`` 0.22 the right fit moved more than 0.22 of the box's width (which a limit on
    the detection's width would refuse) and less than 0.22 of the part's."""
    tex, template, _ = printed
    true = np.array([160.0, 120.0, 90.0, 36.0, np.radians(-20.0)])
    img = render(tex, true, np.random.default_rng(7))
    box = true * np.array([1, 1, 0.8, 0.8, 1])
    box[:2] += 0.25 * box[3] * np.array([-np.sin(true[4]), np.cos(true[4])])  # 7.2 px across
    pred = {"obb": box[None], "cls": np.array([0]), "score": np.array([0.9])}
    out = PoseRefiner([template], [1], PoseConfig(quarter_ratio=0.0, max_shift=0.22)
                      ).refine(img, pred)
    assert len(out["score"]) == 1 and out["pose_ok"][0], out["pose_ncc"]
    centre, heading, _ = errors(out["obb"][0], true)
    assert heading < 1.0 and centre < 1.0, (centre, heading)


def test_every_detection_the_wrapper_keeps_is_refined_by_default(printed):
    """The default ``min_score`` is 0: a detection at score 0.015 (over the wrapper's 0.01) with
    the detector's flipped heading comes back refined, not with that heading (on the demo's
    Hard scene such detections were half of the flips while ``min_score`` was 0.02)."""
    assert PoseConfig().min_score == 0.0
    tex, template, _ = printed
    true = np.array([150.0, 115.0, 90.0, 36.0, np.radians(70.0)])
    img = render(tex, true, np.random.default_rng(9))
    detection = true + np.array([0.5, 1.0, 0, 0, np.pi])
    pred = {"obb": detection[None], "cls": np.array([0]), "score": np.array([0.015])}
    out = PoseRefiner([template], [1]).refine(img, pred)
    assert out["pose_ok"][0]
    assert errors(out["obb"][0], true)[1] < 1.0


def test_a_ruled_out_end_must_win_by_the_lead(monkeypatch, printed):
    """``ruled_out_lead``: the fit of an end the search ruled out wins only by that lead. With
    the right end ruled out as above, the default lead (0.05) lets its far better fit win; a lead
    no fit can reach keeps the end the search kept (the detector's flipped one)."""
    tex, template, _ = printed
    true, img, detection = flipped_with_right_end_ruled_out(monkeypatch, tex)
    assert PoseConfig().ruled_out_lead == 0.05
    for lead, right in ((0.05, True), (2.0, False)):
        refiner = PoseRefiner([template], [1], PoseConfig(quarter_ratio=0.0, ruled_out_lead=lead,
                                                          on_fail="keep"))
        fit = refiner.fit_pose(img, detection, 0)
        assert (errors(fit.obb, true)[1] < 1.0) is right, (lead, fit)


# -- the batched path (align_many, one stack for all the starts) against the reference ---------

def test_stacked_filters_are_the_per_patch_filters():
    """:func:`blur_many`, :func:`gradients_many` and :func:`sample_many` give each patch of a
    stack what the one-patch filter gives it (the stack is padded apart with OpenCV's borders);
    :func:`score_maps` gives :func:`score_map`'s maps."""
    from loop_core.pose.align import (blur, blur_many, gradients, gradients_many, sample_many,
                                      score_map, score_maps)

    rng = np.random.default_rng(3)
    for h, w in ((41, 79), (5, 30), (2, 9)):
        stack = rng.uniform(0, 255, (4, h, w)).astype(np.float32)
        for sigma in (3.0, 1.5, 0.75):
            many = blur_many(stack, sigma)
            assert all(np.allclose(m, blur(p, sigma), rtol=0, atol=1e-3) for m, p in zip(many, stack))
        gu, gv = gradients_many(stack)
        for k, p in enumerate(stack):
            eu, ev = gradients(p)
            assert np.allclose(gu[k], eu, rtol=0, atol=1e-4) and np.allclose(gv[k], ev, rtol=0, atol=1e-4)
    image = rng.uniform(0, 255, (120, 160)).astype(np.float32)
    poses = np.array([[1.2, 0.3, 80.0, 60.0], [-0.9, 0.8, 10.0, 115.0], [0.5, -0.5, 150.5, 3.2]])
    assert np.array_equal(sample_many(image, poses, (33, 17))[1], sample(image, poses[1], (33, 17)))
    _, template, _ = learnt("print", views=4)
    maps, r = score_maps(image, template, poses, 12.0)
    for m, p in zip(maps, poses):
        ref, r_ref = score_map(image, template, p, 12.0)
        assert r == r_ref and np.allclose(m, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("kind", ["print", "plain", "square"])
def test_the_coarse_to_fine_search_finds_the_exhaustive_peaks(kind, printed, plain, square, loop):
    """:func:`search` coarse to fine (the default path: each end's headings ranked at quarter
    resolution, the ``SEARCH_EXACT`` best searched whole at half resolution) chooses, at each
    end that the search keeps (``end_margin``), the start of the exhaustive search (the same
    heading, place and score) on the stage's views: offset, flipped, quarter-turned, scaled
    detections; at an end it rules out, a start within 0.05 of that one's score. The headings
    it did not search whole score ``-inf``, so they are never chosen."""
    from loop_core.pose.align import SEARCH_EXACT, search
    from loop_core.pose.stage import end_turns
    from loop_core.pose.templates import antialias, scale_bucket
    from loop_core.pose.warp import with_heading

    tex, template = {"print": printed[:2], "plain": plain[:2], "square": square}[kind]
    cfg = PoseConfig()
    true = (np.array([160.0, 120.0, 64.0, 50.0, np.radians(21.0)]) if kind == "square" else TRUE)
    img = gray(render(tex, true, np.random.default_rng(8)))
    offsets = np.radians(np.asarray(cfg.search_deg))
    prior = cfg.heading_prior * (np.abs(offsets) / np.abs(offsets).max()) ** 2
    turns = end_turns(1, True, template.top_w / template.top_h < cfg.quarter_ratio)
    headings = np.concatenate([offsets + t for t in turns])
    chosen = 0
    for case in ("exact", "offset", "flipped", "scaled", "all at once"):
        det = true + CASES[case] * (np.array([1, 1, 0.7, 0.7, 1]) if kind == "square" else 1)
        p0 = params_from_obb(det, template.top_w)
        image = antialias(img, scale_bucket(float(np.hypot(*p0[:2]))))
        radius = cfg.search_radius * template.top_h
        every = search(image, template, p0, headings, radius)
        fast = search(image, template, p0, headings, radius, exact=SEARCH_EXACT,
                      prior=np.tile(prior, len(turns)), group=len(offsets))
        def starts(found):
            return [max(found[e * len(offsets):(e + 1) * len(offsets)],
                        key=lambda f: f.score - prior[f.index % len(offsets)])
                    for e in range(len(turns))]

        wanted, got_all = starts(every), starts(fast)
        top = max(f.score for f in wanted)
        for e, (want, got) in enumerate(zip(wanted, got_all)):
            block = slice(e * len(offsets), (e + 1) * len(offsets))
            if want.score < top - cfg.end_margin:
                # an end the search rules out (its start is aligned all the same): no part
                # there, its peaks are noise; a neighbour of the best one will do
                assert want.score - 0.05 <= got.score <= want.score + 1e-5, (case, e)
                assert got.score < max(f.score for f in got_all) - cfg.end_margin
            else:
                assert got.index == want.index, (case, e)
                assert abs(got.score - want.score) < 1e-5 and np.allclose(got.params, want.params)
            searched = [f for f in fast[block] if np.isfinite(f.score)]
            assert len(searched) == SEARCH_EXACT
            for f in fast[block]:
                assert f.score == -np.inf or abs(f.score - every[f.index].score) < 1e-5
                if f.score == -np.inf:
                    assert np.allclose(f.params, with_heading(p0, headings[f.index]))
            chosen += 1
    assert chosen == 5 * len(turns)


def test_the_direct_correlation_is_opencvs():
    """The search's small maps (:func:`loop_core.pose._compiled.match_stack`, and
    ``align._matched`` whichever way it computes them) are ``cv2.matchTemplate``'s
    ``TM_CCOEFF_NORMED`` to float32 rounding, flat windows (no variance) included; the 2 x 2
    means and the interpolated peaks of the compiled loop are the NumPy ones."""
    pytest.importorskip("numba")
    from loop_core.pose import _compiled
    from loop_core.pose import align as align_module

    rng = np.random.default_rng(6)
    for (k, h, w, th, tw) in ((5, 18, 27, 10, 19), (3, 9, 22, 5, 18), (4, 36, 55, 20, 39),
                              (2, 7, 7, 7, 7), (3, 30, 12, 4, 12)):
        stack = rng.uniform(0, 255, (k, h, w)).astype(np.float32)
        stack[0, :th, :tw] = 17.0  # a flat window
        templ = rng.uniform(0, 50, (th, tw)).astype(np.float32)
        want = np.stack([cv2.matchTemplate(im, templ, cv2.TM_CCOEFF_NORMED) for im in stack])
        out = np.empty_like(want)
        _compiled.match_stack(stack, templ, out)
        assert np.allclose(out, want, rtol=0, atol=1e-5), (h, w, th, tw)
        assert out[0, 0, 0] == 0.0
        assert np.allclose(align_module._matched(stack, templ), want, rtol=0, atol=1e-5)
    maps = rng.uniform(-1, 1, (6, 9, 11)).astype(np.float32)
    maps[1, 4, 5], maps[2, 0, 3], maps[3, 8, 10] = 2.0, 2.0, 2.0  # inside, on an edge, a corner
    compiled = (align_module._interpolated_peak(maps), align_module._down2(maps))
    try:
        align_module.COMPILED = False
        numpy = (align_module._interpolated_peak(maps), align_module._down2(maps))
    finally:
        align_module.COMPILED = align_module._compiled is not None
    assert np.allclose(compiled[0], numpy[0], rtol=0, atol=1e-9)
    assert np.allclose(compiled[1], numpy[1], rtol=0, atol=1e-6)
    assert compiled[0][2] >= 2.0 and compiled[0][3] == 2.0
    assert (compiled[0] >= maps.max(axis=(1, 2))).all()
    y, x = np.mgrid[0:9, 0:9]
    bowl = (1 - 0.01 * ((x - 4.3) ** 2 + (y - 3.6) ** 2)).astype(np.float32)[None]
    assert abs(align_module._interpolated_peak(bowl)[0] - 1.0) < 1e-3 < 1.0 - bowl.max()


def _pose_gap(a, b, period=2 * np.pi):
    """Centre (px), heading (deg) and relative size between two OBBs."""
    return (float(np.hypot(*(a[:2] - b[:2]))),
            float(np.degrees(np.abs(angle_difference(a[4], b[4], period)))),
            abs(float(a[2] / b[2]) - 1.0))


#: How far the default path's fit may be from the reference path's: the two sum the same
#: float32 products in another order, and a Gauss-Newton run stops when its step is under 0.01
#: px, so an accepted fit moves by rounding (seen on these views: <= 0.003 px, 0.002 deg,
#: 5e-5 of size, 2e-4 of correlation); the decisions (accepted, flipped) are the same. The
#: default path also leaves unfinished the starts that lose the coarse level by ``LOSING``:
#: where one of them would have finished at the same place, a hair better, the fit moves by as
#: much (seen on 360 detections of the latency benchmark's frames, three per part with ~2 px
#: and ~5 deg more error: <= 0.011 px, 0.031 deg, 2.5e-4 of size, 2.2e-4 of correlation, no
#: decision changed; ``python -m bench latency`` reports its own frames' largest gaps).
#: A fit that fails has not converged (here: a round part's fit, which cannot turn, from a
#: flipped box), and rounding moves it further (seen: 0.04 px): ``failed_centre_px``.
SAME_FIT = {"centre_px": 0.02, "heading_deg": 0.02, "size": 1e-4, "ncc": 2e-3,
            "failed_centre_px": 0.2}


def _views():
    """(label, texture, template fixture name, symmetry, true obb, detection, seed): the
    stage's synthetic views, with flipped, quarter-turned, offset and scaled detections."""
    out = []
    for kind in ("print", "plain"):
        for sym in (1, 2, 0):
            for case in ("exact", "flipped", "scaled", "all at once"):
                out.append((f"{kind}-order{sym}-{case}", kind, sym, TRUE, TRUE + CASES[case], 5))
    sq = np.array([160.0, 120.0, 64.0, 50.0, np.radians(21.0)])
    for sym in (1, 2, 4):
        out.append((f"square-order{sym}-quarter", "square", sym, sq,
                    sq + np.array([2.0, -1.5, 0.0, 0.0, np.pi / 2 + np.radians(3.0)]), 8))
    out.append(("square-order1-flipped-scaled", "square", 1, sq,
                sq + np.array([-1.0, 2.0, 6.0, 4.7, np.pi + np.radians(4.0)]), 8))
    shaft_true = np.array([160.0, 120.0, 160.0, 20.0, np.radians(25.0)])
    box = shaft_true * np.array([1, 1, 0.8, 0.8, 1])
    box[:2] += 8.0 * np.array([np.cos(shaft_true[4]), np.sin(shaft_true[4])])
    out.append(("shaft-order1-short-box", "shaft", 1, shaft_true, box, 5))
    return out


@pytest.fixture(scope="module")
def square():
    return near_square()


#: align_many's two loops: the compiled one (numba) and the NumPy one on the stack
LOOPS = ["compiled", "numpy"]


@pytest.fixture(params=LOOPS)
def loop(request, monkeypatch):
    """Runs a test with :func:`loop_core.pose.align.align_many`'s compiled loop (skipped
    without numba) or its NumPy loop."""
    from loop_core.pose import align as align_module

    if request.param == "compiled":
        pytest.importorskip("numba")
        assert align_module._compiled is not None
    monkeypatch.setattr(align_module, "COMPILED", request.param == "compiled")
    return request.param


@pytest.mark.parametrize("view", _views(), ids=lambda v: v[0])
def test_the_batched_path_gives_the_reference_fits(view, printed, plain, square, shaft, loop):
    """``PoseRefiner(reference=False)`` (every start of a detection aligned in one stack,
    :func:`loop_core.pose.align.align_many`, with its compiled loop and with its NumPy loop)
    gives the fits of ``reference=True`` (one :func:`align` after the other) to
    :data:`SAME_FIT`, on round (order 0), symmetric (2, 4) and plain parts, from flipped,
    quarter-turned and scaled detections."""
    _, kind, sym, true, det, seed = view
    tex, template = {"print": printed[:2], "plain": plain[:2], "square": square,
                     "shaft": shaft[:2]}[kind]
    img = render(tex, true, np.random.default_rng(seed))
    fits = [PoseRefiner([template], [sym], PoseConfig(), reference=ref).fit_pose(img, det, 0)
            for ref in (True, False)]
    ref, fast = fits
    centre, heading, size = _pose_gap(fast.obb, ref.obb)
    assert (fast.ok, fast.flipped) == (ref.ok, ref.flipped)
    assert abs(fast.ncc - ref.ncc) <= SAME_FIT["ncc"], (fast, ref)
    if not ref.ok:
        assert centre <= SAME_FIT["failed_centre_px"], centre
        return
    assert centre <= SAME_FIT["centre_px"] and heading <= SAME_FIT["heading_deg"], (centre, heading)
    assert size <= SAME_FIT["size"], (size, fast, ref)
    assert fast.start_ncc == ref.start_ncc


def frame_of_parts(printed, plain, square):
    """``(image, pred, templates, symmetry)``: three parts (orders 1, 1 and 2), each detected
    several times (flipped, quarter-turned, offset, at other scales, a duplicate), and a
    detection of a part without a template."""
    parts = [(printed[0], np.array([85.0, 70.0, 90.0, 36.0, np.radians(20.0)])),
             (plain[0], np.array([225.0, 170.0, 90.0, 36.0, np.radians(-35.0)])),
             (square[0], np.array([240.0, 65.0, 64.0, 50.0, np.radians(60.0)]))]
    rng = np.random.default_rng(11)
    img = None
    for tex, obb in parts:
        img = render(tex, obb, rng, background=img)
    off = [np.zeros(5), np.array([2.0, -1.5, 0, 0, np.pi + np.radians(3.0)]),
           np.array([-1.0, 1.0, 0, 0, np.radians(-5.0)]), np.zeros(5)]
    scales = [1.0, 1.0, 1.12, 0.85]
    obbs, classes = [], []
    for c, (_, obb) in enumerate(parts):
        for k, (o, sc) in enumerate(zip(off, scales)):
            det = obb + o
            det[2:4] *= sc
            if c == 2 and k == 2:
                det[4] += np.pi / 2
            obbs.append(det)
            classes.append(c)
    obbs += [obbs[0].copy(), np.array([160.0, 120.0, 50.0, 20.0, 0.5])]  # a duplicate; class 3
    classes += [0, 3]
    pred = {"obb": np.array(obbs), "cls": np.array(classes),
            "score": np.linspace(0.9, 0.3, len(obbs))}
    return img, pred, [printed[1], plain[1], square[1], None], [1, 1, 2, 1]


def test_a_frame_of_parts_gives_the_reference_fits(printed, plain, square, loop):
    """All the detections of a frame refined together (the starts of every detection of a part
    in one :func:`loop_core.pose.align.align_many`, each in the copy of the frame for its scale)
    give the fits of ``reference=True`` (:func:`frame_of_parts`)."""
    img, pred, templates, symmetry = frame_of_parts(printed, plain, square)
    config = PoseConfig(nms_iou=1.0, keep_score=1.01)  # a failed fit dropped, whatever its score
    ref, fast = (PoseRefiner(templates, symmetry, config, reference=r).refine(img, pred)
                 for r in (True, False))
    for k in ("cls", "score", "pose_ok"):
        assert np.array_equal(ref[k], fast[k]), k
    assert np.isnan(ref["pose_ncc"][ref["cls"] == 3]).all() and ref["pose_ok"][ref["cls"] < 3].all()
    assert np.allclose(ref["pose_ncc"], fast["pose_ncc"], rtol=0, atol=SAME_FIT["ncc"], equal_nan=True)
    for a, b, c in zip(ref["obb"], fast["obb"], ref["cls"]):
        centre, heading, size = _pose_gap(a, b, np.pi if c == 2 else 2 * np.pi)
        assert centre <= SAME_FIT["centre_px"] and heading <= SAME_FIT["heading_deg"], (centre, heading)
        assert size <= SAME_FIT["size"], size


@pytest.mark.parametrize("threads", [2, 3])
def test_the_stage_gives_the_same_fits_in_any_number_of_threads(threads, printed, plain, square,
                                                                  loop):
    """The default path with its searches and its starts shared among ``threads`` threads
    (:mod:`loop_core.pose.threads`, OpenCV's number) gives the fits of one thread: the same
    decisions, the poses to OpenCV's own rounding (its filters and ``matchTemplate`` sum in
    another order on more threads: seen 3e-8 px on the NumPy loop; each start's and each
    search's own arithmetic is that of one thread)."""
    import cv2

    from loop_core.pose import threads as stage_threads

    img, pred, templates, symmetry = frame_of_parts(printed, plain, square)
    refiner = PoseRefiner(templates, symmetry, PoseConfig(nms_iou=1.0))
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        one = refiner.refine(img, pred)
        cv2.setNumThreads(threads)
        assert stage_threads.stage_threads() == threads
        many = refiner.refine(img, pred)
    finally:
        cv2.setNumThreads(before)
    for k in ("cls", "score", "pose_ok"):
        assert np.array_equal(one[k], many[k]), k
    assert np.allclose(one["obb"], many["obb"], rtol=0, atol=1e-6)
    assert np.allclose(one["pose_ncc"], many["pose_ncc"], rtol=0, atol=1e-6, equal_nan=True)


def test_align_many_is_align_from_each_start(printed, loop):
    """From starts that converge and starts that do not (far, turned, the other end), each of
    :func:`align_many`'s results is :func:`align`'s from that start: the same steps, the pose
    within rounding."""
    from loop_core.pose.align import align_many
    from loop_core.pose.warp import with_heading

    tex, template, _ = printed
    img = gray(render(tex, TRUE, np.random.default_rng(5))).astype(np.float32)
    p0 = params_from_obb(TRUE + CASES["all at once"], template.top_w)
    starts = [p0, with_heading(p0, np.pi), with_heading(p0, 0.2), with_heading(p0, np.pi / 2),
              params_from_obb(TRUE, template.top_w)]
    for rotation in (True, False):
        for levels in (slice(0, 1), slice(1, None), slice(None)):
            many = align_many(img, template, starts, rotation=rotation, levels=levels)
            for start, got in zip(starts, many):
                want = align(img, template, start, rotation=rotation, levels=levels)
                assert abs(got.iterations - want.iterations) <= 1
                assert np.abs(got.params[2:] - want.params[2:]).max() < 0.02, (got, want)
                assert np.abs(got.params[:2] - want.params[:2]).max() < 1e-3 * np.hypot(*want.params[:2]) + 1e-4
                assert abs(got.ncc - want.ncc) < 2e-3


def test_the_compiled_loop_is_the_numpy_loop(printed, monkeypatch):
    """:func:`align_many`'s compiled loop and its NumPy loop give the same results from the
    same starts (steps within one, poses and correlations to rounding: the tolerances of
    :func:`test_align_many_is_align_from_each_start`, as a start that does not converge may
    take one step more or less), one image or one per start; images it does not take (of several shapes, or not float32) go to the NumPy loop."""
    pytest.importorskip("numba")
    from loop_core.pose import align as align_module
    from loop_core.pose.templates import antialias
    from loop_core.pose.warp import with_heading

    tex, template, _ = printed
    img = gray(render(tex, TRUE, np.random.default_rng(5))).astype(np.float32)
    soft = antialias(img, 1.5)
    p0 = params_from_obb(TRUE + CASES["all at once"], template.top_w)
    starts = [p0, with_heading(p0, np.pi), with_heading(p0, 0.2), with_heading(p0, np.pi / 2),
              params_from_obb(TRUE, template.top_w), p0]
    for images in (img, [img, soft, img, soft, img, img]):
        for rotation in (True, False):
            for levels in (slice(0, 1), slice(1, None), slice(None), slice(0, 0)):
                got = {}
                for compiled in (True, False):
                    monkeypatch.setattr(align_module, "COMPILED", compiled)
                    got[compiled] = align_module.align_many(images, template, starts,
                                                            rotation=rotation, levels=levels)
                for a, b in zip(got[True], got[False]):
                    assert abs(a.iterations - b.iterations) <= 1, (a, b)
                    assert np.abs(a.params[2:] - b.params[2:]).max() < 0.02, (a, b)
                    assert (np.abs(a.params[:2] - b.params[:2]).max()
                            < 1e-3 * np.hypot(*b.params[:2]) + 1e-4), (a, b)
                    assert abs(a.ncc - b.ncc) < 2e-3 and abs(a.ncc_edges - b.ncc_edges) < 2e-3
    monkeypatch.setattr(align_module, "COMPILED", True)
    calls = []
    monkeypatch.setattr(align_module, "_align_compiled", lambda *a: calls.append(a))
    align_module.align_many([img, img[:-1]], template, starts[:2])
    assert calls == []
    assert not align_module._compilable([img.astype(np.float64)])


def test_the_compiled_pieces_are_opencvs():
    """The compiled loop's sampling, blur and Sobel pair give what ``cv2.warpAffine``
    (bilinear, replicated border, OpenCV's fixed-point coordinates), ``cv2.GaussianBlur`` and
    ``cv2.Sobel`` give, to float32 rounding, inside the image and across its border."""
    pytest.importorskip("numba")
    from loop_core.pose import _compiled
    from loop_core.pose.align import LEVELS, gaussian_kernel, gradients

    rng = np.random.default_rng(4)
    image = rng.uniform(0, 255, (120, 160)).astype(np.float32)
    for p in ([1.2, 0.3, 80.0, 60.0], [-0.9, 0.8, 10.0, 115.0], [0.5, -0.5, 150.5, 3.2],
              [1.0, 0.0, 40.25, 30.75], [0.7071, 0.7071, -5.0, 60.0]):
        for size in ((33, 17), (79, 41), (5, 30)):
            out = np.empty(size[::-1], np.float32)
            _compiled.sample(image, *p, out)
            assert np.allclose(out, sample(image, np.array(p), size), rtol=0, atol=1e-3), (p, size)
    for h, w in ((41, 79), (80, 93), (13, 30)):
        patch = rng.uniform(0, 255, (h, w)).astype(np.float32)
        pad = np.empty((h + 2, w + 2), np.float32)
        for sigma in LEVELS + (0.75,):
            out = np.empty_like(patch)
            kernel = gaussian_kernel(sigma)
            scratch = np.empty(_compiled.blur_scratch(h, w, len(kernel)), np.float32)
            _compiled.blur(patch, kernel, scratch, out)
            want = cv2.GaussianBlur(patch, (0, 0), sigma) if sigma > 0 else patch
            assert np.allclose(out, want, rtol=0, atol=1e-3), sigma
        gu, gv = np.empty_like(patch), np.empty_like(patch)
        _compiled.sobel(patch, pad, gu, gv)
        eu, ev = gradients(patch)
        assert np.allclose(gu, eu, rtol=0, atol=1e-4) and np.allclose(gv, ev, rtol=0, atol=1e-4)


@pytest.mark.parametrize("on_fail", ["drop", "lower", "keep"])
def test_refining_only_what_is_output_gives_the_same_output(on_fail, printed):
    """A caller that outputs detections scoring at least ``t`` (``loop predict``'s threshold)
    may set ``min_score: t``: what it outputs is what it would output refining all of them.
    The stage never raises a score, and its NMS lets a detection suppress only lower-scoring
    ones, so a detection under ``t`` cannot change one over it."""
    tex, template, _ = printed
    img = render(tex, TRUE, np.random.default_rng(5))
    dets = np.stack([TRUE + CASES["offset"], TRUE + CASES["flipped"], TRUE + CASES["scaled"],
                     np.array([60.0, 50.0, 90.0, 36.0, 0.3]), np.array([250.0, 190.0, 80.0, 30.0, 2.0])])
    pred = {"obb": dets, "cls": np.zeros(5, int), "score": np.array([0.3, 0.9, 0.05, 0.6, 0.1])}
    threshold = 0.25
    outputs = []
    for min_score in (0.0, threshold):
        out = PoseRefiner([template], [1], PoseConfig(min_score=min_score, on_fail=on_fail)
                          ).refine(img, pred)
        kept = out["score"] >= threshold
        outputs.append({k: out[k][kept] for k in ("obb", "cls", "score", "pose_ok")})
    every, only = outputs
    assert len(every["score"]) == len(only["score"]) >= 1
    for k in ("cls", "score", "pose_ok"):
        assert np.array_equal(every[k], only[k]), k
    # the same fits, to cv2.magnitude's last bit (its SIMD path depends on memory alignment)
    assert np.allclose(every["obb"], only["obb"], rtol=0, atol=1e-6)
