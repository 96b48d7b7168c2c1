"""Registration stage (paper §4.4): boundary strip fitting and non-rigid ICP (docs/registration.md)."""

from garverse.register.align import Similarity, similarity_from_correspondences
from garverse.register.boundary import (BoundaryTarget, StripFit, crop_to_cylinder, estimate_band_axis, fit_strip,
                                        rim_curve_from_band)
from garverse.register.config import (
    REGISTRATION_SCHEDULES,
    BoundaryFitConfig,
    NicpConfig,
    NicpStage,
    RegistrationConfig,
    legacy_registration_config,
    registration_config,
)
from garverse.register.nicp import NicpResult, nicp
from garverse.register.pipeline import (
    RegistrationInputError,
    RegistrationResult,
    boundaries_from_topology,
    check_mesh,
    match_boundary_targets,
    register_garment,
)

__all__ = [
    "REGISTRATION_SCHEDULES", "BoundaryFitConfig", "BoundaryTarget", "NicpConfig", "NicpResult", "NicpStage",
    "RegistrationConfig", "RegistrationInputError", "RegistrationResult", "Similarity", "StripFit",
    "boundaries_from_topology", "check_mesh", "crop_to_cylinder", "estimate_band_axis", "fit_strip",
    "legacy_registration_config", "match_boundary_targets", "nicp", "register_garment", "registration_config", "rim_curve_from_band",
    "similarity_from_correspondences",
]
