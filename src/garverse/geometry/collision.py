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


#: Below this distance [m] from the surface, the push direction is the closest face's normal.
DIRECTION_FROM_FACE_BELOW_M = 1e-7


def _closest_on_body(points: np.ndarray, v: np.ndarray, f: np.ndarray,
                     is_inside: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance (N,), closest point c (N, 3), outward unit push direction (N, 3)).

    The direction is the gradient of the signed distance: (p - c)/|p - c| outside and (c - p)/|p - c|
    inside. Unlike the closest *face's* normal it is continuous in p: where the closest point is a
    body vertex or edge (most points beside a convex part), which of its faces the query returns is
    decided by round-off, and pushing along that face's normal moved a garment vertex by up to
    margin * |n1 - n2| (millimetres) between two CPUs. Within ``DIRECTION_FROM_FACE_BELOW_M`` of the
    surface, where p - c has no direction, the face normal is used.
    """
    import igl

    p = np.ascontiguousarray(points, dtype=np.float64)
    d2, face_idx, closest = igl.point_mesh_squared_distance(p, v, f)
    closest = np.asarray(closest)
    dist = np.sqrt(np.asarray(d2))
    face_idx = np.asarray(face_idx, dtype=np.int64)
    tri = v[f[face_idx]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    away = (p - closest) * np.where(is_inside, -1.0, 1.0)[:, None]
    far = dist > DIRECTION_FROM_FACE_BELOW_M
    n[far] = away[far] / dist[far, None]
    return dist, closest, n


def push_out_of_body(
    points: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    margin: float,
    max_rounds: int = 3,
    clearance: float | None = None,
) -> np.ndarray:
    """Move points that are inside the body onto its surface plus ``margin`` along the surface normal.

    For each inside point p (winding number > 0.5) with closest body point c, the result is
    ``c + margin · n`` where n is the outward direction of the signed distance's gradient at p
    ((c - p)/|c - p| inside, (p - c)/|p - c| outside; the closest face's normal on the surface
    itself), which is continuous in p (see ``_closest_on_body``). Points outside are returned unchanged, even when closer than ``margin``: the simulator's
    contact radius already keeps those off the skin — unless ``clearance`` is given, in which case
    outside points closer than ``clearance`` are moved the same way (used by the garment programs,
    which must keep their ease from the skin). A push-out can land inside another part of the body
    (a crotch, an armpit), so the test is repeated up to ``max_rounds`` times.

    Args:
        points: (N, 3) float, world metres.
        body_vertices: (V, 3) float, world metres; body_faces: (F, 3) int, outward winding.
        margin: distance [m] outside the surface for pushed points (>= 0).

    Returns:
        (N, 3) float64 copy of ``points`` with inside points pushed out.
    """
    out = np.array(points, dtype=np.float64, copy=True)
    v = np.ascontiguousarray(body_vertices, dtype=np.float64)
    f = np.ascontiguousarray(body_faces, dtype=np.int64)
    if len(out) == 0:
        return out
    for _ in range(max_rounds):
        bad = inside_mask(out, v, f)
        if clearance is not None:
            dist, closest, normal = _closest_on_body(out, v, f, bad)
            bad |= dist < clearance
            idx = np.flatnonzero(bad)
            closest, normal = closest[idx], normal[idx]
        else:
            idx = np.flatnonzero(bad)
            if len(idx):
                _, closest, normal = _closest_on_body(out[idx], v, f, bad[idx])
        if len(idx) == 0:
            break
        out[idx] = closest + margin * normal
    return out
