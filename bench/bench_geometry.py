"""Benchmark of loop_core.geometry's exact polygon IoU against shapely 2, in the same run.

Two scenes of random oriented boxes (uniform centres, sides 10..120 px, any angle), 1000 x 1000
pairs each (quick mode: 150 x 150):

* ``sparse``: centres over a 1000 x 1000 px image (about 1.7 % of the pairs overlap: detection
  and evaluation workloads look like this);
* ``dense``: centres in a 100 x 100 px window (about 72 % overlap: the clipping core itself).

shapely is timed the way a user would call it: ``shapely.intersection`` broadcast over all pairs
(``area`` of the result, union from the polygon areas), and also with an ``STRtree`` prefilter
(``query(..., predicate="intersects")``) so that both sides skip the disjoint pairs. The ratios
are shapely's time over ours, measured side by side (best of a few repeats each).
"""

from __future__ import annotations

import time

import numpy as np
import shapely

from bench.harness import benchmark
from loop_core.geometry import iou_matrix, obb_to_corners


def random_obbs(rng: np.random.Generator, n: int, span: float) -> np.ndarray:
    """``(n, 5)`` OBBs: centres uniform in ``[0, span]^2``, sides 10..120 px, any angle."""
    return np.column_stack([rng.uniform(0, span, (n, 2)), rng.uniform(10, 120, (n, 2)),
                            rng.uniform(0, 2 * np.pi, n)])


def _best(fn, repeats: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def shapely_iou_all_pairs(pa, pb) -> np.ndarray:
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def shapely_iou_strtree(pa, pb) -> np.ndarray:
    out = np.zeros((len(pa), len(pb)))
    ia, ib = shapely.STRtree(pb).query(pa, predicate="intersects")
    inter = shapely.area(shapely.intersection(pa[ia], pb[ib]))
    union = shapely.area(pa[ia]) + shapely.area(pb[ib]) - inter
    out[ia, ib] = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    return out


@benchmark("iou_matrix", "exact OBB IoU matrix, 1000x1000 random boxes, vs shapely 2 (same run)")
def bench_iou_matrix(quick: bool) -> dict:
    n = 150 if quick else 1000
    repeats = 1 if quick else 3
    rng = np.random.default_rng(0)
    figures: dict = {"pairs": n * n}
    for scene, span in (("sparse", 1000.0), ("dense", 100.0)):
        a, b = random_obbs(rng, n, span), random_obbs(rng, n, span)
        t_ours, ours = _best(lambda: iou_matrix(a, b), repeats)
        pa, pb = shapely.polygons(obb_to_corners(a)), shapely.polygons(obb_to_corners(b))
        t_all, ref = _best(lambda: shapely_iou_all_pairs(pa, pb), 1 if quick else 2)
        t_tree, ref_tree = _best(lambda: shapely_iou_strtree(pa, pb), repeats)
        figures.update({
            f"{scene}_overlap_fraction": float((ref > 0).mean()),
            f"{scene}_loop_s": t_ours,
            f"{scene}_shapely_all_pairs_s": t_all,
            f"{scene}_shapely_strtree_s": t_tree,
            f"{scene}_speedup_vs_shapely": t_all / t_ours,
            f"{scene}_speedup_vs_shapely_strtree": t_tree / t_ours,
            f"{scene}_max_abs_diff": float(max(np.abs(ours - ref).max(),
                                               np.abs(ours - ref_tree).max())),
        })
    return figures
