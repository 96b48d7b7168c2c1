"""Coarse reconstruction: category rules on hand-made masks, layering, the skinned glTF against our
LBS, and ``garverse reconstruct`` end to end on a real photo and on bad input."""

import json

import numpy as np
import pytest
import torch

from garverse.body.keypoints import K
from garverse.cli.main import main as cli_main
from garverse.vision.categories import guess_categories, legs_apart, sleeve_coverage
from garverse.vision.masks import GarmentMasks

from conftest import real_photo, requires_real


def _keypoints():
    """A standing person in a 100 x 200 image: hips at row 100, knees 140, elbows 70, wrists 95."""
    uv = np.zeros((23, 2))
    vis = np.ones(23)
    for side, x in (("left", 60.0), ("right", 40.0)):
        uv[K[f"{side}_hip"]] = (x - 5, 100)
        uv[K[f"{side}_knee"]] = (x - 5, 140)
        uv[K[f"{side}_elbow"]] = (x + 15 * (1 if side == "left" else -1), 70)
        uv[K[f"{side}_wrist"]] = (x + 18 * (1 if side == "left" else -1), 95)
    return uv, vis


def _masks(full=None, upper=None, lower=None):
    z = np.zeros((200, 100), bool)
    f, u, lo = (z if m is None else m for m in (full, upper, lower))
    layout = "full" if full is not None else "upper+lower"
    return GarmentMasks(u, u, lo, lo, f, f, layout, "user")


def test_trousers_and_skirt_from_the_gap_between_the_legs():
    uv, vis = _keypoints()
    trousers = np.zeros((200, 100), bool)
    trousers[90:180, 30:48] = True
    trousers[90:180, 52:70] = True
    trousers[90:115, 30:70] = True  # joined above the crotch (row 114)
    skirt = np.zeros((200, 100), bool)
    skirt[90:160, 28:72] = True
    # crotch row = 100 + 0.35 * (140 - 100) = 114; rows 114..179 hold mask, 115..179 are split in two
    assert legs_apart(trousers, uv, vis) == pytest.approx(65 / 66)
    assert legs_apart(skirt, uv, vis) == 0.0
    assert [g.category for g in guess_categories(_masks(lower=trousers), uv, vis)] == ["pant"]
    assert [g.category for g in guess_categories(_masks(lower=skirt), uv, vis)] == ["skirt"]


def test_coat_and_dress_from_the_forearms():
    uv, vis = _keypoints()
    dress = np.zeros((200, 100), bool)
    dress[50:170, 35:65] = True
    coat = dress.copy()
    coat[60:100, 15:85] = True  # sleeves over both forearms
    assert sleeve_coverage(dress, uv, vis) == 0.0 and sleeve_coverage(coat, uv, vis) == 1.0
    assert guess_categories(_masks(full=coat), uv, vis)[0].category == "coat"
    d = guess_categories(_masks(full=dress), uv, vis)[0]
    assert d.category == "dress" and d.confidence == 1.0
    vis_no_arms = vis.copy()
    vis_no_arms[[K["left_wrist"], K["right_wrist"]]] = 0.0
    assert guess_categories(_masks(full=coat), uv, vis_no_arms)[0].confidence == 0.5  # unseen: a guess


def test_occlusion_masks_follow_the_layer_order():
    from garverse.recon.reconstruct import occlusion_masks
    from garverse.vision.categories import GarmentGuess
    from garverse.vision.masks import GarmentMasks
    from garverse.vision.parsed_masks import ParsedGarment

    def m(*cols):
        out = np.zeros((2, 6), bool)
        out[:, list(cols)] = True
        return out

    empty = m()
    parsed = (ParsedGarment("pant", 0.9, m(0), m(0, 1), {}), ParsedGarment("top", 0.9, m(1, 2), m(1, 2, 3), {}),
              ParsedGarment("coat", 0.8, m(3, 4), m(2, 3, 4, 5), {}))
    masks = GarmentMasks(*([empty] * 6), layout="upper+lower", source="parser", garments=parsed)
    g = {c: GarmentGuess(c, r, 0.9, {}, "parser") for c, r in (("pant", "lower"), ("top", "upper"), ("coat", "upper"))}
    guesses = list(g.values())
    covered, under = occlusion_masks(masks, guesses, g["top"])
    # the coat's pixels, seen (3, 4) or hidden (2, 5), less those where the top is seen (2)
    np.testing.assert_array_equal(covered, m(3, 4, 5))
    np.testing.assert_array_equal(under, m(0))                       # the trousers, seen under the top
    covered, under = occlusion_masks(masks, guesses, g["pant"])
    np.testing.assert_array_equal(covered, m(1, 2, 3, 4, 5))          # top and coat
    assert under is None
    covered, under = occlusion_masks(masks, guesses, g["coat"])
    assert covered is None                                           # nothing over a coat
    np.testing.assert_array_equal(under, m(0, 1, 2))                 # trousers and top seen
    assert occlusion_masks(masks, [g["top"]], g["top"]) == (None, None)


def _grid_sheet(n, spacing, height):
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    xy = (ij - (n - 1) / 2) * spacing
    v = np.column_stack([xy, height(xy)])
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel(), k[:-1, 1:].ravel()
    return v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def test_layer_over_with_faces_moves_the_outer_garment_as_a_sheet():
    """An outer sheet 5 mm above an inner one that has a 2 cm bump: per vertex, the vertices over
    the bump jump onto it and their neighbours stay; with the outer's faces the push spreads to
    the neighbours (a lower Dirichlet energy of the displacement), nothing is left under the inner
    sheet, and far vertices stay put."""
    from garverse.garment.posing import layer_over
    from garverse.geometry.topology import unique_edges

    bump = lambda xy: 0.02 * np.clip(1 - np.linalg.norm(xy, axis=1) / 0.03, 0, None)  # noqa: E731
    inner_v, inner_f = _grid_sheet(61, 0.005, bump)
    outer_v, outer_f = _grid_sheet(31, 0.01, lambda xy: np.full(len(xy), 0.005))
    per_vertex = layer_over(outer_v, inner_v, inner_f, margin=0.004, reach=0.05)
    sheet = layer_over(outer_v, inner_v, inner_f, margin=0.004, reach=0.05, outer_faces=outer_f)
    e = unique_edges(outer_f)
    energy = lambda x: float((np.diff((x - outer_v)[e], axis=1) ** 2).sum())  # noqa: E731  (Dirichlet)
    assert energy(sheet) < 0.85 * energy(per_vertex)  # measured 0.73
    # nothing under the inner sheet: each outer vertex at least the margin above the bump below it
    assert np.all(sheet[:, 2] >= bump(sheet[:, :2]) + 0.004 - 1e-9 - 0.004 * (bump(sheet[:, :2]) > 0))
    assert np.all(sheet[:, 2] >= per_vertex[:, 2] - 0.004)
    far = np.linalg.norm(outer_v[:, :2], axis=1) > 0.12
    assert np.abs(sheet[far] - outer_v[far]).max() < 1e-3
    np.testing.assert_array_equal(layer_over(outer_v + [0, 0, 0.1], inner_v, inner_f, 0.004, 0.05, outer_f),
                                  outer_v + [0, 0, 0.1])  # nothing under: unchanged


def test_wear_in_order_lays_each_garment_over_all_before_it():
    from garverse.garment.posing import layer_over, wear_in_order

    bump = lambda xy: 0.02 * np.clip(1 - np.linalg.norm(xy, axis=1) / 0.03, 0, None)  # noqa: E731
    inner = _grid_sheet(41, 0.005, bump)
    middle = _grid_sheet(31, 0.0067, lambda xy: np.full(len(xy), 0.002))
    outer = _grid_sheet(21, 0.01, lambda xy: np.full(len(xy), 0.001))
    meshes = [inner, middle, outer]
    worn = wear_in_order([m[0] for m in meshes], [m[1] for m in meshes])
    np.testing.assert_array_equal(worn[0], inner[0])            # the innermost is not moved
    mid = layer_over(middle[0], inner[0], inner[1])
    np.testing.assert_allclose(worn[1], mid, atol=0)
    np.testing.assert_allclose(worn[2], layer_over(layer_over(outer[0], inner[0], inner[1]), mid, middle[1]), atol=0)
    # stacked over the 2 cm bump: the centre vertices, 2 and 1 mm up before, pushed out onto its
    # slope (the closest points), the outer one over the middle one
    centre = [int(np.argmin(np.linalg.norm(m[0][:, :2], axis=1))) for m in meshes]
    assert worn[2][centre[2], 2] > worn[1][centre[1], 2] > 0.015
    sheet = wear_in_order([m[0] for m in meshes], [m[1] for m in meshes], "sheet")
    np.testing.assert_allclose(sheet[1], layer_over(middle[0], inner[0], inner[1], outer_faces=middle[1]), atol=0)
    with pytest.raises(ValueError, match="layering"):
        wear_in_order([inner[0]], [inner[1]], "cloth")


def test_skinned_glb_reproduces_our_lbs(body, tmp_path):
    from garverse.body.anny_body import lbs
    from garverse.io.gltf import read_skinned_glb, write_skinned_glb

    p = body.default_params()
    p.pose_rotvec[0, body.bone_index("upperarm01.L")] = torch.tensor([0.0, 0.0, 0.8])
    p.pose_rotvec[0, body.bone_index("upperleg01.R")] = torch.tensor([0.6, 0.0, 0.2])
    p.translation[0] = torch.tensor([0.3, -1.0, 0.1])
    with torch.no_grad():
        st = body.forward(p)
        rest = body.rest_model(p.phenotypes)
    frames = rest["rest_bone_poses"][0].double().numpy()
    tr = st.bone_transforms[0].double().numpy()
    # a few garment-like points with blended weights, and the body itself
    rng = np.random.default_rng(0)
    idx = rng.choice(body.num_vertices, 300, replace=False)
    v = st.vertices_rest[0].double().numpy()[idx] + 0.01
    w = body.skin_weights.double().numpy()[idx]
    faces = np.stack([np.arange(0, 297, 3), np.arange(1, 298, 3), np.arange(2, 299, 3)], 1)
    path = write_skinned_glb(tmp_path / "g.glb", v, faces, w, body.bone_labels, body.bone_parents, frames, tr, "g")
    d = read_skinned_glb(path)
    expected = lbs(torch.as_tensor(v)[None], torch.as_tensor(w), torch.as_tensor(tr)[None])[0].numpy()
    np.testing.assert_allclose(d["vertices_skinned"], expected, atol=2e-5)  # float32 file, <= 8 influences
    np.testing.assert_allclose(d["vertices_rest"], v, atol=1e-6)
    np.testing.assert_array_equal(d["faces"], faces)
    np.testing.assert_allclose(d["weights"].sum(1), 1.0, atol=1e-6)


@requires_real("ryota.png")
def test_reconstruct_cli_on_a_real_photo(tmp_path, capsys):
    out = tmp_path / "out"
    # the coarse level: the fine level has its own test (tests/test_fine_recon.py) and triples the time
    assert cli_main(["reconstruct", str(real_photo("ryota.png")), "--out", str(out), "--level", "coarse"]) == 0
    d = out / "ryota" / "person_00"
    report = json.loads((d / "report.json").read_text())
    cats = [g["category"] for g in report["garments"]]
    assert cats == ["pant", "top"]  # layered: the lower garment first
    from PIL import Image

    from garverse.garment.templates import get_template
    from garverse.io.mesh_io import read_mesh

    for g in report["garments"]:
        mesh = read_mesh(d / g["files"]["ply"])
        tmpl = get_template(g["category"])
        np.testing.assert_array_equal(mesh.faces, tmpl.mesh.faces)  # template topology
        assert set(g["boundaries"]) == set(tmpl.boundary_names)
        sil = np.asarray(Image.open(d / g["files"]["silhouette"]))
        assert sil.shape == (report["original_size"][1], report["original_size"][0])
        assert set(np.unique(sil)) <= {0, 255} and sil.max() == 255
        assert 0.2 < g["silhouette_iou"]["amodal"] <= 1.0
        fit = g["silhouette_fit"]  # the PCA stage, then the free-form stage (on by default)
        assert fit["iou_visible"][1] > fit["iou_visible"][0] and 0.0 < fit["free_form_rms_m"] < 0.1
    for name in ("body.glb", "overlay.png", "views.png", "manifest.json", "pant.obj", "top.glb"):
        assert (d / name).is_file(), name
    assert "ryota.png" in capsys.readouterr().out  # the summary table


def test_reconstruct_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "not_a_photo.png"
    bad.write_text("no image here")
    out = tmp_path / "out"
    assert cli_main(["reconstruct", str(bad), "--out", str(out)]) == 2
    assert "not_a_photo.png" in capsys.readouterr().err
    assert not (out / "not_a_photo").exists()
    assert cli_main(["reconstruct", str(tmp_path / "missing.jpg"), "--out", str(out)]) == 2
    assert cli_main(["reconstruct", str(bad), "--out", str(out), "--category", "top", "top"]) == 2
    assert cli_main(["reconstruct", str(bad), "--out", str(out), "--workers", "0"]) == 2
    assert "--workers 0" in capsys.readouterr().err


@requires_real("ryota.png")
def test_reconstruct_with_a_trained_coarse_model(mini_synth_run, tmp_path):
    """A (smoke-)trained coarse estimator plugs in: the skirt comes from G(alpha) predicted from the
    photo (coefficients reported, the T-posed garment equal to the model's decoding), the top, which
    the model has no head for, from the shipped statistical model (its mean, then fitted)."""
    from garverse.models.coarse import load_coarse_estimator
    from garverse.recon.reconstruct import ReconstructConfig, reconstruct_person
    from garverse.recon.body_stage import process_photo
    from garverse.train.coarse import COARSE_PRESETS, train_coarse

    root, _ = mini_synth_run
    train_coarse(root, tmp_path / "coarse", COARSE_PRESETS["smoke"])
    ckpt = tmp_path / "coarse" / "coarse_estimator.safetensors"
    cfg = ReconstructConfig(coarse_model=str(ckpt))
    res = process_photo(real_photo("ryota.png"), cfg.body)
    rec = reconstruct_person(res, cfg, ("skirt", "top"))
    skirt, top = rec.garments
    assert skirt.guess.category == "skirt" and skirt.source == str(ckpt) and skirt.coefficients is not None
    model, _, pca = load_coarse_estimator(ckpt)
    np.testing.assert_allclose(skirt.vertices_tpose, pca["skirt"].decode(skirt.coefficients), atol=1e-5)
    assert top.source == "pca_mean" and top.coefficients is not None  # the shipped statistical model


def test_shipped_pca_models_match_their_templates_topology():
    """Every category ships a statistical garment model (Eq. 4) in template topology, with its
    provenance; decoding is linear and its stds are the data's spread."""
    from garverse.core.categories import CATEGORIES
    from garverse.garment.pca import load_shipped_pca
    from garverse.garment.templates import get_template

    for c in CATEGORIES:
        model, stds = load_shipped_pca(c)
        assert model.mean.shape == get_template(c).mesh.vertices.shape
        assert stds.shape == (model.num_components,) and (stds > 0).all()
        comps = model.components.astype(np.float64)
        # orthonormal to the shipped float16 components' precision (2^-11 relative per element; the
        # Gram matrix's rounding errors average out to ~3e-5 over the ~10^4 coordinates)
        np.testing.assert_allclose(comps @ comps.T, np.eye(model.num_components), atol=2e-4)
        a = np.arange(1, model.num_components + 1) * 0.01
        np.testing.assert_allclose(model.encode(model.decode(a)), a, atol=2e-4 * np.abs(a).sum())
