"""Mesh losses in plain torch (no pytorch3d): Chamfer with KD-tree correspondences, Laplacian,
edge-length and normal-consistency regularisers (the terms of paper Eq. L_boundary and L_reg,
after Ravi et al. 2020, "Accelerating 3D deep learning with PyTorch3D").

Nearest neighbours are found with scipy's cKDTree on detached positions and the distances are
gathered in torch, so gradients flow through the point positions but not through the (piecewise
constant) assignment. This is the same gradient a brute-force ``cdist`` + ``min`` would give, at
O(N log N) instead of O(N^2) (10k x 10k points: ~20 ms vs ~3 s, see docs/registration.md).

Regularisers are *relative to a rest shape* (``x0``): a coarse template already carries intended
curvature and edge lengths, and penalising absolute curvature would flatten its folds.

Guards against tears and flips (issue 9; used by the NICP polish, ``garverse.register.nicp``):
``orientation_penalty`` (faces turning against a reference normal) and ``MeshRegularizer.arap``
(as-rigid-as-possible, Sorkine & Alexa 2007, with the rotations of its local step held fixed per
call, so its gradient is the global step's).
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
        self._x0 = x0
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

    def arap(self, x: torch.Tensor) -> torch.Tensor:
        """As-rigid-as-possible energy (Sorkine & Alexa 2007, uniform weights) relative to the rest shape:
        ``mean_(i->j) || (x_i - x_j) - R_i (x0_i - x0_j) ||^2 / s^2`` over both directions of every edge,
        with ``R_i`` the rotation best mapping vertex i's rest one-ring edges onto the current ones (their
        local step: SVD of ``sum_j (x_i - x_j)(x0_i - x0_j)^T``, sign-corrected to det +1), computed
        without gradient. Zero at the rest shape and for rigid motions of it; unlike :meth:`edge` it also
        grows when a one-ring shears or folds over (a flipped face changes the ring's shape)."""
        if not hasattr(self, "_arap_src"):
            e = self.edges
            self._arap_src = torch.cat([e[:, 0], e[:, 1]])
            self._arap_dst = torch.cat([e[:, 1], e[:, 0]])
            x0 = self._x0
            self._arap_rest = x0[self._arap_src] - x0[self._arap_dst]
        src, dst, rest = self._arap_src, self._arap_dst, self._arap_rest
        cur = x[src] - x[dst]
        with torch.no_grad():
            cov = torch.zeros(x.shape[0], 3, 3, dtype=x.dtype)
            cov.index_add_(0, src, cur.detach()[:, :, None] * rest[:, None, :])
            u, _, vh = torch.linalg.svd(cov)
            det = torch.det(u @ vh)
            d = torch.ones(x.shape[0], 3, dtype=x.dtype)
            d[:, 2] = torch.where(det < 0, -1.0, 1.0)
            rot = (u * d[:, None, :]) @ vh
        r = cur - torch.einsum("eab,eb->ea", rot[src], rest)
        return (r ** 2).sum(-1).mean() / self.scale ** 2

    def normal(self, x: torch.Tensor) -> torch.Tensor:
        if len(self.face_pairs) == 0:
            return x.sum() * 0.0
        n = face_normals_torch(x, self.faces)
        cos = (n[self.face_pairs[:, 0]] * n[self.face_pairs[:, 1]]).sum(-1)
        return (1.0 - cos).mean()


class RowSmoothness:
    """Strip-row smoothness (issue 9): the uniform graph Laplacian over the edges running *along* a
    boundary strip's rows (the loop and each ring, :func:`garverse.geometry.topology.row_edges`),
    relative to a rest shape: ``mean_i || (L_r x)_i - (L_r x0)_i ||^2 / s^2`` over the vertices with
    row edges, ``(L_r x)_i = x_i - mean of i's row neighbours``, ``s`` the mean rest row-edge length.
    Along a closed row of n equal edges a perturbation ``a cos(2 pi k i / n)`` (any fixed direction)
    costs ``(1 - cos(2 pi k / n))^2 a^2 / (2 s^2)`` for 0 < k < n/2 and a zig-zag (k = n/2, a frill)
    ``4 a^2 / s^2``, a smooth bulge (k = 1) almost nothing: it suppresses frills without resisting a
    smooth slide."""

    def __init__(self, vertices_rest: np.ndarray, row_edge_index: np.ndarray, dtype: torch.dtype = torch.float64):
        v0 = np.asarray(vertices_rest, dtype=np.float64)
        e = np.asarray(row_edge_index, dtype=np.int64).reshape(-1, 2)
        n = len(v0)
        adj = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                            shape=(n, n)).tocsr()
        deg = np.asarray(adj.sum(axis=1)).ravel()
        self.rows = np.flatnonzero(deg > 0)
        lap = (sp.identity(n, format="csr") - sp.diags(1.0 / np.maximum(deg, 1.0)) @ adj).tocsr()[self.rows]
        self.L = _sparse_to_torch(lap, dtype)
        x0 = torch.as_tensor(v0, dtype=dtype)
        self.delta0 = torch.sparse.mm(self.L, x0)
        len0 = np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)
        self.scale = float(len0.mean()) if len(len0) else 1.0

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if len(self.rows) == 0:
            return x.sum() * 0.0
        d = torch.sparse.mm(self.L, x) - self.delta0
        return (d ** 2).sum(-1).mean() / self.scale ** 2


def orientation_penalty(x: torch.Tensor, faces: torch.Tensor, normals_ref: torch.Tensor,
                        margin: float = 0.0) -> torch.Tensor:
    """Orientation (face-flip) term: ``mean_f max(0, margin - n_f . r_f)^2`` over the F faces, with
    ``n_f`` the unit right-hand-rule normal of face f on ``x`` (V, 3) and ``r_f`` its reference unit
    normal (``normals_ref`` (F, 3), e.g. the same face on the coarse garment the registration started
    from). Zero while every face turns less than ``arccos(margin)`` away from its reference; a face
    turned over (n . r = -1) costs ``(1 + margin)^2``. A degenerate face (zero normal) counts as
    ``n . r = 0``."""
    n = face_normals_torch(x, faces)
    cos = (n * normals_ref).sum(-1)
    return (torch.clamp(margin - cos, min=0.0) ** 2).mean()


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
