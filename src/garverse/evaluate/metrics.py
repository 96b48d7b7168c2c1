"""Evaluation of one predicted garment against its ground truth (paper §5; formulas in
:mod:`garverse.geometry.metrics` and docs/metrics.md).

:func:`evaluate_meshes` computes each metric group on its own: one that cannot be computed (a mesh
whose holes cannot be capped for the volume IoU, a prediction without the template's topology for
the flipped-face fraction, a missing optional package) is ``None`` in the result and its reason is
in :attr:`MeshMetrics.unavailable`; the other groups are still reported.

The pure metric functions are re-exported here for users of ``garverse.evaluate``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Literal, TypeVar

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.geometry.iou import mask_iou
from garverse.geometry.metrics import (
    FSCORE_THRESHOLDS_MM,
    NUM_SURFACE_SAMPLES,
    NUM_VOLUME_SAMPLES,
    SurfaceMetrics,
    VertexDistances,
    boundary_iou,
    chamfer_distance_mm,
    flipped_face_fraction,
    point_to_surface,
    surface_metrics,
    vertex_distances,
    volume_iou,
)

__all__ = [
    "FSCORE_THRESHOLDS_MM", "METRIC_ERRORS", "MeshMetrics", "MetricName", "NUM_SURFACE_SAMPLES",
    "NUM_VOLUME_SAMPLES", "SurfaceMetrics", "VertexDistances", "boundary_iou", "chamfer_distance_mm",
    "evaluate_meshes", "flipped_face_fraction", "occupancy_iou", "point_to_surface", "silhouette_iou",
    "surface_metrics", "vertex_distances", "volume_iou",
]

log = logging.getLogger(__name__)

#: The metric groups of :class:`MeshMetrics`, each computed (or found unavailable) on its own.
MetricName = Literal["surface", "volume_iou", "vertex_distances", "flipped_face_fraction"]
#: Failures that make one metric unavailable instead of stopping the evaluation: bad or unclosable
#: input (``ValueError``), a failing native library (``RuntimeError``), a missing optional package
#: (``ImportError``), a mesh too large for the volume test (``MemoryError``). Anything else is a bug
#: and propagates.
METRIC_ERRORS: tuple[type[BaseException], ...] = (ValueError, RuntimeError, ImportError, MemoryError)
NO_TEMPLATE = "no template mesh given (needs a mesh with the prediction's faces, posed like it)"

T = TypeVar("T")


@dataclass(frozen=True)
class MeshMetrics:
    """All mesh-vs-mesh metrics of one item; one type whatever failed.

    Each group (:data:`MetricName`) is ``None`` exactly when it is a key of ``unavailable``, whose
    value says why (one line, e.g. ``"ValueError: half-edge (3, 7) occurs twice: ..."``).
    """

    surface: SurfaceMetrics | None
    volume_iou: float | None
    vertex_distances: VertexDistances | None
    flipped_face_fraction: float | None
    unavailable: dict[str, str] = field(default_factory=dict)
    fscore_thresholds_mm: tuple[float, ...] = FSCORE_THRESHOLDS_MM

    def as_dict(self) -> dict[str, float | None]:
        """Flat ``{name: value}`` of every reported number (mm / unitless), ``None`` where the group
        is unavailable; the same keys whatever failed."""
        s, vd = self.surface, self.vertex_distances
        out: dict[str, float | None] = {
            k: None if s is None else getattr(s, k)
            for k in ("chamfer_mm", "chamfer_pred_to_gt_mm", "chamfer_gt_to_pred_mm", "normal_consistency",
                      "normal_consistency_pred_to_gt", "normal_consistency_gt_to_pred")}
        for t in sorted(self.fscore_thresholds_mm):
            out[f"fscore_{t:g}mm"] = None if s is None else s.fscore[t]
        out["volume_iou"] = self.volume_iou
        for k in ("pred_to_gt_p99_mm", "pred_to_gt_max_mm", "gt_to_pred_p99_mm", "gt_to_pred_max_mm"):
            out[f"vertex_{k}"] = None if vd is None else getattr(vd, k)
        out["flipped_face_fraction"] = self.flipped_face_fraction
        return out


def _attempt(name: MetricName, compute: Callable[[], T], unavailable: dict[str, str]) -> T | None:
    try:
        return compute()
    except METRIC_ERRORS as exc:
        unavailable[name] = f"{type(exc).__name__}: {exc}"
        log.warning("%s unavailable: %s", name, unavailable[name])
        return None


def evaluate_meshes(pred: TriMesh, gt: TriMesh, num_surface_samples: int = NUM_SURFACE_SAMPLES,
                    num_volume_samples: int = NUM_VOLUME_SAMPLES, seed: int = 0,
                    template: TriMesh | None = None,
                    thresholds_mm: tuple[float, ...] = FSCORE_THRESHOLDS_MM) -> MeshMetrics:
    """Every metric of ``pred`` against ``gt`` (metres, one frame), each group independently.

    Args:
        pred, gt: predicted and ground-truth meshes.
        template: a mesh with ``pred``'s faces (the template topology) in the pose and frame of the
            prediction, e.g. the posed coarse garment a registration started from; its face normals
            are the reference orientation of the flipped-face fraction. ``None``: that metric is
            unavailable (reason :data:`NO_TEMPLATE`).
    Returns:
        :class:`MeshMetrics`; never raises for a metric that cannot be computed (see
        :data:`METRIC_ERRORS`).
    """
    unavailable: dict[str, str] = {}
    surface = _attempt("surface", lambda: surface_metrics(pred, gt, num_surface_samples, seed, thresholds_mm),
                       unavailable)
    iou = _attempt("volume_iou", lambda: volume_iou(pred, gt, num_volume_samples, seed), unavailable)
    vd = _attempt("vertex_distances", lambda: vertex_distances(pred, gt), unavailable)
    if template is None:
        flipped = None
        unavailable["flipped_face_fraction"] = NO_TEMPLATE
    else:
        flipped = _attempt("flipped_face_fraction", lambda: flipped_face_fraction(pred, template), unavailable)
    return MeshMetrics(surface, iou, vd, flipped, unavailable, tuple(thresholds_mm))


#: |pred and gt| / |pred or gt| of two boolean arrays of one shape (1 if both empty); the name
#: this module always had for :func:`garverse.geometry.iou.mask_iou`.
occupancy_iou = mask_iou


def silhouette_iou(mask_pred: np.ndarray, mask_gt: np.ndarray) -> float:
    """2D silhouette IoU |A and B| / |A or B| of two (H, W) masks (nonzero = garment; 1 if both empty)."""
    a = np.asarray(mask_pred)
    if a.ndim != 2:
        raise ValueError(f"masks must be (H, W), got {a.shape}")
    return mask_iou(a, mask_gt)
