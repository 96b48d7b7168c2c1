"""The fine level of ``garverse reconstruct`` (``recon.fine``): the crop -> image map inverse,
``refine_garment`` with smoke-trained networks on a mini-synthesis view (template topology kept,
band queries, per-stage timings, the coarse-loop fallback of a boundary), and reconstruct on a real
photo at the fine level and falling back to the coarse one. The networks are untrained (3-step
smoke runs): these tests check the plumbing, not the quality."""

import json

import numpy as np
import pytest
import torch

from conftest import real_photo, requires_real

from garverse.cli.main import main as cli_main

#: Fast settings: 2 cm voxels, the quick registration schedule (the test checks the plumbing).
FAST_VOXEL_M = 0.02
FAST_BAND_M = 0.03
#: Tolerance of the crop -> image inverse on a linear field (float32 bilinear sampling).
ATOL_MAPS = 1e-4


@pytest.fixture(scope="module")
def smoke_models(mini_synth_run, tmp_path_factory):
    """{kind: checkpoint path} of the three fine-level networks smoke-trained on the mini synthesis."""
    from garverse.train.boundary import BOUNDARY_PRESETS, train_boundary
    from garverse.train.implicit import IMPLICIT_PRESETS, train_implicit
    from garverse.train.normals import NORMAL_PRESETS, train_normals

    root, _ = mini_synth_run
    out = tmp_path_factory.mktemp("fine_models")
    return {"normal": train_normals(root, out / "n", NORMAL_PRESETS["smoke"]).checkpoint,
            "implicit": train_implicit(root, out / "i", IMPLICIT_PRESETS["smoke"]).checkpoint,
            "boundary": train_boundary(root, out / "b", BOUNDARY_PRESETS["smoke"]).checkpoint}


def _fast_config(paths):
    from garverse.recon.fine import FineConfig

    return FineConfig(str(paths["normal"]), str(paths["implicit"]), str(paths["boundary"]), band_m=FAST_BAND_M,
                      voxel_m=FAST_VOXEL_M, registration="quick")


@pytest.fixture(scope="module")
def test_view(mini_synth_run):
    """(render view, ground-truth posed coarse garment M_P, category) of the mini synthesis's first test item."""
    from garverse.io.render_view import read_render_view
    from garverse.io.synth_items import read_synth_index
    from garverse.train.fine_data import posed_coarse_garment

    root, _ = mini_synth_run
    index = read_synth_index(root)
    cat = index.categories[0]
    i = index.split[cat].test[0]
    item = index.read_item("fine", cat, i)
    view = read_render_view(index.item_dir("fine", cat, i) / item.views[0])
    return view, posed_coarse_garment(item, int(index.config.get("skin_smoothing_iterations", 10))), cat


# --- no networks --------------------------------------------------------------------------------


def test_crop_maps_go_back_to_the_image_pixels_they_came_from():
    """A linear field cropped as every estimator crops (``sample_source``) and put back
    (``crop_maps_to_image``) is the field again at the image pixels inside the crop (bilinear
    sampling is exact on linear fields), 0 outside it."""
    from garverse.models.coarse import CropBox, sample_source, window_source
    from garverse.recon.fine import crop_maps_to_image

    h, w = 60, 80
    rows, cols = np.mgrid[0:h, 0:w] + 0.5
    field = np.stack([0.01 * cols, -0.02 * rows, 0.003 * cols + 0.004 * rows]).astype(np.float32)  # (3, H, W)
    box = CropBox(17.0, 9.0, 40.0)
    size = 40  # one crop pixel per image pixel: no pooling, so the round trip is exact
    crop = sample_source(window_source(lambda src: field[(slice(None),) + src], 3, (h, w), box, size), box, size)
    back = crop_maps_to_image(crop, box, (h, w))
    assert back.shape == (h, w, 3)
    inner = np.zeros((h, w), bool)
    inner[10:48, 18:56] = True  # a pixel inside the box's outer half-pixel ring
    np.testing.assert_allclose(back[inner], np.moveaxis(field, 0, -1)[inner], atol=ATOL_MAPS)
    outside = np.ones((h, w), bool)
    outside[9:49, 17:57] = False
    assert not back[outside].any()


def test_missing_models_or_registrar_make_the_fine_level_unavailable(tmp_path):
    from garverse.recon.fine import FineConfig, FineModelsUnavailable, fine_model_paths, load_fine_models

    cfg = FineConfig(str(tmp_path / "n.safetensors"), str(tmp_path / "i.safetensors"), str(tmp_path / "b.safetensors"))
    with pytest.raises(FineModelsUnavailable, match="no registration function"):
        load_fine_models(cfg, None)
    with pytest.raises(FineModelsUnavailable, match="normal model .*n.safetensors not found"):
        load_fine_models(cfg, lambda *a: None)
    (tmp_path / "n.safetensors").write_bytes(b"not a checkpoint")
    (tmp_path / "i.safetensors").write_bytes(b"")
    (tmp_path / "b.safetensors").write_bytes(b"")
    with pytest.raises(FineModelsUnavailable, match="cannot load"):
        load_fine_models(cfg, lambda *a: None)
    shipped = fine_model_paths(FineConfig())
    assert {k: p.parts[-2:] for k, p in shipped.items()} == {
        "normal": ("normals", "normal_estimator.safetensors"), "implicit": ("implicit", "implicit_surface.safetensors"),
        "boundary": ("boundary", "boundary_predictor.safetensors")}
    assert all(p.parent.parent.name == "assets" for p in shipped.values())


def test_quick_registration_preset_shortens_the_category_schedule():
    from garverse.register.config import registration_config
    from garverse.register.curve_targets import registration_preset

    full, quick = registration_preset("coat", "full"), registration_preset("coat", "quick")
    assert full == registration_config("coat")
    assert len(quick.nicp.stages) == len(full.nicp.stages)
    assert quick.boundary.num_iterations < full.boundary.num_iterations
    assert all(q.max_iterations <= f.max_iterations for q, f in zip(quick.nicp.stages, full.nicp.stages))
    with pytest.raises(ValueError, match="unknown registration preset"):
        registration_preset("coat", "slow")


@pytest.mark.parametrize("category", ["dress", "pant", "top"])
def test_refine_registration_preset_starts_in_place(category):
    from garverse.register.curve_targets import (REFINE_MAX_LINEAR_ITERATIONS, REFINE_MAX_STIFFNESS,
                                                 registration_preset)

    full, refine = registration_preset(category, "full"), registration_preset(category, "refine")
    assert refine.prealign == "none" and full.prealign != "none"
    assert refine.boundary.num_iterations == full.boundary.num_iterations // 4
    # the soft tail of the category's own schedule, in its order, each stage's iterations capped
    want = [s for s in full.nicp.stages if s.stiffness <= REFINE_MAX_STIFFNESS]
    assert 0 < len(want) < len(full.nicp.stages) and len(refine.nicp.stages) == len(want)
    for got, s in zip(refine.nicp.stages, want):
        assert got.max_iterations == min(s.max_iterations, REFINE_MAX_LINEAR_ITERATIONS)
        assert (got.stiffness, got.landmark_weight, got.edge_weight, got.tolerance) == \
            (s.stiffness, s.landmark_weight, s.edge_weight, s.tolerance)
    assert refine.nicp.polish_iterations == full.nicp.polish_iterations // 2 > 0


# --- smoke networks on a mini-synthesis view --------------------------------------------------------


@pytest.mark.slow
def test_refine_garment_keeps_the_template_topology(smoke_models, test_view):
    from garverse.garment.templates import get_template
    from garverse.geometry.topology import boundary_loops
    from garverse.recon.fine import load_fine_models, refine_garment
    from garverse.register.curve_targets import register_to_curves

    view, coarse, cat = test_view
    cfg = _fast_config(smoke_models)
    fine = refine_garment(view.image, (view.mask_visible, view.mask_amodal), view.camera, coarse, cat,
                          load_fine_models(cfg, register_to_curves), cfg)
    tmpl = get_template(cat)
    np.testing.assert_array_equal(fine.mesh.faces, tmpl.mesh.faces)
    assert fine.mesh.vertices.shape == tmpl.mesh.vertices.shape and np.isfinite(fine.mesh.vertices).all()
    assert len(boundary_loops(fine.mesh.faces)) == len(tmpl.boundaries)
    assert set(fine.curves) == set(tmpl.boundary_names)
    assert 0 < fine.num_queries < fine.num_voxels  # the band, not the dense grid
    assert fine.surface.num_faces > 0
    for stage in ("normals", "implicit_view", "surface", "boundaries", "registration", "metrics", "total"):
        assert fine.timings_s[stage] >= 0.0, stage
    assert 0.0 <= fine.flipped_face_fraction <= 1.0 and np.isfinite(fine.p99_to_surface_mm)
    # the garment moved onto the surface but stayed where the coarse one was (an untrained network
    # predicts about the coarse garment): within a few voxels
    assert np.median(np.linalg.norm(fine.mesh.vertices - coarse.vertices, axis=1)) < 3 * FAST_VOXEL_M
    rec = fine.record()
    json.dumps(rec)
    assert rec["num_queries"] == fine.num_queries and set(rec["boundaries"]) == set(tmpl.boundary_names)
    on = view.mask_amodal
    np.testing.assert_allclose(np.linalg.norm(fine.normals_front[on], axis=1), 1.0, atol=1e-5)
    assert (fine.normals_front[on][:, 2] < 0).all() and (fine.normals_back[on][:, 2] > 0).all()


@pytest.mark.slow
def test_a_boundary_with_too_few_curve_points_keeps_the_coarse_loop(smoke_models, test_view, monkeypatch):
    """The registration gets the predicted curve where there is one and the coarse loop where the
    prediction has fewer than ``min_curve_points`` points."""
    import dataclasses

    import garverse.models.boundary as boundary_module
    from garverse.garment.templates import get_template
    from garverse.models.boundary import BoundaryCurve
    from garverse.recon.fine import load_fine_models, refine_garment

    view, coarse, cat = test_view
    tmpl = get_template(cat)
    first, *rest = [b.name for b in tmpl.boundaries]
    loops = {b.name: coarse.vertices[b.vertex_indices] for b in tmpl.boundaries}
    shifted = loops[first] + np.array([0.0, 0.0, 0.01])

    def scripted_curves(model, inputs, coarse_loops, config):
        assert list(coarse_loops) == [b.name for b in tmpl.boundaries]  # slot order
        out = {n: BoundaryCurve(n, np.zeros((2, 3)), np.zeros(2), np.zeros((2, 3)), 0.02) for n in coarse_loops}
        out[first] = BoundaryCurve(first, shifted, np.arange(len(shifted)), shifted, 1.0)
        return out

    seen = {}

    def spy_registrar(mesh, boundaries, target, curves, category, preset):
        seen.update(curves=curves, category=category, preset=preset, boundaries=boundaries)

        class Result:
            seconds = {"nicp": 0.0}

        Result.mesh = mesh
        return Result()

    monkeypatch.setattr(boundary_module, "predict_boundary_curves", scripted_curves)
    cfg = dataclasses.replace(_fast_config(smoke_models), silhouette=None)  # the registration's own result
    fine = refine_garment(view.image, (view.mask_visible, view.mask_amodal), view.camera, coarse, cat,
                          load_fine_models(cfg, spy_registrar), cfg)
    assert fine.boundary_sources == {first: "predicted", **{n: "coarse_loop" for n in rest}}
    np.testing.assert_array_equal(seen["curves"][first], shifted)
    for n in rest:
        np.testing.assert_array_equal(seen["curves"][n], loops[n])
    assert seen["category"] == cat and seen["preset"] == "quick"
    assert [b.name for b in seen["boundaries"]] == [b.name for b in tmpl.boundaries]
    assert fine.flipped_face_fraction == 0.0  # the spy returned the coarse garment itself


@pytest.mark.slow
def test_the_registered_displacement_is_low_pass_filtered(smoke_models, test_view):
    """The fine mesh is M_P + the registration's displacement filtered by (I + λK)^-1
    (``FineConfig.displacement_smoothing``; oracle: ``geometry.topology.screened_smooth``): a
    uniform shift passes unchanged, per-vertex noise is damped, and λ = 0 keeps the registration's
    mesh exactly."""
    import dataclasses

    from garverse.core.mesh import TriMesh
    from garverse.geometry.topology import screened_smooth
    from garverse.recon.fine import load_fine_models, refine_garment

    view, coarse, cat = test_view
    rng = np.random.default_rng(3)
    shift = np.array([0.004, -0.002, 0.003])
    noise = rng.normal(scale=0.003, size=coarse.vertices.shape)

    def noisy_registrar(mesh, boundaries, target, curves, category, preset):
        class Result:
            seconds = {"nicp": 0.0}

        Result.mesh = TriMesh(mesh.vertices + shift + noise, mesh.faces)
        return Result()

    cfg = _fast_config(smoke_models)
    models = load_fine_models(cfg, noisy_registrar)
    masks = (view.mask_visible, view.mask_amodal)
    fine = refine_garment(view.image, masks, view.camera, coarse, cat, models, cfg)
    lam = cfg.displacement_smoothing
    assert lam > 0
    want = coarse.vertices + screened_smooth(shift + noise, coarse.faces, 1.0 / lam)
    np.testing.assert_allclose(fine.registered.vertices, want, atol=1e-9)  # before the silhouette step
    np.testing.assert_array_equal(fine.mesh.faces, coarse.faces)
    d = fine.registered.vertices - coarse.vertices
    np.testing.assert_allclose(d.mean(axis=0), (shift + noise).mean(axis=0), atol=1e-9)  # 1^T K = 0
    assert np.linalg.norm(d - d.mean(0), axis=1).mean() < 0.6 * np.linalg.norm(noise - noise.mean(0), axis=1).mean()
    assert "smoothing" in fine.timings_s
    raw = refine_garment(view.image, masks, view.camera, coarse, cat, models,
                         dataclasses.replace(cfg, displacement_smoothing=0.0, silhouette=None))
    np.testing.assert_allclose(raw.mesh.vertices, coarse.vertices + shift + noise, atol=1e-12)
    with pytest.raises(ValueError, match="displacement_smoothing"):
        dataclasses.replace(cfg, displacement_smoothing=-1.0)


def test_the_silhouette_step_is_the_last_one(smoke_models, test_view):
    """With ``FineConfig.silhouette`` the fine garment is ``fit_free_form`` of the registered one
    (oracle: the function itself), the record says what it did, and the outline
    moved towards the masks; off, the registered garment is the result."""
    import dataclasses

    from garverse.core.mesh import TriMesh
    from garverse.recon.fine import FINE_SILHOUETTE_FIT, load_fine_models, refine_garment
    from garverse.recon.silhouette_fit import fit_free_form

    view, coarse, cat = test_view
    shift = np.array([0.03, 0.0, 0.0])  # the registration moved the garment off its masks

    def shifting_registrar(mesh, boundaries, target, curves, category, preset):
        class Result:
            seconds = {"nicp": 0.0}

        Result.mesh = TriMesh(mesh.vertices + shift, mesh.faces)
        return Result()

    cfg = dataclasses.replace(_fast_config(smoke_models), displacement_smoothing=0.0)
    assert cfg.silhouette == FINE_SILHOUETTE_FIT
    models = load_fine_models(cfg, shifting_registrar)
    masks = (view.mask_visible, view.mask_amodal)
    fine = refine_garment(view.image, masks, view.camera, coarse, cat, models, cfg)
    np.testing.assert_allclose(fine.registered.vertices, coarse.vertices + shift, atol=1e-12)
    want = fit_free_form(coarse.vertices + shift, coarse.faces, view.camera, view.mask_visible,
                         view.mask_amodal, cfg.silhouette)
    np.testing.assert_allclose(fine.mesh.vertices, want.vertices_world, atol=1e-9)
    rec = fine.record()["silhouette"]
    assert rec["skipped"] is None and rec["rms_mm"] > 1.0
    assert rec["iou_amodal_after"] > rec["iou_amodal_before"] + 0.02
    assert "silhouette" in fine.timings_s
    off = refine_garment(view.image, masks, view.camera, coarse, cat, models, dataclasses.replace(cfg, silhouette=None))
    assert off.silhouette is None and off.record()["silhouette"] is None
    np.testing.assert_allclose(off.mesh.vertices, coarse.vertices + shift, atol=1e-12)
    assert off.registered is off.mesh
    with pytest.raises(ValueError, match="free_form"):
        dataclasses.replace(cfg, silhouette=dataclasses.replace(FINE_SILHOUETTE_FIT, free_form=None))


# --- reconstruct on a real photo ------------------------------------------------------------------


@pytest.mark.slow
@requires_real("ryota.png")
def test_reconstruct_fine_level_on_a_real_photo(smoke_models, tmp_path, capsys):
    from garverse.garment.templates import get_template
    from garverse.io.mesh_io import read_mesh

    out = tmp_path / "out"
    rc = cli_main(["reconstruct", str(real_photo("ryota.png")), "--out", str(out), "--category", "top", "--no-fit",
                   "--level", "fine", "--normal-model", str(smoke_models["normal"]),
                   "--implicit-model", str(smoke_models["implicit"]), "--boundary-model", str(smoke_models["boundary"]),
                   "--fine-voxel-mm", str(1000 * FAST_VOXEL_M)])
    assert rc == 0
    assert "ok (fine)" in capsys.readouterr().out
    d = out / "ryota" / "person_00"
    report = json.loads((d / "report.json").read_text())
    assert report["level"] == "fine" and report["fine_skipped"] is None
    (g,) = report["garments"]
    assert g["level"] == "fine" and g["fine_skipped"] is None
    assert 0 < g["fine"]["num_queries"] < g["fine"]["num_voxels"]
    assert {"normals", "surface", "boundaries", "registration", "total"} <= set(g["fine"]["timings_s"])
    assert "fine.top" in report["timings_s"]
    for name in ("top.ply", "top.obj", "top.glb", "top_silhouette.png", "top_coarse.ply", "body.glb", "overlay.png",
                 "views.png", "manifest.json"):
        assert (d / name).is_file(), name
    assert g["files"]["coarse_ply"] == "top_coarse.ply"
    fine, coarse = read_mesh(d / "top.ply"), read_mesh(d / "top_coarse.ply")
    faces = get_template("top").mesh.faces
    np.testing.assert_array_equal(fine.faces, faces)
    np.testing.assert_array_equal(coarse.faces, faces)
    assert not np.allclose(fine.vertices, coarse.vertices)
    from PIL import Image

    assert Image.open(d / "views.png").width > 5 * 320  # six tiles: coarse and fine per view
    manifest = json.loads((d / "manifest.json").read_text())
    assert manifest["config"]["level"] == "fine"
    assert manifest["config"]["fine"]["voxel_m"] == pytest.approx(FAST_VOXEL_M)


@pytest.mark.slow
@requires_real("ryota.png")
def test_garments_refined_in_parallel_equal_those_refined_one_after_the_other(smoke_models, tmp_path):
    """``ReconstructConfig.workers``: two garments estimated, fitted and refined by forked workers
    give the meshes, reports and layering of the in-process run."""
    from garverse.io.mesh_io import read_mesh
    from garverse.recon.reconstruct import ReconstructConfig, reconstruct_photo
    from garverse.register.curve_targets import register_to_curves

    reports, meshes = {}, {}
    for workers in (1, 2):
        cfg = ReconstructConfig(fine=_fast_config(smoke_models), workers=workers)
        out = tmp_path / f"w{workers}"
        reports[workers] = reconstruct_photo(real_photo("ryota.png"), out, cfg, categories=("top", "pant"),
                                             registrar=register_to_curves)
        meshes[workers] = {g["category"]: read_mesh(out / g["files"]["ply"]) for g in reports[workers]["garments"]}
    assert [g["level"] for g in reports[2]["garments"]] == ["fine", "fine"]
    assert "fine.garments_wall" in reports[2]["timings_s"]
    for cat, mesh in meshes[1].items():
        np.testing.assert_array_equal(meshes[2][cat].faces, mesh.faces)
        np.testing.assert_allclose(meshes[2][cat].vertices, mesh.vertices, rtol=0, atol=1e-9)
    for g1, g2 in zip(reports[1]["garments"], reports[2]["garments"]):
        assert g1["fine"]["num_queries"] == g2["fine"]["num_queries"]
        assert g1["fine"]["boundaries"] == g2["fine"]["boundaries"]
        assert g1["silhouette_fit"]["iterations"] == g2["silhouette_fit"]["iterations"]
        assert g1["coefficients"] == pytest.approx(g2["coefficients"], abs=1e-9)


@pytest.mark.slow
@requires_real("ryota.png")
def test_reconstruct_falls_back_to_the_coarse_level_without_a_model(smoke_models, tmp_path, capsys):
    out = tmp_path / "out"
    missing = tmp_path / "no_such_boundary_model.safetensors"
    rc = cli_main(["reconstruct", str(real_photo("ryota.png")), "--out", str(out), "--category", "top", "--no-fit",
                   "--normal-model", str(smoke_models["normal"]), "--implicit-model", str(smoke_models["implicit"]),
                   "--boundary-model", str(missing)])
    assert rc == 0
    assert "ok (coarse)" in capsys.readouterr().out
    d = out / "ryota" / "person_00"
    report = json.loads((d / "report.json").read_text())
    assert report["level"] == "coarse"
    assert "boundary model" in report["fine_skipped"] and str(missing) in report["fine_skipped"]
    (g,) = report["garments"]
    assert g["level"] == "coarse" and g["fine"] is None and g["fine_skipped"] == report["fine_skipped"]
    assert "coarse_ply" not in g["files"] and not (d / "top_coarse.ply").exists()
    for name in ("top.ply", "top.obj", "top.glb", "views.png", "report.json"):
        assert (d / name).is_file(), name


# --- the shipped networks ------------------------------------------------------------------------


@pytest.mark.slow
@requires_real("ryota.png")
def test_shipped_fine_level_on_a_real_photo(tmp_path, capsys):
    """The default run, with the three shipped fine networks, on a real photo nobody trained on: the
    fine top keeps the template's topology, moves off the coarse one by a garment-scale amount (not
    nothing, not a blow-up), with few flipped faces, and its silhouette still matches the photo's
    masks (measured in session 8: mean shift 17 mm, 2.6 % flipped, amodal IoU 0.95)."""
    from garverse.garment.templates import get_template
    from garverse.io.mesh_io import read_mesh

    out = tmp_path / "out"
    assert cli_main(["reconstruct", str(real_photo("ryota.png")), "--out", str(out), "--category", "top"]) == 0
    assert "ok (fine)" in capsys.readouterr().out
    d = out / "ryota" / "person_00"
    report = json.loads((d / "report.json").read_text())
    (g,) = report["garments"]
    assert report["level"] == "fine" and g["level"] == "fine"
    assert g["fine"]["flipped_face_fraction"] < 0.1
    assert g["silhouette_iou"]["amodal"] > 0.8
    fine, coarse = read_mesh(d / "top.ply"), read_mesh(d / "top_coarse.ply")
    np.testing.assert_array_equal(fine.faces, get_template("top").mesh.faces)
    assert np.isfinite(fine.vertices).all()
    shift_mm = 1000.0 * np.linalg.norm(fine.vertices - coarse.vertices, axis=1).mean()
    assert 1.0 < shift_mm < 60.0
