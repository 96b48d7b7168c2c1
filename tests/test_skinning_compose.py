"""Skinning transfer (Eqs. 7-10), the composition equations (Eqs. 1-3) on known offsets, PCA (Eq. 4)."""

import numpy as np
import pytest

from garverse.garment.bodyfit import body_context, mean_body_context
from garverse.garment.pca import GarmentPCA, fit_pca, reconstruction_error_mm
from garverse.garment.skinning import inverse_distance_weights, transfer_skinning
from garverse.garment.templates import get_template
from garverse.garment import compose


def _random_bone_transforms(rng, j):
    from scipy.spatial.transform import Rotation

    t = np.tile(np.eye(4), (j, 1, 1))
    t[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (j, 3))).as_matrix()
    t[:, :3, 3] = rng.normal(0, 0.1, (j, 3))
    return t


def test_inverse_distance_weights_hand_computed():
    body = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    w = inverse_distance_weights(np.array([[0.25, 0, 0]]), body, k=2).toarray()
    # distances 0.25 and 0.75 -> weights 4 and 4/3 -> normalised 0.75 and 0.25
    assert np.allclose(w[0], [0.75, 0.25, 0.0])


def test_transferred_weights_are_convex_and_follow_the_body():
    ctx = mean_body_context()
    t = get_template("top")
    tr = transfer_skinning(t.mesh.vertices, t.mesh.faces, ctx.vertices_rest, ctx.skin_weights)
    w = tr.skin_weights
    assert np.allclose(w.sum(1), 1.0) and (w >= 0).all()
    # The left cuff is driven by left-arm bones.
    cuff = t.boundary("left_cuff").vertex_indices
    arm = [i for i, b in enumerate(ctx.bone_labels) if b.endswith(".L") and ("arm" in b or "wrist" in b)]
    assert w[cuff][:, arm].sum(1).mean() > 0.9
    smoothed = transfer_skinning(t.mesh.vertices, t.mesh.faces, ctx.vertices_rest, ctx.skin_weights, 10)
    assert np.allclose(smoothed.skin_weights.sum(1), 1.0)


def test_shape_displacement_transfer_moves_garment_with_the_body():
    mean = mean_body_context()
    tall = body_context(np.array([0.5, 0.5, 0.5, 0.5, 0.95, 0.5]))
    t = get_template("skirt")
    tr = transfer_skinning(t.mesh.vertices, t.mesh.faces, mean.vertices_rest, mean.skin_weights)
    disp = tr.transfer_displacement(tall.vertices_rest - mean.vertices_rest)
    # A uniform body offset transfers exactly (weights are convex).
    assert np.allclose(tr.transfer_displacement(np.tile([0.1, 0.2, 0.3], (len(mean.vertices_rest), 1))), [0.1, 0.2, 0.3])
    assert np.abs(disp).max() > 0.01


def test_composition_equations_on_known_offsets():
    rng = np.random.default_rng(0)
    n, j = 50, 4
    s = rng.normal(size=(3, n, 3))
    lam = np.array([0.2, 0.3, 0.5])
    m_c = compose.interpolate_styles(s, lam)
    assert np.allclose(m_c, 0.2 * s[0] + 0.3 * s[1] + 0.5 * s[2])
    l_c = rng.normal(size=(n, 3))
    detail = rng.normal(scale=0.01, size=(n, 3))
    m_l = compose.add_local_detail(m_c, l_c, l_c + detail)
    assert np.allclose(m_l - m_c, detail)  # Eq. 1 transfers exactly the detail offsets
    # Eq. 3 then Eq. 2: a known rest-space offset T survives LBS^-1 and LBS.
    w = rng.dirichlet(np.ones(j), size=n)
    bt = _random_bone_transforms(rng, j)
    d_t = rng.normal(size=(n, 3))
    t_true = rng.normal(scale=0.02, size=(n, 3))
    d_f = compose.compose_fine(d_t, np.zeros((n, 3)), t_true, w, bt)
    t_est = compose.deformation_offsets(d_t, d_f, w, bt)
    assert np.allclose(t_est, t_true, atol=1e-9)
    # M_D with zero offsets and identity transforms is M_L + shape displacement.
    shape = rng.normal(scale=0.01, size=(n, 3))
    ident = np.tile(np.eye(4), (j, 1, 1))
    assert np.allclose(compose.compose_fine(m_l, shape, np.zeros((n, 3)), w, ident), m_l + shape)


def test_interpolation_rejects_bad_weights():
    with pytest.raises(ValueError):
        compose.interpolate_styles(np.zeros((2, 3, 3)), np.array([0.7, 0.7]))


def test_pca_recovers_a_low_rank_family(tmp_path):
    rng = np.random.default_rng(1)
    base = rng.normal(size=(30, 3))
    modes = rng.normal(size=(3, 30, 3))
    coeffs = rng.normal(size=(40, 3))
    garments = base + np.tensordot(coeffs, modes, axes=1)
    model = fit_pca("skirt", garments, num_components=32)
    assert model.num_components == 32
    err = reconstruction_error_mm(model, garments)
    assert err["max_mm"] < 1e-6
    # Three modes explain everything.
    assert model.explained_variance_ratio[:3].sum() > 1 - 1e-9
    # Components are orthonormal; encode/decode are inverse on the span.
    assert np.allclose(model.components @ model.components.T, np.eye(32), atol=1e-9)
    model.save(tmp_path / "skirt.npz")
    loaded = GarmentPCA.load(tmp_path / "skirt.npz")
    assert loaded.category == "skirt"
    assert np.allclose(loaded.decode(loaded.encode(garments[:2])), garments[:2])
    small = fit_pca("skirt", garments[:5])
    assert small.num_components == 4


def test_transferred_offsets_on_one_triangle_are_hand_computed():
    # D_T: one triangle in z = 0 with offsets 1, 2, 3 (x) at its corners.
    d_t = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1.0, 0]])
    t = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    faces = np.array([[0, 1, 2]])
    targets = np.array([
        [1 / 3, 1 / 3, 0.2],   # above the centroid: the mean offset
        [-1.0, -1.0, 0.0],     # beyond corner 0: its offset
        [0.5, -0.5, 0.0],      # beyond the middle of edge 0-1: their mean
        [0.25, 0.5, -0.1],     # below an interior point: 0.25 of corner 1, 0.5 of corner 2
    ])
    got = compose.transfer_offsets(targets, d_t, faces, t)
    want = np.array([2.0, 1.0, 1.5, 0.25 * 1 + 0.25 * 2 + 0.5 * 3])
    assert np.allclose(got[:, 0], want, atol=1e-6) and np.allclose(got[:, 1:], 0.0)


def test_transferred_offsets_of_the_pairs_own_garment_are_its_offsets():
    # The paper's vertex-by-vertex transfer and ours agree on D_T itself, and an affine offset field
    # is carried exactly to any point on D_T's surface.
    tmpl = get_template("skirt").mesh
    rng = np.random.default_rng(3)
    a = rng.normal(scale=0.1, size=(3, 3))
    b = rng.normal(scale=0.01, size=3)
    t = tmpl.vertices @ a.T + b
    assert np.allclose(compose.transfer_offsets(tmpl.vertices, tmpl.vertices, tmpl.faces, t), t, atol=1e-5)
    f = rng.integers(tmpl.num_faces, size=200)
    w = rng.dirichlet(np.ones(3), size=200)
    on_surface = np.einsum("nk,nkd->nd", w, tmpl.vertices[tmpl.faces[f]])
    got = compose.transfer_offsets(on_surface, tmpl.vertices, tmpl.faces, t)
    assert np.allclose(got, on_surface @ a.T + b, atol=1e-5)


def test_smoothing_the_offsets_keeps_constants_and_halves_a_jump_on_a_fan():
    # A fan of 4 triangles around vertex 0: neighbours of 0 are 1..4; each rim vertex has 0 and two
    # rim neighbours. T = 1 (x) at the centre only: one step gives the centre (1 + 0) / 2 = 0.5 and
    # each rim vertex (0 + 1/3) / 2 = 1/6 (its neighbours: the centre and two rim vertices).
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    t = np.zeros((5, 3))
    t[0, 0] = 1.0
    one = compose.smooth_offsets(t, faces, 1)
    assert np.allclose(one[:, 0], [0.5, 1 / 6, 1 / 6, 1 / 6, 1 / 6]) and np.allclose(one[:, 1:], 0.0)
    assert np.array_equal(compose.smooth_offsets(t, faces, 0), t)
    tmpl = get_template("coat").mesh
    const = np.tile([0.01, -0.02, 0.03], (tmpl.num_vertices, 1))
    assert np.allclose(compose.smooth_offsets(const, tmpl.faces, 5), const, atol=1e-12)
    # A spike (one vertex read from another layer) shrinks, and the field's sum moves little.
    spike = np.zeros((tmpl.num_vertices, 3))
    spike[100, 2] = 0.05
    got = compose.smooth_offsets(spike, tmpl.faces, 5)
    assert got[100, 2] < 0.25 * 0.05 and np.abs(got).max() == got[100, 2]
    with pytest.raises(ValueError, match=">= 0"):
        compose.smooth_offsets(t, faces, -1)


def test_a_shorter_garment_takes_the_offsets_of_the_place_it_covers():
    # A deformation that lifts only the lower half of a skirt (a hem flung up). A short skirt whose
    # vertices cover the upper half, 5 mm outside the long one, gets none of it by closest point,
    # where the paper's vertex-by-vertex transfer would give its hem the long hem's offset.
    from garverse.geometry.normals import vertex_normals

    tmpl = get_template("skirt")
    v, faces = tmpl.mesh.vertices, tmpl.mesh.faces
    z0 = np.percentile(v[:, 2], 50)
    t = np.where(v[:, 2:3] < z0, np.array([0.0, 0.3, 0.2]), 0.0)
    upper = v[:, 2] > z0 + 0.03
    short = (v + 0.005 * vertex_normals(v, faces))[upper]
    assert np.abs(compose.transfer_offsets(short, v, faces, t)).max() < 1e-9
    hem = tmpl.boundary("hem").vertex_indices
    assert np.allclose(t[hem], [0.0, 0.3, 0.2])
