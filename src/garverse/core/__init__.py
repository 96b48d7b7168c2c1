"""Typed data only: meshes, cameras, body states, garment templates, samples. No heavy imports."""

from garverse.core.mesh import TriMesh
from garverse.core.camera import PerspectiveCamera
from garverse.core.categories import CATEGORIES, Category, validate_category

__all__ = ["TriMesh", "PerspectiveCamera", "CATEGORIES", "Category", "validate_category"]
