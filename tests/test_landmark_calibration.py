"""MediaPipe-landmark offsets on anny: the model's identity, recovery of known offsets, the fit's use."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from garverse.body import reduced_rig
from garverse.body.fit import FitConfig, prepared_fit, fit_body, fitting_camera
from garverse.body.keypoints import K, keypoint_weights, keypoints_from_vertices
from garverse.body.poses import sample_pose
from garverse.core.camera import PerspectiveCamera
from garverse.body.keypoints import COCO17_MIRROR
from garverse.body.landmark_offsets import (CalibrationData, fit_landmark_offsets, keypoint_rotation_weights,
                                            landmark_offset_residuals, load_landmark_offsets, project, save_offsets,
                                            torso_size_px)
from garverse.train.landmark_calibration import make_view

UNSEEN = [K["left_small_toe"], K["right_small_toe"]]


def _posed(body, rng, kind=None, only_fitted_bones=False):
    params = body.default_params(1)
    params.pose_rotvec[0] = torch.from_numpy(sample_pose(rng, body, kind))
    if only_fitted_bones:  # what the fit's reduced rig can move
        keep = torch.zeros(body.num_bones, dtype=torch.bool)
        keep[list(prepared_fit(body).rig.bone_indices)] = True
        params.pose_rotvec[0, ~keep] = 0.0
    with torch.no_grad():
        st = body.forward(params)
    kp = keypoints_from_vertices(body, st.vertices_posed)[0].double().numpy()
    rot = np.einsum("kj,jab->kab", keypoint_rotation_weights(body), st.bone_transforms[0, :, :3, :3].double().numpy())
    return params, st, kp, rot


def test_offset_model_is_the_regressor_on_shifted_rest_vertices(body):
    """x_k + (sum_j w_kj R_j) o_k == K_k LBS(X + o_k) (full anny) == the fit's shifted moments."""
    rng = np.random.default_rng(3)
    params, st, kp, rot = _posed(body, rng, "walking", only_fitted_bones=True)
    o = rng.normal(0.0, 0.02, (23, 3))
    model = kp + np.einsum("kij,kj->ki", rot, o)
    kw = keypoint_weights(body).double()
    w = body.skin_weights.double()
    t = st.bone_transforms[0].double()
    for k in (K["nose"], K["left_shoulder"], K["right_hip"], K["left_ankle"]):
        x = st.vertices_rest[0].double() + torch.as_tensor(o[k])
        blended = torch.einsum("vj,jab->vab", w, t)
        posed = (blended[:, :3, :3] @ x[:, :, None])[..., 0] + blended[:, :3, 3]
        np.testing.assert_allclose((kw[k] @ posed).numpy(), model[k], atol=1e-5)
    # the reduced rig of the fit, moments shifted by s_kf o_k
    prep = prepared_fit(body)
    rig = prep.rig
    local = params.pose_rotvec[:, list(rig.bone_indices)]
    r, tr = reduced_rig.bone_transforms(rig, prep.mean_frames, local, params.translation)
    m, s = prep.moments(prep.mean_rest["rest_vertices"])
    m = m + s[None, :, :, None] * torch.as_tensor(o, dtype=torch.float32)[None, :, None, :]
    fit_side = reduced_rig.keypoints_from_moments(m, s, r, tr)[0].double().numpy()
    np.testing.assert_allclose(fit_side, model, atol=2e-5)


def _calibration_data(body, o_true, num_views, seed):
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(num_views):
        _, _, kp, rot = _posed(body, rng)
        az = rng.uniform(-1.0, 1.0)
        cam = PerspectiveCamera.look_at(np.array([3 * np.sin(az), -3 * np.cos(az), 1.0]), np.array([0, 0, 0.9]),
                                        np.array([0, 0, 1.0]), 40.0, 512, 512)
        rows.append((kp, rot, cam.world_to_camera, np.array([cam.fx, cam.fy, cam.cx, cam.cy])))
    kp, rot, w2c, intr = (np.stack(c) for c in zip(*rows))
    uv = project(kp + np.einsum("nkij,kj->nki", rot, o_true), w2c, intr)
    vis = np.ones(kp.shape[:2])
    vis[:, UNSEEN] = 0.0
    return CalibrationData(kp, rot, w2c, intr, uv, vis, torso_size_px(project(kp, w2c, intr)[:, :17]))


def test_fit_landmark_offsets_recovers_known_offsets(body):
    o_true = np.random.default_rng(0).normal(0.0, 0.015, (23, 3))
    data = _calibration_data(body, o_true, 8, seed=1)
    o = fit_landmark_offsets(data)
    seen = np.ones(23, bool)
    seen[UNSEEN] = False
    assert np.abs(o - o_true)[seen].max() < 1e-3  # metres
    np.testing.assert_array_equal(o[UNSEEN], 0.0)  # never observed -> zero
    assert np.nanmax(landmark_offset_residuals(data, o)) < 1e-3
    assert np.nanmean(landmark_offset_residuals(data, np.zeros_like(o))) > 0.01


def test_fit_uses_offsets(body):
    """Landmarks drawn with known offsets: the fit told the offsets recovers anny's own keypoints
    better than a fit that takes the landmarks for them."""
    rng = np.random.default_rng(5)
    params, _, kp, rot = _posed(body, rng, "walking")
    params.translation[0] = torch.tensor([0.0, 4.0, 0.0])
    kp = kp + params.translation[0].double().numpy()
    o = np.zeros((23, 3))
    o[[K["left_shoulder"], K["right_shoulder"]], 0] = [0.03, -0.03]  # landmarks 3 cm outside
    o[[K["left_hip"], K["right_hip"]], 2] = -0.03                     # and 3 cm lower
    cam = fitting_camera(480, 640)
    uv = cam.project(kp + np.einsum("kij,kj->ki", rot, o))[0]
    kc = cam.world_to_camera_points(kp)
    vis = np.ones(23)
    vis[UNSEEN] = 0
    cfg = dataclasses.replace(FitConfig(), iterations=40, shape_iterations=0)
    truth = cam.project(kp)[0]
    err = {}
    for name, off in (("with", o), ("without", None)):
        res = fit_body(body, uv, vis, kc, None, (480, 640), cfg, landmark_offsets=off)
        sel = [K[n] for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
        err[name] = np.linalg.norm(res.keypoints_uv[sel] - truth[sel], axis=1).mean()
    assert err["with"] < 0.5 * err["without"], err
    with pytest.raises(ValueError, match="landmark_offsets"):
        fit_body(body, uv, vis, kc, None, (480, 640), cfg, landmark_offsets=np.zeros((17, 3)))


def test_shipped_offsets_load_and_are_small():
    o = load_landmark_offsets()
    assert o.shape == (23, 3) and np.isfinite(o).all()
    assert np.abs(o).max() < 0.05  # a few centimetres at most: the same points, another convention
    np.testing.assert_array_equal(o[UNSEEN], 0.0)


def test_load_rejects_bad_files(tmp_path):
    save_offsets(tmp_path / "ok.json", np.zeros((23, 3)), {"note": "test"})
    assert load_landmark_offsets(tmp_path / "ok.json").shape == (23, 3)
    d = json.loads((tmp_path / "ok.json").read_text())
    d["offsets_m"] = d["offsets_m"][:5]
    (tmp_path / "short.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"\(23, 3\)"):
        load_landmark_offsets(tmp_path / "short.json")
    d["schema_version"] = 99
    (tmp_path / "schema.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="schema"):
        load_landmark_offsets(tmp_path / "schema.json")


def test_mirror_table_swaps_left_and_right():
    from garverse.body.keypoints import COCO17_LABELS

    for i, j in enumerate(COCO17_MIRROR):
        a, b = COCO17_LABELS[i], COCO17_LABELS[j]
        assert a == b == "nose" or a.replace("left", "right") == b or a.replace("right", "left") == b


def test_make_view_record():
    """A rendered calibration view of a clearly visible person (seed 7, view 0: a front-facing
    person in trousers; MediaPipe reads all 17 COCO keypoints): usable, its record consistent with its
    camera, and MediaPipe's landmarks near the true keypoints (median 0.033 torso measured; a view
    where the detector found someone else or swapped sides would be far off)."""
    r = make_view(seed=7, index=0, image_size=256)
    assert r["status"] == "ok"
    assert r["keypoints_world"].shape == (23, 3) and r["keypoint_rotations"].shape == (23, 3, 3)
    # the rotations are blends of rotations: close to orthonormal for keypoints on one bone
    nose = r["keypoint_rotations"][K["nose"]]
    np.testing.assert_allclose(nose @ nose.T, np.eye(3), atol=0.05)
    true_uv = project(r["keypoints_world"][None], r["world_to_camera"][None], r["intrinsics"][None])[0]
    assert r["torso_px"] == pytest.approx(float(torso_size_px(true_uv[:17])))
    assert r["landmarks_uv"].shape == (23, 2) and r["torso_px"] > 30
    seen = r["visibility"][:17] >= 0.5
    assert seen.sum() >= 12
    err = np.linalg.norm(r["landmarks_uv"][:17] - true_uv[:17], axis=1)[seen] / r["torso_px"]
    assert np.median(err) < 0.1
