"""Video auto-labelling (loop_core.labeling): accuracy on a video with exact ground truth, bad
frames rejected and recovered from, the motion pieces, the quality records and warnings, the
summary's counts; the first frames' labels (labeling.first_labels): one CVAT export per video,
the class tables of several exports, the warning of a table of names only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from loop_core.data.model import ClassInfo  # noqa: E402
from loop_core.geometry import iou_pairs, obb_to_corners, transform_obbs  # noqa: E402
from loop_core.labeling import (  # noqa: E402
    Options, Rules, propagate, propagate_with_quality, summarize)
from loop_core.labeling import motion, quality  # noqa: E402
from loop_core.labeling.synthetic import (  # noqa: E402
    CameraPath, flat_table, photo_table, warped_video)


@pytest.fixture(scope="module")
def table():
    return photo_table()


@pytest.fixture(scope="module")
def video(table):
    """90 frames: half a turn and a lift to 0.6x scale over a textured table."""
    return list(warped_video(CameraPath(frames=90), table=table))


def _iou(pred, gt):
    return iou_pairs(pred, gt)


def test_accuracy_on_a_rotating_lifting_video(video):
    frames = [f for f, _ in video]
    gts = [g for _, g in video]
    out = list(propagate(iter(frames), gts[0], np.arange(len(gts[0]))))
    assert len(out) == len(frames)
    assert np.array_equal(out[0], gts[0])
    accepted = [i for i, b in enumerate(out) if b is not None]
    assert len(accepted) == len(frames)
    ious = np.concatenate([_iou(out[i], gts[i]) for i in accepted])
    assert ious.mean() >= 0.95
    assert (ious < 0.8).mean() <= 0.01
    corner_err = np.linalg.norm(obb_to_corners(out[-1]) - obb_to_corners(gts[-1]), axis=2)
    assert corner_err.mean() <= 2.0
    # the heading is carried along: half a turn in 90 frames
    dtheta = np.mod(out[-1][:, 4] - gts[0][:, 4], 2 * np.pi)
    assert np.allclose(dtheta, np.pi, atol=np.radians(1.0))


def test_flat_table_tracks_the_parts():
    vid = list(warped_video(CameraPath(frames=60, turn=np.pi / 2), table=flat_table()))
    out = list(propagate((f for f, _ in vid), vid[0][1]))
    ious = np.concatenate([_iou(b, g) for b, (_, g) in zip(out, vid) if b is not None])
    assert sum(b is not None for b in out) >= 0.95 * len(vid)
    assert ious.mean() >= 0.95


def test_blank_black_and_duplicate_frames(video):
    frames = [f for f, _ in video[:50]]
    gts = [g for _, g in video[:50]]
    seq, truth, kinds = [], [], []
    for i, (f, g) in enumerate(zip(frames, gts)):
        seq.append(f)
        truth.append(g)
        kinds.append("ok")
        if i == 10:
            seq += [np.zeros_like(f), np.full_like(f, 128)]      # black, blank grey
            truth += [None, None]
            kinds += ["black", "blank"]
        if i == 20:
            seq.append(f.copy())                                   # duplicated frame
            truth.append(g)
            kinds.append("dup")
        if i == 30:
            seq.append(cv2.GaussianBlur(f, (0, 0), 6))             # heavily blurred
            truth.append(None)
            kinds.append("blur")
    results = list(propagate_with_quality(seq, gts[0]))
    for (boxes, rec), g, kind in zip(results, truth, kinds):
        if kind in ("black", "blank", "blur"):
            assert boxes is None, (rec.index, kind)
            assert rec.status == quality.REJECTED
            assert {"black": "black", "blank": "blank", "blur": "blurred"}[kind] in rec.reason
        else:
            assert boxes is not None, (rec.index, kind, rec.reason)
            assert _iou(boxes, g).min() > 0.85
    # after the rejected frames tracking goes on just as well
    after = [b for (b, _), k in zip(results[13:], kinds[13:]) if k == "ok"]
    assert all(b is not None for b in after)
    summary = summarize([r for _, r in results])
    assert summary["rejected"] == 3
    assert summary["rejection_reasons"] == {"black": 1, "blank": 1, "blurred": 1}


def test_a_jump_is_rejected_and_tracking_re_anchors(video):
    frames = [f for f, _ in video[:40]]
    gts = [g for _, g in video[:40]]
    # a frame from far later in the video: an implausible jump (or no consistent motion)
    seq = frames[:20] + [video[85][0]] + frames[20:]
    truth = gts[:20] + [None] + gts[20:]
    out = list(propagate(seq, gts[0], max_rotation_deg=5.0, max_scale_step=1.05))
    assert out[20] is None
    for b, g in zip(out[21:], truth[21:]):
        assert b is not None and _iou(b, g).min() > 0.85


def test_bad_frames_do_not_crash(video):
    frames = [f for f, _ in video[:12]]
    seq = frames[:4] + [None, np.zeros((10, 10), np.float32), frames[4][:100]] + frames[4:]
    results = list(propagate_with_quality(seq, video[0][1]))
    assert len(results) == len(seq)
    assert [b is None for b, _ in results[4:7]] == [True, True, True]
    assert "frame 4" in results[4][1].reason
    assert "frame size" in results[6][1].reason
    assert all(b is not None for b, _ in results[7:])


def test_unusable_first_frame_is_a_clear_error():
    with pytest.raises(ValueError, match="frame 0"):
        list(propagate([np.zeros((480, 640, 3), np.uint8)] * 3, np.zeros((1, 5)) + 10))
    with pytest.raises(ValueError, match="no frames"):
        list(propagate([], np.zeros((0, 5))))


def test_unknown_option_lists_the_valid_ones(video):
    with pytest.raises(TypeError, match="nfeatures"):
        list(propagate([video[0][0]], video[0][1], nfeaturez=10))


def test_streaming_consumes_frames_lazily(video):
    pulled = []

    def frames():
        for i, (f, _) in enumerate(video[:10]):
            pulled.append(i)
            yield f

    gen = propagate(frames(), video[0][1])
    next(gen)
    next(gen)
    assert pulled == [0, 1]


def test_empty_label_set_still_tracks(video):
    out = list(propagate([f for f, _ in video[:5]], np.zeros((0, 5))))
    assert all(b is not None and b.shape == (0, 5) for b in out)


def test_mask_limits_where_features_are_found(video):
    f0 = video[0][0]
    gray = cv2.cvtColor(f0, cv2.COLOR_BGR2GRAY)
    mask = np.zeros(gray.shape, np.uint8)
    mask[:, : gray.shape[1] // 2] = 1
    feats = motion.FeatureExtractor(mask=mask)(gray)
    assert len(feats) > 50
    assert feats.points[:, 0].max() <= gray.shape[1] / 2 + 8


# -- motion pieces ----------------------------------------------------------------------------

def _similarity(angle, scale, tx, ty):
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    return np.array([[c, -s, tx], [s, c, ty], [0, 0, 1.0]])


def test_fit_similarity_recovers_a_known_motion():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 600, (50, 2))
    m = _similarity(0.7, 0.8, 30, -12)
    got = motion.fit_similarity(src, motion.apply(m, src))
    assert np.allclose(got, m, atol=1e-9)
    assert motion.fit_similarity(src[:1], src[:1]) is None


def test_estimate_similarity_with_outliers():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 600, (200, 2))
    m = _similarity(-1.2, 1.1, 5, 40)
    dst = motion.apply(m, src) + rng.normal(0, 0.3, src.shape)
    dst[:60] = rng.uniform(0, 600, (60, 2))                 # 30% outliers
    est = motion.estimate_similarity(src, dst)
    assert est.inliers >= 130 and not est.inlier_mask[:60].sum() > 3
    assert np.abs(est.matrix - m)[:2, :2].max() < 2e-3
    assert est.rms < 0.6
    rot, scale, _ = motion.decompose(est.matrix)
    assert abs(rot + 1.2) < 1e-2 and abs(scale - 1.1) < 1e-2


def test_feature_positions_are_unbiased_across_scales(table):
    """ORB at half resolution, matched across a 0.65x zoom and a turn: the recovered motion
    maps the image within about a pixel, corners included (without the pyramid-rounding
    correction the error is about 2 px)."""
    m_true = CameraPath(frames=2, turn=0.9, scale_end=0.65, wobble=0)
    frames = [f for f, _ in warped_video(m_true, table=table)]
    ex = motion.FeatureExtractor(nfeatures=1500)
    f0, f1 = (ex(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)) for f in frames)
    est = motion.estimate_similarity(*motion.Matcher()(f0, f1))
    truth = m_true.matrix(1, table.shape[0], (640, 480)) @ np.linalg.inv(
        m_true.matrix(0, table.shape[0], (640, 480)))
    grid = np.array([[x, y] for x in (0, 320, 640) for y in (0, 240, 480)], float)
    err = np.linalg.norm(motion.apply(est.matrix, grid) - motion.apply(truth, grid), axis=1)
    assert err.mean() < 0.8 and err.max() < 1.5


def test_inside_fraction_and_homography_gain():
    pts = np.array([[10, 10], [600, 400], [700, 10]], float)
    assert motion.inside_fraction(np.eye(3), pts, (480, 640)) == pytest.approx(2 / 3)
    rng = np.random.default_rng(2)
    src = rng.uniform(0, 600, (300, 2))

    def gain(dst):
        est = motion.estimate_similarity(src, dst)
        return motion.homography_gain(src, dst, est.residuals)

    sim = motion.apply(_similarity(0.3, 0.9, 10, 5), src)
    assert gain(sim + rng.normal(0, 0.3, sim.shape)) < 1.05
    h = np.array([[1.0, 0.05, 0], [0.02, 1.0, 0], [4e-4, 2e-4, 1.0]])
    q = np.c_[src, np.ones(len(src))] @ h.T
    assert gain(q[:, :2] / q[:, 2:] + rng.normal(0, 0.3, src.shape)) > 1.5


# -- quality: rules and hypothesis warnings -----------------------------------------------------

def test_image_problem_rules():
    rules = Rules()
    assert quality.image_problem(5, 20, 100, np.nan, rules).startswith("black")
    assert quality.image_problem(120, 1, 100, np.nan, rules).startswith("blank")
    assert quality.image_problem(120, 30, 10, 100, rules).startswith("blurred")
    assert quality.image_problem(120, 30, 80, 100, rules) == ""
    with pytest.raises(ValueError, match="max_scale_step"):
        Rules(max_scale_step=0.9)


def test_moved_part_needs_off_matches_that_agree():
    corners = obb_to_corners(np.array([[100, 100, 40, 40, 0], [300, 300, 40, 40, 0.3]]))
    grid = np.array([[dx, dy] for dx in range(-15, 16, 5) for dy in range(-15, 16, 5)], float)
    dst = np.vstack([grid + 100, grid + 300])
    src = dst.copy()
    src[49:] -= (10, 4)                       # the second box's part moved by (10, 4)
    res = np.linalg.norm(src - dst, axis=1)   # the camera did not move
    idx, ratio, support = quality.moved_part(src, dst, res, corners)
    assert (idx, ratio) == (1, 1.0) and support >= 45
    noisy = dst.copy()
    noisy[49:] += np.random.default_rng(0).uniform(-20, 20, (49, 2))  # random mismatches
    idx, ratio, support = quality.moved_part(noisy, dst, np.linalg.norm(noisy - dst, axis=1),
                                             corners)
    assert idx == 1 and support < 8
    assert quality.moved_part(src[:3], dst[:3], res[:3], corners)[0] == -1


def test_summary_warns_when_a_part_moved(table):
    """A part slides on the table from frame 10: its matches turn into outliers of the camera
    motion, inside its box, and the summary says so; the unmoved video gets no warning."""
    from loop_core.labeling.synthetic import default_parts, draw_parts

    path = CameraPath(frames=40, turn=0.5, scale_end=0.9)
    parts = default_parts(table.shape[0], count=3, seed=3)
    parts[0, 2:4] = (170, 90)
    frames, moved = [], []
    for t in range(path.frames):
        p = parts.copy()
        p[0, 0] += 1.5 * max(0, t - 10)   # table pixels per frame
        m = path.matrix(t, table.shape[0], (640, 480))
        scene = draw_parts(table, p, seed=3)
        m_cv = m.copy()
        m_cv[:2, 2] += m[:2, :2].sum(axis=1) * 0.5 - 0.5
        frames.append(cv2.warpAffine(scene, m_cv[:2], (640, 480), flags=cv2.INTER_LINEAR))
        if t == 0:
            obb0 = transform_obbs(parts, m[:2])
    s = summarize([r for _, r in propagate_with_quality(frames, obb0)])
    assert any(w.startswith("part 0 moved") for w in s["warnings"]), s["warnings"]
    assert not any(w.startswith(("part 1", "part 2")) for w in s["warnings"])
    still = list(warped_video(path, table=table, parts=parts, seed=3))
    clean = summarize([r for _, r in propagate_with_quality([f for f, _ in still], obb0)])
    assert clean["warnings"] == []


def _synth_video(frames: int, family: str = "clutter", with_scene: bool = False, **breaks):
    scenes = pytest.importorskip("loop_core.synth.scenes")
    from loop_core.synth.presets import BreakConfig, SynthParams, plan_scenes

    params = SynthParams(frames=frames, scenes={family: 1}, held_out={},
                         breaks=BreakConfig(**breaks))
    video = scenes.build_scene(plan_scenes(params)[0], params)
    out = [video.frame(t, encode=False) for t in range(frames)]
    return (video, out) if with_scene else out


def test_summary_warns_when_the_camera_is_tilted():
    """The generator's tilted camera (hypothesis 1 broken): a homography explains clearly more
    matches than a similarity; the same scene filmed straight down gets no warning."""
    for tilt, warned in ((10.0, True), (0.0, False)):
        video = _synth_video(36, tilt_deg=tilt)
        records = [r for _, r in propagate_with_quality([v.image for v in video], video[0].obb,
                                                        homography_every=2)]
        s = summarize(records)
        assert any(w.startswith("camera tilted") for w in s["warnings"]) == warned, (tilt, s)


def test_summary_warns_when_a_generated_part_slides_away():
    """The generator's moved part on a plain table (few features on the part): the appearance
    check sees that its box no longer holds it, and names that part."""
    scene, video = _synth_video(90, family="homogeneous", with_scene=True, move_part=True,
                                move_frames=6)
    moved = np.flatnonzero(np.any(scene.pose_track[0] != scene.pose_track[-1], axis=1))
    assert len(moved) == 1
    records = [r for _, r in propagate_with_quality([v.image for v in video], video[0].obb)]
    s = summarize(records)
    assert any(w.startswith(f"part {moved[0]} moved") for w in s["warnings"]), s["warnings"]
    assert not any(w.startswith("part") and not w.startswith(f"part {moved[0]} ")
                   for w in s["warnings"]), s["warnings"]


def test_appearance_change_flags_the_box_that_changed():
    rng = np.random.default_rng(0)
    ref = rng.uniform(50, 200, (6, 128)).astype(np.float32)
    cur = 1.1 * ref + rng.normal(0, 2, ref.shape)        # exposure drift and noise only
    cur[4] = rng.uniform(50, 200, 128)                    # box 4 now shows something else
    valid = np.ones(ref.shape, bool)
    change = quality.appearance_change(ref, valid, cur, valid)
    idx, value, ratio = quality.odd_box(change)
    assert idx == 4 and value > 0.6 and ratio > 5
    assert np.all(np.delete(change, 4) < 0.2)
    half = valid.copy()
    half[:, :100] = False
    assert np.isnan(quality.appearance_change(ref, half, cur, valid)).all()


def test_records_to_csv_has_one_row_per_frame(video):
    records = [r for _, r in propagate_with_quality([f for f, _ in video[:6]], video[0][1])]
    text = quality.records_to_csv(records)
    lines = text.strip().splitlines()
    assert lines[0].split(",") == quality.CSV_FIELDS
    assert len(lines) == 7 and lines[1].startswith("0,labelled")


def test_options_split():
    opts, rules = Options.from_kwargs(nfeatures=500, min_inliers=30)
    assert opts.nfeatures == 500 and rules.min_inliers == 30


# -- the summary's counts add up ------------------------------------------------------------------

def test_label_summary_counts_add_up():
    from loop_core.labeling.quality import ACCEPTED, LABELLED, REJECTED, QualityRecord, summarize

    records = [QualityRecord(0, LABELLED)] + [QualityRecord(i, ACCEPTED) for i in range(1, 8)]
    records += [QualityRecord(8, REJECTED, reason="blurred")]
    s = summarize(records)
    assert (s["frames"], s["labelled"], s["accepted"], s["rejected"]) == (9, 1, 7, 1)
    assert s["frames"] == s["labelled"] + s["accepted"] + s["rejected"]
    assert s["accepted_fraction"] == pytest.approx(8 / 9)


# -- first labels: one CVAT export per video, matched by name; their class tables -----------------

def _cvat(path: Path, task: str, boxes: list[tuple[str, float, float]], labels: list[str]):
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "".join(f'<box label="{n}" xtl="{x - 20}" ytl="{y - 10}" xbr="{x + 20}" ybr="{y + 10}" '
                   f'rotation="30"></box>' for n, x, y in boxes)
    lab = "".join(f"<label><name>{n}</name></label>" for n in labels)
    path.write_text(f'<?xml version="1.0"?><annotations><meta><task><name>{task}</name>'
                    f'<labels>{lab}</labels></task></meta><image id="0" name="frame_000000" '
                    f'width="320" height="240">{body}</image></annotations>')


def test_one_cvat_export_per_video_matched_by_name(tmp_path):
    from loop_core.labeling import first_labels

    labels = tmp_path / "labels"
    _cvat(labels / "wood_00.xml", "task one", [("glue", 50, 60), ("clip", 150, 60)], ["glue", "clip"])
    # another task lists its labels in another order, and comes as an unzipped folder
    _cvat(labels / "wood_01" / "annotations.xml", "task two", [("clip", 70, 80)], ["clip", "glue"])
    _cvat(labels / "wood_02.xml", "task three", [("glue", 90, 100)], ["glue", "clip"])
    ds = first_labels.load_dataset(labels)
    assert [c.name for c in ds.classes] == ["glue", "clip"]
    picked = first_labels.pick(ds, ["wood_00", "wood_01", "wood_02"])
    assert picked["wood_00"].cls.tolist() == [0, 1]
    assert picked["wood_01"].cls.tolist() == [1]       # "clip" in the merged table
    assert picked["wood_02"].obb[0, :2].tolist() == [90.0, 100.0]
    assert picked["wood_00"].obb[0, 4] == pytest.approx(np.radians(30))
    with pytest.raises(ValueError, match="one export per video"):
        first_labels.pick(ds, ["wood_03"])


def test_a_single_cvat_export_still_reads_as_before(tmp_path):
    from loop_core.labeling import first_labels

    _cvat(tmp_path / "one" / "annotations.xml", "wood_00", [("glue", 50, 60)], ["glue"])
    assert first_labels.find_exports(tmp_path / "one") == []
    picked = first_labels.pick(first_labels.load_dataset(tmp_path / "one"), ["anything"])
    assert len(picked["anything"].obb) == 1


def test_exports_with_conflicting_class_tables_name_the_fix(tmp_path):
    from loop_core.data.formats._common import sidecar_text
    from loop_core.data.model import Dataset
    from loop_core.labeling import first_labels

    for name, textured in (("a", True), ("b", False)):
        _cvat(tmp_path / name / "annotations.xml", name, [("glue", 50, 60)], ["glue"])
        (tmp_path / name / "loop.yaml").write_text(sidecar_text(
            Dataset([ClassInfo("glue", 2.0, 1, textured)], [], tmp_path, name)))
    with pytest.raises(ValueError, match="classes=loop.yaml"):
        first_labels.load_dataset(tmp_path)


def test_names_only_class_table_warns_and_names_the_option(tmp_path):
    from loop_core.data.formats._common import sidecar_text
    from loop_core.data.model import Dataset
    from loop_core.labeling import first_labels

    xml = tmp_path / "labels" / "wood_00.xml"
    _cvat(xml, "t", [("glue", 50, 60)], ["glue"])
    ds = first_labels.load_dataset(xml)
    assert not ds.classes[0].textured
    (warning,) = first_labels.class_table_warnings(xml, ds)
    assert "untextured" in warning and "classes=loop.yaml" in warning
    # a class table with rows (given, or beside the labels) says it: no warning
    table = tmp_path / "table.yaml"
    table.write_text(sidecar_text(Dataset([ClassInfo("glue", 2.0, 1, False)], [], tmp_path, "x")))
    assert first_labels.class_table_warnings(xml, ds, classes=str(table)) == []
    assert first_labels.class_table_warnings(xml, ds, classes=["glue"]) != []
    (xml.parent / "loop.yaml").write_text(table.read_text())
    assert first_labels.class_table_warnings(xml, ds) == []
