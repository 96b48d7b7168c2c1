"""Torch mesh losses against brute-force references, rest-shape and rigid-motion properties,
float64 gradcheck, and area-uniform sampling."""

import numpy as np
import pytest
import torch

from garverse.evaluate.fixtures import plane_patch, sphere_mesh
from garverse.geometry.losses import MeshRegularizer, chamfer_loss, interior_edge_face_pairs
from garverse.geometry.sampling import resample_polyline, sample_surface
from garverse.geometry.topology import unique_edges


def test_chamfer_matches_cdist_value_and_gradient(rng):
    x0 = torch.as_tensor(rng.normal(size=(300, 3)))
    y = torch.as_tensor(rng.normal(size=(200, 3)))
    x = x0.clone().requires_grad_(True)
    a, b = chamfer_loss(x, y)
    (a + 2 * b).backward()
    xr = x0.clone().requires_grad_(True)
    d = torch.cdist(xr, y) ** 2
    ref = d.min(1).values.mean() + 2 * d.min(0).values.mean()
    ref.backward()
    assert float((a + 2 * b).detach()) == pytest.approx(float(ref.detach()), rel=1e-12)
    torch.testing.assert_close(x.grad, xr.grad, rtol=1e-10, atol=1e-12)
    a1, _ = chamfer_loss(x0, y, squared=False)
    assert float(a1) == pytest.approx(float(torch.cdist(x0, y).min(1).values.mean()), rel=1e-9)


def _rotation(angle=0.4):
    c, s = np.cos(angle), np.sin(angle)
    return torch.as_tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_regularizer_zero_at_rest_and_rigid_invariant():
    m = sphere_mesh(0.2, 2)
    reg = MeshRegularizer(m.vertices, m.faces)
    x = torch.as_tensor(m.vertices)
    assert float(reg.laplacian(x)) < 1e-24 and float(reg.edge(x)) < 1e-24
    moved = x @ _rotation().T + torch.tensor([1.0, -2.0, 0.5])
    assert float(reg.edge(moved)) < 1e-20
    # the normal term is intrinsic (dihedral angles), hence rigid-invariant
    assert float(reg.normal(moved)) == pytest.approx(float(reg.normal(x)), abs=1e-12)
    # the Laplacian term is translation-invariant
    assert float(reg.laplacian(x + 3.0)) < 1e-20
    bumped = x.clone(); bumped[0] += 0.01
    assert float(reg.laplacian(bumped)) > 0 and float(reg.edge(bumped)) > 0


def test_normal_consistency_zero_on_plane_and_hand_value_on_hinge():
    p = plane_patch(1.0, 3)
    reg = MeshRegularizer(p.vertices, p.faces)
    assert float(reg.normal(torch.as_tensor(p.vertices))) == pytest.approx(0.0, abs=1e-15)
    # two triangles folded by 90 degrees along their shared edge: 1 - cos(90 deg) = 1
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    f = np.array([[0, 1, 2], [1, 0, 3]])
    reg = MeshRegularizer(v, f)
    assert float(reg.normal(torch.as_tensor(v))) == pytest.approx(1.0, abs=1e-12)


def test_regularizer_gradcheck():
    m = sphere_mesh(0.2, 1)
    reg = MeshRegularizer(m.vertices, m.faces)
    x = (torch.as_tensor(m.vertices) + 0.01 * torch.randn(m.num_vertices, 3, dtype=torch.float64,
                                                          generator=torch.Generator().manual_seed(0)))
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda y: reg.laplacian(y) + reg.edge(y) + reg.normal(y), (x,))


def test_interior_edge_face_pairs_count():
    p = plane_patch(1.0, 4)  # 4x4 cells, 32 triangles
    num_edges = len(unique_edges(p.faces))
    num_boundary = 16
    assert len(interior_edge_face_pairs(p.faces)) == num_edges - num_boundary


def test_sampling_is_area_uniform_and_seeded():
    v = np.array([[0, 0, 0], [3, 0, 0], [0, 1, 0], [0, -1, 0], [1, -1, 0.0]])
    f = np.array([[0, 1, 2], [0, 3, 4]])  # areas 1.5 and 0.5
    s = sample_surface(v, f, 40_000, seed=5)
    assert (s.face_indices == 0).mean() == pytest.approx(0.75, abs=0.01)
    np.testing.assert_allclose(s.barycentric.sum(1), 1.0)
    s2 = sample_surface(v, f, 40_000, seed=5)
    np.testing.assert_array_equal(s.points, s2.points)
    # uniform inside a unit square: mean (0.5, 0.5), variance 1/12 per axis
    q = plane_patch(1.0, 7)
    pts = sample_surface(q.vertices, q.faces, 100_000, seed=1).points
    np.testing.assert_allclose(pts[:, :2].mean(0), 0.5, atol=0.005)
    np.testing.assert_allclose(pts[:, :2].var(0), 1 / 12, atol=0.002)


def test_resample_polyline_spacing():
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    d = resample_polyline(sq, 0.1)
    assert len(d) == 40
    steps = np.linalg.norm(np.diff(np.vstack([d, d[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.1, atol=1e-12)
