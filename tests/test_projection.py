"""The one pinhole projection op (geometry.projection) against the numpy reference
``PerspectiveCamera.project``: values, batching, gradients, depth clamping."""

import numpy as np
import pytest
import torch

from garverse.core.camera import PerspectiveCamera
from garverse.geometry.projection import camera_tensors, project_points


def _camera(rng, width=320, height=240):
    eye = rng.normal(size=3) * 2.0 + np.array([0.0, -3.0, 1.0])
    return PerspectiveCamera.look_at(eye, rng.normal(size=3) * 0.1, np.array([0.0, 0.0, 1.0]),
                                     rng.uniform(30, 60), width, height)


def test_matches_the_numpy_reference(rng):
    cams = [_camera(rng) for _ in range(3)]
    pts = rng.normal(size=(3, 50, 3)) * 0.5
    w2c = torch.stack([camera_tensors(c, torch.float64)[0] for c in cams])
    intr = torch.stack([camera_tensors(c, torch.float64)[1] for c in cams])
    uv, pc = project_points(torch.as_tensor(pts), w2c, intr)
    for b, cam in enumerate(cams):
        ref_uv, ref_z = cam.project(pts[b])
        np.testing.assert_allclose(uv[b].numpy(), ref_uv, rtol=0, atol=1e-9)
        np.testing.assert_allclose(pc[b, :, 2].numpy(), ref_z, rtol=0, atol=1e-12)
        # one camera for the whole batch is the same as that camera per entry
        uv1, _ = project_points(torch.as_tensor(pts[b]), *camera_tensors(cam, torch.float64))
        np.testing.assert_allclose(uv1.numpy(), uv[b].numpy(), rtol=0, atol=1e-12)


def test_hand_computed_point():
    # identity extrinsics: (0.2, -0.1, 2) -> u = 100 * 0.1 + 50, v = 200 * -0.05 + 40
    cam = PerspectiveCamera(100.0, 200.0, 50.0, 40.0, 100, 80, np.eye(4))
    uv, _ = project_points(torch.tensor([[0.2, -0.1, 2.0]], dtype=torch.float64), *camera_tensors(cam, torch.float64))
    np.testing.assert_allclose(uv.numpy(), [[60.0, 30.0]], atol=1e-12)


def test_gradients_against_finite_differences(rng):
    cam = _camera(rng)
    w2c, intr = camera_tensors(cam, torch.float64)
    intr.requires_grad_(True)
    pts = torch.as_tensor(rng.normal(size=(6, 3)) * 0.3, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, k: project_points(p, w2c, k)[0], (pts, intr))


def test_depth_clamp_keeps_points_behind_the_camera_finite():
    cam = PerspectiveCamera(100.0, 100.0, 50.0, 50.0, 100, 100, np.eye(4))
    pts = torch.tensor([[0.1, 0.1, -1.0], [0.1, 0.1, 0.0], [0.1, 0.1, 1.0]], requires_grad=True)
    uv, pc = project_points(pts, *camera_tensors(cam), min_depth_m=1e-3)
    assert torch.isfinite(uv).all()
    uv.sum().backward()
    assert torch.isfinite(pts.grad).all()
    np.testing.assert_allclose(pc[:, 2].detach().numpy(), [-1.0, 0.0, 1.0])  # depths are returned unclamped
    assert uv[2, 0].item() == pytest.approx(60.0)
