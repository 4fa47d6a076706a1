"""The shapes a class's labelled boxes take: its ratio ``w / h`` modes.

The wrapper rebuilds each oriented box from the detector's AABB, the decoded angle and a ratio
prior (:func:`loop_core.codec.fit_obbs`). For a rigid part one ratio is exact: the class table's.
A class named for a kind of object is not one shape: a dataset of "screwdrivers" or "pliers"
filmed in several shoots holds slim and stubby ones, open and closed ones (the Rokey
photographs' screwdrivers have ratios from 4 to 12, their needle-nose pliers 1.1 and 4.5). One
prior at the median then pulls every box towards a shape none of them has.

:func:`estimate_modes` finds the modes of one class's labelled ratios: a 1-D k-means in
``log(w / h)`` for k = 1, 2, 3 chosen by BIC, modes with under :data:`MIN_SHARE` of the boxes
dropped, modes closer than :data:`MERGE_FACTOR` merged. A class left with one mode keeps its
class table ratio, so a rigid part decodes as it always did. :class:`ShapeModes` holds every
class's modes (what ``loop train`` records in a checkpoint's ``meta["shape_modes"]``), and
:func:`loop_core.codec.fit_obbs_modes` fits each box to the mode that explains its AABB best.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: At most this many shapes per class.
MAX_MODES = 3
#: A mode of fewer than this fraction of the class's boxes is not kept (its boxes join the
#: nearest mode): a few odd labels are noise, not a shape.
MIN_SHARE = 0.1
#: Modes whose ratios are closer than this factor are one shape (label jitter of a rigid part
#: is a few percent).
MERGE_FACTOR = 1.2
#: Fewer labelled boxes than this per mode kept: too few to tell shapes apart.
MIN_BOXES_PER_MODE = 10


def _nearest(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``(N,)`` index of the centre nearest each of ``x`` ``(N,)``."""
    return np.argmin(np.abs(x[:, None] - centres[None, :]), axis=1)


def _kmeans_1d(x: np.ndarray, k: int, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """``(centres (k,), assignment (N,))`` of a deterministic 1-D k-means (quantile start)."""
    centres = np.quantile(x, (np.arange(k) + 0.5) / k)
    assign = np.zeros(len(x), np.int64)
    for _ in range(iterations):
        assign = _nearest(x, centres)
        new = np.array([x[assign == j].mean() if np.any(assign == j) else centres[j]
                        for j in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    return centres, assign


def estimate_modes(ratios, table_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """The shapes of one class's labelled boxes.

    :param ratios: ``(N,)`` positive ``w / h`` of the class's labelled boxes (any N >= 0).
    :param table_ratio: the class table's ratio, kept when the boxes show one shape.
    :returns: ``(modes (K,), shares (K,))``: ratios in ascending order and the fraction of the
        boxes nearest each (summing to 1); ``([table_ratio], [1.0])`` when K = 1.
    :raises ValueError: a non-positive or non-finite ratio.
    """
    r = np.asarray(ratios, dtype=np.float64).reshape(-1)
    if not (np.isfinite(r).all() and (r > 0).all()):
        raise ValueError("estimate_modes: every ratio w/h must be a positive number")
    single = np.array([float(table_ratio)]), np.ones(1)
    x = np.log(r)
    n = len(x)
    best = None
    for k in range(1, MAX_MODES + 1):
        if n < MIN_BOXES_PER_MODE * k:
            break
        centres, assign = _kmeans_1d(x, k)
        var = max(float(np.mean((x - centres[assign]) ** 2)), 1e-6)
        bic = n * np.log(var) + 2 * k * np.log(n)  # k centres and k shares
        if best is None or bic < best[0]:
            best = (bic, centres)
    if best is None or len(best[1]) == 1:
        return single
    centres = np.sort(best[1])
    while True:  # drop the smallest mode under MIN_SHARE, then merge the closest pair
        assign = _nearest(x, centres)
        shares = np.bincount(assign, minlength=len(centres)) / n
        if len(centres) > 1 and shares.min() < MIN_SHARE:
            centres = np.delete(centres, int(np.argmin(shares)))
            continue
        gaps = np.diff(centres)
        if len(gaps) and gaps.min() < np.log(MERGE_FACTOR):
            j = int(np.argmin(gaps))
            joined = (centres[j] * shares[j] + centres[j + 1] * shares[j + 1]) / (
                shares[j] + shares[j + 1])
            centres = np.concatenate([centres[:j], [joined], centres[j + 2:]])
            continue
        break
    if len(centres) == 1:
        return single
    return np.exp(centres), shares


@dataclass(frozen=True)
class ShapeModes:
    """Every class's shapes, padded: ``ratios (C, K)`` and ``shares (C, K)`` (0 past a class's
    own modes), ``K`` the most modes of any class."""

    ratios: np.ndarray
    shares: np.ndarray

    @classmethod
    def single(cls, table_ratios) -> "ShapeModes":
        """One shape per class: the class table's ratios ``(C,)``."""
        r = np.asarray(table_ratios, dtype=np.float64).reshape(-1, 1)
        return cls(r, np.ones_like(r))

    @classmethod
    def from_labels(cls, table_ratios, obbs: np.ndarray, classes: np.ndarray) -> "ShapeModes":
        """The modes of labelled boxes.

        :param table_ratios: ``(C,)`` the class table's ratios.
        :param obbs: ``(N, 5)`` labelled OBBs ``(cx, cy, w, h, theta)``, pixels.
        :param classes: ``(N,)`` their base classes in ``[0, C)``.
        """
        table = np.asarray(table_ratios, dtype=np.float64).reshape(-1)
        obbs = np.asarray(obbs, dtype=np.float64).reshape(-1, 5)
        classes = np.asarray(classes, dtype=np.int64).reshape(-1)
        ok = (obbs[:, 2] > 0) & (obbs[:, 3] > 0)
        per_class = [estimate_modes(obbs[ok & (classes == c), 2] / obbs[ok & (classes == c), 3],
                                    table[c]) for c in range(len(table))]
        return cls.from_lists([m.tolist() for m, _ in per_class],
                              [s.tolist() for _, s in per_class])

    @classmethod
    def from_lists(cls, ratios: list, shares: list) -> "ShapeModes":
        """From one list of ratios and one of shares per class (:meth:`to_state`'s form).

        :raises ValueError: lists of other lengths, an empty class, a ratio that is not a
            positive number, shares that are not positive or do not sum to 1.
        """
        if len(ratios) != len(shares) or not ratios:
            raise ValueError("shape modes: one list of ratios and one of shares per class")
        width = max(len(r) for r in ratios)
        out_r, out_s = np.ones((len(ratios), width)), np.zeros((len(ratios), width))
        for c, (r, s) in enumerate(zip(ratios, shares)):
            r, s = np.asarray(r, dtype=np.float64), np.asarray(s, dtype=np.float64)
            if r.ndim != 1 or r.shape != s.shape or len(r) == 0:
                raise ValueError(f"shape modes of class {c}: as many ratios as shares, at least one")
            if not (np.isfinite(r).all() and (r > 0).all() and np.isfinite(s).all()
                    and (s > 0).all() and abs(s.sum() - 1.0) < 1e-6):
                raise ValueError(f"shape modes of class {c}: ratios must be positive numbers and "
                                 f"shares positive fractions summing to 1, got {r.tolist()}, "
                                 f"{s.tolist()}")
            out_r[c, :len(r)], out_s[c, :len(r)] = r, s
        return cls(out_r, out_s)

    @classmethod
    def from_state(cls, state: dict, num_classes: int) -> "ShapeModes":
        """From a checkpoint's ``meta["shape_modes"]``.

        :raises ValueError: not :meth:`to_state`'s form, or not ``num_classes`` classes.
        """
        try:
            modes = cls.from_lists(list(state["ratios"]), list(state["shares"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"shape modes: expected {{'ratios': [[...], ...], 'shares': "
                             f"[[...], ...]}} ({type(exc).__name__}: {exc})") from None
        if len(modes.ratios) != num_classes:
            raise ValueError(f"shape modes of {len(modes.ratios)} classes for {num_classes}")
        return modes

    def to_state(self) -> dict:
        """Plain lists (JSON, a checkpoint's meta): ``{"ratios": [[..]..], "shares": [[..]..]}``."""
        keep = self.shares > 0
        return {"ratios": [self.ratios[c][keep[c]].tolist() for c in range(len(keep))],
                "shares": [self.shares[c][keep[c]].tolist() for c in range(len(keep))]}

    @property
    def counts(self) -> np.ndarray:
        """``(C,)`` the number of shapes of each class."""
        return (self.shares > 0).sum(axis=1)
