"""Mesh files (PLY/OBJ/GLB via trimesh) with atomic writes and clear errors on bad input."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.io.atomic import atomic_path


class MeshReadError(ValueError):
    """A mesh file is missing, unreadable, empty or holds non-finite coordinates."""


def read_mesh(path: str | os.PathLike) -> TriMesh:
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshReadError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types
        raise MeshReadError(f"cannot read mesh {path}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise MeshReadError(f"mesh {path} is empty (no faces)")
    v = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        raise MeshReadError(f"mesh {path} has NaN or infinite vertex coordinates")
    return TriMesh(v, np.asarray(loaded.faces, dtype=np.int64))


def write_mesh(path: str | os.PathLike, mesh: TriMesh) -> None:
    """Write PLY/OBJ/GLB by extension, atomically, keeping vertex order (no merging)."""
    import trimesh

    path = Path(path)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    with atomic_path(path) as tmp:
        data = tm.export(file_type=path.suffix.lstrip(".").lower())
        tmp.write_bytes(data if isinstance(data, bytes) else data.encode())
