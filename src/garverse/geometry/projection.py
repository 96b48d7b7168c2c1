"""Pinhole projection in the OpenCV convention (docs/conventions.md), as one batched,
differentiable torch op.

``garverse.core.camera.PerspectiveCamera.project`` is the numpy reference for one camera; this op is
what fitting and training use (gradients flow to the points and, if they require grad, to the
extrinsics and intrinsics), for one camera or a batch of cameras.

    p_cam = R p_world + t,    u = fx * x / z + cx,    v = fy * y / z + cy
"""

from __future__ import annotations

import numpy as np
import torch


def camera_tensors(camera, dtype: torch.dtype = torch.float32,
                   device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``PerspectiveCamera`` -> (world_to_camera (4, 4), intrinsics (4,) = fx, fy, cx, cy) tensors."""
    w2c = torch.as_tensor(np.asarray(camera.world_to_camera), dtype=dtype, device=device)
    intr = torch.tensor([camera.fx, camera.fy, camera.cx, camera.cy], dtype=dtype, device=device)
    return w2c, intr


def project_points(points_world: torch.Tensor, world_to_camera: torch.Tensor, intrinsics: torch.Tensor,
                   min_depth_m: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points through pinhole cameras.

    Args:
        points_world: (..., N, 3) world points, metres.
        world_to_camera: (4, 4) or (..., 4, 4) rigid transforms, broadcast against the points'
            leading dimensions (one camera per batch entry).
        intrinsics: (4,) or (..., 4) fx, fy, cx, cy in pixels, broadcast likewise.
        min_depth_m: when given, depths are clamped to at least this before the division (points
            behind or at the camera then project far out instead of giving inf / NaN gradients);
            when None, the division is exact (as the numpy reference).
    Returns:
        (uv (..., N, 2) pixels, points_camera (..., N, 3) metres, unclamped).
    """
    pts = torch.as_tensor(points_world)
    w2c = torch.as_tensor(world_to_camera, dtype=pts.dtype, device=pts.device)
    intr = torch.as_tensor(intrinsics, dtype=pts.dtype, device=pts.device)
    rot, trans = w2c[..., :3, :3], w2c[..., :3, 3]
    pc = pts @ rot.transpose(-1, -2) + trans.unsqueeze(-2)
    z = pc[..., 2] if min_depth_m is None else pc[..., 2].clamp_min(min_depth_m)
    fx, fy, cx, cy = (intr[..., i, None] for i in range(4))
    uv = torch.stack([fx * pc[..., 0] / z + cx, fy * pc[..., 1] / z + cy], dim=-1)
    return uv, pc
