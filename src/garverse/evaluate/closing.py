"""Hole capping: close every open boundary loop of a mesh with a fan around its centroid.

The paper closes holes before computing occupancy (§3, fine garments; §5, IoU). A fan keeps the
orientation consistent: each boundary half-edge a -> b is met by a cap face b -> a -> c, so the
closed mesh has a well-defined inside and the generalised winding number is ~1 inside, ~0 outside.
"""

from __future__ import annotations

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.geometry.topology import boundary_loops


def cap_holes(mesh: TriMesh) -> TriMesh:
    """A new mesh with one centroid vertex and a triangle fan per boundary loop (input unchanged;
    the original vertices keep their indices, cap vertices are appended)."""
    loops = boundary_loops(mesh.faces)
    if not loops:
        return mesh
    verts = [mesh.vertices]
    faces = [mesh.faces]
    n = mesh.num_vertices
    for loop in loops:
        c = n
        verts.append(mesh.vertices[loop].mean(axis=0, keepdims=True))
        n += 1
        a, b = loop, np.roll(loop, -1)
        faces.append(np.stack([b, a, np.full_like(a, c)], axis=1))
    return TriMesh(np.vstack(verts), np.vstack(faces))
