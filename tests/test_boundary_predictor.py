"""The geometry-aware boundary predictor (models.boundary, train.boundary; paper §4.4):
hand-computed cylinder occupancies and triplane pixels, invariances, curve extraction from a known
occupancy, and smoke training on the shared mini synthesis."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from garverse.cli.main import main as cli_main
from garverse.core.categories import CATEGORIES, CATEGORY_SPECS, category_spec
from garverse.io.synth_items import read_synth_index
from garverse.models.boundary import (INVALID_LOGIT, MAX_BOUNDARIES, NUM_CLOUD_CHANNELS, NUM_IMAGE_CHANNELS,
                                      PLANES, BoundaryCurveConfig, BoundaryInputs, BoundaryPredictor,
                                      BoundaryPredictorConfig, boundary_curves, boundary_mask, crop_grid,
                                      cylinder_occupancy, load_boundary_predictor, polyline_closest,
                                      sample_triplane, splat_triplane, to_cube, triplane_pixels)
from garverse.train.boundary import (BOUNDARY_PRESETS, BoundaryDataset, boundary_loss, boundary_metrics,
                                     load_boundary_dataset, train_boundary)

#: Float32 network round-off between two evaluations of the same inputs.
ATOL_NET = 1e-5
#: A tiny network for the property tests.
TINY = BOUNDARY_PRESETS["smoke"].model


def circle(radius: float, n: int = 256, centre=(0.0, 0.0, 0.0), tilt_deg: float = 0.0) -> np.ndarray:
    """(n, 3) closed circle in the xy plane about ``centre``, tilted about the x axis."""
    t = np.arange(n) * (2 * np.pi / n)
    p = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)], 1)
    a = np.deg2rad(tilt_deg)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return p @ rot.T + np.asarray(centre)


def random_inputs(config: BoundaryPredictorConfig, batch: int = 2, num_points: int | None = None,
                  seed: int = 0) -> BoundaryInputs:
    """Inputs of ``batch`` samples: a camera 3 m in front of the world origin (OpenCV axes: the
    world's -Y faces it), a cube about the origin, a random cloud in it."""
    g = torch.Generator().manual_seed(seed)
    s = config.input_size
    w2c = torch.tensor([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 3.0], [0, 0, 0, 1]]).expand(batch, 4, 4)
    p = num_points or config.num_cloud_points
    cloud = torch.cat([torch.rand(batch, p, 3, generator=g) - 0.5,
                       F.normalize(torch.randn(batch, p, 3, generator=g), dim=-1),
                       torch.rand(batch, p, MAX_BOUNDARIES, generator=g)], -1)
    return BoundaryInputs(torch.randn(batch, NUM_IMAGE_CHANNELS, s, s, generator=g),
                          torch.tensor([[16.0, 16.0, 96.0]]).expand(batch, 3), w2c,
                          torch.tensor([[200.0, 200.0, 64.0, 64.0]]).expand(batch, 4),
                          torch.tensor([[0.0, 0.0, 0.0, 0.6]]).expand(batch, 4), cloud,
                          torch.arange(batch) % len(CATEGORIES))


# --- ground truth ------------------------------------------------------------------------------


def test_cylinder_occupancy_of_hand_placed_points():
    loop = circle(0.2)
    r = 0.01
    pts = np.array([[0.205, 0.0, 0.0],     # 5 mm outside the circle, in its plane: inside the tube
                    [0.215, 0.0, 0.0],     # 15 mm: outside
                    [0.2, 0.0, 0.009],     # 9 mm above the circle: inside
                    [0.2, 0.0, 0.011],     # 11 mm above: outside
                    [0.0, 0.0, 0.0],       # the circle's centre: 20 cm away
                    [0.19 * math.cos(1.0), 0.19 * math.sin(1.0), 0.004]])  # sqrt(10^2 + 4^2) = 10.8 mm: outside
    assert cylinder_occupancy(pts, loop, r).tolist() == [True, False, True, False, False, False]
    # Distances against the analytic ones, d = sqrt((rho - R)^2 + z^2), within the chord's sagitta.
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.3, 0.3, (500, 3))
    d, arc = polyline_closest(q, loop)
    analytic = np.hypot(np.hypot(q[:, 0], q[:, 1]) - 0.2, q[:, 2])
    sagitta = 0.2 * (1 - math.cos(math.pi / 256))
    np.testing.assert_allclose(d, analytic, atol=sagitta + 1e-12)
    # The KD-tree-pruned solve equals the full one within its reach and marks the rest as beyond it.
    d_near, arc_near = polyline_closest(q, loop, max_distance=0.03)
    solved = np.isfinite(d_near)
    assert np.all(solved[d <= 0.03])
    np.testing.assert_array_equal(d_near[solved], d[solved])
    np.testing.assert_array_equal(arc_near[solved], arc[solved])
    assert np.all(np.isnan(arc_near[~solved]))
    # Near the circle, the arc length of the closest point is R times the point's angle (the loop
    # starts at angle 0), up to the chords' linear parametrisation (~ chord x |rho - R| / R).
    angle = np.mod(np.arctan2(q[:, 1], q[:, 0]), 2 * np.pi)
    near = np.abs(np.hypot(q[:, 0], q[:, 1]) - 0.2) < 0.03
    assert near.sum() > 50
    np.testing.assert_allclose(arc[near], 0.2 * angle[near], atol=1e-3)


def test_boundary_mask_follows_the_registry():
    mask = boundary_mask(torch.arange(len(CATEGORIES)))
    assert MAX_BOUNDARIES == max(len(s.boundaries) for s in CATEGORY_SPECS.values())
    for cid, cat in enumerate(CATEGORIES):
        assert mask[cid].sum().item() == len(category_spec(cat).boundaries)
        assert mask[cid, :len(category_spec(cat).boundaries)].all()


# --- triplane -----------------------------------------------------------------------------------


def test_triplane_projection_of_a_known_point():
    cube = torch.tensor([[1.0, 2.0, 3.0, 0.5]])
    q_known = torch.tensor([0.3, -0.6, 0.9])
    p = (cube[0, :3] + cube[0, 3] * q_known)[None, None]  # world point with cube coordinates q_known
    q = to_cube(p, cube)
    torch.testing.assert_close(q[0, 0], q_known)
    r = 8
    # pixel k covers [-1 + 2k/R, -1 + 2(k+1)/R): x=0.3 -> col 5, y=-0.6 -> 1, z=0.9 -> 7
    expected = {"xy": 1 * r + 5, "xz": 7 * r + 5, "yz": 7 * r + 1}  # row * R + col (row: the 2nd axis)
    idx = triplane_pixels(q, r)[0, :, 0]
    assert {name: int(i) for (name, _, _), i in zip(PLANES, idx)} == expected
    planes = splat_triplane(q, torch.tensor([[[2.5]]]), r)  # (1, 3, 2, R, R): feature, occupancy
    for k, (name, _, _) in enumerate(PLANES):
        row, col = divmod(expected[name], r)
        assert planes[0, k, 0, row, col] == 2.5 and planes[0, k, 1, row, col] == 1.0
        assert planes[0, k].abs().sum() == pytest.approx(3.5)  # nothing anywhere else
    # Sampling the planes at that pixel's centre returns the feature exactly (bilinear at a centre).
    centre = -1.0 + (2 * torch.floor((q_known + 1) * r / 2) + 1) / r
    f = sample_triplane(planes, centre[None, None])
    torch.testing.assert_close(f[0, 0], torch.tensor([2.5, 1.0] * 3))


def test_triplane_mean_pooling_hand_computed():
    q = torch.tensor([[[-0.9, -0.9, -0.9], [-0.8, -0.95, 0.9], [0.9, 0.9, 0.9]]])
    feats = torch.tensor([[[1.0], [3.0], [7.0]]])
    planes = splat_triplane(q, feats, 4)
    # xy: the first two points share pixel (row 0, col 0): mean 2; the third is alone at (3, 3).
    assert planes[0, 0, 0, 0, 0] == 2.0 and planes[0, 0, 0, 3, 3] == 7.0
    # xz: the second point is at z = 0.9 (row 3), so (0, 0) holds the first alone.
    assert planes[0, 1, 0, 0, 0] == 1.0 and planes[0, 1, 0, 3, 0] == 3.0


def test_triplane_features_are_invariant_to_point_order():
    torch.manual_seed(0)
    model = BoundaryPredictor(TINY).eval()
    x = random_inputs(TINY)
    perm = torch.randperm(x.cloud.shape[1])
    shuffled = x._replace(cloud=x.cloud[:, perm])
    with torch.no_grad():
        a, b = model.encode(x), model.encode(shuffled)
        torch.testing.assert_close(a.planes, b.planes, atol=ATOL_NET, rtol=0)
        query = torch.rand(2, 50, 3) - 0.5
        torch.testing.assert_close(model.decode(a, query), model.decode(b, query), atol=ATOL_NET, rtol=0)


def test_without_triplane_the_output_ignores_the_coarse_cloud():
    torch.manual_seed(0)
    x = random_inputs(TINY, seed=1)
    other = x._replace(cloud=random_inputs(TINY, seed=2).cloud)
    query = torch.rand(2, 50, 3) - 0.5
    with torch.no_grad():
        two_d = BoundaryPredictor(dataclasses.replace(TINY, use_triplane=False)).eval()
        torch.testing.assert_close(two_d(x, query), two_d(other, query), atol=ATOL_NET, rtol=0)
        # the control: with the triplane the cloud does change the output
        full = BoundaryPredictor(TINY).eval()
        assert (full(x, query) - full(other, query)).abs().max() > 1e-4


def test_output_slots_a_category_lacks_are_invalid():
    torch.manual_seed(0)
    model = BoundaryPredictor(TINY).eval()
    x = random_inputs(TINY, batch=len(CATEGORIES))
    with torch.no_grad():
        out = model(x, torch.rand(len(CATEGORIES), 20, 3) - 0.5)
    assert out.shape == (len(CATEGORIES), 20, MAX_BOUNDARIES)
    mask = boundary_mask(x.class_ids)
    assert (out[~mask[:, None, :].expand_as(out)] == INVALID_LOGIT).all()
    assert (out[mask[:, None, :].expand_as(out)] != INVALID_LOGIT).all()


def test_crop_grid_maps_crop_pixel_centres():
    box = torch.tensor([[10.0, 20.0, 40.0]])  # 40 px box at (10, 20), sampled at S = 8 px
    s = 8
    i, j = 3, 6
    uv = torch.tensor([[[10.0 + (i + 0.5) * 40 / s, 20.0 + (j + 0.5) * 40 / s]]])
    torch.testing.assert_close(crop_grid(uv, box)[0, 0], torch.tensor([-1 + (2 * i + 1) / s, -1 + (2 * j + 1) / s]))


# --- curves ---------------------------------------------------------------------------------------


def test_boundary_curves_recover_a_known_loop_from_its_cylinder():
    """An occupancy that is the true cylinder: the curves lie on the true loops within a few mm
    although the coarse loops are off by centimetres; the small loop's discs reach across it."""
    r = 0.015
    truth = [circle(0.2, 96, tilt_deg=4.0), circle(0.055, 48, centre=(0.0, 0.0, -0.5))]
    coarse = {"hem": circle(0.215, centre=(0.01, -0.015, 0.02)), "cuff": circle(0.06, centre=(0.012, 0.0, -0.49))}

    def occupancy(points):
        return np.stack([cylinder_occupancy(points, t, r) for t in truth], 1).astype(np.float64)

    config = BoundaryCurveConfig(band_radius_m=0.065, grid_spacing_m=0.005)
    curves = boundary_curves(occupancy, coarse, config)
    for (name, curve), t in zip(curves.items(), truth):
        assert curve.coverage > 0.95, name
        d, _ = polyline_closest(curve.points, t)
        assert d.mean() < 0.0015 and d.max() < 0.004, (name, d.mean(), d.max())  # measured 0.5 / 1.3 mm
        assert np.all(np.diff(curve.arc_length_m) > 0)  # ordered along the coarse loop
        # it goes round the whole true loop, in the coarse loop's direction
        _, arc = polyline_closest(curve.points, t)
        length = np.linalg.norm(np.roll(t, -1, 0) - t, axis=1).sum()
        steps = np.diff(np.unwrap(arc / length * 2 * np.pi))
        assert (steps > 0).mean() > 0.95
        assert len(curve.support) >= len(curve.points)
    # Discs wider than the cuff (2 x 5.5 cm across) see its far side's cylinder too; the arc-length
    # filter leaves that to the far sections (without it the mean error is ~35 mm).
    wide = BoundaryCurveConfig(band_radius_m=0.12, grid_spacing_m=0.008)
    cuff = boundary_curves(lambda p: occupancy(p)[:, 1:], {"cuff": coarse["cuff"]}, wide)["cuff"]
    assert polyline_closest(cuff.points, truth[1])[0].max() < 0.004
    # Nothing is found where the occupancy is empty.
    empty = boundary_curves(lambda p: np.zeros((len(p), 2)), coarse, config)
    assert all(c.coverage == 0 and len(c.points) == 0 for c in empty.values())


def test_offset_smoothing_by_hand_and_on_a_noisy_cylinder():
    from garverse.models.boundary import smooth_offsets

    arc = np.arange(8) * 0.01
    const = np.tile([0.0, 0.002, -0.001], (8, 1))
    np.testing.assert_allclose(smooth_offsets(const, arc, 0.08, 0.02), const)  # a constant stays
    zig = np.zeros((8, 3))
    zig[:, 0] = [1, -1] * 4
    np.testing.assert_array_equal(smooth_offsets(zig, arc, 0.08, 0.0), zig)
    # two neighbours at 1 cm, sigma 1 cm: weights 1, e^-0.5 (twice), e^-2 (twice), e^-4.5 (twice), e^-8
    w = np.exp(-0.5 * np.array([0, 1, 1, 4, 4, 9, 9, 16]))
    signs = np.array([1, -1, -1, 1, 1, -1, -1, 1])  # loop of 8: the far point at 4 cm is the opposite
    expected = (w * signs).sum() / w.sum()
    np.testing.assert_allclose(smooth_offsets(zig, arc, 0.08, 0.01)[0, 0], expected)
    # periodic: the first and last points are neighbours, so an offset at the seam spreads to both sides
    bump = np.zeros((8, 3))
    bump[0, 2] = 1.0
    out = smooth_offsets(bump, arc, 0.08, 0.01)
    assert out[1, 2] == pytest.approx(out[7, 2]) and out[1, 2] > out[2, 2] > 0
    with pytest.raises(ValueError):
        BoundaryCurveConfig(smooth_sigma_m=-0.01)
    # a cylinder with a ragged occupancy (points dropped at random): the smoothed curve is closer
    # to the true loop and less jagged than the raw one
    rng = np.random.default_rng(0)
    truth = circle(0.2, 96)
    coarse = {"hem": circle(0.215, centre=(0.01, -0.015, 0.02))}

    def ragged(points):
        keep = rng.random(len(points)) < 0.35
        return (cylinder_occupancy(points, truth, 0.015) & keep)[:, None].astype(np.float64)

    def jag(p):
        return np.linalg.norm(p - 0.5 * (np.roll(p, 1, 0) + np.roll(p, -1, 0)), axis=1).mean()

    raw = boundary_curves(ragged, coarse, BoundaryCurveConfig(band_radius_m=0.065))["hem"]
    rng = np.random.default_rng(0)
    smooth = boundary_curves(ragged, coarse, BoundaryCurveConfig(band_radius_m=0.065, smooth_sigma_m=0.02))["hem"]
    assert jag(smooth.points) < 0.5 * jag(raw.points)
    assert polyline_closest(smooth.points, truth)[0].mean() < polyline_closest(raw.points, truth)[0].mean()


# --- data, training -----------------------------------------------------------------------------


@pytest.mark.slow
def test_dataset_is_aligned_and_its_ground_truth_is_the_cylinders(mini_synth_run):
    root, _ = mini_synth_run
    index = read_synth_index(root)
    cfg = BOUNDARY_PRESETS["smoke"]
    ds = load_boundary_dataset(index, "test", cfg.model, cfg.queries, dataclasses.replace(cfg.augment, enabled=False),
                               0)
    assert len(ds) >= 1
    s = ds[0]
    it = ds.items[ds.views[0].item]
    assert s["image"].shape == (NUM_IMAGE_CHANNELS, cfg.model.input_size, cfg.model.input_size)
    assert s["cloud"].shape == (cfg.model.num_cloud_points, NUM_CLOUD_CHANNELS)
    # The fine garment's vertices project into the crop's amodal mask (camera, box and crop agree).
    cat, item, _ = ds.names[0].split("/", 2)
    fine = index.read_item("fine", cat, int(item))
    from garverse.geometry.projection import project_points

    x = ds.inputs(0)
    uv, _ = project_points(torch.as_tensor(fine.garment_posed.vertices, dtype=torch.float32)[None],
                           x.world_to_camera, x.intrinsics)
    amodal = F.grid_sample(x.image[:, 4:5], crop_grid(uv, x.box)[:, :, None], align_corners=False)[0, 0, :, 0]
    assert (amodal > 0.5).float().mean() > 0.85
    # Ground truth: the cylinders about the fine garment's loops; slots the category lacks are empty.
    from garverse.garment.templates import get_template

    tmpl = get_template(cat)
    for j, b in enumerate(tmpl.boundaries):
        np.testing.assert_allclose(it.gt_loops[j], fine.garment_posed.vertices[b.vertex_indices])
        q = it.query[:500].astype(np.float64)
        assert np.array_equal(it.occupancy[:500, j], cylinder_occupancy(q, it.gt_loops[j], cfg.model.radius_m))
        assert it.occupancy[:, j].mean() > 0.02  # the pool is concentrated near the boundaries
    assert not it.occupancy[:, len(tmpl.boundaries):].any()
    # The posed coarse garment is the coarse counterpart: its loops lie within centimetres of the fine ones.
    for g, c in zip(it.gt_loops, it.coarse_loops):
        assert polyline_closest(c, g)[0].mean() < 0.1


@pytest.mark.slow
def test_an_oracle_scores_perfectly_and_the_loss_knows_the_truth(mini_synth_run):
    root, _ = mini_synth_run
    cfg = BOUNDARY_PRESETS["smoke"]
    ds = load_boundary_dataset(read_synth_index(root), "test", cfg.model, cfg.queries,
                               dataclasses.replace(cfg.augment, enabled=False), 0)
    it = ds.items[0]

    class Oracle(torch.nn.Module):
        """The true cylinders of the first test item, as logits of +-20."""

        def encode(self, inputs):
            return inputs

        def decode(self, encoding, query):
            out = torch.full((*query.shape[:2], MAX_BOUNDARIES), INVALID_LOGIT)
            for j, loop in enumerate(it.gt_loops):
                occ = cylinder_occupancy(query[0].double().numpy(), loop, cfg.model.radius_m)
                out[0, :, j] = torch.as_tensor(np.where(occ, 20.0, -20.0))
            return out

        def forward(self, inputs, query):
            return self.decode(inputs, query)

    first = BoundaryDataset(ds.items, [v for v in ds.views if v.item == 0], ds.sampling, ds.augment, 0)
    m = boundary_metrics(Oracle(), first, cfg.curves, curve_samples=1)
    assert m["iou"] > 0.999 and m["iou"] > m["coarse_iou"]
    assert m["curve_mm"] < 5.0 and m["curve_mm"] < m["coarse_curve_mm"]
    batch = torch.utils.data.default_collate([ds[0]])
    assert boundary_loss(Oracle(), batch, "l1").item() < 1e-6
    assert boundary_loss(Oracle(), batch, "bce").item() < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("use_triplane", [True, False], ids=["triplane", "2d_only"])
def test_smoke_training_writes_a_checkpoint_that_reloads(mini_synth_run, tmp_path, use_triplane):
    root, _ = mini_synth_run
    config = BOUNDARY_PRESETS["smoke"]
    config = config if use_triplane else config.without_triplane()
    result = train_boundary(root, tmp_path / "run", config, command="test")
    assert result.checkpoint.name == "boundary_predictor.safetensors"
    loaded = load_boundary_predictor(result.checkpoint)  # safetensors: no pickle
    assert loaded.config == config.model and loaded.config.use_triplane == use_triplane
    assert loaded.metadata["command"] == "test"
    m = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert m["model_config"]["use_triplane"] == use_triplane
    assert 0.0 <= result.metrics["iou"] <= 1.0 and 0.0 <= result.metrics["coarse_iou"] <= 1.0
    ds = load_boundary_dataset(read_synth_index(root), "test", config.model, config.queries,
                               dataclasses.replace(config.augment, enabled=False), 0)
    batch = torch.utils.data.default_collate([ds[0]])
    with torch.no_grad():
        a = result.model(BoundaryInputs.from_batch(batch), batch["query"])
        b = loaded.model(BoundaryInputs.from_batch(batch), batch["query"])
    torch.testing.assert_close(a, b, atol=ATOL_NET, rtol=0)


@pytest.mark.slow
def test_cli_trains_the_2d_only_variant_and_refuses_bad_input(mini_synth_run, tmp_path, capsys):
    root, _ = mini_synth_run
    rc = cli_main(["train", "boundary", "--data", str(root), "--out", str(tmp_path / "o"), "--preset", "smoke",
                   "--steps", "1", "--no-triplane", "--no-progress"])
    assert rc == 0
    loaded = load_boundary_predictor(tmp_path / "o" / "boundary_predictor.safetensors")
    assert not loaded.config.use_triplane and loaded.metadata["command"].endswith("--no-triplane")
    capsys.readouterr()
    rc = cli_main(["train", "boundary", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o2"),
                   "--preset", "smoke", "--no-progress"])
    assert rc == 2 and "no such synthesis directory" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()


def test_gap_filling_follows_the_points_then_the_coarse_loop():
    from garverse.models.boundary import smooth_offsets

    arc = np.arange(40) * 0.01  # a loop of 40 cm, sections every cm
    have = arc < 0.1  # points only on the first 10 cm, all offset by 1 cm in z
    offsets = np.tile([0.0, 0.0, 0.01], (have.sum(), 1))
    out = smooth_offsets(offsets, arc[have], 0.4, 0.02, at=arc, prior_weight=0.5)
    assert out.shape == (40, 3)
    assert np.all(out[2:8, 2] > 0.0085) and np.all(out[2:8, 2] <= 0.01)  # among the points: theirs, a little shrunk
    assert np.all(np.abs(out[20:30, 2]) < 1e-4)  # 10 cm from any point: the coarse loop
    assert out[10, 2] > out[12, 2] > out[14, 2]  # a smooth passage
    with pytest.raises(ValueError):
        BoundaryCurveConfig(fill_prior_weight=0.5)  # needs smoothing
