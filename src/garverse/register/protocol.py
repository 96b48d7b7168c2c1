"""Registration evaluation protocol (issue 3, paper §5): build targets that look like the implicit
stage's output from a ground-truth garment, register a coarse garment of the same category onto
them, and report Chamfer / normal consistency to the ground truth before and after, and the
boundary-vertex error. It lives in the registration stage (it runs :func:`register_garment`) and
uses only the pure metrics of :mod:`garverse.geometry.metrics`, so no stage imports another.

Target synthesis (:func:`implicit_like_target`): cap the garment's holes (the paper closes holes
before computing occupancy), take the signed distance on a voxel grid, extract the zero level with
marching cubes (which remeshes it and rounds sharp detail at the voxel scale), optionally add
Gaussian noise along the normals and Laplacian-smooth (what a noisy occupancy network followed by
marching cubes produces), and optionally drop regions (thin parts the network misses).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from garverse.core.garment import GarmentTemplate
from garverse.core.mesh import TriMesh
from garverse.geometry.closing import cap_holes
from garverse.geometry.metrics import surface_metrics
from garverse.geometry.normals import face_areas, vertex_normals
from garverse.geometry.sampling import resample_polyline, sample_surface
from garverse.geometry.topology import uniform_laplacian
from garverse.register.boundary import BoundaryTarget, crop_to_cylinder
from garverse.register.config import RegistrationConfig
from garverse.register.pipeline import register_garment


@dataclass(frozen=True)
class TargetSpec:
    """How to turn a ground-truth garment into an implicit-stage-like target."""

    voxel_size_m: float = 0.006
    """Marching-cubes grid spacing (the paper's 512^3 grid over ~2 m is ~4 mm)."""
    noise_sigma_m: float = 0.0
    """Std of Gaussian noise along vertex normals after marching cubes."""
    smoothing_iterations: int = 0
    """Uniform-Laplacian smoothing steps (lambda 0.5) after the noise."""
    drop_regions: tuple[tuple[tuple[float, float, float], float], ...] = ()
    """((centre_m, radius_m), ...): target faces with a vertex inside a ball are removed (missing parts)."""


NOISE_FREE = TargetSpec()
REALISTIC = TargetSpec(noise_sigma_m=0.002, smoothing_iterations=3)


def implicit_like_target(gt: TriMesh, spec: TargetSpec = NOISE_FREE, seed: int = 0) -> TriMesh:
    """A closed, remeshed version of ``gt`` (metres, same frame), see the module docstring."""
    import open3d as o3d
    from skimage.measure import marching_cubes

    closed = cap_holes(gt)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(closed.vertices.astype(np.float32)),
                        o3d.core.Tensor(closed.faces.astype(np.uint32)))
    h = spec.voxel_size_m
    lo = closed.vertices.min(0) - 3 * h
    hi = closed.vertices.max(0) + 3 * h
    shape = np.ceil((hi - lo) / h).astype(int) + 1
    axes = [lo[i] + h * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # Exact distances only in a narrow band (marching cubes reads the sign change between
    # neighbouring grid points, which lie within one voxel of the surface); elsewhere the clamped
    # value 2h. The band = voxels hit by dense surface samples, dilated twice; the sign from ray parity.
    from scipy.ndimage import binary_dilation

    dense = sample_surface(closed.vertices, closed.faces,
                           int(min(2e6, max(1e5, 20 * face_areas(closed.vertices, closed.faces).sum() / h ** 2))),
                           seed).points
    hit = np.zeros(shape, dtype=bool)
    ijk = np.clip(np.rint((dense - lo) / h).astype(int), 0, shape - 1)
    hit[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    near = binary_dilation(hit, iterations=2).ravel()
    dist = np.full(len(grid), 2 * h)
    dist[near] = scene.compute_distance(o3d.core.Tensor(grid[near].astype(np.float32)), nthreads=1).numpy()
    inside = scene.compute_occupancy(o3d.core.Tensor(grid.astype(np.float32)), nthreads=1).numpy() > 0.5
    sdf = np.where(inside, -dist, dist).reshape(*shape)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(h, h, h))
    verts = verts.astype(np.float64) + lo
    faces = faces.astype(np.int64)  # negative inside: skimage's winding is then CCW seen from outside
    rng = np.random.default_rng(seed)
    if spec.noise_sigma_m > 0:
        verts = verts + rng.normal(0.0, spec.noise_sigma_m, (len(verts), 1)) * vertex_normals(verts, faces)
    if spec.smoothing_iterations > 0:
        lap = uniform_laplacian(faces, len(verts))
        for _ in range(spec.smoothing_iterations):
            verts = verts - 0.5 * (lap @ verts)
    for centre, radius in spec.drop_regions:
        inside = np.linalg.norm(verts - np.asarray(centre), axis=1) < radius
        faces = faces[~inside[faces].any(axis=1)]
    used = np.unique(faces)
    remap = -np.ones(len(verts), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return TriMesh(verts[used], remap[faces])


def boundary_vertex_errors(registered: TriMesh, template: GarmentTemplate, gt: TriMesh,
                           gt_curves: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) distances (metres) from each registered template boundary vertex to the true boundary
    curve of the same name (closed polyline, resampled every 0.5 mm)."""
    errs = []
    for b in template.boundaries:
        dense = resample_polyline(gt_curves[b.name], 0.0005)
        d, _ = cKDTree(dense).query(registered.vertices[b.vertex_indices], k=1)
        errs.append(d)
    return np.concatenate(errs)


@dataclass(frozen=True)
class ProtocolResult:
    """Before/after figures of one protocol run (Chamfer in mm, boundary errors in mm)."""

    before: dict
    after: dict
    boundary_error_median_mm: float
    boundary_error_p90_mm: float
    boundary_error_before_median_mm: float
    seconds: dict = field(default_factory=dict)
    registered: TriMesh | None = None
    target: TriMesh | None = None
    rim_error_median_mm: float | None = None
    """Band targets: median distance of the extracted rim points to the true boundary curves."""
    crease_fraction: float | None = None
    """Band targets: fraction of rim cross-sections with a crease (the rest fell back to the axis)."""
    prealign_scale: float | None = None
    """Scale of the similarity pre-alignment (``None`` when off or skipped)."""

    def as_dict(self) -> dict:
        return {"before": self.before, "after": self.after,
                "chamfer_reduction": 1.0 - self.after["chamfer_mm"] / self.before["chamfer_mm"],
                "boundary_error_median_mm": self.boundary_error_median_mm,
                "boundary_error_p90_mm": self.boundary_error_p90_mm,
                "boundary_error_before_median_mm": self.boundary_error_before_median_mm,
                "rim_error_median_mm": self.rim_error_median_mm, "crease_fraction": self.crease_fraction,
                "prealign_scale": self.prealign_scale, "seconds": self.seconds}


def run_protocol(coarse: GarmentTemplate, gt: TriMesh, spec: TargetSpec = NOISE_FREE,
                 config: RegistrationConfig = RegistrationConfig(),
                 boundary_kind: Literal["curve", "band"] = "curve",
                 band_axis: Literal["known", "estimated"] = "known",
                 cylinder_radius_m: float = 0.015, num_samples: int = 50_000, seed: int = 0) -> ProtocolResult:
    """Register ``coarse`` (template topology, coarse shape) onto an implicit-like target made from
    ``gt`` (same topology as ``coarse``, so its loops give the true boundary curves).

    ``boundary_kind="curve"``: the true boundary curves are the targets. ``"band"``: the target
    surface inside tubes of ``cylinder_radius_m`` around them, with the tube's centre line given
    (``band_axis="known"``, as a predicted boundary cylinder would be) or not (``"estimated"``)."""
    target = implicit_like_target(gt, spec, seed)
    curves = {b.name: gt.vertices[b.vertex_indices] for b in coarse.boundaries}
    if boundary_kind == "curve":
        targets = {n: BoundaryTarget(n, c, "curve") for n, c in curves.items()}
    else:
        targets = {n: BoundaryTarget(n, crop_to_cylinder(target, c, cylinder_radius_m, seed=seed), "band",
                                     c if band_axis == "known" else None) for n, c in curves.items()}
    res = register_garment(coarse, target, targets, config)
    rim_err, crease = None, None
    rims = [f for f in res.strips if f.rim_curve is not None]
    if rims:
        rim_err = 1000 * float(np.median(np.concatenate([
            cKDTree(resample_polyline(curves[f.name], 0.0005)).query(f.rim_curve, k=1)[0] for f in rims])))
        crease = float(np.mean([f.crease_fraction for f in rims]))
    m0 = surface_metrics(coarse.mesh, gt, num_samples, seed)
    m1 = surface_metrics(res.mesh, gt, num_samples, seed)
    e1 = boundary_vertex_errors(res.mesh, coarse, gt, curves) * 1000
    e0 = boundary_vertex_errors(coarse.mesh, coarse, gt, curves) * 1000

    def pick(m):
        return {"chamfer_mm": m.chamfer_mm, "normal_consistency": m.normal_consistency,
                "fscore_5mm": m.fscore[5.0], "fscore_10mm": m.fscore[10.0]}

    return ProtocolResult(pick(m0), pick(m1), float(np.median(e1)), float(np.percentile(e1, 90)),
                          float(np.median(e0)), res.seconds, res.mesh, target, rim_err, crease,
                          None if res.prealignment is None else float(res.prealignment.scale))


def thin_part_drop_regions(gt: TriMesh, template: GarmentTemplate, num_regions: int = 2, radius_m: float = 0.03,
                           min_boundary_distance_m: float = 0.06, seed: int = 0
                           ) -> tuple[tuple[tuple[float, float, float], float], ...]:
    """``num_regions`` balls of ``radius_m`` for :attr:`TargetSpec.drop_regions` (parts the implicit
    stage misses): centred on random ground-truth vertices at least ``min_boundary_distance_m`` from
    every boundary (so the boundary targets stay intact) and ``2 radius_m`` from each other."""
    v = gt.vertices
    bd = np.concatenate([b.vertex_indices for b in template.boundaries])
    far = np.flatnonzero(cKDTree(v[bd]).query(v, k=1)[0] >= min_boundary_distance_m)
    rng = np.random.default_rng(seed)
    centres: list[np.ndarray] = []
    for i in rng.permutation(far):
        if all(np.linalg.norm(v[i] - c) >= 2 * radius_m for c in centres):
            centres.append(v[i])
        if len(centres) == num_regions:
            break
    return tuple((tuple(float(x) for x in c), float(radius_m)) for c in centres)


def deformed_ground_truth(template: GarmentTemplate, amplitude_m: float = 0.02, wavelength_m: float = 0.15,
                          num_waves: int = 6, sway_m: float = 0.03, seed: int = 0) -> TriMesh:
    """A ground truth of the template's topology with fold-like detail the template lacks: a sum of
    ``num_waves`` random plane waves (wavelength ``wavelength_m``) along the vertex normals, plus a
    sideways sway growing downwards (``sway_m`` at the lowest point), as cloth on a moving body."""
    rng = np.random.default_rng(seed)
    v = template.mesh.vertices
    n = vertex_normals(v, template.mesh.faces)
    dirs = rng.normal(size=(num_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, num_waves)
    field = np.sin((2 * np.pi / wavelength_m) * v @ dirs.T + phase).sum(1) / np.sqrt(num_waves)
    depth = (v[:, 2].max() - v[:, 2]) / max(np.ptp(v[:, 2]), 1e-9)
    sway = np.outer(depth ** 2, [sway_m, 0.5 * sway_m, 0.0])
    return template.mesh.with_vertices(v + amplitude_m * field[:, None] * n + sway)
