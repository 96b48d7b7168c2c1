"""Boundary strip fitting (paper §4.4, Eq. L_boundary).

Each template boundary strip (the loop and a few edge rings around it) is cut out as its own small
mesh and deformed onto a target boundary with Chamfer + Laplacian + edge-length + normal-consistency
terms, in torch with KD-tree correspondences. The fitted strips are the landmarks of the NICP.

Band targets (the part of the target inside a boundary cylinder, as the paper crops the fine mesh)
are first reduced to the boundary *curve* (:func:`rim_curve_from_band`): the implicit stage's mesh
is closed (holes were capped before computing occupancy), so inside the cylinder it has two sheets,
the garment and the cap, which meet at the boundary. Fitting the strip surface to the whole band
pulls the loop into the cap (~11 mm median error on noise-free targets); fitting the loop to the
crease between the two sheets pins it to the true edge.

Openings of another size (issue 9): Chamfer alone lets a loop longer than its target curve fold back
and forth along it (a frill). With ``BoundaryFitConfig.slide_init`` the strip starts from its loop laid
along the target curve by arc length (:func:`slide_loop_onto_curve`, rings following by harmonic
extension) and the regularisers are relative to that shape; the strip-row smoothness term
(:class:`garverse.geometry.losses.RowSmoothness`, an addition to Eq. L_boundary) penalises zig-zags
along the loop and its rings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import cKDTree

from garverse.core.garment import BoundaryLoop
from garverse.core.mesh import TriMesh
from garverse.geometry.losses import MeshRegularizer, RowSmoothness, chamfer_loss
from garverse.geometry.sampling import resample_polyline, sample_surface
from garverse.geometry.topology import ring_depths, row_edges, unique_edges, vertex_adjacency
from garverse.register.config import BoundaryFitConfig

log = logging.getLogger(__name__)

BoundaryTargetKind = Literal["curve", "band"]

#: A cross-section is "flat" (no crease: garment and cap nearly coplanar, e.g. a neckline on the
#: shoulders) when its knee lies closer than this fraction of the chord to the chord. A right-angle
#: L of two equal legs gives 0.5, legs 30 degrees off straight give 0.13.
RIM_FLAT_RATIO = 0.1
#: Legs within this angle of parallel are not intersected (the intersection is ill-conditioned).
RIM_MIN_CREASE_DEG = 12.0


@dataclass(frozen=True)
class BoundaryTarget:
    """Where one template boundary should go.

    Attributes:
        name: the template boundary's name (e.g. ``"hem"``).
        points: (K, 3) float64, the target's frame, metres.
        kind: ``"curve"``: points along the boundary curve (e.g. a predicted boundary cylinder's
            axis); fitted against the template *loop*. ``"band"``: points of the target surface
            inside a boundary cylinder (how the paper crops the fine mesh); by default reduced to
            the boundary curve with :func:`rim_curve_from_band` and fitted against the loop
            (``BoundaryFitConfig.band_mode``).
        axis: optional (A, 3) ordered closed polyline, the boundary cylinder's centre line (same
            frame), for band targets; without it the centre line is estimated from the band.
    """

    name: str
    points: np.ndarray
    kind: BoundaryTargetKind = "curve"
    axis: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
            raise ValueError(f"boundary target {self.name!r} needs (K>=3, 3) points, got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"boundary target {self.name!r} has NaN or infinite points")
        object.__setattr__(self, "points", p)
        if self.axis is not None:
            a = np.asarray(self.axis, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 3 or len(a) < 3 or not np.isfinite(a).all():
                raise ValueError(f"boundary target {self.name!r} axis must be finite (A>=3, 3), got {a.shape}")
            object.__setattr__(self, "axis", a)

    def transformed(self, fn) -> "BoundaryTarget":
        """The same target with ``fn`` ((N, 3) -> (N, 3)) applied to its points and axis."""
        return BoundaryTarget(self.name, fn(self.points), self.kind, None if self.axis is None else fn(self.axis))


def crop_to_cylinder(mesh: TriMesh, curve: np.ndarray, radius_m: float, num_samples: int = 200_000,
                     seed: int = 0) -> np.ndarray:
    """(K, 3) area-uniform samples of ``mesh`` within ``radius_m`` of the closed polyline ``curve``:
    the part of the target inside a boundary cylinder (tube), as the paper's fitting target.
    ``num_samples`` are drawn on the whole mesh (200k on a ~1.5 m^2 garment: ~4 points/cm^2)."""
    s = sample_surface(mesh.vertices, mesh.faces, num_samples, seed)
    dense = resample_polyline(curve, radius_m / 10.0)
    d, _ = cKDTree(dense).query(s.points, k=1)
    return s.points[d < radius_m]


def _closed_tangents(p: np.ndarray) -> np.ndarray:
    t = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-15)


def estimate_band_axis(points: np.ndarray, num_bins: int = 64) -> np.ndarray:
    """(B, 3) closed polyline through a band's middle: the band's points binned by angle about
    their centroid in their best-fit plane, one centroid per non-empty bin (openings of garments
    are star-shaped about their centre, so the bins are ordered along the loop)."""
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    ang = np.arctan2((p - c) @ vt[1], (p - c) @ vt[0])
    bins = np.minimum(((ang + np.pi) / (2 * np.pi) * num_bins).astype(np.int64), num_bins - 1)
    sums = np.zeros((num_bins, 3))
    np.add.at(sums, bins, p)
    counts = np.bincount(bins, minlength=num_bins)
    return sums[counts > 0] / counts[counts > 0, None]


def _line_fit_2d(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = q.mean(0)
    _, _, vt = np.linalg.svd(q - m, full_matrices=False)
    return m, vt[0]


def _section_rim_2d(q: np.ndarray) -> tuple[np.ndarray, bool]:
    """Boundary point of one cross-section (2D points around the cylinder's centre, the origin).

    The section of a closed target is an L: the garment sheet and the cap meeting at the boundary.
    Ends e1, e2 = the two extreme points; knee = the point farthest from the chord e1-e2. With a
    crease, each leg (points beyond a third of the way from the knee, skipping the marching-cubes
    rounding of the corner) gets a least-squares line and the rim is their intersection (the sharp
    corner, not the rounded one). Without a crease (knee within ``RIM_FLAT_RATIO`` of the chord, or
    legs nearly parallel) the rim is the centre projected on the band's line, clamped to the points.
    Returns (point, has_crease)."""
    m = q.mean(0)
    e1 = q[np.argmax(((q - m) ** 2).sum(1))]
    e2 = q[np.argmax(((q - e1) ** 2).sum(1))]
    chord = np.linalg.norm(e2 - e1)
    d = (e2 - e1) / max(chord, 1e-15)
    nrm = np.array([-d[1], d[0]])
    h = (q - e1) @ nrm
    k = int(np.argmax(np.abs(h)))
    knee = q[k]

    def flat() -> tuple[np.ndarray, bool]:
        c, u = _line_fit_2d(q)
        t = (q - c) @ u
        return c + u * np.clip((-c) @ u, t.min(), t.max()), False

    if chord <= 0 or abs(h[k]) < RIM_FLAT_RATIO * chord:
        return flat()
    s = (q - e1) @ d
    legs = []
    for sel, end in ((s < s[k], e1), (s > s[k], e2)):
        far = np.linalg.norm(q - knee, axis=1) > np.linalg.norm(end - knee) / 3.0
        pts = q[sel & far]
        if len(pts) < 3:
            return knee, True
        legs.append(_line_fit_2d(pts))
    (c1, u1), (c2, u2) = legs
    cross = u1[0] * u2[1] - u1[1] * u2[0]
    if abs(cross) < np.sin(np.deg2rad(RIM_MIN_CREASE_DEG)):
        return flat()
    # c1 + a u1 = c2 + b u2
    a = ((c2 - c1)[0] * u2[1] - (c2 - c1)[1] * u2[0]) / cross
    x = c1 + a * u1
    if np.linalg.norm(x - knee) > 0.5 * chord:
        return knee, True
    return x, True


def rim_curve_from_band(points: np.ndarray, axis: np.ndarray | None = None,
                        min_points_per_section: int = 8) -> tuple[np.ndarray, float]:
    """The boundary curve inside a band target (module docstring).

    Args:
        points: (K, 3) target-surface points inside a boundary cylinder (any frame and units).
        axis: (A, 3) the cylinder's centre line, ordered and closed; estimated if ``None``
            (:func:`estimate_band_axis`).
    Returns:
        ((S, 3) rim points ordered along the loop, fraction of sections with a crease). Sections are
        planes normal to the axis every r/2 (r = the band's radius about the axis, 95th percentile),
        each taking the band points within r/2 of its plane and 2r of its centre.
    """
    p = np.asarray(points, dtype=np.float64)
    ax = estimate_band_axis(p) if axis is None else np.asarray(axis, dtype=np.float64)
    length = float(np.linalg.norm(np.roll(ax, -1, axis=0) - ax, axis=1).sum())
    dense = resample_polyline(ax, length / 2000.0)
    r = float(np.percentile(cKDTree(dense).query(p, k=1)[0], 95))
    num_sections = max(int(np.ceil(length / (0.5 * r))), 8)
    centres = resample_polyline(ax, length / num_sections)
    tangents = _closed_tangents(centres)
    tree = cKDTree(p)
    out, creased = [], []
    for a, t, near in zip(centres, tangents, tree.query_ball_point(centres, 2.0 * r)):
        q3 = p[near] - a
        q3 = q3[np.abs(q3 @ t) < 0.5 * r]
        if len(q3) < min_points_per_section:
            continue
        u = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(t, u)
        x, has = _section_rim_2d(np.stack([q3 @ u, q3 @ w], axis=1))
        out.append(a + x[0] * u + x[1] * w)
        creased.append(has)
    if len(out) < 3:
        raise ValueError(f"band target too sparse: {len(out)} usable cross-sections of {num_sections}")
    return np.asarray(out), float(np.mean(creased))


@dataclass(frozen=True)
class StripFit:
    """Fitted strip of one boundary: ``vertex_indices`` (S,) into the template, ``positions`` (S, 3)
    in the frame the fit was run in, and the final Chamfer term (same frame, squared units).
    ``rim_curve`` (R, 3): for band targets fitted in ``"rim"`` mode, the boundary curve extracted
    from the band (same frame), ``crease_fraction`` the fraction of its sections with a crease."""

    name: str
    vertex_indices: np.ndarray
    positions: np.ndarray
    final_chamfer: float
    rim_curve: np.ndarray | None = None
    crease_fraction: float | None = None


def _closed_arclength(p: np.ndarray) -> tuple[np.ndarray, float]:
    """(n,) normalised arc length in [0, 1) of each vertex of the closed polyline ``p`` and its length."""
    seg = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    total = float(seg.sum())
    return np.r_[0.0, np.cumsum(seg)[:-1]] / max(total, 1e-300), total


def _curve_at(curve: np.ndarray, t_curve: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points of the closed polyline ``curve`` (vertex arc lengths ``t_curve``) at arc lengths ``t``
    (any shape, taken mod 1); linear along its edges."""
    tc = np.r_[t_curve, 1.0]
    cc = np.vstack([curve, curve[:1]])
    tt = np.mod(t, 1.0).ravel()
    return np.stack([np.interp(tt, tc, cc[:, i]) for i in range(3)], axis=-1).reshape(*np.shape(t), 3)


def slide_loop_onto_curve(loop_points: np.ndarray, curve: np.ndarray, num_offsets: int = 256,
                          smoothing_passes: int = 4) -> np.ndarray:
    """(n, 3) points of the closed target polyline ``curve`` (m, 3), one per template loop vertex
    (``loop_points`` (n, 3), ordered along the loop): vertex i goes to the curve point at the same
    normalised arc length, ``curve(o + d t_i)``, with the direction d = +-1 and cyclic offset o of
    least summed squared distance (a grid of ``num_offsets``, then a 32x finer one around the best).
    Spacing follows the loop's own, scaled to the curve's length: a loop longer than its target
    (an opening larger than the garment's) is shrunk evenly along it instead of folding over itself.
    The curve's arc length is taken after ``smoothing_passes`` of (1, 2, 1) / 4 averaging along it, so
    noise does not distort it; the returned points lie on ``curve`` itself."""
    p = np.asarray(loop_points, dtype=np.float64)
    q = np.asarray(curve, dtype=np.float64)
    t_p, _ = _closed_arclength(p)
    # the curve's arc length is measured on a smoothed copy: a noisy curve (a rim extracted from a
    # band) zig-zags, which would inflate its length unevenly; the points stay on the curve itself
    q_smooth = q
    for _ in range(smoothing_passes):
        q_smooth = 0.25 * (np.roll(q_smooth, 1, axis=0) + 2.0 * q_smooth + np.roll(q_smooth, -1, axis=0))
    t_q, _ = _closed_arclength(q_smooth)
    best = (np.inf, 0.0, 1.0)
    for d in (1.0, -1.0):
        o = np.arange(num_offsets) / num_offsets
        cost = ((_curve_at(q, t_q, o[:, None] + d * t_p[None]) - p[None]) ** 2).sum(axis=(1, 2))
        k = int(np.argmin(cost))
        fine = o[k] + np.linspace(-1.0, 1.0, 65) / num_offsets
        cost_f = ((_curve_at(q, t_q, fine[:, None] + d * t_p[None]) - p[None]) ** 2).sum(axis=(1, 2))
        j = int(np.argmin(cost_f))
        if cost_f[j] < best[0]:
            best = (float(cost_f[j]), float(fine[j]), d)
    _, o, d = best
    return _curve_at(q, t_q, o + d * t_p)


def _harmonic_extension(num_vertices: int, faces: np.ndarray, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(V, 3) field equal to ``values`` on ``fixed`` and harmonic (uniform weights) elsewhere, with
    free (Neumann) outer boundaries: each ring moves like the loop next to it."""
    adj = vertex_adjacency(faces, num_vertices).astype(np.float64)
    lap = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
    out = np.zeros((num_vertices, 3))
    out[fixed] = values
    free = np.setdiff1d(np.arange(num_vertices), fixed)
    if len(free):
        a = lap[free][:, free].tocsc()
        b = -lap[free][:, fixed] @ values
        # a tiny diagonal keeps the system regular should a vertex have no path to the loop (a k-ring
        # strip has none such)
        a = a + sp.identity(len(free), format="csc") * 1e-12
        out[free] = spla.splu(a).solve(b)
    return out


def is_ordered_loop(points: np.ndarray, num_neighbours: int = 8, min_fraction: float = 0.9) -> bool:
    """Points look ordered along a closed loop: for at least ``min_fraction`` of them the next point is
    one of their ``num_neighbours`` nearest (a polyline's successor is a near neighbour even where its
    spacing varies, e.g. a coat opening's 1-6 cm edges; in a shuffled set it rarely is)."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n < 4:
        return n == 3
    _, nn = cKDTree(p).query(p, k=min(num_neighbours + 1, n))
    return bool((nn == np.roll(np.arange(n), -1)[:, None]).any(axis=1).mean() >= min_fraction)


def _strip_submesh(faces: np.ndarray, strip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    inside = np.zeros(int(max(faces.max(), strip.max())) + 1, dtype=bool)
    inside[strip] = True
    sub = faces[inside[faces].all(axis=1)]
    local = -np.ones(len(inside), dtype=np.int64)
    local[strip] = np.arange(len(strip))
    return local, local[sub]


def fit_strip(vertices: np.ndarray, faces: np.ndarray, boundary: BoundaryLoop, target: BoundaryTarget,
              config: BoundaryFitConfig = BoundaryFitConfig()) -> StripFit:
    """Minimise L_boundary over the positions of ``boundary.strip_indices`` (all other vertices are
    not part of the strip mesh). ``vertices`` and ``target.points`` share one frame."""
    rim, crease = None, None
    if target.kind == "band" and config.band_mode == "rim":
        rim, crease = rim_curve_from_band(target.points, target.axis)
        target = BoundaryTarget(target.name, rim, "curve")
    strip = np.unique(np.concatenate([boundary.strip_indices, boundary.vertex_indices]))
    local, sub_faces = _strip_submesh(np.asarray(faces), strip)
    loop = local[boundary.vertex_indices]
    x0 = np.asarray(vertices, dtype=np.float64)[strip]
    if config.slide_init and target.kind == "curve" and is_ordered_loop(target.points):
        # opening-size mismatch (issue 9): start from the loop laid along the target curve by arc
        # length, the rings following harmonically, and regularise relative to that shape, so a
        # smaller target opening shrinks the strip evenly instead of crumpling it into a frill
        slid = slide_loop_onto_curve(x0[loop], target.points)
        x0 = x0 + _harmonic_extension(len(strip), sub_faces, loop, slid - x0[loop])
    reg = MeshRegularizer(x0, sub_faces)
    rows = None
    if config.row_smooth_weight > 0:
        depth = ring_depths(sub_faces, len(strip), loop, len(strip))
        rows = RowSmoothness(x0, row_edges(unique_edges(sub_faces), depth))
    y = torch.as_tensor(target.points)
    y_tree = cKDTree(target.points)
    x = torch.nn.Parameter(torch.as_tensor(x0.copy()))
    if target.kind == "curve":
        k = config.samples_per_edge
        t = torch.arange(k, dtype=torch.float64)[None, :, None] / k
        a, b = torch.as_tensor(loop), torch.as_tensor(np.roll(loop, -1))

        def samples(xx: torch.Tensor) -> torch.Tensor:
            return ((1 - t) * xx[a][:, None] + t * xx[b][:, None]).reshape(-1, 3)
    else:
        ss = sample_surface(x0, sub_faces, config.num_surface_samples, config.seed)
        fi = torch.as_tensor(sub_faces[ss.face_indices])
        bary = torch.as_tensor(ss.barycentric)

        def samples(xx: torch.Tensor) -> torch.Tensor:
            return (bary[:, :, None] * xx[fi]).sum(1)

    opt = torch.optim.Adam([x], lr=config.learning_rate)
    c = torch.tensor(0.0)
    for _ in range(config.num_iterations):
        opt.zero_grad()
        c1, c2 = chamfer_loss(samples(x), y, y_tree)
        c = c1 + c2
        loss = (config.chamfer_weight * c / reg.scale ** 2 + config.laplacian_weight * reg.laplacian(x)
                + config.edge_weight * reg.edge(x) + config.normal_weight * reg.normal(x))
        if rows is not None:
            loss = loss + config.row_smooth_weight * rows(x)
        loss.backward()
        opt.step()
    log.debug("strip %s: chamfer %.3g after %d steps", boundary.name, float(c.detach()), config.num_iterations)
    return StripFit(boundary.name, strip, x.detach().numpy().copy(), float(c.detach()), rim, crease)
