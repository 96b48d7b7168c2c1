"""Typed body parameters and states (anny body model; see garverse.body.anny_body).

All tensors are torch float32 unless stated, batched with a leading dimension B, world frame
(metres, Z-up, subject faces -Y, subject's left is +X; docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: anny phenotype parameters, each in [0, 1]; 0.5 everywhere is the mean body.
PHENOTYPE_LABELS: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")


@dataclass
class BodyParams:
    """Shape, pose and placement of a batch of bodies.

    Attributes:
        phenotypes: (B, 6) in [0, 1], order :data:`PHENOTYPE_LABELS`.
        pose_rotvec: (B, J, 3) per-bone local rotation vectors (radians, axis-angle) in anny's
            ``local-ref`` parameterisation; zeros = rest pose. Bone order = ``AnnyBody.bone_labels``.
        translation: (B, 3) world translation of the root, metres.
    """

    phenotypes: torch.Tensor
    pose_rotvec: torch.Tensor
    translation: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.phenotypes.shape[0])

    def to_dict(self) -> dict:
        return {
            "phenotype_labels": list(PHENOTYPE_LABELS),
            "phenotypes": self.phenotypes.detach().cpu().double().tolist(),
            "pose_rotvec": self.pose_rotvec.detach().cpu().double().tolist(),
            "translation": self.translation.detach().cpu().double().tolist(),
        }

    @staticmethod
    def from_dict(d: dict) -> "BodyParams":
        return BodyParams(
            torch.tensor(np.asarray(d["phenotypes"]), dtype=torch.float32),
            torch.tensor(np.asarray(d["pose_rotvec"]), dtype=torch.float32),
            torch.tensor(np.asarray(d["translation"]), dtype=torch.float32),
        )


@dataclass
class BodyState:
    """The result of evaluating the body model.

    Attributes:
        vertices_rest: (B, V, 3) shaped body in the rest pose (shape blend shapes applied).
        vertices_posed: (B, V, 3) posed body, world frame.
        joints_rest: (B, J, 3) bone heads in the rest pose.
        joints_posed: (B, J, 3) bone heads after posing.
        bone_transforms: (B, J, 4, 4) skinning transforms rest -> posed, so that
            x_posed = sum_j w_j * (bone_transforms[j] @ [x_rest, 1]).
    """

    vertices_rest: torch.Tensor
    vertices_posed: torch.Tensor
    joints_rest: torch.Tensor
    joints_posed: torch.Tensor
    bone_transforms: torch.Tensor
