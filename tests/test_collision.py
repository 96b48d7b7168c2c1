"""garverse.geometry.collision on a sphere, against hand-computed answers."""

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("igl")

from garverse.geometry.collision import count_inside, inside_mask, push_out_of_body  # noqa: E402

#: An icosphere (subdivision 4) of radius 1 lies between cos(half the edge angle) ≈ 0.9995 and 1.
SPHERE_TOL = 2e-3


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_inside_matches_analytic_ball(sphere, rng):
    v, f = sphere
    p = rng.uniform(-1.5, 1.5, (2000, 3))
    r = np.linalg.norm(p, axis=1)
    keep = np.abs(r - 1.0) > 0.01  # away from the polyhedral surface
    assert np.array_equal(inside_mask(p[keep], v, f), r[keep] < 1.0)


def test_push_out_of_sphere_hand_computed(sphere):
    v, f = sphere
    margin = 0.01
    pts = np.array([[0.0, 0.0, 0.5], [0.3, 0.0, 0.0], [0.0, -0.9, 0.0], [0.0, 0.0, 2.0], [1.005, 0.0, 0.0]])
    out = push_out_of_body(pts, v, f, margin)
    # Inside points land on the sphere plus the margin, along their own radial direction.
    for i in range(3):
        assert np.linalg.norm(out[i]) == pytest.approx(1.0 + margin, abs=SPHERE_TOL)
        direction = pts[i] / np.linalg.norm(pts[i])
        assert np.dot(out[i] / np.linalg.norm(out[i]), direction) > 1.0 - 1e-3
    # Outside points (even within the margin) are untouched.
    assert np.array_equal(out[3:], pts[3:])
    assert count_inside(pts, v, f) == 3
    assert count_inside(out, v, f) == 0


def test_push_out_is_identity_when_nothing_inside(sphere, rng):
    v, f = sphere
    d = rng.normal(size=(100, 3))
    p = 1.2 * d / np.linalg.norm(d, axis=1, keepdims=True)
    assert np.array_equal(push_out_of_body(p, v, f, 0.004), p)
    assert push_out_of_body(np.zeros((0, 3)), v, f, 0.004).shape == (0, 3)
