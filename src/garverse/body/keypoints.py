"""Body keypoints regressed from anny vertices, and their correspondence to MediaPipe landmarks.

``anny.KeypointsRegressor.coco`` gives 23 keypoints (17 COCO + big/small toes and heels) as fixed
linear combinations of the posed vertices (differentiable).
"""

from __future__ import annotations

import functools

import torch

#: anny / COCO keypoint labels in regressor order.
COCO23_LABELS: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
    "right_knee", "left_ankle", "right_ankle", "left_big_toe", "right_big_toe", "left_small_toe",
    "right_small_toe", "left_heel", "right_heel",
)
COCO17_LABELS = COCO23_LABELS[:17]
K = {name: i for i, name in enumerate(COCO23_LABELS)}


def mirror_label(name: str) -> str:
    """The left/right partner of a keypoint or landmark name ("left_knee" <-> "right_knee";
    unsided names such as "nose" are their own partner)."""
    return name.replace("left", "\0").replace("right", "left").replace("\0", "right")


#: COCO-17 index of each keypoint's left/right partner.
COCO17_MIRROR: tuple[int, ...] = tuple(COCO17_LABELS.index(mirror_label(n)) for n in COCO17_LABELS)

@functools.lru_cache(maxsize=2)
def _regressor(model_id: int, model, dtype: torch.dtype):
    import anny

    reg = anny.KeypointsRegressor.coco(model)
    if tuple(reg.labels) != COCO23_LABELS:
        raise RuntimeError(f"unexpected anny COCO keypoint labels {reg.labels}")
    return reg.regression_weights.to(dtype)


def keypoint_weights(body) -> torch.Tensor:
    """(23, V) regression weights in the body's dtype (rows sum to 1)."""
    return _regressor(id(body.model), body.model, body.dtype)


def keypoints_from_vertices(body, vertices: torch.Tensor) -> torch.Tensor:
    """(B, V, 3) posed vertices -> (B, 23, 3) keypoints, same frame and units."""
    return torch.einsum("kv,bvd->bkd", keypoint_weights(body), vertices)

