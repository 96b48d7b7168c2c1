"""Similarity pre-alignment of the template on its boundary landmarks (the authors' code aligns the
template by a similarity on the boundary landmarks before its NICP; paper §4.4).

The closed-form similarity (Umeyama 1991) lives in ``garverse.geometry.alignment``; this module
adds the ICP-style refinement against the target boundary curves.
"""

from __future__ import annotations

import numpy as np

from garverse.geometry.alignment import MIN_SPREAD_RATIO, Similarity, similarity_from_correspondences

__all__ = ["MIN_SPREAD_RATIO", "Similarity", "similarity_from_correspondences", "refine_similarity_icp"]


def refine_similarity_icp(sources: list[np.ndarray], targets: list[np.ndarray], initial: Similarity,
                          with_scale: bool = True, num_iterations: int = 30, tolerance: float = 1e-9,
                          scale_bounds: tuple[float, float] | None = None) -> Similarity:
    """Iterative closest point with a similarity (Besl & McKay 1992, Umeyama's solve per step):
    each source point set (a template boundary loop, rest positions) is matched only to its own
    target set (that boundary's target curve, densely sampled), both ways (source -> nearest target
    and target -> nearest source, so a loop cannot shrink onto part of its curve), starting from
    ``initial`` (e.g. the similarity of the fitted strips, which is biased by the strip
    regularisers). Stops when the transformed sources move less than ``tolerance`` (target units).
    ``scale_bounds``: every step's scale is clamped into (lo, hi) (``similarity_from_correspondences``)."""
    from scipy.spatial import cKDTree

    trees = [cKDTree(t) for t in targets]
    sim = initial
    prev = None
    for _ in range(num_iterations):
        xs, ys = [], []
        for src, tgt, tree in zip(sources, targets, trees):
            moved = sim.apply(src)
            _, j = tree.query(moved, k=1)
            _, i = cKDTree(moved).query(tgt, k=1)
            xs += [src, src[i]]
            ys += [tgt[j], tgt]
        sim = similarity_from_correspondences(np.vstack(xs), np.vstack(ys), with_scale, scale_bounds)
        cur = np.vstack([sim.apply(s) for s in sources])
        if prev is not None and np.abs(cur - prev).max() < tolerance:
            break
        prev = cur
    return sim
