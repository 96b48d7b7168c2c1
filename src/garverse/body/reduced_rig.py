"""Forward kinematics and skinning restricted to the bones a fit moves (speed of ``body.fit``).

anny's own chain evaluates 104 bones through 4x4 products per depth level (~30-45 ms per optimiser
step with autograd, 1 thread). A fit rotates only ~20 bones; every other bone keeps its rest
rotation, so its skinning transform equals that of its nearest moving ancestor. Collapsing the
skinning weights onto the moving bones therefore reproduces ``AnnyBody.forward`` exactly (to float
round-off) with a chain of ~20 3x3 products.

Per bone (derived from ``anny.utils.kinematics.forward_kinematic``, 'local-ref', and our
``AnnyBody.pose_to_delta_transforms`` = D0 @ [R|0]): with P_j = [Q_j | h_j] the rest bone pose and
U_j anny's reference orientation, a local rotation R_j acts in world axes as

    G_j = A_j R_j A_j^T,  A_j = Q_j U_j^T   (the root: G_0 = R_0),

about the rest head h_j, so the skinning transforms chain as

    T_j = T_parent(j) [G_j | h_j - G_j h_j],  T_0 = [G_0 | h_0 + t - G_0 h_0]   (t: translation).

Regressed keypoints are linear in the posed vertices and LBS is linear in the transforms, so
keypoints k = sum_f G_f m_kf + s_kf (translation of T_f) with m_kf = sum_n K_kn w_nf x_n and
s_kf = sum_n K_kn w_nf precomputed from the rest vertices: the 8.8k vertices the COCO regressor
reads never need skinning. :func:`garverse.body.anny_body.lbs` over the full mesh is the slow
reference these are tested against (tests/test_reduced_rig.py).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ReducedRig:
    """The moving bones of a fit and the skinning weights collapsed onto them.

    Attributes:
        bone_indices: (F,) anny bone indices of the moving bones, root first, parents before
            children.
        parents: (F,) index *into bone_indices* of each bone's nearest moving ancestor (-1: root).
        weights: (V, F) float32 collapsed skinning weights of every vertex (rows sum to 1).
        reference_orientations: (F, 3, 3) anny's reference bone orientations U_j.
    """

    bone_indices: tuple[int, ...]
    parents: tuple[int, ...]
    weights: torch.Tensor
    reference_orientations: torch.Tensor

    @property
    def num_bones(self) -> int:
        return len(self.bone_indices)


def reduce_rig(body, moving_bone_labels) -> ReducedRig:
    """Collapse ``body``'s skinning onto ``moving_bone_labels`` (the root is always added)."""
    moving = sorted({0, *(body.bone_index(b) for b in moving_bone_labels)})
    pos = {j: i for i, j in enumerate(moving)}
    owner = []  # nearest moving ancestor-or-self of every anny bone
    for j in range(body.num_bones):
        a = j
        while a not in pos:
            a = body.bone_parents[a]
        owner.append(pos[a])
    parents = []
    for j in moving:
        if j == 0:
            parents.append(-1)
            continue
        a = body.bone_parents[j]
        while a not in pos:
            a = body.bone_parents[a]
        parents.append(pos[a])
    collapse = torch.zeros(body.num_bones, len(moving), dtype=body.skin_weights.dtype)
    collapse[torch.arange(body.num_bones), torch.tensor(owner)] = 1.0
    weights = body.skin_weights @ collapse
    ref = body.model.reference_bone_orientations[moving].to(body.skin_weights.dtype)
    return ReducedRig(tuple(moving), tuple(parents), weights, ref)


@dataclass(frozen=True)
class RestFrames:
    """Per-shape constants of the chain: heads h_j (B, F, 3) and axes A_j = Q_j U_j^T (B, F, 3, 3)."""

    heads: torch.Tensor
    axes: torch.Tensor


def rest_frames(rig: ReducedRig, rest_bone_poses: torch.Tensor) -> RestFrames:
    """From anny rest bone poses (B or 1, J, 4, 4) (``AnnyBody.rest_model``); differentiable."""
    sel = rest_bone_poses[:, list(rig.bone_indices)]
    axes = sel[..., :3, :3] @ rig.reference_orientations.transpose(-1, -2)
    return RestFrames(sel[..., :3, 3], axes)


def bone_transforms(rig: ReducedRig, frames: RestFrames, rotvec_local: torch.Tensor,
                    translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Skinning transforms of the moving bones, rest -> posed (see the module docstring).

    Args:
        frames: :func:`rest_frames` of the body's shape.
        rotvec_local: (B, F, 3) local rotation vectors of the moving bones (``BodyParams``
            convention), radians.
        translation: (B, 3) root translation, metres.
    Returns:
        rotations (B, F, 3, 3) and translations (B, F, 3): x_posed = R x_rest + t per bone.
    """
    b = rotvec_local.shape[0]
    rot_local = rotvec_to_rotmat(rotvec_local)
    levels = _levels(rig.parents)
    a = frames.axes
    g = a @ rot_local @ a.transpose(-1, -2)               # G_j = A_j R_j A_j^T
    g = torch.cat([rot_local[:, :1], g[:, 1:]], dim=1)   # the root: G_0 = R_0
    heads = frames.heads.expand(b, -1, -1)
    local_t = heads - (g @ heads.unsqueeze(-1)).squeeze(-1)
    # the chain T_j = T_p [G_j | h_j - G_j h_j], one batched product per depth level, bones sorted
    # by depth so that each level is a contiguous block and its parents lie in the previous one
    # (autograd-node overhead, not arithmetic, dominates at F ~ 20)
    g_lv = torch.split(g[:, levels.order], levels.sizes, dim=1)
    t_lv = torch.split(local_t[:, levels.order], levels.sizes, dim=1)
    rots, trans = [g_lv[0]], [t_lv[0] + translation[:, None]]
    for lv in range(1, len(levels.sizes)):
        pick = levels.parent_in_previous[lv - 1]
        r_p, t_p = rots[-1][:, pick], trans[-1][:, pick]
        rots.append(r_p @ g_lv[lv])
        trans.append((r_p @ t_lv[lv].unsqueeze(-1)).squeeze(-1) + t_p)
    return torch.cat(rots, 1)[:, levels.inverse], torch.cat(trans, 1)[:, levels.inverse]


def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, (..., 3) radians -> (..., 3, 3); smooth at 0 (roma's, in fewer ops).

    R = I + (sin t / t) [r]x + ((1 - cos t) / t^2) [r]x^2 with t = |r|; the coefficients use
    t^2 + eps so that the gradient at r = 0 exists (error ~ eps, below float32 round-off).
    """
    t2 = (rotvec * rotvec).sum(-1, keepdim=True) + 1e-12
    t = t2.sqrt()
    c1 = (torch.sin(t) / t)[..., None]
    c2 = ((1 - torch.cos(t)) / t2)[..., None]
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype)
    return eye + c1 * k + c2 * (k @ k)


@dataclass(frozen=True)
class _Levels:
    order: list[int]                     # bones sorted by depth (root first)
    sizes: list[int]                     # bones per depth level
    parent_in_previous: list[list[int]]  # per level >= 1: each bone's parent's position in the level above
    inverse: list[int]                   # sorted position of each bone


@functools.lru_cache(maxsize=8)
def _levels(parents: tuple[int, ...]) -> _Levels:
    depth = [0] * len(parents)
    for f, p in enumerate(parents):
        depth[f] = 0 if p < 0 else depth[p] + 1
    per_level = [[f for f in range(len(parents)) if depth[f] == d] for d in range(max(depth) + 1)]
    order = [f for lv in per_level for f in lv]
    parent_in_previous = [[per_level[d - 1].index(parents[f]) for f in per_level[d]]
                          for d in range(1, len(per_level))]
    return _Levels(order, [len(lv) for lv in per_level], parent_in_previous,
                   [order.index(f) for f in range(len(parents))])


def skin(vertices_rest: torch.Tensor, weights: torch.Tensor, rotations: torch.Tensor,
         translations: torch.Tensor) -> torch.Tensor:
    """LBS with the moving bones: x = sum_f w_f (R_f x_rest + t_f).

    Args:
        vertices_rest: (B or 1, N, 3). weights: (N, F). rotations: (B, F, 3, 3). translations: (B, F, 3).
    Returns:
        (B, N, 3).
    """
    b = rotations.shape[0]
    blend = torch.einsum("nf,bfk->bnk", weights, torch.cat([rotations.reshape(b, -1, 9), translations], -1))
    r = blend[..., :9].reshape(b, -1, 3, 3)
    return (r @ vertices_rest.unsqueeze(-1)).squeeze(-1) + blend[..., 9:]


def keypoint_skin_weights(keypoint_weights: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(K, F, V) products K_kn w_nf of the regressor and the collapsed skinning weights."""
    return keypoint_weights[:, None, :] * weights.T[None]


def keypoint_moments(keypoint_skin: torch.Tensor, vertices_rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Moments that make regressed keypoints a function of the bone transforms only.

    Args:
        keypoint_skin: (K, F, V) from :func:`keypoint_skin_weights` (V may be any vertex subset, the
            same as ``vertices_rest``'s, holding the regressor's support).
        vertices_rest: (B or 1, V, 3).
    Returns:
        m (B, K, F, 3) = sum_n K_kn w_nf x_n and s (K, F) = sum_n K_kn w_nf.
    """
    k, f, v = keypoint_skin.shape
    m = (keypoint_skin.reshape(k * f, v) @ vertices_rest).reshape(-1, k, f, 3)
    return m, keypoint_skin.sum(-1)


def keypoints_from_moments(m: torch.Tensor, s: torch.Tensor, rotations: torch.Tensor,
                           translations: torch.Tensor) -> torch.Tensor:
    """Regressed keypoints (B, K, 3) = sum_f R_f m_kf + s_kf t_f (exactly K @ LBS(x))."""
    return torch.einsum("bfij,bkfj->bki", rotations, m) + torch.einsum("kf,bfi->bki", s, translations)
