"""Garment registration (paper §4.4): fit the boundary strips, pre-align the template by a
similarity on them (as the authors' code does), refit, then NICP with the fitted strips as
landmarks. Input checks raise :class:`RegistrationInputError` (a ``ValueError``) with one clear line.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from garverse.core.garment import BoundaryLoop, GarmentTemplate
from garverse.core.mesh import TriMesh
from garverse.geometry.normals import face_areas
from garverse.geometry.topology import boundary_loops, edge_face_counts, k_ring
from garverse.register.align import Similarity, refine_similarity_icp, similarity_from_correspondences
from garverse.geometry.sampling import resample_polyline
from garverse.register.boundary import BoundaryTarget, StripFit, is_ordered_loop, fit_strip, rim_curve_from_band
from garverse.register.config import BoundaryFitConfig, RegistrationConfig
from garverse.register.nicp import NicpResult, normalising_frame, nicp

log = logging.getLogger(__name__)


class RegistrationInputError(ValueError):
    """Template, target or boundary annotations are unusable (empty, NaN, non-manifold, scale...)."""


@dataclass(frozen=True)
class RegistrationResult:
    """The registered garment: ``mesh`` has the template's faces exactly and vertices in the input
    frame; ``strips`` the fitted boundary strips (input frame); ``seconds`` wall time per step;
    ``prealignment`` the similarity applied to the template before NICP (``None`` if off/skipped)."""

    mesh: TriMesh
    strips: tuple[StripFit, ...]
    nicp: NicpResult
    seconds: dict[str, float]
    prealignment: Similarity | None = None


def check_mesh(mesh: TriMesh, what: str) -> None:
    """Raise :class:`RegistrationInputError` for empty, non-finite, degenerate or non-manifold meshes."""
    if mesh.num_faces == 0 or mesh.num_vertices < 3:
        raise RegistrationInputError(f"{what} mesh is empty (no faces)")
    if not np.isfinite(mesh.vertices).all():
        raise RegistrationInputError(f"{what} mesh has NaN or infinite vertex coordinates")
    if not face_areas(mesh.vertices, mesh.faces).sum() > 0:
        raise RegistrationInputError(f"{what} mesh has zero surface area")
    _, counts = edge_face_counts(mesh.faces)
    if counts.max() > 2:
        raise RegistrationInputError(
            f"{what} mesh is non-manifold: {int((counts > 2).sum())} edges are shared by more than two faces")


def check_scales(template: TriMesh, target: TriMesh, max_ratio: float) -> None:
    _, st = normalising_frame(template.vertices)
    _, sm = normalising_frame(target.vertices)
    ratio = max(st, sm) / max(min(st, sm), 1e-12)
    if ratio > max_ratio:
        raise RegistrationInputError(
            f"template and target sizes differ by {ratio:.1f}x (bounding-box diagonals {st:.3g} vs {sm:.3g}); "
            f"both must be in metres in one frame (limit {max_ratio:g}x)")


def boundaries_from_topology(mesh: TriMesh, strip_rings: int = 3) -> tuple[BoundaryLoop, ...]:
    """Name a plain mesh's open boundary loops ``boundary_0, boundary_1, ...`` (largest first), with
    ``strip_rings``-ring strips, for templates that come as bare mesh files."""
    loops = sorted(boundary_loops(mesh.faces), key=len, reverse=True)
    return tuple(BoundaryLoop(f"boundary_{i}", lp, k_ring(mesh.faces, mesh.num_vertices, lp, strip_rings))
                 for i, lp in enumerate(loops))


def match_boundary_targets(boundaries: Sequence[BoundaryLoop], vertices: np.ndarray,
                           curves: Sequence[np.ndarray], kind: str = "curve") -> dict[str, BoundaryTarget]:
    """Assign unnamed target boundary point sets to template loops by centroid distance (Hungarian)."""
    from scipy.optimize import linear_sum_assignment

    if len(curves) != len(boundaries):
        raise RegistrationInputError(
            f"template has {len(boundaries)} open boundaries but {len(curves)} target boundaries were given")
    a = np.array([vertices[b.vertex_indices].mean(0) for b in boundaries])
    bc = np.array([np.asarray(c, dtype=np.float64).mean(0) for c in curves])
    rows, cols = linear_sum_assignment(np.linalg.norm(a[:, None] - bc[None], axis=-1))
    return {boundaries[r].name: BoundaryTarget(boundaries[r].name, curves[c], kind) for r, c in zip(rows, cols)}


def register_garment(template: GarmentTemplate | TriMesh, target: TriMesh,
                     boundary_targets: Mapping[str, BoundaryTarget],
                     config: RegistrationConfig = RegistrationConfig(),
                     boundaries: Sequence[BoundaryLoop] | None = None) -> RegistrationResult:
    """Register a coarse garment (template topology) onto a fine target mesh (paper §4.4).

    Args:
        template: a :class:`GarmentTemplate` (its boundaries are used) or a bare :class:`TriMesh`
            with ``boundaries`` given.
        target: the fine garment surface (e.g. marching-cubes output, holes capped), same frame.
        boundary_targets: boundary name -> :class:`BoundaryTarget`, one per template boundary.
    Returns:
        :class:`RegistrationResult`; its mesh has exactly the template's faces, in the input frame.
    """
    if isinstance(template, GarmentTemplate):
        mesh, loops = template.mesh, tuple(template.boundaries)
    else:
        mesh, loops = template, tuple(boundaries or ())
    check_mesh(mesh, "template")
    check_mesh(target, "target")
    check_scales(mesh, target, config.max_scale_ratio)
    if not loops:
        raise RegistrationInputError("template has no boundary annotations (no boundary loops given)")
    missing = [b.name for b in loops if b.name not in boundary_targets]
    if missing:
        raise RegistrationInputError(f"missing target boundary annotations for {', '.join(missing)}")
    for b in loops:
        if b.vertex_indices.size < 3 or b.vertex_indices.max() >= mesh.num_vertices:
            raise RegistrationInputError(f"boundary {b.name!r} has invalid vertex indices")

    t0 = time.perf_counter()
    targets, rims = _resolve_band_targets(boundary_targets, loops, config.boundary)
    # the fit that feeds the pre-alignment keeps the template's own correspondences along each loop:
    # laying the unaligned loop along its target by arc length (slide_init) would turn it about its
    # own axis, which the similarity would take for a rotation of the garment
    first = dataclasses.replace(config.boundary, slide_init=False) if config.prealign != "none" else config.boundary
    strips = _fit_strips(mesh.vertices, mesh.faces, loops, targets, rims, first)
    start_mesh, sim = mesh, None
    t1 = time.perf_counter()
    if config.prealign != "none":
        lm, lp = _landmarks(strips)
        scaled = config.prealign == "similarity"
        bounds = _scale_bounds(mesh.vertices, loops, targets, config.prealign_scale_tolerance) if scaled else None
        try:
            sim = similarity_from_correspondences(mesh.vertices[lm], lp, with_scale=scaled, scale_bounds=bounds)
            # the strip fit started from the unaligned template, whose regularisers bias it: refine on
            # the loops against their own target curves (~1 mm spacing of the loops' scale)
            spacing = 0.5 * float(np.median([np.linalg.norm(np.diff(mesh.vertices[b.vertex_indices], axis=0),
                                                             axis=1).mean() for b in loops]))
            sim = refine_similarity_icp([mesh.vertices[b.vertex_indices] for b in loops],
                                        [_densified(targets[b.name].points, spacing * sim.scale)
                                         for b in loops], sim, with_scale=scaled, scale_bounds=bounds)
        except ValueError as exc:
            log.info("pre-alignment skipped: %s", exc)
            sim = None
        if sim is not None:
            log.info("pre-alignment: rotation %.2f deg, scale %.4f, translation %s", sim.rotation_angle_deg,
                     sim.scale, np.round(sim.translation, 4))
            start_mesh = mesh.with_vertices(sim.apply(mesh.vertices))
        if sim is not None or first != config.boundary:
            strips = _fit_strips(start_mesh.vertices, mesh.faces, loops, targets, rims, config.boundary)
    t2 = time.perf_counter()
    lm, lp = _landmarks(strips)
    data_mask = None
    if config.strip_landmarks == "loop":
        # the loops follow their fitted positions only; their rings become ordinary vertices
        on_loop = np.zeros(mesh.num_vertices, dtype=bool)
        on_loop[np.concatenate([b.vertex_indices for b in loops])] = True
        data_mask = ~on_loop
        keep = on_loop[lm]
        lm, lp = lm[keep], lp[keep]
    # the target -> template term must not pull the strips: their nearest target points include the
    # caps of a closed target (inside the openings)
    in_strip = np.zeros(mesh.num_vertices, dtype=bool)
    in_strip[np.concatenate([f.vertex_indices for f in strips])] = True
    cap_free = None
    if config.nicp.polish_coverage_weight > 0:
        _, scale = normalising_frame(start_mesh.vertices)
        cap_free = ~near_caps(target, [targets[b.name].points for b in loops],
                              config.nicp.coverage_cap_distance * scale)
    res = nicp(start_mesh, target, lm, lp, config.nicp, data_mask, ~in_strip, cap_free)
    t3 = time.perf_counter()
    log.info("registered %d vertices: boundary fit %.2f s, pre-align + refit %.2f s, nicp %.2f s",
             mesh.num_vertices, t1 - t0, t2 - t1, t3 - t2)
    return RegistrationResult(mesh.with_vertices(res.vertices), tuple(strips), res,
                              {"boundary_fit": t1 - t0, "prealign": t2 - t1, "nicp": t3 - t2}, sim)


def _resolve_band_targets(boundary_targets: Mapping[str, BoundaryTarget], loops: Sequence[BoundaryLoop],
                          config: BoundaryFitConfig) -> tuple[dict[str, BoundaryTarget], dict]:
    """Band targets in ``"rim"`` mode -> curve targets on the extracted rim (once, not per fit)."""
    out, rims = {}, {}
    for b in loops:
        tg = boundary_targets[b.name]
        if tg.kind == "band" and config.band_mode == "rim":
            try:
                rim, crease = rim_curve_from_band(tg.points, tg.axis)
            except ValueError as exc:
                raise RegistrationInputError(f"boundary {b.name!r}: {exc}") from exc
            rims[b.name] = (rim, crease)
            tg = BoundaryTarget(tg.name, rim, "curve")
        out[b.name] = tg
    return out, rims


def _fit_strips(vertices: np.ndarray, faces: np.ndarray, loops: Sequence[BoundaryLoop],
                targets: Mapping[str, BoundaryTarget], rims: dict, config: BoundaryFitConfig) -> list[StripFit]:
    """Fit every strip in the normalised frame of ``vertices``; results in the input frame."""
    c, s = normalising_frame(vertices)
    v_n = (vertices - c) / s
    strips = []
    for b in loops:
        fit = fit_strip(v_n, faces, b, targets[b.name].transformed(lambda p: (p - c) / s), config)
        rim, crease = rims.get(b.name, (None, None))
        strips.append(StripFit(fit.name, fit.vertex_indices, fit.positions * s + c, fit.final_chamfer * s * s,
                               rim, crease))
    return strips


def near_caps(target: TriMesh, curves: Sequence[np.ndarray], distance: float) -> np.ndarray:
    """(T,) bool: target vertices within ``distance`` (target units) of the cap of a boundary: the fan
    of triangles from each ordered target curve's centroid, as :func:`garverse.geometry.closing.cap_holes`
    closes a garment before its occupancy is computed (so a closed, implicit-stage-like target has its
    caps there). Unordered point sets (no polyline) are skipped."""
    from garverse.geometry.nearest import MeshProximity

    p = np.asarray(target.vertices, dtype=np.float64)
    out = np.zeros(len(p), dtype=bool)
    for c in curves:
        c = np.asarray(c, dtype=np.float64)
        if len(c) < 3 or not is_ordered_loop(c):
            continue
        n = len(c)
        fan = np.vstack([c, c.mean(0)])
        # only the vertices in the fan's box grown by ``distance`` can be that close to it (most of
        # the garment lies outside every cap's box)
        cand = np.flatnonzero(((p >= fan.min(0) - distance) & (p <= fan.max(0) + distance)).all(axis=1))
        if len(cand):
            faces = np.stack([np.arange(n), np.roll(np.arange(n), -1), np.full(n, n)], axis=1)
            out[cand] |= MeshProximity(fan, faces).closest(p[cand]).distances < distance
    return out


def _loop_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1).sum())


def _scale_bounds(vertices: np.ndarray, loops: Sequence[BoundaryLoop], targets: Mapping[str, BoundaryTarget],
                  tolerance: float) -> tuple[float, float] | None:
    """Scale guard of the similarity pre-alignment (issue 9): (rho / tolerance, rho * tolerance) with
    rho = (total length of the ordered target curves) / (total length of their template loops). A
    similarity scales every length, the openings' too; a scale far from rho means the landmarks'
    spread changed with the style (a hem moved up, as for shorts from the trousers template), not
    the garment's size, and must not shrink the whole template. ``None`` (no guard) when the
    tolerance is 0 or no target is an ordered curve."""
    if tolerance <= 0:
        return None
    lt, lm = 0.0, 0.0
    for b in loops:
        p = targets[b.name].points
        if targets[b.name].kind == "curve" and is_ordered_loop(p):
            lt += _loop_length(p)
            lm += _loop_length(vertices[b.vertex_indices])
    if lt <= 0 or lm <= 0:
        return None
    rho = lt / lm
    return rho / tolerance, rho * tolerance


def _densified(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a target curve every ``spacing`` if its points look ordered along a closed loop (no
    gap between consecutive points over 5x the median); unordered point sets are used as they are."""
    # the original test (kept so the pre-alignment is unchanged; it calls a coat's opening, whose edges
    # vary 1-6 cm, unordered, where :func:`is_ordered_loop` does not)
    gaps = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    return resample_polyline(points, spacing) if gaps.max() <= 5 * np.median(gaps) else points


def _landmarks(strips: Sequence[StripFit]) -> tuple[np.ndarray, np.ndarray]:
    lm = np.concatenate([f.vertex_indices for f in strips])
    lp = np.concatenate([f.positions for f in strips])
    lm, first = np.unique(lm, return_index=True)  # strips of two loops could overlap on tiny meshes
    return lm, lp[first]
