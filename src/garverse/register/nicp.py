"""Non-rigid ICP (Amberg, Romdhani & Vetter 2007, "Optimal step nonrigid ICP algorithms for surface
registration") with the paper's L_nicp = w_d L_d + w_b L_b + w_s L_s + w_reg L_reg (§4.4).

Unknowns: one affine 4x3 transform per template vertex, X = [X_1; ...; X_V] (4V x 3); the deformed
vertex is v_i' = [v_i, 1] X_i, i.e. D X with D the (V x 4V) matrix of homogeneous rest positions.
For one stiffness alpha the energy (their Eq. 12, plus our linearised edge term) is

    alpha^2 ||(M kron G) X||^2 + ||W (D X - U)||^2 + beta^2 ||D_L X - U_L||^2 + w_e^2 ||B D X - T||^2

M: edge-vertex incidence, G = diag(1, 1, 1, gamma); U: closest target points; W: 0 on template
boundary-strip vertices (the paper leaves them to the landmarks) and 1 elsewhere; D_L, U_L: strip
vertices and their fitted positions (L_b); B: incidence again and T: rest edge lengths along the
current edge directions (the edge-length part of L_reg, linearised as in ARAP's local step).

Speed: with W fixed per stage the normal matrix K = A^T A is fixed per stage, so each stage
factorises K once (SuperLU in symmetric mode, minimum-degree ordering on A^T + A) and every ICP
iteration is two triangular solves. Rejected correspondences get U_i = current position ("stay put") instead of a
zero weight, which keeps K fixed. Trimesh's nricp_amberg refactorises every iteration.

After the linear stages, a short Adam polish minimises the nonlinear L_nicp on vertex positions:
point-to-surface data term, landmarks, and L_reg's Laplacian, edge and normal-consistency terms
(the authors' code drops the normal term; we keep it). Issue 9 adds guards to the polish, none of
them in the paper: the other direction of L_d, point-to-plane (target vertices pull their nearest
template vertex along the target normal: coverage of concave parts the one-way term bridges, on by
default), an orientation term (faces turned over relative to the start) and an ARAP term relative
to the linear result (both off by default: measured, docs/registration.md "Hard cases").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import cKDTree

from garverse.core.mesh import TriMesh
from garverse.geometry.losses import MeshRegularizer, face_normals_torch, orientation_penalty
from garverse.geometry.nearest import MeshProximity
from garverse.geometry.normals import vertex_normals
from garverse.geometry.topology import unique_edges
from garverse.register.config import NicpConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NicpResult:
    """Registered vertices (V, 3) float64 in the *input* frame (same faces as the template), and
    per-stage iteration counts and final mean correspondence distance (input units)."""

    vertices: np.ndarray
    iterations_per_stage: tuple[int, ...]
    mean_distance: float
    history: list[float] = field(default_factory=list)


def normalising_frame(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre c (3,) = the vertex mean and scale s = the bounding-box diagonal (1 if it is 0) of
    (V, 3) ``vertices``: x -> (x - c) / s maps them into a frame of unit size around the origin,
    where the registration's weights and tolerances are defined; x = s x' + c maps back."""
    c = vertices.mean(axis=0)
    s = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    return c, (s if s > 0 else 1.0)


def _incidence(edges: np.ndarray, n: int) -> sp.csr_matrix:
    m = len(edges)
    rows = np.r_[np.arange(m), np.arange(m)]
    cols = np.r_[edges[:, 0], edges[:, 1]]
    return sp.csr_matrix((np.r_[np.ones(m), -np.ones(m)], (rows, cols)), shape=(m, n))


def _homogeneous_rows(v: np.ndarray) -> sp.csr_matrix:
    n = len(v)
    vh = np.c_[v, np.ones(n)]
    return sp.csr_matrix((vh.ravel(), (np.repeat(np.arange(n), 4), np.arange(4 * n))), shape=(n, 4 * n))


def nicp(template: TriMesh, target: TriMesh, landmark_indices: np.ndarray, landmark_positions: np.ndarray,
         config: NicpConfig = NicpConfig(), data_mask: np.ndarray | None = None,
         coverage_mask: np.ndarray | None = None, coverage_target_mask: np.ndarray | None = None) -> NicpResult:
    """Register ``template`` onto ``target`` (both in one frame, e.g. world metres).

    Args:
        template: source mesh; its faces are kept exactly.
        target: target surface (any triangle mesh, e.g. a marching-cubes garment with capped holes).
        landmark_indices: (L,) int64 template vertices with known targets (the boundary strips).
        landmark_positions: (L, 3) their target positions, same frame.
        data_mask: (V,) bool, vertices that get a data term; default: all but the landmarks.
        coverage_mask: (V,) bool, vertices the polish's target -> template term may pull (default
            ``data_mask``); the pipeline leaves out the boundary strips, whose nearest target points
            include the caps of a closed target.
        coverage_target_mask: (T,) bool, target vertices that term uses (default all); the pipeline
            leaves out those on the caps of the openings (:func:`garverse.register.pipeline.near_caps`).
    Returns:
        :class:`NicpResult` in the input frame (no normalisation left over).
    """
    c, s = normalising_frame(template.vertices)
    v0 = (template.vertices - c) / s
    tgt = MeshProximity((target.vertices - c) / s, target.faces)
    lm = np.asarray(landmark_indices, dtype=np.int64)
    u_l = (np.asarray(landmark_positions, dtype=np.float64) - c) / s
    n = len(v0)
    if data_mask is None:
        data_mask = np.ones(n, dtype=bool)
        data_mask[lm] = False
    w = data_mask.astype(np.float64)

    edges = unique_edges(template.faces)
    inc = _incidence(edges, n)
    g2 = sp.diags([1.0, 1.0, 1.0, config.gamma ** 2])
    stiff = sp.kron((inc.T @ inc).tocsr(), g2, format="csr")
    D = _homogeneous_rows(v0)
    DtWD = (D.T @ sp.diags(w) @ D).tocsr()
    DL = D[lm]
    DLtDL = (DL.T @ DL).tocsr()
    BD = (inc @ D).tocsr()
    BDtBD = (BD.T @ BD).tocsr()
    len0 = np.linalg.norm(v0[edges[:, 0]] - v0[edges[:, 1]], axis=1)
    cos_min = np.cos(np.deg2rad(config.max_normal_angle_deg))

    X = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))
    x = D @ X
    iters, history = [], []
    for stage in config.stages:
        K = (stage.stiffness ** 2 * stiff + DtWD + stage.landmark_weight ** 2 * DLtDL
             + stage.edge_weight ** 2 * BDtBD).tocsc()
        # K is symmetric positive definite: SuperLU's symmetric mode (diagonal pivots, the
        # minimum-degree ordering applied to rows and columns alike) factorises it with the same
        # fill as partial pivoting, 30 % faster (0.54 -> 0.38 s on a 32,620-unknown K)
        lu = spla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        rhs_l = stage.landmark_weight ** 2 * (DL.T @ u_l)
        k = 0
        for k in range(1, stage.max_iterations + 1):
            cp = tgt.closest(x)
            vn = vertex_normals(x, template.faces)
            ok = (cp.distances < config.max_distance) & ((vn * cp.normals).sum(1) > cos_min)
            u = np.where(ok[:, None], cp.points, x)
            e = x[edges[:, 0]] - x[edges[:, 1]]
            t_e = e * (len0 / np.maximum(np.linalg.norm(e, axis=1), 1e-12))[:, None]
            rhs = D.T @ (w[:, None] * u) + rhs_l + stage.edge_weight ** 2 * (BD.T @ t_e)
            X = lu.solve(rhs)
            x_new = D @ X
            step = float(np.abs(x_new - x).max())
            x = x_new
            history.append(float(cp.distances[data_mask & ok].mean()) * s if (data_mask & ok).any() else 0.0)
            if step < stage.tolerance:
                break
        iters.append(k)
        log.debug("nicp stage alpha=%g: %d iterations, mean distance %.4g", stage.stiffness, k, history[-1])

    if config.polish_iterations > 0:
        x = _polish(x, template.faces, tgt, lm, u_l, data_mask, config, cos_min, v0,
                    data_mask if coverage_mask is None else np.asarray(coverage_mask, dtype=bool),
                    None if coverage_target_mask is None else np.asarray(coverage_target_mask, dtype=bool))
    final = tgt.closest(x).distances[data_mask]
    return NicpResult(x * s + c, tuple(iters), float(final.mean() * s) if len(final) else 0.0, history)


def _polish(x: np.ndarray, faces: np.ndarray, tgt: MeshProximity, lm: np.ndarray, u_l: np.ndarray,
            data_mask: np.ndarray, config: NicpConfig, cos_min: float, start: np.ndarray,
            coverage_mask: np.ndarray, coverage_target_mask: np.ndarray | None) -> np.ndarray:
    """Adam on vertex positions with the nonlinear L_nicp (normalised frame); L_reg relative to the
    linear-stage result, so the polish refines detail without undoing the stiffness stages. Guards
    (issue 9): the target -> template (coverage) term, point-to-plane, over the ``coverage_mask``
    vertices and the ``coverage_target_mask`` target vertices; the orientation term against faces
    turned over relative to ``start`` (the aligned coarse garment, (V, 3) normalised); ARAP relative
    to the linear-stage result."""
    reg = MeshRegularizer(x, faces)
    faces_t = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    if config.polish_orientation_weight > 0:
        normals_ref = face_normals_torch(torch.as_tensor(start), faces_t)
    if config.polish_coverage_weight > 0:
        cov_sel = (np.ones(len(tgt.vertices), dtype=bool) if coverage_target_mask is None
                   else coverage_target_mask)
        cov_pts = tgt.vertices[cov_sel]
        cov_normals = vertex_normals(tgt.vertices, tgt.faces)[cov_sel]
    xt = torch.nn.Parameter(torch.as_tensor(x.copy()))
    lm_t = torch.as_tensor(lm)
    u_l_t = torch.as_tensor(u_l)
    mask_t = torch.as_tensor(data_mask)
    opt = torch.optim.Adam([xt], lr=config.polish_learning_rate)
    s2 = reg.scale ** 2
    for _ in range(config.polish_iterations):
        xd = xt.detach().numpy()
        cp = tgt.closest(xd)
        vn = vertex_normals(xd, faces)
        ok = torch.as_tensor((cp.distances < config.max_distance) & ((vn * cp.normals).sum(1) > cos_min)) & mask_t
        opt.zero_grad()
        d = ((xt - torch.as_tensor(cp.points)) ** 2).sum(-1)
        data = (d * ok).sum() / ok.sum().clamp(min=1) / s2
        land = ((xt[lm_t] - u_l_t) ** 2).sum(-1).mean() / s2 if len(lm) else xt.sum() * 0
        loss = (data + config.polish_landmark_weight * land + config.polish_laplacian_weight * reg.laplacian(xt)
                + config.polish_edge_weight * reg.edge(xt) + config.polish_normal_weight * reg.normal(xt))
        if config.polish_orientation_weight > 0:
            loss = loss + config.polish_orientation_weight * orientation_penalty(
                xt, faces_t, normals_ref, config.polish_orientation_margin)
        if config.polish_arap_weight > 0:
            loss = loss + config.polish_arap_weight * reg.arap(xt)
        if config.polish_coverage_weight > 0:
            # target -> template: each target vertex pulls its nearest vertex (same filters as the
            # data term), so concave parts the forward term bridges (an armpit, a crotch) get covered
            dist, near = cKDTree(xd).query(cov_pts, k=1, workers=-1)
            keep = ((dist < config.max_distance) & ((vn[near] * cov_normals).sum(1) > cos_min) & coverage_mask[near])
            if keep.any():
                j = torch.as_tensor(near[keep])
                # point-to-plane: along the target normal only, so the many target points that share
                # a nearest vertex do not drag it sideways (bunching the mesh into ridges)
                off = ((xt[j] - torch.as_tensor(cov_pts[keep])) * torch.as_tensor(cov_normals[keep])).sum(-1)
                cov = (off ** 2).mean() / s2
                loss = loss + config.polish_coverage_weight * cov
        loss.backward()
        opt.step()
    return xt.detach().numpy().copy()
