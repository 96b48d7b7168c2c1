"""Reduced-rig kinematics (body.fit's fast path) against anny's full forward pass, and the joint
error metrics of the synthetic evaluation."""

import numpy as np
import pytest
import roma
import torch

from garverse.body import reduced_rig as rr
from garverse.body.fit import FIT_BONES
from garverse.evaluate.joints import mpjpe, pa_mpjpe, similarity_align
from garverse.body.keypoints import keypoint_weights

from conftest import ATOL_F32, ATOL_F64

#: float32 world coordinates of a ~1.8 m body up to ~3 m from the origin, after a chain of ~7
#: products and 13.7k-term sums (keypoint moments): round-off depends on the CPU's kernels
#: (4.1e-5 m measured on an AMD EPYC, 2e-5 m on an Intel Xeon). The exact identity is checked in
#: float64, where the bound is round-off of float64.
ATOL_POSED_M = {torch.float32: 1e-4, torch.float64: 1e-9}


@pytest.fixture(scope="module")
def rig(body):
    return rr.reduce_rig(body, FIT_BONES)


def _random_bodies(body, rig):
    gen = torch.Generator().manual_seed(3)
    params = body.default_params(2)
    params.phenotypes = torch.rand(2, 6, generator=gen, dtype=body.dtype)
    params.translation = torch.randn(2, 3, generator=gen, dtype=body.dtype)
    idx = list(rig.bone_indices)
    params.pose_rotvec[:, idx] = 0.6 * torch.randn(2, len(idx), 3, generator=gen, dtype=body.dtype)
    with torch.no_grad():
        state = body.forward(params)
        rest = body.rest_model(params.phenotypes)
    return params, state, rest


@pytest.fixture(scope="module")
def random_bodies(body, rig):
    return _random_bodies(body, rig)


def test_collapsed_weights(body, rig):
    assert rig.bone_indices[0] == 0 and rig.parents[0] == -1
    assert all(0 <= p < f for f, p in enumerate(rig.parents) if f > 0)  # parents come first
    torch.testing.assert_close(rig.weights.sum(1), torch.ones(body.num_vertices), atol=ATOL_F32, rtol=0)
    # a foot vertex's toe weights are folded into foot.L, its nearest moving ancestor
    toe = body.bone_index("toe1-1.L")
    v = int(torch.argmax(body.skin_weights[:, toe]))
    f = rig.bone_indices.index(body.bone_index("foot.L"))
    assert rig.weights[v, f] >= body.skin_weights[v, toe] - ATOL_F32


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_anny_forward(body, body64, dtype):
    body = body if dtype == torch.float32 else body64
    rig = rr.reduce_rig(body, FIT_BONES)
    params, state, rest = _random_bodies(body, rig)
    atol = ATOL_POSED_M[dtype]
    frames = rr.rest_frames(rig, rest["rest_bone_poses"])
    rot, trans = rr.bone_transforms(rig, frames, params.pose_rotvec[:, list(rig.bone_indices)],
                                    params.translation)
    v = rr.skin(rest["rest_vertices"], rig.weights, rot, trans)
    torch.testing.assert_close(v, state.vertices_posed, atol=atol, rtol=0)
    kw = keypoint_weights(body)
    m, s = rr.keypoint_moments(rr.keypoint_skin_weights(kw, rig.weights), rest["rest_vertices"])
    kp = rr.keypoints_from_moments(m, s, rot, trans)
    torch.testing.assert_close(kp, torch.einsum("kv,bvd->bkd", kw, state.vertices_posed), atol=atol, rtol=0)
    # batch == per sample
    rot1, trans1 = rr.bone_transforms(rig, rr.rest_frames(rig, rest["rest_bone_poses"][1:]),
                                      params.pose_rotvec[1:, list(rig.bone_indices)], params.translation[1:])
    tol = ATOL_F32 if dtype == torch.float32 else ATOL_F64
    torch.testing.assert_close(rot1[0], rot[1], atol=tol, rtol=0)
    torch.testing.assert_close(trans1[0], trans[1], atol=tol, rtol=0)


def test_zero_pose_is_rest_plus_translation(body, rig, random_bodies):
    _, _, rest = random_bodies
    t = torch.tensor([[0.1, -2.0, 0.3], [0.0, 0.0, 0.0]])
    rot, trans = rr.bone_transforms(rig, rr.rest_frames(rig, rest["rest_bone_poses"]),
                                    torch.zeros(2, rig.num_bones, 3), t)
    torch.testing.assert_close(rot, torch.eye(3).expand_as(rot), atol=ATOL_F32, rtol=0)
    torch.testing.assert_close(trans, t[:, None].expand_as(trans), atol=ATOL_F32, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rotvec_to_rotmat_matches_roma(dtype):
    gen = torch.Generator().manual_seed(0)
    r = torch.randn(50, 3, generator=gen, dtype=dtype) * 2.0
    r[0] = 0.0
    r[1] = 1e-7
    atol = ATOL_F32 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(rr.rotvec_to_rotmat(r), roma.rotvec_to_rotmat(r), atol=atol, rtol=0)


def test_gradcheck_chain(body, rig, random_bodies):
    _, _, rest = random_bodies
    fr = rr.rest_frames(rig, rest["rest_bone_poses"][:1])
    fr = rr.RestFrames(fr.heads.double(), fr.axes.double())
    gen = torch.Generator().manual_seed(1)
    a = (0.5 * torch.randn(1, rig.num_bones, 3, generator=gen, dtype=torch.float64)).requires_grad_(True)
    t = torch.randn(1, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, t: rr.bone_transforms(rig, fr, a, t), (a, t), atol=1e-6, fast_mode=True)


def test_joint_errors_hand_computed_and_invariant():
    rng = np.random.default_rng(5)
    true = rng.normal(size=(14, 3))
    assert mpjpe(true, true) == 0.0 and pa_mpjpe(true, true) < ATOL_F64
    # every joint 3 units off along x: MPJPE 3; root alignment removes a shared shift
    assert mpjpe(true + [3.0, 0, 0], true) == pytest.approx(3.0)
    assert mpjpe(true + [3.0, 0, 0], true, root=[0, 1]) == pytest.approx(0.0, abs=ATOL_F64)
    # a similarity (rotation, scale, shift) of the truth is undone by the Procrustes alignment
    rot = roma.rotvec_to_rotmat(torch.tensor([0.3, -1.1, 0.7], dtype=torch.float64)).numpy()
    moved = 1.7 * true @ rot.T + [0.5, -2.0, 1.0]
    np.testing.assert_allclose(similarity_align(moved, true), true, atol=1e-9)
    assert pa_mpjpe(moved, true) < 1e-9 and mpjpe(moved, true, root=[0]) > 0.1
    # a reflection is not a rotation: its error stays
    assert pa_mpjpe(true * [-1.0, 1, 1], true) > 0.1
