"""Closest points on triangle meshes: a fast open3d (Embree BVH) query and a brute-force oracle.

open3d's RaycastingScene works in float32; positions are returned in float64 and distances are
recomputed in float64 from them, so errors are ~1e-7 of the scene size (sub-micrometre here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.geometry.normals import face_normals


@dataclass(frozen=True)
class ClosestPoints:
    """Result of a closest-point query.

    Attributes:
        points: (N, 3) float64 closest surface points, the mesh's frame.
        face_indices: (N,) int64 face holding each closest point.
        distances: (N,) float64 Euclidean distance from each query to its closest point.
        normals: (N, 3) float64 unit face normals at the closest points.
    """

    points: np.ndarray
    face_indices: np.ndarray
    distances: np.ndarray
    normals: np.ndarray


class MeshProximity:
    """A reusable closest-point structure over one mesh (build once, query many times)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self._face_normals = face_normals(self.vertices, self.faces)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                  o3d.core.Tensor(self.faces.astype(np.uint32)))

    def closest(self, points: np.ndarray) -> ClosestPoints:
        import open3d as o3d

        q = np.asarray(points, dtype=np.float64)
        ans = self._scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)), nthreads=0)
        c = ans["points"].numpy().astype(np.float64)
        fid = ans["primitive_ids"].numpy().astype(np.int64)
        return ClosestPoints(c, fid, np.linalg.norm(q - c, axis=1), self._face_normals[fid])

    def closest_exact(self, points: np.ndarray) -> ClosestPoints:
        """:meth:`closest` with each closest point recomputed in float64 on the face open3d found
        (:func:`_closest_on_triangles`, row by row): exact up to which of two faces closer to each
        other than open3d's float32 round-off (~1e-7 of the scene) is taken, a difference in
        distance of that order. Three times faster than libigl's ``point_mesh_squared_distance`` on
        the capped coarse garments of the fine level (session 16), with its float64 precision."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        fid = self.closest(q).face_indices
        tri = self.vertices[self.faces[fid]]
        c = _closest_on_triangles(q, tri[:, 0], tri[:, 1], tri[:, 2])
        return ClosestPoints(c, fid, np.linalg.norm(q - c, axis=1), self._face_normals[fid])


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> ClosestPoints:
    return MeshProximity(vertices, faces).closest(points)


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point to p on each triangle (a, b, c); Ericson, Real-Time Collision Detection §5.1.5.
    p: (3,) (one point, every triangle) or (T, 3) (row t's point on triangle t), a/b/c: (T, 3).
    Returns (T, 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = np.where(va + vb + vc == 0, 1.0, va + vb + vc)
    v = vb / denom
    w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    with np.errstate(divide="ignore", invalid="ignore"):
        # edge regions (checked before vertices so vertex regions win where both apply)
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        out[m] = (b + (c - b) * t[:, None])[m]
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = d2 / (d2 - d6)
        out[m] = (a + ac * t[:, None])[m]
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = d1 / (d1 - d3)
        out[m] = (a + ab * t[:, None])[m]
    out[(d6 >= 0) & (d5 <= d6)] = c[(d6 >= 0) & (d5 <= d6)]
    out[(d3 >= 0) & (d4 <= d3)] = b[(d3 >= 0) & (d4 <= d3)]
    out[(d1 <= 0) & (d2 <= 0)] = a[(d1 <= 0) & (d2 <= 0)]
    return out


def closest_points_brute_force(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> ClosestPoints:
    """Slow, obvious oracle for :func:`closest_points`: every point against every triangle, float64."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = face_normals(v, f)
    pts, fids, dists = [], [], []
    for p in np.asarray(points, dtype=np.float64):
        cand = _closest_on_triangles(p, a, b, c)
        d = np.linalg.norm(cand - p, axis=1)
        k = int(np.argmin(d))
        pts.append(cand[k]); fids.append(k); dists.append(d[k])
    fids = np.asarray(fids, dtype=np.int64)
    return ClosestPoints(np.asarray(pts), fids, np.asarray(dists), fn[fids])
