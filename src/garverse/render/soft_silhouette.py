"""Differentiable soft silhouettes of triangle meshes in plain torch (SoftRas, Liu et al. 2019), and
the exact hard silhouette they converge to (the reference they are tested against).

Each face f projects to a 2D triangle; a pixel centre p (pixel (i, j) is sampled at (i + 0.5, j + 0.5),
docs/conventions.md) gets the coverage probability

    p_f(p) = sigmoid(d_f(p) / sigma),   d_f(p) = +dist(p, contour edges and vertices of f)  inside f,
                                                  -dist(p, triangle f)                      outside f,

in pixels. With ``edges="all"`` every edge of a face counts (plain SoftRas: d_f = +dist to the
face's boundary inside). With ``"contour"`` (default) only what can bound the silhouette counts
(:func:`contour_edges`: mesh boundary edges, folds, edges to dropped faces, and the vertices on
them), so the shared edges inside one layer of a mesh leave no seams (plain SoftRas gives
1 - 0.5^2 = 0.75 on them); inside a face with no contour edge or vertex p_f = 1. Faces aggregate
per pixel as

    "union" (SoftRas):  S(p) = 1 - prod_f (1 - p_f(p)) = -expm1( sum_f log sigmoid(-d_f(p) / sigma) ),
                        summed in log space with a scatter-add (``logsigmoid`` is exact where p_f is
                        tiny or near 1);
    "max":              S(p) = max_f p_f(p) = sigmoid( max_f d_f(p) / sigma ),
                        the sigmoid of the signed distance to the union of the triangles outside it.

The union's tails add up: two faces meeting at a fold put the 0.5-level of S 0.88 sigma outside
the outline ((1 - q)^2 = 1/2 at q = sigmoid(-0.88)), and many small faces near an outline more
(docs/silhouette.md has the measured dilation); "max" has no such bias. The silhouette fit uses
"max" with contour edges.

Only the pixels within a face's 2D bounding box grown by ``cutoff_sigmas * sigma`` are visited
(beyond, d_f <= -cutoff * sigma: the dropped terms are below sigmoid(-cutoff)); the (face, pixel)
pairs are listed with ``repeat_interleave`` and reduced per pixel by scatter (``index_add`` /
``scatter_reduce``), so memory and time scale with the area the grown boxes cover, never with
faces x pixels. Pixels inside a face with p_f = 1 are set to 1 and all their pairs skipped (exact:
S = 1 there, with zero gradient, whatever the other faces add). Backward is in closed form
(:func:`_pair_distances`).

A silhouette is orientation-free: back-facing faces count like front-facing ones. Faces with a
vertex nearer than ``min_depth_m`` (behind or at the camera) are dropped: the projection clamps
their depth (``geometry.projection.project_points``), so nothing turns inf or NaN.

As sigma -> 0, S thresholded at 0.5 tends to the hard silhouette: a pixel is covered when its
centre lies in the closed projected triangle of some face (:func:`hard_silhouette`).
:func:`soft_silhouette_uv_naive` is the dense, plain-autograd reference of the fast op.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from garverse.core.camera import PerspectiveCamera
from garverse.geometry.projection import camera_tensors, project_points

#: Pixels farther than this many sigmas outside a face's 2D bounding box are not visited for that
#: face (their p_f < sigmoid(-6) = 2.5e-3).
CUTOFF_SIGMAS = 6.0
#: Faces with a vertex at camera depth below this [m] are dropped (behind or at the camera).
MIN_DEPTH_M = 1e-3
#: Added to squared distances [px^2] before the square root: keeps the gradient finite for a pixel
#: centre exactly on an edge or vertex (shifts distances by at most 1e-6 px).
_DISTANCE_EPS_PX2 = 1e-12
#: Signed distance [px] standing for "certainly covered" (inside a face with no contour edge or vertex).
_CERTAIN_PX = 1e6
#: (face, pixel) pairs evaluated at once (sized for a CPU cache: the ~70 elementwise ops per pair
#: are memory-bound).
_PAIR_CHUNK = 1 << 15

EdgeMode = Literal["contour", "all"]
"""Which edges a face's inside coverage falls off at: "contour" (default; :func:`contour_edges`) or
"all" (plain SoftRas)."""
Aggregation = Literal["union", "max"]
"""How faces combine per pixel: "union" 1 - prod (1 - p_f) (SoftRas) or "max" max_f p_f."""


def _raster_size(camera: PerspectiveCamera, size: tuple[int, int] | None) -> tuple[int, int]:
    h, w = (camera.height, camera.width) if size is None else (int(size[0]), int(size[1]))
    if h < 1 or w < 1:
        raise ValueError(f"raster size must be positive, got {(h, w)}")
    return h, w


def project_to_raster(vertices_world: torch.Tensor, camera: PerspectiveCamera, size: tuple[int, int] | None,
                      min_depth_m: float = MIN_DEPTH_M) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world vertices to the pixels of a raster of ``size`` over the camera's image.

    Args:
        vertices_world: (V, 3) world points, metres (any float dtype; gradients flow).
        camera: the pinhole camera; its image plane [0, width] x [0, height] is divided into
            ``size`` = (H, W) pixels (intrinsics scaled by W / width and H / height); None keeps
            the camera's own size.
        min_depth_m: depth clamp of the projection.
    Returns:
        (uv (V, 2) raster pixels, is_in_front (V,) bool: camera z >= min_depth_m).
    """
    h, w = _raster_size(camera, size)
    w2c, intr = camera_tensors(camera, vertices_world.dtype, vertices_world.device)
    scale = torch.tensor([w / camera.width, h / camera.height] * 2, dtype=intr.dtype, device=intr.device)
    uv, points_camera = project_points(vertices_world, w2c, intr * scale, min_depth_m=min_depth_m)
    return uv, points_camera[:, 2].detach() >= min_depth_m


def _faces_tensor(faces, device) -> torch.Tensor:
    f = torch.as_tensor(np.asarray(faces) if not torch.is_tensor(faces) else faces, device=device).long()
    if f.dim() != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(f.shape)}")
    return f


# --------------------------------------------------------------------------------------------
# Which (face, pixel) pairs, which edges
# --------------------------------------------------------------------------------------------

def _expand(counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For counts (N,) >= 0: (owner (sum counts,), rank within its owner (sum counts,))."""
    owner = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
    start = torch.cumsum(counts, 0) - counts
    return owner, torch.arange(len(owner), device=counts.device) - start[owner]


def face_pixel_pairs(triangles_uv: torch.Tensor, size: tuple[int, int],
                     margin_px: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The (face, pixel) pairs whose pixel centre lies in the face's 2D bounding box grown by
    ``margin_px``, clipped to the raster.

    Args:
        triangles_uv: (F, 3, 2) projected triangles, pixels (not differentiated through).
        size: (H, W) raster size.
        margin_px: growth of each box, pixels (>= 0).
    Returns:
        (face index, pixel row, pixel column), each (P,) int64, grouped by face then row.
    """
    h, w = size
    t = triangles_uv.detach()
    lo, hi = t.amin(dim=1), t.amax(dim=1)
    # pixel i is visited when its centre i + 0.5 lies in [lo - margin, hi + margin]
    col0 = torch.ceil(lo[:, 0] - margin_px - 0.5).clamp(0, w).long()
    col1 = torch.floor(hi[:, 0] + margin_px - 0.5).clamp(-1, w - 1).long()
    row0 = torch.ceil(lo[:, 1] - margin_px - 0.5).clamp(0, h).long()
    row1 = torch.floor(hi[:, 1] + margin_px - 0.5).clamp(-1, h - 1).long()
    num_cols = (col1 - col0 + 1).clamp_min(0)
    num_rows = (row1 - row0 + 1).clamp_min(0) * (num_cols > 0)
    # two expansions (faces -> box rows -> row pixels) need no integer division
    row_face, row_rank = _expand(num_rows)
    span, col_rank = _expand(num_cols[row_face])
    face = row_face[span]
    return face, (row0[row_face] + row_rank)[span], col0[face] + col_rank


def edge_neighbours(faces) -> tuple[np.ndarray, np.ndarray]:
    """Faces across each face's edges.

    Args:
        faces: (F, 3) int; edge k of a face runs from its vertex k to vertex (k + 1) % 3.
    Returns:
        (neighbour (F, 3) int64: the other face of that edge, -1 where the edge has one face or more
        than two; is_opposite (F, 3) bool: the neighbour runs the edge the other way, i.e. the two
        faces are wound consistently).
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    a, b = f.ravel(), np.roll(f, -1, axis=1).ravel()
    key = np.minimum(a, b) * (int(f.max(initial=0)) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    sk = key[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    pairs = starts[np.diff(np.r_[starts, len(sk)]) == 2]
    i, j = order[pairs], order[pairs + 1]
    neighbour = np.full(len(key), -1, dtype=np.int64)
    neighbour[i], neighbour[j] = j // 3, i // 3
    is_opposite = np.zeros(len(key), dtype=bool)
    is_opposite[i] = is_opposite[j] = a[i] != a[j]
    return neighbour.reshape(-1, 3), is_opposite.reshape(-1, 3)


def contour_edges(triangles_uv: torch.Tensor, faces, face_mask: torch.Tensor | None = None) -> torch.Tensor:
    """(F, 3) bool: the projected edges that can bound the silhouette, where a face's coverage must
    fall off: mesh boundary (or non-manifold) edges, edges to a face outside ``face_mask``, and
    folds (the two faces turn opposite ways in the image, or one is degenerate there). An edge
    between two faces turning the same way is interior: both of its sides are covered.

    Args:
        triangles_uv: (F, 3, 2) projected triangles of all faces, pixels.
        faces: (F, 3) int faces (for the adjacency).
        face_mask: optional (F,) bool, the faces that count.
    """
    neighbour, is_opposite = (torch.as_tensor(x) for x in edge_neighbours(
        faces.cpu().numpy() if torch.is_tensor(faces) else faces))
    t = triangles_uv.detach()
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    turn = torch.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).cpu()  # +1 / -1 / 0 per face
    nb = neighbour.clamp_min(0)
    same_side = (neighbour >= 0) & (turn.unsqueeze(1) * turn[nb] * torch.where(is_opposite, 1.0, -1.0) > 0)
    if face_mask is not None:
        same_side &= torch.as_tensor(face_mask).cpu()[nb]
    return (~same_side).to(triangles_uv.device)


def _contour_flags(tri: torch.Tensor, faces: torch.Tensor, face_mask, edges: EdgeMode) -> torch.Tensor:
    """(F, 6) bool: contour edges k (columns 0-2) and contour vertices k (columns 3-5) of each face."""
    if edges == "all":
        return torch.ones(len(faces), 6, dtype=torch.bool, device=tri.device)
    if edges != "contour":
        raise ValueError(f"unknown edge mode {edges!r}")
    is_edge = contour_edges(tri, faces, face_mask)
    on_contour = torch.zeros(int(faces.max()) + 1 if len(faces) else 0, dtype=torch.bool, device=tri.device)
    for k in range(3):
        for j in (k, (k + 1) % 3):
            on_contour[faces[is_edge[:, k], j]] = True
    return torch.cat([is_edge, on_contour[faces]], dim=1)


# --------------------------------------------------------------------------------------------
# Signed distances of the pairs, and the two aggregations with closed-form backward
# --------------------------------------------------------------------------------------------

def _pair_distances(flat_tri: torch.Tensor, is_contour: torch.Tensor, face: torch.Tensor, row: torch.Tensor,
                    col: torch.Tensor, with_derivative: bool = True) -> tuple[torch.Tensor, ...]:
    """Per (face, pixel) pair: the signed distance d_f [px] and its derivative.

    ``is_contour`` (F, 6) bool: columns 0-2 flag the face's contour edges k (vertex k -> k + 1),
    columns 3-5 its vertices on the contour. Outside the face, d = -distance to the triangle;
    inside, d = distance to the nearest contour edge or contour vertex of the face
    (``_CERTAIN_PX`` when it has none). Returned with d: the slot face * 3 + k of the first vertex
    of the closest edge (or of the closest vertex), its parameter t (0 for a vertex), and
    g = d d / d p = s u (s = +1 inside, -1 outside; u the unit vector from the closest point to p).
    By the envelope theorem (t is optimal, or clamped at an end) the vertex derivatives are
    d d / d a = -(1 - t) g and d d / d b = -t g (0 for "certain" pairs).
    """
    px = (col.to(flat_tri.dtype) + 0.5).unsqueeze(1)
    py = (row.to(flat_tri.dtype) + 0.5).unsqueeze(1)
    g = flat_tri[face]                                                 # (P, 6): ax ay bx by cx cy
    ax, ay = g[:, 0::2], g[:, 1::2]                                    # (P, 3): vertex k = edge k's start
    ex, ey = ax.roll(-1, dims=1) - ax, ay.roll(-1, dims=1) - ay        # edge k: vertex k -> k + 1
    rx, ry = px - ax, py - ay
    t = ((rx * ex + ry * ey) / (ex * ex + ey * ey).clamp_min(1e-30)).clamp_(0.0, 1.0)
    ox, oy = rx - t * ex, ry - t * ey
    d2 = ox * ox + oy * oy
    cross = ex * ry - ey * rx
    inside = (cross > 0).all(dim=1) | (cross < 0).all(dim=1)          # either winding
    # candidates: the 3 edges (outside), or the contour edges and contour vertices (inside)
    d2_all, k_all = d2.min(dim=1)
    d2_con = torch.where(is_contour[face], torch.cat([d2, rx * rx + ry * ry], dim=1), float("inf"))
    d2_con, j_con = d2_con.min(dim=1)
    j = torch.where(inside, j_con, k_all).unsqueeze(1)                 # 0-2 edge, 3-5 vertex
    d2 = torch.where(inside, d2_con, d2_all)
    is_certain = torch.isinf(d2)
    dist = torch.sqrt(torch.where(is_certain, 0.0, d2) + _DISTANCE_EPS_PX2)
    sign = torch.where(inside, 1.0, -1.0).to(flat_tri.dtype)
    d = torch.where(is_certain, _CERTAIN_PX, sign * dist)
    if not with_derivative:
        return (d,)
    zero = torch.zeros_like(t)
    pick = lambda a, b: torch.cat([a, b], dim=1).gather(1, j).squeeze(1)  # noqa: E731
    unit = torch.where(is_certain, 0.0, sign / dist)
    return (d, face * 3 + j.squeeze(1) % 3, pick(t, zero), unit * pick(ox, rx), unit * pick(oy, ry))


def _vertex_grads(num_faces: int, slot_a: torch.Tensor, t: torch.Tensor, gx: torch.Tensor,
                  gy: torch.Tensor) -> torch.Tensor:
    """(F, 3, 2) sum over pairs of dL/dd * (d d / d a, d d / d b); (gx, gy) = dL/dd * g per pair."""
    c = torch.stack([gx, gy], dim=1)
    slot_b = slot_a - slot_a % 3 + (slot_a % 3 + 1) % 3
    grad = torch.zeros(num_faces * 3, 2, dtype=c.dtype, device=c.device)
    grad.index_add_(0, slot_a, -(1.0 - t).unsqueeze(1) * c)
    grad.index_add_(0, slot_b, -t.unsqueeze(1) * c)
    return grad.reshape(num_faces, 3, 2)


def _chunks(n: int):
    return ((lo, min(lo + _PAIR_CHUNK, n)) for lo in range(0, n, _PAIR_CHUNK))


class _Union(torch.autograd.Function):
    """tri (F, 3, 2) -> sum_f log sigmoid(-d_f / sigma) per pixel (H*W,) = log prod_f (1 - p_f).

    Forward without an autograd graph; per pair it keeps the closest edge's slot, t and
    c = (d log sigmoid(-d / sigma) / d d) g = -sigmoid(d / sigma) / sigma * g; backward in closed form.
    """

    @staticmethod
    def forward(ctx, tri, is_contour, face, row, col, size, sigma_px):
        pixel = row * size[1] + col
        out = torch.zeros(size[0] * size[1], dtype=tri.dtype, device=tri.device)
        slot_a = torch.empty_like(face)
        t, cx, cy = (torch.empty(len(face), dtype=tri.dtype, device=tri.device) for _ in range(3))
        flat = tri.reshape(-1, 6)
        for lo, hi in _chunks(len(face)):
            d, slot_a[lo:hi], t[lo:hi], gx, gy = _pair_distances(flat, is_contour, face[lo:hi], row[lo:hi],
                                                                 col[lo:hi])
            x = d / sigma_px
            out.index_add_(0, pixel[lo:hi], F.logsigmoid(-x))
            coef = -torch.sigmoid(x) / sigma_px
            cx[lo:hi], cy[lo:hi] = coef * gx, coef * gy
        ctx.save_for_backward(pixel, slot_a, t, cx, cy)
        ctx.num_faces = tri.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad_out):
        pixel, slot_a, t, cx, cy = ctx.saved_tensors
        w = grad_out[pixel]
        return _vertex_grads(ctx.num_faces, slot_a, t, w * cx, w * cy), None, None, None, None, None, None


class _Max(torch.autograd.Function):
    """tri (F, 3, 2) -> max_f d_f per pixel (H*W,) (-inf where no face is near). Backward routes each
    pixel's gradient to one pair attaining the maximum (the first listed)."""

    @staticmethod
    def forward(ctx, tri, is_contour, face, row, col, size):
        pixel = row * size[1] + col
        num_pixels = size[0] * size[1]
        out = torch.full((num_pixels,), float("-inf"), dtype=tri.dtype, device=tri.device)
        d = torch.empty(len(face), dtype=tri.dtype, device=tri.device)
        flat = tri.reshape(-1, 6)
        for lo, hi in _chunks(len(face)):
            d[lo:hi] = _pair_distances(flat, is_contour, face[lo:hi], row[lo:hi], col[lo:hi], False)[0]
        out.scatter_reduce_(0, pixel, d, reduce="amax")
        # one winner per pixel: the first pair attaining its maximum
        index = torch.where(d == out[pixel], torch.arange(len(d), device=d.device), len(d))
        first = torch.full((num_pixels,), len(d), dtype=torch.long, device=d.device)
        first.scatter_reduce_(0, pixel, index, reduce="amin")
        winner = first[first < len(d)]
        ctx.save_for_backward(tri, is_contour, face[winner], row[winner], col[winner], pixel[winner])
        return out

    @staticmethod
    def backward(ctx, grad_out):
        tri, is_contour, face, row, col, pixel = ctx.saved_tensors
        _, slot_a, t, gx, gy = _pair_distances(tri.reshape(-1, 6), is_contour, face, row, col)
        w = grad_out[pixel]
        return _vertex_grads(tri.shape[0], slot_a, t, w * gx, w * gy), None, None, None, None, None


# --------------------------------------------------------------------------------------------
# Public ops
# --------------------------------------------------------------------------------------------

def soft_silhouette_uv(uv: torch.Tensor, faces, size: tuple[int, int], sigma_px: float, *,
                       face_mask: torch.Tensor | None = None, edges: EdgeMode = "contour",
                       aggregation: Aggregation = "union", cutoff_sigmas: float = CUTOFF_SIGMAS) -> torch.Tensor:
    """Soft silhouette of projected triangles (module docstring for the formulas).

    Args:
        uv: (V, 2) vertex positions in raster pixels (u column, v row; pixel centres at +0.5).
        faces: (F, 3) int vertex indices (numpy or torch); winding is ignored.
        size: (H, W) raster size.
        sigma_px: softness sigma, pixels (> 0).
        face_mask: optional (F,) bool, the faces that count (default all).
        edges: which edges a face's inside coverage falls off at (``EdgeMode``).
        aggregation: how faces combine per pixel (``Aggregation``).
        cutoff_sigmas: box growth in sigmas (see ``CUTOFF_SIGMAS``).
    Returns:
        (H, W) tensor of ``uv``'s dtype in [0, 1], differentiable w.r.t. ``uv``.
    """
    if sigma_px <= 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    h, w = int(size[0]), int(size[1])
    f = _faces_tensor(faces, uv.device)
    contour = _contour_flags(uv[f], f, face_mask, edges)
    if face_mask is not None:
        keep = torch.as_tensor(face_mask, device=uv.device)
        f, contour = f[keep], contour[keep]
    tri = uv[f]                                                        # (F, 3, 2)
    # Pixels inside a face without contour edges or vertices are covered for certain (S = 1, no
    # gradient) whatever the other faces there add: drop all their pairs (exact, and most of the work
    # inside a silhouette).
    is_certain_face = ~contour.any(dim=1)
    certain = _covered_pixels(tri[is_certain_face], (h, w), closed=False)
    if aggregation == "max":
        # With "max", the certain faces need no pairs at all (exact up to pixel centres lying on
        # an edge between two of them): a pixel they do not cover takes the max of the others,
        # and that max is attained by a face with a contour element — outside, the nearest point
        # of the union of triangles lies on its outline, which consists of contour edges; inside
        # some non-certain face, that face's d > 0 beats every face not covering the pixel. This
        # leaves the faces along the outline (a few % of a garment's), i.e. most of the fit's work.
        tri_pairs, contour_pairs = tri[~is_certain_face], contour[~is_certain_face]
    else:
        tri_pairs, contour_pairs = tri, contour
    face, row, col = face_pixel_pairs(tri_pairs, (h, w), cutoff_sigmas * sigma_px)
    keep = ~certain[row * w + col]
    face, row, col = face[keep], row[keep], col[keep]
    if aggregation == "union":
        soft = -torch.expm1(_Union.apply(tri_pairs, contour_pairs, face, row, col, (h, w), float(sigma_px)))
    elif aggregation == "max":
        soft = torch.sigmoid(_Max.apply(tri_pairs, contour_pairs, face, row, col, (h, w)) / sigma_px)
    else:
        raise ValueError(f"unknown aggregation {aggregation!r}")
    return torch.where(certain, 1.0, soft).reshape(h, w)


def _signed_distance_px(tri: torch.Tensor, p: torch.Tensor, contour: torch.Tensor) -> torch.Tensor:
    """d_f of points p (P, 2) for triangles tri (P, 3, 2) with contour flags (P, 6) (as
    ``_pair_distances``), by plain autograd."""
    edge = tri.roll(-1, dims=1) - tri                                  # (P, 3, 2): a->b, b->c, c->a
    rel = p.unsqueeze(1) - tri
    t = ((rel * edge).sum(-1) / (edge * edge).sum(-1).clamp_min(1e-30)).clamp(0.0, 1.0)
    off = rel - t.unsqueeze(-1) * edge
    d2_edge, d2_vertex = (off * off).sum(-1), (rel * rel).sum(-1)
    dist_all = torch.sqrt(d2_edge.amin(dim=1) + _DISTANCE_EPS_PX2)
    d2_contour = torch.where(contour, torch.cat([d2_edge, d2_vertex], dim=1), _CERTAIN_PX ** 2)
    dist_contour = torch.sqrt(d2_contour.amin(dim=1) + _DISTANCE_EPS_PX2)
    cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]  # edge functions
    inside = (cross > 0).all(dim=1) | (cross < 0).all(dim=1)
    return torch.where(inside, dist_contour, -dist_all)


def soft_silhouette_uv_naive(uv: torch.Tensor, faces, size: tuple[int, int], sigma_px: float, *,
                             edges: EdgeMode = "contour", aggregation: Aggregation = "union") -> torch.Tensor:
    """The slow, obvious reference of :func:`soft_silhouette_uv`: every face against every pixel
    (a dense F x H*W computation), no cutoff, gradients by plain autograd. For tiny meshes in tests."""
    h, w = int(size[0]), int(size[1])
    f = _faces_tensor(faces, uv.device)
    tri = uv[f]
    contour = _contour_flags(tri, f, None, edges)
    face = torch.arange(len(tri)).repeat_interleave(h * w)
    pixel = torch.arange(h * w).repeat(len(tri))
    d = _signed_distance_px(tri[face], _pixel_centres(pixel // w, pixel % w, uv.dtype), contour[face])
    d = d.reshape(len(tri), h * w)
    if aggregation == "max":
        return torch.sigmoid(d.amax(dim=0) / sigma_px).reshape(h, w)
    return (-torch.expm1(F.logsigmoid(-d / sigma_px).sum(dim=0))).reshape(h, w)


def _pixel_centres(row: torch.Tensor, col: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return torch.stack([col, row], dim=-1).to(dtype) + 0.5


def soft_silhouette(vertices_world: torch.Tensor, faces, camera: PerspectiveCamera,
                    size: tuple[int, int] | None, sigma_px: float, *, edges: EdgeMode = "contour",
                    aggregation: Aggregation = "union", cutoff_sigmas: float = CUTOFF_SIGMAS,
                    min_depth_m: float = MIN_DEPTH_M) -> torch.Tensor:
    """Soft silhouette of a world-frame mesh seen by ``camera``, differentiable w.r.t. the vertices.

    Args:
        vertices_world: (V, 3) world vertices, metres (float32 or float64).
        faces: (F, 3) int faces (numpy or torch); front- and back-facing faces count alike.
        camera: pinhole camera (OpenCV convention).
        size: (H, W) raster over the camera's image plane (e.g. a downsampled fit raster); None =
            (camera.height, camera.width). Intrinsics scale by W / camera.width, H / camera.height.
        sigma_px: softness sigma in raster pixels.
        edges: which edges a face's inside coverage falls off at (``EdgeMode``).
        aggregation: how faces combine per pixel (``Aggregation``).
        cutoff_sigmas: see ``CUTOFF_SIGMAS``.
        min_depth_m: faces with a vertex nearer than this are dropped.
    Returns:
        (H, W) coverage in [0, 1], the dtype of ``vertices_world``.
    """
    h, w = _raster_size(camera, size)
    uv, is_in_front = project_to_raster(vertices_world, camera, (h, w), min_depth_m)
    f = _faces_tensor(faces, uv.device)
    return soft_silhouette_uv(uv, f, (h, w), sigma_px, face_mask=is_in_front[f].all(dim=1), edges=edges,
                              aggregation=aggregation, cutoff_sigmas=cutoff_sigmas)


def _covered_pixels(tri: torch.Tensor, size: tuple[int, int], closed: bool) -> torch.Tensor:
    """(H * W,) bool: pixel centres inside some triangle of tri (F, 3, 2) (no gradient). ``closed``:
    edges included and degenerate triangles excluded (the hard silhouette); else strictly inside
    (the inside test of the soft rasteriser)."""
    h, w = size
    face, row, col = face_pixel_pairs(tri, size, 0.0)
    a = tri.detach()[face]
    edge = a.roll(-1, dims=1) - a
    rel = _pixel_centres(row, col, a.dtype).unsqueeze(1) - a
    cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]
    if closed:
        area2 = edge[:, 0, 0] * edge[:, 1, 1] - edge[:, 0, 1] * edge[:, 1, 0]
        inside = ((cross >= 0).all(dim=1) | (cross <= 0).all(dim=1)) & (area2 != 0)
    else:
        inside = (cross > 0).all(dim=1) | (cross < 0).all(dim=1)
    out = torch.zeros(h * w, dtype=torch.bool, device=tri.device)
    out[(row * w + col)[inside]] = True
    return out


def hard_silhouette_uv(uv, faces, size: tuple[int, int], face_mask=None) -> np.ndarray:
    """(H, W) bool: pixel centres inside (or on the edge of) some non-degenerate projected triangle.

    Args are those of :func:`soft_silhouette_uv` (``uv`` numpy or torch); computed in float64.
    """
    h, w = int(size[0]), int(size[1])
    uv_t = torch.as_tensor(np.asarray(uv.detach() if torch.is_tensor(uv) else uv, dtype=np.float64))
    f = _faces_tensor(faces, uv_t.device)
    if face_mask is not None:
        f = f[torch.as_tensor(np.asarray(face_mask, dtype=bool))]
    return _covered_pixels(uv_t[f], (h, w), closed=True).reshape(h, w).numpy()


def hard_silhouette(vertices_world: np.ndarray, faces, camera: PerspectiveCamera,
                    size: tuple[int, int] | None = None, min_depth_m: float = MIN_DEPTH_M) -> np.ndarray:
    """(H, W) bool exact silhouette of a world mesh (the sigma -> 0 limit of :func:`soft_silhouette`):
    a pixel is covered when its centre lies in the closed projection of a face in front of the camera.
    Same conventions as :func:`soft_silhouette`."""
    h, w = _raster_size(camera, size)
    v = torch.as_tensor(np.asarray(vertices_world.detach() if torch.is_tensor(vertices_world) else vertices_world,
                                   dtype=np.float64))
    uv, is_in_front = project_to_raster(v, camera, (h, w), min_depth_m)
    f = _faces_tensor(faces, uv.device)
    return hard_silhouette_uv(uv, f, (h, w), face_mask=is_in_front[f].all(dim=1).numpy())
