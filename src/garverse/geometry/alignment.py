"""Similarity / rigid alignment of corresponding point sets (Umeyama 1991).

Closed form of Umeyama, "Least-squares estimation of transformation parameters between two point
patterns", IEEE TPAMI 13(4): for correspondences x_i -> y_i, minimise
sum_i || y_i - (s R x_i + t) ||^2 over a rotation R (det +1), a scale s > 0 and a translation t.
Used by registration (pre-alignment on boundary landmarks) and by body evaluation (PA-MPJPE).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """y = scale * rotation @ x + translation. ``rotation`` (3, 3) float64, det +1; ``translation``
    (3,) in the target frame's units; ``scale`` unitless (1 for a rigid motion)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3) in the target frame."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    @property
    def rotation_angle_deg(self) -> float:
        return float(np.rad2deg(np.arccos(np.clip((np.trace(self.rotation) - 1.0) / 2.0, -1.0, 1.0))))

    @staticmethod
    def identity() -> "Similarity":
        return Similarity(np.eye(3), np.zeros(3), 1.0)


#: Correspondences whose second singular value (of the centred source) is below this fraction of
#: the first are (nearly) collinear: the rotation about their line is undetermined.
MIN_SPREAD_RATIO = 1e-3


def similarity_from_correspondences(source: np.ndarray, target: np.ndarray, with_scale: bool = True,
                                    scale_bounds: tuple[float, float] | None = None) -> Similarity:
    """Least-squares similarity (``with_scale``) or rigid motion mapping ``source`` onto ``target``.

    Args:
        source, target: (N, 3) float64 corresponding points (N >= 3, not collinear).
        scale_bounds: (lo, hi) with 0 < lo <= hi: the scale is clamped into it. Umeyama's rotation does
            not depend on the scale and the residual is a parabola in it, so the clamped scale with
            the translation re-solved is the exact least-squares optimum under the bound.
    Returns:
        :class:`Similarity`; exact (to round-off) when ``target`` is a similarity image of ``source``.
    Raises:
        ValueError: fewer than 3 points, shape mismatch, or collinear/coincident sources.
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or len(x) < 3:
        raise ValueError(f"need two (N>=3, 3) arrays of corresponding points, got {x.shape} and {y.shape}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    sx = np.linalg.svd(xc, compute_uv=False)
    if sx[0] <= 0 or sx[1] < MIN_SPREAD_RATIO * sx[0]:
        raise ValueError("similarity needs non-collinear source points")
    cov = yc.T @ xc / len(x)  # Umeyama's Sigma_xy (target x source)
    u, d, vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # nearest proper rotation, never a reflection
        e[2] = -1.0
    rot = (u * e) @ vt
    var_x = (xc ** 2).sum() / len(x)
    scale = float((d * e).sum() / var_x) if with_scale else 1.0
    if with_scale and scale_bounds is not None:
        lo, hi = scale_bounds
        if not 0 < lo <= hi:
            raise ValueError(f"scale bounds must satisfy 0 < lo <= hi, got {scale_bounds}")
        scale = float(np.clip(scale, lo, hi))
    return Similarity(rot, my - scale * rot @ mx, scale)
