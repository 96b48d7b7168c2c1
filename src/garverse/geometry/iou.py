"""Intersection over union of boolean masks (any dimension) and of axis-aligned 2D boxes.

Conventions for the empty cases differ on purpose:

- two empty masks agree everywhere: ``mask_iou`` = 1 (a garment absent from both the prediction and
  the truth is a correct prediction);
- a box of zero area is no detection: ``box_iou`` = 0 whenever the union area is 0, so degenerate
  boxes never match anything (what duplicate-person suppression needs).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU = |A and B| / |A or B| of two masks of one shape (any number of dimensions).

    Args:
        a, b: arrays of equal shape; nonzero (``True``) = inside. Voxels, pixels or sample points
            all count 1 each.
    Returns:
        IoU in [0, 1]; 1.0 when both masks are empty.
    Raises:
        ValueError: the shapes differ.
    """
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = int(np.logical_or(a, b).sum())
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two axis-aligned boxes ``(x0, y0, x1, y1)`` (x0 <= x1, y0 <= y1; any one unit, e.g.
    pixels; a box with x1 < x0 or y1 < y0 has area 0).

    IoU = area(A and B) / (area(A) + area(B) - area(A and B)), in [0, 1]; 0.0 when the union area
    is 0 (see the module docstring).
    """
    ax0, ay0, ax1, ay1 = (float(x) for x in a)
    bx0, by0, bx1, by1 = (float(x) for x in b)
    inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
    union = max(0.0, ax1 - ax0) * max(0.0, ay1 - ay0) + max(0.0, bx1 - bx0) * max(0.0, by1 - by0) - inter
    return inter / union if union > 0 else 0.0
