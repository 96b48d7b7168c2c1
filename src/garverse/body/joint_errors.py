"""Body joint errors of a fit against a known body (synthetic evaluation of issue 4).

(These are metrics; they sit beside the body code until ``garverse.evaluate`` takes them.)
"""

from __future__ import annotations

import numpy as np


def similarity_align(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``source`` (N, 3) moved by the similarity (s, R, t) minimising sum |s R x + t - y|^2.

    Umeyama (1991): with centred X, Y and X^T Y = U S V^T, R = V D U^T, D = diag(1, 1, sign det(V U^T)),
    s = trace(S D) / |X|^2, t = mean(y) - s R mean(x).
    """
    x = np.asarray(source, np.float64)
    y = np.asarray(target, np.float64)
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    u, sv, vt = np.linalg.svd(xc.T @ yc)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rot = vt.T @ d @ u.T
    scale = float((sv * np.diag(d)).sum() / max((xc ** 2).sum(), 1e-300))
    return scale * xc @ rot.T + my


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
