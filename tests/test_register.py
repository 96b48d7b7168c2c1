"""Registration: boundary strip fitting and NICP quality bounds on small fixtures, topology and
frame preservation, the evaluation-protocol bars, presets, determinism and bad input."""

import dataclasses

import numpy as np
import pytest

from garverse.core.garment import GarmentTemplate
from garverse.core.mesh import TriMesh
from garverse.evaluate.fixtures import skirt_template
from garverse.register.protocol import TargetSpec, run_protocol
from garverse.core.categories import CATEGORIES
from garverse.register import (BoundaryTarget, NicpConfig, RegistrationConfig, RegistrationInputError, fit_strip,
                               nicp, register_garment, registration_config, rim_curve_from_band,
                               similarity_from_correspondences)

ROWS, COLS = 16, 40
GT_SHAPE = dict(fold_amplitude_m=0.02, num_folds=5, tilt_m=0.04, hem_wave_m=0.03, length_m=0.6, hem_radius_m=0.3)
FAST = RegistrationConfig(
    boundary=dataclasses.replace(RegistrationConfig().boundary, num_iterations=150),
    nicp=dataclasses.replace(NicpConfig(), polish_iterations=20))


@pytest.fixture(scope="module")
def coarse():
    return skirt_template(ROWS, COLS)


@pytest.fixture(scope="module")
def gt():
    return skirt_template(ROWS, COLS, **GT_SHAPE).mesh


def _targets(template: GarmentTemplate, gt_mesh: TriMesh) -> dict:
    return {b.name: BoundaryTarget(b.name, gt_mesh.vertices[b.vertex_indices]) for b in template.boundaries}


def test_fit_strip_reaches_target_curve(coarse, gt):
    hem = coarse.boundary("hem")
    target = gt.vertices[hem.vertex_indices]
    fit = fit_strip(coarse.mesh.vertices, coarse.mesh.faces, hem, BoundaryTarget("hem", target))
    loop_local = np.searchsorted(fit.vertex_indices, hem.vertex_indices)
    before = np.linalg.norm(coarse.mesh.vertices[hem.vertex_indices] - target, axis=1)
    from scipy.spatial import cKDTree
    from garverse.geometry.sampling import resample_polyline

    err, _ = cKDTree(resample_polyline(target, 5e-4)).query(fit.positions[loop_local])
    assert np.median(before) > 0.03  # the start is far off
    assert np.median(err) < 0.003


def test_nicp_recovers_known_affine_and_keeps_frame(coarse):
    # target = template under a known smooth (affine) motion, far from the origin: NICP with the
    # boundary loops as landmarks must recover it, in the input frame
    a = np.array([[1.05, 0.03, 0.0], [-0.02, 0.97, 0.04], [0.0, 0.02, 1.02]])
    shift = np.array([100.0, -50.0, 3.0])
    src = coarse.mesh.with_vertices(coarse.mesh.vertices + shift)
    moved = (coarse.mesh.vertices @ a.T) + np.array([0.01, 0.02, -0.015]) + shift
    target = coarse.mesh.with_vertices(moved)
    lm = np.concatenate([b.vertex_indices for b in coarse.boundaries])
    res = nicp(src, target, lm, moved[lm], NicpConfig(polish_iterations=10))
    err = np.linalg.norm(res.vertices - moved, axis=1)
    start = np.linalg.norm(src.vertices - moved, axis=1)
    assert np.median(start) > 0.01
    assert np.median(err) < 1e-3 and err.max() < 5e-3


def test_register_preserves_topology_and_improves(coarse, gt):
    from garverse.geometry.metrics import surface_metrics
    from garverse.register.protocol import implicit_like_target

    target = implicit_like_target(gt, TargetSpec(voxel_size_m=0.008))
    res = register_garment(coarse, target, _targets(coarse, gt), FAST)
    assert np.array_equal(res.mesh.faces, coarse.mesh.faces)
    assert res.mesh.vertices.shape == coarse.mesh.vertices.shape
    before = surface_metrics(coarse.mesh, gt, 10_000).chamfer_mm
    after = surface_metrics(res.mesh, gt, 10_000).chamfer_mm
    assert after < 0.3 * before


@pytest.mark.parametrize("kind", ["curve", "band"])
def test_protocol_bars_noise_free(coarse, gt, kind):
    # band: the target surface inside 15 mm tubes around the true boundaries, closed by caps; the
    # rim extraction must find the crease (the strip-to-band fit alone left ~11 mm on the templates)
    r = run_protocol(coarse, gt, TargetSpec(voxel_size_m=0.008), FAST, boundary_kind=kind, num_samples=10_000)
    d = r.as_dict()
    assert d["boundary_error_median_mm"] < 5.0
    if kind == "band":
        assert d["rim_error_median_mm"] < 3.0 and d["crease_fraction"] > 0.9
    assert d["chamfer_reduction"] >= 0.70
    assert d["after"]["normal_consistency"] > d["before"]["normal_consistency"] - 0.01


def test_register_deterministic(coarse, gt):
    from garverse.register.protocol import implicit_like_target

    target = implicit_like_target(gt, TargetSpec(voxel_size_m=0.01))
    cfg = dataclasses.replace(FAST, nicp=dataclasses.replace(FAST.nicp, stages=FAST.nicp.stages[:2]))
    r1 = register_garment(coarse, target, _targets(coarse, gt), cfg)
    r2 = register_garment(coarse, target, _targets(coarse, gt), cfg)
    np.testing.assert_array_equal(r1.mesh.vertices, r2.mesh.vertices)


@pytest.mark.parametrize("category", CATEGORIES)
def test_presets_smoke(category):
    small = skirt_template(8, 16)
    gt_small = skirt_template(8, 16, **GT_SHAPE).mesh
    base = registration_config(category)
    cfg = dataclasses.replace(
        base, boundary=dataclasses.replace(base.boundary, num_iterations=5),
        nicp=dataclasses.replace(base.nicp, polish_iterations=2,
                                 stages=tuple(dataclasses.replace(s, max_iterations=1) for s in base.nicp.stages)))
    res = register_garment(small, gt_small, _targets(small, gt_small), cfg)
    assert np.isfinite(res.mesh.vertices).all()
    assert len(res.nicp.iterations_per_stage) == len(base.nicp.stages)


def test_bad_inputs_raise_clear_errors(coarse, gt):
    t = _targets(coarse, gt)
    empty = TriMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    with pytest.raises(RegistrationInputError, match="empty"):
        register_garment(coarse, empty, t)
    nan = gt.with_vertices(np.where(np.arange(gt.num_vertices)[:, None] == 3, np.nan, gt.vertices))
    with pytest.raises(RegistrationInputError, match="NaN"):
        register_garment(coarse, nan, t)
    f = gt.faces
    nonmanifold = TriMesh(np.vstack([gt.vertices, [[0.0, 0.0, 5.0]]]),
                          np.vstack([f, [[f[0, 0], f[0, 1], gt.num_vertices]]]))
    with pytest.raises(RegistrationInputError, match="non-manifold"):
        register_garment(coarse, nonmanifold, t)
    with pytest.raises(RegistrationInputError, match="sizes differ"):
        register_garment(coarse, gt.with_vertices(gt.vertices * 1000.0), t)
    with pytest.raises(RegistrationInputError, match="missing target boundary"):
        register_garment(coarse, gt, {"hem": t["hem"]})
    with pytest.raises(RegistrationInputError, match="no boundary annotations"):
        register_garment(coarse.mesh, gt, t)
    with pytest.raises(ValueError, match="NaN"):
        BoundaryTarget("hem", np.full((5, 3), np.nan))


def _rotation(axis, angle_deg):
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(angle_deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def test_similarity_from_correspondences_exact(rng):
    x = rng.normal(size=(50, 3))
    r, s, t = _rotation((1.0, -2.0, 0.5), 40.0), 1.7, np.array([0.3, -4.0, 2.0])
    sim = similarity_from_correspondences(x, s * x @ r.T + t)
    np.testing.assert_allclose(sim.rotation, r, atol=1e-12)
    assert sim.scale == pytest.approx(s, rel=1e-12) and sim.rotation_angle_deg == pytest.approx(40.0, abs=1e-9)
    np.testing.assert_allclose(sim.translation, t, atol=1e-12)
    rigid = similarity_from_correspondences(x, x @ r.T + t, with_scale=False)
    assert rigid.scale == 1.0
    np.testing.assert_allclose(rigid.apply(x), x @ r.T + t, atol=1e-12)
    # a mirrored target: the best *proper* rotation, never a reflection
    mirrored = similarity_from_correspondences(x, x * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(mirrored.rotation) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="collinear"):
        similarity_from_correspondences(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), rng.normal(size=(5, 3)))


def _l_band(radius=0.25, tube=0.015, bevel=0.0, n=6000, seed=0):
    """Band of a closed drum around its rim circle (radius ``radius`` at z = 0): the wall
    z in [-tube, 0] and the cap annulus [radius - tube, radius], the corner cut by ``bevel``
    (as marching cubes rounds it); the true rim is the sharp corner."""
    g = np.random.default_rng(seed)
    th = g.uniform(0, 2 * np.pi, n)
    u = g.uniform(bevel, tube, n)
    wall = g.random(n) < 0.5
    rad = np.where(wall, radius, radius - u)
    z = np.where(wall, -u, 0.0)
    b = g.uniform(0, 1, n // 4)  # the bevel: a 45-degree chamfer joining (r, -bevel) and (r - bevel, 0)
    th_b = g.uniform(0, 2 * np.pi, n // 4)
    rad = np.r_[rad, radius - bevel * b]
    z = np.r_[z, -bevel * (1 - b)]
    th = np.r_[th, th_b]
    return np.stack([rad * np.cos(th), rad * np.sin(th), z], 1)


def _circle(radius, n=512):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)], 1)


@pytest.mark.parametrize("axis_known", [True, False])
def test_rim_curve_from_band_finds_sharp_corner(axis_known):
    band = _l_band(bevel=0.004)
    rim, crease = rim_curve_from_band(band, _circle(0.25) if axis_known else None)
    err = np.hypot(np.hypot(rim[:, 0], rim[:, 1]) - 0.25, rim[:, 2])
    # the bevel's nearest point is 4 / (2 sqrt 2) = 1.4 mm off the corner; the leg lines meet at it
    assert crease > 0.95
    assert np.median(err) < 3e-4 and err.max() < 1e-3
    # the rim goes all around the loop
    ang = np.sort(np.arctan2(rim[:, 1], rim[:, 0]))
    assert np.diff(np.r_[ang, ang[0] + 2 * np.pi]).max() < 0.1


def test_rim_curve_from_flat_band_falls_back_to_axis():
    # no crease (garment and cap coplanar): the rim is the axis projected onto the band
    g = np.random.default_rng(1)
    th, rad = g.uniform(0, 2 * np.pi, 5000), g.uniform(0.235, 0.265, 5000)
    band = np.stack([rad * np.cos(th), rad * np.sin(th), np.full(5000, 0.01)], 1)
    rim, crease = rim_curve_from_band(band, _circle(0.25))
    assert crease < 0.05
    np.testing.assert_allclose(rim[:, 2], 0.01, atol=1e-9)
    np.testing.assert_allclose(np.hypot(rim[:, 0], rim[:, 1]), 0.25, atol=2e-3)


def test_prealignment_recovers_known_similarity():
    # target = the (asymmetric) template under a known similarity: the pre-alignment on the fitted
    # boundary strips must find it, and the registration must land on the moved template
    tpl = skirt_template(ROWS, COLS, tilt_m=0.05, hem_wave_m=0.04)
    r, s, t = _rotation((1.0, 0.5, 0.2), 12.0), 1.15, np.array([0.05, -0.03, 0.04])
    moved = s * tpl.mesh.vertices @ r.T + t
    target = tpl.mesh.with_vertices(moved)
    targets = {b.name: BoundaryTarget(b.name, moved[b.vertex_indices]) for b in tpl.boundaries}
    res = register_garment(tpl, target, targets, FAST)
    sim = res.prealignment
    assert sim is not None
    assert np.rad2deg(np.arccos(np.clip((np.trace(sim.rotation.T @ r) - 1) / 2, -1, 1))) < 0.5
    assert sim.scale == pytest.approx(s, rel=0.01)
    assert np.linalg.norm(sim.apply(tpl.mesh.vertices) - moved, axis=1).max() < 0.01
    err = np.linalg.norm(res.mesh.vertices - moved, axis=1)
    assert np.median(np.linalg.norm(tpl.mesh.vertices - moved, axis=1)) > 0.05
    assert np.median(err) < 2e-3
