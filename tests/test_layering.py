"""garment.layering: an outfit layered along the body's normals, on a sphere "body" where every
height is known by hand (a point r u, u a vertex direction of the sphere's icosahedral mesh, has
the body vertex 0.1 u as its closest point: its height over the skin is r - 0.1, its ray is u)."""

import numpy as np
import pytest

BODY_R = 0.1


def _sphere(radius: float, subdivisions: int = 4):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(s.vertices) * radius, np.asarray(s.faces)


def _cap(radius, min_z: float, radial=None):
    """The part of a sphere of ``radius`` whose faces' centroids have unit z > ``min_z`` (an open
    garment over the body's "shoulders"); ``radial(u)`` (N,) replaces the radius per direction."""
    v, f = _sphere(1.0)
    keep = f[v[f].mean(axis=1)[:, 2] > min_z]
    used = np.unique(keep)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    u = v[used] / np.linalg.norm(v[used], axis=1, keepdims=True)
    r = radius if radial is None else radial(u)
    return u * np.reshape(r, (-1, 1)), remap[keep]


def _body():
    return _sphere(BODY_R)


def _radius(x):
    return np.linalg.norm(x, axis=1)


def _crossings(inner_v, inner_f, outer_v, outer_f) -> int:
    """Edges of the inner mesh that cross the outer mesh (the test of benchmarks/bench_layering.py)."""
    from garverse.geometry.collision import crossing_edges

    return crossing_edges(inner_v, inner_f, outer_v, outer_f)[0]


def test_body_surface_offsets_are_heights_over_the_skin():
    from garverse.geometry.collision import BodySurface

    bv, bf = _body()
    u = bv[:5] / BODY_R
    p = np.concatenate([u * 0.13, u * 0.095])
    h, c, n = BodySurface(bv, bf).offsets(p)
    np.testing.assert_allclose(h[:5], 0.03, atol=1e-9)  # outside: the vertex is the closest point
    np.testing.assert_allclose(c[:5], bv[:5], atol=1e-9)
    np.testing.assert_allclose(n[:5], u, atol=1e-9)
    # inside, 5 mm under a vertex: a face is a little closer than the vertex (the mesh is inscribed)
    assert np.all((h[5:] < -0.0049) & (h[5:] >= -0.005 - 1e-12))
    np.testing.assert_allclose(c + h[:, None] * n, p, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)


def test_clamp_under_pulls_the_hidden_part_under_the_outer_garment():
    """A top (radius 0.13, down to z = -0.3) under a coat (radius 0.12, over z > 0.5): under the
    coat the top goes to 0.12 - margin = 0.116 from its own ray; far from the coat it stays."""
    from garverse.garment.layering import BodyLayeringConfig, clamp_under
    from garverse.geometry.collision import BodySurface

    bv, bf = _body()
    top_v, top_f = _cap(0.13, -0.3)
    coat_v, coat_f = _cap(0.12, 0.5)
    cfg = BodyLayeringConfig()
    body = BodySurface(bv, bf)
    out = clamp_under(top_v, top_f, [(coat_v, coat_f)], body, cfg)
    z = top_v[:, 2] / 0.13
    r = _radius(out)
    assert np.all(r <= _radius(top_v) + 1e-9)  # only ever down
    under = z > 0.6  # under the coat, away from its hem
    # from its own ray 0.116; an edge's midpoint (a chord, 0.3 mm lower) can ask up to ~0.5 mm more
    np.testing.assert_allclose(r[under], 0.12 - cfg.margin_m, atol=1e-3)
    assert np.all(r[under] <= 0.12 - cfg.margin_m + 1e-6)
    # the moves spread over ~3 edges (1 / sqrt(STAY_WEIGHT)) beyond the hem, dying out: 14 mm
    # under the coat, under 2.5 mm 36 degrees (6-7 edges) below its hem
    assert np.abs(r[z < -0.1] - 0.13).max() < 2.5e-3
    assert np.all(r >= BODY_R + cfg.floor_m - 1e-9)
    nothing_over = clamp_under(top_v, top_f, [(coat_v * 1.5, coat_f)], body, cfg)
    np.testing.assert_array_equal(nothing_over, top_v)  # the coat well outside: nothing to do


def test_a_wavy_top_through_its_coat_ends_under_it():
    from garverse.garment.layering import wear_on_body

    bv, bf = _body()
    top = _cap(None, 0.2, radial=lambda u: 0.12 + 0.01 * np.cos(6 * np.arctan2(u[:, 1], u[:, 0])))
    coat = _cap(0.12, 0.0)
    assert _crossings(*top, *coat) > 100
    worn = wear_on_body([top[0], coat[0]], [top[1], coat[1]], bv, bf)
    assert _crossings(worn[0], top[1], worn[1], coat[1]) == 0
    np.testing.assert_allclose(worn[1], coat[0], atol=1e-9)  # the top was put under: the coat stays
    assert _radius(worn[0]).max() <= 0.12 - 0.004 + 1e-6


def test_a_coat_on_the_skin_is_lifted_over_the_top_at_its_floor():
    """The coat 3 mm over the skin: the top cannot go 4 mm under it, it stops at the 2 mm floor,
    and the up pass lifts the coat to floor + margin = 6 mm."""
    from garverse.garment.layering import BodyLayeringConfig, wear_on_body

    bv, bf = _body()
    cfg = BodyLayeringConfig()
    top, coat = _cap(0.13, 0.0), _cap(BODY_R + 0.003, 0.3)
    worn = wear_on_body([top[0], coat[0]], [top[1], coat[1]], bv, bf, cfg)
    z_top, z_coat = top[0][:, 2] / 0.13, coat[0][:, 2] / (BODY_R + 0.003)
    np.testing.assert_allclose(_radius(worn[0])[z_top > 0.5], BODY_R + cfg.floor_m, atol=2e-4)
    r_coat = _radius(worn[1])
    assert np.all(r_coat >= _radius(coat[0]) - 1e-9)  # the outer garment only ever goes up
    np.testing.assert_allclose(r_coat[z_coat > 0.5], BODY_R + cfg.floor_m + cfg.margin_m, atol=1e-3)
    assert _crossings(worn[0], top[1], worn[1], coat[1]) == 0


def test_push_over_clears_the_outermost_garment_under_it():
    """A coat (radius 0.11) over trousers (0.105) and a top 2.5 mm over the coat (0.1125, within the
    margin: what the up pass of the top leaves where the coat lies low): the ray's first hit is the
    trousers, under the coat already; the coat must still go over the top, to 0.1125 + margin."""
    from garverse.garment.layering import BodyLayeringConfig, push_over
    from garverse.geometry.collision import BodySurface

    bv, bf = _body()
    cfg = BodyLayeringConfig()
    coat = _cap(0.11, 0.3)
    out = push_over(coat[0], coat[1], [_cap(0.105, 0.0), _cap(0.1125, 0.0)], BodySurface(bv, bf), cfg)
    centre = coat[0][:, 2] / 0.11 > 0.5
    np.testing.assert_allclose(_radius(out)[centre], 0.1125 + cfg.margin_m, atol=1e-3)
    assert np.all(_radius(out) >= 0.1125 + cfg.margin_m - 1e-3)


def test_three_layers_come_in_order_a_margin_apart():
    """Trousers, top and coat over the same place, in the wrong order of radii: each ends a margin
    under the one over it (the coat, outermost, stays)."""
    from garverse.garment.layering import wear_on_body

    bv, bf = _body()
    meshes = [_cap(0.13, 0.0), _cap(0.125, 0.0), _cap(0.12, 0.0)]
    worn = wear_on_body([m[0] for m in meshes], [m[1] for m in meshes], bv, bf)
    centre = [_radius(w)[m[0][:, 2] / _radius(m[0]) > 0.5] for w, m in zip(worn, meshes)]
    np.testing.assert_allclose(centre[2], 0.12, atol=1e-9)
    np.testing.assert_allclose(centre[1], 0.116, atol=1e-3)
    np.testing.assert_allclose(centre[0], 0.112, atol=2e-3)
    for i in range(2):
        assert _crossings(worn[i], meshes[i][1], worn[i + 1], meshes[i + 1][1]) == 0


def test_wear_in_order_body_needs_the_body_and_configs_are_checked():
    from garverse.garment.layering import BodyLayeringConfig, wear_on_body
    from garverse.garment.posing import wear_in_order

    bv, bf = _body()
    top, coat = _cap(0.13, 0.0), _cap(0.12, 0.3)
    with pytest.raises(ValueError, match="needs the posed body"):
        wear_in_order([top[0], coat[0]], [top[1], coat[1]], "body")
    via = wear_in_order([top[0], coat[0]], [top[1], coat[1]], "body", (bv, bf))
    direct = wear_on_body([top[0], coat[0]], [top[1], coat[1]], bv, bf)
    for a, b in zip(via, direct):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="margin_m > 0"):
        BodyLayeringConfig(margin_m=0.0)
    with pytest.raises(ValueError, match="rounds"):
        BodyLayeringConfig(rounds=0)


def test_crossing_edges_counts_a_sheet_through_a_plane():
    """Hand count: a 5 x 5 vertex grid sheet (unit spacing) in the plane y = 0, crossed by the
    plane x = 1.5: the 5 edges along x between x = 1 and 2, and the 4 diagonals between them."""
    from garverse.geometry.collision import crossing_edges

    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij"), -1).reshape(-1, 2)
    sheet_v = np.column_stack([g[:, 0], np.zeros(len(g)), g[:, 1]])
    k = np.arange(25).reshape(5, 5)
    a, b, c, d = k[:-1, :-1].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel(), k[:-1, 1:].ravel()
    sheet_f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    plane_v = np.array([[1.5, -1, -1], [1.5, 1, -1], [1.5, 1, 5], [1.5, -1, 5]])
    plane_f = np.array([[0, 1, 2], [0, 2, 3]])
    n, total = crossing_edges(sheet_v, sheet_f, plane_v, plane_f)
    assert (n, total) == (9, 4 * 5 * 2 + 16)
    assert crossing_edges(sheet_v, sheet_f, plane_v + [10, 0, 0], plane_f)[0] == 0
