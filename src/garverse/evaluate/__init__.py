"""Evaluation stage: reconstruction metrics (docs/metrics.md). The pure metric functions live in
:mod:`garverse.geometry.metrics` and :mod:`garverse.geometry.iou`; the registration protocol in
:mod:`garverse.register.protocol`."""

from garverse.evaluate.metrics import (
    FSCORE_THRESHOLDS_MM,
    MeshMetrics,
    SurfaceMetrics,
    VertexDistances,
    boundary_iou,
    chamfer_distance_mm,
    evaluate_meshes,
    flipped_face_fraction,
    occupancy_iou,
    silhouette_iou,
    surface_metrics,
    vertex_distances,
    volume_iou,
)
from garverse.geometry.closing import cap_holes

__all__ = [
    "FSCORE_THRESHOLDS_MM", "MeshMetrics", "SurfaceMetrics", "VertexDistances", "boundary_iou", "cap_holes",
    "chamfer_distance_mm", "evaluate_meshes", "flipped_face_fraction", "occupancy_iou", "silhouette_iou",
    "surface_metrics", "vertex_distances", "volume_iou",
]
