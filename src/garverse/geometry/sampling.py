"""Area-uniform surface samples and arc-length-uniform polyline samples (numpy, seeded).

Samples are stored as (face index, barycentric coordinates) as well as positions, so a caller can
re-evaluate the same samples on a deformed copy of the mesh (fixed topology) or in torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.geometry.normals import face_areas, face_normals


@dataclass(frozen=True)
class SurfaceSamples:
    """Points on a triangle mesh.

    Attributes:
        points: (N, 3) float64, the mesh's frame and units.
        face_indices: (N,) int64 face each point lies on.
        barycentric: (N, 3) float64 weights of the face's three vertices (rows sum to 1).
        normals: (N, 3) float64 unit face normals at the points (right-hand rule, outward).
    """

    points: np.ndarray
    face_indices: np.ndarray
    barycentric: np.ndarray
    normals: np.ndarray


def sample_surface(vertices: np.ndarray, faces: np.ndarray, num_samples: int,
                   seed: int | np.random.Generator = 0) -> SurfaceSamples:
    """Draw ``num_samples`` points uniformly by area (faces with probability area / total area,
    then uniform in the triangle via the square-root barycentric map, Osada et al. 2002)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        raise ValueError("cannot sample a mesh with no faces")
    areas = face_areas(v, f)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("cannot sample a mesh with zero total area")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    face_idx = rng.choice(len(f), size=num_samples, p=areas / total)
    r1 = np.sqrt(rng.random(num_samples))
    r2 = rng.random(num_samples)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    tri = v[f[face_idx]]
    points = np.einsum("nk,nkd->nd", bary, tri)
    normals = face_normals(v, f)[face_idx]
    return SurfaceSamples(points, face_idx.astype(np.int64), bary, normals)


def resample_polyline(points: np.ndarray, spacing: float, closed: bool = True) -> np.ndarray:
    """(M, 3) points every ``spacing`` (arc length) along a polyline, vertices included.

    Used to turn a boundary loop into a dense curve whose vertex distances approximate
    point-to-curve distances (error <= spacing^2 / (8 d) at distance d).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    q = np.vstack([p, p[:1]]) if closed else p
    out = []
    for a, b in zip(q[:-1], q[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
        t = np.arange(n)[:, None] / n
        out.append(a + t * (b - a))
    if not closed:
        out.append(q[-1:])
    return np.vstack(out)
