"""Metrics: hand-computed values on analytic shapes, an independent library, identities,
rigid-motion invariance and seed determinism."""

import math

import numpy as np
import pytest

from garverse.core.mesh import TriMesh
from garverse.evaluate import (boundary_iou, cap_holes, evaluate_meshes, flipped_face_fraction, silhouette_iou,
                               surface_metrics, vertex_distances, volume_iou)
from garverse.evaluate.fixtures import box_mesh, mobius_strip, plane_patch, sphere_mesh
from garverse.geometry.iou import box_iou, mask_iou
from garverse.geometry.nearest import closest_points, closest_points_brute_force
from garverse.geometry.topology import boundary_loops, directed_edges, edge_face_counts, is_edge_manifold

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


def test_exact_closest_points_match_brute_force_in_float64(rng):
    """``MeshProximity.closest_exact``: open3d's face, the point recomputed in float64 on it, equals
    the brute-force oracle to round-off (the float32 query alone is ~1e-7 off)."""
    from garverse.geometry.nearest import MeshProximity

    m = sphere_mesh(0.3, subdivisions=2)
    q = np.vstack([rng.normal(size=(300, 3)) * 0.4, m.vertices[:20] * 1.001, m.vertices[:20] * 0.999])
    exact = MeshProximity(m.vertices, m.faces).closest_exact(q)
    slow = closest_points_brute_force(m.vertices, m.faces, q)
    np.testing.assert_allclose(exact.distances, slow.distances, atol=1e-12, rtol=0)
    # (beside a vertex, points inside are as near several faces: the distance is unique, the point not)
    np.testing.assert_allclose(exact.points[:300], slow.points[:300], atol=1e-12, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(exact.points - q, axis=1), exact.distances, atol=1e-15)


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


# --- hole capping at pinched boundary vertices -------------------------------------------------

def _assert_closed_and_consistent(mesh: TriMesh) -> None:
    """Every edge has exactly two faces and they traverse it in opposite directions."""
    _, counts = edge_face_counts(mesh.faces)
    assert (counts == 2).all()
    assert is_edge_manifold(mesh.faces)  # no half-edge twice = consistent winding across every edge
    assert boundary_loops(mesh.faces) == []


def _assert_loops_are_boundary_walks(faces: np.ndarray, loops: list[np.ndarray]) -> None:
    """Each loop is simple, its consecutive pairs are boundary half-edges, and together the loops
    use every boundary half-edge exactly once."""
    half = set(map(tuple, directed_edges(faces).tolist()))
    boundary = {(a, b) for a, b in half if (b, a) not in half}
    used = []
    for lp in loops:
        assert len(set(lp.tolist())) == len(lp)
        used += list(zip(lp.tolist(), np.roll(lp, -1).tolist()))
    assert sorted(used) == sorted(boundary)


def test_bowtie_pinched_vertex_is_split_and_capped():
    # two unit squares of two triangles each, touching only at vertex 2 = (1, 1)
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 1, 0], [2, 2, 0], [1, 2, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [2, 4, 5], [2, 5, 6]])
    with pytest.raises(ValueError, match="non-manifold boundary at vertex 2"):
        boundary_loops(f)  # the default keeps refusing pinched boundaries (registration needs that)
    loops = boundary_loops(f, pinched="split")
    assert [lp.tolist() for lp in loops] == [[0, 1, 2, 3], [2, 4, 5, 6]]
    _assert_loops_are_boundary_walks(f, loops)
    capped = cap_holes(TriMesh(v, f))
    assert capped.num_vertices == 7 + 2 and capped.num_faces == 4 + 8
    np.testing.assert_allclose(capped.vertices[7:], [[0.5, 0.5, 0], [1.5, 1.5, 0]])
    _assert_closed_and_consistent(capped)


def test_box_with_two_holes_touching_at_a_vertex_caps_to_the_box():
    closed = box_mesh()
    # two faces of the box sharing exactly one vertex: removing both pinches the boundary there
    f = closed.faces
    i, j = next((i, j) for i in range(len(f)) for j in range(i + 1, len(f))
                if len(set(f[i]) & set(f[j])) == 1)
    open_box = TriMesh(closed.vertices, np.delete(f, [i, j], axis=0))
    with pytest.raises(ValueError, match="non-manifold boundary"):
        boundary_loops(open_box.faces)
    loops = boundary_loops(open_box.faces, pinched="split")
    assert sorted(sorted(lp.tolist()) for lp in loops) == sorted([sorted(f[i].tolist()), sorted(f[j].tolist())])
    capped = cap_holes(open_box)
    _assert_closed_and_consistent(capped)
    # each hole is a triangle, its planar fan refills it exactly: the volume is the box's
    assert capped.to_trimesh().volume == pytest.approx(1.0, abs=1e-12)
    assert volume_iou(open_box, closed) == pytest.approx(1.0, abs=1e-9)


def test_hole_touching_the_outer_boundary_is_its_own_loop():
    # 3 x 3-cell grid; face (1, 5, 6) touches the outer boundary only at vertex 1: there the rim and
    # the hole meet, and each must come out as its own simple loop
    grid = plane_patch(1.0, 3)
    f = grid.faces
    k = next(n for n, face in enumerate(f.tolist()) if face == [1, 5, 6])
    outer = boundary_loops(f)[0]
    assert set(f[k].tolist()) & set(outer.tolist()) == {1}
    holed = TriMesh(grid.vertices, np.delete(f, k, axis=0))
    loops = boundary_loops(holed.faces, pinched="split")
    _assert_loops_are_boundary_walks(holed.faces, loops)
    assert len(loops) == 2
    # the hole is walked against the removed face's winding: 1 -> 6 -> 5
    assert [lp.tolist() for lp in loops if len(lp) == 3] == [[1, 6, 5]]
    assert sorted(lp.tolist() for lp in loops if len(lp) > 3)[0] == outer.tolist()
    _assert_closed_and_consistent(cap_holes(holed))


def _remove_edge_disjoint_faces(faces: np.ndarray, keep_vertices: set, seed: int) -> list[int]:
    """Greedily pick faces (random order) that share no edge with each other and no vertex with
    ``keep_vertices``: removing them leaves triangular holes touching at vertices only."""
    used, picked = set(), []
    for k in np.random.default_rng(seed).permutation(len(faces)).tolist():
        face = faces[k].tolist()
        edges = {tuple(sorted((face[i], face[(i + 1) % 3]))) for i in range(3)}
        if not (edges & used or set(face) & keep_vertices):
            picked.append(k)
            used |= edges
    return picked


def test_many_touching_triangular_holes_are_each_their_own_loop():
    # holes meet two or three at a vertex: the loop through such a vertex must stay on its hole
    # (joining the wedge's own exit instead would chain neighbouring holes into one loop)
    grid = plane_patch(1.0, 12)
    rim = boundary_loops(grid.faces)[0]
    removed = _remove_edge_disjoint_faces(grid.faces, set(rim.tolist()), seed=0)
    holes_per_vertex = np.bincount(grid.faces[removed].ravel())
    assert (holes_per_vertex == 3).sum() > 5 and (holes_per_vertex == 2).sum() > 20
    holed = TriMesh(grid.vertices, np.delete(grid.faces, removed, axis=0))
    reversed_holes = grid.faces[removed][:, ::-1]  # a hole is walked against its removed face
    expected = [rim.tolist()] + [np.roll(h, -int(np.argmin(h))).tolist() for h in reversed_holes]
    got = boundary_loops(holed.faces, pinched="split", vertices=holed.vertices)
    assert sorted(lp.tolist() for lp in got) == sorted(expected)
    _assert_closed_and_consistent(cap_holes(holed))


def test_touching_holes_on_a_sphere_cap_back_to_its_volume():
    # on a curved surface too: each triangular hole's fan is planar and refills it exactly
    sphere = sphere_mesh(0.3, 2)
    removed = _remove_edge_disjoint_faces(sphere.faces, set(), seed=1)
    holed = TriMesh(sphere.vertices, np.delete(sphere.faces, removed, axis=0))
    with pytest.raises(ValueError, match="needs vertex positions"):
        boundary_loops(holed.faces, pinched="split")  # three wedges at a vertex: needs positions
    capped = cap_holes(holed)
    _assert_closed_and_consistent(capped)
    assert capped.num_vertices == sphere.num_vertices + len(removed)
    assert capped.to_trimesh().volume == pytest.approx(sphere.to_trimesh().volume, rel=1e-12)


def test_non_orientable_mesh_cannot_be_capped():
    with pytest.raises(ValueError, match="occurs twice"):
        cap_holes(mobius_strip())


# --- a metric that cannot be computed does not take the others down ---------------------------

def test_unavailable_volume_iou_keeps_the_other_metrics():
    strip = mobius_strip()
    m = evaluate_meshes(strip, strip, 5000, 5000, template=strip)
    assert m.volume_iou is None and "occurs twice" in m.unavailable["volume_iou"]
    assert set(m.unavailable) == {"volume_iou"}
    assert m.surface.chamfer_mm < ATOL_MM and m.surface.fscore[5.0] == 1.0
    assert m.vertex_distances.pred_to_gt_max_mm < ATOL_MM and m.flipped_face_fraction == 0.0
    d = m.as_dict()
    assert d["volume_iou"] is None and d["chamfer_mm"] == m.surface.chamfer_mm
    assert set(d) == set(evaluate_meshes(sphere_mesh(0.3, 1), sphere_mesh(0.3, 1), 500, 500).as_dict())


def test_missing_or_mismatched_template_makes_only_flipped_faces_unavailable():
    a = sphere_mesh(0.3, 2)
    m = evaluate_meshes(a, a, 2000, 2000)
    assert m.flipped_face_fraction is None and set(m.unavailable) == {"flipped_face_fraction"}
    m = evaluate_meshes(a, a, 2000, 2000, template=sphere_mesh(0.3, 1))
    assert "topology" in m.unavailable["flipped_face_fraction"] and m.volume_iou == 1.0


# --- per-vertex distances and flipped faces -----------------------------------------------------

def test_vertex_distances_hand_computed():
    gt = plane_patch(1.0, 4)                                    # z = 0, other tessellation
    pred = plane_patch(1.0, 10)                                 # 121 vertices, 0.1 m apart
    v = pred.vertices.copy()
    v[5 * 11 + 5, 2] = 0.004                                    # (0.5, 0.5) raised 4 mm
    v[3 * 11 + 3, 2] = 0.002                                    # (0.3, 0.3) raised 2 mm
    d = vertex_distances(pred.with_vertices(v), gt)
    assert d.pred_to_gt_max_mm == pytest.approx(4.0, abs=ATOL_MM)
    # sorted distances: 119 zeros, 2, 4; p99 sits at rank 0.99 * 120 = 118.8: 0.8 * 2 mm
    assert d.pred_to_gt_p99_mm == pytest.approx(1.6, abs=ATOL_MM)
    # the other direction against the brute-force oracle: GT vertices under the bumps are < 4 mm off
    oracle = 1000 * closest_points_brute_force(v, pred.faces, gt.vertices).distances
    assert d.gt_to_pred_max_mm == pytest.approx(oracle.max(), abs=ATOL_MM)
    assert d.gt_to_pred_p99_mm == pytest.approx(np.percentile(oracle, 99), abs=ATOL_MM)
    assert 0 < d.gt_to_pred_max_mm < 4.0
    shifted = vertex_distances(gt.with_vertices(gt.vertices + [0, 0, 0.007]), gt)
    for x in (shifted.pred_to_gt_p99_mm, shifted.pred_to_gt_max_mm, shifted.gt_to_pred_p99_mm,
              shifted.gt_to_pred_max_mm):
        assert x == pytest.approx(7.0, abs=ATOL_MM)


def test_flipped_face_fraction_one_of_n():
    ref = plane_patch(1.0, 4)                                   # 32 faces, normals +Z
    v = ref.vertices.copy()
    # vertex 20 = (1, 0) is in one face only, (15, 20, 21): (0.75, 0), (1, 0), (1, 0.25); moving it
    # across the edge 15-21 turns that face over and no other
    assert (ref.faces == 20).sum() == 1
    v[20] = [0.8, 0.3, 0.0]
    pred = ref.with_vertices(v)
    assert flipped_face_fraction(pred, ref) == pytest.approx(1 / 32)
    assert flipped_face_fraction(ref, ref) == 0.0
    assert flipped_face_fraction(_rigid(pred), _rigid(ref)) == pytest.approx(1 / 32)
    reversed_all = TriMesh(ref.vertices, ref.faces[:, ::-1])
    with pytest.raises(ValueError, match="topology"):
        flipped_face_fraction(reversed_all, ref)


# --- one IoU for masks, one for boxes -----------------------------------------------------------

def test_mask_iou_hand_computed_any_dimension():
    a = np.zeros((2, 3, 4), bool); a[0] = True                 # 12 voxels
    b = np.zeros((2, 3, 4), bool); b[:, 0] = True               # 8 voxels, 4 shared
    assert mask_iou(a, b) == pytest.approx(4 / 16)
    assert mask_iou(np.zeros(5), np.zeros(5)) == 1.0            # both empty: agreement
    assert mask_iou(np.ones(5), np.zeros(5)) == 0.0
    with pytest.raises(ValueError, match="shapes"):
        mask_iou(a, b[0])


def test_box_iou_hand_computed_and_against_rasterised_masks(rng):
    assert box_iou((0, 0, 2, 2), (1, 1, 3, 3)) == pytest.approx(1 / 7)
    assert box_iou((0, 0, 4, 4), (1, 1, 2, 2)) == pytest.approx(1 / 16)
    assert box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0
    assert box_iou((1, 1, 1, 1), (1, 1, 1, 1)) == 0.0           # zero-area boxes never match
    for _ in range(50):                                         # integer boxes = pixel masks
        boxes = []
        for _ in range(2):
            x0, x1 = np.sort(rng.integers(0, 20, 2)); y0, y1 = np.sort(rng.integers(0, 20, 2))
            boxes.append((x0, y0, x1 + 1, y1 + 1))
        masks = [np.zeros((21, 21), bool) for _ in boxes]
        for m, (x0, y0, x1, y1) in zip(masks, boxes):
            m[y0:y1, x0:x1] = True
        assert box_iou(*boxes) == pytest.approx(mask_iou(*masks), abs=1e-12)
