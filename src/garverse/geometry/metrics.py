"""Pure mesh-comparison metrics (paper §5, after Mescheder et al. 2019), exact formulas below.

They live here, below the stages, so that both ``garverse.evaluate`` (which reports them) and
``garverse.register`` (whose evaluation protocol uses them) may import them; docs/metrics.md is the
table of all of them.

Notation: P = predicted surface, G = ground-truth surface, S_P / S_G = N points drawn uniformly by
area on each (seeded, :func:`garverse.geometry.sampling.sample_surface`), V_P / V_G = the mesh
vertices, d(x, Y) = Euclidean distance from x to the closest point of surface Y (point-to-*surface*,
not to Y's samples or vertices), c_Y(x) that closest point, n_Y(.) the unit face normal of Y. All
inputs in metres.

- Chamfer (mm, **not squared**):
  CD_{P->G} = 1000 * mean_{p in S_P} d(p, G);  CD_{G->P} = 1000 * mean_{g in S_G} d(g, P);
  CD = (CD_{P->G} + CD_{G->P}) / 2   (the mean of the two directions, not their sum).
- Normal consistency (unitless, in [0, 1], orientation-free):
  NC_{P->G} = mean_{p in S_P} |n_P(p) . n_G(c_G(p))|;  NC = (NC_{P->G} + NC_{G->P}) / 2.
- F-score at tau (5, 10, 20 mm): precision = frac_{p in S_P}[d(p, G) < tau],
  recall = frac_{g in S_G}[d(g, P) < tau], F = 2 precision recall / (precision + recall), 0 if both 0.
- Vertex distances (mm; local defects that area-sampled means hide): D_{P->G} = {1000 d(v, G) : v in
  V_P}, D_{G->P} = {1000 d(v, P) : v in V_G}; reported per direction as the 99th percentile
  (``numpy.percentile``, linear interpolation between order statistics) and the maximum. Every
  vertex counts once, whatever its area, so one stray vertex shows in the max.
- Flipped faces (unitless, in [0, 1]; prediction and reference share faces, e.g. a registered
  template vs the posed template it started from): flipped = frac_{f}[n_P(f) . n_R(f) < 0] over all
  F faces, n_P / n_R the unnormalised right-hand-rule normals of face f on the prediction and on the
  reference (a face of zero area on either side has a zero normal and counts as not flipped).
- Volumetric IoU: both meshes get their holes capped (:func:`garverse.geometry.closing.cap_holes`);
  Q = M points uniform in the axis-aligned box around both, padded by 5 % of its diagonal;
  inside(x) = [winding number > 0.5]; IoU = |{q: in_P and in_G}| / |{q: in_P or in_G}| (1 if both
  empty). A Monte-Carlo estimate: standard error ~ sqrt(IoU (1 - IoU) / |union samples|).
- Boundary IoU: the volumetric IoU of the boundary regions, i.e. of the unions of tubes of radius r
  around each set's boundary curves (the paper's boundary cylinders, §4.3), estimated the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from garverse.core.mesh import TriMesh
from garverse.geometry.closing import cap_holes
from garverse.geometry.iou import mask_iou
from garverse.geometry.nearest import MeshProximity
from garverse.geometry.normals import face_normals
from garverse.geometry.sampling import resample_polyline, sample_surface

#: F-score thresholds, millimetres (issue 3).
FSCORE_THRESHOLDS_MM: tuple[float, ...] = (5.0, 10.0, 20.0)
#: Default sample counts: ~0.1 mm standard error on Chamfer for garment-sized meshes.
NUM_SURFACE_SAMPLES = 100_000
NUM_VOLUME_SAMPLES = 200_000
#: Percentile of the per-vertex distances reported beside their maximum.
VERTEX_DISTANCE_PERCENTILE = 99.0


@dataclass(frozen=True)
class SurfaceMetrics:
    """Chamfer, normal consistency and F-scores between two surfaces (formulas: module docstring)."""

    chamfer_mm: float
    chamfer_pred_to_gt_mm: float
    chamfer_gt_to_pred_mm: float
    normal_consistency: float
    normal_consistency_pred_to_gt: float
    normal_consistency_gt_to_pred: float
    fscore: dict[float, float] = field(default_factory=dict)  # tau_mm -> F
    precision: dict[float, float] = field(default_factory=dict)
    recall: dict[float, float] = field(default_factory=dict)


@dataclass(frozen=True)
class VertexDistances:
    """Per-vertex point-to-surface distances, millimetres (module docstring): every predicted vertex
    to the ground-truth surface (``pred_to_gt_*``) and every ground-truth vertex to the predicted
    surface (``gt_to_pred_*``); p99 = :data:`VERTEX_DISTANCE_PERCENTILE`-th percentile."""

    pred_to_gt_p99_mm: float
    pred_to_gt_max_mm: float
    gt_to_pred_p99_mm: float
    gt_to_pred_max_mm: float


def check_mesh(mesh: TriMesh, what: str) -> None:
    """Raise ``ValueError`` for a mesh no metric can use: no faces, or NaN / infinite vertices."""
    if mesh.num_faces == 0:
        raise ValueError(f"{what} mesh is empty (no faces)")
    if not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{what} mesh has NaN or infinite vertex coordinates")


def point_to_surface(points: np.ndarray, mesh: TriMesh) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distances d(x, mesh) (units of the inputs) and (N, 3) unit face normals at the closest
    points, for (N, 3) query ``points`` in the mesh's frame."""
    c = MeshProximity(mesh.vertices, mesh.faces).closest(points)
    return c.distances, c.normals


def surface_metrics(pred: TriMesh, gt: TriMesh, num_samples: int = NUM_SURFACE_SAMPLES, seed: int = 0,
                    thresholds_mm: tuple[float, ...] = FSCORE_THRESHOLDS_MM) -> SurfaceMetrics:
    """Chamfer (mm), normal consistency and F-scores of ``pred`` against ``gt`` (module docstring).

    Deterministic for a given ``seed``: the two sample sets use seeds derived from it.
    """
    check_mesh(pred, "predicted"); check_mesh(gt, "ground-truth")
    ss = np.random.SeedSequence(seed).spawn(2)
    sp_ = sample_surface(pred.vertices, pred.faces, num_samples, np.random.default_rng(ss[0]))
    sg = sample_surface(gt.vertices, gt.faces, num_samples, np.random.default_rng(ss[1]))
    d_pg, n_g_at = point_to_surface(sp_.points, gt)
    d_gp, n_p_at = point_to_surface(sg.points, pred)
    nc_pg = float(np.abs((sp_.normals * n_g_at).sum(1)).mean())
    nc_gp = float(np.abs((sg.normals * n_p_at).sum(1)).mean())
    cd_pg, cd_gp = 1000.0 * float(d_pg.mean()), 1000.0 * float(d_gp.mean())
    fs, pr, rc = {}, {}, {}
    for t in thresholds_mm:
        p = float((d_pg < t / 1000.0).mean())
        r = float((d_gp < t / 1000.0).mean())
        pr[t], rc[t] = p, r
        fs[t] = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return SurfaceMetrics(0.5 * (cd_pg + cd_gp), cd_pg, cd_gp, 0.5 * (nc_pg + nc_gp), nc_pg, nc_gp, fs, pr, rc)


def chamfer_distance_mm(pred: TriMesh, gt: TriMesh, num_samples: int = NUM_SURFACE_SAMPLES,
                        seed: int = 0) -> float:
    """CD = (CD_{P->G} + CD_{G->P}) / 2 in millimetres (module docstring)."""
    return surface_metrics(pred, gt, num_samples, seed).chamfer_mm


def vertex_distances(pred: TriMesh, gt: TriMesh,
                     percentile: float = VERTEX_DISTANCE_PERCENTILE) -> VertexDistances:
    """p99 and max of the per-vertex distances, mm: each of ``pred``'s vertices to ``gt``'s surface
    and each of ``gt``'s vertices to ``pred``'s surface (module docstring). Exact up to open3d's
    float32 closest-point queries (~1e-7 of the scene size); no sampling, so no seed."""
    check_mesh(pred, "predicted"); check_mesh(gt, "ground-truth")
    d_pg = 1000.0 * point_to_surface(pred.vertices, gt)[0]
    d_gp = 1000.0 * point_to_surface(gt.vertices, pred)[0]
    return VertexDistances(float(np.percentile(d_pg, percentile)), float(d_pg.max()),
                           float(np.percentile(d_gp, percentile)), float(d_gp.max()))


def flipped_face_fraction(pred: TriMesh, reference: TriMesh) -> float:
    """Fraction of faces whose normal on ``pred`` points against the same face's normal on
    ``reference`` (dot < 0; module docstring). Both meshes must have identical ``faces`` (the
    template's topology); ``reference`` is the orientation to keep, e.g. the posed template."""
    if pred.faces.shape != reference.faces.shape or not np.array_equal(pred.faces, reference.faces):
        raise ValueError(f"prediction does not have the reference's topology ({pred.num_faces} faces vs "
                         f"{reference.num_faces}, or other vertex indices)")
    check_mesh(pred, "predicted"); check_mesh(reference, "reference")
    dots = (face_normals(pred.vertices, pred.faces, normalize=False)
            * face_normals(reference.vertices, reference.faces, normalize=False)).sum(1)
    return float((dots < 0).mean())


def _padded_box_samples(lo: np.ndarray, hi: np.ndarray, num: int, seed: int) -> np.ndarray:
    pad = 0.05 * np.linalg.norm(hi - lo)
    lo, hi = lo - pad, hi + pad
    rng = np.random.default_rng(seed)
    return lo + rng.random((num, 3)) * (hi - lo)


def inside_mask(mesh: TriMesh, points: np.ndarray) -> np.ndarray:
    """(N,) bool: generalised winding number of the hole-capped mesh > 0.5 (Jacobson et al. 2013).

    Raises ``ValueError`` (from :func:`cap_holes`) when the mesh cannot be closed consistently."""
    import igl

    closed = cap_holes(mesh)
    w = igl.fast_winding_number(closed.vertices, closed.faces, np.ascontiguousarray(points, dtype=np.float64))
    return np.asarray(w) > 0.5


def volume_iou(pred: TriMesh, gt: TriMesh, num_samples: int = NUM_VOLUME_SAMPLES, seed: int = 0) -> float:
    """Volumetric IoU of the hole-capped meshes from inside tests on uniform box samples."""
    check_mesh(pred, "predicted"); check_mesh(gt, "ground-truth")
    allv = np.vstack([pred.vertices, gt.vertices])
    q = _padded_box_samples(allv.min(0), allv.max(0), num_samples, seed)
    return mask_iou(inside_mask(pred, q), inside_mask(gt, q))


def boundary_iou(pred_curves: list[np.ndarray], gt_curves: list[np.ndarray], radius_m: float = 0.01,
                 num_samples: int = NUM_VOLUME_SAMPLES, seed: int = 0) -> float:
    """IoU of the boundary regions: the union of tubes of radius ``radius_m`` around the closed
    polylines ``pred_curves`` vs ``gt_curves`` (each (K, 3) ordered loop points, metres)."""
    if not pred_curves or not gt_curves:
        raise ValueError("boundary IoU needs at least one boundary curve on each side")
    spacing = radius_m / 20.0  # point-to-curve error <= spacing^2 / (8 r) = r / 3200
    dense_p = np.vstack([resample_polyline(c, spacing) for c in pred_curves])
    dense_g = np.vstack([resample_polyline(c, spacing) for c in gt_curves])
    allp = np.vstack([dense_p, dense_g])
    lo, hi = allp.min(0) - radius_m, allp.max(0) + radius_m
    rng = np.random.default_rng(seed)
    q = lo + rng.random((num_samples, 3)) * (hi - lo)
    in_p = cKDTree(dense_p).query(q, k=1)[0] < radius_m
    in_g = cKDTree(dense_g).query(q, k=1)[0] < radius_m
    return mask_iou(in_p, in_g)
