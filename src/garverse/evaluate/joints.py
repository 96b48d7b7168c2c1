"""Body joint errors of a fit against a known body: MPJPE and PA-MPJPE (synthetic evaluation of
the photo-to-body stage)."""

from __future__ import annotations

import numpy as np

from garverse.geometry.alignment import similarity_from_correspondences


def similarity_align(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``source`` (N, 3) moved by the least-squares similarity onto ``target`` (Umeyama 1991,
    ``garverse.geometry.alignment``)."""
    return similarity_from_correspondences(source, target).apply(source)


def mpjpe(pred: np.ndarray, true: np.ndarray, root: list[int] | None = None) -> float:
    """Mean per-joint position error mean_j |p_j - t_j| (Euclidean, same units as the inputs)
    after translating both sets so that the mean of their ``root`` joints is at the origin
    (``root=None``: no alignment)."""
    p = np.asarray(pred, np.float64)
    t = np.asarray(true, np.float64)
    if root is not None:
        p = p - p[root].mean(0)
        t = t - t[root].mean(0)
    return float(np.linalg.norm(p - t, axis=1).mean())


def pa_mpjpe(pred: np.ndarray, true: np.ndarray) -> float:
    """MPJPE after the similarity (Procrustes) alignment of ``pred`` onto ``true``."""
    return mpjpe(similarity_align(pred, true), true)
