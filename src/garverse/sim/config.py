"""Configuration of the cloth simulator: material, solver settings and presets.

Every field has a default that runs on a 2-core CPU. Presets derive from :data:`BASE` with
``dataclasses.replace`` so that a change of default reaches every preset. The Style3D figures
(density 0.2 kg/m², contact radius 4 mm, contact stiffness 1e4) are the
settings measured to work on a skirt around the anny body (docs/simulation.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

SolverName = Literal["style3d", "vbd"]


@dataclass(frozen=True)
class ClothMaterial:
    """Physical cloth parameters (SI units).

    For ``style3d`` the stretch triple is the anisotropic (weft, warp, shear) membrane stiffness of
    the projective-dynamics solver and the bend triple its anisotropic bending stiffness. For
    ``vbd`` the solver is isotropic: it uses ``stretch_stiffness[0]`` as tri_ke/tri_ka and
    ``vbd_bend_stiffness`` as edge_ke (VBD's bending energy is scaled differently).
    """

    density_kg_m2: float = 0.2
    """Mass per unit rest area [kg/m²] (light cotton ≈ 0.1-0.2, denim ≈ 0.4)."""
    stretch_stiffness: tuple[float, float, float] = (100.0, 100.0, 10.0)
    """Membrane stiffness (weft, warp, shear) [N/m]. 300 stretches less (~2 %) but, at the few
    solver iterations we can afford, a flared skirt then stays a stiff cone for seconds;
    100 hangs within ~0.5 s at ~4 % peak edge strain (docs/simulation.md)."""
    bend_stiffness: tuple[float, float, float] = (2.0e-5, 1.0e-5, 5.0e-6)
    """Style3D bending stiffness (weft, warp, bias) [N·m]."""
    vbd_bend_stiffness: float = 1.0e-2
    """VBD edge_ke (dihedral-angle bending) [N·m/rad]."""
    damping_per_s: float = 2.0
    """Velocity damping rate [1/s]: every substep v *= exp(-damping·dt). Air drag in effect; helps settling."""
    friction: float = 0.3
    """Coulomb friction coefficient against the body."""
    thickness_m: float = 0.004
    """Cloth thickness [m], used as the particle radius for self-contact in VBD."""


@dataclass(frozen=True)
class Wind:
    """A uniform wind field; the force on each triangle is quadratic drag on the normal relative velocity."""

    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)
    """World direction the air moves towards (normalised internally). Default +Y: hits the front (-Y) of the body."""
    speed_m_s: float = 0.0
    """Mean air speed [m/s]; 0 disables wind."""
    gust: float = 0.0
    """Relative gust amplitude in [0, 1]: speed(t) = speed·(1 + gust·g(t)), g a seeded sum of sines in [-1, 1]."""
    drag_coefficient: float = 1.0
    """Drag coefficient C_d of a cloth panel (flat plate ≈ 1.2)."""
    air_density_kg_m3: float = 1.2


@dataclass(frozen=True)
class SimConfig:
    """One simulation (drape, deform or wrinkle)."""

    solver: SolverName = "style3d"
    material: ClothMaterial = field(default_factory=ClothMaterial)
    fps: float = 60.0
    """Frames per simulated second (a frame is the unit of body keyframe interpolation)."""
    substeps: int = 10
    """Solver steps per frame (the moving body is written and refitted every substep)."""
    iterations: int = 5
    """Non-linear iterations per substep (Style3D) / VBD iterations."""
    linear_iterations: int = 10
    """PCG iterations per non-linear iteration (Style3D only)."""
    contact_radius_m: float = 0.004
    """Cloth-body contact distance [m]: particles are held this far outside the body surface."""
    contact_gap_m: float = 0.01
    """Extra detection distance [m] beyond the radius (contacts found before they are needed)."""
    contact_stiffness: float = 1.0e4
    """Body contact stiffness soft_contact_ke [N/m]."""
    contact_damping: float = 1.0e-2
    """Body contact damping soft_contact_kd."""
    gravity: bool = True
    gravity_m_s2: float = 9.81
    wind: Wind = field(default_factory=Wind)
    self_contact: bool = True
    """Cloth self-collision (always on in Style3D, whose solver has it built in; optional in VBD)."""
    max_frames: int = 60
    """Frames simulated by drape and wrinkle (upper bound when early stopping is on)."""
    transition_frames: int = 60
    """deform: frames over which the body moves from keyframe 0 to keyframe K-1."""
    settle_frames: int = 20
    """deform: frames with the body held at the target pose after the motion."""
    min_frames: int = 10
    """drape/wrinkle: never stop earlier than this."""
    rest_speed_m_s: float = 0.0
    """drape/wrinkle: stop once the largest particle speed falls below this [m/s] (0: never stop early)."""
    initial_noise_m: float = 5.0e-3
    """RMS of a seeded smooth random displacement of the initial positions [m]: a perfectly
    symmetric garment would otherwise stay a perfect cone under Style3D."""
    initial_noise_wavelength_m: float = 0.15
    """Wavelength of that displacement field [m] (about the width of a fold)."""
    push_out_margin_m: float = 0.004
    """Margin of the post-simulation :func:`garverse.geometry.collision.push_out_of_body` step (0 disables)."""
    # Local-detail (wrinkle) knobs, paper §3.1 database L_F.
    wrinkle_num_regions: int = 4
    """wrinkle: number of random compressed regions."""
    wrinkle_region_radius_m: tuple[float, float] = (0.08, 0.2)
    """wrinkle: range of the regions' radii [m]."""
    wrinkle_compression: tuple[float, float] = (0.08, 0.2)
    """wrinkle: range of the relative rest-length shortening inside a region (0.1 = 10 % shorter)."""
    wrinkle_gust_speed_m_s: float = 1.5
    """wrinkle: mean speed of the random gust (random direction in the horizontal plane)."""


#: Defaults (the measured Style3D settings).
BASE = SimConfig()

#: Garment Style database: rest-pose draping, ~1.5 simulated seconds with early stop.
DRAPE_FAST = replace(BASE, max_frames=60, min_frames=40, rest_speed_m_s=0.1, substeps=8, iterations=4)

#: Garment Deformation database: 0.5 s motion + 0.25 s settling.
DEFORM_FAST = replace(BASE, transition_frames=30, settle_frames=15, substeps=8, iterations=4)

#: Local Detail database: 0.75 s with compressed regions and a gust, then settling.
WRINKLE_FAST = replace(BASE, max_frames=45, min_frames=15, rest_speed_m_s=0.0, substeps=8, iterations=4)

#: Tiny settings for tests: few frames, few substeps.
TEST = replace(
    BASE,
    max_frames=20,
    min_frames=5,
    transition_frames=10,
    settle_frames=5,
    substeps=5,
    iterations=3,
    linear_iterations=8,
)

PRESETS: dict[str, SimConfig] = {
    "base": BASE,
    "drape_fast": DRAPE_FAST,
    "deform_fast": DEFORM_FAST,
    "wrinkle_fast": WRINKLE_FAST,
    "test": TEST,
}
