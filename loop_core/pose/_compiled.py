"""The Gauss-Newton alignment of :func:`loop_core.pose.align.align_many` compiled with numba.

One call aligns every start over the levels asked, start after start, pixel loop after pixel
loop: the same arithmetic as :func:`loop_core.pose.align.align` without a Python or OpenCV call
per step. Each piece gives what the OpenCV or NumPy function that :func:`align` calls gives:

* :func:`sample` is ``cv2.warpAffine(INTER_LINEAR | WARP_INVERSE_MAP, BORDER_REPLICATE)`` on a
  float32 image, with OpenCV's fixed-point coordinates (1/1024 pixel, rounded to even) and its
  1/32-pixel interpolation weights, so the samples are OpenCV's to float32 rounding;
* :func:`blur` is ``cv2.GaussianBlur(patch, (0, 0), sigma)`` (the kernel of
  ``cv2.getGaussianKernel``, given by the caller; rows then columns; ``BORDER_REFLECT_101``);
* :func:`sobel` is the 3x3 Sobel pair over 8 with the border replicated, :func:`magnitude`
  ``cv2.magnitude``;
* the normalisation, the Huber weights, ``H`` and ``g``, the solve (Gaussian elimination with
  partial pivoting; a zero pivot is ``np.linalg.solve``'s singular matrix), the step limits,
  the composition and the convergence test are :func:`align`'s.

:func:`match_stack` (``cv2.matchTemplate``'s ``TM_CCOEFF_NORMED``, directly), :func:`down2` and
:func:`interpolated_peaks` are the pieces of the coarse-to-fine search
(:func:`loop_core.pose.align.search_peaks`).

Sums are in float64 (OpenCV and BLAS sum float32 in their own orders): the results are the
NumPy path's to rounding. ``cache=True``: the compilation (seconds) is paid once per machine and
kept beside this file in ``__pycache__``. The entry points release the GIL (``nogil``): the
pose stage runs them in several threads (:mod:`loop_core.pose.threads`), :func:`align_stack`
a share of the starts in each.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _reflect101(p, n):
    """OpenCV's ``borderInterpolate(p, n, BORDER_REFLECT_101)``."""
    if 0 <= p < n:
        return p
    if n == 1:
        return 0
    while p < 0 or p >= n:
        if p < 0:
            p = -p
        else:
            p = 2 * n - 2 - p
    return p


@njit(cache=True, error_model="numpy")
def sample(image, a, b, tx, ty, out):
    """The image seen through the similarity ``(a, b, tx, ty)`` into ``out`` ``(Ht, Wt)``
    (:func:`loop_core.pose.warp.sample`, as OpenCV computes it)."""
    h, w = image.shape
    ht, wt = out.shape
    u0, v0 = 0.5 - wt / 2.0, 0.5 - ht / 2.0
    m00, m01, m02 = a, -b, a * u0 - b * v0 + tx - 0.5
    m10, m11, m12 = b, a, b * u0 + a * v0 + ty - 0.5
    du = np.empty(wt, np.int64)
    dv = np.empty(wt, np.int64)
    for x in range(wt):
        du[x] = np.int64(np.rint(m00 * x * 1024.0))
        dv[x] = np.int64(np.rint(m10 * x * 1024.0))
    for y in range(ht):
        x0 = np.int64(np.rint((m01 * y + m02) * 1024.0)) + 16
        y0 = np.int64(np.rint((m11 * y + m12) * 1024.0)) + 16
        for x in range(wt):
            X = (x0 + du[x]) >> 5
            Y = (y0 + dv[x]) >> 5
            ax = np.float32(X & 31) * np.float32(1.0 / 32.0)
            ay = np.float32(Y & 31) * np.float32(1.0 / 32.0)
            xi, yi = X >> 5, Y >> 5
            if 0 <= xi and xi + 1 < w and 0 <= yi and yi + 1 < h:
                xa, xb, ya, yb = xi, xi + 1, yi, yi + 1
            else:  # the border replicated
                xa = min(max(xi, 0), w - 1)
                xb = min(max(xi + 1, 0), w - 1)
                ya = min(max(yi, 0), h - 1)
                yb = min(max(yi + 1, 0), h - 1)
            bx = np.float32(1.0) - ax
            by = np.float32(1.0) - ay
            out[y, x] = ((image[ya, xa] * (by * bx) + image[ya, xb] * (by * ax))
                         + (image[yb, xa] * (ay * bx) + image[yb, xb] * (ay * ax)))


@njit(cache=True, error_model="numpy")
def blur_scratch(h, w, k):
    """The float32 scratch :func:`blur` needs for an ``(h, w)`` patch and a kernel of ``k``."""
    return 2 * h * (w + k) + (h + k) * w


@njit(cache=True, error_model="numpy")
def blur(src, kernel, scratch, out):
    """``src`` blurred by the symmetric separable ``kernel`` (odd length; length 1: a copy)
    into ``out`` (C-contiguous); ``scratch``: 1-D float32 of at least :func:`blur_scratch`.
    Each pass is one loop per tap over the whole padded patch as one flat array (the rows
    after each other), which LLVM vectorises; the sums that straddle two rows are not kept."""
    h, w = src.shape
    k = len(kernel)
    if k == 1:
        out[:, :] = src
        return
    c = k // 2
    w2 = w + 2 * c
    n2 = h * w2
    rows = scratch[:n2]  # each source row with its borders (BORDER_REFLECT_101)
    across = scratch[n2:2 * n2]  # the row pass, at the row's stride
    cols = scratch[2 * n2:2 * n2 + (h + 2 * c) * w]  # the row pass with the rows' borders
    for y in range(h):
        r = src[y]
        inner = rows[y * w2 + c:y * w2 + c + w]
        for x in range(w):
            inner[x] = r[x]
        for x in range(c):
            rows[y * w2 + x] = r[_reflect101(x - c, w)]
            rows[y * w2 + c + w + x] = r[_reflect101(w + x, w)]
    m = n2 - 2 * c
    mid = rows[c:c + m]
    kc = kernel[c]
    for i in range(m):
        across[i] = kc * mid[i]
    for j in range(c):
        kj = kernel[j]
        left = rows[j:j + m]
        right = rows[k - 1 - j:k - 1 - j + m]
        for i in range(m):
            across[i] += kj * (left[i] + right[i])
    for y in range(h):
        t = cols[(c + y) * w:(c + y + 1) * w]
        a = across[y * w2:y * w2 + w]
        for x in range(w):
            t[x] = a[x]
    for y in range(c):  # the rows' borders
        top = _reflect101(-1 - y, h)
        bottom = _reflect101(h + y, h)
        cols[(c - 1 - y) * w:(c - y) * w] = cols[(c + top) * w:(c + top + 1) * w]
        cols[(c + h + y) * w:(c + h + y + 1) * w] = cols[(c + bottom) * w:(c + bottom + 1) * w]
    n = h * w
    o = out.reshape(n)
    mid = cols[c * w:c * w + n]
    for i in range(n):
        o[i] = kc * mid[i]
    for j in range(c):
        kj = kernel[j]
        top = cols[j * w:j * w + n]
        bottom = cols[(k - 1 - j) * w:(k - 1 - j) * w + n]
        for i in range(n):
            o[i] += kj * (top[i] + bottom[i])


@njit(cache=True, error_model="numpy")
def sobel(src, pad, gu, gv):
    """``(d/du, d/dv)`` of ``src`` into ``gu``, ``gv`` (3x3 Sobel over 8, border replicated;
    ``pad``: scratch of at least ``(H + 2, W + 2)``)."""
    h, w = src.shape
    for y in range(h + 2):
        sy = min(max(y - 1, 0), h - 1)
        r = pad[y]
        for x in range(w):
            r[x + 1] = src[sy, x]
        r[0] = src[sy, 0]
        r[w + 1] = src[sy, w - 1]
    for y in range(h):
        u, v = gu[y], gv[y]
        ul, um, ur = pad[y, 0:w], pad[y, 1:w + 1], pad[y, 2:w + 2]
        dl, dm, dr = pad[y + 2, 0:w], pad[y + 2, 1:w + 1], pad[y + 2, 2:w + 2]
        ml, mr = pad[y + 1, 0:w], pad[y + 1, 2:w + 2]
        for x in range(w):
            du = (ur[x] - ul[x]) + (dr[x] - dl[x]) + np.float32(2.0) * (mr[x] - ml[x])
            dv = ((dl[x] + dr[x] + np.float32(2.0) * dm[x])
                  - (ul[x] + ur[x] + np.float32(2.0) * um[x]))
            u[x] = np.float32(0.125) * du
            v[x] = np.float32(0.125) * dv


@njit(cache=True, error_model="numpy")
def magnitude(gu, gv, out):
    h, w = gu.shape
    for y in range(h):
        for x in range(w):
            out[y, x] = np.sqrt(gu[y, x] * gu[y, x] + gv[y, x] * gv[y, x])


#: Floating-point freedoms of the sums below: reassociation (so that LLVM may vectorise a sum)
#: and fused multiply-adds; nothing that changes what a NaN or an infinity does.
SUMS = {"reassoc", "contract"}


@njit(cache=True, error_model="numpy")
def _gather(x, px, out):
    """``x[px]`` into ``out`` (``x`` itself when ``px`` is every pixel)."""
    if len(px) == len(x):
        return x
    for i in range(len(px)):
        out[i] = x[px[i]]
    return out[:len(px)]


@njit(cache=True, fastmath=SUMS, error_model="numpy")
def _mean_sd(x, wn):
    """The weighted mean and standard deviation (floored at 1e-6) of ``x`` under the weights
    ``wn`` (summing to 1)."""
    mu = 0.0
    for i in range(len(x)):
        mu += wn[i] * x[i]
    var = 0.0
    for i in range(len(x)):
        d = x[i] - mu
        var += wn[i] * d * d
    return mu, np.sqrt(max(var, 1e-12))


@njit(cache=True, fastmath=SUMS, error_model="numpy")
def _accumulate(x, gu, gv, tmpl, wc, wn, X, Y, huber, H, g):
    """Add one channel's Huber-weighted Gauss-Newton ``H`` ``(4, 4)`` (upper triangle) and
    ``g`` ``(4,)``, from its weighted pixels' values ``x`` and gradients ``gu``, ``gv``; False
    (nothing added) when the patch is flat there."""
    mu, sd = _mean_sd(x, wn)
    if sd < 1e-5:
        return False
    inv_sd = 1.0 / sd
    inv_var = inv_sd * inv_sd
    h00 = h01 = h02 = h03 = h11 = h12 = h13 = h22 = h23 = h33 = 0.0
    g0 = g1 = g2 = g3 = 0.0
    for i in range(len(x)):
        r = tmpl[i] - (x[i] - mu) * inv_sd
        q = wc[i] / max(abs(r), huber)  # the weight times min(1, huber / |r|)
        u, v = np.float64(gu[i]), np.float64(gv[i])
        c0 = u * X[i] + v * Y[i]
        c1 = v * X[i] - u * Y[i]
        qh = q * inv_var
        qc0, qc1, qu, qv = qh * c0, qh * c1, qh * u, qh * v
        h00 += qc0 * c0
        h01 += qc0 * c1
        h02 += qc0 * u
        h03 += qc0 * v
        h11 += qc1 * c1
        h12 += qc1 * u
        h13 += qc1 * v
        h22 += qu * u
        h23 += qu * v
        h33 += qv * v
        qg = q * r * inv_sd
        g0 += qg * c0
        g1 += qg * c1
        g2 += qg * u
        g3 += qg * v
    H[0, 0] += h00
    H[0, 1] += h01
    H[0, 2] += h02
    H[0, 3] += h03
    H[1, 1] += h11
    H[1, 2] += h12
    H[1, 3] += h13
    H[2, 2] += h22
    H[2, 3] += h23
    H[3, 3] += h33
    g[0] += g0
    g[1] += g1
    g[2] += g2
    g[3] += g3
    return True


@njit(cache=True, fastmath=SUMS, error_model="numpy")
def _weighted_dot(x, t, wn, mu):
    """``sum(wn * t * (x - mu))``."""
    c = 0.0
    for i in range(len(x)):
        c += wn[i] * t[i] * (x[i] - mu)
    return c


@njit(cache=True, error_model="numpy")
def _solve(A, b):
    """``A x = b`` in place (``b`` becomes ``x``) by Gaussian elimination with partial
    pivoting; False for a singular ``A`` (a zero pivot)."""
    n = len(b)
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if A[p, c] == 0.0:
            return False
        if p != c:
            for k in range(n):
                A[c, k], A[p, k] = A[p, k], A[c, k]
            b[c], b[p] = b[p], b[c]
        for r in range(c + 1, n):
            f = A[r, c] / A[c, c]
            for k in range(c, n):
                A[r, k] -= f * A[c, k]
            b[r] -= f * b[c]
    for c in range(n - 1, -1, -1):
        s = b[c]
        for k in range(c + 1, n):
            s -= A[c, k] * b[k]
        b[c] = s / A[c, c]
    return True


@njit(cache=True, error_model="numpy")
def _channels(patch, kernel, scratch, pad, inten, iu, iv, edges, eu, ev, with_edges):
    """The intensity (blurred), its gradients, the edge channel (their magnitude) and, with
    ``with_edges``, the edge channel's gradients (``scratch``, ``pad``: scratch)."""
    blur(patch, kernel, scratch, inten)
    sobel(inten, pad, iu, iv)
    magnitude(iu, iv, edges)
    if with_edges:
        sobel(edges, pad, eu, ev)


@njit(cache=True, error_model="numpy", nogil=True)
def align_stack(images, which, P, steps, run, final, iterations, kernels, lengths, sigmas,
                px_i, tmpl_i, wc_i, wn_i, X_i, Y_i, px_e, tmpl_e, wc_e, wn_e, X_e, Y_e, sums,
                idx, L, huber, max_step_px, ht, wt, out):
    """:func:`loop_core.pose.align.align` from each start ``P[s]`` (``(S, 4)``, updated in
    place) in ``images[which[s]]`` (``(N, H, W)`` float32) over the levels ``run``; ``steps``
    ``(S,)`` counts the steps taken; ``out`` ``(S, 3)`` gets the correlations ``(ncc,
    intensity, edges)`` at the level ``final``. Per level ``l``: ``iterations[l]`` steps at
    most, blur
    ``kernels[l, :lengths[l]]``, blur sigma ``sigmas[l]``. Per channel (``_i``: intensity,
    ``_e``: edges; an empty ``px``: a channel without weight): the flat indices ``px`` of its
    weighted pixels, its template values there per level ``tmpl`` ``(levels, n)``, the weights
    times ``huber`` ``wc`` and over their sum ``wn``, and the pixels' template coordinates over
    ``L`` (``X``, ``Y``); ``sums``: the two channels' sums of weights. ``idx``: the parameters
    estimated (indices into ``(a, b, tx, ty)``)."""
    n = ht * wt
    patch = np.empty((ht, wt), np.float32)
    pad = np.empty((ht + 2, wt + 2), np.float32)
    scratch = np.empty(blur_scratch(ht, wt, kernels.shape[1]), np.float32)
    inten = np.empty((ht, wt), np.float32)
    iu = np.empty((ht, wt), np.float32)
    iv = np.empty((ht, wt), np.float32)
    edges = np.empty((ht, wt), np.float32)
    eu = np.empty((ht, wt), np.float32)
    ev = np.empty((ht, wt), np.float32)
    fi, fiu, fiv = inten.reshape(n), iu.reshape(n), iv.reshape(n)
    fe, feu, fev = edges.reshape(n), eu.reshape(n), ev.reshape(n)
    has_i, has_e = len(px_i) > 0, len(px_e) > 0
    bx = np.empty(n, np.float32)  # a channel's weighted pixels, gathered
    bu = np.empty(n, np.float32)
    bv = np.empty(n, np.float32)
    k = len(idx)
    H = np.zeros((4, 4))
    g = np.zeros(4)
    A = np.zeros((k, k))
    b = np.zeros(k)
    delta = np.zeros(4)
    for s in range(len(P)):
        image = images[which[s]]
        for level in run:
            kernel = kernels[level, :lengths[level]]
            lim = max_step_px * (1.0 + sigmas[level])
            for _ in range(iterations[level]):
                sample(image, P[s, 0], P[s, 1], P[s, 2], P[s, 3], patch)
                _channels(patch, kernel, scratch, pad, inten, iu, iv, edges, eu, ev, has_e)
                H[:, :] = 0.0
                g[:] = 0.0
                used = False
                if has_i:
                    used |= _accumulate(_gather(fi, px_i, bx), _gather(fiu, px_i, bu),
                                        _gather(fiv, px_i, bv), tmpl_i[level], wc_i, wn_i,
                                        X_i, Y_i, huber, H, g)
                if has_e:
                    used |= _accumulate(_gather(fe, px_e, bx), _gather(feu, px_e, bu),
                                        _gather(fev, px_e, bv), tmpl_e[level], wc_e, wn_e,
                                        X_e, Y_e, huber, H, g)
                if not used:
                    break
                for r in range(k):
                    for c in range(k):
                        i, j = idx[r], idx[c]
                        A[r, c] = H[min(i, j), max(i, j)]
                    A[r, r] *= 1.0 + 1e-3
                    b[r] = g[idx[r]]
                if not _solve(A, b):
                    break
                delta[:] = 0.0
                for r in range(k):
                    delta[idx[r]] = b[r]
                # rotation/scale were solved in units of 1/L; translation in template pixels
                delta[0] = min(max(delta[0] / L, -0.15), 0.15)
                delta[1] = min(max(delta[1] / L, -0.15), 0.15)
                delta[2] = min(max(delta[2], -lim), lim)
                delta[3] = min(max(delta[3], -lim), lim)
                pa, pb, ptx, pty = P[s, 0], P[s, 1], P[s, 2], P[s, 3]
                P[s, 0] = pa * (1.0 + delta[0]) - pb * delta[1]
                P[s, 1] = pb * (1.0 + delta[0]) + pa * delta[1]
                P[s, 2] = ptx + pa * delta[2] - pb * delta[3]
                P[s, 3] = pty + pb * delta[2] + pa * delta[3]
                steps[s] += 1
                if (abs(delta[2]) < 0.01 and abs(delta[3]) < 0.01
                        and abs(delta[0]) * L < 0.01 and abs(delta[1]) * L < 0.01):
                    break
        level = final
        sample(image, P[s, 0], P[s, 1], P[s, 2], P[s, 3], patch)
        _channels(patch, kernels[level, :lengths[level]], scratch, pad, inten, iu, iv, edges,
                  eu, ev, False)
        total = 0.0
        out[s, 0] = 0.0
        for col in range(1, 3):
            if col == 1:
                x, px, tm, wn = fi, px_i, tmpl_i[level], wn_i
            else:
                x, px, tm, wn = fe, px_e, tmpl_e[level], wn_e
            out[s, col] = 0.0
            if len(px) == 0:
                continue
            xs = _gather(x, px, bx)
            mu, sd = _mean_sd(xs, wn)
            sw = sums[col - 1]
            if sd >= 1e-5:
                out[s, col] = _weighted_dot(xs, tm, wn, mu) / sd
            out[s, 0] += sw * out[s, col]
            total += sw
        out[s, 0] /= max(total, 1e-12)


@njit(cache=True, error_model="numpy", nogil=True)
def search_patches(image, P, kernel, patches, edges):
    """For :func:`loop_core.pose.align.score_maps`: the image sampled at each pose ``P[k]``
    (``(K, 4)``) and blurred by ``kernel`` into ``patches[k]`` (``(K, Ht, Wt)``), and its
    gradients' magnitude into ``edges[k]``."""
    _, ht, wt = patches.shape
    pad = np.empty((ht + 2, wt + 2), np.float32)
    scratch = np.empty(blur_scratch(ht, wt, len(kernel)), np.float32)
    raw = np.empty((ht, wt), np.float32)
    gu = np.empty((ht, wt), np.float32)
    gv = np.empty((ht, wt), np.float32)
    for k in range(len(P)):
        sample(image, P[k, 0], P[k, 1], P[k, 2], P[k, 3], raw)
        blur(raw, kernel, scratch, patches[k])
        sobel(patches[k], pad, gu, gv)
        magnitude(gu, gv, edges[k])


@njit(cache=True, fastmath=True, error_model="numpy", nogil=True)
def match_stack(images, templ, out):
    """``cv2.matchTemplate(images[k], templ, TM_CCOEFF_NORMED)`` of each image of ``(K, H, W)``
    into ``out`` ``(K, H - th + 1, W - tw + 1)``, directly: one loop per template pixel over the
    image as one flat array (the map's rows at the image's stride, the entries past a row's end
    computed and not kept), which LLVM vectorises, and the windows' sums from integral images;
    for the small maps of :func:`loop_core.pose.align.search_peaks` (OpenCV's DFT costs by the
    image's area whatever the map's). OpenCV's scores to float32 rounding (fastmath); a flat
    window (a variance under 1e-9 of its sum of squares, the integral images' rounding) scores
    0, and a correlation just past the window's norm +-1, as OpenCV's."""
    k_all, h, w = images.shape
    th, tw = templ.shape
    oh, ow = out.shape[1], out.shape[2]
    n = th * tw
    mean = 0.0
    for i in range(th):
        for j in range(tw):
            mean += templ[i, j]
    mean /= n
    tz = np.empty(n, np.float32)
    norm = 0.0
    for i in range(th):
        for j in range(tw):
            v = templ[i, j] - mean
            tz[i * tw + j] = v
            norm += v * v
    norm = np.sqrt(norm)
    span = (oh - 1) * w + ow  # the flat entries that hold the map (at the image's stride)
    acc = np.empty(span, np.float32)
    integral = np.zeros((h + 1, w + 1))
    squares = np.zeros((h + 1, w + 1))
    for k in range(k_all):
        img = images[k].reshape(h * w)
        acc[:] = 0.0
        for i in range(th):
            for j in range(tw):
                t = tz[i * tw + j]
                src = img[i * w + j:i * w + j + span]
                for q in range(span):
                    acc[q] += t * src[q]
        for y in range(h):
            row, row2 = 0.0, 0.0
            for x in range(w):
                v = np.float64(img[y * w + x])
                row += v
                row2 += v * v
                integral[y + 1, x + 1] = integral[y, x + 1] + row
                squares[y + 1, x + 1] = squares[y, x + 1] + row2
        for y in range(oh):
            for x in range(ow):
                s = (integral[y + th, x + tw] - integral[y, x + tw] - integral[y + th, x]
                     + integral[y, x])
                s2 = (squares[y + th, x + tw] - squares[y, x + tw] - squares[y + th, x]
                      + squares[y, x])
                var = s2 - s * s / n
                t = np.sqrt(max(var, 0.0)) * norm
                c = np.float64(acc[y * w + x])
                if var <= 1e-9 * s2:  # flat but for the integral images' rounding
                    c = 0.0
                elif abs(c) < t:
                    c /= t
                elif abs(c) < t * 1.125:
                    c = 1.0 if c > 0 else -1.0
                else:
                    c = 0.0
                out[k, y, x] = c


@njit(cache=True, error_model="numpy", nogil=True)
def down2(stack, out):
    """The 2 x 2 means of each image of ``stack`` ``(K, H, W)`` into ``out`` ``(K, H // 2,
    W // 2)`` (:func:`loop_core.pose.align._down2`)."""
    k_all, h2, w2 = out.shape
    quarter = np.float32(0.25)
    for k in range(k_all):
        for y in range(h2):
            a, b = stack[k, 2 * y], stack[k, 2 * y + 1]
            for x in range(w2):
                out[k, y, x] = (((a[2 * x] + b[2 * x]) + a[2 * x + 1]) + b[2 * x + 1]) * quarter


@njit(cache=True, error_model="numpy", nogil=True)
def interpolated_peaks(maps, out):
    """:func:`loop_core.pose.align._interpolated_peak` of each map of ``(K, h, w)`` into
    ``out`` ``(K,)``."""
    k_all, h, w = maps.shape
    for k in range(k_all):
        m = maps[k]
        by, bx = 0, 0
        best = m[0, 0]
        for y in range(h):
            for x in range(w):
                if m[y, x] > best:
                    best, by, bx = m[y, x], y, x
        value = np.float64(best)
        for axis in range(2):
            if axis == 0:
                if not 0 < bx < w - 1:
                    continue
                lo, hi = np.float64(m[by, bx - 1]), np.float64(m[by, bx + 1])
            else:
                if not 0 < by < h - 1:
                    continue
                lo, hi = np.float64(m[by - 1, bx]), np.float64(m[by + 1, bx])
            curve = 2.0 * np.float64(best) - lo - hi
            if curve > 1e-9:
                value += (lo - hi) * (lo - hi) / (8.0 * curve)
        out[k] = value
