"""Sub-pixel, sub-degree alignment of a part's template to an image (Gauss-Newton, similarity).

A template has two channels, both compared after a weighted zero-mean, unit-variance
normalisation (so exposure, white balance and contrast changes do not matter):

* ``intensity`` - the grey levels of the part's top face (print, texture, shading);
* ``edges`` - the gradient magnitude over the top face and a margin around it, which carries
  the silhouette whatever the polarity of the part against the background (an untextured part
  has nothing else).

:func:`align` maximises their correlation over the similarity ``p = (a, b, tx, ty)`` of
``loop_core.pose.warp`` by Gauss-Newton with a forward-compositional update, coarse to fine over
Gaussian blur levels, with Huber weights so that an occluder or a highlight does not drag the
pose. Pure NumPy + OpenCV on ``(Ht, Wt)`` patches: the cost per detection does not depend on the
image size. :func:`align_many` runs :func:`align` from several starts at once on the stack of
their patches (one OpenCV call or NumPy expression per step for all of them), the way the pose
stage aligns a detection's starts; :func:`score_maps` does the same for :func:`search`, and
:func:`search_peaks` searches coarse to fine (every heading at quarter resolution, the best
few of each end at half resolution), the pose stage's default. With
numba installed (:data:`COMPILED`), :func:`align_many` runs its iterations in one compiled call
(:mod:`loop_core.pose._compiled`: the same arithmetic, pixel loop by pixel loop), its starts
shared among OpenCV's number of threads (``cv2.setNumThreads``: the one knob of the stage's
threads; each start's fit is the same in any share).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from loop_core.pose.threads import in_parallel
from loop_core.pose.warp import compose, sample, with_heading

try:  # the compiled inner loop of align_many (numba); without it, the NumPy path
    from loop_core.pose import _compiled
except ImportError:  # pragma: no cover - numba is in requirements.txt
    _compiled = None
#: :func:`align_many` runs its compiled loop (:mod:`loop_core.pose._compiled`) when numba is
#: installed; False: the NumPy path on the stack (the same fits to rounding).
COMPILED = _compiled is not None

#: Gaussian blur (template pixels) of the coarse-to-fine levels, coarse first.
LEVELS = (3.0, 1.5, 0.0)
#: Gauss-Newton iterations per level (at most: a level ends when its steps become negligible).
ITERATIONS = (8, 6, 5)
#: the level whose blur the exhaustive :func:`search` works at (at half resolution)
SEARCH_LEVEL = 1
#: :func:`search_peaks` (the pose stage's default search): of each group of headings (an end
#: of a detection), the ``SEARCH_EXACT`` that score best at quarter resolution (less the
#: heading prior) are searched at half resolution, the exhaustive search's maps. On the latency
#: benchmark's frames (480 ends of 240 detections) the exhaustive search's best heading was
#: among the 3 best at quarter resolution at 475 ends (2: 450, 4: 480); where it was not, the
#: heading chosen scored at most 0.034 below it (a neighbour, from which the fit converges).
SEARCH_EXACT = 3


def blur(patch: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(patch, (0, 0), sigma) if sigma > 0 else patch


def gradients(patch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d/du, d/dv)`` of a ``(Ht, Wt)`` float32 patch, per template pixel (Sobel / 8)."""
    gu = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    gv = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    return gu, gv


def channels(patch: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The two channels of a sampled patch at blur level ``sigma``: ``(intensity, edges)``."""
    p, _, _, e = channels_and_gradients(patch, sigma)
    return p, e


def channels_and_gradients(patch: np.ndarray, sigma: float):
    """``(intensity, d/du, d/dv of the intensity, edges)`` of a sampled patch at blur level
    ``sigma``: the edge channel is the magnitude of the intensity's gradients, which
    :func:`align` needs too (computed once)."""
    p = blur(patch, sigma)
    gu, gv = gradients(p)
    return p, gu, gv, cv2.magnitude(gu, gv)


def normalise(x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """``(x - mean_w) / std_w`` and ``std_w`` (weighted by ``w``; std floored at 1e-6)."""
    sw = float(w.sum())
    mu = float((w * x).sum()) / sw
    sd = float(np.sqrt(max((w * (x - mu) ** 2).sum() / sw, 1e-12)))
    return (x - mu) / sd, sd


@dataclass
class Template:
    """A part's template, prepared for :func:`align`.

    :param intensity: per level, ``(Ht, Wt)`` float32, normalised under ``w_intensity``.
    :param edges: per level, ``(Ht, Wt)`` float32, normalised under ``w_edges``.
    :param w_intensity: ``(Ht, Wt)`` float32 weights of the intensity channel (0 off the top face).
    :param w_edges: ``(Ht, Wt)`` float32 weights of the edge channel.
    :param top_w: top-face length along the heading, template pixels.
    :param top_h: top-face width, template pixels.
    :param length_px: the part's median top-face length in its training views, image pixels
        (``None``: not known, e.g. a model whose checkpoint stores no length); a camera that keeps its
        height sees the part at this length.
    """

    intensity: list
    edges: list
    w_intensity: np.ndarray
    w_edges: np.ndarray
    top_w: float
    top_h: float
    length_px: float | None = None
    _search: tuple | None = field(default=None, repr=False, compare=False)
    _coordinates: tuple | None = field(default=None, repr=False, compare=False)
    _parts: tuple | None = field(default=None, repr=False, compare=False)
    _packed: tuple | None = field(default=None, repr=False, compare=False)
    _quarter: tuple | None = field(default=None, repr=False, compare=False)

    def search_templates(self) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        """``(edges, face intensity, face offset)`` at half resolution for :func:`search` (made
        once): the edge channel over the whole template, the intensity over the top face's
        inner rectangle, and that rectangle's ``(x, y)`` offset in the half-resolution template."""
        if self._search is None:
            wt, ht = self.size
            half = (max(4, wt // 2), max(4, ht // 2))
            edges = cv2.resize(self.edges[SEARCH_LEVEL], half, interpolation=cv2.INTER_AREA)
            inten = cv2.resize(self.intensity[SEARCH_LEVEL], half, interpolation=cv2.INTER_AREA)
            face = cv2.resize(self.w_intensity, half, interpolation=cv2.INTER_AREA) > 0.5
            rows, cols = np.flatnonzero(face.any(axis=1)), np.flatnonzero(face.any(axis=0))
            if len(rows) >= 3 and len(cols) >= 3:
                y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
                face_t = np.ascontiguousarray(inten[y0:y1, x0:x1])
            else:
                face_t, x0, y0 = None, 0, 0
            self._search = (np.ascontiguousarray(edges), face_t, (int(x0), int(y0)))
        return self._search

    def quarter_templates(self) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int]]:
        """:meth:`search_templates` at quarter resolution (2 x 2 means; made once): what
        :func:`search_peaks` finds each heading's peak with before it looks at half resolution.
        The face is ``None`` when it would be less than 2 entries a side."""
        if self._quarter is None:
            edges_t, face_t, (fx, fy) = self.search_templates()
            face4 = None
            if face_t is not None and min(face_t.shape) >= 4:
                face4 = _down2(face_t[None])[0]
            self._quarter = (_down2(edges_t[None])[0], face4, (fx // 2, fy // 2))
        return self._quarter

    @property
    def size(self) -> tuple[int, int]:
        """``(Wt, Ht)``, OpenCV's order."""
        ht, wt = self.w_edges.shape
        return wt, ht

    def coordinates(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(X, Y, L)``: template coordinates relative to the centre, divided by ``L`` (half
        the template's length), for a well-conditioned Jacobian (made once)."""
        if self._coordinates is None:
            wt, ht = self.size
            L = wt / 2.0
            u = (np.arange(wt, dtype=np.float32) + 0.5 - wt / 2.0) / L
            v = (np.arange(ht, dtype=np.float32) + 0.5 - ht / 2.0) / L
            X, Y = np.meshgrid(u, v)
            self._coordinates = (X, Y, L)
        return self._coordinates


@dataclass
class AlignResult:
    """:param params: ``(4,)`` final similarity. :param ncc: weighted correlation of the two
    channels at the finest level, in ``[-1, 1]``. :param ncc_intensity: / :param ncc_edges: per
    channel. :param iterations: Gauss-Newton steps taken."""

    params: np.ndarray
    ncc: float
    ncc_intensity: float
    ncc_edges: float
    iterations: int


def _huber(r: np.ndarray, c: float) -> np.ndarray:
    """Huber weights ``min(1, c / |r|)`` (float32, as ``r``)."""
    return np.minimum(np.float32(1.0), c / np.maximum(np.abs(r), np.float32(1e-12))
                      ).astype(np.float32, copy=False)


def correlation(template: Template, patch: np.ndarray, level: int = -1) -> tuple[float, float, float]:
    """``(ncc, ncc_intensity, ncc_edges)`` of a sampled patch against one level (the finest by
    default)."""
    i, e = channels(patch, LEVELS[level])
    wi, we = template.w_intensity, template.w_edges
    ni = _ncc(template.intensity[level], i, wi)
    ne = _ncc(template.edges[level], e, we)
    si, se = float(wi.sum()), float(we.sum())
    return (si * ni + se * ne) / max(si + se, 1e-12), ni, ne


def _ncc(t: np.ndarray, x: np.ndarray, w: np.ndarray) -> float:
    if float(w.sum()) <= 0:
        return 0.0
    xn, sd = normalise(x, w)
    if sd < 1e-5:
        return 0.0
    return float((w * t * xn).sum() / w.sum())


def align(image: np.ndarray, template: Template, p0: np.ndarray, rotation: bool = True,
          scale: bool = True, huber: float = 1.5, max_step_px: float = 2.0,
          levels: slice = slice(None)) -> AlignResult:
    """Align ``template`` to ``image`` starting from the similarity ``p0``.

    :param image: ``(H, W)`` float32 grey image (already anti-aliased for the template's scale).
    :param p0: ``(4,)`` initial similarity ``(a, b, tx, ty)``.
    :param rotation: estimate the heading (False for round parts: only centre and scale move).
    :param scale: estimate the scale.
    :param huber: Huber threshold on normalised residuals (robust to occluders and highlights).
    :param max_step_px: largest translation step per iteration, template pixels.
    :param levels: which of :data:`LEVELS` to run (e.g. ``slice(0, 1)`` for the coarse level
        alone, ``slice(1, None)`` to finish); the correlation returned is at the last one run.
    """
    X, Y, L = template.coordinates()
    size = template.size
    active = [0, 1, 2, 3]
    if not rotation:
        active.remove(1)
    if not scale:
        active.remove(0)
    active = np.asarray(active)
    p = np.asarray(p0, dtype=np.float64).copy()
    steps = 0
    run = list(range(len(LEVELS)))[levels]
    channels_of = ((template.intensity, template.w_intensity), (template.edges, template.w_edges))
    for level in run:
        sigma, iters = LEVELS[level], ITERATIONS[level]
        for _ in range(iters):
            patch = sample(image, p, size)
            H = np.zeros((4, 4))
            g = np.zeros(4)
            used = False
            inten, iu, iv, edges = channels_and_gradients(patch, sigma)
            for (tmpl, w), x in zip(channels_of, (inten, edges)):
                if float(w.sum()) <= 0:
                    continue
                xn, sd = normalise(x, w)
                if sd < 1e-5:
                    continue
                gu, gv = (iu, iv) if x is inten else gradients(x)
                r = tmpl[level] - xn
                wr = w * _huber(r, huber) / (sd * sd)
                cols = np.stack([(gu * X + gv * Y).ravel(), (gv * X - gu * Y).ravel(),
                                 gu.ravel(), gv.ravel()])
                cw = cols * wr.ravel()
                H += cw @ cols.T
                g += cw @ (r.ravel() * sd)
                used = True
            if not used:
                break
            Ha = H[active][:, active]
            Ha.flat[::len(active) + 1] *= 1.0 + 1e-3  # the diagonal
            try:
                d = np.linalg.solve(Ha, g[active])
            except np.linalg.LinAlgError:
                break
            delta = np.zeros(4)
            delta[active] = d
            # rotation/scale were solved in units of 1/L; translation in template pixels
            delta[:2] = np.clip(delta[:2] / L, -0.15, 0.15)
            delta[2:] = np.clip(delta[2:], -max_step_px * (1 + sigma), max_step_px * (1 + sigma))
            p = compose(p, delta)
            steps += 1
            if np.all(np.abs(delta[2:]) < 0.01) and np.all(np.abs(delta[:2]) * L < 0.01):
                break
    ncc, ni, ne = correlation(template, sample(image, p, size), run[-1] if run else -1)
    return AlignResult(p, ncc, ni, ne, steps)


@dataclass
class SearchResult:
    """:param params: ``(4,)`` the best similarity found. :param score: its correlation.
    :param index: which of the candidate headings won."""

    params: np.ndarray
    score: float
    index: int


def score_map(image: np.ndarray, template: Template, p: np.ndarray, radius: float
              ) -> tuple[np.ndarray, int]:
    """The template's correlation at the pose ``p`` moved by every translation within
    ``radius`` template pixels along its own axes, by normalised cross-correlation at half
    resolution (``cv2.matchTemplate``) of the edge channel over the whole template and of the
    intensity over the top face (their mean where the part has a face).

    :return: ``(scores, r)``: ``scores`` ``(2r+1, 2r+1)`` float32 in ``[-1, 1]``, entry
        ``[y, x]`` the pose moved by ``(x - r, y - r)`` search pixels (2 template pixels each);
        :func:`shifted` turns an entry into its pose.
    """
    edges_t, face_t, (fx, fy) = template.search_templates()
    th, tw = edges_t.shape
    r = max(1, int(round(radius / 2.0)))
    size = (tw + 2 * r, th + 2 * r)
    half = np.asarray(p, dtype=np.float64).copy()
    half[:2] *= 2.0  # two image pixels per search pixel along each template axis
    patch = blur(sample(image, half, size), LEVELS[SEARCH_LEVEL] / 2.0)
    gu, gv = gradients(patch)
    score = cv2.matchTemplate(cv2.magnitude(gu, gv), edges_t, cv2.TM_CCOEFF_NORMED)
    if face_t is not None:
        inner = cv2.matchTemplate(patch, face_t, cv2.TM_CCOEFF_NORMED)
        score = 0.5 * (score + inner[fy:fy + score.shape[0], fx:fx + score.shape[1]])
    return score, r


def entry_centres(p: np.ndarray, x, y, r: int) -> tuple[np.ndarray, np.ndarray]:
    """The image centres ``(cx, cy)`` of the entries ``[y, x]`` (scalars or arrays) of a
    :func:`score_map` of ``p`` with radius ``r``."""
    a, b, tx, ty = (float(v) for v in p)
    # (x - r, y - r) search pixels = 2 template pixels each, along the template's axes
    dx = np.asarray(x, dtype=np.float64) - r
    dy = np.asarray(y, dtype=np.float64) - r
    return tx + 2.0 * (a * dx - b * dy), ty + 2.0 * (b * dx + a * dy)


def shifted(p: np.ndarray, x: int, y: int, r: int) -> np.ndarray:
    """The pose of entry ``[y, x]`` of a :func:`score_map` of ``p`` with radius ``r``."""
    cx, cy = entry_centres(p, x, y, r)
    return np.array([float(p[0]), float(p[1]), float(cx), float(cy)])


def score_maps(image: np.ndarray, template: Template, poses, radius: float
               ) -> tuple[list[np.ndarray], int]:
    """:func:`score_map` of each pose of ``poses`` ``(K, 4)``, their patches sampled and
    filtered as one stack (in one compiled call with :data:`COMPILED`, else :func:`blur_many`,
    :func:`gradients_many`); the same maps."""
    edges_t, face_t, (fx, fy) = template.search_templates()
    r = max(1, int(round(radius / 2.0)))
    patches, magnitude = search_stack(image, template, poses, r)
    out = []
    for k in range(len(patches)):
        score = cv2.matchTemplate(magnitude[k], edges_t, cv2.TM_CCOEFF_NORMED)
        if face_t is not None:
            inner = cv2.matchTemplate(patches[k], face_t, cv2.TM_CCOEFF_NORMED)
            score = 0.5 * (score + inner[fy:fy + score.shape[0], fx:fx + score.shape[1]])
        out.append(score)
    return out, r


def search_stack(image: np.ndarray, template: Template, poses, r: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The patches that :func:`score_map` correlates, for each pose of ``poses`` ``(K, 4)``
    with radius ``r`` (search pixels): ``(patches, magnitude)``, ``(K, th + 2r, tw + 2r)``
    float32 each, the blurred half-resolution samples and their gradients' magnitude."""
    edges_t = template.search_templates()[0]
    th, tw = edges_t.shape
    size = (tw + 2 * r, th + 2 * r)
    half = np.array(poses, dtype=np.float64).reshape(-1, 4)
    half[:, :2] *= 2.0  # two image pixels per search pixel along each template axis
    if COMPILED and _compilable([image]):  # the same patches in one compiled call
        patches = np.empty((len(half), size[1], size[0]), np.float32)
        magnitude = np.empty_like(patches)
        _compiled.search_patches(image, half, gaussian_kernel(LEVELS[SEARCH_LEVEL] / 2.0),
                                 patches, magnitude)
    else:
        patches = blur_many(sample_many(image, half, size), LEVELS[SEARCH_LEVEL] / 2.0)
        gu, gv = gradients_many(patches)
        magnitude = cv2.magnitude(gu, gv)
    return patches, magnitude


def _down2(stack: np.ndarray) -> np.ndarray:
    """The 2 x 2 means of each image of ``(K, H, W)`` (an odd last row or column dropped)."""
    k, h, w = stack.shape
    if COMPILED:
        out = np.empty((k, h // 2, w // 2), np.float32)
        _compiled.down2(stack, out)
        return out
    h2, w2 = 2 * (h // 2), 2 * (w // 2)
    out = stack[:, 0:h2:2, 0:w2:2] + stack[:, 1:h2:2, 0:w2:2]
    out += stack[:, 0:h2:2, 1:w2:2]
    out += stack[:, 1:h2:2, 1:w2:2]
    out *= np.float32(0.25)
    return out


def _matched(stack: np.ndarray, templ: np.ndarray) -> np.ndarray:
    """``cv2.matchTemplate(stack[k], templ, TM_CCOEFF_NORMED)`` of each image of ``(K, H, W)``:
    ``(K, H - th + 1, W - tw + 1)``. OpenCV correlates by DFT, at a cost by the image's area
    (some 7 us a call and 17 ns a pixel here); with :data:`COMPILED`, maps whose products cost
    less directly are computed so, all of them in one compiled call
    (:func:`loop_core.pose._compiled.match_stack`, about 0.09 ns a product: OpenCV's scores to
    float32 rounding)."""
    k, h, w = stack.shape
    th, tw = templ.shape
    oh, ow = h - th + 1, w - tw + 1
    if COMPILED and th * tw * ((oh - 1) * w + ow) <= 80000 + 190 * h * w:
        out = np.empty((k, oh, ow), np.float32)
        _compiled.match_stack(np.ascontiguousarray(stack, dtype=np.float32),
                              np.ascontiguousarray(templ, dtype=np.float32), out)
        return out
    return np.stack([cv2.matchTemplate(np.ascontiguousarray(im), templ, cv2.TM_CCOEFF_NORMED)
                     for im in stack])


def _scores(edges: np.ndarray, edges_t: np.ndarray, faces: np.ndarray, face_t, fx: int, fy: int
            ) -> np.ndarray:
    """:func:`score_map`'s score of each image of the stacks ``edges`` (gradient magnitudes)
    and ``faces`` (blurred samples): the edge channel's correlation, and its mean with the
    face's where the face template lies at ``(fx, fy)`` in the edge template (the face's map
    only where the edges' is)."""
    score = _matched(edges, edges_t)
    if face_t is not None:
        _, oh, ow = score.shape
        fh, fw = face_t.shape
        score += _matched(faces[:, fy:fy + oh - 1 + fh, fx:fx + ow - 1 + fw], face_t)
        score *= np.float32(0.5)
    return score


def _peak(maps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(value, x, y)`` of the first largest entry (row-major, as ``cv2.minMaxLoc``) of each
    map of ``(K, h, w)``."""
    k, h, w = maps.shape
    flat = maps.reshape(k, h * w)
    at = np.argmax(flat, axis=1)
    return flat[np.arange(k), at].astype(np.float64), at % w, at // w


def _interpolated_peak(maps: np.ndarray) -> np.ndarray:
    """The peak value of each map of ``(K, h, w)`` between its entries: its largest entry plus
    what a parabola through it and its two neighbours adds, across and along (a coarse map's
    largest entry falls short of its peak by how far the peak lies from it)."""
    if COMPILED:
        out = np.empty(len(maps))
        _compiled.interpolated_peaks(np.ascontiguousarray(maps, dtype=np.float32), out)
        return out
    value, x, y = _peak(maps)
    peak = value.copy()
    k, h, w = maps.shape
    rows = np.arange(k)
    for inside, before, after in (((x > 0) & (x < w - 1), (y, x - 1), (y, x + 1)),
                                  ((y > 0) & (y < h - 1), (y - 1, x), (y + 1, x))):
        lo = maps[rows, np.clip(before[0], 0, h - 1), np.clip(before[1], 0, w - 1)]
        hi = maps[rows, np.clip(after[0], 0, h - 1), np.clip(after[1], 0, w - 1)]
        lo, hi = lo.astype(np.float64), hi.astype(np.float64)
        curve = 2.0 * peak - lo - hi
        fits = inside & (curve > 1e-9)
        value = value + np.where(fits, (lo - hi) ** 2 / (8.0 * np.where(fits, curve, 1.0)), 0.0)
    return value


def search_peaks(image: np.ndarray, template: Template, poses, radius: float,
                 exact: int = SEARCH_EXACT, prior=None, group: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The best entry of the :func:`score_map` of the poses that matter: ``(value, x, y, r)``,
    ``(K,)`` each, the entries of maps of radius ``r``. Every pose's map is first made at
    quarter resolution (:meth:`Template.quarter_templates` on the 2 x 2 means of its
    half-resolution patches, :func:`_matched`), which ranks the poses: the ``exact`` best of each
    ``group`` consecutive poses (by their quarter-resolution peak, :func:`_interpolated_peak`,
    less ``prior``, ``(K,)``; default: one group, no prior) get their whole map at half
    resolution, :func:`score_maps`'s map to float32 rounding (:func:`_scores`), and its best
    entry; the others ``value`` ``-inf`` (at ``x = y = r``, no shift). All of them where the
    quarter-resolution template would be under 4 entries a side."""
    edges_t, face_t, (fx, fy) = template.search_templates()
    r = max(1, int(round(radius / 2.0)))
    patches, magnitude = search_stack(image, template, poses, r)
    count = len(patches)
    value = np.full(count, -np.inf)
    x = np.full(count, r, dtype=np.int64)
    y = np.full(count, r, dtype=np.int64)
    e4, f4, (fx4, fy4) = template.quarter_templates()
    size = count if not group else int(group)
    whole = np.ones(count, dtype=bool)
    if min(e4.shape) >= 4 and size > exact:
        quarter = _interpolated_peak(_scores(_down2(magnitude), e4, _down2(patches), f4, fx4, fy4))
        ranked = quarter - (0.0 if prior is None else np.asarray(prior, dtype=np.float64))
        whole[:] = False
        for g0 in range(0, count, size):
            whole[g0 + np.argsort(-ranked[g0:g0 + size], kind="stable")[:exact]] = True
    at = np.flatnonzero(whole)  # score_maps's maps (to float32 rounding)
    value[at], x[at], y[at] = _peak(_scores(magnitude[at], edges_t, patches[at], face_t, fx, fy))
    return value, x, y, r


def search(image: np.ndarray, template: Template, p0: np.ndarray, headings, radius: float,
           batched: bool = True, exact: int | None = None, prior=None, group: int | None = None
           ) -> list[SearchResult]:
    """Search for a start that :func:`align` converges from: for each candidate heading
    (radians added to ``p0``'s), every translation within ``radius`` template pixels
    (:func:`score_map`, all headings at once: :func:`score_maps`).

    :param headings: heading offsets to try, e.g. ``[-0.17, 0, 0.17, pi - 0.17, pi, pi + 0.17]``.
    :param radius: translation search radius, template pixels.
    :param batched: one stack for all headings (:func:`score_maps`); ``False``: one
        :func:`score_map` after the other (the same maps, slower).
    :param exact: ``None``: exhaustive, every heading's whole map. A number (with ``batched``):
        coarse to fine (:func:`search_peaks`), the whole map of the ``exact`` best headings of
        each ``group`` consecutive ones at quarter resolution (less ``prior``, per heading);
        the others score ``-inf`` (and are not moved).
    :return: the best translation of each heading, in the order of ``headings``.
    """
    poses = [with_heading(np.asarray(p0, dtype=np.float64), float(delta)) for delta in headings]
    if not poses:
        return []
    if batched and exact is not None:
        values, x, y, r = search_peaks(image, template, np.array(poses), radius, exact, prior,
                                       group)
    else:
        if batched:
            maps, r = score_maps(image, template, np.array(poses), radius)
        else:
            pairs = [score_map(image, template, p, radius) for p in poses]
            maps, r = [m for m, _ in pairs], pairs[0][1]
        best = [cv2.minMaxLoc(score) for score in maps]
        values = [value for _, value, _, _ in best]
        x = np.array([loc[0] for _, _, _, loc in best], dtype=np.float64)
        y = np.array([loc[1] for _, _, _, loc in best], dtype=np.float64)
    # shifted() of every heading's best entry at once: the same arithmetic, element by element
    P = np.array(poses, dtype=np.float64)
    dx = np.asarray(x, dtype=np.float64) - r
    dy = np.asarray(y, dtype=np.float64) - r
    a, b = P[:, 0], P[:, 1]
    P[:, 2] += 2.0 * (a * dx - b * dy)
    P[:, 3] += 2.0 * (b * dx + a * dy)
    return [SearchResult(P[k], float(value), k) for k, value in enumerate(values)]


# -- many starts at once ---------------------------------------------------------------------
#
# :func:`align_many` is :func:`align` run from several starts of one template together: the
# same Gauss-Newton steps, each start frozen where :func:`align` would stop it, with the
# per-pixel arithmetic done once on the stack of the starts' patches (one NumPy expression per
# step instead of one per start). The filters give each patch of a stack what the one-patch
# filter gives it: the blur is OpenCV's on each patch (a stacked blur would need every patch
# padded apart, more work than the calls it saves), the derivatives the Sobel kernels in NumPy
# on the stack with OpenCV's replicated border (the same sums in the same order).


def blur_many(stack: np.ndarray, sigma: float) -> np.ndarray:
    """:func:`blur` of every patch of ``(S, H, W)``."""
    if sigma <= 0:
        return stack
    out = np.empty_like(stack)
    for k in range(len(stack)):
        cv2.GaussianBlur(stack[k], (0, 0), sigma, dst=out[k])
    return out


def gradients_many(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gradients` of every patch of ``(S, H, W)``: the 3x3 Sobel kernels (a central
    difference across, ``1 2 1`` along) over each patch with its border replicated, over 8."""
    s, h, w = stack.shape
    x = np.empty((s, h + 2, w + 2), np.float32)
    x[:, 1:-1, 1:-1] = stack
    x[:, 0, 1:-1] = stack[:, 0]
    x[:, -1, 1:-1] = stack[:, -1]
    x[:, :, 0] = x[:, :, 1]
    x[:, :, -1] = x[:, :, -2]
    d = x[:, :, 2:] - x[:, :, :-2]
    gu = d[:, :-2] + d[:, 2:]
    gu += 2 * d[:, 1:-1]
    gu *= np.float32(0.125)
    m = x[:, :, :-2] + x[:, :, 2:]
    m += 2 * x[:, :, 1:-1]
    gv = m[:, 2:] - m[:, :-2]
    gv *= np.float32(0.125)
    return gu, gv


def channels_and_gradients_many(stack: np.ndarray, sigma: float):
    """:func:`channels_and_gradients` of every patch of ``(S, H, W)``."""
    p = blur_many(stack, sigma)
    gu, gv = gradients_many(p)
    return p, gu, gv, cv2.magnitude(gu, gv)


def sample_many(image, params: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """:func:`loop_core.pose.warp.sample` at each pose of ``(S, 4)``: ``(S, Ht, Wt)``.
    ``image``: one image, or a sequence of ``S``, one per pose."""
    wt, ht = size
    P = np.asarray(params, dtype=np.float64).reshape(-1, 4)
    u0, v0 = 0.5 - wt / 2.0, 0.5 - ht / 2.0  # loop_core.pose.warp.sampling_matrix, per pose
    out = np.empty((len(P), ht, wt), np.float32)
    many = isinstance(image, (list, tuple))
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for k, (a, b, tx, ty) in enumerate(P.tolist()):
        M = np.array([[a, -b, a * u0 - b * v0 + tx - 0.5], [b, a, b * u0 + a * v0 + ty - 0.5]])
        cv2.warpAffine(image[k] if many else image, M, size, dst=out[k], flags=flags,
                       borderMode=cv2.BORDER_REPLICATE)
    return out


def _normalise_many(x: np.ndarray, w: np.ndarray, sw: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`normalise` of each row of ``(S, N)`` under the weights ``(N,)`` (sum ``sw``)."""
    mu = (x @ w) / sw
    d = x - mu[:, None]
    var = ((d * d) @ w) / sw
    sd = np.sqrt(np.maximum(var.astype(np.float64), 1e-12))
    return d / sd[:, None].astype(np.float32), sd


def correlation_many(template: Template, patches: np.ndarray, level: int = -1) -> np.ndarray:
    """:func:`correlation` (the combined ``ncc``) of each patch of ``(S, Ht, Wt)``: ``(S,)``;
    ``(S, 3)`` with the two channels' in columns 1 and 2."""
    s = len(patches)
    i, _, _, e = channels_and_gradients_many(patches, LEVELS[level])
    out = np.zeros((s, 3))
    total = 0.0
    for col, (tmpl, w, x) in enumerate(((template.intensity[level], template.w_intensity, i),
                                        (template.edges[level], template.w_edges, e)), start=1):
        wf = w.ravel()
        sw = float(wf.sum())
        if sw <= 0:
            continue
        xn, sd = _normalise_many(x.reshape(s, -1), wf, sw)
        ncc = (xn @ (wf * tmpl.ravel())).astype(np.float64) / sw
        out[:, col] = np.where(sd < 1e-5, 0.0, ncc)
        out[:, 0] += sw * out[:, col]
        total += sw
    out[:, 0] /= max(total, 1e-12)
    return out


def _channel_parts(template: Template, huber: float) -> list:
    """Per channel of ``template`` (intensity, edges), what :func:`align_many` needs on the
    pixels where its weight is not 0 (the intensity's: the top face, half the template; the
    others add nothing to any sum): ``(pixels, per-level template values, weights over their
    sum, weights times the Huber threshold, moments)``, or ``None`` for a channel without weight.
    The moments are ``1, X, Y, X^2, XY, Y^2`` of the pixels' coordinates (``(6, n)``)."""
    X, Y, _ = template.coordinates()
    Xf, Yf = X.ravel(), Y.ravel()
    out = []
    for tmpl, w in ((template.intensity, template.w_intensity), (template.edges, template.w_edges)):
        wf = w.ravel().astype(np.float32)
        sw = float(wf.sum())
        if sw <= 0:
            out.append(None)
            continue
        px = np.flatnonzero(wf != 0)
        x, y = Xf[px], Yf[px]
        out.append((px, [np.ascontiguousarray(t.ravel()[px], dtype=np.float32) for t in tmpl],
                    (wf[px] / sw).astype(np.float32), (wf[px] * np.float32(huber)).astype(np.float32),
                    np.stack([np.ones_like(x), x, y, x * x, x * y, y * y]).astype(np.float32)))
    return out


def _to_hg() -> np.ndarray:
    """The ``(30, 20)`` matrix that takes the moment sums of :func:`align_many` (the products
    ``q gu^2, q gu gv, q gv^2, q r gu, q r gv`` against the moments ``1, X, Y, X^2, XY, Y^2``,
    product-major) to the Gauss-Newton matrix ``H`` (``(4, 4)``, row-major) and vector ``g``:
    the Jacobian's columns are ``(gu X + gv Y, gv X - gu Y, gu, gv)``."""
    m = np.zeros((5, 6, 20))
    A, B, C, EU, EV = range(5)
    one, x, y, xx, xy, yy = range(6)

    def h(i, j, terms):
        for prod, mom, c in terms:
            m[prod, mom, 4 * i + j] += c
            if i != j:
                m[prod, mom, 4 * j + i] += c

    h(0, 0, [(A, xx, 1), (B, xy, 2), (C, yy, 1)])
    h(0, 1, [(A, xy, -1), (B, xx, 1), (B, yy, -1), (C, xy, 1)])
    h(0, 2, [(A, x, 1), (B, y, 1)])
    h(0, 3, [(B, x, 1), (C, y, 1)])
    h(1, 1, [(C, xx, 1), (B, xy, -2), (A, yy, 1)])
    h(1, 2, [(B, x, 1), (A, y, -1)])
    h(1, 3, [(C, x, 1), (B, y, -1)])
    h(2, 2, [(A, one, 1)])
    h(2, 3, [(B, one, 1)])
    h(3, 3, [(C, one, 1)])
    for k, terms in enumerate([[(EU, x, 1), (EV, y, 1)], [(EV, x, 1), (EU, y, -1)],
                               [(EU, one, 1)], [(EV, one, 1)]]):
        for prod, mom, c in terms:
            m[prod, mom, 16 + k] += c
    return m.reshape(30, 20)


_TO_HG = _to_hg()
#: Rows (4 starts' 5 products) per matrix-vector product of :func:`align_many`: a larger one
#: is shared out over OpenBLAS's threads, which wait for each other on a machine whose cores are
#: busy (15 starts in one product: the stage 2-3x slower on a loaded 2-core machine).
ROWS = 20


def align_many(image, template: Template, starts, rotation: bool = True,
               scale: bool = True, huber: float = 1.5, max_step_px: float = 2.0,
               levels: slice = slice(None)) -> list[AlignResult]:
    """:func:`align` from each of ``starts`` (``(S, 4)`` similarities), all at once: the same
    iterations (each start stops where :func:`align` would stop it), computed on the stack of
    their patches. ``image``: the image of every start, or a sequence of ``S`` images, one per
    start (the pose stage aligns all the detections of a part in a frame together, each in the
    copy of the frame anti-aliased for its scale). Returns one :class:`AlignResult` per start,
    in order."""
    P = np.array(starts, dtype=np.float64).reshape(-1, 4)
    if len(P) == 0:
        return []
    if isinstance(image, (list, tuple)):
        if len(image) != len(P):
            raise ValueError(f"{len(image)} images for {len(P)} starts")
        pool: dict = {}
        which = [pool.setdefault(id(im), (len(pool), im))[0] for im in image]
        images = [im for _, im in pool.values()]
    else:
        which, images = [0] * len(P), [image]
    index: dict = {}  # a start given twice (in one image) is aligned once: the rows, in order
    back = np.array([index.setdefault((w,) + row, len(index))
                     for w, row in zip(which, map(tuple, P.tolist()))])
    if len(index) < len(P):
        P = np.array([key[1:] for key in index], dtype=np.float64)
    img_of = [images[key[0]] for key in index]
    if COMPILED and _compilable(images):  # the same iterations in one compiled call
        return _align_compiled(images, [key[0] for key in index], P, template, rotation, scale,
                               huber, max_step_px, levels, back)
    s_all = len(P)
    _, _, L = template.coordinates()
    size = template.size
    n_px = size[0] * size[1]
    active = np.array([k for k in range(4) if (k != 1 or rotation) and (k != 0 or scale)])
    steps = np.zeros(s_all, dtype=np.int64)
    run = list(range(len(LEVELS)))[levels]
    huber32 = np.float32(huber)
    if template._parts is None or template._parts[0] != huber:
        template._parts = (huber, _channel_parts(template, huber))
    parts = template._parts[1]
    for level in run:
        sigma, iters = LEVELS[level], ITERATIONS[level]
        live = np.arange(s_all)  # starts still iterating at this level
        for _ in range(iters):
            if len(live) == 0:
                break
            s = len(live)
            patches = sample_many(img_of[0] if len(images) == 1 else [img_of[k] for k in live],
                                  P[live], size)
            inten, iu, iv, edges = channels_and_gradients_many(patches, sigma)
            Hg = np.zeros((s, 30))  # the channels' moment sums (5 products x 6 moments)
            used = np.zeros(s, dtype=bool)
            for ch, (part, x) in enumerate(zip(parts, (inten, edges))):
                if part is None:
                    continue
                px, tmpl, wn, wc, moments = part
                n = len(px)
                full = n == n_px
                x = x.reshape(s, n_px) if full else np.take(x.reshape(s, n_px), px, axis=1)
                # normalise (the weighted mean and standard deviation of each patch)
                d = x - (x @ wn)[:, None]
                var = (d * d) @ wn
                sd = np.sqrt(np.maximum(var.astype(np.float64), 1e-12))
                ok = sd >= 1e-5
                if not ok.any():
                    continue
                gu, gv = (iu, iv) if ch == 0 else gradients_many(edges)
                gu, gv = ((gu.reshape(s, n_px), gv.reshape(s, n_px)) if full else
                          (np.take(gu.reshape(s, n_px), px, axis=1),
                           np.take(gv.reshape(s, n_px), px, axis=1)))
                # the residual r = template - (x - mean) / sd, in place of d
                r = d
                r *= (1.0 / sd).astype(np.float32)[:, None]
                np.subtract(tmpl[level], r, out=r)
                # q = w min(1, c / |r|): the Huber-weighted channel weights (1 / sd^2 apart)
                q = np.abs(r)
                np.maximum(q, huber32, out=q)
                np.divide(wc, q, out=q)
                q[~ok] = 0.0
                # the Jacobian's columns are (gu X + gv Y, gv X - gu Y, gu, gv): H and g are
                # sums of q gu^2, q gu gv, q gv^2 (over sd^2) and q r gu, q r gv (over sd)
                # against the moments 1, X, Y, X^2, XY, Y^2 of the template's coordinates
                prod = np.empty((s, 5, n), np.float32)
                qgu = q * gu
                np.multiply(q, gv, out=q)
                qgv = q
                np.multiply(qgu, gu, out=prod[:, 0])
                np.multiply(qgu, gv, out=prod[:, 1])
                np.multiply(qgv, gv, out=prod[:, 2])
                np.multiply(qgu, r, out=prod[:, 3])
                np.multiply(qgv, r, out=prod[:, 4])
                # (s, 5, 6), one matrix-vector product per moment and block of ROWS rows: a
                # matrix product (s 5, n) @ (n, 6), or a matrix-vector product of many starts,
                # goes to the threaded BLAS, 2-50 times slower on a busy machine
                flat = prod.reshape(s * 5, n)
                sums = np.empty((6, s * 5), np.float32)
                for j in range(6):
                    for r0 in range(0, s * 5, ROWS):
                        np.dot(flat[r0:r0 + ROWS], moments[j], out=sums[j, r0:r0 + ROWS])
                sums = sums.T.reshape(s, 5, 6).astype(np.float64)
                inv_var = np.where(ok, 1.0 / (sd * sd), 0.0)
                sums[:, :3] *= inv_var[:, None, None]
                sums[:, 3:] *= (inv_var * sd)[:, None, None]
                Hg += sums.reshape(s, 30)
                used |= ok
            Hg = Hg @ _TO_HG
            k = len(active)
            if k == 4:
                Ha, ga = Hg[:, :16].reshape(s, 4, 4), Hg[:, 16:]
            else:
                Ha = Hg[:, :16].reshape(s, 4, 4)[:, active][:, :, active]
                ga = Hg[:, 16:][:, active]
            Ha.reshape(s, k * k)[:, ::k + 1] *= 1.0 + 1e-3  # the diagonals
            d = np.zeros((s, k))
            solved = used.copy()
            if solved.all():
                try:
                    d = np.linalg.solve(Ha, ga[:, :, None])[:, :, 0]
                except np.linalg.LinAlgError:  # one singular start: solve them one by one
                    solved[:] = False
            if not solved.all():
                for j in np.flatnonzero(used):
                    try:
                        d[j] = np.linalg.solve(Ha[j], ga[j])
                        solved[j] = True
                    except np.linalg.LinAlgError:
                        solved[j] = False
            delta = np.zeros((s, 4))
            delta[:, active] = d
            delta[:, :2] = np.minimum(np.maximum(delta[:, :2] / L, -0.15), 0.15)
            lim = max_step_px * (1 + sigma)
            delta[:, 2:] = np.minimum(np.maximum(delta[:, 2:], -lim), lim)
            # compose (loop_core.pose.warp.compose) for the starts that took a step
            Pl = P[live]
            a, b = Pl[:, 0], Pl[:, 1]
            new = np.empty_like(Pl)
            new[:, 0] = a * (1.0 + delta[:, 0]) - b * delta[:, 1]
            new[:, 1] = b * (1.0 + delta[:, 0]) + a * delta[:, 1]
            new[:, 2] = Pl[:, 2] + a * delta[:, 2] - b * delta[:, 3]
            new[:, 3] = Pl[:, 3] + b * delta[:, 2] + a * delta[:, 3]
            P[live[solved]] = new[solved]
            steps[live[solved]] += 1
            small = np.abs(delta)
            small[:, :2] *= L
            done = (small < 0.01).all(axis=1)
            live = live[solved & ~done]
    final = correlation_many(template, sample_many(img_of[0] if len(images) == 1 else img_of,
                                                   P, size), run[-1] if run else -1)
    return [AlignResult(P[k].copy(), float(final[k, 0]), float(final[k, 1]), float(final[k, 2]),
                        int(steps[k])) for k in back]


def gaussian_kernel(sigma: float) -> np.ndarray:
    """The float32 kernel of ``cv2.GaussianBlur(float32 image, (0, 0), sigma)``
    (``cv2.getGaussianKernel`` of size ``round(8 sigma + 1) | 1``); ``[1]`` for ``sigma <= 0``."""
    if sigma <= 0:
        return np.ones(1, np.float32)
    n = int(np.rint(sigma * 8 + 1)) | 1
    x = np.arange(n) - (n - 1) * 0.5
    k = np.exp(-0.5 / (sigma * sigma) * x * x).astype(np.float32)
    return (k.astype(np.float64) * (1.0 / float(k.astype(np.float64).sum()))).astype(np.float32)


def _compilable(images: list) -> bool:
    """The compiled loop takes float32 grey images of one shape (the frame and its copies)."""
    first = images[0]
    return all(isinstance(im, np.ndarray) and im.dtype == np.float32 and im.ndim == 2
               and im.shape == first.shape for im in images)


def _packed(template: Template, huber: float) -> tuple:
    """What :func:`loop_core.pose._compiled.align_stack` needs of ``template`` (made once per
    Huber threshold): the levels' blur kernels, and per channel the flat indices of its weighted
    pixels, its template values there per level, the weights times ``huber`` and over their
    sum, the pixels' coordinates over ``L``; the channels' sums of weights."""
    if template._packed is not None and template._packed[0] == huber:
        return template._packed[1]
    X, Y, _ = template.coordinates()
    Xf, Yf = X.ravel(), Y.ravel()
    kernels = [gaussian_kernel(sigma) for sigma in LEVELS]
    bank = np.zeros((len(LEVELS), max(len(k) for k in kernels)), np.float32)
    for i, k in enumerate(kernels):
        bank[i, :len(k)] = k
    lengths = np.array([len(k) for k in kernels], dtype=np.int64)
    out = [bank, lengths, np.asarray(LEVELS, dtype=np.float64),
           np.asarray(ITERATIONS, dtype=np.int64)]
    sums = np.zeros(2)
    for c, (tmpl, w) in enumerate(((template.intensity, template.w_intensity),
                                   (template.edges, template.w_edges))):
        wf = w.ravel().astype(np.float64)
        sw = float(wf.sum())
        px = np.flatnonzero(wf != 0) if sw > 0 else np.zeros(0, dtype=np.int64)
        sums[c] = max(sw, 0.0)
        out += [px.astype(np.int64),
                np.ascontiguousarray(np.stack([t.ravel()[px] for t in tmpl]), dtype=np.float64),
                wf[px] * huber, wf[px] / (sw if sw > 0 else 1.0),
                Xf[px].astype(np.float64), Yf[px].astype(np.float64)]
    out.append(sums)
    template._packed = (huber, tuple(out))
    return template._packed[1]


def _align_compiled(images: list, which: list, P: np.ndarray, template: Template,
                    rotation: bool, scale: bool, huber: float, max_step_px: float,
                    levels: slice, back: np.ndarray) -> list[AlignResult]:
    """:func:`align_many`'s distinct starts ``P`` (in ``images[which[s]]``) aligned by the
    compiled loop; the results in the order ``back``."""
    bank, lengths, sigmas, iterations, *channels, sums = _packed(template, huber)
    run = np.array(list(range(len(LEVELS)))[levels], dtype=np.int64)
    final = int(run[-1]) if len(run) else len(LEVELS) - 1
    idx = np.array([k for k in range(4) if (k != 1 or rotation) and (k != 0 or scale)],
                   dtype=np.int64)
    stack = images[0][None] if len(images) == 1 else np.stack(images)
    stack = np.ascontiguousarray(stack, dtype=np.float32)
    P = np.ascontiguousarray(P, dtype=np.float64)
    steps = np.zeros(len(P), dtype=np.int64)
    out = np.zeros((len(P), 3))
    _, _, L = template.coordinates()
    wt, ht = template.size
    which = np.asarray(which, dtype=np.int64)

    def run_share(a: int, b: int) -> None:
        """Starts ``a:b`` (row slices: views that the compiled loop updates in place)."""
        _compiled.align_stack(stack, which[a:b], P[a:b], steps[a:b], run, final, iterations,
                              bank, lengths, sigmas, *channels, sums, idx, float(L),
                              float(huber), float(max_step_px), ht, wt, out[a:b])

    in_parallel(run_share, len(P))
    return [AlignResult(P[k].copy(), float(out[k, 0]), float(out[k, 1]), float(out[k, 2]),
                        int(steps[k])) for k in back]
