"""Metrics: hand-computed values on analytic shapes, an independent library, identities,
rigid-motion invariance and seed determinism."""

import math

import numpy as np
import pytest

from garverse.core.mesh import TriMesh
from garverse.evaluate import boundary_iou, cap_holes, silhouette_iou, surface_metrics, volume_iou
from garverse.evaluate.fixtures import box_mesh, plane_patch, sphere_mesh
from garverse.geometry.nearest import closest_points, closest_points_brute_force
from garverse.geometry.topology import boundary_loops, is_edge_manifold

#: open3d queries run in float32: ~1e-7 relative on metre-sized scenes -> 1e-3 mm is ample.
ATOL_MM = 1e-3
#: Monte-Carlo IoU with 200k samples: standard error ~2e-3.
ATOL_IOU = 0.01
N = 20_000


def _rigid(mesh: TriMesh, angle=0.7, axis=(1.0, 2.0, 0.5), t=(0.3, -1.2, 2.0)) -> TriMesh:
    a = np.asarray(axis) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    r = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    return mesh.with_vertices(mesh.vertices @ r.T + np.asarray(t))


def test_closest_points_match_brute_force_and_trimesh(rng):
    import trimesh

    m = sphere_mesh(0.3, subdivisions=2)
    q = rng.normal(size=(200, 3)) * 0.4
    fast = closest_points(m.vertices, m.faces, q)
    slow = closest_points_brute_force(m.vertices, m.faces, q)
    np.testing.assert_allclose(fast.distances, slow.distances, atol=1e-6)
    _, d_tm, _ = trimesh.proximity.closest_point(m.to_trimesh(), q)
    np.testing.assert_allclose(fast.distances, d_tm, atol=1e-6)


def test_parallel_planes_hand_computed():
    a = plane_patch(1.0, 8, z_m=0.0)
    b = plane_patch(1.0, 5, z_m=0.007)  # 7 mm apart, different tessellation
    m = surface_metrics(a, b, N)
    assert m.chamfer_pred_to_gt_mm == pytest.approx(7.0, abs=ATOL_MM)
    assert m.chamfer_gt_to_pred_mm == pytest.approx(7.0, abs=ATOL_MM)
    assert m.chamfer_mm == pytest.approx(7.0, abs=ATOL_MM)
    assert m.normal_consistency == pytest.approx(1.0, abs=1e-9)
    assert m.fscore[5.0] == 0.0 and m.fscore[10.0] == 1.0 and m.fscore[20.0] == 1.0


def test_tilted_plane_normal_consistency_is_cos():
    theta = 0.3
    a = plane_patch(1.0, 4)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    b = a.with_vertices((a.vertices - 0.5) @ rot.T + 0.5)
    assert surface_metrics(a, b, N).normal_consistency == pytest.approx(c, abs=1e-6)


def test_concentric_spheres_chamfer_and_iou():
    inner, outer = sphere_mesh(1.0, 5), sphere_mesh(1.1, 5)
    m = surface_metrics(inner, outer, N)
    # polyhedral spheres: distance 0.1 m up to the chord sagitta (~1e-4 relative at 5 subdivisions)
    assert m.chamfer_mm == pytest.approx(100.0, rel=2e-3)
    iou = volume_iou(inner, outer)
    assert iou == pytest.approx((1.0 / 1.1) ** 3, abs=ATOL_IOU)
    # against trimesh's exact polyhedral volumes (an independent computation)
    assert iou == pytest.approx(inner.to_trimesh().volume / outer.to_trimesh().volume, abs=ATOL_IOU)


def test_cube_translation_iou_hand_computed():
    a = box_mesh((1.0, 1.0, 1.0))
    b = box_mesh((1.0, 1.0, 1.0), center_m=(0.25, 0.0, 0.0))
    assert volume_iou(a, b) == pytest.approx(0.75 / 1.25, abs=ATOL_IOU)


def test_cap_holes_closes_an_open_box():
    closed = box_mesh()
    top = closed.vertices[closed.faces].mean(1)[:, 2] > 0.49
    open_box = TriMesh(closed.vertices, closed.faces[~top])
    assert boundary_loops(open_box.faces)
    capped = cap_holes(open_box)
    assert not boundary_loops(capped.faces) and is_edge_manifold(capped.faces)
    assert capped.to_trimesh().volume == pytest.approx(1.0, abs=1e-9)
    assert volume_iou(open_box, closed) == pytest.approx(1.0, abs=1e-9)


def test_identical_inputs_are_perfect():
    m = sphere_mesh(0.5, 3)
    s = surface_metrics(m, m, N)
    assert s.chamfer_mm < ATOL_MM and s.normal_consistency == pytest.approx(1.0, abs=1e-6)
    assert all(v == 1.0 for v in s.fscore.values())
    assert volume_iou(m, m) == 1.0


def test_rigid_motion_invariance():
    a, b = sphere_mesh(0.30, 3), box_mesh((0.5, 0.4, 0.45), center_m=(0.02, 0.0, 0.01))
    m0 = surface_metrics(a, b, N, seed=3)
    m1 = surface_metrics(_rigid(a), _rigid(b), N, seed=3)
    assert m1.chamfer_mm == pytest.approx(m0.chamfer_mm, abs=ATOL_MM)
    # closest-point ties at the box's edges (two faces equally near) are broken by float32
    # round-off, which changes after the motion: a few samples swap normals, hence 1e-3
    assert m1.normal_consistency == pytest.approx(m0.normal_consistency, abs=1e-3)
    assert m1.fscore == pytest.approx(m0.fscore, abs=1e-3)
    assert volume_iou(_rigid(a), _rigid(b)) == pytest.approx(volume_iou(a, b), abs=ATOL_IOU)


def test_seed_determinism():
    a, b = sphere_mesh(0.3, 3), sphere_mesh(0.32, 2)
    assert surface_metrics(a, b, 5000, seed=7) == surface_metrics(a, b, 5000, seed=7)
    assert surface_metrics(a, b, 5000, seed=7) != surface_metrics(a, b, 5000, seed=8)
    assert volume_iou(a, b, 20_000, seed=1) == volume_iou(a, b, 20_000, seed=1)


def _circle(radius, z=0.0, n=256):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(t), radius * np.sin(t), np.full(n, z)], 1)


def test_boundary_iou_hand_computed_torus():
    # tubes of radius r around two coaxial circles shifted by d along the axis: by Pappus both the
    # intersection and the union are solids of revolution of the disc lens, IoU = A / (2 pi r^2 - A)
    r, d = 0.01, 0.008
    lens = 2 * r * r * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r * r - d * d)
    expected = lens / (2 * math.pi * r * r - lens)
    got = boundary_iou([_circle(0.2, 0.0, 2048)], [_circle(0.2, d, 2048)], radius_m=r, num_samples=400_000)
    assert got == pytest.approx(expected, abs=0.015)
    assert boundary_iou([_circle(0.2)], [_circle(0.2)], radius_m=r) == 1.0


def test_silhouette_iou_hand_computed():
    a = np.zeros((10, 10), bool); a[:, :6] = True
    b = np.zeros((10, 10), bool); b[:, 3:] = True
    assert silhouette_iou(a, b) == pytest.approx(30 / 100)
    assert silhouette_iou(a, a) == 1.0
    assert silhouette_iou(np.zeros((4, 4)), np.zeros((4, 4))) == 1.0
    with pytest.raises(ValueError):
        silhouette_iou(a, b[:5])


def test_empty_and_nan_meshes_raise():
    good = sphere_mesh(0.3, 1)
    with pytest.raises(ValueError, match="empty"):
        surface_metrics(TriMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), good)
    bad = good.with_vertices(np.where(np.arange(len(good.vertices))[:, None] == 0, np.nan, good.vertices))
    with pytest.raises(ValueError, match="NaN"):
        volume_iou(bad, good)
