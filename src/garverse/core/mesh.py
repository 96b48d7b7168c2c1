"""Triangle mesh container. Geometry lives in ``garverse.geometry``; methods here are thin wrappers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TriMesh:
    """An indexed triangle mesh.

    Attributes:
        vertices: (V, 3) float64, metres, in the frame named by the owner (world unless stated).
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from the outside
            (right-hand rule gives the outward normal), see docs/conventions.md.
    """

    vertices: np.ndarray
    faces: np.ndarray
    metadata: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(np.asarray(self.vertices, dtype=np.float64))
        f = np.ascontiguousarray(np.asarray(self.faces, dtype=np.int64))
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("face index out of range")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def with_vertices(self, vertices: np.ndarray) -> "TriMesh":
        """Same topology, new positions (the basis of every fixed-topology operation)."""
        return TriMesh(vertices, self.faces, dict(self.metadata))

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @staticmethod
    def from_trimesh(mesh) -> "TriMesh":
        return TriMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
