"""Evaluation stage: reconstruction metrics (docs/metrics.md) and the registration protocol."""

from garverse.evaluate.closing import cap_holes
from garverse.evaluate.metrics import (
    FSCORE_THRESHOLDS_MM,
    MeshMetrics,
    SurfaceMetrics,
    boundary_iou,
    chamfer_distance_mm,
    evaluate_meshes,
    occupancy_iou,
    silhouette_iou,
    surface_metrics,
    volume_iou,
)

__all__ = [
    "FSCORE_THRESHOLDS_MM", "MeshMetrics", "SurfaceMetrics", "boundary_iou", "cap_holes",
    "chamfer_distance_mm", "evaluate_meshes", "occupancy_iou", "silhouette_iou", "surface_metrics",
    "volume_iou",
]
