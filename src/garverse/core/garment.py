"""Typed garment data: templates with named boundary loops, and garment instances."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from garverse.core.categories import Category
from garverse.core.mesh import TriMesh


@dataclass(frozen=True)
class BoundaryLoop:
    """An open boundary of a garment (neckline, cuff, hem, waist, leg opening, arm opening).

    Attributes:
        name: e.g. ``"hem"``, ``"left_cuff"``.
        vertex_indices: (K,) int64, ordered along the loop; consecutive entries (and last->first)
            are joined by boundary edges. Direction: counter-clockwise seen from outside the
            garment along the outward opening direction (docs/conventions.md), i.e. the loop
            follows the orientation the faces induce on their boundary.
        strip_indices: (S,) int64 vertices within ``strip_rings`` edge rings of the loop: the
            boundary strip that boundary fitting deforms (paper §4.4, L_boundary).
    """

    name: str
    vertex_indices: np.ndarray
    strip_indices: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertex_indices", np.asarray(self.vertex_indices, dtype=np.int64))
        object.__setattr__(self, "strip_indices", np.asarray(self.strip_indices, dtype=np.int64))


@dataclass(frozen=True)
class GarmentTemplate:
    """One category's fixed topology, in the rest pose on the mean anny body (world frame).

    Every garment of the category (style, detail, deformation databases, fine samples, PCA
    model, reconstructions) has exactly ``mesh.faces`` and differs only in vertex positions.

    Attributes:
        category: the garment category.
        mesh: the template mesh (default style), metres.
        boundaries: the named, ordered boundary loops, in the category's canonical order.
        landmarks: name -> vertex index (e.g. ``"hem_front"``), for registration.
        grid: name -> (R, C) int64 vertex-index grids of the quad panels the garment program
            builds (rows along the garment, columns around it); used by the style space.
        held: (K,) int64 vertices where the garment rests on the body, which simulations hold:
            the waistband of skirts and trousers, the neckline seam of tops, coats and dresses.
    """

    category: Category
    mesh: TriMesh
    boundaries: tuple[BoundaryLoop, ...]
    landmarks: dict[str, int] = field(default_factory=dict)
    grid: dict[str, np.ndarray] = field(default_factory=dict)
    held: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def boundary_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.boundaries)

    def boundary(self, name: str) -> BoundaryLoop:
        for b in self.boundaries:
            if b.name == name:
                return b
        raise KeyError(f"{self.category} template has no boundary {name!r}; has {self.boundary_names}")
