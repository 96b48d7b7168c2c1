"""garverse.geometry.collision on a sphere, against hand-computed answers."""

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("igl")

from garverse.geometry.collision import count_inside, inside_mask, push_faces_out_of_body, push_out_of_body  # noqa: E402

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


def _unit_cube():
    c = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(c.vertices, dtype=np.float64), np.asarray(c.faces, dtype=np.int64)


def test_clearance_push_near_a_corner_is_hand_computed_and_continuous():
    """Beside a corner the closest body point is the corner vertex itself, shared by several faces.
    The push goes along the distance gradient (p - c)/|p - c|, so it does not depend on which of those
    faces the closest-point query returns: round-off-sized changes of p give round-off-sized changes
    of the result (pushing along a face normal gave margin * |n1 - n2|, millimetres)."""
    v, f = _unit_cube()
    corner = np.array([0.5, 0.5, 0.5])
    clearance = 0.004
    d = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)
    p = corner + 0.001 * d
    out = push_out_of_body(p[None], v, f, clearance, max_rounds=1, clearance=clearance)[0]
    np.testing.assert_allclose(out, corner + clearance * d, atol=1e-12)
    rng = np.random.default_rng(0)
    jitters = 1e-10 * rng.normal(size=(32, 3))
    moved = push_out_of_body(p + jitters, v, f, clearance, max_rounds=1, clearance=clearance)
    assert np.abs(moved - out).max() < 1e-8


def test_push_out_of_an_edge_region_moves_along_the_gradient():
    """Inside a cube near an edge, the nearest surface point lies on one face (closer than the edge):
    the point moves straight out through that face, to the face plus the margin."""
    v, f = _unit_cube()
    p = np.array([[0.49, 0.45, 0.0]])  # 1 cm inside the +X face, 5 cm from the +Y face
    out = push_out_of_body(p, v, f, 0.01)
    np.testing.assert_allclose(out[0], [0.51, 0.45, 0.0], atol=1e-12)


def _surface_inside_fraction(v, f, body_v, body_f, n=20000):
    m = trimesh.Trimesh(v, f, process=False)
    pts, _ = trimesh.sample.sample_surface(m, n, seed=0)
    return float(inside_mask(pts, body_v, body_f).mean())


def test_push_faces_lifts_faces_that_dip_into_the_body(sphere):
    """A coarse garment (icosphere subdivision 1, 80 faces) whose corners lie on the body sphere:
    every corner is on the surface, so the vertex push moves nothing, but each flat face cuts a
    cap of the ball (its centroid at radius 0.79). Lifting the faces must bring (almost) the whole
    surface out while moving no corner by more than the cap's depth + margin."""
    v, f = sphere
    g = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    gv, gf = np.asarray(g.vertices) * 1.0005, np.asarray(g.faces)   # corners just outside
    margin = 0.003
    before = _surface_inside_fraction(gv, gf, v, f)
    assert before > 0.95
    assert np.array_equal(push_out_of_body(gv, v, f, margin), gv)   # no vertex is inside
    out = push_faces_out_of_body(gv, gf, v, f, margin, max_rounds=12, max_depth=0.5)
    after = _surface_inside_fraction(out, gf, v, f)
    assert after < 0.1 * before
    move = np.linalg.norm(out - gv, axis=1)
    centroid_depth = 1.0 - np.linalg.norm(gv[gf].mean(1), axis=1).min()
    assert move.max() < 2 * (centroid_depth + margin)
    # it pushes outwards only: every corner ends at least as far from the centre
    assert np.all(np.linalg.norm(out, axis=1) >= np.linalg.norm(gv, axis=1) - 1e-9)


def test_push_faces_leaves_an_outside_surface_alone(sphere):
    v, f = sphere
    g = trimesh.creation.icosphere(subdivisions=3, radius=1.2)
    gv, gf = np.asarray(g.vertices), np.asarray(g.faces)
    assert np.array_equal(push_faces_out_of_body(gv, gf, v, f, 0.003), gv)


def test_push_faces_leaves_deep_faces(sphere):
    """A face whose samples are deeper than max_depth is left where it is (moving it would tear a
    spike), while its corners outside stay put too."""
    v, f = sphere
    tri = np.array([[1.01, 0.0, 0.0], [-1.01, 0.0, 0.0], [0.0, 1.01, 0.0]])   # a face through the centre
    out = push_faces_out_of_body(tri, np.array([[0, 1, 2]]), v, f, 0.003, max_depth=0.05)
    assert np.array_equal(out, tri)
