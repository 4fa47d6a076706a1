"""Benchmarks of loop_core.codec: throughput of o2u / u2o, and the two u2o methods under noise.

``u2o_methods`` measures what the paper's f_u2o (leftmost-vertex scaling, ``method="paper"``) and
LOOP's fit of both AABB extents with a ratio prior (``method="lsq"``) give back on AABBs that look
like detector output. Ground truth: random OBBs of six classes with ratios 1, 1.5, 2, 3, 4, 5,
heights 20..80 px, angles uniform over the full turn, codec step 10 degrees. Each condition
perturbs the AABB and/or the expanded class, runs both methods on the same inputs, and reports
the mean IoU with the ground truth:

* ``quantised``: exact AABB, true bin (the decoded angle is up to 5 degrees off: quantisation);
* ``bin_centre_jitter2``: angles on bin centres, AABB edges jittered by N(0, 2 px);
* ``jitter2`` / ``jitter4``: quantised angles and AABB edges jittered by N(0, 2 or 4 px);
* ``wrong_bin``: exact AABB, the bin off by one (either side);
* ``wrong_bin_jitter2``: both;
* ``ratio_off10_jitter2``: jitter 2 px and every class ratio 10 % too large (a badly measured
  class table), the case where the exact-solve part of lsq can help.

The lsq fit is also reported at its two limits (``lsq_exact``: ratio_weight 0, the plain 2x2
solve; ``lsq_ratio``: ratio_weight inf) so that the default blend can be judged.
"""

from __future__ import annotations

import time

import numpy as np

from bench.harness import benchmark
from loop_core.codec import AngleCodec, o2u, u2o
from loop_core.geometry import iou_pairs

RATIOS = np.array([1.0, 1.5, 2.0, 3.0, 4.0, 5.0])


def _scene(rng: np.random.Generator, n: int, on_centre: bool = False):
    codec = AngleCodec(len(RATIOS), step_deg=10.0)
    cls = rng.integers(0, len(RATIOS), n)
    h = rng.uniform(20, 80, n)
    theta = rng.uniform(0, 2 * np.pi, n)
    if on_centre:
        theta = codec.decode(codec.encode(cls, theta))[1]
    obbs = np.column_stack([rng.uniform(200, 800, (n, 2)), RATIOS[cls] * h, h, theta])
    return codec, cls, obbs


def _jitter(rng, aabbs, sigma):
    noisy = aabbs + rng.normal(0, sigma, aabbs.shape)
    lo = np.minimum(noisy[:, :2], noisy[:, 2:])
    hi = np.maximum(noisy[:, :2], noisy[:, 2:])
    return np.column_stack([lo, hi])


def _neighbour_bin(rng, codec, expanded):
    cls, bins = codec.split(expanded)
    step = rng.choice([-1, 1], len(expanded))
    return codec.offsets[cls] + np.mod(bins + step, codec.bins_per_class[cls])


@benchmark("u2o_methods", "mean IoU of u2o 'paper' vs 'lsq' on detector-like noisy AABBs")
def bench_u2o_methods(quick: bool) -> dict:
    n = 2000 if quick else 50000
    rng = np.random.default_rng(0)
    figures: dict = {"boxes_per_condition": n, "step_deg": 10.0}
    conditions = ["quantised", "bin_centre_jitter2", "jitter2", "jitter4", "wrong_bin",
                  "wrong_bin_jitter2", "ratio_off10_jitter2"]
    variants = {"paper": dict(method="paper"), "lsq": dict(method="lsq"),
                "lsq_exact": dict(method="lsq", ratio_weight=0.0),
                "lsq_ratio": dict(method="lsq", ratio_weight=np.inf)}
    for cond in conditions:
        codec, cls, obbs = _scene(rng, n, on_centre=cond.startswith("bin_centre"))
        aabbs, expanded = o2u(obbs, cls, codec)
        ratios = RATIOS.copy()
        if "jitter2" in cond:
            aabbs = _jitter(rng, aabbs, 2.0)
        if "jitter4" in cond:
            aabbs = _jitter(rng, aabbs, 4.0)
        if cond.startswith("wrong_bin"):
            expanded = _neighbour_bin(rng, codec, expanded)
        if cond.startswith("ratio_off10"):
            ratios = RATIOS * 1.1
        for name, kwargs in variants.items():
            fitted, _ = u2o(aabbs, expanded, codec, ratios, **kwargs)
            figures[f"{cond}_{name}"] = float(iou_pairs(fitted, obbs).mean())
        figures[f"{cond}_lsq_minus_paper"] = figures[f"{cond}_lsq"] - figures[f"{cond}_paper"]
    return figures


@benchmark("codec_throughput", "o2u and u2o (both methods) boxes per second, one thread")
def bench_codec_throughput(quick: bool) -> dict:
    n = 20000 if quick else 1_000_000
    repeats = 1 if quick else 3
    rng = np.random.default_rng(1)
    codec, cls, obbs = _scene(rng, n)
    figures: dict = {"boxes": n}

    def best(fn):
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    aabbs, expanded = o2u(obbs, cls, codec)
    figures["o2u_boxes_per_s"] = n / best(lambda: o2u(obbs, cls, codec))
    figures["encode_per_s"] = n / best(lambda: codec.encode(cls, obbs[:, 4]))
    for method in ("lsq", "paper"):
        figures[f"u2o_{method}_boxes_per_s"] = n / best(
            lambda: u2o(aabbs, expanded, codec, RATIOS, method=method))
    return figures
