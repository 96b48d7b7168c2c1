"""Registration: boundary strip fitting and NICP quality bounds on small fixtures, topology and
frame preservation, the evaluation-protocol bars, presets, determinism and bad input."""

import dataclasses

import numpy as np
import pytest

from garverse.core.garment import GarmentTemplate
from garverse.core.mesh import TriMesh
from garverse.evaluate.fixtures import skirt_template
from garverse.evaluate.protocol import TargetSpec, run_protocol
from garverse.register import (REGISTRATION_PRESETS, BoundaryTarget, NicpConfig, RegistrationConfig,
                               RegistrationInputError, fit_strip, nicp, register_garment)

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
    from garverse.evaluate.metrics import surface_metrics
    from garverse.evaluate.protocol import implicit_like_target

    target = implicit_like_target(gt, TargetSpec(voxel_size_m=0.008))
    res = register_garment(coarse, target, _targets(coarse, gt), FAST)
    assert np.array_equal(res.mesh.faces, coarse.mesh.faces)
    assert res.mesh.vertices.shape == coarse.mesh.vertices.shape
    before = surface_metrics(coarse.mesh, gt, 10_000).chamfer_mm
    after = surface_metrics(res.mesh, gt, 10_000).chamfer_mm
    assert after < 0.3 * before


def test_protocol_bars_noise_free(coarse, gt):
    r = run_protocol(coarse, gt, TargetSpec(voxel_size_m=0.008), FAST, num_samples=10_000)
    d = r.as_dict()
    assert d["boundary_error_median_mm"] < 5.0
    assert d["chamfer_reduction"] >= 0.70
    assert d["after"]["normal_consistency"] > d["before"]["normal_consistency"] - 0.01


def test_register_deterministic(coarse, gt):
    from garverse.evaluate.protocol import implicit_like_target

    target = implicit_like_target(gt, TargetSpec(voxel_size_m=0.01))
    cfg = dataclasses.replace(FAST, nicp=dataclasses.replace(FAST.nicp, stages=FAST.nicp.stages[:2]))
    r1 = register_garment(coarse, target, _targets(coarse, gt), cfg)
    r2 = register_garment(coarse, target, _targets(coarse, gt), cfg)
    np.testing.assert_array_equal(r1.mesh.vertices, r2.mesh.vertices)


@pytest.mark.parametrize("category", sorted(REGISTRATION_PRESETS))
def test_presets_smoke(category):
    small = skirt_template(8, 16)
    gt_small = skirt_template(8, 16, **GT_SHAPE).mesh
    base = REGISTRATION_PRESETS[category]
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
