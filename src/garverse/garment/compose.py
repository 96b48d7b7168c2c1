"""Fine-garment composition from the three LOD databases (paper §3.1, Eqs. 1-3, with Eqs. 7-10).

All garments of a category share the template topology, so every operation is per vertex:

    M_C = sum_i lambda_i S_i                      interpolation of style garments (convex weights)
    M_L = M_C + L_F - L_C                         (Eq. 1) local details transferred
    T   = LBS^-1(D_F) - D_T                       (Eq. 3) deformation offsets in the rest space
    M_D = LBS(M_L + B~_s(M_L, beta) + T)          (Eq. 2 with Eqs. 7-8, 10)

The paper adds T to M_L vertex by vertex. A vertex of the shared topology sits at different places
on the body in different styles (a short dress's hem vertex at the thigh, a long one's at the shin),
so a long dress's sitting drape, where the skirt hangs from the knees, becomes a sail behind a short
dress. :func:`transfer_offsets` instead reads T at the point of D_T closest to each vertex of the
shaped M_L (not in the paper; ``SynthConfig.deformation_transfer``): the same as the paper's for the
pair's own style, and the deformation of the place on the body for another. Where two layers of D_T
lie close (a lapel over the chest, a collar), neighbouring vertices can read their offsets from
different layers; :func:`smooth_offsets` then evens the carried field over the garment
(``SynthConfig.transfer_smoothing_iterations``; not in the paper either).

D_T lives on the T-posed body of shape beta, while M_L is worn on the mean body; B~_s carries M_L
onto the shaped body before the offsets are added (the paper's SMPL-shape transfer). LBS uses the
garment weights W~ = w(M_L) W transferred from the body (Eq. 10); LBS^-1 of D_F uses D_T's weights.
Collisions with the posed body are resolved at the end (``garment.posing.resolve_collisions``).
"""

from __future__ import annotations

import numpy as np
import torch

from garverse.body.anny_body import inverse_lbs, lbs
from garverse.geometry.nearest import MeshProximity


def interpolate_styles(style_garments: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """M_C = sum_i w_i S_i for (n, V, 3) garments and (n,) convex weights (summing to 1)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or len(w) != len(style_garments):
        raise ValueError("one weight per style garment")
    if np.any(w < 0) or not np.isclose(w.sum(), 1.0):
        raise ValueError("interpolation weights must be non-negative and sum to 1")
    return np.tensordot(w, np.asarray(style_garments, dtype=np.float64), axes=1)


def add_local_detail(coarse: np.ndarray, detail_coarse: np.ndarray, detail_fine: np.ndarray) -> np.ndarray:
    """Eq. 1: M_L = M_C + L_F - L_C."""
    return np.asarray(coarse, np.float64) + np.asarray(detail_fine, np.float64) - np.asarray(detail_coarse, np.float64)


def _to_torch(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def deformation_offsets(d_rest: np.ndarray, d_posed: np.ndarray, skin_weights: np.ndarray,
                        bone_transforms: np.ndarray) -> np.ndarray:
    """Eq. 3: T = LBS^-1(D_F) - D_T.

    Args:
        d_rest: (V, 3) D_T on the T-posed shaped body; d_posed: (V, 3) D_F on the posed body.
        skin_weights: (V, J) weights of D_T; bone_transforms: (J, 4, 4) rest -> posed.
    """
    unposed = inverse_lbs(_to_torch(d_posed)[None], _to_torch(skin_weights), _to_torch(bone_transforms)[None])[0]
    return unposed.numpy() - np.asarray(d_rest, dtype=np.float64)


def transfer_offsets(target_rest: np.ndarray, source_rest: np.ndarray, source_faces: np.ndarray,
                     source_offsets: np.ndarray) -> np.ndarray:
    """Deformation offsets T of a pair (D_T, T) carried to another garment by closest point.

    Args:
        target_rest: (N, 3) the garment receiving the offsets, on the same shaped rest body as D_T
            (M_L + B~_s), world metres.
        source_rest: (V, 3) D_T; source_faces: (F, 3) its faces.
        source_offsets: (V, 3) T on D_T's vertices (:func:`deformation_offsets`).
    Returns:
        (N, 3) float64: at each target vertex, T interpolated barycentrically at the closest point of
        D_T (linear in T; a vertex of D_T itself gets its own offset).
    """
    import trimesh

    src_v = np.asarray(source_rest, np.float64)
    src_f = np.asarray(source_faces, np.int64)
    cp = MeshProximity(src_v, src_f).closest_exact(target_rest)
    tri = src_f[cp.face_indices]
    # trimesh's barycentric solve (Ericson's method); weights clipped onto the triangle, since the
    # closest point lies on it up to round-off.
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = trimesh.triangles.points_to_barycentric(src_v[tri], cp.points)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)  # a degenerate face: its centroid
    bary /= bary.sum(1, keepdims=True)  # the weights sum to 1 before the clip, so this stays >= 1
    return np.einsum("nk,nkd->nd", bary, np.asarray(source_offsets, np.float64)[tri])


def smooth_offsets(offsets: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """Even a carried offset field over the garment: ``iterations`` steps of T <- (T + mean of the
    one-ring neighbours' T) / 2, the neighbours along the garment's own edges (an open boundary's
    vertex keeps both boundary neighbours). Constant fields are kept; a field that jumps between
    neighbours (offsets read from two layers of D_T) is spread over a few rings. 0 iterations return
    T unchanged.
    """
    if iterations < 0:
        raise ValueError(f"smoothing iterations must be >= 0, got {iterations}")
    t = np.array(offsets, np.float64)
    if iterations == 0:
        return t
    import scipy.sparse

    from garverse.geometry.topology import vertex_adjacency

    adjacency = vertex_adjacency(np.asarray(faces, np.int64), len(t))
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    mean_of_neighbours = scipy.sparse.diags(1.0 / np.maximum(degree, 1.0)) @ adjacency
    for _ in range(int(iterations)):
        t = 0.5 * (t + mean_of_neighbours @ t)
    return t


def compose_fine(detailed_rest: np.ndarray, shape_displacement: np.ndarray, offsets: np.ndarray,
                 skin_weights: np.ndarray, bone_transforms: np.ndarray) -> np.ndarray:
    """Eq. 2: M_D = LBS(M_L + B~_s + T) with per-vertex garment weights W~ (Eq. 10)."""
    rest = np.asarray(detailed_rest, np.float64) + np.asarray(shape_displacement, np.float64) + np.asarray(offsets, np.float64)
    return lbs(_to_torch(rest)[None], _to_torch(skin_weights), _to_torch(bone_transforms)[None])[0].numpy()
