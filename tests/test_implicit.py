"""The pixel-aligned implicit fine surface (paper §4.3, issue 9): projection into the crop, the
coarse prior's signed distances, occupancy labels, narrow-band extraction against its per-voxel
oracle and an analytic sphere, the ablation flags, and the smoke training run."""

import json
import math
import pickle

import numpy as np
import pytest
import torch
import trimesh

from garverse.cli.main import main as cli_main
from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.geometry.metrics import chamfer_distance_mm
from garverse.geometry.topology import boundary_loops
from garverse.io.synth_items import read_synth_index
from garverse.models.coarse import CropBox, coarse_input
from garverse.models.implicit import (NORMAL_CHANNELS, NUM_INPUT_CHANNELS, NUM_POINT_CHANNELS, PRIOR_CHANNELS,
                                      CoarsePrior, ImplicitSurface, ImplicitView, coarse_prior, implicit_input,
                                      load_implicit_surface, point_scale_m, query_features, query_occupancy,
                                      sample_features)
from garverse.recon.fine_surface import (band_occupancy, band_occupancy_reference, extract_band_surface, worn_on_body,
                                         extract_surface, grid_signed_distance)
from garverse.train.implicit import (IMPLICIT_PRESETS, ImplicitSampling, ImplicitTrainConfig, implicit_loss,
                                     implicit_metrics, load_implicit_dataset, mirror_implicit_sample, occupancy_iou,
                                     sample_query_points, train_implicit)

SMOKE = IMPLICIT_PRESETS["smoke"]
#: Geometric tolerances (m): float32 / facet round-off, and the icosphere's facet error (subdivision
#: 4 of a 0.3 m sphere: < 1 mm from the true sphere).
ATOL_POINT = 1e-5
FACET_M = 2e-3


def _open_unit_box() -> TriMesh:
    """The cube [-0.5, 0.5]³ without its top face (faces CCW seen from outside)."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    keep = box.face_normals[:, 2] < 0.5
    return TriMesh(np.asarray(box.vertices), np.asarray(box.faces)[keep])


def _sphere(radius: float, subdivisions: int = 4) -> TriMesh:
    s = trimesh.creation.icosphere(subdivisions, radius=radius)
    return TriMesh(np.asarray(s.vertices), np.asarray(s.faces))


def _sphere_with_hole(radius: float) -> TriMesh:
    """An open sphere: the faces above z = 0.8 r removed."""
    s = _sphere(radius)
    keep = s.vertices[s.faces].mean(1)[:, 2] < 0.8 * radius
    return TriMesh(s.vertices, s.faces[keep])


def _front_camera(size: int = 64, distance: float = 3.0) -> PerspectiveCamera:
    """A camera on -Y looking at the origin (the subject faces -Y), Z up."""
    return PerspectiveCamera.look_at(np.array([0.0, -distance, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                     20.0, size, size)


# --- projection into the crop ----------------------------------------------------------------------


def test_projection_lands_at_the_expected_crop_pixel():
    cam = PerspectiveCamera(100.0, 100.0, 32.0, 32.0, 64, 64, np.eye(4))
    box = CropBox(10.0, 20.0, 40.0)
    # u = 100 * 0.1 / 1 + 32 = 42, v = 100 * 0.05 / 1 + 32 = 37 (image pixels)
    q = query_features(np.array([[0.1, 0.05, 1.0]]), cam, box, 0.8, None)[0]
    # normalised crop coordinates 2 (u - x0) / side - 1
    assert q[0].item() == pytest.approx(2 * (42 - 10) / 40 - 1, abs=ATOL_POINT)  # 0.6
    assert q[1].item() == pytest.approx(2 * (37 - 20) / 40 - 1, abs=ATOL_POINT)  # -0.15
    # depth (z - z_ref) / h, h = side z_ref / (2 f) = 40 * 0.8 / 200 = 0.16 m
    assert point_scale_m(cam, box, 0.8) == pytest.approx(0.16)
    assert q[2].item() == pytest.approx((1.0 - 0.8) / 0.16, abs=ATOL_POINT)
    assert torch.all(q[3:] == 0)  # no prior given
    # Sampling a feature map whose channels hold each crop pixel's centre (i + 0.5, j + 0.5) in
    # 64-px crop pixels returns the point's crop position (u - x0, v - y0) * 64 / side.
    s = 64
    ramp = torch.arange(s, dtype=torch.float32) + 0.5
    fmap = torch.stack([ramp[None, :].expand(s, s), ramp[:, None].expand(s, s)])[None]
    got = sample_features(fmap, q[None, None, 0:2])[0, 0]
    torch.testing.assert_close(got, torch.tensor([(42 - 10) * s / 40, (37 - 20) * s / 40]), atol=1e-4, rtol=0)


def test_projection_matches_the_numpy_camera_and_rotates_the_offsets():
    cam = _front_camera()
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.3, 0.3, (50, 3))
    box = CropBox(5.0, 7.0, 50.0)
    prior = CoarsePrior(rng.normal(size=50) * 0.01, rng.normal(size=(50, 3)) * 0.01)
    q = query_features(p, cam, box, 3.0, prior).double().numpy()
    uv, z = cam.project(p)
    h = point_scale_m(cam, box, 3.0)
    np.testing.assert_allclose(q[:, 0], 2 * (uv[:, 0] - 5.0) / 50.0 - 1, atol=ATOL_POINT)
    np.testing.assert_allclose(q[:, 1], 2 * (uv[:, 1] - 7.0) / 50.0 - 1, atol=ATOL_POINT)
    np.testing.assert_allclose(q[:, 2], (z - 3.0) / h, atol=ATOL_POINT)
    np.testing.assert_allclose(q[:, 3], prior.signed_distance_m / h, atol=ATOL_POINT)
    np.testing.assert_allclose(q[:, 4:7], prior.offset_world @ cam.world_to_camera[:3, :3].T / h, atol=ATOL_POINT)


def test_mirror_is_the_reflection_of_the_scene_in_the_camera_plane():
    """Oracle: the points' channels of the scene reflected in the plane through the camera centre and
    the crop's centre column (here the principal point's) are the mirrored sample's; the image is
    flipped with the normals' x negated (hand-computed)."""
    cam = _front_camera()
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.3, 0.3, (40, 3))
    prior = CoarsePrior(rng.normal(size=40) * 0.01, rng.normal(size=(40, 3)) * 0.01)
    side = 50.0
    box = CropBox(cam.cx - side / 2, 7.0, side)
    x_axis = cam.world_to_camera[0, :3]  # the camera's x in world coordinates
    eye = cam.center_world
    p_m = p - 2.0 * ((p - eye) @ x_axis)[:, None] * x_axis
    prior_m = CoarsePrior(prior.signed_distance_m, prior.offset_world - 2.0 * (prior.offset_world @ x_axis)[:, None]
                          * x_axis)
    q = query_features(p, cam, box, 3.0, prior)
    image = torch.rand(NUM_INPUT_CHANNELS, 8, 8, generator=torch.Generator().manual_seed(0))
    m_image, m_points = mirror_implicit_sample(image, q)
    torch.testing.assert_close(m_points, query_features(p_m, cam, box, 3.0, prior_m), atol=ATOL_POINT, rtol=0)
    x_channels = [5, 8]  # front_x, back_x
    for j in range(8):
        keep = [c for c in range(NUM_INPUT_CHANNELS) if c not in x_channels]
        torch.testing.assert_close(m_image[keep, :, j], image[keep, :, 7 - j])
        torch.testing.assert_close(m_image[x_channels, :, j], -image[x_channels, :, 7 - j])
    back = mirror_implicit_sample(m_image, m_points)
    torch.testing.assert_close(back[0], image)
    torch.testing.assert_close(back[1], q)
    with pytest.raises(ValueError, match="mirror_probability"):
        ImplicitTrainConfig(mirror_probability=-0.1)


def test_image_crop_and_point_sampling_line_up():
    """A linear ramp image (red = column index): the crop sampled at a point's projection gives the
    ramp's value at the point's u, through the whole input chain (crop box, pooling, sampling)."""
    size = 64
    cam = PerspectiveCamera(100.0, 100.0, 40.0, 40.0, 80, 80, np.eye(4))
    rgb = np.zeros((80, 80, 3), dtype=np.uint8)
    rgb[..., 0] = np.arange(80, dtype=np.uint8)[None, :]
    amodal = np.zeros((80, 80), dtype=bool)
    amodal[20:60, 25:55] = True
    normals = np.zeros((80, 80, 3))
    normals[..., 2] = -1.0
    image, box = implicit_input(rgb, amodal, amodal, normals, -normals, size, 0.15)
    assert image.shape == (NUM_INPUT_CHANNELS, size, size)
    torch.testing.assert_close(image[:5], coarse_input(rgb, amodal, amodal, size, 0.15))
    p = np.array([[0.03, -0.02, 1.0], [-0.07, 0.1, 1.2]])  # inside the garment's box
    uv, _ = cam.project(p)
    q = query_features(p, cam, box, 1.0, None)
    got = sample_features(image[None], q[None, :, 0:2])[0]
    # pixel u (centre u + 0.5) holds 2 u / 255 - 1: the continuous ramp is 2 (x - 0.5) / 255 - 1
    np.testing.assert_allclose(got[:, 0].numpy(), 2 * (uv[:, 0] - 0.5) / 255 - 1, atol=1e-4)
    np.testing.assert_allclose(got[:, 7].numpy(), -1.0, atol=1e-5)  # front normal z
    np.testing.assert_allclose(got[:, 4].numpy(), 1.0, atol=1e-5)  # amodal mask


# --- coarse prior ---------------------------------------------------------------------------------


def test_coarse_prior_on_a_capped_open_box():
    box = _open_unit_box()
    assert len(boundary_loops(box.faces)) == 1  # open: the top is missing and gets capped
    p = np.array([[0.0, 0.0, 0.0],     # centre: 0.5 from every face, inside
                  [0.4, 0.0, 0.0],     # 0.1 inside the +x face
                  [0.0, 0.0, 0.7],     # 0.2 above the missing (capped) top: outside
                  [0.0, 0.0, -0.8],    # 0.3 below the bottom
                  [0.8, 0.8, 0.0]])    # beside the vertical edge at (0.5, 0.5): sqrt(0.18)
    prior = coarse_prior(p, box)
    np.testing.assert_allclose(prior.signed_distance_m, [-0.5, -0.1, 0.2, 0.3, math.sqrt(0.18)], atol=1e-9)
    np.testing.assert_allclose(prior.offset_world[1:4], [[-0.1, 0, 0], [0, 0, 0.2], [0, 0, -0.3]], atol=1e-9)
    np.testing.assert_allclose(prior.offset_world[4], [0.3, 0.3, 0.0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(prior.offset_world, axis=1), np.abs(prior.signed_distance_m), atol=1e-9)


def test_coarse_prior_sign_on_an_open_sphere():
    r = 0.3
    sphere = _sphere_with_hole(r)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(400, 3))
    d[:, 2] = -np.abs(d[:, 2])  # the lower half, away from the hole's cap
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radii = rng.choice([0.1, 0.2, 0.35, 0.5], size=400)
    prior = coarse_prior(d * radii[:, None], sphere)
    np.testing.assert_allclose(prior.signed_distance_m, radii - r, atol=FACET_M)
    assert np.all(np.sign(prior.signed_distance_m) == np.sign(radii - r))
    # above the hole, the cap (the plane of the hole's rim) closes the sphere: inside below it
    up = coarse_prior(np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.4]]), sphere).signed_distance_m
    assert up[0] < 0 < up[1]


# --- occupancy labels -----------------------------------------------------------------------------


def test_query_points_are_labelled_by_the_capped_garment():
    radius, height, sections = 0.2, 0.6, 64
    cyl = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    side = np.abs(cyl.face_normals[:, 2]) < 0.5
    tube = TriMesh(np.asarray(cyl.vertices), np.asarray(cyl.faces)[side])  # open at both ends
    coarse = TriMesh(tube.vertices * [0.95, 0.95, 1.0], tube.faces)
    sampling = ImplicitSampling(num_surface=1500, num_band=1000, num_uniform=500, band_m=0.04)
    q = sample_query_points(tube, coarse, sampling, np.random.default_rng(2))
    assert len(q) == 3000 and q.points.dtype == np.float32
    p = q.points.astype(np.float64)
    rho = np.linalg.norm(p[:, :2], axis=1)
    inside = (rho < radius) & (np.abs(p[:, 2]) < height / 2)
    # distance to the capped cylinder's surface; the 64-gon is within 0.25 mm of the circle
    dist = np.where(inside, np.minimum(radius - rho, height / 2 - np.abs(p[:, 2])),
                    np.hypot(np.maximum(rho - radius, 0), np.maximum(np.abs(p[:, 2]) - height / 2, 0)))
    clear = dist > 1e-3
    assert clear.mean() > 0.8
    np.testing.assert_array_equal(q.occupancy[clear], inside[clear])
    assert 0.2 < q.occupancy.mean() < 0.8
    # the band points lie within band_m of the capped coarse garment (their prior says so too)
    band = q.prior.signed_distance_m[1500:2500]
    assert np.abs(band).max() <= sampling.band_m + 1e-6
    np.testing.assert_allclose(np.linalg.norm(q.prior.offset_world, axis=1), np.abs(q.prior.signed_distance_m),
                               atol=1e-5)


# --- narrow-band extraction ------------------------------------------------------------------------


def _sphere_occupancy(radius: float, width_m: float = 0.003):
    def fn(points: np.ndarray, prior: CoarsePrior) -> np.ndarray:
        return 1.0 / (1.0 + np.exp((np.linalg.norm(points, axis=1) - radius) / width_m))
    return fn


def test_band_occupancy_equals_its_per_voxel_oracle():
    fn = _sphere_occupancy(0.31)
    coarse = _sphere_with_hole(0.3)
    for block in (1, 3, 4, 8):
        fast = band_occupancy(fn, coarse, 0.03, 0.02, block_voxels=block)
        slow = band_occupancy_reference(fn, coarse, 0.03, 0.02)
        assert fast.occupancy.shape == slow.occupancy.shape
        np.testing.assert_allclose(fast.occupancy, slow.occupancy, atol=1e-12, rtol=0)
        assert fast.num_queries == slow.num_queries


def test_grid_signs_by_region_equal_the_per_point_winding_numbers(monkeypatch):
    """``grid_signed_distance`` on a closed, self-intersecting soup (two overlapping spheres: winding
    number 2 where they overlap) equals ``capped_signed_distance`` voxel by voxel, and asks the
    winding number of a small part of the voxels."""
    import garverse.recon.fine_surface as fs
    from garverse.models.implicit import capped_signed_distance

    a, b = _sphere(0.2, 3), _sphere(0.15, 3)
    soup = TriMesh(np.vstack([a.vertices, b.vertices + [0.22, 0.0, 0.0]]),
                   np.vstack([a.faces, b.faces + len(a.vertices)]))
    voxel = 0.01
    origin = np.array([-0.3, -0.25, -0.25])
    ijk = np.indices((63, 51, 51)).reshape(3, -1).T
    p = origin + ijk * voxel
    d_ref, c_ref = capped_signed_distance(p, soup)
    band = np.flatnonzero(np.abs(d_ref) < 0.06)  # a band, as the fine level asks (holes in the grid)
    asked = []
    real = fs.inside_mask
    monkeypatch.setattr(fs, "inside_mask", lambda q, v, f: asked.append(len(q)) or real(q, v, f))
    d, c = grid_signed_distance(p[band], ijk[band], soup)
    np.testing.assert_array_equal(np.sign(d), np.sign(d_ref[band]))
    np.testing.assert_allclose(d, d_ref[band], atol=1e-12, rtol=0)
    np.testing.assert_allclose(c, c_ref[band], atol=1e-12, rtol=0)
    assert (d < 0).any() and (d > 0).any() and (d_ref[band][np.linalg.norm(p[band] - [0.16, 0, 0], axis=1) < 0.02]
                                                 < 0).all()  # the overlap is inside
    assert sum(asked) < 0.1 * len(band)


def test_narrow_band_extraction_recovers_a_sphere_with_fewer_queries():
    r_coarse, r_true, voxel = 0.3, 0.32, 0.01
    fn = _sphere_occupancy(r_true)
    band = extract_band_surface(fn, _sphere(r_coarse), 0.03, voxel)
    dense = extract_band_surface(fn, _sphere(r_coarse), math.inf, voxel)
    assert dense.num_queries == dense.num_voxels
    assert band.num_queries < 0.25 * band.num_voxels
    for s in (band, dense):
        radii = np.linalg.norm(s.mesh.vertices, axis=1)
        assert np.abs(radii - r_true).max() < 0.25 * voxel
        # faces CCW seen from outside: the signed volume is the ball's, 4/3 pi r³
        v = s.mesh.vertices[s.mesh.faces]
        volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
        assert volume == pytest.approx(4.0 / 3.0 * math.pi * r_true ** 3, rel=0.02)
    assert chamfer_distance_mm(band.mesh, _sphere(r_true), num_samples=20000) < 2.0
    assert chamfer_distance_mm(band.mesh, dense.mesh, num_samples=20000) < 0.5


def test_worn_on_body_fills_the_body_inside_the_coarse_garment():
    """A network that sank to a 0.2 m sphere inside a 0.25 m body, under a 0.3 m coarse garment:
    with the body filled in, the level set is the body's (the garment cannot cut into it); a
    network surface outside the body is left as it is."""
    body, coarse = _sphere(0.25), _sphere(0.3)
    sunk = extract_band_surface(worn_on_body(_sphere_occupancy(0.2), body), coarse, 0.12, 0.01)
    radii = np.linalg.norm(sunk.mesh.vertices, axis=1)
    assert np.abs(radii - 0.25).max() < 0.6 * 0.01
    outside = extract_band_surface(worn_on_body(_sphere_occupancy(0.29), body), coarse, 0.12, 0.01)
    plain = extract_band_surface(_sphere_occupancy(0.29), coarse, 0.12, 0.01)
    np.testing.assert_array_equal(outside.mesh.vertices, plain.mesh.vertices)
    # outside the coarse garment the body is not the garment's: a body sphere beside it stays empty
    fn = worn_on_body(lambda p, prior: np.zeros(len(p)), TriMesh(body.vertices + [0.6, 0.0, 0.0], body.faces))
    p = np.array([[0.6, 0.0, 0.0], [0.0, 0.0, 0.0]])
    prior = coarse_prior(p, coarse, is_closed=True)
    np.testing.assert_array_equal(fn(p, prior), [0.0, 0.0])


def test_an_untrained_network_extracts_the_coarse_garment():
    """The zero-initialised last layer leaves the prior's soft occupancy: the 0.5 level set is the
    capped coarse garment, found through the whole query path (projection, prior, chunks)."""
    torch.manual_seed(0)
    model = ImplicitSurface(SMOKE.model).eval()
    coarse = _sphere_with_hole(0.3)
    cam = _front_camera()
    view = ImplicitView(torch.randn(NUM_INPUT_CHANNELS, 64, 64), cam, CropBox(8.0, 8.0, 48.0), 3.0)
    s = extract_surface(model, view, coarse, band_m=0.03, voxel_m=0.015, chunk_points=5000)
    assert 0 < s.num_queries < s.num_voxels
    low = s.mesh.vertices[:, 2] < 0.1  # away from the cap
    np.testing.assert_allclose(np.linalg.norm(s.mesh.vertices[low], axis=1), 0.3, atol=0.3 * 0.015)
    p = np.random.default_rng(3).uniform(-0.4, 0.4, (3000, 3))
    prior = coarse_prior(p, coarse)
    np.testing.assert_allclose(query_occupancy(model, view, p, prior, chunk_points=700),
                               query_occupancy(model, view, p, prior), atol=1e-6)


# --- network, loss, metrics -----------------------------------------------------------------------


def test_ablation_flags_change_the_inputs():
    torch.manual_seed(0)
    full = ImplicitSurface(SMOKE.model).eval()
    torch.nn.init.normal_(full.out.weight, std=0.5)
    import dataclasses

    no_normals = ImplicitSurface(dataclasses.replace(SMOKE.model, use_normals=False)).eval()
    no_prior = ImplicitSurface(dataclasses.replace(SMOKE.model, use_coarse_prior=False)).eval()
    no_normals.load_state_dict(full.state_dict())
    no_prior.load_state_dict(full.state_dict())
    image = torch.randn(2, NUM_INPUT_CHANNELS, 64, 64)
    points = torch.rand(2, 100, NUM_POINT_CHANNELS) * 2 - 1
    image2 = image.clone()
    image2[:, NORMAL_CHANNELS] = torch.randn_like(image2[:, NORMAL_CHANNELS])
    points2 = points.clone()
    points2[..., PRIOR_CHANNELS] = torch.rand_like(points2[..., PRIOR_CHANNELS])
    with torch.no_grad():
        # the encoder's input: normals zeroed, the rest kept
        seen = no_normals.image_input(image)
        assert torch.all(seen[:, NORMAL_CHANNELS] == 0) and torch.equal(seen[:, :5], image[:, :5])
        assert torch.all(no_prior.point_input(points)[..., PRIOR_CHANNELS] == 0)
        # with a flag off, the output ignores those inputs; with it on, it depends on them
        torch.testing.assert_close(no_normals(image, points), no_normals(image2, points))
        assert not torch.allclose(full(image, points), full(image2, points))
        torch.testing.assert_close(no_prior(image, points), no_prior(image, points2))
        assert not torch.allclose(full(image, points), full(image, points2))


class _FixedLogits(torch.nn.Module):
    def __init__(self, logits):
        super().__init__()
        self.value = logits

    def logits(self, image, points):
        return self.value


def test_loss_hand_computed():
    target = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    batch = {"image": None, "points": None, "occupancy": target}
    assert implicit_loss(_FixedLogits(torch.zeros(1, 4)), batch).item() == pytest.approx(math.log(2.0), abs=1e-6)
    assert implicit_loss(_FixedLogits(torch.zeros(1, 4)), batch, "l1").item() == pytest.approx(0.5, abs=1e-6)
    sure = (target * 2 - 1) * 30.0
    assert implicit_loss(_FixedLogits(sure), batch).item() < 1e-10
    assert implicit_loss(_FixedLogits(-sure), batch, "l1").item() == pytest.approx(1.0, abs=1e-6)


def test_occupancy_iou_hand_computed():
    assert occupancy_iou(np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool)) == pytest.approx(1 / 3)
    assert occupancy_iou(np.zeros(3, bool), np.zeros(3, bool)) == 1.0


# --- on the mini synthesis ------------------------------------------------------------------------


@pytest.mark.slow
def test_samples_line_up_with_the_view(mini_synth_run):
    import dataclasses

    root, _ = mini_synth_run
    index = read_synth_index(root)
    cat = index.categories[0]
    ds = load_implicit_dataset(index, "test", (cat,), SMOKE.model, SMOKE.sampling,
                               dataclasses.replace(SMOKE.augment, enabled=False), 0)
    assert len(ds) >= 1
    s = ds[0]
    assert s["image"].shape == (NUM_INPUT_CHANNELS, 64, 64)
    assert s["points"].shape == (SMOKE.sampling.points_per_sample, NUM_POINT_CHANNELS)
    assert 0.0 < s["occupancy"].mean().item() < 1.0
    torch.testing.assert_close(ds[0]["points"], s["points"])  # validation draws are fixed
    # the fine garment's vertices project onto its amodal mask in the crop, also in a jittered box
    item_i = int(ds.names[0].split("/")[1])
    item = index.read_item("fine", cat, item_i)
    v = ds.views[0]
    q = query_features(item.garment_posed.vertices, v.camera, v.box, v.depth_ref_m, None)
    amodal = sample_features(s["image"][None, 4:5], q[None, :, 0:2])[0, :, 0]
    assert amodal.mean().item() > 0.8
    jittered = load_implicit_dataset(index, "test", (cat,), SMOKE.model, SMOKE.sampling,
                                     dataclasses.replace(SMOKE.augment, box_shift=0.1, mask_morph_prob=0.0), 0)
    for epoch in range(3):
        jittered.set_epoch(epoch)
        js = jittered[0]
        box = CropBox(*js["box"].tolist())
        assert box != v.box
        q = query_features(item.garment_posed.vertices, v.camera, box, v.depth_ref_m, None)
        assert sample_features(js["image"][None, 4:5], q[None, :, 0:2])[0, :, 0].mean().item() > 0.8
    # an untrained model predicts the coarse prior (zero last layer): same IoU
    torch.manual_seed(0)
    m = implicit_metrics(ImplicitSurface(SMOKE.model).eval(), ds)
    assert m["occupancy_iou"] == pytest.approx(m["coarse_prior_iou"], abs=1e-9)
    assert 0.0 < m["coarse_prior_iou"] <= 1.0


@pytest.mark.slow
def test_training_samples_are_mirrored_with_their_probability(mini_synth_run):
    import dataclasses

    root, _ = mini_synth_run
    index = read_synth_index(root)
    cat = index.categories[0]
    still = dataclasses.replace(SMOKE.augment, box_shift=0.0, box_scale=(1.0, 1.0), brightness=(1.0, 1.0),
                                contrast=(1.0, 1.0), saturation=(1.0, 1.0), noise_std=0.0, mask_morph_prob=0.0)
    plain = load_implicit_dataset(index, "train", (cat,), SMOKE.model, SMOKE.sampling, still, 0)
    always = load_implicit_dataset(index, "train", (cat,), SMOKE.model, SMOKE.sampling, still, 0,
                                   mirror_probability=1.0)
    half = load_implicit_dataset(index, "train", (cat,), SMOKE.model, SMOKE.sampling, still, 0,
                                 mirror_probability=0.5)
    assert len(plain) >= 1
    mirrored = 0
    for epoch in range(8):
        for ds in (plain, always, half):
            ds.set_epoch(epoch)
        a, b, c = plain[0], always[0], half[0]
        mi, mp = mirror_implicit_sample(a["image"], a["points"])
        torch.testing.assert_close(b["image"], mi)
        torch.testing.assert_close(b["points"], mp)
        torch.testing.assert_close(b["occupancy"], a["occupancy"])
        if torch.equal(c["points"], mp):
            mirrored += 1
        else:
            torch.testing.assert_close(c["points"], a["points"])
    assert 0 < mirrored < 8  # seeded: some epochs mirror, some do not
    off = load_implicit_dataset(index, "test", (cat,), SMOKE.model, SMOKE.sampling,
                                dataclasses.replace(still, enabled=False), 0, mirror_probability=1.0)
    plain_val = load_implicit_dataset(index, "test", (cat,), SMOKE.model, SMOKE.sampling,
                                      dataclasses.replace(still, enabled=False), 0)
    torch.testing.assert_close(off[0]["points"], plain_val[0]["points"])  # validation is never mirrored


@pytest.mark.slow
def test_smoke_training_writes_a_checkpoint_that_reloads_without_pickle(mini_synth_run, tmp_path, monkeypatch):
    root, _ = mini_synth_run
    result = train_implicit(root, tmp_path / "run", SMOKE, command="test")
    assert result.checkpoint.name == "implicit_surface.safetensors" and result.steps == SMOKE.train.steps
    for k in ("occupancy_iou", "occupancy_accuracy", "coarse_prior_iou", "coarse_prior_accuracy"):
        assert 0.0 <= result.metrics[k] <= 1.0
    m = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert m["result"]["metrics"] == result.metrics and m["data_counts"]["train_samples"] >= 1

    def refuse(*args, **kwargs):
        raise AssertionError("the checkpoint must load without pickle")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    loaded = load_implicit_surface(result.checkpoint)
    monkeypatch.undo()
    assert loaded.config == SMOKE.model and loaded.metadata["command"] == "test"
    torch.manual_seed(1)
    image = torch.randn(2, NUM_INPUT_CHANNELS, 64, 64)
    points = torch.rand(2, 50, NUM_POINT_CHANNELS) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(image, points), result.model.eval()(image, points),
                                   atol=1e-6, rtol=0)


@pytest.mark.slow
def test_ship_preset_trains_two_steps(mini_synth_run, tmp_path):
    import dataclasses

    root, _ = mini_synth_run
    ship = IMPLICIT_PRESETS["ship"]
    config = dataclasses.replace(ship, train=dataclasses.replace(ship.train, steps=2, val_every=2, checkpoint_every=2,
                                                                 show_progress=False))
    result = train_implicit(root, tmp_path / "run", config)
    assert result.steps == 2 and math.isfinite(result.final_train_loss)
    assert load_implicit_surface(result.checkpoint).config == ship.model


def test_presets_round_trip_through_json():
    from garverse.io.config_dict import dataclass_from_dict, dataclass_to_dict
    from garverse.train.implicit import ImplicitTrainConfig

    for c in IMPLICIT_PRESETS.values():
        assert dataclass_from_dict(ImplicitTrainConfig, json.loads(json.dumps(dataclass_to_dict(c)))) == c


def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    rc = cli_main(["train", "implicit", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                   "--preset", "smoke", "--no-progress"])
    assert rc == 2 and "no such synthesis directory" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_cli_trains_the_ablations(mini_synth_run, tmp_path):
    """``--no-coarse-prior`` / ``--no-normals`` train the ablations (paper Table 2), recorded in the
    checkpoint's config and command."""
    from garverse.models.implicit import load_implicit_surface

    root, _ = mini_synth_run
    rc = cli_main(["train", "implicit", "--data", str(root), "--out", str(tmp_path / "o"), "--preset", "smoke",
                   "--steps", "1", "--no-coarse-prior", "--no-normals", "--no-progress"])
    assert rc == 0
    loaded = load_implicit_surface(tmp_path / "o" / "implicit_surface.safetensors")
    assert not loaded.config.use_coarse_prior and not loaded.config.use_normals
    assert loaded.metadata["command"].endswith("--no-coarse-prior --no-normals")


def _untrained_normal_estimator():
    """A seeded untrained smoke-sized normal estimator (its maps differ from the truth everywhere)."""
    from garverse.models.normals import LoadedNormalEstimator, NormalEstimator
    from garverse.train.normals import NORMAL_PRESETS

    cfg = NORMAL_PRESETS["smoke"].model
    torch.manual_seed(0)
    return LoadedNormalEstimator(NormalEstimator(cfg).eval(), cfg, {})


@pytest.mark.slow
def test_predicted_normals_replace_only_the_normal_channels(mini_synth_run):
    """A dataset with a normal model reads the estimator's maps (``predict_normal_maps``, the fine
    level's test-time inputs) in channels 5-10 and the view's colour, masks and points otherwise;
    with probability 1/2 both kinds are drawn, on their own stream (the other draws unchanged)."""
    import dataclasses

    from garverse.models.implicit import implicit_input
    from garverse.models.normals import predict_normal_maps
    from garverse.train.fine_data import cropped_views

    root, _ = mini_synth_run
    index = read_synth_index(root)
    cat = index.categories[0]
    normals = _untrained_normal_estimator()
    off = dataclasses.replace(SMOKE.augment, enabled=False)
    truth = load_implicit_dataset(index, "test", (cat,), SMOKE.model, SMOKE.sampling, off, 0)
    pred = load_implicit_dataset(index, "test", (cat,), SMOKE.model, SMOKE.sampling, off, 0, normals, 1.0)
    t, p = truth[0], pred[0]
    torch.testing.assert_close(p["image"][:NORMAL_CHANNELS.start], t["image"][:NORMAL_CHANNELS.start])
    torch.testing.assert_close(p["points"], t["points"])
    assert (p["image"][NORMAL_CHANNELS] - t["image"][NORMAL_CHANNELS]).abs().max() > 0.1
    # oracle: the fine level's own input built from the estimator's maps (float16 storage aside)
    item_i = int(pred.names[0].split("/")[1])
    _, view, _ = next(cropped_views(index.item_dir("fine", cat, item_i), [pred.names[0].split("/", 2)[2]],
                                    SMOKE.model.crop_margin))
    front, back = predict_normal_maps(normals, view.image, view.mask_visible, view.mask_amodal)
    want, _ = implicit_input(view.image, view.mask_visible, view.mask_amodal, front, back, SMOKE.model.input_size,
                             SMOKE.model.crop_margin)
    torch.testing.assert_close(p["image"], want, atol=2e-3, rtol=0)
    # p = 1/2 on the training split: both kinds over the epochs, the rest as without a normal model
    train_t = load_implicit_dataset(index, "train", (cat,), SMOKE.model, SMOKE.sampling,
                                    dataclasses.replace(SMOKE.augment, mask_morph_prob=0.0), 0)
    train_p = load_implicit_dataset(index, "train", (cat,), SMOKE.model, SMOKE.sampling,
                                    dataclasses.replace(SMOKE.augment, mask_morph_prob=0.0), 0, normals, 0.5)
    kinds = set()
    for epoch in range(12):
        train_t.set_epoch(epoch)
        train_p.set_epoch(epoch)
        a, b = train_t[0], train_p[0]
        torch.testing.assert_close(b["points"], a["points"])
        torch.testing.assert_close(b["image"][:NORMAL_CHANNELS.start], a["image"][:NORMAL_CHANNELS.start])
        kinds.add(bool(torch.equal(b["image"][NORMAL_CHANNELS], a["image"][NORMAL_CHANNELS])))
    assert kinds == {True, False}


def test_predicted_normals_need_a_normal_model(tmp_path, capsys):
    from garverse.train.implicit import ImplicitTrainConfig

    with pytest.raises(ValueError, match="needs a normal_model"):
        ImplicitTrainConfig(predicted_normals=0.5)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        ImplicitTrainConfig(normal_model="shipped", predicted_normals=1.5)
    rc = cli_main(["train", "implicit", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--preset", "smoke",
                   "--predicted-normals", "0.5", "--no-progress"])
    assert rc == 2 and "needs a normal_model" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
