"""BOLD: Bunch Of Lines Descriptor (Tombari, Franchi, Di Stefano, ICCV 2013), our implementation.

Each line segment ``s_i`` is oriented by the image gradient (the gradient points to the left of
``start -> end`` in the image frame, so the orientation is defined up to contrast polarity, as in
the paper) and described by the geometry of its ``k`` nearest segments (by midpoint distance):
for each neighbour ``s_j``, with ``t = m_j - m_i`` the vector between midpoints,

* ``alpha`` = the signed angle (in ``[0, 2pi)``) from ``s_i`` to ``t``,
* ``beta``  = the signed angle (in ``[0, 2pi)``) from ``s_j`` to ``-t``.

Both are invariant to rotation, translation and scale. The ``(alpha, beta)`` pairs are
accumulated in a 2D histogram of ``n_bins x n_bins`` cells with bilinear (circular) soft
assignment, L2-normalised. Several bunch sizes ``k`` can be concatenated (the paper's
multi-``k`` descriptor), each histogram normalised, the whole scaled back to unit norm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

TWO_PI = 2.0 * np.pi


def signed_angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle from vectors ``u`` to ``v`` (``(..., 2)`` each) in ``[0, 2pi)``, ``atan2`` convention."""
    cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    dot = u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]
    return np.mod(np.arctan2(cross, dot), TWO_PI)


def pair_angles(direction: np.ndarray, midpoint: np.ndarray, query: np.ndarray,
                neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BOLD's primitives between segments ``query`` and their neighbours.

    :param direction: ``(N, 2)`` unit directions of all segments; :param midpoint: ``(N, 2)``.
    :param query: ``(Q,)`` int indices of the described segments.
    :param neighbours: ``(Q, k)`` int indices into the N segments (``>= N``: no neighbour).
    :return: ``(alpha (Q, k), beta (Q, k), valid (Q, k) bool)``, angles in ``[0, 2pi)``.
    """
    n = len(direction)
    valid = neighbours < n
    nb = np.where(valid, neighbours, 0)
    t = midpoint[nb] - midpoint[query][:, None, :]  # (Q, k, 2)
    valid &= np.hypot(t[..., 0], t[..., 1]) > 1e-9
    alpha = signed_angle(np.broadcast_to(direction[query][:, None, :], t.shape), t)
    beta = signed_angle(direction[nb], -t)
    return alpha, beta, valid


def angle_histogram(alpha: np.ndarray, beta: np.ndarray, valid: np.ndarray, n_bins: int
                    ) -> np.ndarray:
    """2D ``(alpha, beta)`` histograms with circular bilinear voting, L2-normalised.

    :param alpha, beta: ``(N, k)`` radians; :param valid: ``(N, k)`` bool.
    :return: ``(N, n_bins * n_bins)`` float32 (a row with no valid pair is zero).
    """
    n = alpha.shape[0]
    fa = alpha / TWO_PI * n_bins - 0.5
    fb = beta / TWO_PI * n_bins - 0.5
    a0, b0 = np.floor(fa), np.floor(fb)
    wa, wb = fa - a0, fb - b0
    a0, b0 = a0.astype(np.int64), b0.astype(np.int64)
    rows = np.broadcast_to(np.arange(n)[:, None], alpha.shape)
    hist = np.zeros(n * n_bins * n_bins)
    v = valid.astype(np.float64)
    for da, wa_ in ((0, 1 - wa), (1, wa)):
        for db, wb_ in ((0, 1 - wb), (1, wb)):
            cell = (rows * n_bins + np.mod(a0 + da, n_bins)) * n_bins + np.mod(b0 + db, n_bins)
            hist += np.bincount(cell.ravel(), (wa_ * wb_ * v).ravel(), minlength=hist.size)
    hist = hist.reshape(n, n_bins * n_bins)
    norm = np.linalg.norm(hist, axis=1, keepdims=True)
    return (hist / np.maximum(norm, 1e-12)).astype(np.float32)


def bold_descriptors(segments: np.ndarray, k_values=(5, 10, 20), n_bins: int = 12,
                     candidates: np.ndarray | None = None) -> np.ndarray:
    """BOLD descriptors of oriented segments.

    :param segments: ``(N, 2, 2)`` endpoints ``(start, end)``, pixels, already oriented.
    :param k_values: bunch sizes; one histogram each, concatenated.
    :param n_bins: bins per angle (``n_bins = 12`` is the paper's 30 degrees).
    :param candidates: optional ``(N,)`` bool: only these segments get described (the others
        still serve as neighbours).
    :return: ``(N, len(k_values) * n_bins**2)`` float32, unit L2 norm (rows of segments with no
        neighbour are zero).
    """
    segments = np.asarray(segments, np.float64).reshape(-1, 2, 2)
    n = len(segments)
    size = len(k_values) * n_bins * n_bins
    if n == 0:
        return np.zeros((0, size), np.float32)
    d = segments[:, 1] - segments[:, 0]
    d = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    mid = segments.mean(axis=1)
    kmax = int(max(k_values))
    q = np.arange(n) if candidates is None else np.nonzero(candidates)[0]
    _, nb = cKDTree(mid).query(mid[q], k=min(kmax + 1, n))
    nb = np.asarray(nb).reshape(len(q), -1)[:, 1:]  # drop the segment itself
    if nb.shape[1] < kmax:
        nb = np.pad(nb, ((0, 0), (0, kmax - nb.shape[1])), constant_values=n)
    alpha, beta, valid = pair_angles(d, mid, q, nb)
    parts = [angle_histogram(alpha[:, :k], beta[:, :k], valid[:, :k], n_bins) for k in k_values]
    out = np.zeros((n, size), np.float32)
    out[q] = np.concatenate(parts, axis=1) / np.sqrt(len(k_values))
    return out
