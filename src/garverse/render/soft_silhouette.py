"""Differentiable soft silhouettes of triangle meshes in plain torch (SoftRas, Liu et al. 2019), and
the exact hard silhouette they converge to (the reference they are tested against).

Each face f projects to a 2D triangle; a pixel centre p (pixel (i, j) is sampled at (i + 0.5, j + 0.5),
docs/conventions.md) gets the coverage probability

    p_f(p) = sigmoid(d_f(p) / sigma),    d_f(p) = +dist(p, boundary of f)  inside the triangle,
                                                   -dist(p, triangle f)     outside it,

in pixels, and the faces aggregate as a probabilistic union

    S(p) = 1 - prod_f (1 - p_f(p)) = -expm1( sum_f log sigmoid(-d_f(p) / sigma) ),

summed in log space (``logsigmoid`` is exact where p_f is tiny or near 1). Only the pixels within a
face's 2D bounding box grown by ``cutoff_sigmas * sigma`` are visited (there d_f <= -cutoff * sigma,
so the dropped terms are below sigmoid(-cutoff)); the (face, pixel) pairs are listed with
``repeat_interleave`` and summed per pixel with ``index_add`` (a scatter-add), so memory and time
scale with the area the faces' boxes cover, never with faces x pixels.

A silhouette is orientation-free: back-facing faces count like front-facing ones. Faces with a
vertex nearer than ``min_depth_m`` (behind or at the camera) are dropped: the projection clamps
their depth (``geometry.projection.project_points``), so nothing turns inf or NaN.

As sigma -> 0, S thresholded at 0.5 tends to the hard silhouette: a pixel is covered when its
centre lies in the closed projected triangle of some face (:func:`hard_silhouette`).
"""

from __future__ import annotations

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


def face_pixel_pairs(triangles_uv: torch.Tensor, size: tuple[int, int],
                     margin_px: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The (face, pixel) pairs whose pixel centre lies in the face's 2D bounding box grown by
    ``margin_px``, clipped to the raster.

    Args:
        triangles_uv: (F, 3, 2) projected triangles, pixels (not differentiated through).
        size: (H, W) raster size.
        margin_px: growth of each box, pixels (>= 0).
    Returns:
        (face index (P,) int64, flat pixel index row * W + col (P,) int64), grouped by face.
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
    counts = num_cols * (row1 - row0 + 1).clamp_min(0)
    face = torch.repeat_interleave(torch.arange(len(t), device=t.device), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(len(face), device=t.device) - start[face]
    cols = num_cols[face]
    pixel = (row0[face] + local // cols) * w + col0[face] + local % cols
    return face, pixel


def _pixel_centres(pixel: torch.Tensor, width: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.stack([pixel % width, pixel // width], dim=-1).to(dtype) + 0.5


def _signed_distance_px(tri: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Signed distance of points p (P, 2) to triangles tri (P, 3, 2): + inside, - outside, pixels.

    Outside, the distance to the closed triangle is the least distance to its three edges
    (segments); inside, that least distance is the distance to the boundary.
    """
    a = tri
    edge = tri.roll(-1, dims=1) - a                                    # (P, 3, 2): a->b, b->c, c->a
    rel = p.unsqueeze(1) - a
    edge_len2 = (edge * edge).sum(-1)
    t = ((rel * edge).sum(-1) / edge_len2.clamp_min(1e-30)).clamp(0.0, 1.0)
    off = rel - t.unsqueeze(-1) * edge
    dist = torch.sqrt((off * off).sum(-1).amin(dim=1) + _DISTANCE_EPS_PX2)
    cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]  # edge functions
    inside = (cross > 0).all(dim=1) | (cross < 0).all(dim=1)          # either winding
    return torch.where(inside, dist, -dist)


def soft_silhouette_uv(uv: torch.Tensor, faces, size: tuple[int, int], sigma_px: float, *,
                       face_mask: torch.Tensor | None = None,
                       cutoff_sigmas: float = CUTOFF_SIGMAS) -> torch.Tensor:
    """Soft silhouette of projected triangles (module docstring for the formulas).

    Args:
        uv: (V, 2) vertex positions in raster pixels (u column, v row; pixel centres at +0.5).
        faces: (F, 3) int vertex indices (numpy or torch); winding is ignored.
        size: (H, W) raster size.
        sigma_px: softness sigma, pixels (> 0).
        face_mask: optional (F,) bool, the faces that count (default all).
        cutoff_sigmas: box growth in sigmas (see ``CUTOFF_SIGMAS``).
    Returns:
        (H, W) tensor of ``uv``'s dtype in [0, 1], differentiable w.r.t. ``uv``.
    """
    if sigma_px <= 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    h, w = int(size[0]), int(size[1])
    f = _faces_tensor(faces, uv.device)
    if face_mask is not None:
        f = f[torch.as_tensor(face_mask, device=uv.device)]
    tri = uv[f]                                                        # (F, 3, 2)
    face, pixel = face_pixel_pairs(tri, (h, w), cutoff_sigmas * sigma_px)
    d = _signed_distance_px(tri[face], _pixel_centres(pixel, w, uv.dtype))
    log_empty = torch.zeros(h * w, dtype=uv.dtype, device=uv.device).index_add(0, pixel, F.logsigmoid(-d / sigma_px))
    return (-torch.expm1(log_empty)).reshape(h, w)


def soft_silhouette(vertices_world: torch.Tensor, faces, camera: PerspectiveCamera,
                    size: tuple[int, int] | None, sigma_px: float, *, cutoff_sigmas: float = CUTOFF_SIGMAS,
                    min_depth_m: float = MIN_DEPTH_M) -> torch.Tensor:
    """Soft silhouette of a world-frame mesh seen by ``camera``, differentiable w.r.t. the vertices.

    Args:
        vertices_world: (V, 3) world vertices, metres (float32 or float64).
        faces: (F, 3) int faces (numpy or torch); front- and back-facing faces count alike.
        camera: pinhole camera (OpenCV convention).
        size: (H, W) raster over the camera's image plane (e.g. a downsampled fit raster); None =
            (camera.height, camera.width). Intrinsics scale by W / camera.width, H / camera.height.
        sigma_px: softness sigma in raster pixels.
        cutoff_sigmas: see ``CUTOFF_SIGMAS``.
        min_depth_m: faces with a vertex nearer than this are dropped.
    Returns:
        (H, W) coverage in [0, 1], the dtype of ``vertices_world``.
    """
    h, w = _raster_size(camera, size)
    uv, is_in_front = project_to_raster(vertices_world, camera, (h, w), min_depth_m)
    f = _faces_tensor(faces, uv.device)
    return soft_silhouette_uv(uv, f, (h, w), sigma_px, face_mask=is_in_front[f].all(dim=1),
                              cutoff_sigmas=cutoff_sigmas)


def hard_silhouette_uv(uv, faces, size: tuple[int, int], face_mask=None) -> np.ndarray:
    """(H, W) bool: pixel centres inside (or on the edge of) some non-degenerate projected triangle.

    Args are those of :func:`soft_silhouette_uv` (``uv`` numpy or torch); computed in float64.
    """
    h, w = int(size[0]), int(size[1])
    with torch.no_grad():
        uv_t = torch.as_tensor(np.asarray(uv.detach() if torch.is_tensor(uv) else uv, dtype=np.float64))
        f = _faces_tensor(faces, uv_t.device)
        if face_mask is not None:
            f = f[torch.as_tensor(np.asarray(face_mask, dtype=bool))]
        tri = uv_t[f]
        face, pixel = face_pixel_pairs(tri, (h, w), 0.0)
        a = tri[face]
        edge = a.roll(-1, dims=1) - a
        rel = _pixel_centres(pixel, w, torch.float64).unsqueeze(1) - a
        cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]
        area2 = edge[:, 0, 0] * edge[:, 1, 1] - edge[:, 0, 1] * edge[:, 1, 0]
        inside = (((cross >= 0).all(dim=1) | (cross <= 0).all(dim=1)) & (area2 != 0))
        out = torch.zeros(h * w, dtype=torch.bool)
        out[pixel[inside]] = True
    return out.reshape(h, w).numpy()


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
