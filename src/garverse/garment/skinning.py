"""Transfer of the body's skinning weights and shape displacements to a garment (paper Eqs. 7-10).

w(G) is an (N_G x N_B) sparse matrix of inverse-distance weights over the K nearest body vertices
of each garment vertex (the authors use K = 5). Then

    B~_s(G, beta) = w(G) B_s(beta)            (Eq. 8, shape displacement of the garment)
    W~           = w(G) W                    (Eq. 10, garment skinning weights)

anny has no pose-corrective blend shapes, so B~_p (Eq. 9) is zero for our body model.

Beyond the paper: nearest-vertex weights make a skirt's hem follow whichever leg is closest, which
tears loose garments apart when the legs separate. ``smooth_iterations`` diffuses W~ over the
garment surface (uniform Laplacian, boundary-respecting), so nearby garment vertices share bones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from garverse.geometry.topology import uniform_laplacian

#: Nearest body vertices per garment vertex (as in the authors' code).
NUM_NEIGHBOURS = 5
#: Floor on distances in the inverse-distance weights [m] (avoids division by zero on contact).
MIN_DISTANCE_M = 1e-4


@dataclass(frozen=True)
class SkinningTransfer:
    """w(G) and the garment weights it induces.

    Attributes:
        body_weights: (N_G, N_B) scipy CSR, rows sum to 1: w(G).
        skin_weights: (N_G, J) float64 garment skinning weights W~, rows sum to 1.
    """

    body_weights: sp.csr_matrix
    skin_weights: np.ndarray

    def transfer_displacement(self, body_displacement: np.ndarray) -> np.ndarray:
        """(N_B, 3) per-body-vertex displacement -> (N_G, 3) garment displacement (Eq. 8)."""
        return np.asarray(self.body_weights @ np.asarray(body_displacement, dtype=np.float64))


def inverse_distance_weights(garment_vertices: np.ndarray, body_vertices: np.ndarray,
                             k: int = NUM_NEIGHBOURS) -> sp.csr_matrix:
    """w(G): rows over the k nearest body vertices, weights proportional to 1 / distance."""
    tree = cKDTree(np.asarray(body_vertices, dtype=np.float64))
    dist, idx = tree.query(np.asarray(garment_vertices, dtype=np.float64), k=k)
    inv = 1.0 / np.maximum(dist, MIN_DISTANCE_M)
    inv /= inv.sum(axis=1, keepdims=True)
    n = len(garment_vertices)
    rows = np.repeat(np.arange(n), k)
    return sp.csr_matrix((inv.ravel(), (rows, idx.ravel())), shape=(n, len(body_vertices)))


def transfer_skinning(garment_vertices: np.ndarray, garment_faces: np.ndarray, body_vertices: np.ndarray,
                      body_skin_weights: np.ndarray, smooth_iterations: int = 0,
                      k: int = NUM_NEIGHBOURS) -> SkinningTransfer:
    """Compute w(G) against a rest-pose body and W~ = w(G) W, optionally diffused over the garment.

    Args:
        garment_vertices: (N_G, 3) garment in the same rest pose as ``body_vertices`` [m].
        garment_faces: (F, 3) garment faces (used for the diffusion only).
        body_vertices: (N_B, 3); body_skin_weights: (N_B, J) rows summing to 1.
        smooth_iterations: Jacobi steps x <- x - 0.5 L x on the weights (0 = the paper's weights).
    """
    wg = inverse_distance_weights(garment_vertices, body_vertices, k)
    weights = np.asarray(wg @ np.asarray(body_skin_weights, dtype=np.float64))
    if smooth_iterations > 0:
        lap = uniform_laplacian(garment_faces, len(garment_vertices))
        for _ in range(smooth_iterations):
            weights = weights - 0.5 * (lap @ weights)
        weights = np.clip(weights, 0.0, None)
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-12)
    return SkinningTransfer(wg, weights)
