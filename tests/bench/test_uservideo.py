"""bench.uservideo's filming and scoring on a part drawn here (the benchmark itself needs a
checkout of congtongc/Rokey): the exact boxes follow the pixels, frame 0's CVAT export reads
back as those boxes, and the scorer gives the truth full marks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bench import uservideo as uv
from loop_core.data.formats import cvat


def exemplar(name="bar", w=60, h=20) -> uv.Exemplar:
    """A red bar with a white front end, heading +x, 6 px margin."""
    bgra = np.zeros((h + 12, w + 12, 4), np.uint8)
    bgra[6:6 + h, 6:6 + w] = (30, 30, 200, 255)
    bgra[6:6 + h, 6 + w - 10:6 + w] = (255, 255, 255, 255)
    return uv.Exemplar(name, bgra, (float(w), float(h)), "drawn")


@pytest.fixture(scope="module")
def filmed(tmp_path_factory):
    out = tmp_path_factory.mktemp("uservideo")
    ex = [exemplar()]
    table = np.full((700, 700, 3), 90, np.uint8)
    centre = np.array([350.0, 350.0])
    which, poses = [0], np.array([[380.0, 330.0, 0.7]])
    scene = uv.compose(table, ex, which, poses, np.array([200.0, 200.0]))
    filming = uv.Filming(frames=6, turn=0.4)  # slow: little motion blur
    truths = uv.film(out / "v.mp4", scene, filming, centre, 0, ex, which, poses)
    return out, ex, truths, filming, centre


def test_the_exact_box_follows_the_part_through_the_camera_path(filmed):
    out, ex, truths, filming, centre = filmed
    cap = cv2.VideoCapture(str(out / "v.mp4"))
    for t, boxes in enumerate(truths):
        ok, frame = cap.read()
        assert ok and frame.shape[:2] == (uv.FRAME_SIZE[1], uv.FRAME_SIZE[0])
        x, y, w, h, theta = boxes[0]
        scale = np.sqrt(abs(np.linalg.det(filming.matrix(t, centre)[:2, :2])))
        assert (w, h) == pytest.approx((60.0 * scale, 20.0 * scale))  # the camera lifts
        red = (frame[..., 2].astype(int) - frame[..., 1] > 80).astype(np.uint8)
        ys, xs = np.nonzero(red)
        # the red body's centre lies on the box's axis, behind its centre (the white end is +x)
        body = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        axis = np.array([np.cos(theta), np.sin(theta)])
        offset = body - np.array([x, y])
        assert abs(offset @ np.array([-axis[1], axis[0]])) < 1.5  # on the axis
        assert -8 < offset @ axis < -2                              # the front is +x


def test_frame_0_as_cvat_exports_it_reads_back_as_the_boxes(filmed, tmp_path):
    _, ex, truths, _, _ = filmed
    xml = uv.cvat_xml("v", ["bar"], truths[0], [0], *uv.FRAME_SIZE, frames=3)
    (tmp_path / "v.xml").write_text(xml)
    ds = cvat.read(tmp_path / "v.xml", check_images=False)
    frame = ds.scenes[0].frames[0]
    assert ds.class_names == ["bar"]
    np.testing.assert_allclose(frame.obb[:, :4], truths[0][:, :4], atol=0.01)
    assert np.angle(np.exp(1j * (frame.obb[0, 4] - truths[0][0, 4]))) == pytest.approx(0, abs=1e-3)


def test_the_scorer_gives_the_truth_full_marks_and_a_flip_counts(filmed, tmp_path):
    _, _, truths, _, _ = filmed
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps({"classes": ["bar"], "cls": [0],
                                 "frames": [t.tolist() for t in truths]}))

    def write(boxes_of):
        path = tmp_path / "p.jsonl"
        path.write_text("".join(json.dumps({"image": f"{t:06d}.jpg", "instances": [
            {"class": "bar", "obb": list(boxes_of(b)), "score": 0.9}]}) + "\n"
            for t, b in enumerate(truths)))
        return path
    exact = uv.score_predictions(truth, write(lambda b: b[0]))
    assert exact["recall"] == exact["precision"] == 1.0 and exact["flip_rate"] == 0.0
    assert exact["median_centre_px"] == pytest.approx(0.0, abs=1e-6)
    flipped = uv.score_predictions(truth, write(lambda b: [*b[0][:4], b[0][4] + np.pi]))
    assert flipped["recall"] == 1.0 and flipped["flip_rate"] == 1.0


def test_growth_subsets_spread_over_the_video_and_read_as_a_dataset(tmp_path):
    """bench.bench_growth: N of a labelled video's frames, evenly spread over the whole turn,
    read back by LOOP as a dataset whose images exist; the table and plot are written."""
    from bench import bench_growth as growth
    from loop_core.data.formats.native import read_dataset

    data = tmp_path / "data"
    images = data / "scenes" / "v" / "images"
    images.mkdir(parents=True)
    rows = []
    for t in range(40):
        cv2.imwrite(str(images / f"{t:06d}.jpg"), np.full((48, 64, 3), t, np.uint8))
        rows.append(json.dumps({"image": f"scenes/v/images/{t:06d}.jpg", "width": 64,
                                "height": 48, "instances": [
                                    {"class": "bar", "obb": [30.0, 20.0, 20.0, 8.0, 0.1 * t]}]}))
    (data / "scenes" / "v" / "labels.jsonl").write_text("\n".join(rows) + "\n")
    (data / "dataset.yaml").write_text(
        "format: loop-native\nversion: 1\nname: v\nclasses:\n- {name: bar, ratio: 2.5, "
        "symmetry: 1}\nscenes:\n- name: v\n  labels: scenes/v/labels.jsonl\n")
    ds = read_dataset(growth.subset(data, tmp_path / "n10", 10))
    frames = ds.scenes[0].frames
    assert len(frames) == 10
    picked = [int(f.image.rsplit("/", 1)[1][:6]) for f in frames]
    assert picked == list(range(0, 40, 4))  # the whole video, every 4th frame
    assert all(ds.image_path(f).is_file() for f in frames)
    with pytest.raises(ValueError, match="41 frames asked"):
        growth.subset(data, tmp_path / "n41", 41)
    row = {"frames": 10, "epochs": 3, "train_min": 1.0, "recall": 0.5, "precision": 0.75,
           "F": 0.6, "flip_rate": 0.01, "median_heading_deg": 0.5, "median_centre_px": 1.2}
    assert "| 10 | 3 | 1.0 | 0.500 | 0.750 | 0.600 | 1.0% | 0.50 | 1.20 |" in growth.table([row])
    growth.plot([row, {**row, "frames": 40}], tmp_path / "g.png")
    assert cv2.imread(str(tmp_path / "g.png")) is not None
