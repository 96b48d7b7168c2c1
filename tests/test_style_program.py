"""Style spaces and garment programs: documented ranges, real variety, same topology, no vertex
inside the body (winding numbers)."""

import numpy as np
import pytest

from garverse.core.categories import CATEGORIES
from garverse.garment.bodyfit import mean_body_context
from garverse.garment.program import biharmonic_fill, run_program
from garverse.garment.style import style_space
from garverse.garment.templates import get_template, topology
from garverse.geometry.collision import count_inside


def _garment(category, **style):
    ctx = mean_body_context()
    space = style_space(category)
    s = space.as_dict(space.default)
    s.update(style)
    return run_program(topology(category), category, s, ctx.measurements, ctx.vertices_rest, ctx.faces).vertices


def _hem_z(category, v):
    return v[get_template(category).boundary("hem").vertex_indices, 2].mean()


def test_style_space_validation():
    sp = style_space("skirt")
    assert sp.names == ("length", "rise", "flare", "ease")
    with pytest.raises(ValueError, match="out of range"):
        sp.validate(sp.high + 1)
    with pytest.raises(ValueError, match="entries"):
        sp.validate(np.zeros(2))
    with pytest.raises(ValueError, match="unknown"):
        sp.from_dict({"sleeve_length": 1.0})
    assert np.allclose(sp.from_dict({}), sp.default)
    rng = np.random.default_rng(0)
    s = sp.sample(rng)
    assert np.all((s >= sp.low) & (s <= sp.high))


@pytest.mark.parametrize("category", CATEGORIES)
def test_random_styles_keep_topology_and_stay_outside_the_body(category):
    ctx = mean_body_context()
    space = style_space(category)
    rng = np.random.default_rng(7)
    n = topology(category).num_vertices
    for style in [space.low, space.high, space.sample(rng)]:
        v = run_program(topology(category), category, space.as_dict(style), ctx.measurements,
                        ctx.vertices_rest, ctx.faces).vertices
        assert v.shape == (n, 3) and np.isfinite(v).all()
        assert count_inside(v, ctx.vertices_rest, ctx.faces) == 0


def test_skirt_covers_mini_to_floor_and_pencil_to_circle():
    m = mean_body_context().measurements
    mini, floor = _garment("skirt", length=0.0), _garment("skirt", length=1.0)
    assert _hem_z("skirt", mini) > m.z_crotch - 0.1          # mini ends near the crotch
    assert _hem_z("skirt", floor) < m.z_ankle + 0.02         # floor length reaches the ankles
    hem = get_template("skirt").boundary("hem").vertex_indices
    pencil = _garment("skirt", flare=0.0, length=0.6)
    circle = _garment("skirt", flare=1.0, length=0.6)
    r_pencil = np.linalg.norm(pencil[hem, :2], axis=1).mean()
    r_circle = np.linalg.norm(circle[hem, :2], axis=1).mean()
    assert r_circle > r_pencil + 0.3


def test_sleeves_from_sleeveless_to_long():
    t = get_template("dress")
    cuff = t.boundary("left_arm").vertex_indices
    sleeveless = _garment("dress", sleeve_length=0.0)
    long_ = _garment("dress", sleeve_length=1.0)
    m = mean_body_context().measurements
    d_short = np.linalg.norm(sleeveless[cuff].mean(0) - m.arm_L.points[0])
    d_long = np.linalg.norm(long_[cuff].mean(0) - m.arm_L.points[0])
    assert d_short < 0.05 and d_long > 0.45


def test_shorts_to_full_trousers_and_fitted_to_oversized_coat():
    leg = get_template("pant").boundary("left_leg").vertex_indices
    m = mean_body_context().measurements
    assert _garment("pant", leg_length=0.0)[leg, 2].mean() > m.z_knee + 0.15
    # Full length ends 6 cm up the leg's axis from the ankle joint (below, its section takes in the heel).
    assert _garment("pant", leg_length=1.0)[leg, 2].mean() < m.z_ankle + 0.08
    # The coat's hem: the bottom row of its opening loop.
    topo = topology("coat")
    hem = np.flatnonzero(topo.vertex_lattice[:, 1] == 0)
    fitted = _garment("coat", ease=0.03, length=0.0)
    oversized = _garment("coat", ease=0.12, length=0.0)
    width = lambda v: np.ptp(v[hem, 0])
    assert width(oversized) > width(fitted) + 0.1


def test_biharmonic_fill_reproduces_a_plane():
    # Free vertices of a planar grid must stay on the plane (biharmonic functions include linear ones).
    n = 8
    ij = np.array([(i, j) for i in range(n) for j in range(n)])
    v = np.c_[ij * 0.1, 0.3 * ij[:, 0] * 0.1 + 0.2 * ij[:, 1] * 0.1]
    idx = lambda i, j: i * n + j
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            faces += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    faces = np.array(faces)
    fixed = (ij[:, 0] < 2) | (ij[:, 0] > n - 3) | (ij[:, 1] < 2) | (ij[:, 1] > n - 3)
    start = v.copy()
    start[~fixed] += 0.05
    out = biharmonic_fill(faces, start, fixed)
    assert np.abs(out - v).max() < 1e-9


def test_style_sampling_is_uniform_unless_skewed_and_stays_in_range():
    """Unskewed parameters take exactly ``rng.uniform(low, high)``'s values (so adding the skew kept
    every packed style item's draw); the coat length (skew 3, CCP's short jackets) is drawn as
    u**3: its median over many draws is near 0.5**3 = 0.125, against 0.5 for a uniform one."""
    from garverse.core.categories import CATEGORIES

    for c in CATEGORIES:
        space = style_space(c)
        skew = np.array([p.skew for p in space.params])
        a = space.sample(np.random.default_rng(7))
        u = np.random.default_rng(7).uniform(space.low, space.high)
        np.testing.assert_array_equal(a[skew == 1.0], u[skew == 1.0])
        draws = np.stack([space.sample(np.random.default_rng(i)) for i in range(400)])
        assert (draws >= space.low).all() and (draws <= space.high).all()
    space = style_space("coat")
    k = space.names.index("length")
    assert space.params[k].skew == 3.0
    lengths = np.stack([space.sample(np.random.default_rng(i)) for i in range(2000)])[:, k]
    assert 0.09 < np.median(lengths) < 0.16 and lengths.max() > 0.9
