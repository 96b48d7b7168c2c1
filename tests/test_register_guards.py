"""Registration guards (issue 9): the orientation term by hand on two triangles, ARAP's invariances,
the strip-row smoothness against its closed form, the arc-length slide of a loop onto a smaller
opening, the similarity's scale guard, and a hand-made skirt whose hem opening is far smaller than
the template's, where the settings before the guards flip faces and the current ones do not."""

import dataclasses

import numpy as np
import pytest
import torch

from garverse.evaluate.fixtures import skirt_template, tube_grid_faces
from garverse.geometry.alignment import similarity_from_correspondences
from garverse.geometry.losses import MeshRegularizer, RowSmoothness, orientation_penalty
from garverse.geometry.metrics import flipped_face_fraction
from garverse.geometry.topology import ring_depths, row_edges, unique_edges
from garverse.register import BoundaryTarget, RegistrationConfig, fit_strip, register_garment
from garverse.register.boundary import slide_loop_onto_curve
from garverse.register.config import legacy_registration_config

#: Tolerance for closed-form values computed in float64 (a few ulps of O(1) sums).
EXACT = 1e-9


def test_orientation_penalty_two_triangles_by_hand():
    # two triangles in z = 0, both CCW seen from +z, reference normal +z
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    ref = torch.tensor([[0.0, 0, 1], [0.0, 0, 1]], dtype=torch.float64)
    assert float(orientation_penalty(v, f, ref, 0.2)) == 0.0
    # vertex 3 moved across the edge 1-2: face 1 turns over (n . r = -1), face 0 unchanged
    flipped = v.clone()
    flipped[3] = torch.tensor([0.2, 0.2, 0.0])
    assert float(orientation_penalty(flipped, f, ref, 0.0)) == pytest.approx((0 + 1.0 ** 2) / 2, abs=EXACT)
    assert float(orientation_penalty(flipped, f, ref, 0.2)) == pytest.approx((0 + 1.2 ** 2) / 2, abs=EXACT)
    # references turned by 60 and 120 degrees about x: cos 0.5 (inside the margin) and cos -0.5
    c, s = np.cos(np.deg2rad([60.0, 120.0])), np.sin(np.deg2rad([60.0, 120.0]))
    tilted = torch.tensor([[0.0, -s[0], c[0]], [0.0, -s[1], c[1]]], dtype=torch.float64)
    assert float(orientation_penalty(v, f, tilted, 0.2)) == pytest.approx((0 + 0.7 ** 2) / 2, abs=EXACT)
    # a degenerate face counts as perpendicular (n . r = 0)
    degenerate = v.clone()
    degenerate[3] = torch.tensor([0.5, 0.5, 0.0])
    assert float(orientation_penalty(degenerate, f, ref, 0.2)) == pytest.approx(0.2 ** 2 / 2, abs=EXACT)
    # smooth where it acts: float64 gradcheck at a turned-over configuration
    x = (flipped + 0.01 * torch.randn(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    assert torch.autograd.gradcheck(lambda y: orientation_penalty(y, f, ref, 0.2), (x.requires_grad_(True),))


def test_arap_zero_at_rest_and_for_rigid_motions_positive_for_shear():
    tpl = skirt_template(6, 12)
    reg = MeshRegularizer(tpl.mesh.vertices, tpl.mesh.faces)
    x = torch.as_tensor(tpl.mesh.vertices)
    assert float(reg.arap(x)) < 1e-24
    c, s = np.cos(0.7), np.sin(0.7)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert float(reg.arap(x @ rot.T + torch.tensor([0.3, -1.0, 2.0]))) < 1e-20
    shear = x.clone()
    shear[:, 0] += 0.5 * shear[:, 2]
    assert float(reg.arap(shear)) > 1e-3


def _band(num_cols: int, radius: float = 0.1):
    """Two closed rows (a loop and one ring) of a cylinder band, and its row edges."""
    th = np.linspace(0, 2 * np.pi, num_cols, endpoint=False)
    v = np.concatenate([np.stack([radius * np.cos(th), radius * np.sin(th), np.full(num_cols, z)], 1)
                        for z in (0.0, -0.02)])
    f = tube_grid_faces(2, num_cols)
    depth = ring_depths(f, len(v), np.arange(num_cols), 5)
    return v, f, row_edges(unique_edges(f), depth)


def test_row_smoothness_matches_closed_form_and_suppresses_zigzags():
    n = 24
    v, f, rows = _band(n)
    # row edges are exactly the 2n edges along the two rows (none across)
    assert len(rows) == 2 * n and ((rows < n).all(1) | (rows >= n).all(1)).all()
    term = RowSmoothness(v, rows)
    x0 = torch.as_tensor(v)
    assert float(term(x0)) < 1e-28
    assert float(term(x0 + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))) < 1e-24
    s = 2 * 0.1 * np.sin(np.pi / n)  # row edge length
    a = 0.004
    energies = {}
    for k in (1, 3, n // 2):
        bump = a * np.cos(2 * np.pi * k * (np.arange(2 * n) % n) / n)
        x = x0.clone()
        x[:, 2] += torch.as_tensor(bump)
        energies[k] = float(term(x))
        # mean of cos^2 over the row: 1/2, but 1 for the zig-zag (cos = +-1)
        expected = (1 - np.cos(2 * np.pi * k / n)) ** 2 * a ** 2 / s ** 2 * (1.0 if 2 * k == n else 0.5)
        assert energies[k] == pytest.approx(expected, rel=EXACT)
    # a frill (zig-zag) costs far more than a smooth bulge of the same amplitude
    assert energies[n // 2] > 100 * energies[1]


def _angles_monotonic(points: np.ndarray) -> bool:
    ang = np.unwrap(np.arctan2(points[:, 1], points[:, 0]))
    step = np.diff(np.r_[ang, ang[0] + np.sign(ang[-1] - ang[0]) * 2 * np.pi])
    return bool((np.sign(step) == np.sign(step[0])).all())


def test_slide_loop_onto_smaller_curve_keeps_the_loop_in_order():
    th = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    loop = np.stack([0.3 * np.cos(th), 0.3 * np.sin(th), np.zeros(40)], 1)
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False) + 0.3  # started elsewhere on the loop
    curve = np.stack([0.12 * np.cos(t) + 0.02, 0.12 * np.sin(t), -0.05 + 0.01 * np.cos(2 * t)], 1)
    slid = slide_loop_onto_curve(loop, curve)
    r = np.hypot(slid[:, 0] - 0.02, slid[:, 1])
    assert np.abs(r - 0.12).max() < 1e-3  # on the curve (chords of a 300-gon)
    assert _angles_monotonic(slid - [0.02, 0.0, 0.0])  # same order, no fold
    gaps = np.linalg.norm(np.roll(slid, -1, axis=0) - slid, axis=1)
    assert gaps.max() / gaps.min() < 1.05  # evenly shrunk, as the loop was evenly spaced
    # the reversed curve gives the same points (direction is searched)
    np.testing.assert_allclose(slide_loop_onto_curve(loop, curve[::-1]), slid, atol=2e-3)


# A hand-made hard case: the template's hem opening (r = 0.34 m) is more than twice the target's
# (a pencil skirt, r = 0.15 m), as a T-shirt's sleeve opening is to a long sleeve's cuff.
ROWS, COLS = 16, 40
WIDE_HEM = dict(hem_radius_m=0.34, length_m=0.55)
PENCIL = dict(hem_radius_m=0.15, length_m=0.5, fold_amplitude_m=0.01, num_folds=5, tilt_m=0.03)


@pytest.fixture(scope="module")
def pencil_case():
    coarse = skirt_template(ROWS, COLS, **WIDE_HEM)
    gt = skirt_template(ROWS, COLS, **PENCIL).mesh
    targets = {b.name: BoundaryTarget(b.name, gt.vertices[b.vertex_indices]) for b in coarse.boundaries}
    return coarse, gt, targets


def _max_stretch(mesh, gt) -> float:
    e = unique_edges(mesh.faces)
    lr = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    lg = np.linalg.norm(gt.vertices[e[:, 0]] - gt.vertices[e[:, 1]], axis=1)
    return float((lr / lg).max())


def test_strip_fit_onto_smaller_opening_does_not_frill(pencil_case):
    coarse, gt, targets = pencil_case
    hem = coarse.boundary("hem")
    cfg = RegistrationConfig().boundary
    fits = {name: fit_strip(coarse.mesh.vertices, coarse.mesh.faces, hem, targets["hem"], c)
            for name, c in (("new", cfg), ("old", legacy_registration_config(RegistrationConfig()).boundary))}
    centre = gt.vertices[hem.vertex_indices].mean(0)
    loops = {k: f.positions[np.searchsorted(f.vertex_indices, hem.vertex_indices)] - centre for k, f in fits.items()}
    assert not _angles_monotonic(loops["old"])  # the case is hard: the old fit folds the loop over
    assert _angles_monotonic(loops["new"])


def test_guards_stop_flips_and_tears_on_a_smaller_opening(pencil_case):
    coarse, gt, targets = pencil_case
    new = register_garment(coarse, gt, targets, RegistrationConfig())
    old = register_garment(coarse, gt, targets, legacy_registration_config(RegistrationConfig()))
    assert flipped_face_fraction(old.mesh, gt) > 0.01  # the old settings do flip faces here
    assert flipped_face_fraction(new.mesh, gt) < 0.002
    assert _max_stretch(new.mesh, gt) < 1.6
    assert np.array_equal(new.mesh.faces, coarse.mesh.faces)


def test_clamped_similarity_is_the_bounded_least_squares_optimum(rng):
    x = rng.normal(size=(40, 3))
    y = 0.5 * x @ np.diag([1.0, -1.0, -1.0]) + np.array([0.1, 0.2, -0.3]) + 0.01 * rng.normal(size=(40, 3))
    free = similarity_from_correspondences(x, y)
    assert free.scale == pytest.approx(0.5, rel=0.05)
    bounded = similarity_from_correspondences(x, y, scale_bounds=(0.8, 1.2))
    assert bounded.scale == 0.8

    def residual(sim):
        return float(((sim.apply(x) - y) ** 2).sum())

    # against a 1-D search over scales with the optimal translation at each
    best = min(residual(dataclasses.replace(bounded, scale=s, translation=y.mean(0) - s * bounded.rotation @ x.mean(0)))
               for s in np.linspace(0.8, 1.2, 401))
    assert residual(bounded) <= best + 1e-12
    np.testing.assert_allclose(bounded.rotation, free.rotation, atol=1e-12)
    with pytest.raises(ValueError, match="scale bounds"):
        similarity_from_correspondences(x, y, scale_bounds=(1.2, 0.8))


def test_scale_guard_keeps_a_mini_skirt_from_shrinking_the_template():
    # same waist and hem openings, hem 35 cm higher: the fitted strips' spread shrinks, the size does not
    coarse = skirt_template(12, 32, length_m=0.55)
    gt = skirt_template(12, 32, length_m=0.2, fold_amplitude_m=0.005).mesh
    targets = {b.name: BoundaryTarget(b.name, gt.vertices[b.vertex_indices]) for b in coarse.boundaries}
    cfg = RegistrationConfig()
    fast = dataclasses.replace(cfg, boundary=dataclasses.replace(cfg.boundary, num_iterations=100),
                               nicp=dataclasses.replace(cfg.nicp, polish_iterations=5,
                                                        stages=cfg.nicp.stages[:2]))
    new = register_garment(coarse, gt, targets, fast)
    old = register_garment(coarse, gt, targets, legacy_registration_config(fast))
    loops = sum(np.linalg.norm(np.roll(gt.vertices[b.vertex_indices], -1, 0) - gt.vertices[b.vertex_indices],
                               axis=1).sum() for b in coarse.boundaries)
    tpl_loops = sum(np.linalg.norm(np.roll(coarse.mesh.vertices[b.vertex_indices], -1, 0)
                                   - coarse.mesh.vertices[b.vertex_indices], axis=1).sum() for b in coarse.boundaries)
    rho = loops / tpl_loops
    assert old.prealignment.scale < rho / cfg.prealign_scale_tolerance  # unguarded: shrunk by the moved hem
    assert rho / cfg.prealign_scale_tolerance - 1e-9 <= new.prealignment.scale <= rho * cfg.prealign_scale_tolerance + 1e-9


def test_near_caps_equals_the_brute_force_distance_to_the_cap_fans():
    """``near_caps``: a target vertex is near a cap when its distance to the fan of an ordered
    boundary curve (triangles to the curve's centroid) is below the threshold; unordered point
    sets are skipped. Checked against the brute-force closest points of each fan."""
    import trimesh

    from garverse.core.mesh import TriMesh
    from garverse.geometry.nearest import closest_points_brute_force
    from garverse.register.pipeline import near_caps

    rng = np.random.default_rng(3)
    cyl = trimesh.creation.cylinder(radius=0.2, height=0.8, sections=48).subdivide()
    target = TriMesh(np.asarray(cyl.vertices) + rng.normal(0, 0.003, cyl.vertices.shape), np.asarray(cyl.faces))
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    curves = [np.c_[0.2 * np.cos(ang), 0.2 * np.sin(ang), np.full(40, z)] for z in (-0.4, 0.4)]
    unordered = rng.normal(0, 0.05, (30, 3))
    for distance in (0.004, 0.03):
        expect = np.zeros(target.num_vertices, dtype=bool)
        for c in curves:
            fan = np.vstack([c, c.mean(0)])
            faces = np.stack([np.arange(40), np.roll(np.arange(40), -1), np.full(40, 40)], axis=1)
            expect |= closest_points_brute_force(fan, faces, target.vertices).distances < distance
        got = near_caps(target, curves + [unordered], distance)
        assert 0 < expect.sum() < target.num_vertices
        np.testing.assert_array_equal(got, expect)
