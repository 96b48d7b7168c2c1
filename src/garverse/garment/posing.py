"""Putting a garment on a body: shape transfer, posing by transferred skinning, and collision
push-out. Shared by the dataset (``synth``), the calibration trainer and reconstruction, so it lives
below all of them.

A garment made on the mean rest body (the template, a style garment, a PCA sample) is carried to a
shaped, posed body by Eq. 2 with Eqs. 7-8 and 10 of the paper:

    M_D = LBS(G + B~_s(G, beta) + T; W~ = w(G) W)

(``garverse.garment.compose.compose_fine``), then points that ended inside the posed body are pushed
out (``resolve_collisions``).
"""

from __future__ import annotations

import numpy as np
import torch

from garverse.garment.bodyfit import BodyContext, mean_body_context
from garverse.garment.compose import compose_fine
from garverse.garment.layering import LAYER_MARGIN_M
from garverse.garment.program import enforce_clearance
from garverse.garment.skinning import SkinningTransfer, transfer_skinning

#: Clearance [m] kept from the skin when a garment is carried to a shaped rest body.
SHAPE_TRANSFER_CLEARANCE_M = 0.003
#: Margin [m] outside the posed body for garment points that ended inside it.
COLLISION_MARGIN_M = 0.003


def transfer_to_body(vertices_mean: np.ndarray, faces: np.ndarray, target: BodyContext,
                     smooth_iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Carry a garment from the mean body to a shaped rest body (Eq. 8: + w(G) B_s(beta)).

    Args:
        vertices_mean: (N, 3) float64 garment on the mean rest body, world metres.
        faces: (F, 3) int garment faces.
        target: the shaped rest body.
        smooth_iterations: diffusion of the transferred weights over the garment (0 = the paper's).
    Returns:
        (garment on the shaped rest body (N, 3) float64, its skinning weights W~ (N, J) float64).
    """
    mean = mean_body_context()
    tr = transfer_skinning(vertices_mean, faces, mean.vertices_rest, mean.skin_weights, smooth_iterations)
    shaped = vertices_mean + tr.transfer_displacement(target.vertices_rest - mean.vertices_rest)
    shaped = enforce_clearance(shaped, faces, target.vertices_rest, target.faces, SHAPE_TRANSFER_CLEARANCE_M,
                               rounds=2, smooth=0.2)
    return shaped, tr.skin_weights


def shape_to_body(vertices_mean: np.ndarray, faces: np.ndarray, ctx: BodyContext, smooth_iterations: int,
                  skinning: SkinningTransfer | None = None) -> tuple[np.ndarray, SkinningTransfer]:
    """G + B~_s(beta) (Eq. 8) of a mean-body garment, and the skinning transfer it used.

    Args: as :func:`pose_garment`'s. Returns:
        ((N, 3) float64 garment on the shaped rest body, not pushed out of it; the transfer, whose
        ``skin_weights`` are W~ of Eq. 10).
    """
    disp, tr = _shape_displacement(vertices_mean, faces, ctx, smooth_iterations, skinning)
    return np.asarray(vertices_mean, np.float64) + disp, tr


def _shape_displacement(vertices_mean, faces, ctx, smooth_iterations, skinning):
    mean = mean_body_context()
    tr = skinning if skinning is not None else transfer_skinning(vertices_mean, faces, mean.vertices_rest,
                                                                 mean.skin_weights, smooth_iterations)
    return tr.transfer_displacement(ctx.vertices_rest - mean.vertices_rest), tr


def pose_garment(vertices_mean: np.ndarray, faces: np.ndarray, ctx: BodyContext, bone_transforms: torch.Tensor,
                 offsets: np.ndarray | None, smooth_iterations: int,
                 skinning: SkinningTransfer | None = None) -> np.ndarray:
    """LBS(G + B~_s(beta) + T) of a mean-body garment with weights transferred from the body.

    Args:
        vertices_mean: (N, 3) garment on the mean rest body, world metres.
        faces: (F, 3) garment faces.
        ctx: the shaped rest body the garment is worn on.
        bone_transforms: (J, 4, 4) rest -> posed transforms of that body (``BodyState.bone_transforms[0]``).
        offsets: (N, 3) rest-space deformation offsets T (Eq. 3), or None for none.
        smooth_iterations: weight diffusion of the skinning transfer.
        skinning: that transfer when already computed for these vertices (saves its cost).
    Returns:
        (N, 3) float64 posed garment, world metres (not yet pushed out of the body).
    """
    shape_disp, tr = _shape_displacement(vertices_mean, faces, ctx, smooth_iterations, skinning)
    t = np.zeros_like(vertices_mean) if offsets is None else offsets
    return compose_fine(vertices_mean, shape_disp, t, tr.skin_weights, bone_transforms.double().numpy())


def resolve_collisions(vertices: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                       margin: float = COLLISION_MARGIN_M, faces: np.ndarray | None = None) -> np.ndarray:
    """Push garment vertices that ended inside the posed body onto its surface + ``margin`` (paper:
    collisions resolved at the end of the composition). With the garment's ``faces``, the faces
    that still dip into the body between their corners are lifted too
    (``geometry.collision.push_faces_out_of_body``): reconstruction passes them, so that the body
    does not show through a garment; the dataset (``synth``) does not, so that its data (and the
    shipped networks trained on it) stay as they were made.

    Known limit: where the posed body overlaps itself (a hand resting on the hip), a point pushed
    onto one part's surface can still be inside the other part; such points (a few per thousand
    in those poses) are left rather than moved centimetres away, which would tear spikes.
    """
    from garverse.geometry.collision import push_faces_out_of_body, push_out_of_body

    if faces is None:
        return push_out_of_body(vertices, body_vertices, body_faces, margin)
    return push_faces_out_of_body(vertices, faces, body_vertices, body_faces, margin)


#: Layering with the outer garment's faces: weight of a pushed vertex's own push against the
#: smoothness of the displacement along its edges (:func:`layer_over`).
LAYER_PUSH_WEIGHT = 10.0
#: ... and of a vertex not pushed staying where it is: the displacement spreads over about
#: 1 / sqrt(this) edges (3 edges, ~1-2 cm each on the templates) around the pushed ones.
LAYER_STAY_WEIGHT = 0.1


def _push_over(outer: np.ndarray, inner_vertices: np.ndarray, inner_faces: np.ndarray, margin: float,
               reach: float) -> np.ndarray:
    """The per-vertex rule of :func:`layer_over` (its first paragraph)."""
    import igl

    out = np.array(outer, dtype=np.float64, copy=True)
    v = np.ascontiguousarray(inner_vertices, dtype=np.float64)
    f = np.ascontiguousarray(inner_faces, dtype=np.int64)
    d2, face_idx, closest = igl.point_mesh_squared_distance(out, v, f)
    tri = v[f[np.asarray(face_idx, dtype=np.int64)]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    side = np.einsum("ij,ij->i", out - closest, n)
    move = (np.sqrt(np.asarray(d2)) < reach) & (side < margin)
    out[move] = closest[move] + margin * n[move]
    return out


def layer_over(outer_vertices: np.ndarray, inner_vertices: np.ndarray, inner_faces: np.ndarray,
               margin: float = LAYER_MARGIN_M, reach: float = 0.05,
               outer_faces: np.ndarray | None = None) -> np.ndarray:
    """Lay an outer garment over an inner one (coat over top, top over trousers).

    An open garment has no inside for a winding number, so the side is the closest inner face's:
    a point p within ``reach`` of the inner surface, whose closest inner point c has
    ``(p - c) . n_c < margin`` (n_c that face's outward normal), is moved to ``c + margin n_c``.
    Points farther than ``reach`` (across the body, e.g. a sleeve beside the trousers) are left.

    With ``outer_faces``, the outer garment moves as a sheet: the pushes d_i of that rule become
    targets of a smooth displacement D, the minimiser of

        sum_edges |D_i - D_j|^2 + sum_i w_i |D_i - d_i|^2,
        w_i = LAYER_PUSH_WEIGHT where i was pushed, LAYER_STAY_WEIGHT (d_i = 0) elsewhere

    (a screened Laplace equation, one sparse solve), and the rule is applied once more to what is
    still under the inner garment. Vertex by vertex, neighbours whose closest inner points lie on
    different folds were pushed to different places: a coat over a long dress tore at its front
    edges, and a top over a dress's neckline stood up in flaps (CCP val 0528, session 14). Over 24
    CCP train photos the sheet moved more of each outer garment than the rule, for slightly lower
    IoU, so reconstruction keeps the rule by default (docs/silhouette.md).

    Args:
        outer_vertices: (N, 3) posed outer garment, world metres.
        inner_vertices: (M, 3), inner_faces: (F, 3) posed inner garment (outward winding).
        outer_faces: (G, 3) the outer garment's faces, or None for the per-vertex rule alone.
    Returns:
        (N, 3) float64 outer garment vertices.
    """
    out = _push_over(outer_vertices, inner_vertices, inner_faces, margin, reach)
    if outer_faces is None:
        return out
    from garverse.geometry.topology import screened_smooth

    start = np.asarray(outer_vertices, dtype=np.float64)
    d = out - start
    pushed = np.any(d != 0.0, axis=1)
    if not pushed.any():
        return out
    w = np.where(pushed, LAYER_PUSH_WEIGHT, LAYER_STAY_WEIGHT)
    smooth = screened_smooth(d, np.asarray(outer_faces), w)
    return _push_over(start + smooth, inner_vertices, inner_faces, margin, reach)


def wear_in_order(posed: list[np.ndarray], faces: list[np.ndarray], layering: str = "vertex",
                  body: tuple[np.ndarray, np.ndarray] | None = None) -> list[np.ndarray]:
    """An outfit's posed garments, innermost first, each laid over those before it
    (:func:`layer_over`, per vertex or, ``layering="sheet"``, as a sheet over its own faces; or,
    ``layering="body"``, along the posed ``body``'s normals, ``garment.layering.wear_on_body``): the
    final (N_k, 3) float64 vertices of each garment, in the same order. The coarse and the fine
    level both wear their garments through this. ``body``: (vertices, faces) of the posed body,
    needed by "body"."""
    if layering not in ("vertex", "sheet", "body"):
        raise ValueError(f"layering must be 'vertex', 'sheet' or 'body', got {layering!r}")
    if layering == "body":
        if body is None:
            raise ValueError("layering 'body' needs the posed body (vertices, faces)")
        from garverse.garment.layering import wear_on_body

        return wear_on_body(posed, faces, body[0], body[1])
    worn: list[np.ndarray] = []
    for k, (x, f) in enumerate(zip(posed, faces)):
        x = np.asarray(x, dtype=np.float64)
        for j in range(k):
            x = layer_over(x, worn[j], faces[j], outer_faces=f if layering == "sheet" else None)
        worn.append(x)
    return worn
