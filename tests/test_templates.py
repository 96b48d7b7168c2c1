"""Templates: one fixed manifold topology per category, named ordered boundary loops, strips,
landmarks, stored data equal to a fresh build, vertex counts in range."""

import numpy as np
import pytest

from garverse.core.categories import CATEGORIES
from garverse.garment.layout import FRONT, build_topology
from garverse.core.categories import category_spec
from garverse.garment.layouts import make_layout
from garverse.garment.templates import TEMPLATE_VERSION, build_template, get_template, template_metadata
from garverse.geometry.collision import count_inside
from garverse.geometry.normals import face_normals
from garverse.geometry.topology import boundary_loops, euler_characteristic, is_edge_manifold, unique_edges


@pytest.mark.parametrize("category", CATEGORIES)
def test_template_topology(category):
    t = get_template(category)
    v, f = t.mesh.vertices, t.mesh.faces
    assert 4000 <= len(v) <= 12000
    assert is_edge_manifold(f)
    # A sphere with h holes has Euler characteristic 2 - h; every vertex is used.
    assert euler_characteristic(f, len(v)) == 2 - len(t.boundaries)
    assert len(np.unique(f)) == len(v)
    assert t.boundary_names == category_spec(category).boundaries
    # Boundary loops are closed, ordered along boundary edges, and cover every boundary edge.
    loops = boundary_loops(f)
    assert sorted(len(l) for l in loops) == sorted(len(b.vertex_indices) for b in t.boundaries)
    directed = set(map(tuple, np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).tolist()))
    for b in t.boundaries:
        loop = b.vertex_indices
        for a, c in zip(loop, np.roll(loop, -1)):
            assert (int(a), int(c)) in directed and (int(c), int(a)) not in directed
        assert set(loop.tolist()) <= set(b.strip_indices.tolist())
        assert len(b.strip_indices) > 3 * len(loop)
    for name, idx in t.landmarks.items():
        assert 0 <= idx < len(v)
    assert len(t.landmarks) == 4 * len(t.boundaries)


@pytest.mark.parametrize("category", CATEGORIES)
def test_template_is_outward_oriented_and_outside_the_body(category, body):
    t = get_template(category)
    v, f = t.mesh.vertices, t.mesh.faces
    s = body.forward(body.default_params())
    bv = s.vertices_rest[0].double().numpy()
    assert count_inside(v, bv, body.faces) == 0
    # Outward: face normals point away from the nearest body point on the whole.
    from scipy.spatial import cKDTree

    c = v[f].mean(1)
    _, j = cKDTree(bv).query(c)
    away = c - bv[j]
    assert np.mean(np.sum(face_normals(v, f) * away, axis=1) > 0) > 0.9


#: A fresh build may differ from the shipped asset by this much [m]. The build runs the body in
#: float64 and its collision push-out is continuous, so CPUs differ by float64 round-off carried
#: through the program: 1e-14 m measured between this machine's default and generic (non-SIMD)
#: torch/OpenBLAS kernels, and 6e-8 m between a float32 and a float64 body. 1 um is 10^4 x the
#: measured spread and 10^-4 of the 1-2.5 cm edge lengths: far below anything a garment shows.
TEMPLATE_REBUILD_TOL_M = 1e-6


@pytest.mark.parametrize("category", CATEGORIES)
def test_shipped_template_equals_fresh_build(category):
    """The shipped assets are canonical: structure exact, geometry within a justified tolerance."""
    shipped = get_template(category)
    fresh = build_template(category)
    assert np.array_equal(shipped.mesh.faces, fresh.mesh.faces)
    assert shipped.boundary_names == fresh.boundary_names
    for a, b in zip(shipped.boundaries, fresh.boundaries):
        assert np.array_equal(a.vertex_indices, b.vertex_indices)
        assert np.array_equal(a.strip_indices, b.strip_indices)
    assert shipped.landmarks == fresh.landmarks
    assert np.abs(shipped.mesh.vertices - fresh.mesh.vertices).max() < TEMPLATE_REBUILD_TOL_M
    meta = template_metadata(category)
    assert meta["template_version"] == TEMPLATE_VERSION
    assert meta["num_vertices"] == shipped.mesh.num_vertices
    assert list(meta["boundaries"]) == list(shipped.boundary_names)


def test_boundary_positions_make_sense():
    # Hems are below waists/necks; left openings are at +X (docs/conventions.md).
    for cat in CATEGORIES:
        t = get_template(cat)
        z = {b.name: t.mesh.vertices[b.vertex_indices, 2].mean() for b in t.boundaries}
        x = {b.name: t.mesh.vertices[b.vertex_indices, 0].mean() for b in t.boundaries}
        top = next(n for n in ("waist", "neck", "opening") if n in z)
        for name in z:
            if name != top and top != "opening":
                assert z[name] < z[top]
            if top == "opening":  # hem, front edges and neckline: it spans the coat's height
                loop = t.mesh.vertices[t.boundaries[0].vertex_indices, 2]
                assert loop.max() - loop.min() > 0.5
            if name.startswith("left"):
                assert x[name] > 0.05
            if name.startswith("right"):
                assert x[name] < -0.05


def test_loop_starts_on_the_front_panel():
    for cat in CATEGORIES:
        topo = build_topology(make_layout(cat))
        for loop in topo.boundaries.values():
            assert topo.vertex_lattice[loop[0], 0] == FRONT


def test_unknown_category_is_rejected():
    with pytest.raises(ValueError, match="unknown garment category"):
        get_template("hat")


def test_edge_lengths_are_reasonable():
    for cat in CATEGORIES:
        t = get_template(cat)
        e = unique_edges(t.mesh.faces)
        length = np.linalg.norm(t.mesh.vertices[e[:, 0]] - t.mesh.vertices[e[:, 1]], axis=1)
        assert np.median(length) < 0.03
        assert length.max() < 0.12


@pytest.mark.parametrize("category", CATEGORIES)
def test_shipped_smooth_modes_match_a_fresh_computation(category):
    """The shipped ``<category>_modes.npz`` (float16 modes) against ``_compute_smooth_modes`` of the
    template's faces: same eigenvalues, and the same subspace for the first 40 modes (the last few
    may mix with the next, unshipped ones where eigenvalues are close)."""
    from garverse.garment.templates import SHIPPED_MODES, _read_shipped_modes, template_smooth_modes
    from garverse.geometry.topology import _compute_smooth_modes

    t = get_template(category)
    assert _read_shipped_modes(category, SHIPPED_MODES)  # the file is there, for these faces
    vals, modes = template_smooth_modes(category)
    fresh_vals, fresh = _compute_smooth_modes(np.asarray(t.mesh.faces, np.int64), t.mesh.num_vertices, SHIPPED_MODES)
    np.testing.assert_allclose(vals, fresh_vals, rtol=1e-6, atol=1e-9)
    k = 40
    overlap = np.linalg.svd(modes[:, :k].T @ fresh[:, :k], compute_uv=False)  # cosines of principal angles
    assert overlap.min() > 0.999
    np.testing.assert_allclose(modes.T @ modes, np.eye(SHIPPED_MODES), atol=5e-3)  # float16 round-off
