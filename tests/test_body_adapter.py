"""The anny adapter: zero pose is the rest mesh, LBS matches anny, LBS^-1(LBS(x)) = x, gradients."""

import numpy as np
import torch

from garverse.body.anny_body import inverse_lbs, lbs
from garverse.core.body import BodyParams

from conftest import ATOL_F32


def _params(body, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = body.default_params(b)
    p.phenotypes = torch.rand(b, 6, generator=g) * 0.6 + 0.2
    p.pose_rotvec = (torch.rand(b, body.num_bones, 3, generator=g) - 0.5) * 0.4
    p.translation = torch.rand(b, 3, generator=g) * 0.2
    return p


def test_zero_pose_reproduces_rest_mesh_for_any_shape(body):
    p = _params(body)
    p.pose_rotvec.zero_()
    p.translation.zero_()
    s = body.forward(p)
    assert torch.allclose(s.vertices_posed, s.vertices_rest, atol=ATOL_F32)
    assert torch.allclose(s.bone_transforms, torch.eye(4).expand_as(s.bone_transforms), atol=ATOL_F32)
    # Different shapes really are different bodies.
    assert (s.vertices_rest[0] - s.vertices_rest[1]).abs().max() > 0.01


def test_posed_vertices_match_anny_own_forward(body):
    p = _params(body)
    s = body.forward(p)
    rest = body.rest_model(p.phenotypes)
    delta = body.pose_to_delta_transforms(p, rest["rest_bone_poses"])
    ref = body.model(pose_parameters=delta, phenotype_kwargs=p.phenotypes)["vertices"]
    assert torch.allclose(s.vertices_posed, ref, atol=1e-5)


def test_translation_moves_the_whole_body(body):
    p = body.default_params(1)
    s0 = body.forward(p)
    p.translation[0] = torch.tensor([0.1, -0.2, 0.3])
    s1 = body.forward(p)
    assert torch.allclose(s1.vertices_posed - s0.vertices_posed, p.translation[0].expand(1, body.num_vertices, 3), atol=ATOL_F32)


def test_batch_equals_per_sample(body):
    p = _params(body, b=2)
    s = body.forward(p)
    for i in range(2):
        pi = BodyParams(p.phenotypes[i:i + 1], p.pose_rotvec[i:i + 1], p.translation[i:i + 1])
        si = body.forward(pi)
        assert torch.allclose(si.vertices_posed[0], s.vertices_posed[i], atol=ATOL_F32)


def test_skin_weights_rows_sum_to_one(body):
    w = body.skin_weights
    assert w.shape == (body.num_vertices, body.num_bones)
    assert torch.allclose(w.sum(1), torch.ones(body.num_vertices), atol=1e-5)
    assert (w >= 0).all()


def test_inverse_lbs_inverts_lbs_for_arbitrary_points(body):
    p = _params(body, b=2)
    s = body.forward(p)
    rng = np.random.default_rng(0)
    pts = torch.tensor(rng.uniform(-0.5, 0.5, (500, 3)), dtype=torch.float32)
    w = torch.tensor(rng.dirichlet(np.ones(body.num_bones) * 0.1, size=500), dtype=torch.float32)
    posed = lbs(pts, w, s.bone_transforms)
    back = inverse_lbs(posed, w, s.bone_transforms)
    assert torch.allclose(back, pts.expand(2, -1, -1), atol=1e-4)


def test_lbs_hand_computed_single_bone():
    # One bone rotating 90 deg about Z and translating by (1, 0, 0): x=(1,0,0) -> (1,1,0).
    t = torch.eye(4, dtype=torch.float64)[None, None].repeat(1, 2, 1, 1)
    t[0, 1, :3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    t[0, 1, :3, 3] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    x = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    w_full = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(lbs(x, w_full, t)[0], torch.tensor([[1.0, 1.0, 0.0]], dtype=torch.float64))
    # Half weights blend the matrices: 0.5*(x) + 0.5*(R x + t) = (1, 0.5, 0).
    w_half = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    assert torch.allclose(lbs(x, w_half, t)[0], torch.tensor([[1.0, 0.5, 0.0]], dtype=torch.float64))


def test_lbs_and_inverse_gradcheck_float64():
    g = torch.Generator().manual_seed(3)
    t = torch.eye(4, dtype=torch.float64)[None, None].repeat(1, 3, 1, 1)
    t[0, :, :3, :3] += 0.1 * torch.randn(3, 3, 3, generator=g, dtype=torch.float64)
    t[0, :, :3, 3] = torch.randn(3, 3, generator=g, dtype=torch.float64)
    x = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.softmax(torch.randn(4, 3, generator=g, dtype=torch.float64), dim=1).requires_grad_(True)
    tt = t.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: lbs(a, b, c), (x, w, tt))
    assert torch.autograd.gradcheck(lambda a, b, c: inverse_lbs(a, b, c), (x, w, tt))


def test_forward_is_differentiable_in_shape_and_pose(body):
    p = body.default_params(1)
    p.phenotypes.requires_grad_(True)
    p.pose_rotvec.requires_grad_(True)
    s = body.forward(p)
    s.vertices_posed[0, :, 2].sum().backward()
    assert p.phenotypes.grad.abs().sum() > 0
    assert p.pose_rotvec.grad.abs().sum() > 0
