"""The cell camera's calibration: OpenCV's intrinsics and distortion from checkerboard views, and
the table plane from one view of the board lying on the table; poses in table millimetres.

Frames and units
----------------
* Image: LOOP's continuous pixel coordinates (docs/formats.md, "Pixel coordinates": the centre of the top-left pixel is
  ``(0.5, 0.5)``). ``K`` and ``dist`` are OpenCV's own (pixel centres at integers), so that any
  OpenCV program can use the file as it is; the half-pixel shift between the two is made here
  and nowhere else (:func:`Calibration.undistort`).
* Table: millimetres on the plane of the board's top face, read from the board itself (so the
  same board laid the same way gives the same frame, whatever the camera): ``x`` runs along the
  board's side with an even number of squares, from the side whose two corner squares are black
  to the other; ``y`` runs along the other side, turned so that the frame has the image's
  handedness (a heading that turns clockwise on screen turns clockwise on the table seen from the
  camera: LOOP's angle convention holds in millimetres as in pixels); the origin is the
  inner corner nearest the black side's corner at ``y`` = 0. Such a board must have an even
  number of squares along one side and an odd number along the other (:func:`board_grid`).
* A pose on the table is ``(x_mm, y_mm, heading_deg)``, the heading in ``[0, 360)`` measured
  from the table's ``x`` axis towards its ``y`` axis.

The file (:meth:`Calibration.save`) is YAML: ``K``, ``dist``, ``image_size``, the homography
``table_from_pixels`` (undistorted LOOP pixel coordinates -> table mm), the reprojection errors
and the board it was made with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from loop_core.errors import UserError

#: the largest RMS reprojection error (pixels) a calibration is accepted with by default
MAX_RMS_PX = 1.0
#: image suffixes a board folder is read from
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class CalibrationError(UserError, ValueError):
    """A board that is not found, too few views, an error over the limit, a file that is not a
    calibration: the message names the file and the fix."""


@dataclass(frozen=True)
class Board:
    """A checkerboard: ``cols x rows`` inner corners, squares of ``square_mm``."""

    cols: int
    rows: int
    square_mm: float

    def __post_init__(self):
        if not (int(self.cols) == self.cols >= 2 and int(self.rows) == self.rows >= 2):
            raise CalibrationError(f"board: cols={self.cols} rows={self.rows}: the inner corners "
                                   f"along each side, whole numbers >= 2 (a 10 x 7 squares board "
                                   f"has cols=9 rows=6)")
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise CalibrationError(f"board: square_mm={self.square_mm}: the side of one square, "
                                   f"millimetres > 0")

    @property
    def pattern(self) -> tuple[int, int]:
        return int(self.cols), int(self.rows)

    def object_points(self) -> np.ndarray:
        """``(cols * rows, 2)`` mm, in OpenCV's corner order (row by row)."""
        x, y = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float64) * self.square_mm


def find_corners(image: np.ndarray, board: Board) -> np.ndarray | None:
    """The board's inner corners in ``image`` (grey or BGR), OpenCV's pixel convention, sub-pixel:
    ``(cols * rows, 2)``, or ``None`` when the whole board is not found."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCornersSB(grey, board.pattern,
                                                 cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
    if not found:
        return None
    return corners.reshape(-1, 2).astype(np.float64)


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CalibrationError(f"{path}: not an image OpenCV can read; use PNG or JPEG files")
    return image


def _board_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise CalibrationError(f"images={folder}: no such folder; give the folder of the "
                               f"checkerboard views")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(paths) < 3:
        raise CalibrationError(f"{folder}: {len(paths)} images; OpenCV's calibration needs at "
                               f"least 3 views of the board (10-20, tilted every way, are better)")
    return paths


@dataclass(frozen=True)
class Calibration:
    """A calibrated cell camera (see the module docstring for the frames).

    :param K: ``(3, 3)`` OpenCV camera matrix. :param dist: OpenCV distortion coefficients.
    :param image_size: ``(width, height)`` pixels of the camera's images.
    :param table_from_pixels: ``(3, 3)`` homography, undistorted LOOP pixel coordinates -> table mm.
    :param rms_px: RMS reprojection error of the intrinsics over the board views (pixels).
    :param table_rms_mm: RMS error of the table homography at the board's corners (mm).
    :param board: the board. :param views: how many views the intrinsics come from.
    :param camera_from_table: ``(R, t)``: a table point ``(x_mm, y_mm, 0)`` is ``R @ p + t`` (mm)
        in the camera's optical frame (OpenCV's: ``x`` right, ``y`` down, ``z`` along the view),
        from the board on the table (``cv2.solvePnP``); ``None`` in a file without it.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    table_from_pixels: np.ndarray
    rms_px: float
    table_rms_mm: float
    board: Board
    views: int
    camera_from_table: tuple | None = None  # (R (3, 3), t (3,) mm): table point -> camera frame

    # -- pixels -> millimetres ------------------------------------------------------------

    def undistort(self, points: np.ndarray) -> np.ndarray:
        """Where points of the camera's image ``(..., 2)`` (LOOP pixels) would be without lens
        distortion (LOOP pixels of the same camera matrix)."""
        pts = np.asarray(points, np.float64)
        flat = pts.reshape(-1, 1, 2) - 0.5
        out = cv2.undistortPointsIter(flat, self.K, self.dist, None, self.K,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9))
        return out.reshape(pts.shape) + 0.5

    def to_table(self, points: np.ndarray) -> np.ndarray:
        """Image points ``(..., 2)`` (LOOP pixels, as the camera took them) -> table mm ``(..., 2)``."""
        u = self.undistort(points)
        h = self.table_from_pixels
        q = u @ h[:2, :2].T + h[:2, 2]
        w = u @ h[2, :2] + h[2, 2]
        return q / w[..., None]

    def poses(self, obbs: np.ndarray) -> np.ndarray:
        """OBBs ``(N, 5)`` (pixels, ``loop_core.geometry``) -> ``(N, 5)`` table poses ``(x_mm, y_mm,
        heading_deg, length_mm, width_mm)``: the centre, the heading of the box's first edge and
        the box's side lengths, each measured on the table (the lens and the perspective
        undone)."""
        o = np.asarray(obbs, np.float64).reshape(-1, 5)
        c, w, h, t = o[:, :2], o[:, 2], o[:, 3], o[:, 4]
        u = np.stack([np.cos(t), np.sin(t)], axis=1)
        v = np.stack([-np.sin(t), np.cos(t)], axis=1)
        pts = np.stack([c, c - u * (w / 2)[:, None], c + u * (w / 2)[:, None],
                        c - v * (h / 2)[:, None], c + v * (h / 2)[:, None]], axis=1)
        m = self.to_table(pts)  # (N, 5, 2)
        along = m[:, 2] - m[:, 1]
        heading = np.degrees(np.arctan2(along[:, 1], along[:, 0])) % 360.0
        length = np.linalg.norm(along, axis=1)
        width = np.linalg.norm(m[:, 4] - m[:, 3], axis=1)
        return np.column_stack([m[:, 0], heading, length, width])

    def mm_per_px(self) -> float:
        """Millimetres per pixel at the image centre (for the record; :meth:`to_table` is exact)."""
        w, h = self.image_size
        c = np.array([[w / 2, h / 2], [w / 2 + 1, h / 2], [w / 2, h / 2 + 1]])
        m = self.to_table(c)
        return float(0.5 * (np.linalg.norm(m[1] - m[0]) + np.linalg.norm(m[2] - m[0])))

    def robot_poses(self, obbs: np.ndarray, base_from_camera: tuple) -> np.ndarray:
        """OBBs ``(N, 5)`` -> ``(N, 4)`` poses in the robot's base frame: ``(x_m, y_m, z_m,
        yaw_deg)``, the part's centre on the table plane and its heading turned into the base
        frame (the angle of the heading's direction projected onto the base's ``xy`` plane, from
        ``x`` towards ``y``). ``base_from_camera`` is ``(R, t_m)`` (:func:`read_handeye`)."""
        if self.camera_from_table is None:
            raise CalibrationError("this calibration has no camera pose over the table (a file "
                                   "of an older loop calibrate): calibrate again")
        R_ct, t_ct = (np.asarray(a, np.float64) for a in self.camera_from_table)
        R_bc, t_bc = (np.asarray(a, np.float64) for a in base_from_camera)
        poses = self.poses(obbs)
        h = np.radians(poses[:, 2])
        p = np.column_stack([poses[:, :2], np.zeros(len(poses))])
        centre = (p @ R_ct.T + t_ct) / 1000.0 @ R_bc.T + t_bc
        d = np.column_stack([np.cos(h), np.sin(h), np.zeros(len(h))]) @ R_ct.T @ R_bc.T
        yaw = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0
        return np.column_stack([centre, yaw])

    # -- file -------------------------------------------------------------------------------

    def as_dict(self) -> dict:
        return {"K": self.K.tolist(), "dist": self.dist.ravel().tolist(),
                "image_size": list(self.image_size),
                "table_from_pixels": self.table_from_pixels.tolist(),
                "rms_px": float(self.rms_px), "table_rms_mm": float(self.table_rms_mm),
                "mm_per_px": self.mm_per_px(),
                "board": {"cols": int(self.board.cols), "rows": int(self.board.rows),
                          "square_mm": float(self.board.square_mm)},
                "views": int(self.views),
                **({} if self.camera_from_table is None else {"camera_from_table": {
                    "R": np.asarray(self.camera_from_table[0]).tolist(),
                    "t_mm": np.asarray(self.camera_from_table[1]).ravel().tolist()}})}

    def save(self, path: str | Path) -> None:
        """Write the YAML file atomically."""
        import yaml

        from loop_core.io import atomic_write_text

        text = ("# LOOP camera calibration (loop calibrate): K and dist are OpenCV's; "
                "table_from_pixels maps\n# undistorted pixels (pixel centres at +0.5) to table "
                "millimetres (loop_core.cell.calibration)\n")
        atomic_write_text(path, text + yaml.safe_dump(self.as_dict(), sort_keys=False))

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """Read a file written by :meth:`save`; a file that is not one is refused naming it."""
        import yaml

        path = Path(path)
        fix = "give the file `loop calibrate` wrote (calibration.yaml)"
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise CalibrationError(f"calibration={path}: no such file; {fix}") from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            raise CalibrationError(f"{path}: not a calibration file (not YAML{where}); "
                                   f"{fix}") from None
        except (OSError, UnicodeDecodeError) as err:
            raise CalibrationError(f"{path}: not a calibration file ({type(err).__name__}); "
                                   f"{fix}") from None
        try:
            K = np.array(data["K"], np.float64).reshape(3, 3)
            H = np.array(data["table_from_pixels"], np.float64).reshape(3, 3)
            dist = np.array(data["dist"], np.float64).ravel()
            size = tuple(int(v) for v in data["image_size"])
            b = data["board"]
            board = Board(int(b["cols"]), int(b["rows"]), float(b["square_mm"]))
            pose = data.get("camera_from_table")
            pose = None if pose is None else (np.array(pose["R"], np.float64).reshape(3, 3),
                                              np.array(pose["t_mm"], np.float64).reshape(3))
            out = cls(K, dist, (size[0], size[1]), H, float(data["rms_px"]),
                      float(data["table_rms_mm"]), board, int(data["views"]), pose)
        except (TypeError, KeyError, ValueError, IndexError) as err:
            raise CalibrationError(f"{path}: not a calibration file (bad or missing "
                                   f"{err}); {fix}") from None
        finite = all(np.isfinite(a).all() for a in (K, H, dist))
        if not finite or dist.size not in (4, 5, 8, 12, 14) or abs(np.linalg.det(H)) < 1e-18:
            raise CalibrationError(f"{path}: not a calibration file (K, dist or "
                                   f"table_from_pixels is not a finite camera); {fix}")
        return out


def _corner_square_grey(grey: np.ndarray, grid: np.ndarray, i: int, j: int) -> float:
    """Mean grey of the board's corner square just outside inner corner ``grid[i, j]``."""
    di, dj = (1 if i == 0 else -1), (1 if j == 0 else -1)
    inward = grid[i + di, j + dj] - grid[i, j]
    centre = grid[i, j] - 0.5 * inward
    r = max(1, int(0.2 * np.linalg.norm(inward)))
    x, y = int(round(centre[0])), int(round(centre[1]))
    patch = grey[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1]
    return float(patch.mean()) if patch.size else float("nan")


def board_grid(corners: np.ndarray, board: Board, grey: np.ndarray) -> np.ndarray:
    """OpenCV's corners ``(cols * rows, 2)`` as the grid ``(R, C, 2)`` of the table frame: ``C``
    along the board's side with an even number of squares, from the side whose two corner squares
    are black to the other, and the rows ordered so that the frame turns as the image does.

    :raises CalibrationError: a board with an even or an odd number of squares along both sides
        (it looks the same turned half a turn, so no frame can be read from it).
    """
    if (board.cols + 1 + board.rows + 1) % 2 == 0:
        raise CalibrationError(f"board {board.cols + 1}x{board.rows + 1} squares (cols={board.cols} "
                               f"rows={board.rows} inner corners) looks the same turned half a "
                               f"turn, so the table's axes cannot be read from it; use a board with "
                               f"an even number of squares along one side and an odd number along "
                               f"the other (OpenCV's advice), e.g. 10x7 squares: cols=9 rows=6")
    grid = corners.reshape(board.rows, board.cols, 2)
    if (board.cols + 1) % 2:  # the even side runs along OpenCV's columns
        grid = grid.transpose(1, 0, 2)
    first = _corner_square_grey(grey, grid, 0, 0) + _corner_square_grey(grey, grid, -1, 0)
    last = _corner_square_grey(grey, grid, 0, -1) + _corner_square_grey(grey, grid, -1, -1)
    if first > last:  # the black corners are at the far end
        grid = grid[:, ::-1]
    rows, cols = grid.shape[:2]
    mm = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2) * 1.0
    h, _ = cv2.findHomography(grid.reshape(-1, 2), mm, 0)
    if np.linalg.det(_jacobian(h, grid.reshape(-1, 2).mean(axis=0))) < 0:
        grid = grid[::-1]
    return np.ascontiguousarray(grid)


def table_homography(grid: np.ndarray, board: Board, K: np.ndarray, dist: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """The homography undistorted LOOP pixels -> table mm from the board's grid on the table
    (:func:`board_grid`, OpenCV pixels), and its RMS error at the corners (mm)."""
    probe = Calibration(K, dist, (0, 0), np.eye(3), 0.0, 0.0, board, 0)
    rows, cols = grid.shape[:2]
    pix = probe.undistort(grid.reshape(-1, 2) + 0.5)
    mm = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2) \
        * float(board.square_mm)
    h, _ = cv2.findHomography(pix, mm, 0)
    q = np.c_[pix, np.ones(len(pix))] @ h.T
    q = q[:, :2] / q[:, 2:3]
    rms = float(np.sqrt(np.mean(np.sum((q - mm) ** 2, axis=1))))
    return h / h[2, 2], rms


def _jacobian(h: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``d(H p) / dp`` (2x2) of a homography at a point."""
    x, y = p
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    return np.array([[h[0, 0] - u * h[2, 0], h[0, 1] - u * h[2, 1]],
                     [h[1, 0] - v * h[2, 0], h[1, 1] - v * h[2, 1]]]) / w


def calibrate(images: str | Path, table_image: str | Path, board: Board,
              max_rms_px: float = MAX_RMS_PX, progress: bool = False) -> Calibration:
    """Calibrate from a folder of board views and one image of the board lying on the table.

    :param images: folder of checkerboard views by the cell's camera (at least 3; the table
        image may be one of them).
    :param table_image: an image of the board lying flat on the table, the camera in its
        working pose.
    :param max_rms_px: refuse a calibration whose reprojection RMS is larger.
    :raises CalibrationError: a board not found (naming the images), images of two sizes, an
        error over the limit.
    """
    from tqdm.auto import tqdm

    board = Board(int(board.cols), int(board.rows), float(board.square_mm))
    if not (math.isfinite(max_rms_px) and max_rms_px > 0):
        raise CalibrationError(f"max_rms_px={max_rms_px}: a number of pixels > 0")
    paths = _board_images(Path(images))
    found, missing, size = [], [], None
    for path in tqdm(paths, desc="finding the board", unit="image", disable=not progress):
        image = _read(path)
        if size is None:
            size = (image.shape[1], image.shape[0])
        elif (image.shape[1], image.shape[0]) != size:
            raise CalibrationError(f"{path}: {image.shape[1]}x{image.shape[0]} pixels, the others "
                                   f"{size[0]}x{size[1]}; every view must come from the cell's "
                                   f"camera at one resolution")
        corners = find_corners(image, board)
        (found if corners is not None else missing).append((path, corners))
    if len(found) < 3:
        names = ", ".join(p.name for p, _ in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise CalibrationError(f"{images}: the {board.cols}x{board.rows} board (inner corners) "
                               f"was found in {len(found)} of {len(paths)} images (not in "
                               f"{names}); check board.cols and board.rows count the inner "
                               f"corners, and that the whole board is in view")
    obj = np.c_[board.object_points(), np.zeros(board.cols * board.rows)].astype(np.float32)
    rms, K, dist, _, _ = cv2.calibrateCamera([obj] * len(found),
                                             [c.astype(np.float32).reshape(-1, 1, 2) for _, c in found],
                                             size, None, None)
    if not math.isfinite(rms) or rms > max_rms_px:
        raise CalibrationError(f"{images}: reprojection error {rms:.2f} px over max_rms_px="
                               f"{max_rms_px:g}; drop blurred views, add views tilted every way, "
                               f"or check board.square_mm")
    table = Path(table_image)
    image = _read(table)
    if (image.shape[1], image.shape[0]) != size:
        raise CalibrationError(f"table_image={table}: {image.shape[1]}x{image.shape[0]} pixels, "
                               f"the views {size[0]}x{size[1]}; take it with the same camera")
    corners = find_corners(image, board)
    if corners is None:
        raise CalibrationError(f"table_image={table}: the {board.cols}x{board.rows} board was "
                               f"not found; lay the whole board flat on the table in view")
    grid = board_grid(corners, board, image)
    H, table_rms = table_homography(grid, board, K, dist.ravel())
    rows, cols = grid.shape[:2]
    obj = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2) \
        * float(board.square_mm)
    ok, rvec, tvec = cv2.solvePnP(np.c_[obj, np.zeros(len(obj))].astype(np.float64),
                                  grid.reshape(-1, 1, 2).astype(np.float64), K, dist)
    pose = (cv2.Rodrigues(rvec)[0], tvec.ravel()) if ok else None
    return Calibration(K, dist.ravel(), size, H, float(rms), table_rms, board, len(found), pose)


def read_handeye(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t_m)`` of a camera-to-robot calibration as easy_handeye writes it (a YAML file with
    ``eye_on_hand: false`` and ``transformation: {qw, qx, qy, qz, x, y, z}``: the camera's optical
    frame in the robot's base frame, metres): a camera point ``p`` is ``R @ p + t`` in the base
    frame. A camera on the robot's hand (``eye_on_hand: true``) needs the hand's pose at each
    image and is refused."""
    import yaml

    path = Path(path)
    fix = "give the YAML file easy_handeye saved for a camera fixed over the cell"
    try:
        data = yaml.safe_load(path.read_text())
        if data.get("eye_on_hand"):
            raise CalibrationError(f"{path}: eye_on_hand is true: a camera on the robot's hand "
                                   f"moves with it, so its parts' base-frame poses need the "
                                   f"hand's pose at each image; LOOP takes a fixed camera "
                                   f"(eye_on_hand: false)")
        t = data["transformation"]
        q = np.array([float(t[k]) for k in ("qw", "qx", "qy", "qz")])
        xyz = np.array([float(t[k]) for k in ("x", "y", "z")])
    except CalibrationError:
        raise
    except FileNotFoundError:
        raise CalibrationError(f"handeye={path}: no such file; {fix}") from None
    except (OSError, AttributeError, KeyError, TypeError, ValueError, yaml.YAMLError) as err:
        raise CalibrationError(f"{path}: not an easy_handeye calibration ({type(err).__name__}: "
                               f"{err}); {fix}") from None
    norm = float(np.linalg.norm(q))
    if not (np.isfinite(q).all() and np.isfinite(xyz).all() and abs(norm - 1.0) < 1e-3):
        raise CalibrationError(f"{path}: its rotation quaternion has norm {norm:.4f}, not 1 (or a "
                               f"value is not finite); {fix}")
    w, x, y, z = q / norm
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return R, xyz
