"""Body fit: the documented camera, and recovery of a known body's keypoints (synthetic)."""

import dataclasses

import numpy as np
import pytest
import torch

from garverse.body.fit import FitConfig, fit_body, fitting_camera
from garverse.body.keypoints import K, keypoints_from_vertices
from garverse.body.poses import JointLimits, sample_pose


def test_fitting_camera_projects_known_points():
    cam = fitting_camera(640, 480, 50.0)
    f = 320 / np.tan(np.deg2rad(25))
    assert cam.fx == pytest.approx(f)
    uv, z = cam.project(np.array([[0.0, 4.0, 0.0], [1.0, 4.0, 0.0], [0.0, 4.0, 1.0]]))
    np.testing.assert_allclose(z, 4.0)
    np.testing.assert_allclose(uv[0], [320, 240])
    np.testing.assert_allclose(uv[1], [320 + f / 4, 240])   # world +X is image right
    np.testing.assert_allclose(uv[2], [320, 240 - f / 4])   # world +Z is image up


@pytest.fixture(scope="module")
def synthetic(body):
    """A walking body 4 m in front of the fitting camera, rotated 20° about Z, its exact keypoints."""
    rng = np.random.default_rng(11)
    params = body.default_params(1)
    params.pose_rotvec[0] = torch.from_numpy(sample_pose(rng, body, "walking"))
    params.pose_rotvec[0, 0] = torch.tensor([0.0, 0.0, np.deg2rad(20)])
    params.translation[0] = torch.tensor([0.1, 4.0, 0.05])
    with torch.no_grad():
        st = body.forward(params)
        kp = keypoints_from_vertices(body, st.vertices_posed)[0].double().numpy()
    cam = fitting_camera(480, 640)
    uv, _ = cam.project(kp)
    kc = cam.world_to_camera_points(kp)
    vis = np.ones(23)
    vis[[K["left_small_toe"], K["right_small_toe"]]] = 0
    return uv, vis, kc - kc[[K["left_hip"], K["right_hip"]]].mean(0), st


def test_fit_recovers_known_keypoints(body, synthetic):
    uv, vis, kc, _ = synthetic
    cfg = dataclasses.replace(FitConfig(), iterations=40, shape_iterations=0)
    res = fit_body(body, uv, vis, kc, None, (480, 640), cfg)
    torso = np.linalg.norm(uv[K["left_shoulder"]] - uv[K["right_hip"]])
    err = np.linalg.norm(res.keypoints_uv - uv, axis=1)[vis > 0]
    assert np.median(err) < 0.05 * torso and err.max() < 0.15 * torso, err
    assert JointLimits.for_body(body).contains(res.params.pose_rotvec[0].numpy().astype(np.float64)
                                               * np.r_[0, np.ones(body.num_bones - 1)][:, None])
    assert res.unseen_keypoints == []
    assert res.vertices_world.shape == (body.num_vertices, 3)


def test_partial_view_reports_unseen(body, synthetic):
    uv, vis, kc, _ = synthetic
    vis = vis.copy()
    legs = [K[n] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
                           "right_heel", "left_big_toe", "right_big_toe")]
    vis[legs] = 0.0
    cfg = dataclasses.replace(FitConfig(), iterations=30, shape_iterations=0)
    res = fit_body(body, uv, vis, kc, None, (480, 640), cfg)
    assert set(res.unseen_keypoints) == {"left_knee", "right_knee", "left_ankle", "right_ankle",
                                         "left_heel", "right_heel", "left_big_toe", "right_big_toe"}
    seen = vis > 0
    torso = np.linalg.norm(uv[K["left_shoulder"]] - uv[K["right_hip"]])
    assert np.median(np.linalg.norm(res.keypoints_uv - uv, axis=1)[seen]) < 0.08 * torso


def test_min_rotation_takes_a_to_b_without_twist():
    from garverse.body.fit import min_rotation

    rng = np.random.default_rng(2)
    for a, b in [rng.normal(size=(2, 3)), (np.array([0, 0, 1.0]), np.array([0, 0, -1.0])),
                 (np.array([1.0, 0, 0]), np.array([1.0, 0, 0]))]:
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        r = min_rotation(a, b)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r @ a, b, atol=1e-12)
        axis = np.cross(a, b)
        if np.linalg.norm(axis) > 1e-9:  # swing only: the common normal stays put
            np.testing.assert_allclose(r @ axis, axis, atol=1e-12)
