"""Face and vertex normals (area-weighted), numpy."""

from __future__ import annotations

import numpy as np


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """(F, 3) normals by the right-hand rule; unnormalised length = 2 x triangle area."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if normalize:
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals, area-weighted average of incident face normals."""
    fn = face_normals(vertices, faces, normalize=False)
    f = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    # one bincount per coordinate over the corners in (corner, face) order: the sums np.add.at
    # made corner by corner, in the same order (so the same floats), several times faster
    idx = f.T.ravel()
    vn = np.stack([np.bincount(idx, np.tile(fn[:, c], 3), minlength=n) for c in range(3)], axis=1) if n else \
        np.zeros((0, 3))
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(face_normals(vertices, faces, normalize=False), axis=1)
