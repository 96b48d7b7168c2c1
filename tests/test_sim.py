"""garverse.sim on tiny fixtures: a cloth square on a sphere / box, pins, a tube on a cylinder, a
moving collider, wrinkles and determinism. All tests share one process, hence one warp compile
(~35 s on a machine without a kernel cache; later runs load it)."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("newton")
#: The first simulation compiles warp's kernels (~35 s without a kernel cache).
pytestmark = pytest.mark.slow
trimesh = pytest.importorskip("trimesh")

from garverse.core.mesh import TriMesh  # noqa: E402
from garverse.geometry.collision import count_inside  # noqa: E402
from garverse.sim import api  # noqa: E402
from garverse.sim.cloth import flatten_triangles, smooth_noise  # noqa: E402
from garverse.sim.config import BASE, PRESETS, TEST, Wind  # noqa: E402

#: Distances [m]: the contact radius keeps cloth ~4 mm off the collider; a coarse icosphere's
#: faces lie up to ~1.5 % of the radius inside the ideal sphere.
CONTACT_TOL = 0.006


def grid_cloth(n: int, half: float, z: float) -> TriMesh:
    """(n*n)-vertex square in the plane z, faces wound so the normal is +Z."""
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], axis=1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return TriMesh(v, np.asarray(f))


def tube(num_rings: int, num_segments: int, z_top: float, z_bottom: float, r_top: float, r_bottom: float):
    """Conical tube (outward winding) and its top / bottom ring indices."""
    zs = np.linspace(z_top, z_bottom, num_rings)
    rs = np.linspace(r_top, r_bottom, num_rings)
    th = np.linspace(0, 2 * np.pi, num_segments, endpoint=False)
    v = np.stack(
        [rs[:, None] * np.cos(th), rs[:, None] * np.sin(th), np.broadcast_to(zs[:, None], (num_rings, num_segments))],
        axis=-1,
    ).reshape(-1, 3)
    f = []
    for i in range(num_rings - 1):
        for j in range(num_segments):
            a, b = i * num_segments + j, i * num_segments + (j + 1) % num_segments
            f += [[a, a + num_segments, b + num_segments], [a, b + num_segments, b]]
    idx = np.arange(num_rings * num_segments).reshape(num_rings, num_segments)
    return TriMesh(v, np.asarray(f)), idx[0], idx[-1]


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    return np.asarray(s.vertices), np.asarray(s.faces)


@pytest.fixture(scope="module")
def cylinder():
    c = trimesh.creation.cylinder(radius=0.1, height=0.8, sections=24)
    return np.asarray(c.vertices), np.asarray(c.faces)


@pytest.fixture(scope="module")
def waisted_body():
    """Closed surface of revolution: radius 0.16 m below z = -0.05 (hips), 0.1 m above z = 0.05 (waist)."""
    profile = np.array([[0.0, -0.5], [0.16, -0.5], [0.16, -0.05], [0.1, 0.05], [0.1, 0.5], [0.0, 0.5]])
    m = trimesh.creation.revolve(profile, sections=32)
    if m.volume < 0:
        m.invert()
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.fixture(scope="module")
def cloth_on_sphere(sphere):
    cloth = grid_cloth(10, 0.25, 0.26)
    return cloth, api.drape(cloth, *sphere, None, TEST, seed=0)


# ------------------------------------------------------------------------------------ pure helpers
def test_presets_share_the_physics_and_differ_in_time_stepping():
    """Presets derive from BASE: the same cloth and contact physics, other frame / solver budgets."""
    physics = ("solver", "material", "contact_radius_m", "contact_stiffness", "gravity_m_s2", "push_out_margin_m")
    for name, cfg in PRESETS.items():
        for f in physics:
            assert getattr(cfg, f) == getattr(BASE, f), (name, f)
    steps = {n: c.max_frames * c.substeps * c.iterations for n, c in PRESETS.items()}
    assert steps["test"] < min(v for n, v in steps.items() if n != "test")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_drapes(name, sphere):
    """Smoke run of each preset's solver settings (two frames): finite, nothing inside the body,
    and the cloth moved (gravity acted)."""
    cfg = replace(PRESETS[name], max_frames=2, min_frames=1, rest_speed_m_s=0.0)
    cloth = grid_cloth(6, 0.2, 0.26)
    res = api.drape(cloth, *sphere, None, cfg, seed=0)
    assert res.vertices.shape == cloth.vertices.shape and np.isfinite(res.vertices).all()
    assert count_inside(res.vertices, *sphere) == 0
    assert res.vertices[:, 2].mean() < cloth.vertices[:, 2].mean()


def test_flatten_triangles_keeps_edge_lengths(rng):
    corners = rng.normal(size=(50, 3, 3))
    flat = flatten_triangles(corners)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        np.testing.assert_allclose(
            np.linalg.norm(flat[:, a] - flat[:, b], axis=1), np.linalg.norm(corners[:, a] - corners[:, b], axis=1),
            rtol=1e-10,
        )
    e1, e2 = flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0]
    assert np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0)


def test_edge_strain_hand_computed(rng):
    m = grid_cloth(4, 0.1, 0.0)
    assert np.all(api.edge_strain(m.vertices, m.vertices, m.faces) == 0.0)
    np.testing.assert_allclose(api.edge_strain(1.1 * m.vertices, m.vertices, m.faces), 0.1, rtol=1e-12)


def test_compressed_rest_corners_shortens_along_direction():
    m = grid_cloth(21, 0.5, 0.0)
    d = np.array([[1.0, 0.0, 0.0]])
    corners = api.compressed_rest_corners(m.vertices, m.faces, np.zeros((1, 3)), np.array([0.2]), np.array([0.25]), d)
    rest = m.vertices[m.faces]
    centroid = rest.mean(axis=1)
    w = np.cos(0.5 * np.pi * np.minimum(np.linalg.norm(centroid, axis=1) / 0.2, 1.0)) ** 2
    edges_rest = rest - rest[:, :1]
    edges = corners - corners[:, :1]
    # x components shrink by 1 - 0.25 w, y and z are untouched; faces outside the region unchanged.
    np.testing.assert_allclose(edges[..., 0], edges_rest[..., 0] * (1 - 0.25 * w)[:, None], atol=1e-12)
    np.testing.assert_allclose(edges[..., 1:], edges_rest[..., 1:], atol=1e-12)
    far = np.linalg.norm(centroid, axis=1) > 0.2
    np.testing.assert_array_equal(corners[far], rest[far])


def test_smooth_noise_is_seeded_and_sized(rng):
    p = rng.uniform(-1, 1, (500, 3))
    a = smooth_noise(p, np.random.default_rng(3), 0.005, 0.15)
    b = smooth_noise(p, np.random.default_rng(3), 0.005, 0.15)
    assert np.array_equal(a, b)
    assert 0.002 < np.sqrt((a**2).mean()) < 0.01


# ------------------------------------------------------------------------------------ simulations
def test_cloth_falls_onto_sphere_and_rests_without_penetration(cloth_on_sphere, sphere):
    cloth, res = cloth_on_sphere
    v = res.vertices
    assert res.stats["is_finite"]
    assert res.stats["num_inside_before_pushout"] == 0  # the simulator itself kept the cloth out
    assert res.num_inside_body == 0
    r = np.linalg.norm(v, axis=1)
    assert r.min() > 0.2 * (1 - 0.015) - 1e-4
    centre = v[np.argmin(np.linalg.norm(cloth.vertices[:, :2], axis=1))]
    # It fell (started 6 cm above the top) and is held up by the sphere near its top.
    assert centre[2] == pytest.approx(0.2, abs=CONTACT_TOL + 0.003)
    # The overhanging corners drape below the top of the sphere.
    assert v[:, 2].min() < 0.15
    assert res.max_stretch < 0.15
    assert res.num_frames == TEST.max_frames


def test_cloth_rests_on_box():
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.2))  # top face at z = 0.1
    cloth = grid_cloth(8, 0.1, 0.16)
    res = api.drape(cloth, np.asarray(box.vertices), np.asarray(box.faces), None, TEST, seed=0)
    assert res.stats["num_inside_before_pushout"] == 0
    np.testing.assert_allclose(res.vertices[:, 2], 0.1 + TEST.contact_radius_m, atol=0.003)


def test_pinned_vertices_stay_put(sphere):
    cloth = grid_cloth(8, 0.25, 0.3)  # no support below the corners
    pins = np.array([0, 7])
    res = api.drape(cloth, *sphere, pins, TEST, seed=0)
    np.testing.assert_allclose(res.vertices[pins], cloth.vertices[pins], atol=1e-6)
    free = np.setdiff1d(np.arange(cloth.num_vertices), pins)
    assert res.vertices[free, 2].mean() < cloth.vertices[free, 2].mean() - 0.02


def test_loose_tube_drops_onto_hips(waisted_body):
    # A loose tube around the "waist" of a body of revolution (waist radius 0.1 m, hips 0.16 m):
    # nothing holds it, so it drops under gravity until the widening hips catch it (it hangs on the
    # body instead of floating where it was built), without passing into the body.
    bv, bf = waisted_body
    garment, top, bottom = tube(6, 24, 0.3, 0.1, 0.13, 0.13)
    res = api.drape(garment, bv, bf, None, replace(TEST, max_frames=30), seed=0)
    v = res.vertices
    assert v[bottom, 2].mean() < 0.1 - 0.05  # dropped
    # Caught where the hip radius reaches the tube radius (z = 0 on the profile), not below it.
    assert v[bottom, 2].mean() > -0.04
    assert res.stats["num_inside_before_pushout"] == 0
    assert np.linalg.norm(v[top, :2], axis=1).mean() == pytest.approx(0.13, abs=0.015)


def test_moving_sphere_pushes_cloth_up(sphere):
    # Weightless cloth at z = 0; the sphere rises from below through it (deform with 2 keyframes).
    sv, sf = sphere
    cloth = grid_cloth(10, 0.3, 0.0)
    seq = np.stack([sv + [0.0, 0.0, -0.25], sv + [0.0, 0.0, 0.1]])
    cfg = replace(TEST, gravity=False, transition_frames=15, settle_frames=3, initial_noise_m=0.0)
    res = api.deform(cloth, seq, sf, None, cfg, seed=0)
    centre = np.argmin(np.linalg.norm(cloth.vertices[:, :2], axis=1))
    assert res.vertices[centre, 2] > 0.1 + 0.2 - CONTACT_TOL - 0.01  # carried on top of the sphere
    assert count_inside(res.vertices, seq[-1], sf) == 0
    assert res.stats["num_keyframes"] == 2


def test_collider_bounds_grow_with_unannounced_motion(sphere):
    # The sphere rises 0.3 m although only its start was announced: the simulator must enlarge the
    # collider's bounds, or the pipeline would cull the cloth (outside the start box) and the
    # sphere would pass through it.
    from garverse.sim.cloth import ClothSimulator

    sv, sf = sphere
    cloth = grid_cloth(8, 0.3, 0.3)
    sim = ClothSimulator(cloth, sv, sf, replace(TEST, gravity=False, initial_noise_m=0.0))
    for k in range(1, 13):
        sim.step_frame(sv + [0.0, 0.0, 0.3 * min(k / 10, 1.0)])
    centre = np.argmin(np.linalg.norm(cloth.vertices[:, :2], axis=1))
    assert sim.positions[centre, 2] > 0.5 - CONTACT_TOL - 0.01
    assert count_inside(sim.positions, sim.body_vertices, sf) == 0


def test_wind_blows_hanging_cloth_downwind(sphere):
    # A vertical sheet pinned along its top edge, far from the collider, in a +Y wind.
    n = 6
    x, z = np.meshgrid(np.linspace(-0.1, 0.1, n), np.linspace(0.9, 0.7, n))
    v = np.stack([x.ravel(), np.zeros(n * n), z.ravel()], axis=1)
    f = [[i * n + j, i * n + j + n, i * n + j + n + 1] for i in range(n - 1) for j in range(n - 1)]
    f += [[i * n + j, i * n + j + n + 1, i * n + j + 1] for i in range(n - 1) for j in range(n - 1)]
    sheet = TriMesh(v, np.asarray(f))
    pins = np.arange(n)  # top row
    cfg = replace(TEST, max_frames=10, initial_noise_m=0.0, wind=Wind(direction=(0.0, 1.0, 0.0), speed_m_s=5.0))
    windy = api.drape(sheet, *sphere, pins, cfg)
    calm = api.drape(sheet, *sphere, pins, replace(cfg, wind=Wind()))
    bottom = np.arange(n * (n - 1), n * n)
    assert windy.vertices[bottom, 1].mean() > calm.vertices[bottom, 1].mean() + 0.02


def test_pinned_targets_follow_sequence(sphere):
    sv, sf = sphere
    cloth = grid_cloth(6, 0.3, 0.35)
    pins = np.array([5, 0])  # deliberately unsorted
    lift = np.array([0.0, 0.0, 0.05])
    targets = np.stack([cloth.vertices[pins], cloth.vertices[pins] + lift])
    res = api.deform(cloth, np.stack([sv, sv]), sf, pins, replace(TEST, transition_frames=5, settle_frames=2),
                     pinned_targets_sequence=targets)
    np.testing.assert_allclose(res.vertices[pins], targets[-1], atol=1e-5)


def test_drape_is_deterministic(sphere, cloth_on_sphere):
    cloth, first = cloth_on_sphere
    again = api.drape(cloth, *sphere, None, TEST, seed=0)
    assert np.array_equal(first.vertices, again.vertices)
    other = api.drape(cloth, *sphere, None, TEST, seed=1)
    assert not np.array_equal(first.vertices, other.vertices)


def test_wrinkle_is_deterministic_and_stays_outside(cylinder):
    garment, top, _ = tube(8, 24, 0.3, -0.1, 0.12, 0.14)
    cfg = replace(TEST, max_frames=10, wrinkle_num_regions=2)
    a = api.wrinkle(garment, *cylinder, cfg, 7, pinned=top)
    b = api.wrinkle(garment, *cylinder, cfg, np.random.default_rng(7), pinned=top)
    assert np.array_equal(a.vertices, b.vertices)
    assert a.num_inside_body == 0 and a.stats["is_finite"]
    assert len(a.stats["regions"]["radii_m"]) == 2
    # Compressed regions and the gust make the result differ from a plain drape of the same garment.
    plain = api.drape(garment, *cylinder, top, replace(cfg, max_frames=10))
    assert not np.allclose(a.vertices, plain.vertices, atol=1e-3)


@pytest.mark.slow
def test_vbd_cloth_on_sphere(sphere):
    # VBD compiles its own kernels (~1 min on a cold cache), hence slow.
    cloth = grid_cloth(8, 0.25, 0.26)
    res = api.drape(cloth, *sphere, None, replace(TEST, solver="vbd", self_contact=False), seed=0)
    assert res.stats["is_finite"]
    assert res.num_inside_body == 0
    assert res.vertices[:, 2].max() < 0.26
