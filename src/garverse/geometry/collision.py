"""Garment-body penetration: inside tests and a push-out post-process (numpy + libigl).

"Inside" is decided by the generalised winding number of the body surface (> 0.5), which is robust to
the small holes and self-intersections of a posed body mesh, unlike ray parity.
"""

from __future__ import annotations

import numpy as np

#: Winding number above which a point counts as inside a closed surface.
WINDING_INSIDE_THRESHOLD = 0.5


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) generalised winding number of each point w.r.t. the triangle surface (fast, hierarchical)."""
    import igl

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    q = np.ascontiguousarray(points, dtype=np.float64)
    if len(q) == 0:
        return np.zeros(0)
    return np.asarray(igl.fast_winding_number(v, f, q), dtype=np.float64)


def inside_mask(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) bool: point is inside the body (winding number > 0.5)."""
    return winding_numbers(points, vertices, faces) > WINDING_INSIDE_THRESHOLD


def count_inside(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of points inside the surface."""
    return int(inside_mask(points, vertices, faces).sum())


def push_out_of_body(
    points: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    margin: float,
    max_rounds: int = 3,
) -> np.ndarray:
    """Move points that are inside the body onto its surface plus ``margin`` along the surface normal.

    For each inside point p (winding number > 0.5) with closest body point c on face f, the result is
    ``c + margin · n_f`` where n_f is the outward unit normal of f (faces counter-clockwise seen from
    outside). Points outside are returned unchanged, even when closer than ``margin``: the simulator's
    contact radius already keeps those off the skin. A push-out can land inside another part of the
    body (a crotch, an armpit), so the test is repeated up to ``max_rounds`` times.

    Args:
        points: (N, 3) float, world metres.
        body_vertices: (V, 3) float, world metres; body_faces: (F, 3) int, outward winding.
        margin: distance [m] outside the surface for pushed points (>= 0).

    Returns:
        (N, 3) float64 copy of ``points`` with inside points pushed out.
    """
    import igl

    out = np.array(points, dtype=np.float64, copy=True)
    v = np.ascontiguousarray(body_vertices, dtype=np.float64)
    f = np.ascontiguousarray(body_faces, dtype=np.int64)
    if len(out) == 0:
        return out
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-20)
    for _ in range(max_rounds):
        inside = np.flatnonzero(inside_mask(out, v, f))
        if len(inside) == 0:
            break
        q = np.ascontiguousarray(out[inside])
        _, face_idx, closest = igl.point_mesh_squared_distance(q, v, f)
        out[inside] = closest + margin * fn[np.asarray(face_idx, dtype=np.int64)]
    return out
