"""Silhouette fit (issue 8, beyond the paper): refine a posed coarse garment's PCA coefficients and a
small correction of its placement so that its projection matches the garment's masks in the photo.

The garment is the PCA model (paper Eq. 4) carried to the body as in ``garverse.garment.posing``,
with the shape displacement B~_s and the per-vertex blended transforms A = sum_j w~_j T_j held fixed
(both come from the initial garment), so the posed garment is affine in the coefficients:

    P(alpha) = A [mean + sum_k alpha_k U_k + B~_s; 1]  =  P_0 + sum_k alpha_k A_R U_k
    X(alpha, t, s) = c + s (P(alpha) - c) + t        (c: centroid of the initial posed garment, fixed)

with t in the plane normal to the camera ray through c (``translation_along_ray`` off, the default:
a silhouette does not tell depth, and a free depth shift sank garments into the body).

The energy, minimised by Adam over z = alpha / sigma_alpha, t / sigma_t and log(s) / sigma_s (each
parameter in units of its prior's std, so one learning rate suits all):

    E = w_sil E_sil + w_coef sum_k (alpha_k / sigma_k)^2 + w_place (|t|^2 / sigma_t^2 + log(s)^2 / sigma_s^2)
        + w_body E_body + w_deep E_deep

with sigma_k the PCA component's std (singular value / sqrt(N - 1)). E_sil is a soft IoU over the
pixels whose answer is known, with S the soft silhouette (``render.soft_silhouette``) at the fit
raster and per fit pixel v = fraction visible, o = fraction outside the amodal mask:

    E_sil = 1 - sum_p v_p S_p / (sum_p v_p + sum_p o_p S_p)

i.e. 1 - IoU of S with the visible set, where the union counts S only outside the amodal mask:
visible pixels should be covered, pixels outside the amodal mask should not be, and hidden pixels
(amodal but not visible: behind an arm or another garment) count neither way. docs/silhouette.md.
Where a garment worn over this one is (``mask_covered``: a coat over a top, seen or hidden), the
pixels are hidden as well, inside the amodal mask or not: the amodal completion of a top under a coat is
guessed from the body (its torso, without the sleeves the coat's sleeves hide), and counted as
outside those pixels crushed the top's sleeves into its torso (CCP val 0528, session 14).
Conversely, where a garment worn under this one is seen (``mask_shown_under``: the top between a
coat's open fronts) this one is not, whatever its amodal mask says: the coat's amodal completion
fills its front, and counted as hidden the top's strip let the coat close over it.

E_body (beyond the paper, when the posed body is given) keeps the garment on the body: the silhouette
does not see the body, and fitted without it the garment sank into the body where the mask is
narrower than the fitted body (27 % of a top's surface inside on a CCP photo, against 7.5 % before
the fit). Per garment vertex x_i, b_i is its nearest posed body vertex (re-found every iteration)
and n_i that vertex's outward normal; d_i = (x_i - b_i) . n_i is its height above the skin and

    E_body = mean_i relu(m - d_i)^2 / (1 cm)^2,      m = ``body_margin_m``.

A mean over the vertices weighs little a part that sinks deep: a top's sleeves (a fifth of its
vertices) sank 3-4 cm into the arms on CCP val 0528, deeper than the collision push-out lifts
(``geometry.collision.push_faces_out_of_body``, 3 cm), which then tore them. E_deep (weight
``body_deep_weight``; off by default) adds a penalty on depth beyond D = ``body_deep_m``, leaving
shallow contacts to E_body and the push-out:

    E_deep = (1/V) sum_{i inside} relu(-d_i - D)^2 / (1 cm)^2,

the sum over the vertices deeper than D by d_i that the body's winding number also puts inside
(the nearest vertex's normal can misjudge points far from the skin). It keeps tops' sleeves out
of the arms, but on CCP train photos it cost skirts, dresses and long coats 0.1-0.2 IoU where the
fitted body is wider than the person, gated or not (docs/silhouette.md), so it is off.

**Free-form stage** (``SilhouetteFitConfig.free_form``, beyond the paper; session 12). The PCA space
of our simulated styles has no slim jeans or leggings, no tucked-in shirt: the fit above stops where
the space ends (on CCP photos with perfect masks, trousers covered 16 % background of their union
with the labels, whatever the coefficient prior). A second stage moves the fitted garment by a
smooth displacement in the image plane,

    X' = X + s_D [(Phi C) B + (Phi h) * N],
                                   Phi (V, M): the M smoothest modes of the garment's edge graph
                                   (``geometry.topology.smooth_modes``, scaled to RMS 1),
                                   C (M, 2), B (2, 3): the image's x and y axes at the garment,
                                   h (M,), N (V, 3): the fitted garment's vertex normals

(so one unit of a coefficient moves the garment by s_D RMS). The in-plane part moves outlines (a hem
up, a flare in); the normal part inflates or deflates, so trousers made slimmer at the outline are
made slimmer in depth too, where the photo cannot see. Minimised:

    E' = w_sil E_sil + w_body E_body + w_deep E_deep + w_smooth sum_k (lambda_k / lambda_M) q_k + w_mag sum_k q_k,
         q_k = a |c_k|^2 + h_k^2        (a: ``in_plane_cost``)

with lambda_k the modes' eigenvalues: the smoothness term is the graph Dirichlet energy of the
displacement (sum over edges of |D_i - D_j|^2) in units of the stiffest mode's, the magnitude term
its mean square in units of s_D^2. Being smooth on the mesh's own graph, a mode moves both sides of
a trouser leg together without tying one leg to the other. Depth stays where the PCA stage put it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from garverse.core.camera import PerspectiveCamera
from garverse.geometry.iou import mask_iou
from garverse.render.soft_silhouette import CUTOFF_SIGMAS, Aggregation, EdgeMode, hard_silhouette, soft_silhouette

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SigmaSchedule:
    """Softness of the silhouette over the iterations, in fit-raster pixels: geometric from
    ``start_px`` at the first iteration to ``end_px`` at the last (wide first for a wide basin,
    sharp at the end for an exact outline)."""

    start_px: float = 1.0
    end_px: float = 0.2

    def __post_init__(self) -> None:
        if not (self.start_px > 0 and self.end_px > 0):
            raise ValueError("sigmas must be > 0")

    def at(self, iteration: int, num_iterations: int) -> float:
        """sigma at ``iteration`` (0-based) of ``num_iterations``."""
        if num_iterations <= 1:
            return float(self.end_px)
        return float(self.start_px * (self.end_px / self.start_px) ** (iteration / (num_iterations - 1)))


@dataclass(frozen=True)
class FreeFormConfig:
    """Settings of the silhouette fit's free-form stage (module docstring)."""

    iterations: int = 30
    """Evaluations of E' (L-BFGS) or steps (Adam) after the PCA stage."""
    num_modes: int = 48
    """M, the smooth modes of the displacement."""
    unit_m: float = 0.02
    """s_D [m]: one unit of a mode coefficient moves the garment by this much (RMS over vertices)."""
    learning_rate: float = 0.1
    """Adam only: the step at the first iteration, in units of s_D; decays geometrically to
    ``final_learning_rate``."""
    final_learning_rate: float = 0.01
    smoothness_weight: float = 0.05
    """w_smooth, on sum_k (lambda_k / lambda_M) |c_k|^2."""
    magnitude_weight: float = 0.01
    """w_mag, on sum_k |c_k|^2 (mean squared displacement / s_D^2)."""
    sigma_px: float = 0.3
    """Softness of the silhouette in this stage (fit-raster pixels; it starts from a fitted outline)."""
    normal_modes: bool = True
    """Also move along the vertex normals (the h part of the displacement)."""
    min_visible_fraction: float = 0.3
    """Skip the stage for a garment whose visible mask is under this fraction of its amodal mask: a
    top under a coat shows a strip, and fitted free-form to it a top shrank into the body (24 % of
    its area inside on CCP val photo 0182). Chosen on 24 CCP train photos (docs/silhouette.md): 0.3
    keeps the IoU of no gate and lowers the area inside the body a little; 0.5 lowers it more but
    skips trousers under long coats, whose fits the stage improves most."""
    optimizer: Literal["adam", "lbfgs"] = "lbfgs"
    """"lbfgs" (strong Wolfe line search, at most ``iterations`` evaluations of E') or "adam"
    (``learning_rate`` decaying to ``final_learning_rate``). L-BFGS, since the displacement has
    directions the silhouette does not see (a front moved in the image plane inside the outline):
    Adam's normalised steps random-walk along them (7.8 mm RMS on a skirt fitted to its own masks,
    ``tests/test_silhouette.py``), L-BFGS leaves them to the penalties (0.01 mm)."""
    in_plane_cost: float = 1.0
    """Factor on the in-plane coefficients' share of both penalties (q_k = a |c_k|^2 + h_k^2): above 1,
    widths change by deflating (all round) rather than by moving outlines in the image plane."""

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.num_modes < 1 or self.unit_m <= 0 or self.sigma_px <= 0:
            raise ValueError("need iterations >= 0, num_modes >= 1, unit_m > 0 and sigma_px > 0")
        if self.learning_rate <= 0 or self.final_learning_rate <= 0:
            raise ValueError("learning rates must be > 0")
        if not 0.0 <= self.min_visible_fraction <= 1.0:
            raise ValueError("min_visible_fraction must be in [0, 1]")
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        if self.smoothness_weight < 0 or self.magnitude_weight < 0 or self.in_plane_cost <= 0:
            raise ValueError("need weights >= 0 and in_plane_cost > 0")


@dataclass(frozen=True)
class SilhouetteFitConfig:
    """Settings of :func:`fit_silhouette`."""

    iterations: int = 100
    """Adam steps."""
    learning_rate: float = 0.1
    """Adam step size at the first iteration, in units of each parameter's prior std (coefficients:
    sigma_k; translation: ``translation_prior_m``; log scale: ``log_scale_prior``)."""
    final_learning_rate: float = 0.003
    """Adam step size at the last iteration; it decays geometrically in between (Adam's steps do
    not shrink near a minimum by themselves: a fixed step leaves the parameters wandering)."""
    sigma: SigmaSchedule = field(default_factory=SigmaSchedule)
    """Softness of the silhouette over the iterations (fit-raster pixels)."""
    silhouette_weight: float = 1.0
    """w_sil, on the soft-IoU term E_sil in [0, 1]."""
    coefficient_prior_weight: float = 1e-3
    """w_coef, on sum_k (alpha_k / sigma_k)^2 (a Gaussian prior at the PCA mean)."""
    placement_prior_weight: float = 1e-2
    """w_place, on |t|^2 / sigma_t^2 + log(s)^2 / sigma_s^2 (it settles what one view leaves open:
    a shift along the viewing ray against a scale)."""
    translation_prior_m: float = 0.05
    """sigma_t [m]: the translation correction's prior std (per axis)."""
    log_scale_prior: float = 0.05
    """sigma_s: the log scale correction's prior std."""
    free_translation: bool = True
    """Fit a translation (3,) in world metres."""
    translation_along_ray: bool = False
    """Let the translation move the garment along the camera ray through its centre too. Off: the
    translation stays in the plane normal to that ray. A silhouette hardly sees depth (a shift
    along the ray only rescales the outline a little, which the scale does as well), and fitted
    freely the shift drifted 2-3 cm away from the camera on real photos, sinking the garment's
    front into the body (the chest showing through a top); the body fit has placed the body in
    depth already, and the garment is worn on it."""
    free_scale: bool = True
    """Fit a uniform scale about the initial garment's centroid."""
    max_side_px: int = 192
    """The fit rasterises at the camera image downsampled by the least integer factor that brings
    its long side to at most this (masks averaged over the factor x factor blocks)."""
    aggregation: Aggregation = "max"
    """How the soft rasteriser combines faces: "max" (sigmoid of the signed distance to the union of
    the triangles: no bias) or "union" (SoftRas 1 - prod(1 - p_f): dilated where layers overlap,
    docs/silhouette.md)."""
    edges: EdgeMode = "contour"
    """Where a face's coverage falls off inside it: "contour" edges only, or "all" edges (SoftRas)."""
    cutoff_sigmas: float = CUTOFF_SIGMAS
    """How far past each face's box the soft rasteriser looks, in sigmas."""
    covered_hidden: bool = True
    """Count the pixels where garments worn over this one are, seen or hidden (``mask_covered`` of
    :func:`fit_silhouette`), as hidden; False: only the amodal mask decides (before session 14)."""
    shown_under_outside: bool = True
    """Count the pixels where garments worn under this one are seen (``mask_shown_under`` of
    :func:`fit_silhouette`) as outside it, even within its amodal mask; False: the amodal mask
    decides (before session 14)."""
    body_weight: float = 0.1
    """w_body, on E_body (module docstring; only when the fit is given the posed body): the mean
    over the garment's vertices of (depth below ``body_margin_m`` / 1 cm)^2."""
    body_margin_m: float = 0.003
    """Clearance [m] from the skin below which E_body starts (the collision push-out's margin)."""
    body_deep_weight: float = 0.0
    """w_deep, on E_deep (module docstring): the mean over the garment's vertices of (depth beyond
    ``body_deep_m`` / 1 cm)^2. It stops a garment sinking deeper than the collision push-out can
    lift cleanly, without pressing the shallow contacts E_body weighs (0: off)."""
    body_deep_m: float = 0.01
    """Depth [m] below the skin where E_deep starts."""
    free_form: FreeFormConfig | None = None
    """The free-form stage after the PCA stage (module docstring); None: PCA and placement only."""

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.learning_rate <= 0 or self.final_learning_rate <= 0 or self.max_side_px < 1:
            raise ValueError("need iterations >= 0, learning rates > 0, max_side_px >= 1")
        if self.translation_prior_m <= 0 or self.log_scale_prior <= 0:
            raise ValueError("prior stds must be > 0")
        if self.body_weight < 0 or self.body_margin_m < 0 or self.body_deep_weight < 0 or self.body_deep_m < 0:
            raise ValueError("need body_weight, body_margin_m, body_deep_weight and body_deep_m >= 0")


@dataclass(frozen=True)
class SilhouetteFitResult:
    """Attributes:
        coefficients: (K,) float64 fitted alpha (raw PCA coefficients, as ``GarmentPCA.encode``).
        translation_m: (3,) float64 fitted translation correction, world metres.
        scale: fitted uniform scale about the initial posed garment's centroid.
        vertices_world: (V, 3) float64 fitted posed garment, world metres.
        iou_visible_before, iou_visible_after: IoU of the garment's hard silhouette (rendered alone,
            camera resolution) with ``mask_visible``, before and after the fit.
        iou_amodal_before, iou_amodal_after: the same with ``mask_amodal``.
        loss_history: (num_iterations,) float64 E per iteration of the PCA stage (at that iteration's
            sigma), then E' per evaluation of the free-form stage (L-BFGS's line-search trials
            included).
        num_iterations: Adam steps of the PCA stage plus evaluations of the free-form stage.
        seconds: wall time of the fit.
        free_form_rms_m: RMS of the free-form stage's displacement (0 without that stage, or when
            it was skipped); ``vertices_world`` includes it, ``coefficients`` (the PCA stage's) do not.
        visible_fraction: visible pixels / amodal pixels of the masks (the free-form stage's gate).
    """

    coefficients: np.ndarray
    translation_m: np.ndarray
    scale: float
    vertices_world: np.ndarray
    iou_visible_before: float
    iou_visible_after: float
    iou_amodal_before: float
    iou_amodal_after: float
    loss_history: np.ndarray
    num_iterations: int
    seconds: float
    free_form_rms_m: float = 0.0
    visible_fraction: float = 1.0


def posed_pca_basis(mean_rest: np.ndarray, components_rest: np.ndarray, shape_displacement: np.ndarray,
                    blended_transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The posed garment as an affine function of the coefficients: P(alpha) = P_0 + sum_k alpha_k P_k.

    Args:
        mean_rest: (V, 3) PCA mean on the mean rest body, world metres.
        components_rest: (K, V, 3) or (K, V*3) orthonormal components U_k (``GarmentPCA.components``).
        shape_displacement: (V, 3) fixed B~_s, metres.
        blended_transforms: (V, 4, 4) fixed rest -> posed per-vertex transforms sum_j w~_j T_j
            (``garverse.body.anny_body.blend_transforms`` of the transferred weights).
    Returns:
        (P_0 (V, 3) float64 = LBS(mean + B~_s), P_k (K, V, 3) float64 = A_R U_k), world metres.
    """
    mean = np.asarray(mean_rest, dtype=np.float64)
    comps = np.asarray(components_rest, dtype=np.float64).reshape(-1, *mean.shape)
    a = np.asarray(blended_transforms, dtype=np.float64)
    if a.shape != (len(mean), 4, 4) or np.shape(shape_displacement) != mean.shape:
        raise ValueError("need mean (V, 3), shape displacement (V, 3) and transforms (V, 4, 4)")
    rot = a[:, :3, :3]
    posed_mean = np.einsum("vij,vj->vi", rot, mean + np.asarray(shape_displacement, np.float64)) + a[:, :3, 3]
    return posed_mean, np.einsum("vij,kvj->kvi", rot, comps)


@dataclass(frozen=True)
class _FitTargets:
    """The masks at the fit raster: camera (padded to whole blocks), size, v and o fractions."""

    camera: PerspectiveCamera
    size: tuple[int, int]
    visible: torch.Tensor
    outside: torch.Tensor


def _fit_targets(camera: PerspectiveCamera, mask_visible: np.ndarray, mask_amodal: np.ndarray,
                 max_side_px: int, mask_covered: np.ndarray | None = None,
                 mask_shown_under: np.ndarray | None = None) -> _FitTargets:
    """Block-average the masks by the least integer factor f bringing the long side to <= max_side_px.

    ``mask_covered`` (optional, same shape): pixels where a garment worn over this one is seen;
    they count as hidden (neither visible nor outside) even beyond the amodal mask.
    ``mask_shown_under`` (optional): pixels where a garment worn under this one is seen; they
    count as outside (not visible) even within the amodal mask.

    The image is padded to whole f x f blocks (the camera's image plane grows to match, so fit
    pixel (i, j) is exactly the block [f i, f (i + 1)) x [f j, f (j + 1))); padding counts as
    neither visible nor outside, like hidden pixels.
    """
    h, w = camera.height, camera.width
    f = max(1, math.ceil(max(h, w) / max_side_px))
    hh, ww = math.ceil(h / f) * f, math.ceil(w / f) * f
    vis = np.zeros((hh, ww), np.float32)
    out = np.zeros((hh, ww), np.float32)
    vis[:h, :w] = mask_visible
    known_outside = ~(mask_amodal | mask_visible)
    if mask_covered is not None:
        known_outside &= ~np.asarray(mask_covered, dtype=bool)
    if mask_shown_under is not None:
        known_outside |= np.asarray(mask_shown_under, dtype=bool) & ~mask_visible
    out[:h, :w] = known_outside
    blocks = lambda m: m.reshape(hh // f, f, ww // f, f).mean(axis=(1, 3))  # noqa: E731
    return _FitTargets(replace(camera, width=ww, height=hh), (hh // f, ww // f),
                       torch.from_numpy(blocks(vis)), torch.from_numpy(blocks(out)))


def soft_iou_loss(silhouette: torch.Tensor, visible: torch.Tensor, outside: torch.Tensor) -> torch.Tensor:
    """E_sil = 1 - sum v S / (sum v + sum o S) (module docstring); all (H, W), v and o in [0, 1]."""
    inter = (visible * silhouette).sum()
    return 1.0 - inter / (visible.sum() + (outside * silhouette).sum()).clamp_min(1e-12)


def image_plane_axes(camera: PerspectiveCamera, point: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows: the image's x and y directions at world ``point``, normal to the
    camera ray through it."""
    ray = np.asarray(point, dtype=np.float64) - camera.center_world
    ray = ray / np.linalg.norm(ray)
    across = camera.world_to_camera[0, :3] - (camera.world_to_camera[0, :3] @ ray) * ray  # the image's x
    across = across / np.linalg.norm(across)
    return np.stack([across, np.cross(ray, across)])


def body_energy(config: SilhouetteFitConfig, body_vertices: np.ndarray | None, body_faces: np.ndarray | None):
    """x (V, 3) torch -> w_body E_body + w_deep E_deep (module docstring) against the posed body, or
    None without a body or with both weights 0."""
    if body_vertices is None or not (config.body_weight > 0 or config.body_deep_weight > 0):
        return None
    from scipy.spatial import cKDTree

    from garverse.geometry.collision import inside_mask
    from garverse.geometry.normals import vertex_normals

    dt = torch.float32
    bv = np.asarray(body_vertices, dtype=np.float64)
    body_f = np.asarray(body_faces, dtype=np.int64)
    body_tree, body_n = cKDTree(bv), vertex_normals(bv, body_f)
    bv_t, bn_t = torch.as_tensor(bv, dtype=dt), torch.as_tensor(body_n, dtype=dt)

    def body_term(x: torch.Tensor) -> torch.Tensor:
        near = torch.as_tensor(body_tree.query(x.detach().double().numpy())[1])
        height = ((x - bv_t[near]) * bn_t[near]).sum(-1)
        e = config.body_weight * (torch.relu(config.body_margin_m - height) / 0.01).pow(2).mean()
        if config.body_deep_weight > 0:
            # the nearest vertex's normal misjudges points far from the skin (a skirt beside a
            # hand): the candidates are checked against the body's winding number
            cand = torch.nonzero(height.detach() < -config.body_deep_m).ravel()
            if len(cand):
                cand = cand[torch.as_tensor(inside_mask(x.detach()[cand].double().numpy(), bv, body_f))]
                e = e + config.body_deep_weight * (
                    (-height[cand] - config.body_deep_m) / 0.01).pow(2).sum() / len(x)
        return e

    return body_term


@dataclass(frozen=True)
class FreeFormFit:
    """:func:`fit_free_form`'s result. Attributes:
        vertices_world: (V, 3) float64, the moved mesh (the input's where the stage was skipped).
        iou_amodal_before, iou_amodal_after: IoU of the hard silhouette (camera resolution) with the
            amodal mask (visible included).
        rms_m: RMS of the displacement (0 when skipped).
        skipped: why the stage did not run (the visible-fraction gate), else None.
        seconds: wall time.
    """

    vertices_world: np.ndarray
    iou_amodal_before: float
    iou_amodal_after: float
    rms_m: float
    skipped: str | None
    seconds: float


def fit_free_form(vertices: np.ndarray, faces: np.ndarray, camera: PerspectiveCamera, mask_visible: np.ndarray,
                  mask_amodal: np.ndarray, config: SilhouetteFitConfig, body_vertices: np.ndarray | None = None,
                  body_faces: np.ndarray | None = None, mask_covered: np.ndarray | None = None,
                  mask_shown_under: np.ndarray | None = None) -> FreeFormFit:
    """The free-form stage alone (module docstring; ``config.free_form``, at ``config.max_side_px``)
    on any posed mesh: the fine level's last step (``recon.fine``), which moves the registered fine
    garment's outline onto its masks as the coarse level did the coarse garment's. Masks and body as
    :func:`fit_silhouette`'s; the gate ``free_form.min_visible_fraction`` applies (an empty visible
    mask, or one under that fraction of the amodal, leaves the mesh as it is, ``skipped`` saying why)."""
    t0 = time.perf_counter()
    ff = config.free_form
    if ff is None:
        raise ValueError("fit_free_form needs config.free_form")
    v0 = np.asarray(vertices, dtype=np.float64)
    vis, amo = np.asarray(mask_visible, dtype=bool), np.asarray(mask_amodal, dtype=bool) | np.asarray(mask_visible, bool)
    if vis.shape != (camera.height, camera.width) or amo.shape != vis.shape:
        raise ValueError(f"masks must be {(camera.height, camera.width)}, got {vis.shape} and {amo.shape}")
    before = mask_iou(hard_silhouette(v0, faces, camera), amo)
    fraction = float(vis.sum() / max(amo.sum(), 1))
    if ff.iterations == 0 or not vis.any() or fraction < ff.min_visible_fraction:
        why = ("no iterations" if ff.iterations == 0 else "empty visible mask" if not vis.any()
               else f"visible fraction {fraction:.2f} < {ff.min_visible_fraction}")
        return FreeFormFit(v0, before, before, 0.0, why, time.perf_counter() - t0)
    targets = _fit_targets(camera, vis, amo, config.max_side_px, mask_covered if config.covered_hidden else None,
                           mask_shown_under if config.shown_under_outside else None)
    faces_t = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    moved, _ = _free_form_stage(v0, faces_t, targets, image_plane_axes(camera, v0.mean(axis=0)), config,
                                body_energy(config, body_vertices, body_faces))
    after = mask_iou(hard_silhouette(moved, faces, camera), amo)
    rms = float(np.sqrt(np.mean(np.sum((moved - v0) ** 2, axis=1))))
    return FreeFormFit(moved, before, after, rms, None, time.perf_counter() - t0)


def fit_silhouette(mean_rest: np.ndarray, components_rest: np.ndarray, coefficients_init: np.ndarray,
                   component_stds: np.ndarray, shape_displacement: np.ndarray, blended_transforms: np.ndarray,
                   faces: np.ndarray, camera: PerspectiveCamera, mask_visible: np.ndarray, mask_amodal: np.ndarray,
                   config: SilhouetteFitConfig = SilhouetteFitConfig(), body_vertices: np.ndarray | None = None,
                   body_faces: np.ndarray | None = None,
                   mask_covered: np.ndarray | None = None,
                   mask_shown_under: np.ndarray | None = None) -> SilhouetteFitResult:
    """Fit PCA coefficients, a translation and a scale of a posed garment to its masks (module docstring).

    Args:
        mean_rest, components_rest, shape_displacement, blended_transforms: the garment model and
            its fixed posing, as in :func:`posed_pca_basis` (rest frame of the mean body, metres).
        coefficients_init: (K,) initial alpha (raw coefficients).
        component_stds: (K,) > 0 per-component std sigma_k = singular_value_k / sqrt(N - 1) of the
            PCA's N training garments.
        faces: (F, 3) int garment faces.
        camera: the photo's camera (OpenCV pinhole, world metres).
        mask_visible: (camera.height, camera.width) bool, where the garment is seen.
        mask_amodal: same shape, bool: visible plus where it is hidden (behind arms, another
            garment); a visible pixel is taken as amodal too.
        config: settings.
        body_vertices, body_faces: the posed body (world metres, outward winding), for E_body;
            None: no body term.
        mask_covered: same shape, bool, or None: where garments worn over this one are, seen or
            hidden (a coat over a top). These pixels are hidden too: the garment may or may not reach
            under them, whatever its amodal mask says (module docstring).
        mask_shown_under: same shape, bool, or None: where garments worn under this one are seen
            (a top between a coat's open fronts). The garment does not cover these pixels,
            whatever its amodal mask says.
    Returns:
        The fitted garment and its before / after IoUs.
    Raises:
        ValueError: shapes disagree, a std is not positive, or the visible mask is empty.
    """
    t0 = time.perf_counter()
    posed_mean, posed_comps = posed_pca_basis(mean_rest, components_rest, shape_displacement, blended_transforms)
    stds = np.asarray(component_stds, dtype=np.float64)
    alpha0 = np.asarray(coefficients_init, dtype=np.float64)
    if alpha0.shape != (len(posed_comps),) or stds.shape != alpha0.shape or np.any(stds <= 0):
        raise ValueError("need (K,) initial coefficients and (K,) positive component stds")
    vis, amo = np.asarray(mask_visible, dtype=bool), np.asarray(mask_amodal, dtype=bool)
    if vis.shape != (camera.height, camera.width) or amo.shape != vis.shape:
        raise ValueError(f"masks must be {(camera.height, camera.width)}, got {vis.shape} and {amo.shape}")
    for name, m in (("mask_covered", mask_covered), ("mask_shown_under", mask_shown_under)):
        if m is not None and np.shape(m) != vis.shape:
            raise ValueError(f"{name} must be {vis.shape}, got {np.shape(m)}")
    if not vis.any():
        raise ValueError("the visible mask is empty: nothing to fit")
    targets = _fit_targets(camera, vis, amo, config.max_side_px, mask_covered if config.covered_hidden else None,
                           mask_shown_under if config.shown_under_outside else None)

    dt = torch.float32
    p0 = torch.as_tensor(posed_mean, dtype=dt)
    basis = torch.as_tensor(posed_comps.reshape(len(posed_comps), posed_mean.size) * stds[:, None], dtype=dt)  # per unit z
    initial = posed_mean + np.tensordot(alpha0, posed_comps, axes=1)
    centre_np = initial.mean(axis=0)
    centre = torch.as_tensor(centre_np, dtype=dt)
    z = torch.tensor(alpha0 / stds, dtype=dt, requires_grad=True)
    t_norm = torch.zeros(3 if config.translation_along_ray else 2, dtype=dt, requires_grad=config.free_translation)
    s_norm = torch.zeros((), dtype=dt, requires_grad=config.free_scale)
    faces_t = torch.as_tensor(np.asarray(faces), dtype=torch.long)

    # the translation's basis: world axes, or two axes normal to the camera ray through the centre
    t_basis_np = np.eye(3) if config.translation_along_ray else image_plane_axes(camera, centre_np)
    t_basis = torch.as_tensor(t_basis_np, dtype=dt)

    def place(z_, t_, s_):
        posed = p0 + (z_ @ basis).reshape(p0.shape)
        return centre + torch.exp(s_ * config.log_scale_prior) * (posed - centre) + (t_ @ t_basis) * config.translation_prior_m

    def hard_ious(vertices: np.ndarray) -> tuple[float, float]:
        m = hard_silhouette(vertices, faces, camera)
        return mask_iou(m, vis), mask_iou(m, amo | vis)

    iou_vis0, iou_amo0 = hard_ious(initial)
    body_term = body_energy(config, body_vertices, body_faces)
    params = [p for p in (z, t_norm, s_norm) if p.requires_grad]
    opt = torch.optim.Adam(params, lr=config.learning_rate)
    lr_decay = (config.final_learning_rate / config.learning_rate) ** (1.0 / max(config.iterations - 1, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, lr_decay)
    history = np.zeros(config.iterations)
    for it in range(config.iterations):
        sigma = config.sigma.at(it, config.iterations)
        opt.zero_grad()
        x = place(z, t_norm, s_norm)
        sil = soft_silhouette(x, faces_t, targets.camera, targets.size, sigma,
                              edges=config.edges, aggregation=config.aggregation, cutoff_sigmas=config.cutoff_sigmas)
        loss = (config.silhouette_weight * soft_iou_loss(sil, targets.visible, targets.outside)
                + config.coefficient_prior_weight * (z * z).sum()
                + config.placement_prior_weight * ((t_norm * t_norm).sum() + s_norm * s_norm))
        if body_term is not None:
            loss = loss + body_term(x)
        loss.backward()
        opt.step()
        sched.step()
        history[it] = float(loss.detach())

    # the fitted parameters, with the returned mesh evaluated in float64
    alpha = z.detach().double().numpy() * stds
    translation = (t_norm.detach().double().numpy() @ t_basis_np) * config.translation_prior_m
    scale = math.exp(float(s_norm.detach()) * config.log_scale_prior)
    vertices = centre_np + scale * (posed_mean + np.tensordot(alpha, posed_comps, axes=1) - centre_np) + translation
    iterations, rms = config.iterations, 0.0
    visible_fraction = float(vis.sum() / max((vis | amo).sum(), 1))
    if (config.free_form is not None and config.free_form.iterations > 0
            and visible_fraction >= config.free_form.min_visible_fraction):
        pca_vertices = vertices
        vertices, ff_history = _free_form_stage(pca_vertices, faces_t, targets, t_basis_np, config, body_term)
        history = np.concatenate([history, ff_history])
        iterations += len(ff_history)
        rms = float(np.sqrt(np.mean(np.sum((vertices - pca_vertices) ** 2, axis=1))))
    iou_vis1, iou_amo1 = hard_ious(vertices)
    seconds = time.perf_counter() - t0
    logger.info("silhouette fit: IoU visible %.3f -> %.3f, amodal %.3f -> %.3f, %d iterations, %.2f s",
                iou_vis0, iou_vis1, iou_amo0, iou_amo1, iterations, seconds)
    return SilhouetteFitResult(alpha, translation, scale, vertices, iou_vis0, iou_vis1, iou_amo0, iou_amo1,
                               history, iterations, seconds, rms, visible_fraction)


def _free_form_stage(vertices: np.ndarray, faces_t: torch.Tensor, targets: _FitTargets, plane: np.ndarray,
                     config: SilhouetteFitConfig, body_term) -> tuple[np.ndarray, np.ndarray]:
    """The free-form stage (module docstring) from the PCA stage's ``vertices`` (V, 3) float64;
    ``plane`` (2, 3) the image-plane axes. Returns the moved vertices (float64) and E' per step."""
    from garverse.geometry.topology import smooth_modes

    ff = config.free_form
    n = len(vertices)
    lam, phi = smooth_modes(faces_t.numpy(), n, ff.num_modes)
    dt = torch.float32
    # RMS 1 per mode, times the unit: (Phi C) B s_D is in metres
    phi_m = phi * math.sqrt(n) * ff.unit_m
    phi_t = torch.as_tensor(phi_m, dtype=dt)
    stiff = torch.as_tensor(lam / max(lam[-1], 1e-12), dtype=dt)
    plane_t = torch.as_tensor(plane, dtype=dt)
    x0 = torch.as_tensor(vertices, dtype=dt)
    c = torch.zeros((phi.shape[1], 3 if ff.normal_modes else 2), dtype=dt, requires_grad=True)
    normals = np.zeros_like(vertices)
    if ff.normal_modes:
        from garverse.geometry.normals import vertex_normals

        normals = vertex_normals(vertices, faces_t.numpy())
    normals_t = torch.as_tensor(normals, dtype=dt)

    def displacement(c_: torch.Tensor) -> torch.Tensor:
        modes = phi_t @ c_  # (V, 3): in-plane x, y and the normal offset
        d = modes[:, :2] @ plane_t
        return d + modes[:, 2:3] * normals_t if ff.normal_modes else d

    cost = torch.tensor([ff.in_plane_cost, ff.in_plane_cost, 1.0][:c.shape[1]], dtype=dt)
    history: list[float] = []

    def energy() -> torch.Tensor:
        x = x0 + displacement(c)
        sil = soft_silhouette(x, faces_t, targets.camera, targets.size, ff.sigma_px, edges=config.edges,
                              aggregation=config.aggregation, cutoff_sigmas=config.cutoff_sigmas)
        sq = (c * c * cost).sum(1)
        loss = (config.silhouette_weight * soft_iou_loss(sil, targets.visible, targets.outside)
                + ff.smoothness_weight * (stiff * sq).sum() + ff.magnitude_weight * sq.sum())
        if body_term is not None:
            loss = loss + body_term(x)
        history.append(float(loss.detach()))
        return loss

    if ff.optimizer == "lbfgs":
        opt = torch.optim.LBFGS([c], lr=1.0, max_iter=ff.iterations, max_eval=ff.iterations, history_size=10,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

        def closure():
            opt.zero_grad()
            loss = energy()
            loss.backward()
            return loss
        opt.step(closure)
    else:
        opt = torch.optim.Adam([c], lr=ff.learning_rate)
        decay = (ff.final_learning_rate / ff.learning_rate) ** (1.0 / max(ff.iterations - 1, 1))
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, decay)
        for _ in range(ff.iterations):
            opt.zero_grad()
            energy().backward()
            opt.step()
            sched.step()
    history = np.asarray(history)
    modes = phi_m @ c.detach().double().numpy()
    disp = modes[:, :2] @ plane + (modes[:, 2:3] * normals if ff.normal_modes else 0.0)
    return vertices + disp, history
