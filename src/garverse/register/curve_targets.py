"""Registration with a curve target per boundary, in plain arrays: the entry the fine level of
``garverse reconstruct`` uses (``recon.fine.Registrar``; that stage may not import this one, so the
CLI hands it :func:`register_to_curves`)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Mapping, Sequence, get_args

import numpy as np

from garverse.core.categories import Category
from garverse.core.garment import BoundaryLoop
from garverse.core.mesh import TriMesh
from garverse.register.boundary import BoundaryTarget
from garverse.register.config import RegistrationConfig, registration_config
from garverse.register.pipeline import RegistrationResult, register_garment

#: How much of a category's schedule runs: ``"full"`` all of it; ``"quick"`` a third of the strip
#: fit's Adam steps, at most 3 linear iterations per stiffness stage and a quarter of the polish
#: (tests and previews: a few times faster, looser); ``"refine"`` for a start that is already in
#: place, as the fine level's posed coarse garment M_P on its own implicit surface M_I: no
#: pre-alignment (its similarity and second strip fit are there to bring a template into place),
#: a quarter of the strip fit's steps, only the schedule's stiffness stages at or below
#: :data:`REFINE_MAX_STIFFNESS` (the stiff first stages keep a far template from folding before the
#: landmarks pull it, which a start a few cm from its target does not need), at most
#: :data:`REFINE_MAX_LINEAR_ITERATIONS` linear iterations each, and half the polish.
#: (Session 16, ``bench_fine.py --limit 3``: halving the strip steps and the polish, or a quarter of
#: the steps and a quarter of the polish, or 3 linear iterations, each changed the median fine
#: Chamfer by at most 0.16 mm and NC by at most 0.004 in every category, and cut 1-2 s a garment.)
RegistrationPreset = Literal["full", "quick", "refine"]
#: The stiffest NICP stage the ``"refine"`` preset keeps.
REFINE_MAX_STIFFNESS = 8.0
#: The ``"refine"`` preset's cap on each stage's linear iterations.
REFINE_MAX_LINEAR_ITERATIONS = 3


def registration_preset(category: Category | str, preset: RegistrationPreset = "full") -> RegistrationConfig:
    """``registration_config(category)`` as it is (``"full"``), shortened (``"quick"``) or for a start in place (``"refine"``)."""
    base = registration_config(category)
    if preset == "full":
        return base
    if preset not in get_args(RegistrationPreset):
        raise ValueError(f"unknown registration preset {preset!r} (expected one of {get_args(RegistrationPreset)})")
    b, n = base.boundary, base.nicp
    if preset == "refine":
        kept = tuple(dataclasses.replace(s, max_iterations=min(s.max_iterations, REFINE_MAX_LINEAR_ITERATIONS))
                     for s in n.stages if s.stiffness <= REFINE_MAX_STIFFNESS) or n.stages[-1:]
        return dataclasses.replace(base, prealign="none",
                                   boundary=dataclasses.replace(b, num_iterations=max(1, b.num_iterations // 4)),
                                   nicp=dataclasses.replace(n, stages=kept, polish_iterations=n.polish_iterations // 2))
    stages = tuple(dataclasses.replace(s, max_iterations=min(s.max_iterations, 3)) for s in n.stages)
    return dataclasses.replace(base, boundary=dataclasses.replace(b, num_iterations=max(1, b.num_iterations // 3)),
                               nicp=dataclasses.replace(n, stages=stages, polish_iterations=n.polish_iterations // 4))


def register_to_curves(coarse: TriMesh, boundaries: Sequence[BoundaryLoop], target: TriMesh,
                       curves: Mapping[str, np.ndarray], category: str,
                       preset: RegistrationPreset = "full") -> RegistrationResult:
    """``register_garment`` of a coarse garment (template topology, its ``boundaries``) onto
    ``target`` (same frame, metres) with one ``"curve"`` target per boundary (``curves``: name ->
    (K, 3) points), under :func:`registration_preset` ``(category, preset)``. Raises
    ``RegistrationInputError`` (a ``ValueError``) as ``register_garment`` does."""
    targets = {n: BoundaryTarget(n, np.asarray(c, dtype=np.float64), "curve") for n, c in curves.items()}
    return register_garment(coarse, target, targets, registration_preset(category, preset), boundaries)


__all__ = ["REFINE_MAX_LINEAR_ITERATIONS", "REFINE_MAX_STIFFNESS", "RegistrationPreset", "register_to_curves", "registration_preset"]
