"""A user's own videos, filmed from real photographs that LOOP's generator never uses (issue 36,
item 2).

The parts are real tools cut out of the photographs of the Roboflow "Tools segmentation 2"
export in ``congtongc/Rokey`` (CC BY 4.0; :mod:`bench.rokey` says where): one exemplar per part
type, cut along its hand-drawn polygon from the white-table shoot of 2023-11-02. The tables are
real tables of the same export with their tools painted out (``cv2.inpaint``): the worn white
table for the training video, the dark metal table of 2023-08-17 for the test video. Nothing of
``loop_core.synth`` draws any pixel here.

Each video is what a user films (docs/guide.md, "Record"): the parts lie still on the table, the
camera looks straight down, turns a full circle about its axis, lifts and drifts. A lamp fixed
in the room lights the table unevenly and the parts cast soft shadows away from it; every frame
has sensor noise, an exposure that flickers, the motion blur of its turn (the average of five
views over half a frame's time) and the video codec's compression. Each part's pose is known
exactly in every frame (the camera is a known similarity of the table), so the second video is
scored against exact ground truth.

Heading: each exemplar's box has its long side along the part and points to the end that holds
more of the part's area (the head of the hammer, the jaws of the pliers); a part type whose two
ends weigh almost the same (the open-ended ``Wrench``) is the near-symmetric part, its ends told
apart only by their size. Every part type is labelled symmetry 1.

Frame 0 of the first video is labelled as CVAT for images 1.1 exports it (rotated boxes), with a
person's care: centres within about a pixel and headings within about half a degree of the truth.

    python -m bench.uservideo /path/to/Rokey runs/uservideo/work

writes ``videos/parts_a.mp4``, ``new_table/parts_b.mp4``, ``labels/parts_a.xml`` (frame 0 of the
first video only), ``labels/loop.yaml`` (the class table), ``truth/parts_b.json`` (every frame's
exact boxes of the second video) and ``contact.png`` (the first frame of each video).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.rokey import class_names, collect, export_root

#: the user's part types (Rokey class names) and how many copies of each lie on a table
PART_TYPES = ("Hammer", "Screwdriver", "Cutting_pliers", "Adjustable_spanner", "Wrench",
              "Gas_wrench", "Ratchet")
COPIES = (1, 2, 1, 1, 2, 1, 1)
PART_SHOOT = "20231102"
TABLE_SHOOTS = {"parts_a": "20231102", "parts_b": "2023-08-17"}
FRAME_SIZE = (640, 480)
FRAMES = 150
SCALE = 1.0            # source photograph pixels -> table canvas pixels (parts and tables alike)
MAX_LENGTH_PX = 180.0  # longest part on the canvas (a longer exemplar is not chosen)


# -- cutting the parts ---------------------------------------------------------------------

@dataclass(frozen=True)
class Exemplar:
    """One part cut out of a photograph, in its own frame: ``bgra`` ``(h, w, 4)`` uint8 (alpha
    the polygon, anti-aliased), the box ``w x h`` centred in the crop, heading along +x."""

    name: str
    bgra: np.ndarray
    box_wh: tuple[float, float]
    source: str


def _polygons(label: Path, names: list[str], width: int, height: int):
    """``[(class name, (K, 2) polygon px), ...]`` of one YOLO-seg label file."""
    out = []
    for line in label.read_text().splitlines():
        v = line.split()
        if len(v) >= 7 and len(v) % 2 == 1:
            out.append((names[int(v[0])].replace(" ", "_"), np.asarray(v[1:], float).reshape(-1, 2) * (width, height)))
    return out


def _cut(image: np.ndarray, polygon: np.ndarray, name: str, source: str) -> Exemplar:
    """The part inside ``polygon``, rotated into its own frame (heading = +x, towards the end
    that holds more of its area), with a 6 px margin."""
    ss = 4  # anti-aliased mask: drawn at 4x, averaged down
    mask = np.zeros((image.shape[0] * ss, image.shape[1] * ss), np.uint8)
    cv2.fillPoly(mask, [np.round(polygon * ss).astype(np.int32)], 255, lineType=cv2.LINE_AA)
    mask = cv2.resize(mask, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    mask = cv2.erode(mask, np.ones((2, 2), np.uint8))  # no rim of the old table's colour
    (cx, cy), (a, b), ang = cv2.minAreaRect(polygon.astype(np.float32))
    if b > a:
        a, b, ang = b, a, ang + 90.0
    margin = 6
    w, h = int(np.ceil(a)) + 2 * margin, int(np.ceil(b)) + 2 * margin
    # image -> crop: rotate by -ang about the box centre, then centre in the crop
    rot = cv2.getRotationMatrix2D((cx - 0.5, cy - 0.5), ang, 1.0)
    rot[:, 2] += (w / 2 - 0.5 - (cx - 0.5), h / 2 - 0.5 - (cy - 0.5))
    bgr = cv2.warpAffine(image, rot, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    alpha = cv2.warpAffine(mask, rot, (w, h), flags=cv2.INTER_LINEAR)
    ys, xs = np.nonzero(alpha > 127)
    if xs.mean() < w / 2 - 0.5:  # more area on the -x side: that end is the front
        bgr, alpha = bgr[::-1, ::-1], alpha[::-1, ::-1]
    bgra = np.dstack([bgr, alpha])
    return Exemplar(name, np.ascontiguousarray(bgra), (float(a), float(b)), source)


def _isolated(k: int, polys, shape, clearance: float = 8.0) -> bool:
    """Polygon ``k`` lies inside the image and ``clearance`` px away from every other one."""
    pts = polys[k][1]
    h, w = shape
    if pts[:, 0].min() < clearance or pts[:, 1].min() < clearance or \
            pts[:, 0].max() > w - clearance or pts[:, 1].max() > h - clearance:
        return False
    lo, hi = pts.min(0) - clearance, pts.max(0) + clearance
    for j, (_, q) in enumerate(polys):
        if j != k and (q.max(0) > lo).all() and (q.min(0) < hi).all():
            return False
    return True


def cut_exemplars(checkout: str | Path, part_types=PART_TYPES) -> list[Exemplar]:
    """One exemplar per part type from the shoot :data:`PART_SHOOT`: the isolated, whole
    instance of median length among those no longer than :data:`MAX_LENGTH_PX` on the canvas."""
    root = export_root(checkout)
    names = class_names(root)
    found: dict[str, list] = {n: [] for n in part_types}
    seen = set()
    for source, image_path, label in collect(root)[PART_SHOOT]:
        if source in seen:
            continue  # the export's augmented copies (flips, brightness) of one photograph
        seen.add(source)
        image = cv2.imread(str(image_path))
        polys = _polygons(label, names, image.shape[1], image.shape[0])
        for k, (name, pts) in enumerate(polys):
            if name in found and _isolated(k, polys, image.shape[:2]):
                (_, _), (a, b), _ = cv2.minAreaRect(pts.astype(np.float32))
                if max(a, b) * SCALE <= MAX_LENGTH_PX and min(a, b) * SCALE >= 10:
                    found[name].append((max(a, b), source, image_path, pts))
    out = []
    for name in part_types:
        if not found[name]:
            raise SystemExit(f"no isolated {name} no longer than {MAX_LENGTH_PX / SCALE:.0f} px "
                             f"in the shoot {PART_SHOOT}")
        cands = sorted(found[name], key=lambda c: c[0])
        _, source, image_path, pts = cands[len(cands) // 2]
        out.append(_cut(cv2.imread(str(image_path)), pts, name, source))
    return out


# -- the tables ----------------------------------------------------------------------------

def empty_table(checkout: str | Path, shoot: str) -> np.ndarray:
    """A real table of ``shoot`` with its tools painted out: the photograph whose polygons
    cover the least area, inpainted under every polygon (hands too), its border bands cut."""
    root = export_root(checkout)
    names = class_names(root)
    best = None
    for source, image_path, label in collect(root)[shoot]:
        image = cv2.imread(str(image_path))
        polys = _polygons(label, names, image.shape[1], image.shape[0])
        area = sum(cv2.contourArea(p.astype(np.float32)) for _, p in polys)
        if best is None or area < best[0]:
            best = (area, image, polys)
    _, image, polys = best
    mask = np.zeros(image.shape[:2], np.uint8)
    for _, p in polys:
        cv2.fillPoly(mask, [np.round(p).astype(np.int32)], 255)
    mask = cv2.dilate(mask, np.ones((15, 15), np.uint8))
    table = cv2.inpaint(image, mask, 9, cv2.INPAINT_TELEA)
    h, w = table.shape[:2]
    # the white table's photographs have a striped rail and the webcam's name along the top
    top = int(0.24 * h) if shoot == "20231102" else int(0.04 * h)
    return table[top:int(0.97 * h), int(0.03 * w):int(0.97 * w)]


def tiled(table: np.ndarray, size: int) -> np.ndarray:
    """``table`` at :data:`SCALE`, mirrored out to a ``(size, size)`` canvas around its centre."""
    t = cv2.resize(table, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
    h, w = t.shape[:2]
    py, px = max(0, (size - h) // 2 + 1), max(0, (size - w) // 2 + 1)
    big = cv2.copyMakeBorder(t, py, py, px, px, cv2.BORDER_REFLECT_101)
    y0, x0 = (big.shape[0] - size) // 2, (big.shape[1] - size) // 2
    return np.ascontiguousarray(big[y0:y0 + size, x0:x0 + size])


# -- a layout, a lamp, a camera -------------------------------------------------------------

def layout(rng: np.random.Generator, exemplars: list[Exemplar], copies, centre: np.ndarray,
           radius: float, reach: float) -> tuple[list[int], np.ndarray]:
    """Non-overlapping poses: ``(exemplar index per part, (N, 3) canvas x, y, psi)``; every part
    (its box) lies within ``reach`` of ``centre``, its centre within ``radius``."""
    which = [i for i, n in enumerate(copies) for _ in range(n)]
    for _ in range(2000):
        poses, boxes = [], []
        ok = True
        for i in which:
            w, h = exemplars[i].box_wh
            w, h = w * SCALE, h * SCALE
            for _ in range(400):
                r, a = radius * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
                p = centre + r * np.array([np.cos(a), np.sin(a)])
                psi = rng.uniform(-np.pi, np.pi)
                if r + np.hypot(w, h) / 2 > reach:
                    continue
                rect = ((float(p[0]), float(p[1])), (w + 14, h + 14), float(np.degrees(psi)))
                if all(cv2.rotatedRectangleIntersection(rect, q)[0] == cv2.INTERSECT_NONE
                       for q in boxes):
                    poses.append([p[0], p[1], psi])
                    boxes.append(rect)
                    break
            else:
                ok = False
                break
        if ok:
            return which, np.array(poses)
    raise RuntimeError("no layout found: fewer or smaller parts, or a larger radius")


def pose_matrix(x: float, y: float, psi: float) -> np.ndarray:
    """``(3, 3)`` part frame (box centre at 0, heading +x) -> canvas pixels."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])


def compose(table: np.ndarray, exemplars: list[Exemplar], which: list[int], poses: np.ndarray,
            lamp: np.ndarray, lamp_height: float = 900.0) -> np.ndarray:
    """The lit table with its parts: each part's soft shadow (cast away from the lamp), then the
    part, then the lamp's falloff over everything. ``(S, S, 3)`` uint8."""
    canvas = table.astype(np.float32)
    size = (table.shape[1], table.shape[0])
    for i, pose in zip(which, poses):
        ex = exemplars[i]
        h, w = ex.bgra.shape[:2]
        crop_to_part = np.array([[SCALE, 0, -SCALE * w / 2], [0, SCALE, -SCALE * h / 2],
                                 [0, 0, 1.0]])
        m = pose_matrix(*pose) @ crop_to_part
        away = pose[:2] - lamp
        shift = 6.0 * away / max(np.hypot(*away), 1.0) * (0.5 + np.hypot(*away) / lamp_height)
        ms = m.copy()
        ms[:2, 2] += shift
        shade = cv2.warpAffine(ex.bgra[..., 3], ms[:2], size, flags=cv2.INTER_LINEAR)
        shade = cv2.GaussianBlur(shade, (0, 0), 3.0).astype(np.float32) / 255.0
        canvas *= (1.0 - 0.45 * shade)[..., None]
        warped = cv2.warpAffine(ex.bgra, m[:2], size, flags=cv2.INTER_LINEAR)
        a = warped[..., 3:].astype(np.float32) / 255.0
        canvas = canvas * (1 - a) + warped[..., :3].astype(np.float32) * a
    yy, xx = np.mgrid[0:size[1], 0:size[0]].astype(np.float32)
    d2 = (xx - lamp[0]) ** 2 + (yy - lamp[1]) ** 2
    gain = 0.72 + 0.4 * np.exp(-d2 / (2 * (0.6 * lamp_height) ** 2))
    return np.clip(canvas * gain[..., None], 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Filming:
    """The camera's path over a video: a full turn, a lift (the table shrinks by ``lift``), a
    drift of ``drift`` px; ``frames`` at ``FRAME_SIZE``."""

    frames: int = FRAMES
    turn: float = 2 * np.pi
    lift: float = 0.78
    drift: float = 22.0
    phase: float = 0.0

    def matrix(self, t: float, centre: np.ndarray) -> np.ndarray:
        """``(3, 3)`` canvas pixels -> frame pixels at (fractional) frame ``t``."""
        u = t / max(self.frames - 1, 1)
        ang = self.phase + self.turn * u
        s = 1.0 + (self.lift - 1.0) * (0.5 - 0.5 * np.cos(np.pi * u))
        w, h = FRAME_SIZE
        view = np.array([w / 2 + self.drift * np.sin(2 * np.pi * u + self.phase),
                         h / 2 + self.drift * np.sin(3 * np.pi * u)])
        rot = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        m = np.eye(3)
        m[:2, :2] = rot
        m[:2, 2] = view - rot @ centre
        return m


def _cv(m: np.ndarray) -> np.ndarray:
    """A continuous-pixel affine map as OpenCV's (pixel centres at integers)."""
    out = m[:2].copy()
    out[:, 2] += m[:2, :2].sum(axis=1) * 0.5 - 0.5
    return out


def truth_obbs(exemplars, which, poses, m: np.ndarray) -> np.ndarray:
    """``(N, 5)`` exact boxes in a frame (``m``: canvas -> frame)."""
    from loop_core.geometry import transform_obbs

    boxes = np.array([[*p[:2], exemplars[i].box_wh[0] * SCALE, exemplars[i].box_wh[1] * SCALE,
                       p[2]] for i, p in zip(which, poses)])
    return transform_obbs(boxes, m[:2])


def film(path: Path, scene: np.ndarray, filming: Filming, centre: np.ndarray, seed: int,
         exemplars, which, poses) -> list[np.ndarray]:
    """Write the video; returns each frame's exact boxes."""
    rng = np.random.default_rng(seed)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 15, FRAME_SIZE)
    if not writer.isOpened():
        raise SystemExit(f"{path}: OpenCV cannot write an mp4v video here")
    flicker = np.cumsum(rng.normal(0, 0.01, filming.frames))
    truths = []
    for t in range(filming.frames):
        views = [cv2.warpAffine(scene, _cv(filming.matrix(t + d, centre)), FRAME_SIZE,
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                 for d in np.linspace(-0.25, 0.25, 5)]
        frame = np.mean(np.stack(views).astype(np.float32), axis=0)
        frame = frame * (1.0 + float(np.clip(flicker[t], -0.08, 0.08)))
        frame += rng.normal(0, 2.5, frame.shape).astype(np.float32)
        writer.write(np.clip(frame + 0.5, 0, 255).astype(np.uint8))
        truths.append(truth_obbs(exemplars, which, poses, filming.matrix(t, centre)))
    writer.release()
    return truths


def cvat_xml(task: str, names: list[str], obb: np.ndarray, cls, width: int, height: int,
             frames: int) -> str:
    """What CVAT exports for a video task with frame 0 labelled (CVAT for images 1.1)."""
    labels = "".join(f"<label><name>{n}</name><attributes></attributes></label>" for n in names)
    boxes = "".join(
        f'<box label="{names[c]}" occluded="0" source="manual" xtl="{x - w / 2:.2f}" '
        f'ytl="{y - h / 2:.2f}" xbr="{x + w / 2:.2f}" ybr="{y + h / 2:.2f}" '
        f'rotation="{np.degrees(t) % 360:.2f}" z_order="0"></box>\n'
        for (x, y, w, h, t), c in zip(obb, cls))
    empty = "".join(f'<image id="{i}" name="frame_{i:06d}" width="{width}" height="{height}">'
                    f"</image>\n" for i in range(1, frames))
    return (f'<?xml version="1.0" encoding="utf-8"?>\n<annotations><version>1.1</version>'
            f"<meta><task><name>{task}</name><mode>interpolation</mode><labels>{labels}</labels>"
            f'</task></meta>\n<image id="0" name="frame_000000" width="{width}" height="{height}">'
            f"\n{boxes}</image>\n{empty}</annotations>\n")


def class_table(exemplars: list[Exemplar]) -> str:
    """``labels/loop.yaml``: the user's class table (every part symmetry 1, untextured)."""
    rows = "".join(f"- {{name: {e.name}, ratio: {e.box_wh[0] / e.box_wh[1]:.3f}, symmetry: 1, "
                   f"textured: false}}\n" for e in exemplars)
    return f"format: loop-sidecar\nversion: 1\nclasses:\n{rows}"


def make(checkout: str | Path, out: str | Path, frames: int = FRAMES,
         test_frames: int | None = None) -> Path:
    """Film both videos into ``out`` (see the module docstring), the first of ``frames`` frames,
    the second of ``test_frames`` (default: as many); returns ``out``."""
    from loop_core.io import atomic_write_json, atomic_write_text

    out = Path(out)
    for sub in ("videos", "new_table", "labels", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    exemplars = cut_exemplars(checkout)
    names = [e.name for e in exemplars]
    size = 1100
    centre = np.array([size / 2, size / 2])
    # the parts stay wholly in view: the box's reach from the view's centre, at the lowest camera
    reach = min(FRAME_SIZE) / 2 - Filming().drift - 4
    firsts = []
    for video, seed, lamp, phase in (("parts_a", 11, (380.0, 430.0), 0.0),
                                     ("parts_b", 23, (720.0, 640.0), 1.3)):
        rng = np.random.default_rng(seed)
        table = tiled(empty_table(checkout, TABLE_SHOOTS[video]), size)
        which, poses = layout(rng, exemplars, COPIES, centre, reach - 20, reach)
        scene = compose(table, exemplars, which, poses, np.array(lamp))
        length = frames if video == "parts_a" or test_frames is None else test_frames
        filming = Filming(frames=length, phase=phase)
        folder = "videos" if video == "parts_a" else "new_table"
        truths = film(out / folder / f"{video}.mp4", scene, filming, centre, seed, exemplars,
                      which, poses)
        cls = np.array(which)
        if video == "parts_a":  # the user's labels of frame 0: a careful person's boxes
            lab = truths[0].copy()
            lab[:, :2] += rng.normal(0, 0.7, (len(lab), 2))
            lab[:, 4] += np.radians(rng.normal(0, 0.5, len(lab)))
            atomic_write_text(out / "labels" / f"{video}.xml",
                              cvat_xml(video, names, lab, cls, *FRAME_SIZE, frames))
        atomic_write_json(out / "truth" / f"{video}.json",
                          {"classes": names, "cls": cls.tolist(),
                           "frames": [t.round(4).tolist() for t in truths]})
        cap = cv2.VideoCapture(str(out / folder / f"{video}.mp4"))
        firsts.append(cap.read()[1])
        cap.release()
    atomic_write_text(out / "labels" / "loop.yaml", class_table(exemplars))
    atomic_write_json(out / "parts.json", [{"name": e.name, "source": e.source,
                                            "box_px": [round(v * SCALE, 2) for v in e.box_wh]}
                                           for e in exemplars])
    cv2.imwrite(str(out / "contact.png"), np.hstack(firsts))
    return out


def score_predictions(truth_path: Path, predictions: Path) -> dict:
    """``loop predict``'s ``predictions.jsonl`` on a video against its exact boxes: recall,
    precision, F at the threshold ``loop predict`` used, AP-free (only what it kept), heading
    flips, median heading and centre errors of the true positives (IoU > 0.5)."""
    from loop_core.evaluation import evaluate

    truth = json.loads(Path(truth_path).read_text())
    names = truth["classes"]
    index = {n: i for i, n in enumerate(names)}
    rows = {}
    for line in Path(predictions).read_text().splitlines():
        r = json.loads(line)
        rows[r["image"]] = r
    gts, preds = [], []
    for t, boxes in enumerate(truth["frames"]):
        gts.append({"obb": np.asarray(boxes, float).reshape(-1, 5),
                    "cls": np.asarray(truth["cls"], np.int64)})
        inst = rows.get(f"{t:06d}.jpg", {"instances": []})["instances"]
        inst = [i for i in inst if i["class"] in index]
        preds.append({"obb": np.array([i["obb"] for i in inst], float).reshape(-1, 5),
                      "cls": np.array([index[i["class"]] for i in inst], np.int64),
                      "score": np.array([i["score"] for i in inst], float)})
    res = evaluate(gts, preds, len(names), symmetry=[1] * len(names), class_names=names)
    g, pose = res["groups"]["global"], res["pose"]["global"]
    per_class = {names[c]: round(float(row["recall"] or 0.0), 3)
                 for c, row in enumerate(res["per_class"])}
    return {"recall": g["recall"], "precision": g["precision"], "F": g["fscore"],
            "flip_rate": pose["flip_rate"], "median_heading_deg": pose["median_heading_deg"],
            "median_centre_px": pose["median_centre_px"], "mean_iou_tp": pose["mean_iou"],
            "tp": pose["tp"], "frames": len(gts), "parts": int(sum(len(g["cls"]) for g in gts)),
            "recall_per_part": per_class}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.uservideo",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("checkout", help="a checkout of github.com/congtongc/Rokey")
    parser.add_argument("out", help="the user's folder to write (videos/, labels/, truth/)")
    parser.add_argument("--frames", type=int, default=FRAMES)
    args = parser.parse_args(argv)
    out = make(args.checkout, args.out, args.frames)
    print(f"{out}: videos/parts_a.mp4 (labelled: labels/parts_a.xml), new_table/parts_b.mp4 "
          f"(truth/parts_b.json), contact.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
