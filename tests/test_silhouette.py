"""Soft silhouettes (render.soft_silhouette) against hard references (a brute-force point-in-triangle
test here, the ray-casting renderer) and hand-computed values, the fast op against its dense
naive reference (values and gradients), gradcheck; and the silhouette fit (recon.silhouette_fit)
on a synthetic PCA garment whose truth is known."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from garverse.core.camera import PerspectiveCamera
from garverse.geometry.iou import mask_iou
from garverse.render.soft_silhouette import (contour_edges, edge_neighbours, hard_silhouette, hard_silhouette_uv,
                                             soft_silhouette, soft_silhouette_uv, soft_silhouette_uv_naive)
from garverse.recon.silhouette_fit import (SigmaSchedule, SilhouetteFitConfig, _fit_targets, fit_silhouette,
                                           posed_pca_basis, soft_iou_loss)

#: soft (thresholded at 0.5, tiny sigma) vs hard masks
SOFT_HARD_MIN_IOU = 0.98
#: our point-in-triangle silhouette vs the ray-casting renderer (pixel centres on an edge may differ)
HARD_RENDERER_MIN_IOU = 0.995
#: the fit's quality bounds on the synthetic garment
FIT_MIN_IOU = 0.95
FIT_MAX_TRANSLATION_ERROR_M = 0.01
HIDDEN_MIN_COVERED = 0.93
STAY_MIN_IOU = 0.98
STAY_MAX_TRANSLATION_M = 0.005
STAY_MAX_LOG_SCALE = 0.01
STAY_MAX_COEFFICIENT_CHANGE_STD = 0.2
FREE_FORM_MIN_GAIN = 0.02  # IoU the free-form stage adds on a shape the PCA cannot make
#: fast op vs naive reference, float64
VALUE_ATOL = 1e-12
GRAD_ATOL = 1e-9

MODES = [(a, e) for a in ("union", "max") for e in ("contour", "all")]


def _brute_force_hard(uv: np.ndarray, faces: np.ndarray, size) -> np.ndarray:
    """Every pixel centre against every triangle: inside when the three edge functions share a sign."""
    h, w = size
    jj, ii = np.mgrid[0:h, 0:w]
    p = np.stack([ii + 0.5, jj + 0.5], axis=-1).reshape(-1, 1, 2)
    a, b, c = (uv[faces[:, k]][None] for k in range(3))

    def cross(s, e):
        return (e[..., 0] - s[..., 0]) * (p[..., 1] - s[..., 1]) - (e[..., 1] - s[..., 1]) * (p[..., 0] - s[..., 0])

    e = np.stack([cross(a, b), cross(b, c), cross(c, a)], axis=-1)
    inside = (e >= 0).all(-1) | (e <= 0).all(-1)
    return inside.any(axis=1).reshape(h, w)


def _pinhole(fx: float, width: int, height: int) -> PerspectiveCamera:
    """Identity extrinsics, principal point at the origin: a point (x, y, 1) lands at pixel (fx x, fx y)."""
    return PerspectiveCamera(fx, fx, 0.0, 0.0, width, height, np.eye(4))


def _grid(n: int, size_px: float, fold: bool) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid on z = 1 spanning [1, 1 + size_px] pixels under ``_pinhole(10, ...)``; with
    ``fold`` its right third is folded back over the middle (a fold, and two overlapping layers)."""
    u = np.linspace(0.1, 0.1 + size_px / 10.0, n)
    x, y = np.meshgrid(u, u)
    if fold:
        x0 = u[2 * n // 3]
        x = np.where(x > x0, 2 * x0 - 0.7 * (x - x0), x)
    v = np.stack([x.ravel(), y.ravel(), np.ones(n * n) + 0.01 * x.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    return v, f


def _trimesh(kind: str):
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.4) if kind == "sphere" else \
        trimesh.creation.box(extents=(0.5, 0.35, 0.6))
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _oblique_camera(width=96, height=80) -> PerspectiveCamera:
    return PerspectiveCamera.look_at(np.array([1.1, -1.6, 0.9]), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                     40.0, width, height)


# --------------------------------------------------------------------------------------------
# Hard silhouettes
# --------------------------------------------------------------------------------------------

def test_hard_silhouette_matches_brute_force(rng):
    uv = rng.uniform(-3, 27, size=(30, 2))
    faces = rng.integers(0, 30, size=(12, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    np.testing.assert_array_equal(hard_silhouette_uv(uv, faces, (20, 24)), _brute_force_hard(uv, faces, (20, 24)))


@pytest.mark.parametrize("kind", ["sphere", "box"])
def test_hard_silhouette_matches_the_renderer(kind):
    pytest.importorskip("open3d")
    from garverse.core.mesh import TriMesh
    from garverse.render.rasterizer import LabelledMesh, render_gbuffer

    v, f = _trimesh(kind)
    cam = _oblique_camera()
    ref = render_gbuffer([LabelledMesh(TriMesh(v, f), 1)], cam, backend="raycast").is_foreground
    assert ref.sum() > 500
    assert mask_iou(hard_silhouette(v, f, cam), ref) > HARD_RENDERER_MIN_IOU


def test_raster_size_scales_the_image_plane():
    v, f = _trimesh("sphere")
    cam = _oblique_camera(96, 80)
    half = replace(cam, fx=cam.fx / 2, fy=cam.fy / 2, cx=cam.cx / 2, cy=cam.cy / 2, width=48, height=40)
    np.testing.assert_array_equal(hard_silhouette(v, f, cam, (40, 48)), hard_silhouette(v, f, half))


# --------------------------------------------------------------------------------------------
# Soft silhouettes: limits, hand values, reference, gradients
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["sphere", "box"])
@pytest.mark.parametrize("aggregation,edges", MODES)
def test_soft_tends_to_hard(kind, aggregation, edges):
    v, f = _trimesh(kind)
    cam = _oblique_camera()
    hard = hard_silhouette(v, f, cam)
    soft = soft_silhouette(torch.as_tensor(v), f, cam, None, 0.02, aggregation=aggregation, edges=edges)
    assert soft.shape == hard.shape and float(soft.min()) >= 0.0 and float(soft.max()) <= 1.0
    assert mask_iou(soft.numpy() >= 0.5, hard) > SOFT_HARD_MIN_IOU
    # a wide sigma blurs: the IoU with the hard mask drops
    wide = soft_silhouette(torch.as_tensor(v), f, cam, None, 3.0, aggregation=aggregation, edges=edges)
    assert float((wide - torch.as_tensor(hard, dtype=wide.dtype)).abs().sum()) > \
        float((soft - torch.as_tensor(hard, dtype=soft.dtype)).abs().sum())


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


@pytest.mark.parametrize("aggregation,edges", MODES)
def test_single_triangle_hand_values(aggregation, edges):
    # fx = 10, z = 1: the triangle is (2, 2), (10, 2), (2, 10) in pixels
    cam = _pinhole(10.0, 24, 24)
    v = torch.tensor([[0.2, 0.2, 1.0], [1.0, 0.2, 1.0], [0.2, 1.0, 1.0]], dtype=torch.float64)
    sigma = 1.0
    s = soft_silhouette(v, np.array([[0, 1, 2]]), cam, None, sigma, aggregation=aggregation, edges=edges).numpy()
    r = np.sqrt(4.5)
    expected = {  # (row, col): signed distance of the pixel centre (col + 0.5, row + 0.5)
        (3, 3): 1.5,               # inside, 1.5 px from the legs
        (1, 5): -0.5,              # 0.5 px above the top edge
        (0, 0): -r,                # nearest to the corner (2, 2)
        (7, 7): -3 / np.sqrt(2),   # beyond the hypotenuse x + y = 12
        (11, 11): -11 / np.sqrt(2),
    }
    for (row, col), d in expected.items():
        assert s[row, col] == pytest.approx(_sigmoid(d / sigma), abs=1e-12), (row, col)
    # beyond the face's box grown by cutoff * sigma = 6 px: not visited
    assert s[16, 16] == 0.0 and s[0, 17] == 0.0 and s[3, 15] > 0.0
    # winding does not matter
    flipped = soft_silhouette(v, np.array([[0, 2, 1]]), cam, None, sigma, aggregation=aggregation, edges=edges)
    np.testing.assert_array_equal(flipped.numpy(), s)


@pytest.mark.parametrize("aggregation", ["union", "max"])
def test_two_triangles_aggregate_by_hand(aggregation):
    cam = _pinhole(10.0, 16, 16)
    v = torch.tensor([[0.2, 0.2, 1.0], [1.0, 0.2, 1.0], [0.2, 1.0, 1.0],
                      [0.3, 0.2, 1.0], [1.1, 0.2, 1.0], [0.3, 1.0, 1.0]], dtype=torch.float64)
    s = soft_silhouette(v, np.array([[0, 1, 2], [3, 4, 5]]), cam, None, 1.0, aggregation=aggregation).numpy()
    # pixel (3, 3), centre (3.5, 3.5): 1.5 px inside the first triangle, 0.5 px inside the second
    p1, p2 = _sigmoid(1.5), _sigmoid(0.5)
    want = 1 - (1 - p1) * (1 - p2) if aggregation == "union" else max(p1, p2)
    assert s[3, 3] == pytest.approx(want, abs=1e-12)


def test_faces_behind_the_camera_are_dropped():
    cam = _pinhole(10.0, 16, 16)
    front = [[0.2, 0.2, 1.0], [1.0, 0.2, 1.0], [0.2, 1.0, 1.0]]
    behind = [[0.2, 0.2, -1.0], [1.0, 0.2, -1.0], [0.2, 1.0, -1.0]]
    straddling = [[0.5, 0.5, 1.0], [0.6, 0.5, -0.5], [0.5, 0.6, 1.0]]
    faces = np.array([[0, 1, 2]])
    v_front = torch.tensor(front, dtype=torch.float64, requires_grad=True)
    only_front = soft_silhouette(v_front, faces, cam, None, 1.0)
    assert float(soft_silhouette(torch.tensor(behind, dtype=torch.float64), faces, cam, None, 1.0).abs().max()) == 0.0
    v_all = torch.tensor(front + behind + straddling, dtype=torch.float64, requires_grad=True)
    both = soft_silhouette(v_all, np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]]), cam, None, 1.0)
    np.testing.assert_allclose(both.detach().numpy(), only_front.detach().numpy(), atol=VALUE_ATOL)
    both.sum().backward()
    assert torch.isfinite(v_all.grad).all() and float(v_all.grad[3:].abs().max()) == 0.0


def test_contour_edges_of_a_quad_and_a_fold():
    faces = np.array([[0, 1, 2], [2, 1, 3]])           # the quad's diagonal is edge (1, 2)
    nb, opposite = edge_neighbours(faces)
    np.testing.assert_array_equal(nb, [[-1, 1, -1], [0, -1, -1]])
    assert opposite[0, 1] and opposite[1, 0]
    flat = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [4.0, 4.0]], dtype=torch.float64)
    np.testing.assert_array_equal(contour_edges(flat[faces], faces).numpy(), [[1, 0, 1], [0, 1, 1]])
    folded = flat.clone()
    folded[3] = torch.tensor([1.0, 1.0])               # vertex 3 folded back across the diagonal
    np.testing.assert_array_equal(contour_edges(folded[faces], faces).numpy(), [[1, 1, 1], [1, 1, 1]])


_SEAM_PX = 0.25 / np.sqrt(2)  # how far pixel (9, 9)'s centre lies from the diagonal below


@pytest.mark.parametrize("aggregation,edges,want", [
    ("union", "all", 1 - _sigmoid(_SEAM_PX) * _sigmoid(-_SEAM_PX)), ("max", "all", _sigmoid(_SEAM_PX)),
    ("union", "contour", 1 - (1 - _sigmoid(9.25)) * (1 - _sigmoid(-_SEAM_PX))), ("max", "contour", _sigmoid(9.25))])
def test_a_shared_edge_inside_a_layer(aggregation, edges, want):
    # a 20 px square split along its diagonal x - y = 0.25; pixel (9, 9) has its centre 0.18 px from
    # the diagonal, 9.25 px from the outline: plain SoftRas ("all") leaves a seam on the diagonal,
    # "contour" edges do not
    uv = torch.tensor([[0.25, 0.0], [20.25, 0.0], [0.25, 20.0], [20.25, 20.0]], dtype=torch.float64)
    faces = np.array([[0, 1, 3], [0, 3, 2]])
    s = soft_silhouette_uv(uv, faces, (20, 21), 1.0, aggregation=aggregation, edges=edges)
    assert float(s[9, 9]) == pytest.approx(want, abs=1e-9)


@pytest.mark.parametrize("aggregation,edges", MODES)
@pytest.mark.parametrize("fold", [False, True])
def test_fast_op_matches_the_naive_reference(rng, aggregation, edges, fold):
    v, f = _grid(5, 12.0, fold)
    uv = torch.as_tensor(v[:, :2] * 10.0 + rng.normal(scale=0.3, size=(len(v), 2)), dtype=torch.float64)
    uv.requires_grad_(True)
    weights = torch.as_tensor(rng.uniform(-1, 1, size=(16, 16)))
    fast = soft_silhouette_uv(uv, f, (16, 16), 0.7, aggregation=aggregation, edges=edges, cutoff_sigmas=1e3)
    naive = soft_silhouette_uv_naive(uv, f, (16, 16), 0.7, aggregation=aggregation, edges=edges)
    np.testing.assert_allclose(fast.detach().numpy(), naive.detach().numpy(), atol=VALUE_ATOL)
    g_fast, = torch.autograd.grad((fast * weights).sum(), uv)
    g_naive, = torch.autograd.grad((naive * weights).sum(), uv)
    np.testing.assert_allclose(g_fast.numpy(), g_naive.numpy(), atol=GRAD_ATOL)
    # the default cutoff only drops terms below sigmoid(-6) per face
    cut = soft_silhouette_uv(uv, f, (16, 16), 0.7, aggregation=aggregation, edges=edges)
    assert float((cut - naive).detach().abs().max()) < 0.02


@pytest.mark.parametrize("aggregation,edges", MODES)
def test_gradcheck_world_vertices(aggregation, edges):
    cam = PerspectiveCamera.look_at(np.array([0.3, -2.0, 0.4]), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                    30.0, 12, 10)
    v = torch.tensor([[-0.3, 0.05, -0.2], [0.25, -0.1, -0.25], [0.05, 0.1, 0.3], [0.3, 0.2, 0.15], [-0.2, -0.15, 0.2]],
                     dtype=torch.float64, requires_grad=True)
    faces = np.array([[0, 1, 2], [1, 3, 2], [0, 2, 4]])
    assert torch.autograd.gradcheck(
        lambda x: soft_silhouette(x, faces, cam, None, 0.8, aggregation=aggregation, edges=edges), (v,))


# --------------------------------------------------------------------------------------------
# The silhouette fit on a synthetic PCA garment
# --------------------------------------------------------------------------------------------

def _skirt(nt=48, nz=16, length_m=0.5):
    """A flared open tube around Z (waist at z = 0) and three deformation fields of it, (3, V, 3):
    flare, length, a sideways lean of the hem."""
    th = np.linspace(0, 2 * np.pi, nt, endpoint=False)
    h = np.linspace(0, 1, nz)
    t, hh = np.meshgrid(th, h)
    r = 0.16 + 0.12 * hh
    v = np.stack([r * np.cos(t), r * np.sin(t), -length_m * hh], -1).reshape(-1, 3)
    j, i = np.meshgrid(np.arange(nz - 1), np.arange(nt), indexing="ij")
    a, b = (j * nt + i).ravel(), (j * nt + (i + 1) % nt).ravel()
    f = np.concatenate([np.stack([a, a + nt, b], 1), np.stack([b, a + nt, b + nt], 1)])
    hh, zero = hh.ravel(), np.zeros(hh.size)
    radial = np.stack([np.cos(t).ravel(), np.sin(t).ravel(), zero], 1)
    fields = np.stack([0.06 * hh[:, None] * radial, np.stack([zero, zero, -0.08 * hh], 1),
                       np.stack([0.05 * hh ** 2, zero, zero], 1)])
    return v, f, fields


@pytest.fixture(scope="module")
def garment():
    """PCA of 10 skirts (known fields, random amounts), posed by one rigid transform (a single
    bone with weight 1), seen from the front."""
    from garverse.garment.pca import fit_pca

    rest, faces, fields = _skirt()
    amounts = np.random.default_rng(0).normal(size=(10, 3))
    pca = fit_pca("skirt", rest + np.einsum("nk,kvi->nvi", amounts, fields), 3)
    stds = pca.singular_values / np.sqrt(10 - 1)
    ang = np.deg2rad(8.0)
    bone = np.eye(4)
    bone[:3, :3] = [[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]]
    bone[:3, 3] = [0.0, 0.0, 0.9]
    transforms = np.repeat(bone[None], len(rest), axis=0)
    shape_disp = np.zeros_like(rest)
    cam = PerspectiveCamera.look_at(np.array([0.0, -2.2, 0.65]), np.array([0.0, 0.0, 0.65]),
                                    np.array([0.0, 0.0, 1.0]), 30.0, 240, 320)
    alpha_true = pca.encode(rest + np.tensordot([1.2, -0.8, 1.0], fields, axes=1))
    posed_mean, posed_comps = posed_pca_basis(pca.mean, pca.components, shape_disp, transforms)
    return dict(mean=pca.mean, components=pca.components.reshape(3, -1, 3), stds=stds, shape_disp=shape_disp,
                transforms=transforms, faces=faces, camera=cam, alpha_true=alpha_true,
                posed=lambda alpha, t=np.zeros(3): posed_mean + np.tensordot(alpha, posed_comps, axes=1) + t)


def _fit(g, alpha0, visible, amodal, config=SilhouetteFitConfig()):
    return fit_silhouette(g["mean"], g["components"], alpha0, g["stds"], g["shape_disp"], g["transforms"],
                          g["faces"], g["camera"], visible, amodal, config)


def test_posed_basis_is_lbs_of_the_pca_garment(rng):
    from garverse.body.anny_body import blend_transforms
    from garverse.garment.compose import compose_fine

    rest, faces, fields = _skirt(12, 5)
    mean, comps = rest, rng.normal(scale=0.01, size=(2, len(rest), 3))
    weights = rng.dirichlet(np.ones(3), size=len(rest))
    bones = np.repeat(np.eye(4)[None], 3, axis=0)
    for j in range(3):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        bones[j, :3, :3], bones[j, :3, 3] = q * np.sign(np.linalg.det(q)), rng.normal(size=3)
    shape_disp = rng.normal(scale=0.01, size=rest.shape)
    blended = blend_transforms(torch.as_tensor(weights), torch.as_tensor(bones)[None])[0].numpy()
    p0, pk = posed_pca_basis(mean, comps.reshape(2, -1), shape_disp, blended)
    alpha = np.array([0.7, -1.3])
    want = compose_fine(mean + np.tensordot(alpha, comps, axes=1), shape_disp, np.zeros_like(rest), weights, bones)
    np.testing.assert_allclose(p0 + np.tensordot(alpha, pk, axes=1), want, atol=1e-12)


def test_fit_targets_average_blocks_and_ignore_padding():
    cam = _pinhole(10.0, 5, 3)                          # 5 x 3 image, long side 5 -> factor 3, padded to 6 x 3
    visible = np.zeros((3, 5), bool)
    visible[:, :2] = True
    amodal = visible.copy()
    amodal[0, 2] = True
    tg = _fit_targets(cam, visible, amodal, max_side_px=2)
    assert tg.size == (1, 2) and (tg.camera.width, tg.camera.height) == (6, 3)
    np.testing.assert_allclose(tg.visible.numpy(), [[6 / 9, 0.0]])
    np.testing.assert_allclose(tg.outside.numpy(), [[2 / 9, 6 / 9]])   # padding column: neither
    # one pixel of the fit raster is exactly one block of the camera's: its centre maps to the block's
    v = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 1.0], [0.0, 0.6, 1.0]], dtype=torch.float64)
    assert hard_silhouette(v, np.array([[0, 1, 2]]), tg.camera, tg.size).tolist() == [[True, False]]


def test_fit_targets_follow_the_layer_order():
    cam = _pinhole(10.0, 4, 1)                          # 4 x 1 image, factor 1
    visible = np.array([[True, False, False, False]])
    amodal = visible.copy()
    covered = np.array([[False, True, True, False]])    # a coat seen over pixels 1 and 2
    tg = _fit_targets(cam, visible, amodal, max_side_px=4, mask_covered=covered)
    np.testing.assert_allclose(tg.outside.numpy(), [[0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(tg.visible.numpy(), [[1.0, 0.0, 0.0, 0.0]])
    no_cover = _fit_targets(cam, visible, amodal, max_side_px=4)
    np.testing.assert_allclose(no_cover.outside.numpy(), [[0.0, 1.0, 1.0, 1.0]])
    # a garment worn under it is seen at pixel 2, inside its amodal mask: outside it after all
    wide = np.ones((1, 4), bool)
    under = np.array([[True, False, True, False]])                   # pixel 0 is its own: stays visible
    tg = _fit_targets(cam, visible, wide, max_side_px=4, mask_shown_under=under)
    np.testing.assert_allclose(tg.outside.numpy(), [[0.0, 0.0, 1.0, 0.0]])
    np.testing.assert_allclose(tg.visible.numpy(), [[1.0, 0.0, 0.0, 0.0]])


def test_fit_under_a_covering_garment_keeps_what_it_hides(garment):
    """A garment whose amodal mask lacks a part that an outer garment hides (a top's sleeves
    under a coat's): counted as outside, that part is shrunk away; hidden under the cover, the
    fit leaves the initial garment's coverage there (the visible part is what it matches)."""
    g = garment
    initial = g["posed"](g["alpha_true"], np.zeros(3))
    full = hard_silhouette(initial, g["faces"], g["camera"])
    rows = np.flatnonzero(full.any(axis=1))
    cut = rows[0] + (rows[-1] - rows[0]) // 2           # the lower half is under the cover
    visible = full.copy()
    visible[cut:] = False
    covered = np.zeros_like(full)
    covered[cut:] = True
    cfg = SilhouetteFitConfig(iterations=40)
    outside = fit_silhouette(g["mean"], g["components"], g["alpha_true"], g["stds"], g["shape_disp"],
                             g["transforms"], g["faces"], g["camera"], visible, visible, cfg)
    hidden = fit_silhouette(g["mean"], g["components"], g["alpha_true"], g["stds"], g["shape_disp"],
                            g["transforms"], g["faces"], g["camera"], visible, visible, cfg, mask_covered=covered)
    area = lambda v: int(hard_silhouette(v, g["faces"], g["camera"]).sum())  # noqa: E731
    lower = lambda v: int(hard_silhouette(v, g["faces"], g["camera"])[cut:].sum())  # noqa: E731
    assert lower(hidden.vertices_world) > 0.8 * lower(initial)
    assert lower(outside.vertices_world) < lower(hidden.vertices_world)
    assert area(hidden.vertices_world) > area(outside.vertices_world)
    off = fit_silhouette(g["mean"], g["components"], g["alpha_true"], g["stds"], g["shape_disp"], g["transforms"],
                         g["faces"], g["camera"], visible, visible, replace(cfg, covered_hidden=False),
                         mask_covered=covered)
    np.testing.assert_allclose(off.vertices_world, outside.vertices_world, atol=1e-9)


def test_soft_iou_loss_ignores_hidden_pixels():
    s = torch.tensor([[1.0, 1.0, 0.0, 0.5]])
    visible = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    outside = torch.tensor([[0.0, 0.0, 1.0, 1.0]])      # pixel 1 is hidden: covering it costs nothing
    assert float(soft_iou_loss(s, visible, outside)) == pytest.approx(1 - 1 / (1 + 0.5))


def test_fit_recovers_known_coefficients_and_translation(garment):
    g = garment
    t_true = np.array([0.025, 0.0, -0.02])
    mask = hard_silhouette(g["posed"](g["alpha_true"], t_true), g["faces"], g["camera"])
    alpha0 = np.zeros(3)
    r = _fit(g, alpha0, mask, mask)
    assert r.iou_visible_after > r.iou_visible_before and r.iou_visible_after > FIT_MIN_IOU
    assert r.iou_amodal_after == pytest.approx(r.iou_visible_after)
    assert np.linalg.norm(r.translation_m - t_true) < FIT_MAX_TRANSLATION_ERROR_M
    # the translation stays normal to the camera ray through the initial centroid (no depth drift)
    ray = g["posed"](alpha0).mean(axis=0) - g["camera"].center_world
    assert abs(r.translation_m @ ray) / np.linalg.norm(ray) < 1e-6
    err = lambda a: np.linalg.norm((a - g["alpha_true"]) / g["stds"])  # noqa: E731
    assert err(r.coefficients) < 0.5 * err(alpha0)
    assert r.loss_history.shape == (r.num_iterations,) and r.loss_history[-1] < r.loss_history[0]
    # the returned mesh is the returned parameters' garment
    c = g["posed"](alpha0).mean(axis=0)
    np.testing.assert_allclose(r.vertices_world, c + r.scale * (g["posed"](r.coefficients) - c) + r.translation_m,
                               atol=1e-12)


def test_fit_keeps_what_an_occluder_hides(garment):
    """An arm across the skirt's left side: its pixels are amodal but not visible. The fit must not
    pull the garment out of them (it would if they counted as background: checked below)."""
    g = garment
    amodal = hard_silhouette(g["posed"](g["alpha_true"]), g["faces"], g["camera"])
    rows, cols = np.flatnonzero(amodal.any(1)), np.flatnonzero(amodal.any(0))
    arm = np.zeros_like(amodal)
    arm[rows.min() + 20: rows.max() - 10, : cols.min() + (cols.max() - cols.min()) // 3] = True
    hidden = amodal & arm
    visible = amodal & ~arm
    assert hidden.sum() > 0.15 * amodal.sum()
    alpha0 = g["alpha_true"] + 0.5 * g["stds"] * np.array([1.0, -1.0, 1.0])
    r = _fit(g, alpha0, visible, amodal)
    fitted = hard_silhouette(r.vertices_world, g["faces"], g["camera"])
    err = lambda a: np.linalg.norm((a - g["alpha_true"]) / g["stds"])  # noqa: E731
    assert r.iou_amodal_after > max(FIT_MIN_IOU, r.iou_amodal_before)
    assert (fitted & hidden).sum() > HIDDEN_MIN_COVERED * hidden.sum()
    assert np.abs(r.translation_m).max() < STAY_MAX_TRANSLATION_M and err(r.coefficients) < err(alpha0)
    # the same fit told the hidden pixels are background pulls the garment out of them
    wrong = _fit(g, alpha0, visible, visible)
    assert (hard_silhouette(wrong.vertices_world, g["faces"], g["camera"]) & hidden).sum() < 0.85 * hidden.sum()


def test_fit_stays_put_on_its_own_masks(garment):
    g = garment
    alpha0 = g["alpha_true"]
    mask = hard_silhouette(g["posed"](alpha0), g["faces"], g["camera"])
    r = _fit(g, alpha0, mask, mask)
    assert r.iou_visible_before == 1.0 and r.iou_visible_after > STAY_MIN_IOU
    assert np.abs(r.translation_m).max() < STAY_MAX_TRANSLATION_M
    assert abs(np.log(r.scale)) < STAY_MAX_LOG_SCALE
    assert np.abs((r.coefficients - alpha0) / g["stds"]).max() < STAY_MAX_COEFFICIENT_CHANGE_STD


def test_fit_with_placement_fixed_and_no_iterations(garment):
    g = garment
    mask = hard_silhouette(g["posed"](g["alpha_true"]), g["faces"], g["camera"])
    fixed = replace(SilhouetteFitConfig(), iterations=5, free_translation=False, free_scale=False)
    r = _fit(g, np.zeros(3), mask, mask, fixed)
    assert np.all(r.translation_m == 0.0) and r.scale == 1.0 and r.num_iterations == 5
    r0 = _fit(g, np.zeros(3), mask, mask, replace(fixed, iterations=0))
    np.testing.assert_allclose(r0.vertices_world, g["posed"](np.zeros(3)), atol=1e-12)
    assert r0.iou_visible_after == r0.iou_visible_before


def test_fit_rejects_bad_inputs(garment):
    g = garment
    mask = np.zeros((g["camera"].height, g["camera"].width), bool)
    with pytest.raises(ValueError, match="empty"):
        _fit(g, np.zeros(3), mask, mask)
    with pytest.raises(ValueError, match="masks must be"):
        _fit(g, np.zeros(3), mask[1:], mask[1:])
    with pytest.raises(ValueError):
        SilhouetteFitConfig(learning_rate=0.0)
    with pytest.raises(ValueError):
        SigmaSchedule(start_px=0.0)
    assert SigmaSchedule(2.0, 0.5).at(0, 3) == 2.0 and SigmaSchedule(2.0, 0.5).at(2, 3) == pytest.approx(0.5)


def _shrunk_masks_and_body(g, shrink: float, radius: float):
    """The skirt's mask shrunk to ``shrink`` about its centroid, and a body: a closed cylinder of
    ``radius`` about the z axis from z = 0.35 to 0.95 m (the skirt's waist is at ~0.16 m)."""
    trimesh = pytest.importorskip("trimesh")
    posed = g["posed"](g["alpha_true"])
    c = posed.mean(axis=0)
    mask = hard_silhouette(c + shrink * (posed - c), g["faces"], g["camera"])
    body = trimesh.creation.cylinder(radius=radius, segment=(np.array([0, 0, 0.35]), np.array([0, 0, 0.95])),
                                     sections=64)
    return mask, np.asarray(body.vertices), np.asarray(body.faces)


def test_fit_with_the_body_keeps_the_garment_out_of_it(garment):
    """Masks of the skirt shrunk to 80 %: fitted alone it shrinks into a body (a cylinder just
    inside its waist); with the body's term E_body it stays (nearly all) outside."""
    g = garment
    posed = g["posed"](g["alpha_true"])
    mask, bv, bf = _shrunk_masks_and_body(g, 0.8, 0.155)

    def inside(vertices):
        r = np.linalg.norm(vertices[:, :2], axis=1)
        return float(((r < 0.155) & (vertices[:, 2] > 0.35) & (vertices[:, 2] < 0.95)).mean())

    alone = _fit(g, g["alpha_true"], mask, mask)
    worn = fit_silhouette(g["mean"], g["components"], g["alpha_true"], g["stds"], g["shape_disp"], g["transforms"],
                          g["faces"], g["camera"], mask, mask, SilhouetteFitConfig(), bv, bf)
    assert inside(posed) == 0.0
    assert inside(alone.vertices_world) > 0.02         # without the body its waist sinks in (4 %)
    assert inside(worn.vertices_world) < 0.005
    assert worn.iou_visible_after > 0.8                # measured 0.85 (alone 0.95: the body costs IoU)


def test_deep_body_term_stops_the_deep_sinking(garment):
    """Masks of the skirt shrunk to 70 %, a body (cylinder) 2 cm wider than its waist: fitted
    without a body term the skirt sinks centimetres into it; E_deep alone (w_body 0) lifts what
    is deeper than D, and with D beyond the deepest point it changes nothing."""
    g = garment
    mask, bv, bf = _shrunk_masks_and_body(g, 0.7, 0.175)

    def depths(vertices):
        r = np.linalg.norm(vertices[:, :2], axis=1)
        within = (vertices[:, 2] > 0.36) & (vertices[:, 2] < 0.94)
        return np.where(within, np.maximum(0.175 - r, 0.0), 0.0)

    def fit(**kw):
        cfg = SilhouetteFitConfig(body_weight=0.0, **kw)
        return fit_silhouette(g["mean"], g["components"], g["alpha_true"], g["stds"], g["shape_disp"],
                              g["transforms"], g["faces"], g["camera"], mask, mask, cfg, bv, bf).vertices_world

    alone = fit(body_deep_weight=0.0)
    deep = fit(body_deep_weight=3.0, body_deep_m=0.01)
    assert depths(alone).max() > 0.025                  # measured 31 mm, a quarter deeper than 1 cm
    assert (depths(deep) > 0.012).mean() < 0.02         # measured none (max 9.5 mm)
    assert depths(deep).max() > 0.003                   # the shallow contact is E_body's, not E_deep's
    unreached = fit(body_deep_weight=3.0, body_deep_m=depths(alone).max() + 0.05)
    np.testing.assert_allclose(unreached, alone, atol=1e-6)


def test_free_form_stage_fits_what_the_pca_cannot(garment):
    """A hem squeezed along x only (an elliptic hem): outside the span of the PCA's flare, length and
    lean, so the PCA stage stops short; the free-form stage's smooth displacement gets closer."""
    from garverse.recon.silhouette_fit import FreeFormConfig

    g = garment
    target = g["posed"](g["alpha_true"])
    depth = np.clip((0.9 - target[:, 2]) / 0.5, 0.0, 1.0)  # 0 at the waist, 1 at the hem
    squeezed = target.copy()
    squeezed[:, 0] *= 1.0 - 0.45 * depth
    mask = hard_silhouette(squeezed, g["faces"], g["camera"])
    pca_only = _fit(g, g["alpha_true"], mask, mask)
    ff = FreeFormConfig()
    both = _fit(g, g["alpha_true"], mask, mask, replace(SilhouetteFitConfig(), free_form=ff))
    assert pca_only.free_form_rms_m == 0.0 and both.free_form_rms_m > 0.002
    assert both.iou_visible_after > pca_only.iou_visible_after + FREE_FORM_MIN_GAIN
    assert pca_only.num_iterations < both.num_iterations <= pca_only.num_iterations + ff.iterations
    assert both.loss_history.shape == (both.num_iterations,)
    np.testing.assert_allclose(both.coefficients, pca_only.coefficients, atol=1e-6)  # the PCA stage is the same
    # smooth: along every edge the displacement changes by well under the edge's length (a spike or
    # a fold would change it by more than the length); the squeeze itself needs up to ~0.45
    e = np.concatenate([g["faces"][:, [0, 1]], g["faces"][:, [1, 2]], g["faces"][:, [2, 0]]])
    d = both.vertices_world - pca_only.vertices_world
    x = pca_only.vertices_world
    strain = np.linalg.norm(d[e[:, 0]] - d[e[:, 1]], axis=1) / np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    assert strain.max() < 0.6 and np.linalg.norm(d, axis=1).max() > 0.01


def test_free_form_stage_stays_put_on_its_own_masks(garment):
    from garverse.recon.silhouette_fit import FreeFormConfig

    g = garment
    mask = hard_silhouette(g["posed"](g["alpha_true"]), g["faces"], g["camera"])
    r = _fit(g, g["alpha_true"], mask, mask, replace(SilhouetteFitConfig(), free_form=FreeFormConfig()))
    assert r.iou_visible_after > STAY_MIN_IOU and r.free_form_rms_m < 0.001
    # Adam's normalised steps random-walk along what the silhouette does not see (the reason for
    # L-BFGS): same fit, several times the drift
    adam = _fit(g, g["alpha_true"], mask, mask,
                replace(SilhouetteFitConfig(), free_form=FreeFormConfig(optimizer="adam")))
    assert adam.free_form_rms_m > 3 * r.free_form_rms_m
    with pytest.raises(ValueError):
        FreeFormConfig(num_modes=0)
    with pytest.raises(ValueError):
        FreeFormConfig(in_plane_cost=0.0)
    with pytest.raises(ValueError):
        FreeFormConfig(optimizer="sgd")


def test_free_form_stage_skips_a_mostly_hidden_garment(garment):
    """A garment seen through a strip (a top under a coat) gets the PCA stage only: the free-form
    stage needs ``min_visible_fraction`` of its amodal mask seen."""
    from garverse.recon.silhouette_fit import FreeFormConfig

    g = garment
    amodal = hard_silhouette(g["posed"](g["alpha_true"]), g["faces"], g["camera"])
    cols = np.flatnonzero(amodal.any(0))
    visible = amodal.copy()
    visible[:, cols.min() + (cols.max() - cols.min()) // 5:] = False  # a strip of a fifth of the width
    cfg = replace(SilhouetteFitConfig(), free_form=FreeFormConfig())
    r = _fit(g, g["alpha_true"], visible, amodal, cfg)
    assert r.visible_fraction == pytest.approx(visible.sum() / amodal.sum()) and r.visible_fraction < 0.3
    assert r.free_form_rms_m == 0.0 and r.num_iterations == cfg.iterations
    opened = _fit(g, g["alpha_true"], visible, amodal,
                  replace(cfg, free_form=FreeFormConfig(min_visible_fraction=0.0)))
    assert opened.free_form_rms_m > 0.0


def test_fit_free_form_alone_is_the_fits_free_form_stage(garment):
    """``fit_free_form`` on the PCA stage's result is the free-form stage of ``fit_silhouette``
    (oracle: the same energy from the same start), and it reports the hard IoUs it moved between."""
    from garverse.recon.silhouette_fit import FreeFormConfig, fit_free_form

    g = garment
    target = g["posed"](g["alpha_true"])
    depth = np.clip((0.9 - target[:, 2]) / 0.5, 0.0, 1.0)
    squeezed = target.copy()
    squeezed[:, 0] *= 1.0 - 0.45 * depth
    mask = hard_silhouette(squeezed, g["faces"], g["camera"])
    cfg = replace(SilhouetteFitConfig(), free_form=FreeFormConfig())
    pca_only = _fit(g, g["alpha_true"], mask, mask)
    both = _fit(g, g["alpha_true"], mask, mask, cfg)
    alone = fit_free_form(pca_only.vertices_world, g["faces"], g["camera"], mask, mask, cfg)
    assert alone.skipped is None
    # the image-plane axes are taken at the start's centroid, fit_silhouette's at the initial
    # garment's (a few mm apart): 0.02 mm measured
    np.testing.assert_allclose(alone.vertices_world, both.vertices_world, atol=1e-4)
    assert alone.iou_amodal_before == pytest.approx(pca_only.iou_amodal_after)
    assert alone.iou_amodal_after == pytest.approx(both.iou_amodal_after, abs=2e-3)
    assert alone.iou_amodal_after > alone.iou_amodal_before + FREE_FORM_MIN_GAIN
    assert alone.rms_m == pytest.approx(both.free_form_rms_m, abs=1e-6)


def test_fit_free_form_skips_what_it_cannot_fit(garment):
    from garverse.recon.silhouette_fit import FreeFormConfig, fit_free_form

    g = garment
    v = g["posed"](g["alpha_true"])
    amodal = hard_silhouette(v, g["faces"], g["camera"])
    cfg = replace(SilhouetteFitConfig(), free_form=FreeFormConfig())
    empty = fit_free_form(v, g["faces"], g["camera"], np.zeros_like(amodal), amodal, cfg)
    assert empty.skipped == "empty visible mask" and empty.rms_m == 0.0
    np.testing.assert_array_equal(empty.vertices_world, v)
    strip = amodal.copy()
    cols = np.flatnonzero(amodal.any(0))
    strip[:, cols.min() + (cols.max() - cols.min()) // 5:] = False
    gated = fit_free_form(v, g["faces"], g["camera"], strip, amodal, cfg)
    assert gated.skipped.startswith("visible fraction") and gated.iou_amodal_after == gated.iou_amodal_before
    with pytest.raises(ValueError, match="free_form"):
        fit_free_form(v, g["faces"], g["camera"], amodal, amodal, SilhouetteFitConfig())
    with pytest.raises(ValueError, match="masks must be"):
        fit_free_form(v, g["faces"], g["camera"], amodal[:-1], amodal[:-1], cfg)
