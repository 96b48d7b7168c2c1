"""Hole capping: close every open boundary loop of a mesh with a fan around its centroid.

The paper closes holes before computing occupancy (§3, fine garments; §5, IoU). A fan keeps the
orientation consistent: each boundary half-edge a -> b is met by a cap face b -> a -> c, so the
closed mesh has a well-defined inside and the generalised winding number is ~1 inside, ~0 outside.

Artist garments often have *pinched* boundary vertices (two holes, or one hole and itself, touching
at one vertex). :func:`garverse.geometry.topology.boundary_loops` (``pinched="split"``) follows each
hole through such a vertex and cuts loops that touch themselves, so each hole gets its own fan and
the result stays edge-manifold.
"""

from __future__ import annotations

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.geometry.topology import boundary_loops


def cap_holes(mesh: TriMesh) -> TriMesh:
    """A new mesh with one centroid vertex and a triangle fan per boundary loop (input unchanged;
    the original vertices keep their indices, cap vertices are appended, cap faces follow the
    original faces). Every edge of the result has exactly two faces, wound against each other.

    Raises:
        ValueError: the mesh cannot be closed consistently: a half-edge occurs twice (an edge of more
            than two faces, a flipped face, or a non-orientable surface such as a Möbius strip).
    """
    loops = boundary_loops(mesh.faces, pinched="split", vertices=mesh.vertices)
    if not loops:
        return mesh
    num = mesh.num_vertices
    centres = np.stack([mesh.vertices[loop].mean(axis=0) for loop in loops])
    caps = [np.stack([np.roll(loop, -1), loop, np.full_like(loop, num + i)], axis=1)
            for i, loop in enumerate(loops)]
    return TriMesh(np.vstack([mesh.vertices, centres]), np.vstack([mesh.faces, *caps]))
