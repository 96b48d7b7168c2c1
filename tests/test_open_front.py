"""Garments as people wear them (issue 10): the coat's front opening and its overlap parameter,
collar bands on tops and coats, the held vertices, and ordinary default openings."""

import numpy as np
import pytest

from garverse.core.categories import category_spec
from garverse.garment.bodyfit import mean_body_context
from garverse.garment.layout import FRONT
from garverse.garment.program import LAYER_GAP_M, run_program
from garverse.garment.style import style_space
from garverse.garment.templates import get_template, topology
from garverse.geometry.collision import count_inside


@pytest.fixture(scope="module")
def ctx():
    return mean_body_context()


def _program(ctx, category, **style):
    space = style_space(category)
    d = space.as_dict(space.default)
    d.update(style)
    return run_program(topology(category), category, d, ctx.measurements, ctx.vertices_rest, ctx.faces).vertices


def _circumference(v, loop):
    p = v[loop]
    return float(np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1).sum())


def _cut_pairs(category):
    """(left copy, right copy) vertex pairs of the front cut, bottom to top."""
    topo = topology(category)
    lat, cut = topo.vertex_lattice, topo.cut_side
    left = {(int(r), int(c)): i for i, ((_, r, c), q) in enumerate(zip(lat, cut)) if q > 0}
    right = {(int(r), int(c)): i for i, ((_, r, c), q) in enumerate(zip(lat, cut)) if q < 0}
    assert left.keys() == right.keys() and left
    return np.array([(left[k], right[k]) for k in sorted(left)])


def test_coat_opening_is_one_loop_through_hem_front_edges_and_collar():
    t = get_template("coat")
    topo = topology("coat")
    assert t.boundary_names == ("opening", "left_cuff", "right_cuff")
    loop = t.boundaries[0].vertex_indices
    rows = topo.vertex_lattice[loop, 1]
    # It runs from the hem (row 0) to the collar's top edge, and holds both copies of every cut vertex.
    assert rows.min() == 0 and rows.max() == topo.vertex_lattice[:, 1].max()
    pairs = _cut_pairs("coat")
    assert set(pairs.ravel()) <= set(loop.tolist())
    # It starts at the bottom of the left front edge.
    assert loop[0] == pairs[0, 0]
    # Tops and dresses stay closed: no cut.
    for c in ("top", "dress"):
        assert not (topology(c).cut_side != 0).any()


def test_front_overlap_extremes(ctx):
    pairs = _cut_pairs("coat")
    torso = pairs[:40]  # cut vertices of the lower torso rows (hem -> waist)
    edge = _program(ctx, "coat", front_overlap=0.0)
    gap = np.linalg.norm(edge[torso[:, 0]] - edge[torso[:, 1]], axis=1)
    # Edge to edge: the two front edges meet, the left one a layer gap over the right one.
    assert abs(np.median(gap) - LAYER_GAP_M) < 0.002
    wide = _program(ctx, "coat", front_overlap=-0.16)
    gap = np.linalg.norm(wide[torso[:, 0]] - wide[torso[:, 1]], axis=1)
    assert np.median(gap) > 0.13  # open: about 16 cm of arc between the edges
    # The left front (+X) lies on the wearer's left of the right one when open, crosses it when
    # overlapped: its edge is on the right (-X) of the right front's edge, 8 cm of arc further.
    assert np.all(wide[torso[:, 0], 0] > wide[torso[:, 1], 0])
    over = _program(ctx, "coat", front_overlap=0.08)
    assert np.median(over[torso[:, 1], 0] - over[torso[:, 0], 0]) > 0.06


def test_overlapped_fronts_do_not_interpenetrate(ctx):
    """Rays from the body's axis through the overlap meet the inner (right) front before the outer
    (left) one, a layer gap apart (an oracle: ray casting against each front separately)."""
    import trimesh

    topo = topology("coat")
    v = _program(ctx, "coat", front_overlap=0.08)
    lat = topo.vertex_lattice
    c_mid = topo.vertex_lattice[topo.cut_side > 0][0, 2]
    front = lat[:, 0] == FRONT
    is_left = front & ((lat[:, 2] > c_mid) | (topo.cut_side > 0))
    is_right = front & ((lat[:, 2] < c_mid) | (topo.cut_side < 0))
    f = topo.faces
    meshes = {name: trimesh.Trimesh(v, f[sel[f].all(axis=1)], process=False) for name, sel in
              (("left", is_left), ("right", is_right))}
    m = ctx.measurements
    checked = 0
    for z in np.linspace(m.z_hip, m.z_chest, 8):
        for x in np.linspace(-0.03, 0.03, 7):  # the overlap zone around the centre line
            origin = np.array([[x, m.section(np.array([z]))[0, 1], z]])
            direction = np.array([[0.0, -1.0, 0.0]])
            hits = {}
            for name, mesh in meshes.items():
                loc, _, _ = mesh.ray.intersects_location(origin, direction, multiple_hits=False)
                hits[name] = float(np.linalg.norm(loc[0] - origin[0])) if len(loc) else None
            if hits["left"] is not None and hits["right"] is not None:
                assert hits["left"] > hits["right"] + 0.4 * LAYER_GAP_M, (z, x, hits)
                checked += 1
    assert checked >= 20


@pytest.mark.parametrize("category,style", [
    ("coat", {"front_overlap": -0.16}), ("coat", {"front_overlap": 0.08, "collar_fold": 1.0, "collar_height": 0.09}),
    ("coat", {"front_overlap": 0.0, "collar_fold": 0.0, "collar_height": 0.01}),
    ("top", {"collar_fold": 1.0, "collar_height": 0.08}), ("top", {"collar_fold": 0.0, "collar_height": 0.08}),
    ("coat", {"lapel_width": 0.1, "front_overlap": 0.08}), ("coat", {"lapel_width": 0.1, "front_overlap": -0.16}),
])
def test_style_extremes_stay_outside_the_body(ctx, category, style):
    v = _program(ctx, category, **style)
    assert np.isfinite(v).all()
    assert count_inside(v, ctx.vertices_rest, ctx.faces) == 0


def test_collar_stands_or_folds(ctx):
    topo = topology("top")
    neck = topo.boundaries["neck"]
    held = get_template("top").held
    stand = _program(ctx, "top", collar_height=0.08, collar_fold=0.0)
    rise = stand[neck, 2].mean() - stand[held, 2].mean()
    assert 0.06 < rise < 0.085  # a stand collar: its edge 8 cm above the neckline seam (leaning in)
    fold = _program(ctx, "top", collar_height=0.08, collar_fold=1.0)
    # Folded: the edge comes back down to about the seam, outside the stand.
    assert abs(fold[neck, 2].mean() - fold[held, 2].mean()) < 0.02
    centre = np.array([0.0, ctx.measurements.section(np.array([fold[held, 2].mean()]))[0, 1]])
    radius = lambda p: np.linalg.norm(p[:, :2] - centre, axis=1).mean()  # noqa: E731
    assert radius(fold[neck]) > radius(fold[held]) + 0.01
    # No collar: a 1 cm binding.
    plain = get_template("top").mesh.vertices
    assert 0.005 < plain[neck, 2].mean() - plain[held, 2].mean() < 0.012


def test_held_vertices_are_the_waist_or_the_neckline_seam():
    for c in ("skirt", "pant"):
        t = get_template(c)
        assert set(t.held.tolist()) == set(t.boundaries[0].vertex_indices.tolist())
    for c in ("dress",):  # no collar: the seam is the neck boundary itself
        t = get_template(c)
        assert set(t.held.tolist()) == set(t.boundaries[0].vertex_indices.tolist())
    for c in ("top", "coat"):
        t, topo = get_template(c), topology(c)
        dims = category_spec(c).layout
        rows = topo.vertex_lattice[t.held, 1]
        assert set(rows.tolist()) == {dims.torso_rows + dims.yoke_rows}  # below the collar band
        # One ring of the neck columns on both panels (corners shared), plus the cut's right copy.
        assert len(t.held) == 2 * (dims.neck_cols + 1) - 2 + (c == "coat")


def test_default_templates_have_ordinary_openings():
    """The defaults are ordinary garments (issue 10: today's were 46.5 cm cuffs, 73 cm trouser legs)."""
    top, pant, coat = (get_template(c) for c in ("top", "pant", "coat"))
    circ = lambda t, name: _circumference(t.mesh.vertices, t.boundaries[t.boundary_names.index(name)].vertex_indices)  # noqa: E731
    assert 0.33 < circ(top, "left_cuff") < 0.42  # a T-shirt's short sleeve
    assert 0.34 < circ(pant, "left_leg") < 0.44  # straight trousers
    assert 0.28 < circ(coat, "left_cuff") < 0.38  # a jacket's cuff


def test_lapels_fold_the_front_edges_back_above_the_break(ctx):
    pairs = _cut_pairs("coat")
    plain = _program(ctx, "coat", lapel_width=0.0)
    lapel = _program(ctx, "coat", lapel_width=0.1)
    m = ctx.measurements
    low = pairs[plain[pairs[:, 0], 2] < m.z_waist].ravel()
    np.testing.assert_allclose(lapel[low], plain[low], atol=1e-6)  # below the break: untouched
    seam_row = category_spec("coat").layout.torso_rows + category_spec("coat").layout.yoke_rows
    topo = topology("coat")
    at_seam = pairs[topo.vertex_lattice[pairs[:, 0], 1] == seam_row][0]
    # At the seam the edge is folded 10 cm back: each edge vertex moves outward, toward its shoulder.
    assert lapel[at_seam[0], 0] > plain[at_seam[0], 0] + 0.05
    assert lapel[at_seam[1], 0] < plain[at_seam[1], 0] - 0.05
    # The folded strip lies on the outside of its panel, not inside the body.
    assert count_inside(lapel, ctx.vertices_rest, ctx.faces) == 0
