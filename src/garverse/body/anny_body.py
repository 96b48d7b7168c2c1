"""Adapter over the anny body model (MakeHuman-based, Apache-2.0 / CC0; never SMPL).

anny is already Z-up in metres, so its frame *is* our world frame (docs/conventions.md): no
conversion happens here. The first ``anny.Anny()`` on a machine builds a ~800 MB cache in
``$ANNY_CACHE_DIR`` (~90 s); ``python -m garverse.body.cache`` does it once (CI calls it).
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import roma
import torch

from garverse.core.body import PHENOTYPE_LABELS, BodyParams, BodyState

logger = logging.getLogger(__name__)


@functools.lru_cache(maxsize=2)
def _load_anny(dtype: torch.dtype, device: str):
    import warp

    # anny initialises warp for its skinning kernels; keep warp's start-up banner out of our logs.
    warp.config.log_level = getattr(warp, "LOG_WARNING", 30)
    import anny  # heavy: imported where used

    model = anny.Anny(skinning_method="lbs").to(dtype=dtype, device=device)
    model.eval()
    return model


class AnnyBody:
    """Batched, differentiable body model in one dtype on one device (float32 on the CPU unless
    asked otherwise; float64 where results must not depend on the machine, e.g. template builds).

    One instance per (dtype, device) and process (``get_body()``); the anny module is shared.
    """

    def __init__(self, dtype: torch.dtype = torch.float32, device: str = "cpu") -> None:
        self.dtype = dtype
        self.device = torch.device(device)
        self.model = _load_anny(dtype, device)
        if tuple(self.model.phenotype_labels) != PHENOTYPE_LABELS:
            raise RuntimeError(f"unexpected anny phenotype labels {self.model.phenotype_labels}")
        self.bone_labels: list[str] = list(self.model.bone_labels)
        self.num_bones = len(self.bone_labels)
        self.faces = self.model.get_triangular_faces().cpu().numpy().astype(np.int64)
        self.bone_parents = [int(p) for p in self.model.bone_parents]
        w = torch.zeros(self.model.template_vertices.shape[0], self.num_bones, dtype=dtype, device=self.device)
        w.scatter_add_(1, self.model.vertex_bone_indices.long(), self.model.vertex_bone_weights.to(dtype))
        #: (V, J) dense skinning weights, rows sum to 1.
        self.skin_weights = w / w.sum(dim=1, keepdim=True).clamp_min(1e-12)

    @property
    def num_vertices(self) -> int:
        return int(self.skin_weights.shape[0])

    def bone_index(self, label: str) -> int:
        return self.bone_labels.index(label)

    def default_params(self, batch_size: int = 1) -> BodyParams:
        """Mean body (all phenotypes 0.5), rest pose, no translation."""
        kw = {"dtype": self.dtype, "device": self.device}
        return BodyParams(
            torch.full((batch_size, len(PHENOTYPE_LABELS)), 0.5, **kw),
            torch.zeros(batch_size, self.num_bones, 3, **kw),
            torch.zeros(batch_size, 3, **kw),
        )

    def rest_model(self, phenotypes: torch.Tensor) -> dict[str, torch.Tensor]:
        """anny's rest model of shapes (B, 6): a dict with "rest_vertices" (B, V, 3) and
        "rest_bone_poses" (B, J, 4, 4) (rest frame, metres), without posing."""
        # anny's internal steps of forward() (pinned anny==0.6.2), so that the rest model is
        # computed once per call instead of skinning twice.
        _, pheno, local, facial = self.model.get_tensor_inputs(None, phenotypes, None, None)
        coeffs = self.model._get_phenotype_blendshape_coefficients(pheno, local, facial)
        return self.model.get_rest_model(coeffs)

    def pose_to_delta_transforms(self, params: BodyParams, rest_bone_poses: torch.Tensor) -> torch.Tensor:
        """Our pose -> anny ``local-ref`` delta transforms (B, J, 4, 4).

        anny's identity deltas do not reproduce its bind (rest) mesh: the root is re-placed and
        bones keep reference orientations. We first compute the deltas ``D0`` that reproduce the
        rest mesh exactly (they depend on the shape), then apply our local rotations after them,
        ``D = D0 @ [R(rotvec) | 0]``, and add the root translation. So zero pose == rest mesh,
        exactly, for every shape.
        """
        b = params.pose_rotvec.shape[0]
        rest_bone_poses = rest_bone_poses.expand(b, -1, -1, -1)
        d0 = self.model.get_pose_parameterization(
            {"rest_bone_poses": rest_bone_poses, "bone_poses": rest_bone_poses}, "local-ref")
        rot = roma.rotvec_to_rotmat(params.pose_rotvec.reshape(-1, 3)).reshape(b, self.num_bones, 3, 3)
        m = torch.zeros(b, self.num_bones, 4, 4, dtype=rot.dtype)
        m[..., :3, :3] = rot
        m[..., 3, 3] = 1.0
        delta = d0 @ m
        trans = torch.zeros(b, self.num_bones, 4, 4, dtype=rot.dtype)
        trans[:, 0, :3, 3] = params.translation
        return delta + trans

    def forward(self, params: BodyParams) -> BodyState:
        """Evaluate shape and pose. Differentiable in all of ``params``."""
        b = params.batch_size
        rest = self.rest_model(params.phenotypes)
        rest_bone_poses = rest["rest_bone_poses"].expand(b, -1, -1, -1)
        delta = self.pose_to_delta_transforms(params, rest_bone_poses)
        bone_transforms, bone_poses = self.model.get_bone_transforms(delta, rest_bone_poses)
        vertices_rest = rest["rest_vertices"].expand(b, -1, -1)
        vertices_posed = lbs(vertices_rest, self.skin_weights, bone_transforms)
        return BodyState(
            vertices_rest=vertices_rest,
            vertices_posed=vertices_posed,
            joints_rest=rest_bone_poses[..., :3, 3],
            joints_posed=bone_poses[..., :3, 3],
            bone_transforms=bone_transforms,
        )


def blend_transforms(weights: torch.Tensor, bone_transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended transforms sum_j w_pj T_j.

    Args:
        weights: (N, J) or (B, N, J) skinning weights, rows summing to 1.
        bone_transforms: (B, J, 4, 4).
    Returns:
        (B, N, 4, 4).
    """
    if weights.dim() == 2:
        return torch.einsum("nj,bjik->bnik", weights, bone_transforms)
    return torch.einsum("bnj,bjik->bnik", weights, bone_transforms)


def lbs(points_rest: torch.Tensor, weights: torch.Tensor, bone_transforms: torch.Tensor) -> torch.Tensor:
    """Forward linear blend skinning of arbitrary points (paper Eq. 6 / Eq. 10).

    x_posed = (sum_j w_j T_j) [x_rest; 1].

    Args:
        points_rest: (B, N, 3) or (N, 3) points in the rest pose.
        weights: (N, J) or (B, N, J).
        bone_transforms: (B, J, 4, 4) rest -> posed (``BodyState.bone_transforms``).
    Returns:
        (B, N, 3) posed points.
    """
    if points_rest.dim() == 2:
        points_rest = points_rest.unsqueeze(0).expand(bone_transforms.shape[0], -1, -1)
    a = blend_transforms(weights, bone_transforms)
    return (a[..., :3, :3] @ points_rest.unsqueeze(-1)).squeeze(-1) + a[..., :3, 3]


def inverse_lbs(points_posed: torch.Tensor, weights: torch.Tensor, bone_transforms: torch.Tensor) -> torch.Tensor:
    """Inverse LBS: x_rest = (sum_j w_j T_j)^-1 [x_posed; 1] (paper Eq. 3's LBS^-1).

    Exact inverse of :func:`lbs` for the same per-point weights (the blended matrix is inverted,
    not the individual bone transforms, which would not be exact for blended weights).
    """
    if points_posed.dim() == 2:
        points_posed = points_posed.unsqueeze(0).expand(bone_transforms.shape[0], -1, -1)
    a = blend_transforms(weights, bone_transforms)
    lin = a[..., :3, :3]
    return torch.linalg.solve(lin, (points_posed - a[..., :3, 3]).unsqueeze(-1)).squeeze(-1)


@functools.lru_cache(maxsize=2)
def get_body(dtype: torch.dtype = torch.float32, device: str = "cpu") -> AnnyBody:
    """The process-wide body model of that dtype and device (loads anny on first use).
    Threads: ``garverse.core.compute``."""
    return AnnyBody(dtype, device)
