"""Typed configuration of garment registration (paper §4.4): boundary strip fitting and
non-rigid ICP, with one schedule per garment category.

Weights are for positions in the *normalised registration frame* (template centred, bounding-box
diagonal 1; applied and undone inside :func:`garverse.register.register_garment`), so they do not
depend on the garment's size. The output is always in the input frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, get_args

from garverse.core.categories import Category, RegistrationSchedule, category_spec


@dataclass(frozen=True)
class BoundaryFitConfig:
    """L_boundary = w_c L_c + w_lap L_lap + w_edge L_edge + w_normal L_normal (paper Eq. L_boundary)."""

    chamfer_weight: float = 1.0
    """w_c on the symmetric squared Chamfer between strip samples and target boundary points."""
    laplacian_weight: float = 0.1
    """w_lap on the change of uniform-Laplacian coordinates of the strip (relative to the start)."""
    edge_weight: float = 0.05
    """w_edge on squared edge-length change, in units of the mean edge length."""
    normal_weight: float = 0.01
    """w_normal on 1 - cos between neighbouring face normals of the strip."""
    num_iterations: int = 300
    """Adam steps (the authors' code uses 2,000 SGD steps)."""
    learning_rate: float = 0.003
    """Adam step size in normalised units (x diagonal = metres)."""
    samples_per_edge: int = 3
    """Chamfer samples per loop edge for curve targets (includes the edge's first vertex)."""
    num_surface_samples: int = 2000
    """Chamfer samples on the strip for band targets in ``"surface"`` mode."""
    band_mode: Literal["rim", "surface"] = "rim"
    """Band targets: ``"rim"`` extracts the boundary curve (the crease where the garment meets the
    cap of the closed target, :func:`garverse.register.boundary.rim_curve_from_band`) and fits the
    loop to it; ``"surface"`` fits the strip surface to the whole band (pulled into the cap)."""
    slide_init: bool = True
    """Curve targets (and rims): before the Adam steps, lay the loop along the target curve at equal
    normalised arc length (best cyclic offset and direction,
    :func:`garverse.register.boundary.slide_loop_onto_curve`), the rings following by harmonic
    extension, and make the Laplacian / edge / normal terms relative to that shape. A target opening
    smaller than the template's is then reached by an even shrink instead of a frill (issue 9)."""
    row_smooth_weight: float = 1.0
    """Weight of the strip-row smoothness term (:class:`garverse.geometry.losses.RowSmoothness`: the
    Laplacian along the loop and each ring, relative to the start shape), against frills."""
    seed: int = 0


@dataclass(frozen=True)
class NicpStage:
    """One stiffness level of Amberg et al. 2007 (their Alg. 1): iterate correspondences and a
    sparse linear solve until the vertices move less than ``tolerance`` or ``max_iterations``.

    Terms (normalised frame; see docs/registration.md):
    stiffness^2 ||(M x G) X||^2 + ||W (D X - U)||^2 + landmark_weight^2 ||D_L X - U_L||^2
    + edge_weight^2 ||B D X - T_e||^2 (edge vectors with rest lengths, linearised about the current
    directions).
    """

    stiffness: float
    landmark_weight: float
    edge_weight: float = 0.5
    max_iterations: int = 6
    tolerance: float = 1e-4


@dataclass(frozen=True)
class NicpConfig:
    """Non-rigid ICP: a stiffness schedule, correspondence filters and a short nonlinear polish with
    the full L_nicp (data, landmark, Laplacian, edge and normal-consistency terms; paper Eqs.
    L_nicp, L_reg; the authors' code drops the normal term, we keep it)."""

    stages: tuple[NicpStage, ...] = (
        NicpStage(stiffness=50.0, landmark_weight=10.0),
        NicpStage(stiffness=20.0, landmark_weight=5.0),
        NicpStage(stiffness=8.0, landmark_weight=3.0),
        NicpStage(stiffness=3.0, landmark_weight=2.0),
        NicpStage(stiffness=1.0, landmark_weight=2.0),
    )
    gamma: float = 1.0
    """Weight of the translation part in the stiffness term (Amberg's G = diag(1, 1, 1, gamma))."""
    max_distance: float = 0.1
    """Correspondences farther than this (normalised units) are ignored (the vertex stays put)."""
    max_normal_angle_deg: float = 60.0
    """Correspondences whose target normal differs more than this are ignored (caps, far side)."""
    polish_iterations: int = 40
    """Adam steps of the nonlinear L_nicp polish after the linear stages (0 = off)."""
    polish_learning_rate: float = 0.0005
    polish_landmark_weight: float = 10.0
    polish_laplacian_weight: float = 0.5
    polish_edge_weight: float = 0.5
    polish_normal_weight: float = 0.002
    polish_orientation_weight: float = 0.0
    """Orientation term of the polish (:func:`garverse.geometry.losses.orientation_penalty`): faces
    turning more than arccos(``polish_orientation_margin``) away from their normal on the NICP's
    start (the aligned coarse garment) are pushed back (issue 9: flipped faces). Off (0) by default:
    at 1.0 it halved the faces flipped against the start on a raised-arm top (1.97 -> 1.03 %) but not
    those flipped against the ground truth (2.12 -> 2.01 %), and cost p99 distance (2.7 -> 3.2 mm) and
    a shorts hem strip (3.0 -> 5.8 mm p90): the flips left are where the drape turns cloth away from
    the coarse start, which the term resists (docs/registration.md, "Hard cases")."""
    polish_orientation_margin: float = 0.0
    """cos of the turn (from the start's face normal) beyond which the orientation term acts."""
    polish_coverage_weight: float = 1.0
    """Target-to-template data term of the polish (the other direction of L_d): each target vertex
    pulls its nearest template vertex outside the boundary strips (same distance and normal filters as
    the data term) along the target normal, ``mean ((x_j - t) . n_t)^2 / s^2``, so the registration
    reaches into concave parts the one-way term bridges over (issue 9: holes at the armpits, crotch).
    Point-to-plane: a point-to-point pull bunched a shorts hem into ridges (6 % flipped faces).
    0 = off."""
    coverage_cap_distance: float = 0.01
    """Target vertices this close (normalised units) to the fan cap of a boundary curve are not used by
    the coverage term: a closed target's caps span the openings (an open coat front's cap spans the
    whole front) and would pull the garment across them."""
    polish_arap_weight: float = 0.0
    """As-rigid-as-possible term of the polish (:meth:`garverse.geometry.losses.MeshRegularizer.arap`),
    relative to the linear stages' result, against tears (issue 9). Off (0) by default: at 1.0 it left
    the flipped faces of a long-sleeve top as they were (1.31 -> 1.29 %) at a Chamfer cost (0.84 ->
    0.89 mm); the tears come from the linear stages, which the polish only refines."""


@dataclass(frozen=True)
class RegistrationConfig:
    """Boundary fitting then NICP; one per schedule in :data:`REGISTRATION_SCHEDULES`."""

    boundary: BoundaryFitConfig = field(default_factory=BoundaryFitConfig)
    nicp: NicpConfig = field(default_factory=NicpConfig)
    max_scale_ratio: float = 3.0
    """Template and target bounding-box diagonals may differ by at most this factor (both metres)."""
    prealign: Literal["similarity", "rigid", "none"] = "similarity"
    """Before NICP, move the whole template by the least-squares similarity (or rigid motion) that
    maps its boundary-strip vertices onto their fitted positions (the authors' code does this), then
    refit the strips from there. Skipped when the landmarks are collinear or fewer than 3."""
    prealign_scale_tolerance: float = 1.25
    """Scale guard of the similarity (issue 9): its scale is clamped to [rho / t, rho t], rho = the
    ratio of the target boundary curves' total length to the template loops' (rotation and translation
    re-solved at the clamped scale). A style far from the template (shorts from the full-length
    trousers template) otherwise shrinks the whole template (0.29x), because the moved hems, not the
    garment's size, set the landmarks' spread. 0 = off."""
    strip_landmarks: Literal["strip", "loop"] = "loop"
    """Which fitted strip vertices the NICP holds to their fitted positions (its landmark term L_b,
    without a data term). ``"strip"``: the loop and its rings (the authors' code). ``"loop"``: the
    loop only; the rings are ordinary vertices with the data term. The strip fit sees only the
    boundary curve, so its rings are a guess of where the surface next to the boundary lies: a
    T-shirt template's rings moved to a long sleeve's cuff stood 5-14 mm off the target when held,
    and kept a short sleeve's or a collar band's shape (issue 9: cuffs, necklines standing up)."""


_BASE = RegistrationConfig()

_STIFF_START = NicpStage(stiffness=80.0, landmark_weight=10.0)
_STIFF_END = NicpStage(stiffness=2.0, landmark_weight=2.0)

#: The schedules a category spec names (the supplement: "different weight schedulers for various
#: clothing"). Long, loose garments (dress, coat) start stiffer so the far hem does not fold in
#: before the landmarks pull it; pants keep a stiffer last stage so the two legs do not swap
#: correspondences.
REGISTRATION_SCHEDULES: dict[str, RegistrationConfig] = {
    "base": _BASE,
    "stiff_start": dataclasses.replace(_BASE, nicp=dataclasses.replace(
        _BASE.nicp, stages=(_STIFF_START,) + _BASE.nicp.stages)),
    "stiff_end": dataclasses.replace(_BASE, nicp=dataclasses.replace(
        _BASE.nicp, stages=_BASE.nicp.stages[:-1] + (_STIFF_END,))),
}
assert set(REGISTRATION_SCHEDULES) == set(get_args(RegistrationSchedule))


def registration_config(category: Category | str) -> RegistrationConfig:
    """The registration config of ``category`` (the schedule its spec names)."""
    return REGISTRATION_SCHEDULES[category_spec(category).registration]


def legacy_registration_config(config: RegistrationConfig) -> RegistrationConfig:
    """``config`` with every issue-9 guard off: the registration as it was before them (same code path,
    same results), for before/after figures (benchmarks/bench_register_hard.py) and tests."""
    return dataclasses.replace(
        config, prealign_scale_tolerance=0.0, strip_landmarks="strip",
        boundary=dataclasses.replace(config.boundary, slide_init=False, row_smooth_weight=0.0),
        nicp=dataclasses.replace(config.nicp, polish_orientation_weight=0.0, polish_coverage_weight=0.0,
                                 polish_arap_weight=0.0))
