"""The angle codec: the paper's f_o2u / f_u2o (section 3.A-B) with LOOP's two fixes.

An oriented box becomes an axis-aligned box plus an *expanded class* that encodes the base class
and the quantised heading, so that any axis-aligned detector can learn orientation as
classification (docs/architecture.md, "Conventions and public API"; docs/codec.md):

* A class of symmetry order ``s`` has period ``P = 2*pi/s`` (``s = 0``: round, no angle). With
  the quantisation step ``step`` (radians; configs say degrees) it gets ``k = ceil(P / step)``
  bins, and an angle goes to ``bin = round((theta mod P) / step) mod k`` (round half up). The
  ``mod k`` is the first fix: 359 degrees at a 10 degree step is bin 0, not a bin 36 of its own.
  A round class has one bin and angle 0.
* Expanded class = ``offset[c] + bin``, ``offset`` the running sum of the per-class ``k`` (the
  second fix: classes of different symmetry share one id space). With one ``k`` for all classes
  this is exactly the paper's ``c * k + bin``.
* Decoding: ``c`` from the offsets, ``theta = bin * step``.
* :func:`u2o` rebuilds the OBB from the AABB, the decoded angle and the class ratio ``w / h``;
  two methods, ``"paper"`` (the paper's leftmost-vertex scaling) and ``"lsq"`` (least squares on
  both AABB extents with the ratio as a prior; the default). :func:`fit_obbs` is the same fit for
  angles that are not bin centres (the wrapper's refined angles). See ``docs/codec.md`` for the
  comparison benchmark. :func:`fit_obbs_modes` fits a box of a class of several shapes
  (:mod:`loop_core.shape_modes`) to the likeliest of them.

All functions are vectorised over the leading axis; angles are radians, boxes pixels, and the OBB
and AABB conventions are those of :mod:`loop_core.geometry`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from loop_core.geometry import TWO_PI, as_obbs, normalize_angle, obb_to_aabb

SYMMETRY_ORDERS = (0, 1, 2, 4)
U2O_METHODS = ("lsq", "paper")
# Default weight of the ratio prior in the "lsq" fit (see u2o). Chosen with the u2o_methods
# benchmark (bench/bench_codec.py): it keeps the exact solve where the AABB pins the shape down
# (far from 45 degrees) and lets the class ratio take over near the singularity.
DEFAULT_RATIO_WEIGHT = 3.0
# The noise of a detector's AABB extents, as a fraction of their mean, with which a class of
# several shapes picks one for a box (fit_obbs_modes): a few percent of a part's size is a
# trained detector's typical box error. Set a priori, not fitted on a benchmark.
DEFAULT_BOX_NOISE = 0.05
# Slack when counting bins, so that floating point (2*pi / (pi/18) = 36.000000000000004) does not
# add a bin: k = ceil(P / step - _BIN_SLACK).
_BIN_SLACK = 1e-9
#: The finest angle step: 720 bins per class. A finer one (1e-3 degrees: 360,000 bins) is no
#: detector's class count, only a typo.
MIN_STEP_DEG = 0.5


def _as_int_array(values, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer)
                                 or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"{name} must be integers, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all() or (arr != np.round(arr)).any():
            raise ValueError(f"{name} must hold whole numbers, got {arr.reshape(-1)[:8]}...")
    return arr.astype(np.int64)


class AngleCodec:
    """Maps (class, heading) to an expanded class id and back.

    :param num_classes: number of base classes ``C`` (>= 1).
    :param step_deg: quantisation step in degrees (``0 < step_deg <= 360``); the paper's LOOP_10
        is ``step_deg=10``.
    :param symmetry: ``None`` (every class order 1: full-turn heading) or a sequence of ``C``
        symmetry orders, each in ``(1, 2, 4, 0)``: period ``2*pi``, ``pi``, ``pi/2`` or round
        (one bin, angle 0).
    :raises ValueError: on a bad class count, step or symmetry order (the message names the fix).

    Attributes (the numpy arrays are read-only):

    * ``num_classes``, ``step_deg``, ``step`` (radians), ``num_expanded`` (total bins),
    * ``symmetry`` ``(C,)`` int, ``periods`` ``(C,)`` radians (0 for round classes),
    * ``bins_per_class`` ``(C,)`` int (``k_c``), ``offsets`` ``(C,)`` int (running sum of ``k``),
    * ``base_class`` ``(num_expanded,)`` int: the base class of each expanded id,
    * ``bin_index`` ``(num_expanded,)`` int: the bin of each expanded id within its class,
    * ``bin_angles`` ``(num_expanded,)`` radians: the decoded angle of each expanded id.
    """

    def __init__(self, num_classes: int, step_deg: float = 10.0,
                 symmetry: Sequence[int] | None = None):
        if isinstance(num_classes, bool) or not isinstance(num_classes, (int, np.integer)):
            raise TypeError(f"num_classes must be an int, got {num_classes!r}")
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        step_deg = float(step_deg)
        if not (np.isfinite(step_deg) and MIN_STEP_DEG <= step_deg <= 360.0):
            raise ValueError(f"step_deg must be in [{MIN_STEP_DEG:g}, 360] degrees, got {step_deg} "
                             f"(at most {360 / MIN_STEP_DEG:.0f} bins per class; the paper uses "
                             "5, 10, 20, 30 or 45)")
        if symmetry is None:
            sym = np.ones(num_classes, dtype=np.int64)
        else:
            if np.ndim(symmetry) != 1:
                raise ValueError(f"symmetry must be None or a sequence of {num_classes} orders "
                                 f"(one per class), got {symmetry!r}")
            sym = np.asarray(symmetry)
            if len(sym) != num_classes:
                raise ValueError(f"symmetry has {len(sym)} entries but num_classes is "
                                 f"{num_classes}: give one order per class")
            bad = [int(i) for i, s in enumerate(sym.tolist()) if s not in SYMMETRY_ORDERS
                   or isinstance(s, bool)]
            if bad:
                raise ValueError(f"symmetry order {sym.tolist()[bad[0]]!r} of class {bad[0]} is "
                                 f"not one of {SYMMETRY_ORDERS} (1 = heading, 2 = half turn, "
                                 "4 = quarter turn, 0 = round)")
            sym = sym.astype(np.int64)
        self.num_classes = int(num_classes)
        self.step_deg = step_deg
        self.step = float(np.deg2rad(step_deg))
        self.symmetry = sym
        period_deg = np.where(sym > 0, 360.0 / np.maximum(sym, 1), 0.0)
        self.periods = np.deg2rad(period_deg)
        bins = np.ceil(period_deg / step_deg - _BIN_SLACK).astype(np.int64)
        self.bins_per_class = np.where(sym > 0, np.maximum(bins, 1), 1)
        self.offsets = np.concatenate([[0], np.cumsum(self.bins_per_class)[:-1]]).astype(np.int64)
        self.num_expanded = int(self.bins_per_class.sum())
        self.base_class = np.repeat(np.arange(self.num_classes), self.bins_per_class)
        self.bin_index = np.arange(self.num_expanded) - self.offsets[self.base_class]
        self.bin_angles = self.bin_index * self.step
        for arr in (self.symmetry, self.periods, self.bins_per_class, self.offsets,
                    self.base_class, self.bin_index, self.bin_angles):
            arr.flags.writeable = False

    # ----------------------------------------------------------------------------------------
    def __repr__(self) -> str:
        return (f"AngleCodec(num_classes={self.num_classes}, step_deg={self.step_deg:g}, "
                f"symmetry={self.symmetry.tolist()})")

    def __eq__(self, other) -> bool:
        return (isinstance(other, AngleCodec) and self.num_classes == other.num_classes
                and self.step_deg == other.step_deg
                and np.array_equal(self.symmetry, other.symmetry))

    def __hash__(self) -> int:
        return hash((self.num_classes, self.step_deg, tuple(self.symmetry.tolist())))

    # ----------------------------------------------------------------------------------------
    def check_classes(self, classes, name: str = "classes") -> np.ndarray:
        """``classes`` as int64 after checking ``0 <= c < num_classes`` (same shape)."""
        c = _as_int_array(classes, name)
        if c.size and (c.min() < 0 or c.max() >= self.num_classes):
            bad = c[(c < 0) | (c >= self.num_classes)].reshape(-1)[0]
            raise ValueError(f"{name}: class index {int(bad)} is out of range "
                             f"0..{self.num_classes - 1} (the codec has {self.num_classes} "
                             "classes)")
        return c

    def check_expanded(self, expanded, name: str = "expanded") -> np.ndarray:
        """``expanded`` as int64 after checking ``0 <= e < num_expanded`` (same shape)."""
        e = _as_int_array(expanded, name)
        if e.size and (e.min() < 0 or e.max() >= self.num_expanded):
            bad = e[(e < 0) | (e >= self.num_expanded)].reshape(-1)[0]
            raise ValueError(f"{name}: expanded class {int(bad)} is out of range "
                             f"0..{self.num_expanded - 1} ({self!r})")
        return e

    def period(self, classes) -> np.ndarray:
        """Angular period of each class (radians; ``2*pi/s``, 0 for round): same shape."""
        return self.periods[self.check_classes(classes)]

    def bins(self, classes, thetas) -> np.ndarray:
        """Bin of each (class, angle) within its class: ``round((theta mod P)/step) mod k``.

        :param classes: int array of base classes.
        :param thetas: angles in radians, same shape (any real value; wrapped here).
        :returns: int64 array, same shape; 0 for round classes.
        """
        c = self.check_classes(classes)
        t = np.asarray(thetas, dtype=np.float64)
        if t.shape != c.shape:
            raise ValueError(f"classes and thetas must have the same shape, got {c.shape} and "
                             f"{t.shape}")
        if not np.isfinite(t).all():
            raise ValueError("thetas must be finite (radians); got NaN or inf")
        period = self.periods[c]
        k = self.bins_per_class[c]
        wrapped = normalize_angle(t, period)
        return np.mod(np.floor(wrapped / self.step + 0.5).astype(np.int64), k)

    def encode(self, classes, thetas) -> np.ndarray:
        """Expanded class ids ``offset[c] + bin``: int arrays of the same shape -> int64."""
        c = self.check_classes(classes)
        return self.offsets[c] + self.bins(c, thetas)

    def split(self, expanded) -> tuple[np.ndarray, np.ndarray]:
        """Base class and bin of each expanded id: ``(classes, bins)``, int64, same shape."""
        e = self.check_expanded(expanded)
        return self.base_class[e], self.bin_index[e]

    def decode(self, expanded) -> tuple[np.ndarray, np.ndarray]:
        """``(classes, thetas)`` of expanded ids: int64 classes, angles ``bin * step`` radians."""
        e = self.check_expanded(expanded)
        return self.base_class[e], self.bin_angles[e]

    def expanded_of(self, cls: int) -> np.ndarray:
        """All expanded ids of base class ``cls`` (``offset[cls] .. offset[cls] + k - 1``)."""
        c = int(self.check_classes(cls))
        return np.arange(self.offsets[c], self.offsets[c] + self.bins_per_class[c])


# --------------------------------------------------------------------------------------------
def o2u(obbs, classes, codec: AngleCodec) -> tuple[np.ndarray, np.ndarray]:
    """The paper's f_o2u: ``(N,5)`` OBBs and ``(N,)`` classes -> ``(aabbs (N,4), expanded (N,))``.

    The AABB is the tight hull ``(x1, y1, x2, y2)`` of the four corners (float pixels) and the
    expanded class is ``codec.encode(classes, theta)``.
    """
    obbs = as_obbs(obbs)
    c = codec.check_classes(_rows(classes))
    if c.shape != (len(obbs),):
        raise ValueError(f"o2u: expected {len(obbs)} classes (one per OBB row), got shape "
                         f"{np.shape(classes)}")
    if not np.isfinite(obbs).all():
        raise ValueError("o2u: OBBs must be finite (got NaN or inf)")
    return obb_to_aabb(obbs), codec.encode(c, obbs[:, 4])


def _rows(values) -> np.ndarray:
    """A scalar becomes one row; arrays keep their shape (checked by the caller)."""
    arr = np.asarray(values)
    return arr.reshape(1) if arr.ndim == 0 else arr


def _check_aabbs(aabbs) -> np.ndarray:
    arr = np.asarray(aabbs, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 4)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"u2o: expected AABBs of shape (N, 4) (x1, y1, x2, y2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("u2o: AABBs must be finite (got NaN or inf)")
    bad = (arr[:, 2] < arr[:, 0]) | (arr[:, 3] < arr[:, 1])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"u2o: AABB row {i} {arr[i].tolist()} has x2 < x1 or y2 < y1; "
                         "boxes must be (x1, y1, x2, y2) with x1 <= x2 and y1 <= y2")
    return arr


def _check_ratios(ratios, codec: AngleCodec) -> np.ndarray:
    r = np.asarray(ratios, dtype=np.float64).reshape(-1)
    if r.shape != (codec.num_classes,):
        raise ValueError(f"u2o: ratios must have shape ({codec.num_classes},) (w/h per class), "
                         f"got {np.shape(ratios)}")
    if not np.isfinite(r).all() or (r <= 0).any():
        raise ValueError(f"u2o: every class ratio w/h must be a positive number, got {r.tolist()}")
    return r


def fit_obbs(aabbs, thetas, ratios, method: str = "lsq",
             ratio_weight: float = DEFAULT_RATIO_WEIGHT) -> np.ndarray:
    """Fit OBBs to AABBs given each box's angle and ratio: the geometric core of :func:`u2o`.

    The OBB keeps the AABB's centre and takes ``theta`` as given (wrapped to ``[0, 2*pi)``); its
    size ``(w, h)`` comes from the extents ``W = x2 - x1``, ``H = y2 - y1`` and the ratio
    ``r = w / h``. With ``c = |cos theta|``, ``s = |sin theta|`` a box of size ``(w, h)`` has
    extents ``W = c w + s h`` and ``H = s w + c h``.

    ``method="paper"`` (section 3.B of the paper): a small box of ratio ``r`` is scaled until its
    leftmost vertex touches the AABB's left edge, i.e. ``h = W / (r c + s)``, ``w = r h``. It uses
    the horizontal extent only.

    ``method="lsq"`` (default): least squares over both extents with the ratio as a prior,

        minimise  (c w + s h - W)^2 + (s w + c h - H)^2 + lam * (w - r h)^2 / (1 + r^2)

    where the last term is the squared pixel distance of ``(w, h)`` from the ratio line and
    ``lam = ratio_weight``. The 2x2 system ``[[c, s], [s, c]]`` alone has determinant
    ``cos(2 theta)``: away from 45 degrees it pins the shape down exactly (``lam = 0`` is the
    exact solve), at 45 degrees it only sees ``w + h``. The prior blends the two smoothly, with no
    switch and no threshold: the extents' information about the unobservable direction ``w - h``
    is ``(c - s)^2``, so the fit follows the AABB where ``(c - s)^2 >> lam`` and the class ratio
    where ``(c - s)^2 << lam`` (always at 45 degrees). ``lam = inf`` is the ratio-constrained fit
    of both extents, ``h = (a W + b H) / (a^2 + b^2)`` with ``a = r c + s``, ``b = r s + c``.
    The default ``lam = 3`` was chosen with the ``u2o_methods`` benchmark: the decoded angle is
    off by up to half a bin (and by a whole bin when the detector picks a neighbour), and then a
    free shape fit follows the wrong angle, so the prior should dominate; a finite weight still
    lets the AABB correct a class ratio that is a few percent off. If noise makes the blended
    solution non-positive, the ratio-constrained fit is used for that box. Both methods are exact
    on a noiseless AABB whose angle is known; they differ under detector noise.

    :param aabbs: ``(N, 4)`` float ``(x1, y1, x2, y2)`` pixels, ``x1 <= x2``, ``y1 <= y2``.
    :param thetas: ``(N,)`` angles in radians (e.g. decoded bin centres, or refined angles).
    :param ratios: ``(N,)`` positive ``w / h`` per box.
    :param method: ``"lsq"`` or ``"paper"``.
    :param ratio_weight: ``lam`` above (``method="lsq"`` only), >= 0; ``inf`` = ratio-constrained.
    :returns: ``(N, 5)`` float64 OBBs.
    :raises ValueError: bad shapes, non-finite values, non-positive ratios, unknown method.
    """
    if method not in U2O_METHODS:
        raise ValueError(f"unknown u2o method {method!r}; choose one of {U2O_METHODS}")
    if np.isnan(ratio_weight) or ratio_weight < 0:
        raise ValueError(f"u2o: ratio_weight must be a number >= 0 (inf allowed), got "
                         f"{ratio_weight}")
    boxes = _check_aabbs(aabbs)
    n = len(boxes)
    theta = np.asarray(thetas, dtype=np.float64)
    theta = theta.reshape(1) if theta.ndim == 0 else theta
    r = np.asarray(ratios, dtype=np.float64)
    r = r.reshape(1) if r.ndim == 0 else r
    if theta.shape != (n,) or r.shape != (n,):
        raise ValueError(f"fit_obbs: expected thetas and ratios of shape ({n},) (one per AABB "
                         f"row), got {theta.shape} and {r.shape}")
    if not np.isfinite(theta).all():
        raise ValueError("fit_obbs: thetas must be finite (radians)")
    if not np.isfinite(r).all() or (r <= 0).any():
        raise ValueError(f"u2o: every ratio w/h must be a positive number, got "
                         f"{np.unique(r[~(np.isfinite(r) & (r > 0))]).tolist()}")
    big_w = boxes[:, 2] - boxes[:, 0]
    big_h = boxes[:, 3] - boxes[:, 1]
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    a = r * c + s  # W per unit h on the ratio line, >= min(r, 1) / sqrt(2) > 0
    b = r * s + c  # H per unit h on the ratio line
    if method == "paper":
        h = big_w / a
        w = r * h
    else:
        h_ratio = (a * big_w + b * big_h) / (a * a + b * b)  # ratio-constrained, >= 0
        if ratio_weight == np.inf:
            w, h = r * h_ratio, h_ratio
        else:
            lam = ratio_weight / (1.0 + r * r)
            # Normal equations of the residual rows [c, s], [s, c] and sqrt(lam) * [1, -r].
            m11 = c * c + s * s + lam
            m22 = s * s + c * c + lam * r * r
            m12 = 2.0 * c * s - lam * r
            v1 = c * big_w + s * big_h
            v2 = s * big_w + c * big_h
            det = m11 * m22 - m12 * m12  # > 0 when lam > 0 or theta is away from 45 degrees
            ok = det > 1e-12 * (m11 * m22)
            safe = np.where(ok, det, 1.0)
            w = (m22 * v1 - m12 * v2) / safe
            h = (m11 * v2 - m12 * v1) / safe
            use_ratio = ~ok | (w <= 0) | (h <= 0)
            w = np.where(use_ratio, r * h_ratio, w)
            h = np.where(use_ratio, h_ratio, h)
    centre_x = 0.5 * (boxes[:, 0] + boxes[:, 2])
    centre_y = 0.5 * (boxes[:, 1] + boxes[:, 3])
    return np.column_stack([centre_x, centre_y, w, h, normalize_angle(theta, TWO_PI)])


def fit_obbs_modes(aabbs, thetas, mode_ratios, mode_shares,
                   ratio_weight: float = DEFAULT_RATIO_WEIGHT,
                   box_noise: float = DEFAULT_BOX_NOISE) -> np.ndarray:
    """:func:`fit_obbs` ("lsq") with a prior of several shapes: each box takes the mode that
    explains its AABB best (:mod:`loop_core.shape_modes`).

    Each box is fitted once per mode ``m`` (ratio ``r_m``, share ``p_m`` of the labelled boxes);
    the fit's cost is the "lsq" objective of :func:`fit_obbs`, ``E_m`` in square pixels, read as
    Gaussian noise of ``sigma = box_noise * (W + H) / 2`` on the AABB's extents; the box keeps the
    mode of least ``E_m / sigma^2 - 2 log p_m`` (the most probable shape given the box). Away
    from 45 degrees the extents tell the shapes apart; near 45 degrees they cannot, and the most
    common shape wins. With one mode a box is fitted exactly as by :func:`fit_obbs`.

    :param aabbs: ``(N, 4)`` xyxy pixels. :param thetas: ``(N,)`` radians.
    :param mode_ratios: ``(N, K)`` positive ratios ``w / h`` of each box's class's modes.
    :param mode_shares: ``(N, K)`` their shares, ``0`` for a padded column (never chosen).
    :param ratio_weight: the prior weight ``lam`` of :func:`fit_obbs`.
    :param box_noise: the AABB extents' noise as a fraction of their mean, > 0.
    :returns: ``(N, 5)`` float64 OBBs.
    :raises ValueError: as :func:`fit_obbs`; shapes that do not match; a row with no share > 0.
    """
    boxes = _check_aabbs(aabbs)
    r, p = _check_modes(boxes, mode_ratios, mode_shares, box_noise, "fit_obbs_modes")
    if r.shape[1] == 1:
        return fit_obbs(boxes, thetas, r[:, 0], "lsq", ratio_weight)
    fits, costs = _mode_costs(boxes, np.asarray(thetas, dtype=np.float64).reshape(-1), r, p,
                              ratio_weight, box_noise)
    return fits[np.arange(len(boxes)), np.argmin(costs, axis=1)]


def _check_modes(boxes: np.ndarray, mode_ratios, mode_shares, box_noise: float,
                 who: str) -> tuple[np.ndarray, np.ndarray]:
    """``(ratios, shares)`` as ``(N, K)`` float64 arrays for :func:`fit_obbs_modes` and
    :func:`fit_obbs_angles`; ``ValueError`` naming ``who`` for shapes that do not match, a
    non-positive ``box_noise`` or a row with no share > 0."""
    r = np.asarray(mode_ratios, dtype=np.float64)
    p = np.asarray(mode_shares, dtype=np.float64)
    if r.ndim != 2 or r.shape != p.shape or len(r) != len(boxes):
        raise ValueError(f"{who}: expected mode ratios and shares of shape "
                         f"({len(boxes)}, K), got {r.shape} and {p.shape}")
    if not box_noise > 0:
        raise ValueError(f"{who}: box_noise must be > 0, got {box_noise}")
    if len(boxes) and not (p > 0).any(axis=1).all():
        raise ValueError(f"{who}: every box needs a mode with a share > 0")
    return r, p


def _mode_costs(boxes: np.ndarray, theta: np.ndarray, r: np.ndarray, p: np.ndarray,
                ratio_weight: float, box_noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Each box fitted ("lsq") at its heading ``theta`` ``(N,)`` in each shape ``r`` ``(N, K)``:
    ``(fits (N, K, 5), costs (N, K))``, the cost ``E_m / sigma^2 - 2 log p_m`` of
    :func:`fit_obbs_modes` (``inf`` for a padded column, ``p_m = 0``)."""
    big_w, big_h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    sigma2 = np.maximum(box_noise * 0.5 * (big_w + big_h), 1e-6) ** 2
    lam = 0.0 if ratio_weight == np.inf else ratio_weight
    fits, costs = [], []
    for k in range(r.shape[1]):
        rk = np.where(p[:, k] > 0, r[:, k], 1.0)
        obb = fit_obbs(boxes, theta, rk, "lsq", ratio_weight)
        w, h = obb[:, 2], obb[:, 3]
        energy = ((c * w + s * h - big_w) ** 2 + (s * w + c * h - big_h) ** 2
                  + lam * (w - rk * h) ** 2 / (1.0 + rk * rk))
        with np.errstate(divide="ignore"):
            costs.append(np.where(p[:, k] > 0, energy / sigma2 - 2.0 * np.log(p[:, k]), np.inf))
        fits.append(obb)
    return np.stack(fits, axis=1), np.stack(costs, axis=1)


#: The grid of :func:`fit_obbs_angles`' heading search (radians): 0.5 degree.
ANGLE_FIT_GRID = np.radians(0.5)


def fit_obbs_angles(aabbs, thetas, mode_ratios, mode_shares, span, angle_sigma,
                    ratio_weight: float = DEFAULT_RATIO_WEIGHT,
                    box_noise: float = DEFAULT_BOX_NOISE) -> np.ndarray:
    """:func:`fit_obbs_modes` with the heading fitted too: the AABB's extents tell an elongated
    part's heading far better than an angle bin does.

    A box of ratio ``r`` at heading ``theta`` has one pair of extents ``(W, H)`` for each size,
    so with the shape known the extents pin the heading down to its mirror images
    (``|cos|``, ``|sin|``): a 370 x 30 px screwdriver whose AABB is 10 px off is 1.5 degrees off
    at most, where a 10 degree bin leaves up to 5. Each box is fitted (the "lsq" fit of
    :func:`fit_obbs`) at every heading within ``span`` of its decoded one, on a
    :data:`ANGLE_FIT_GRID` grid, in every shape of its class; it keeps the heading and shape of
    least ``E / sigma^2 - 2 log p_m + (dtheta / angle_sigma)^2`` (``E`` the "lsq" fit's cost in
    square pixels, the extents' misfit and the ratio prior's: the prior is what tells headings
    apart, as a free shape fits any heading's extents; ``sigma`` the extents' noise as in
    :func:`fit_obbs_modes`; ``dtheta`` the offset from the decoded heading), refined between
    grid points by a parabola through the cost. Holding the shape to the ratio instead (``lam``
    infinite) did worse on the validation frames of real photographs and of the demo (a class's
    shapes are not exact). The
    prior keeps the decoded heading where the extents cannot tell (a square part: every heading
    has the same extents; near 45 degrees, a part's shape), and picks the mirror image nearest
    the decoded heading where two fit equally (near 0 and 90 degrees). Rows with ``span`` 0
    (round parts) keep their heading.

    :param aabbs: ``(N, 4)`` xyxy pixels. :param thetas: ``(N,)`` decoded headings, radians.
    :param mode_ratios: ``(N, K)`` ratios ``w / h`` of each box's class's shapes (``K = 1``: the
        class ratio). :param mode_shares: ``(N, K)`` their shares, ``0`` for a padded column.
    :param span: ``(N,)`` or scalar: the largest offset searched, radians, >= 0.
    :param angle_sigma: the decoded heading's error scale, radians, > 0.
    :returns: ``(N, 5)`` float64 OBBs.
    :raises ValueError: as :func:`fit_obbs_modes`; a negative span or a non-positive sigma.
    """
    boxes = _check_aabbs(aabbs)
    r, p = _check_modes(boxes, mode_ratios, mode_shares, box_noise, "fit_obbs_angles")
    n = len(boxes)
    theta = np.asarray(thetas, dtype=np.float64).reshape(-1)
    span = np.broadcast_to(np.asarray(span, dtype=np.float64), (n,))
    if (span < 0).any() or not angle_sigma > 0:
        raise ValueError(f"fit_obbs_angles: span must be >= 0 and angle_sigma > 0, got "
                         f"{span.min()} and {angle_sigma}")
    if n == 0:
        return np.zeros((0, 5))
    steps = int(np.ceil(span.max() / ANGLE_FIT_GRID)) if span.max() > 0 else 0
    offsets = np.arange(-steps, steps + 1) * ANGLE_FIT_GRID  # (G,)
    g = len(offsets)
    tried = (theta[:, None] + offsets[None, :]).ravel()  # (N * G,), box by box
    _, costs = _mode_costs(np.repeat(boxes, g, axis=0), tried, np.repeat(r, g, axis=0),
                           np.repeat(p, g, axis=0), ratio_weight, box_noise)
    cost = costs.reshape(n, g, -1).transpose(0, 2, 1) + ((offsets / angle_sigma) ** 2)[None, None]
    allowed = np.abs(offsets)[None, :] <= span[:, None] + 1e-12
    cost = np.where(allowed[:, None, :], cost, np.inf)  # (N, K, G)
    flat = cost.reshape(n, -1).argmin(axis=1)
    mode, at = flat // g, flat % g
    idx = np.arange(n)
    best = cost[idx, mode]  # (N, G)
    # a parabola through the best grid point and its neighbours (where both are searched)
    left = best[idx, np.maximum(at - 1, 0)]
    right = best[idx, np.minimum(at + 1, g - 1)]
    centre = best[idx, at]
    inner = (at > 0) & (at < g - 1) & np.isfinite(left) & np.isfinite(right)
    with np.errstate(invalid="ignore"):  # inf - inf beside a grid point out of span: unused
        curve = left - 2.0 * centre + right
        step = 0.5 * (left - right) / np.where(curve > 0, curve, 1.0)
    shift = np.where(inner & (curve > 0), step, 0.0)
    fitted = theta + offsets[at] + np.clip(shift, -0.5, 0.5) * ANGLE_FIT_GRID
    ratio = np.where(p > 0, r, 1.0)[idx, mode]
    return fit_obbs(boxes, fitted, ratio, "lsq", ratio_weight)


def u2o(aabbs, expanded, codec: AngleCodec, ratios, method: str = "lsq",
        ratio_weight: float = DEFAULT_RATIO_WEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """The paper's f_u2o: AABBs and expanded classes -> ``(obbs (N,5), classes (N,))``.

    Decodes each expanded id into its base class and bin-centre angle ``bin * step`` and fits the
    OBB with :func:`fit_obbs` (centre = AABB centre; size from the AABB extents and the class
    ratio; ``method`` ``"lsq"`` (default, both extents with a ratio prior) or ``"paper"``
    (leftmost-vertex scaling, section 3.B); the fit and its blend are explained there).

    :param aabbs: ``(N, 4)`` float ``(x1, y1, x2, y2)`` pixels, ``x1 <= x2``, ``y1 <= y2``.
    :param expanded: ``(N,)`` int expanded class ids of ``codec``.
    :param codec: the :class:`AngleCodec` that encoded the classes.
    :param ratios: ``(num_classes,)`` positive ``w / h`` per base class.
    :param method: ``"lsq"`` or ``"paper"``.
    :param ratio_weight: the lsq prior weight (see :func:`fit_obbs`).
    :returns: ``obbs (N, 5)`` float64 and base ``classes (N,)`` int64.
    :raises ValueError: bad shapes, out-of-range ids, non-positive ratios, unknown method.
    """
    if method not in U2O_METHODS:
        raise ValueError(f"u2o: unknown method {method!r}; choose one of {U2O_METHODS}")
    boxes = _check_aabbs(aabbs)
    r_all = _check_ratios(ratios, codec)
    e = codec.check_expanded(_rows(expanded))
    if e.shape != (len(boxes),):
        raise ValueError(f"u2o: expected {len(boxes)} expanded ids (one per AABB row), got shape "
                         f"{np.shape(expanded)}")
    classes, theta = codec.decode(e)
    obbs = fit_obbs(boxes, theta, r_all[classes], method=method, ratio_weight=ratio_weight)
    return obbs, classes
