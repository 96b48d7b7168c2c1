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
                     is_inside: np.ndarray, tree=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    # ``tree``: an ``igl.AABB`` of (v, f) built once for repeated queries (the same search)
    d2, face_idx, closest = tree.squared_distance(v, f, p) if tree is not None else \
        igl.point_mesh_squared_distance(p, v, f)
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


class BodySurface:
    """A posed body's surface for repeated queries of :meth:`offsets`: its closest-point tree
    (``igl.AABB``) is built once, not at every query (a third of a query's time on 10k points)."""

    def __init__(self, body_vertices: np.ndarray, body_faces: np.ndarray):
        import igl

        self.vertices = np.ascontiguousarray(body_vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(body_faces, dtype=np.int64)
        self.tree = igl.AABB()
        self.tree.init(self.vertices, self.faces)

    def offsets(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each point's place over the body: (signed height (N,) [m], > 0 outside, < 0 inside
        (winding number); closest body point c (N, 3); outward unit direction n (N, 3), the signed
        distance's gradient (``_closest_on_body``), so that p = c + height * n). The frame of
        ``garment.layering``."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        inside = inside_mask(p, self.vertices, self.faces)
        dist, closest, direction = _closest_on_body(p, self.vertices, self.faces, inside, self.tree)
        return np.where(inside, -dist, dist), closest, direction


def push_out_of_body(
    points: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    margin: float,
    max_rounds: int = 3,
    clearance: float | None = None,
    max_depth: float | None = None,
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
        max_depth: when given, an inside point farther than this [m] from the surface is left
            where it is (a garment vertex deep inside, e.g. a trouser hem inside a foot of a
            walking pose, was pushed 12 cm to the nearest skin: a spike).

    Returns:
        (N, 3) float64 copy of ``points`` with inside points pushed out.
    """
    out = np.array(points, dtype=np.float64, copy=True)
    v = np.ascontiguousarray(body_vertices, dtype=np.float64)
    f = np.ascontiguousarray(body_faces, dtype=np.int64)
    if len(out) == 0:
        return out
    # a point's winding number changes only where the point moved, so later rounds test only the
    # points the previous round moved (the same result as testing all: each query is independent)
    is_in = inside_mask(out, v, f)
    for _ in range(max_rounds):
        bad = is_in.copy()
        if clearance is not None:
            dist, closest, normal = _closest_on_body(out, v, f, bad)
            bad |= dist < clearance
            idx = np.flatnonzero(bad)
            closest, normal = closest[idx], normal[idx]
        else:
            idx = np.flatnonzero(bad)
            if len(idx):
                dist, closest, normal = _closest_on_body(out[idx], v, f, bad[idx])
                if max_depth is not None:
                    shallow = dist <= max_depth
                    idx, closest, normal = idx[shallow], closest[shallow], normal[shallow]
        if len(idx) == 0:
            break
        out[idx] = closest + margin * normal
        is_in[idx] = inside_mask(out[idx], v, f)
    return out


#: Barycentric sample points per face tested by :func:`push_faces_out_of_body`: the centroid and
#: the three edge midpoints (a face whose corners are outside a convex bulge dips in between them).
FACE_SAMPLE_BARYCENTRICS = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])


def face_samples(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F * S, 3) points of every face at :data:`FACE_SAMPLE_BARYCENTRICS` (face-major)."""
    return np.einsum("sk,fkd->fsd", FACE_SAMPLE_BARYCENTRICS, vertices[faces]).reshape(-1, 3)


def largest_corner_steps(faces: np.ndarray, face_index: np.ndarray, displacement: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Each face sample's ``displacement`` (S, 3) asked of every corner of its face
    (``face_index`` (S,)): per vertex asked, the largest one. Returns (vertex ids (U,), their steps
    (U, 3))."""
    corner = faces[face_index].ravel()
    disp3 = np.repeat(displacement, 3, axis=0)
    order = np.lexsort((-np.linalg.norm(disp3, axis=1), corner))  # by vertex, largest first
    first = np.r_[True, corner[order][1:] != corner[order][:-1]]
    chosen = order[first]
    return corner[chosen], disp3[chosen]


def push_faces_out_of_body(
    vertices: np.ndarray,
    faces: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    margin: float,
    max_rounds: int = 4,
    max_depth: float = 0.03,
) -> np.ndarray:
    """:func:`push_out_of_body` for a *surface*: vertices inside the body (at most ``max_depth``
    deep) are pushed out, then the faces that still dip into it between their corners are lifted.

    Pushing only the vertices leaves a garment whose corners sit ``margin`` above the skin while
    its faces cut through it wherever the body bulges more than ``margin`` across one face (a
    chest under a 2 cm tessellation): the rendered body shows through the garment. Each round
    samples every face at :data:`FACE_SAMPLE_BARYCENTRICS`; a sample inside the body (winding
    number > 0.5) at depth d <= ``max_depth`` asks for the displacement that puts it at its closest
    body point + ``margin`` along the outward direction (``_closest_on_body``), and each vertex of
    its face takes the largest displacement asked of it (moving all corners of a face by one vector
    moves its samples by that vector; the rounds settle the rest). Deeper samples, and samples
    whose pushed position is inside the body again (between thighs that touch), are left, as
    ``push_out_of_body`` leaves points inside two overlapping body parts: moving them would tear
    spikes. No library has a face-level push-out (libigl and trimesh test points), hence this.

    Args:
        vertices: (N, 3) float, world metres; faces: (F, 3) int garment faces.
        body_vertices: (V, 3), body_faces: (G, 3) outward winding, world metres.
        margin: distance [m] outside the surface for pushed points (>= 0).
        max_rounds: face rounds after the vertex push-out.
        max_depth: deepest vertex [m] pushed out and deepest sample a face is lifted for.
    Returns:
        (N, 3) float64 vertices; unchanged where no vertex and no face sample is inside.
    """
    out = push_out_of_body(vertices, body_vertices, body_faces, margin, max_depth=max_depth)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(out) == 0 or len(f) == 0:
        return out
    v = np.ascontiguousarray(body_vertices, dtype=np.float64)
    bf = np.ascontiguousarray(body_faces, dtype=np.int64)
    k = len(FACE_SAMPLE_BARYCENTRICS)
    start = out.copy()
    samples = face_samples(out, f)
    # as in push_out_of_body, a round re-tests only the samples of faces whose corners moved
    sample_in = inside_mask(samples, v, bf)
    for _ in range(max_rounds):
        idx = np.flatnonzero(sample_in)
        if len(idx) == 0:
            break
        dist, closest, normal = _closest_on_body(samples[idx], v, bf, np.ones(len(idx), dtype=bool))
        target = closest + margin * normal
        # a sample pushed out of one body part into another (thighs, an arm at the side) is left
        keep = (dist <= max_depth) & ~inside_mask(target, v, bf)
        if not keep.any():
            break
        idx, disp = idx[keep], (target - samples[idx])[keep]
        vid, step = largest_corner_steps(f, idx // k, disp)
        # the lifts of all rounds together stay within max_depth + margin of the vertex push's result
        # (a trouser leg posed through a shin is not pulled round it, round after round)
        ok = np.linalg.norm(out[vid] + step - start[vid], axis=1) <= max_depth + margin
        if not ok.any():
            break
        out[vid[ok]] += step[ok]
        moved = np.zeros(len(out), dtype=bool)
        moved[vid[ok]] = True
        redo = np.repeat(moved[f].any(axis=1), k)
        samples = face_samples(out, f)
        sample_in[redo] = inside_mask(samples[redo], v, bf)
    return out


def surface_inside_fraction(vertices: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray,
                            body_faces: np.ndarray) -> float:
    """The share of a surface's area inside the body: each face's area times the share of its
    :data:`FACE_SAMPLE_BARYCENTRICS` samples inside (winding number > 0.5), over the total area
    (0 for an empty or zero-area surface). Deterministic, unlike random surface samples."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        return 0.0
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    if total <= 0:
        return 0.0
    samples = face_samples(v, f)
    share = inside_mask(samples, body_vertices, body_faces).reshape(len(f), -1).mean(axis=1)
    return float((area * share).sum() / total)


def crossing_edges(inner_vertices: np.ndarray, inner_faces: np.ndarray, outer_vertices: np.ndarray,
                   outer_faces: np.ndarray) -> tuple[int, int]:
    """(edges of the inner mesh that cross the outer mesh's surface, edges of the inner mesh): where
    one garment passes through another, each crossing edge is a piece of their intersection curve.

    Ray casting is open3d's ``RaycastingScene`` (Embree): each edge a -> b is a ray from a with
    direction b - a, crossing when the first hit lies at t <= 1 (t > 1e-9, so an edge touching the
    outer surface at a is not counted twice)."""
    import open3d as o3d

    from garverse.geometry.topology import unique_edges

    e = unique_edges(np.asarray(inner_faces))
    a = np.asarray(inner_vertices, np.float32)[e[:, 0]]
    b = np.asarray(inner_vertices, np.float32)[e[:, 1]]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(outer_vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(outer_faces, np.uint32)))
    rays = o3d.core.Tensor(np.concatenate([a, b - a], 1).astype(np.float32))
    t = scene.cast_rays(rays)["t_hit"].numpy()
    return int(((t <= 1.0) & (t > 1e-9)).sum()), len(e)
