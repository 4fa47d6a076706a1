"""Image motion between two frames of a tabletop video: ORB features, ratio-test matching and a
RANSAC similarity (rotation + uniform scale + translation), refined on its inliers.

Units: pixels of the full-resolution frame everywhere, in continuous coordinates: pixel ``(i, j)``
covers ``[i, i+1) x [j, j+1)``, so the centre of the top-left pixel is ``(0.5, 0.5)`` (the
convention of ``loop_core.synth``, COCO and torchvision boxes; OpenCV's keypoints put pixel
centres on integers and are shifted here). Features may be detected on a reduced copy of the frame
(``detect_scale`` < 1, a speed-up); their positions are mapped back to full-resolution pixels, so
every motion returned here is in full-resolution pixels.

A motion is a ``(3, 3)`` float64 matrix ``[[s*R, t], [0, 0, 1]]`` mapping a point ``(x, y, 1)`` of
the source frame to the destination frame (x right, y down). Its 2x3 top is what
``loop_core.geometry.transform_obbs`` takes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Features:
    """ORB features of one frame.

    :param points: ``(K, 2)`` float64 keypoint positions, full-resolution pixels.
    :param descriptors: ``(K, 32)`` uint8 ORB descriptors (``None`` when ``K == 0``).
    :param shape: ``(height, width)`` of the full-resolution frame.
    """

    points: np.ndarray
    descriptors: np.ndarray | None
    shape: tuple[int, int]

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class MotionEstimate:
    """The similarity from a source frame to a destination frame and how well it is supported.

    :param matrix: ``(3, 3)`` source -> destination, or ``None`` when it could not be estimated.
    :param matches: ratio-test matches.
    :param inliers: matches within the refinement threshold of the final motion.
    :param rms: RMS reprojection error of the inliers, pixels (``nan`` without a motion).
    :param src: ``(M, 2)`` matched source points; ``dst`` the destination points.
    :param inlier_mask: ``(M,)`` bool.
    :param residuals: ``(M,)`` reprojection error of every match under ``matrix``, pixels.
    """

    matrix: np.ndarray | None
    matches: int
    inliers: int
    rms: float
    src: np.ndarray
    dst: np.ndarray
    inlier_mask: np.ndarray
    residuals: np.ndarray

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0


class FeatureExtractor:
    """ORB on a (possibly reduced) grey copy of each frame.

    :param nfeatures: ORB's maximum number of keypoints.
    :param scale_factor: ORB pyramid ratio (> 1).
    :param nlevels: ORB pyramid levels.
    :param detect_scale: resize factor applied before detection, in ``(0, 1]``; positions are
        mapped back to full resolution.
    :param fast_threshold: ORB's FAST threshold (lower finds corners on weak texture).
    :param mask: optional ``(H, W)`` uint8/bool full-resolution mask; zero = never detect there.
    """

    def __init__(self, nfeatures: int = 600, scale_factor: float = 1.2, nlevels: int = 8,
                 detect_scale: float = 0.5, fast_threshold: int = 12,
                 mask: np.ndarray | None = None):
        if not 0 < detect_scale <= 1:
            raise ValueError(f"detect_scale must be in (0, 1], got {detect_scale}")
        if scale_factor <= 1:
            raise ValueError(f"ORB scale_factor must be > 1, got {scale_factor}")
        if nfeatures < 10:
            raise ValueError(f"nfeatures must be at least 10, got {nfeatures}")
        self.detect_scale = float(detect_scale)
        self._factor = float(scale_factor)
        edge = max(8, int(round(31 * detect_scale)))
        self._orb = cv2.ORB_create(nfeatures=int(nfeatures), scaleFactor=float(scale_factor),
                                   nlevels=int(nlevels), edgeThreshold=edge, patchSize=31,
                                   fastThreshold=int(fast_threshold))
        self._mask_full = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
        self._mask_small: np.ndarray | None = None

    def _small_mask(self, shape: tuple[int, int]) -> np.ndarray | None:
        if self._mask_full is None:
            return None
        if self._mask_full.shape != shape:
            raise ValueError(f"mask has shape {self._mask_full.shape}, frames are {shape} (H, W)")
        if self._mask_small is None:
            if self.detect_scale == 1:
                self._mask_small = self._mask_full
            else:
                size = self._reduced_size(shape)
                self._mask_small = cv2.resize(self._mask_full, size, interpolation=cv2.INTER_NEAREST)
        return self._mask_small

    def _reduced_size(self, shape: tuple[int, int]) -> tuple[int, int]:
        h, w = shape
        return max(1, int(round(w * self.detect_scale))), max(1, int(round(h * self.detect_scale)))

    def __call__(self, gray: np.ndarray) -> Features:
        """Features of a grey ``(H, W)`` uint8 frame."""
        shape = gray.shape[:2]
        if self.detect_scale == 1:
            small = gray
            fx = fy = 1.0
        else:
            size = self._reduced_size(shape)
            small = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            fx, fy = shape[1] / size[0], shape[0] / size[1]
        kps, desc = self._orb.detectAndCompute(small, self._small_mask(shape))
        if not kps or desc is None:
            return Features(np.zeros((0, 2)), None, shape)
        pts = np.array([kp.pt for kp in kps], dtype=np.float64)
        level = np.array([kp.octave & 0xFF for kp in kps], dtype=np.int64)
        pts = self._to_full(pts, level, small.shape[:2]) * np.array([fx, fy])
        return Features(pts, desc, shape)

    def _to_full(self, pts: np.ndarray, level: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Continuous coordinates in the detection image from ORB's keypoints.

        ORB reports ``pt_level * factor**level`` with ``pt_level`` on the integer grid of a level
        resized to ``round(W / factor**level)``; that pixel's centre is, continuously,
        ``(pt_level + 0.5) * W / W_level`` (the plain product is off by up to half a level
        pixel, a bias that does not average out)."""
        h, w = shape
        nominal = self._factor ** level
        w_l = np.maximum(np.round(w / nominal), 1.0)
        h_l = np.maximum(np.round(h / nominal), 1.0)
        ratio = np.column_stack([w / w_l, h / h_l])
        return (pts / nominal[:, None] + 0.5) * ratio


class Matcher:
    """Brute-force Hamming kNN matching (k = 2) with Lowe's ratio test.

    :param ratio: keep a match when its distance is below ``ratio`` times the second best.
    """

    def __init__(self, ratio: float = 0.8):
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        self.ratio = float(ratio)
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)

    def __call__(self, src: Features, dst: Features) -> tuple[np.ndarray, np.ndarray]:
        """Matched points ``(src_pts (M, 2), dst_pts (M, 2))``, one match per destination point."""
        empty = (np.zeros((0, 2)), np.zeros((0, 2)))
        if len(src) < 2 or len(dst) < 1:
            return empty
        pairs = self._bf.knnMatch(dst.descriptors, src.descriptors, k=2)
        qi, ti = [], []
        for pair in pairs:
            if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
                qi.append(pair[0].queryIdx)
                ti.append(pair[0].trainIdx)
        if not qi:
            return empty
        return src.points[np.asarray(ti)], dst.points[np.asarray(qi)]


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares similarity (Umeyama, no reflection) taking ``src`` onto ``dst``.

    :param src: ``(M, 2)`` points, ``dst``: ``(M, 2)``; needs M >= 2 distinct points.
    :returns: ``(3, 3)`` matrix or ``None`` when degenerate.
    """
    if len(src) < 2:
        return None
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var = (a * a).sum()
    if var <= 1e-12:
        return None
    # for a similarity [[p, -q], [q, p]]: p = sum(a.b)/var, q = sum(a x b)/var
    p = (a * b).sum() / var
    q = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum() / var
    lin = np.array([[p, -q], [q, p]])
    t = mu_d - lin @ mu_s
    return np.array([[p, -q, t[0]], [q, p, t[1]], [0.0, 0.0, 1.0]])


def apply(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ``(M, 2)`` points by a ``(3, 3)`` affine matrix."""
    return pts @ matrix[:2, :2].T + matrix[:2, 2]


def estimate_similarity(src: np.ndarray, dst: np.ndarray, ransac_threshold: float = 3.0,
                        refine_threshold: float = 2.0, max_iters: int = 2000,
                        confidence: float = 0.995, refine_rounds: int = 2) -> MotionEstimate:
    """RANSAC ``cv2.estimateAffinePartial2D`` then least-squares re-fits on the inliers.

    :param src: ``(M, 2)`` source points (full-resolution pixels); ``dst`` their matches.
    :param ransac_threshold: RANSAC inlier distance, pixels.
    :param refine_threshold: inlier distance for the least-squares re-fits, pixels (each round
        re-selects the inliers of the current fit among all matches, then re-fits on them).
    """
    m = len(src)
    none = MotionEstimate(None, m, 0, float("nan"), src, dst, np.zeros(m, bool), np.full(m, np.inf))
    if m < 3:
        return none
    aff, mask = cv2.estimateAffinePartial2D(
        src.astype(np.float32), dst.astype(np.float32), method=cv2.RANSAC,
        ransacReprojThreshold=float(ransac_threshold), maxIters=int(max_iters),
        confidence=float(confidence), refineIters=10)
    if aff is None or mask is None:
        return none
    matrix = np.vstack([aff.astype(np.float64), [0.0, 0.0, 1.0]])
    inl = mask.ravel().astype(bool)
    for _ in range(refine_rounds):
        if inl.sum() < 3:
            break
        refit = fit_similarity(src[inl], dst[inl])
        if refit is None:
            break
        matrix = refit
        res = np.linalg.norm(apply(matrix, src) - dst, axis=1)
        new = res < refine_threshold
        if new.sum() < 3 or np.array_equal(new, inl):
            inl = new if new.sum() >= 3 else inl
            break
        inl = new
    res = np.linalg.norm(apply(matrix, src) - dst, axis=1)
    n_in = int(inl.sum())
    rms = float(np.sqrt(np.mean(res[inl] ** 2))) if n_in else float("nan")
    return MotionEstimate(matrix, m, n_in, rms, src, dst, inl, res)


def decompose(matrix: np.ndarray) -> tuple[float, float, np.ndarray]:
    """``(rotation radians (-pi, pi], scale, translation (2,))`` of a similarity matrix."""
    rot = float(np.arctan2(matrix[1, 0], matrix[0, 0]))
    scale = float(np.sqrt(abs(np.linalg.det(matrix[:2, :2]))))
    return rot, scale, matrix[:2, 2].copy()


def inside_fraction(matrix: np.ndarray, pts: np.ndarray, shape: tuple[int, int]) -> float:
    """Fraction of ``(K, 2)`` points that ``matrix`` maps inside an image of ``shape`` (H, W).

    Used as the overlap of a keyframe (its keypoints) with the current frame.
    """
    if len(pts) == 0:
        return 0.0
    q = apply(matrix, pts)
    h, w = shape
    ok = (q[:, 0] >= 0) & (q[:, 0] <= w) & (q[:, 1] >= 0) & (q[:, 1] <= h)
    return float(ok.mean())


def homography_gain(src: np.ndarray, dst: np.ndarray, residuals: np.ndarray,
                    threshold: float = 3.0) -> float:
    """How many more matches a homography explains than the similarity: ``n_H / n_S``.

    ``n_S`` counts the matches whose ``residuals`` under the similarity are below ``threshold``
    pixels; ``n_H`` the inliers of a RANSAC homography fitted to all matches at the same
    threshold. About 1 when the similarity hypothesis holds (camera parallel to the table: the
    homography's extra freedom buys nothing); well above 1 when the camera is tilted, since the
    similarity then only fits a part of the image. ``nan`` when no homography can be fitted.
    """
    if len(src) < 8:
        return float("nan")
    hom, mask = cv2.findHomography(src.astype(np.float32), dst.astype(np.float32), cv2.RANSAC,
                                   float(threshold))
    if hom is None or mask is None or mask.sum() < 8:
        return float("nan")
    n_s = int((residuals < threshold).sum())
    return float(mask.sum() / max(n_s, 1))
