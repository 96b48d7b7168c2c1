"""Mesh losses in plain torch (no pytorch3d): Chamfer with KD-tree correspondences, Laplacian,
edge-length and normal-consistency regularisers (the terms of paper Eq. L_boundary and L_reg,
after Ravi et al. 2020, "Accelerating 3D deep learning with PyTorch3D").

Nearest neighbours are found with scipy's cKDTree on detached positions and the distances are
gathered in torch, so gradients flow through the point positions but not through the (piecewise
constant) assignment. This is the same gradient a brute-force ``cdist`` + ``min`` would give, at
O(N log N) instead of O(N^2) (10k x 10k points: ~20 ms vs ~3 s, see docs/registration.md).

Regularisers are *relative to a rest shape* (``x0``): a coarse template already carries intended
curvature and edge lengths, and penalising absolute curvature would flatten its folds.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

from garverse.geometry.topology import unique_edges, uniform_laplacian


def nearest_indices(query: torch.Tensor, reference: torch.Tensor | cKDTree) -> torch.Tensor:
    """(N,) int64 index of the nearest ``reference`` point for each ``query`` point (no gradient)."""
    tree = reference if isinstance(reference, cKDTree) else cKDTree(reference.detach().cpu().numpy())
    _, idx = tree.query(query.detach().cpu().numpy(), k=1)
    return torch.as_tensor(idx, dtype=torch.int64)


def chamfer_loss(x: torch.Tensor, y: torch.Tensor, y_tree: cKDTree | None = None,
                 squared: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Point-set Chamfer terms ``(mean_x min_y d(x, y)^p, mean_y min_x d(x, y)^p)``, p = 2 if
    ``squared`` else 1. ``x``: (N, 3), ``y``: (M, 3), same frame and units. Returns both directions
    so callers can weight them (L_c of paper Eq. L_boundary is their sum)."""
    ix = nearest_indices(x, y_tree if y_tree is not None else y)
    iy = nearest_indices(y, x)
    dx = ((x - y[ix]) ** 2).sum(-1)
    dy = ((y - x[iy]) ** 2).sum(-1)
    if not squared:
        dx, dy = (dx + 1e-18).sqrt(), (dy + 1e-18).sqrt()
    return dx.mean(), dy.mean()


def _sparse_to_torch(m: sp.spmatrix, dtype: torch.dtype) -> torch.Tensor:
    m = m.tocoo()
    idx = torch.as_tensor(np.vstack([m.row, m.col]), dtype=torch.int64)
    return torch.sparse_coo_tensor(idx, torch.as_tensor(m.data, dtype=dtype), m.shape,
                                   check_invariants=False).coalesce()


class MeshRegularizer:
    """Laplacian, edge-length and normal-consistency terms for one fixed topology and rest shape.

    ``laplacian(x)  = mean_i || (L x)_i - (L x0)_i ||^2 / s^2`` with the uniform Laplacian L
    (change of differential coordinates; zero at the rest shape and for translations).
    ``edge(x)       = mean_e ( |x_a - x_b| - |x0_a - x0_b| )^2 / s^2`` over unique edges.
    ``normal(x)     = mean_e ( 1 - cos(n_f, n_g) )`` over interior edges shared by faces f, g
    (pytorch3d's mesh_normal_consistency).
    ``s`` is the mean rest edge length, so the values are unit-free and comparable across scales.
    ``rows`` restricts the Laplacian to some vertices (e.g. the free ones).
    """

    def __init__(self, vertices_rest: np.ndarray, faces: np.ndarray, rows: np.ndarray | None = None,
                 dtype: torch.dtype = torch.float64):
        v0 = np.asarray(vertices_rest, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        n = len(v0)
        lap = uniform_laplacian(f, n)
        if rows is not None:
            lap = lap[np.asarray(rows, dtype=np.int64)]
        self.L = _sparse_to_torch(lap, dtype)
        self.edges = torch.as_tensor(unique_edges(f))
        x0 = torch.as_tensor(v0, dtype=dtype)
        self.delta0 = torch.sparse.mm(self.L, x0)
        self.len0 = (x0[self.edges[:, 0]] - x0[self.edges[:, 1]]).norm(dim=1)
        self.scale = float(self.len0.mean()) if len(self.len0) else 1.0
        self.faces = torch.as_tensor(f)
        self.face_pairs = torch.as_tensor(interior_edge_face_pairs(f))

    def laplacian(self, x: torch.Tensor) -> torch.Tensor:
        d = torch.sparse.mm(self.L, x) - self.delta0
        return (d ** 2).sum(-1).mean() / self.scale ** 2

    def edge(self, x: torch.Tensor) -> torch.Tensor:
        ln = (x[self.edges[:, 0]] - x[self.edges[:, 1]]).norm(dim=1)
        return ((ln - self.len0) ** 2).mean() / self.scale ** 2

    def normal(self, x: torch.Tensor) -> torch.Tensor:
        if len(self.face_pairs) == 0:
            return x.sum() * 0.0
        n = face_normals_torch(x, self.faces)
        cos = (n[self.face_pairs[:, 0]] * n[self.face_pairs[:, 1]]).sum(-1)
        return (1.0 - cos).mean()


def face_normals_torch(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F, 3) unit normals by the right-hand rule, differentiable."""
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    n = torch.cross(b - a, c - a, dim=1)
    return n / (n.norm(dim=1, keepdim=True) + 1e-20)


def interior_edge_face_pairs(faces: np.ndarray) -> np.ndarray:
    """(P, 2) int64 pairs of faces sharing an undirected edge (edges with exactly two faces)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(len(f)), 3)
    key = e[:, 0] * (int(e.max(initial=0)) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    two = starts[counts == 2]
    return np.stack([fid[two], fid[two + 1]], axis=1) if len(two) else np.zeros((0, 2), np.int64)
