"""Stage: photo -> image-aligned coarse 3D garments (paper §4.1-4.2), ``garverse reconstruct``.

For the chosen person of a photo (``garverse body``'s fit and garment masks):

1. **Garments and categories**: from the garment masks' layout and geometry
   (``vision.categories.guess_categories``) or ``--category``.
2. **T-posed coarse garment** G on the mean body: the category's template (the default style of its
   garment program) until a trained coarse estimator is given (``coarse_model``), which predicts the
   PCA coefficients alpha of G(alpha) (Eq. 4).
3. **Posing** (Eqs. 7-10): M_P = LBS(G + B~_s(G, beta), W~ = w(G) W) with the fitted anny body's
   shape and pose, skinning weights transferred from the body (the dataset's code,
   ``garment.posing``); points inside the posed body are pushed out; an outfit is layered (the
   lower garment innermost, a top over it, a coat or dress outermost) without interpenetration.
4. **Silhouette fit** (beyond the paper, when ``garverse.recon.silhouette_fit`` is available and a
   PCA basis is known): the garment's coefficients and a small placement correction are refined so
   that its projection matches its visible / amodal masks.
5. **Fine level** (``level="fine"``, the default; ``recon.fine``, paper §4.3-4.4): predicted normals,
   the implicit fine surface about the posed coarse garment, predicted boundary curves, and the
   registration of the coarse garment onto that surface, in the same template topology. Without
   its models (or a registration function) every garment stays coarse, the reason recorded.

Output per person (``io.layout.RECONSTRUCTION_FILES``, written atomically as one directory):
``<category>.ply/.obj`` (template topology), ``<category>.glb`` (skinned to the body's skeleton),
``body.glb``, ``overlay.png``, ``<category>_silhouette.png`` (visible silhouette at the photo's
size, 0/255), ``views.png`` (front, side, back; coarse and fine side by side when the fine level
ran), ``report.json`` (categories and confidences, coefficients, body and camera, boundaries,
timings, silhouette IoU, the level reached); with the fine level also ``<category>_coarse.ply``.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from garverse.core.categories import category_spec, validate_category
from garverse.core.mesh import TriMesh
from garverse.core.parallel import map_forked
from garverse.recon.body_stage import (BodyStageConfig, BodyStageResult, camera_in_original_pixels, process_photo,
                                       resize_mask)
from garverse.recon.fine import FineConfig, Registrar
from garverse.recon.silhouette_fit import FreeFormConfig, SilhouetteFitConfig
from garverse.vision.categories import GarmentGuess, guess_categories
from garverse.vision.parsed_masks import LAYER_ORDER

logger = logging.getLogger(__name__)

#: The silhouette fit of ``garverse reconstruct``: fewer iterations on a coarser raster than the
#: fit's defaults (100 at <= 192 px, ~7 s a garment on one thread), to keep a photo within seconds.
RECONSTRUCT_FIT = SilhouetteFitConfig(iterations=40, max_side_px=128, free_form=FreeFormConfig())
#: Layering order: garments of a lower rank are put on first (worn under the others): trousers,
#: a skirt, a dress, a top, a coat (``vision.parsed_masks.LAYER_ORDER``).
LAYER_RANK = {c: i for i, c in enumerate(LAYER_ORDER)}
#: Colours (sRGB) of the garments in the overlay and the views, by category.
CATEGORY_COLOURS = {"top": (0.86, 0.24, 0.55), "coat": (0.95, 0.62, 0.15), "pant": (0.2, 0.6, 0.95),
                    "skirt": (0.2, 0.8, 0.8), "dress": (0.55, 0.85, 0.2)}
BODY_COLOUR = (0.8, 0.7, 0.6)


#: ``ReconstructConfig.coarse_model`` value meaning "the shipped coarse estimator".
SHIPPED = "shipped"


def resolve_coarse_model(coarse_model: str | None) -> str | None:
    """The checkpoint path a ``coarse_model`` setting names (None: no estimator)."""
    if coarse_model == SHIPPED:
        from garverse.models.coarse import shipped_coarse_estimator

        path = shipped_coarse_estimator()
        return None if path is None else str(path)
    return coarse_model


@dataclass(frozen=True)
class ReconstructConfig:
    """Settings of ``garverse reconstruct``."""

    body: BodyStageConfig = field(default_factory=BodyStageConfig)
    """The body stage (person choice, processing size, body fit)."""
    garment_model: Literal["pca", "template"] = "pca"
    """Without a coarse model: start from the category's mean garment of the shipped statistical
    model (``assets/pca``, Eq. 4 at alpha = 0; the silhouette fit then moves its coefficients), or
    from its template (the garment program's default style; the fit moves only its placement)."""
    coarse_model: str | None = SHIPPED
    """A ``garverse train coarse`` checkpoint (``coarse_estimator.safetensors``): the T-posed
    garment is then G(alpha) with alpha predicted from the photo. :data:`SHIPPED` (the default): the
    shipped estimator (``models.coarse.shipped_coarse_estimator``) when this install has one;
    None, or a category the estimator lacks: ``garment_model`` decides."""
    silhouette_fit: SilhouetteFitConfig | None = field(default_factory=lambda: RECONSTRUCT_FIT)
    """Refine each garment so its projection matches its masks (``recon.silhouette_fit``): its PCA
    coefficients when a coarse model gives a PCA basis, and a small translation and scale; None: off."""
    skin_smoothing_iterations: int = 10
    """Diffusion of the transferred skinning weights over the garment (as the dataset's)."""
    views_size: int = 320
    """Pixel size of each tile of views.png."""
    level: Literal["fine", "coarse"] = "fine"
    """``"fine"``: refine every coarse garment (``recon.fine``) when the fine models are available
    (else the coarse level, with the reason in report.json); ``"coarse"``: stop at the coarse level."""
    fine: FineConfig = field(default_factory=FineConfig)
    """The fine level's models and settings."""
    layering: Literal["body", "sheet", "vertex"] = "body"
    """How an outfit's garments are layered (``garment.posing.wear_in_order``): "body" (along the
    body's normals, the hidden parts moved under the garments over them, ``garment.layering``;
    session 21: a top's edges through its coat 8 % -> 2.7 % on CCP val photos at the same IoU,
    docs/reconstruction.md), "vertex" (the outer garment's vertices pushed off the closest inner
    face, each on its own; before session 21) or "sheet" (those pushes spread smoothly over its
    faces; tried in session 14: fewer flaps on three-layer outfits, but 0.003 lower own-category
    IoU and more area inside the body on CCP train photos, docs/silhouette.md)."""
    workers: int = 2
    """Processes working on a person's garments at once, at both levels (forked,
    ``core.parallel.map_forked``; capped by the CPUs; 1: one after the other in this process; the
    results are the same): each garment's coarse estimate, silhouette fit and fine level are
    independent of the others until they are layered, in order, here."""


@dataclass(frozen=True)
class ReconstructedGarment:
    """One garment on the fitted body.

    Attributes:
        guess: its category, region, confidence and evidence.
        vertices_tpose: (V, 3) float64 T-posed coarse garment G on the mean body, world metres.
        vertices_posed: (V, 3) float64 final posed garment (collisions resolved, layered), world.
        vertices_rest: (V, 3) float64 its rest-pose counterpart on the fitted body's shape
            (inverse LBS of ``vertices_posed``): the bind pose of the skinned .glb.
        faces: (F, 3) template faces.
        skin_weights: (V, J) transferred weights W~.
        coefficients: PCA coefficients of G, or None when G is the template (no coarse model).
        source: where G came from: "template", "pca_mean" (the shipped statistical model's mean,
            coefficients then fitted to the silhouette) or the coarse model's path.
        fit: the silhouette fit's summary (IoUs before / after, translation, scale, seconds), or
            None when it was off or could not run (then ``fit_skipped`` says why).
        level: "fine" when ``vertices_posed`` is the fine garment (``recon.fine``), else "coarse".
        vertices_coarse: (V, 3) the posed coarse garment the fine one started from (fine level only).
        fine: the fine level's record (``recon.fine.FineGarment.record``), or None.
        fine_skipped: why the fine level did not run for this garment (None when it ran or was not asked).
    """

    guess: GarmentGuess
    vertices_tpose: np.ndarray
    vertices_posed: np.ndarray
    vertices_rest: np.ndarray
    faces: np.ndarray
    skin_weights: np.ndarray
    coefficients: np.ndarray | None
    source: str
    fit: dict | None = None
    fit_skipped: str | None = None
    level: Literal["fine", "coarse"] = "coarse"
    vertices_coarse: np.ndarray | None = None
    fine: dict | None = None
    fine_skipped: str | None = None


@dataclass
class PersonReconstruction:
    """Everything reconstructed for one person of one photo (processed-image pixels unless said)."""

    body: BodyStageResult
    garments: list[ReconstructedGarment]
    body_vertices_rest: np.ndarray
    body_vertices_posed: np.ndarray
    rest_bone_frames: np.ndarray
    bone_transforms: np.ndarray
    timings_s: dict
    fine_skipped: str | None = None
    """Why no garment reached the fine level when it was asked for (models missing...), else None."""


def _guesses(res: BodyStageResult, categories: tuple[str, ...] | None) -> list[GarmentGuess]:
    if not categories and res.masks.garments:  # the garment parser's classifier
        return [GarmentGuess(g.category, category_spec(g.category).region, g.confidence, g.evidence, "parser")
                for g in res.masks.garments]
    if not categories:
        return guess_categories(res.masks, res.keypoints_uv_observed, res.visibility)
    out = []
    for c in categories:
        spec = category_spec(c)
        out.append(GarmentGuess(spec.name, spec.region, 1.0, {}, "user"))
    names = [g.category for g in out]
    if len(set(names)) != len(names):
        raise ValueError(f"--category {' '.join(categories)}: give each category at most once")
    return out


def reconstruct_person(res: BodyStageResult, config: ReconstructConfig = ReconstructConfig(),
                       categories: tuple[str, ...] | None = None) -> PersonReconstruction:
    """Coarse garments for the person of a body-stage result (steps 1-3 of the module docstring)."""
    import torch

    from garverse.body.anny_body import get_body, inverse_lbs
    from garverse.garment.bodyfit import body_context, mean_body_context
    from garverse.garment.pca import load_shipped_pca
    from garverse.garment.posing import pose_garment, resolve_collisions, wear_in_order
    from garverse.garment.skinning import transfer_skinning
    from garverse.garment.templates import get_template

    timings: dict[str, float] = {}
    t = time.perf_counter()
    body = get_body()
    with torch.no_grad():
        state = body.forward(res.fit.params)
        rest = body.rest_model(res.fit.params.phenotypes)
    bone_t = state.bone_transforms[0]
    body_posed = state.vertices_posed[0].double().numpy()
    ctx = body_context(res.fit.params.phenotypes[0].double().numpy())
    mean = mean_body_context()
    timings["body_model"] = time.perf_counter() - t

    guesses = sorted(_guesses(res, categories), key=lambda g: LAYER_RANK[g.category])
    model_path = resolve_coarse_model(config.coarse_model)
    estimator = load_estimator(model_path) if model_path else None

    def coarse_garment(g: GarmentGuess):
        """Steps 1-3 of one garment, up to its own collisions with the body (independent of the
        other garments; the layering over them follows)."""
        t = time.perf_counter()
        tmpl = get_template(g.category)
        faces = tmpl.mesh.faces
        coefficients, source, pca = None, "template", None
        shipped = load_shipped_pca(g.category) if config.garment_model == "pca" else None
        if estimator is not None and g.category in estimator.config.categories:
            coefficients, g_tpose = estimate_coarse(estimator, res, g)
            stds = estimator.model.pca[g.category].coefficient_scale.detach().double().numpy()
            source, pca = ("shipped" if config.coarse_model == SHIPPED else str(model_path)), \
                (estimator.pca_models[g.category], stds)
        elif shipped is not None:  # the category's mean garment G(0) (Eq. 4), coefficients fitted below
            pca, source = shipped, "pca_mean"
            coefficients, g_tpose = np.zeros(shipped[0].num_components), shipped[0].mean.astype(np.float64)
        else:
            g_tpose = tmpl.mesh.vertices.copy()
        tr = transfer_skinning(g_tpose, faces, mean.vertices_rest, mean.skin_weights, config.skin_smoothing_iterations)
        posed = pose_garment(g_tpose, faces, ctx, bone_t, None, config.skin_smoothing_iterations, tr)
        fit, skipped, fit_s = None, "off" if config.silhouette_fit is None else None, None
        if config.silhouette_fit is not None:
            t_fit = time.perf_counter()
            try:
                fitted = fit_garment_silhouette(g_tpose, coefficients, pca, tr, ctx, mean, bone_t, faces,
                                                res.fit.camera, *res.masks.for_category(g.category, g.region),
                                                config.silhouette_fit, body_posed, body.faces,
                                                *occlusion_masks(res.masks, guesses, g))
            except ValueError as exc:  # e.g. an empty visible mask: nothing to fit to
                skipped = str(exc)
            else:
                posed = fitted.vertices_world
                if coefficients is not None:
                    coefficients = fitted.coefficients
                    g_tpose = pca[0].decode(coefficients)
                fit = {"iou_visible": [round(fitted.iou_visible_before, 4), round(fitted.iou_visible_after, 4)],
                       "iou_amodal": [round(fitted.iou_amodal_before, 4), round(fitted.iou_amodal_after, 4)],
                       "translation_m": [round(float(x), 5) for x in fitted.translation_m],
                       "scale": round(float(fitted.scale), 5), "iterations": fitted.num_iterations,
                       "free_form_rms_m": round(float(fitted.free_form_rms_m), 5),
                       "visible_fraction": round(float(fitted.visible_fraction), 4),
                       "seconds": round(fitted.seconds, 3)}
            fit_s = time.perf_counter() - t_fit
        posed = resolve_collisions(posed, body_posed, body.faces, faces=faces)
        return g_tpose, posed, faces, tr, coefficients, source, fit, skipped, fit_s, time.perf_counter() - t

    ff = config.silhouette_fit.free_form if config.silhouette_fit is not None else None
    if ff is not None:  # the free-form fit's smooth modes (shipped), cached here for the forked workers
        from garverse.garment.templates import template_smooth_modes

        for g in guesses:
            template_smooth_modes(g.category, ff.num_modes)
    # each garment on its own core (``config.workers`` forked workers), then worn in order
    done = map_forked(coarse_garment, guesses, config.workers)
    t = time.perf_counter()
    worn = wear_in_order([d[1] for d in done], [d[2] for d in done], config.layering, (body_posed, body.faces))
    timings["layering"] = time.perf_counter() - t
    garments: list[ReconstructedGarment] = []
    for g, posed, (g_tpose, _, faces, tr, coefficients, source, fit, skipped, fit_s, seconds) in zip(guesses, worn,
                                                                                                      done):
        t = time.perf_counter()
        if fit_s is not None:
            timings[f"fit.{g.category}"] = fit_s
        w = torch.as_tensor(tr.skin_weights)
        rest_v = inverse_lbs(torch.as_tensor(posed)[None], w, bone_t.double()[None])[0].numpy()
        garments.append(ReconstructedGarment(g, g_tpose, posed, rest_v, faces, tr.skin_weights, coefficients, source,
                                             fit, skipped))
        timings[f"garment.{g.category}"] = seconds + time.perf_counter() - t
    return PersonReconstruction(res, garments, state.vertices_rest[0].double().numpy(), body_posed,
                                rest["rest_bone_poses"][0].double().numpy(), bone_t.double().numpy(), timings)


def occlusion_masks(masks, guesses: list[GarmentGuess], guess: GarmentGuess
                    ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The layer order's cue for ``guess``'s silhouette fit (``recon.silhouette_fit``): (covered,
    shown_under), each (H, W) bool or None when empty.

    covered: where the garments worn over it (a higher :data:`LAYER_RANK`: a coat over a top) are,
    seen or hidden (their amodal masks), less where ``guess`` itself is seen: hidden pixels for the
    fit (``mask_covered``). shown_under: where the garments worn under it are seen (the top between
    a coat's open fronts): outside it for the fit (``mask_shown_under``). ``masks``: the person's
    ``vision.masks.GarmentMasks``."""
    own = masks.for_category(guess.category, guess.region)[0]
    covered, under = np.zeros_like(own), np.zeros_like(own)
    for h in guesses:
        vis, amodal = masks.for_category(h.category, h.region)
        if LAYER_RANK[h.category] > LAYER_RANK[guess.category]:
            covered |= vis | amodal
        elif LAYER_RANK[h.category] < LAYER_RANK[guess.category]:
            under |= vis
    covered &= ~own
    under &= ~own
    return (covered if covered.any() else None), (under if under.any() else None)


def load_estimator(path: str | os.PathLike):
    """The coarse estimator of a checkpoint (``models.coarse.load_coarse_estimator``), cached per path."""
    return _load_estimator_cached(str(Path(path).resolve()))


@functools.lru_cache(maxsize=2)
def _load_estimator_cached(path: str):
    from garverse.models.coarse import load_coarse_estimator

    return load_coarse_estimator(path)


def estimate_coarse(estimator, res: BodyStageResult, guess: GarmentGuess) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (K,), G(alpha) (V, 3) float64 on the mean body) of one garment from the photo and its
    masks (paper §4.1: the CNN encoder maps the image to the category's PCA coefficients)."""
    import torch

    from garverse.core.categories import category_spec
    from garverse.models.coarse import coarse_input

    model, cfg, _ = estimator
    vis = getattr(res.masks, f"{guess.region}_visible")
    amodal = getattr(res.masks, f"{guess.region}_amodal")
    x = coarse_input(res.image.rgb, vis, amodal | vis, cfg.input_size, cfg.crop_margin)
    with torch.no_grad():
        alpha = model(x[None], torch.tensor([category_spec(guess.category).class_id]))
        verts = model.decode(alpha, guess.category)[0]
    k = model.pca[guess.category].components.shape[0]
    return alpha[0, :k].double().numpy(), verts.double().numpy()


def fit_garment_silhouette(g_tpose: np.ndarray, coefficients: np.ndarray | None, pca, skinning, ctx, mean,
                           bone_transforms, faces, camera, mask_visible: np.ndarray, mask_amodal: np.ndarray,
                           config: SilhouetteFitConfig, body_vertices: np.ndarray | None = None,
                           body_faces: np.ndarray | None = None, mask_covered: np.ndarray | None = None,
                           mask_shown_under: np.ndarray | None = None):
    """Step 4: the silhouette fit of one posed garment to its visible / amodal masks (``camera``'s
    pixels). With a PCA model (``pca`` = (GarmentPCA, (K,) per-component stds)) its coefficients are
    free, starting from ``coefficients``; without one (None), ``g_tpose`` is the whole model (no
    components) and only the placement (translation, scale) moves. ``mask_covered``,
    ``mask_shown_under``: the layer order's cue (:func:`occlusion_masks`)."""
    import torch

    from garverse.body.anny_body import blend_transforms
    from garverse.recon.silhouette_fit import fit_silhouette

    shape_disp = skinning.transfer_displacement(ctx.vertices_rest - mean.vertices_rest)
    blended = blend_transforms(torch.as_tensor(skinning.skin_weights),
                               bone_transforms.double()[None])[0].numpy()
    if pca is not None:
        pca, stds = pca
        mean_rest, comps, alpha0 = pca.mean, pca.components, coefficients
    else:
        stds = np.zeros(0)
        mean_rest, comps, alpha0 = g_tpose, np.zeros((0, *g_tpose.shape)), np.zeros(0)
    return fit_silhouette(mean_rest, comps, alpha0, stds, shape_disp, blended, faces, camera, mask_visible,
                          mask_amodal | mask_visible, config, body_vertices, body_faces, mask_covered,
                          mask_shown_under)


# ------------------------------------------------------------------------------------------ output
def render_labels(rec: PersonReconstruction, camera, alone: int | None = None) -> np.ndarray:
    """(H, W) int32 labels of the body (1) and garment k (k + 2) seen by ``camera``; with ``alone``,
    garment ``alone`` only (its amodal silhouette)."""
    from garverse.render.rasterizer import LabelledMesh, render_gbuffer

    if alone is not None:
        g = rec.garments[alone]
        meshes = [LabelledMesh(TriMesh(g.vertices_posed, g.faces), alone + 2)]
    else:
        from garverse.body.anny_body import get_body

        meshes = [LabelledMesh(TriMesh(rec.body_vertices_posed, get_body().faces), 1)]
        meshes += [LabelledMesh(TriMesh(g.vertices_posed, g.faces), k + 2) for k, g in enumerate(rec.garments)]
    return render_gbuffer(meshes, camera).labels


def silhouette_report(rec: PersonReconstruction) -> tuple[list[dict], np.ndarray]:
    """Per garment: IoU of its projected visible silhouette with its visible mask and of its amodal
    silhouette with its amodal mask (processed pixels); and the scene's label map."""
    from garverse.geometry.iou import mask_iou

    labels = render_labels(rec, rec.body.fit.camera)
    out = []
    for k, g in enumerate(rec.garments):
        vis = labels == k + 2
        amodal = render_labels(rec, rec.body.fit.camera, alone=k) > 0
        mask_vis, mask_amodal = rec.body.masks.for_category(g.guess.category, g.guess.region)
        out.append({"visible": float(mask_iou(vis, mask_vis)), "amodal": float(mask_iou(amodal, mask_amodal))})
    return out, labels


def overlay_image(rec: PersonReconstruction, labels: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8: the photo (processed size) with each garment's visible projection tinted and
    outlined, and a legend."""
    import cv2

    rgb = rec.body.image.rgb.astype(np.float64)
    img = 0.5 * rgb + 0.5 * rgb.mean(axis=2, keepdims=True)
    for k, g in enumerate(rec.garments):
        m = labels == k + 2
        colour = 255.0 * np.asarray(CATEGORY_COLOURS[g.guess.category])
        img[m] = 0.45 * img[m] + 0.55 * colour
    img = np.ascontiguousarray(img.astype(np.uint8))
    for k, g in enumerate(rec.garments):
        cs, _ = cv2.findContours((labels == k + 2).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        colour = tuple(int(255 * c) for c in CATEGORY_COLOURS[g.guess.category])
        cv2.drawContours(img, cs, -1, colour, 2, lineType=cv2.LINE_AA)
        line = f"{g.guess.category} ({g.guess.source}, {g.guess.confidence:.2f})"
        cv2.putText(img, line, (6, 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return img


def views_image(rec: PersonReconstruction, size: int) -> np.ndarray:
    """Garments on the body from the front, the subject's left side and the back; when a garment
    reached the fine level, each view shows the coarse garments and the fine ones side by side."""
    from garverse.body.anny_body import get_body
    from garverse.render.preview import contact_sheet, render_mesh_thumbnail

    body = [(TriMesh(rec.body_vertices_posed, get_body().faces), BODY_COLOUR)]
    fine = body + [(TriMesh(g.vertices_posed, g.faces), CATEGORY_COLOURS[g.guess.category]) for g in rec.garments]
    views = (("front", "front"), ("left", "side (left)"), ("back", "back"))
    if all(g.vertices_coarse is None for g in rec.garments):
        return contact_sheet([render_mesh_thumbnail(fine, view=v, size=size) for v, _ in views],
                             [label for _, label in views], cols=3)
    coarse = body + [(TriMesh(g.vertices_posed if g.vertices_coarse is None else g.vertices_coarse, g.faces),
                      CATEGORY_COLOURS[g.guess.category]) for g in rec.garments]
    tiles, labels = [], []
    for v, label in views:
        tiles += [render_mesh_thumbnail(coarse, view=v, size=size), render_mesh_thumbnail(fine, view=v, size=size)]
        labels += [f"{label}: coarse", f"{label}: fine"]
    return contact_sheet(tiles, labels, cols=6)


def write_person(rec: PersonReconstruction, out_dir: str | os.PathLike, config: ReconstructConfig,
                 photo: str | os.PathLike, started: float | None = None) -> dict:
    """Write one person's outputs into ``out_dir`` atomically; returns the report (its
    ``timings_s.total`` counts from ``started``, a ``time.perf_counter()`` value, when given)."""
    from garverse.body.anny_body import get_body
    from garverse.io.atomic import atomic_dir, write_json
    from garverse.io.config_dict import dataclass_to_dict
    from garverse.io.gltf import write_skinned_glb
    from garverse.io.layout import MANIFEST, RECONSTRUCTION_FILES as F
    from garverse.io.manifest import new_manifest, write_manifest
    from garverse.io.mesh_io import write_mesh
    from garverse.io.records import write_png
    from garverse.garment.templates import get_template
    from garverse.geometry.collision import surface_inside_fraction

    t = time.perf_counter()
    body = get_body()
    res = rec.body
    ious, labels = silhouette_report(rec)
    rec.timings_s["silhouettes"] = time.perf_counter() - t
    t = time.perf_counter()
    overlay = overlay_image(rec, labels)
    views = views_image(rec, config.views_size)
    rec.timings_s["pictures"] = time.perf_counter() - t
    img = res.image
    camera = camera_in_original_pixels(res.fit.camera, img.scale, img.original_size)
    report = {
        "image": str(Path(photo).resolve()), "original_size": list(img.original_size),
        "processed_size": list(img.size), "person": config.body.person, "num_people": res.num_people,
        "mask_layout": res.masks.layout, "unseen_garment_regions": list(res.masks.unseen),
        "body": {"params": res.fit.params.to_dict(), "unseen_keypoints": res.fit.unseen_keypoints},
        "camera_original_px": camera.to_dict(),
        "level": "fine" if any(g.level == "fine" for g in rec.garments) else "coarse",
        "fine_skipped": rec.fine_skipped,
        "garments": [],
        "timings_s": {**{k: round(v, 4) for k, v in res.timings_s.items()},
                      **{k: round(v, 4) for k, v in rec.timings_s.items()}},
    }
    with atomic_dir(out_dir) as tmp:
        write_skinned_glb(tmp / F.body_glb, rec.body_vertices_rest, body.faces, body.skin_weights.double().numpy(),
                          body.bone_labels, body.bone_parents, rec.rest_bone_frames, rec.bone_transforms,
                          "body", (*BODY_COLOUR, 1.0))
        for k, g in enumerate(rec.garments):
            c = g.guess.category
            mesh = TriMesh(g.vertices_posed, g.faces)
            write_mesh(tmp / F.garment(c, "ply"), mesh)
            write_mesh(tmp / F.garment(c, "obj"), mesh)
            kinds = ("ply", "obj", "glb", "silhouette")
            if g.vertices_coarse is not None:  # the fine level ran: keep the coarse garment it started from
                write_mesh(tmp / F.garment(c, "coarse_ply"), TriMesh(g.vertices_coarse, g.faces))
                kinds += ("coarse_ply",)
            write_skinned_glb(tmp / F.garment(c, "glb"), g.vertices_rest, g.faces, g.skin_weights, body.bone_labels,
                              body.bone_parents, rec.rest_bone_frames, rec.bone_transforms, c,
                              (*CATEGORY_COLOURS[g.guess.category], 1.0))
            vis = resize_mask(labels == k + 2, img.original_size)
            write_png(tmp / F.garment(c, "silhouette"), vis.astype(np.uint8) * 255)
            tmpl = get_template(c)
            report["garments"].append({
                "category": c, "region": g.guess.region, "confidence": round(g.guess.confidence, 4),
                "category_source": g.guess.source, "evidence": g.guess.evidence,
                "coarse_source": g.source,
                "coefficients": None if g.coefficients is None else [float(a) for a in g.coefficients],
                "silhouette_iou": {k2: round(v, 4) for k2, v in ious[k].items()},
                "silhouette_fit": g.fit, "silhouette_fit_skipped": g.fit_skipped,
                "inside_body": round(surface_inside_fraction(g.vertices_posed, g.faces, rec.body_vertices_posed,
                                                             body.faces), 5),
                "level": g.level, "fine": g.fine, "fine_skipped": g.fine_skipped,
                "files": {kind: F.garment(c, kind) for kind in kinds},
                "boundaries": {b.name: b.vertex_indices.tolist() for b in tmpl.boundaries},
            })
        write_png(tmp / F.overlay, overlay)
        write_png(tmp / F.views, views)
        if started is not None:
            report["timings_s"]["total"] = round(time.perf_counter() - started, 4)
        write_json(tmp / F.report, report)
        write_manifest(tmp / MANIFEST, new_manifest("reconstruct", dataclass_to_dict(config),
                                                    inputs={"image": str(Path(photo).resolve())}))
    return report


def reconstruct_photo(photo: str | os.PathLike, out_dir: str | os.PathLike,
                      config: ReconstructConfig = ReconstructConfig(), categories: tuple[str, ...] | None = None,
                      person_mask_path: str | None = None, garment_mask_path: str | None = None,
                      registrar: Registrar | None = None) -> dict:
    """Photo -> one person's garments (coarse, then fine when ``config.level`` asks and the fine
    models load) written to ``out_dir``; returns the report. ``registrar``: the fine level's
    registration, ``garverse.register.curve_targets.register_to_curves`` (a stage this one may not import; without
    it the fine level is skipped, with the reason). Raises ``ValueError`` / ``OSError`` subclasses
    on bad input, before anything is written."""
    for c in categories or ():
        validate_category(c)
    t0 = time.perf_counter()
    res = process_photo(photo, config.body, person_mask_path, garment_mask_path)
    rec = reconstruct_person(res, config, categories)
    if not rec.garments:
        raise ValueError(f"{photo}: no garment found in the garment masks (layout {res.masks.layout}); "
                         f"give --category or --mask")
    if config.level == "fine":
        from garverse.recon.fine import refine_person

        rec = refine_person(rec, config.fine, registrar, workers=config.workers, layering=config.layering)
    return write_person(rec, out_dir, config, photo, t0)


__all__ = ["PersonReconstruction", "ReconstructConfig", "ReconstructedGarment",
           "reconstruct_person", "reconstruct_photo", "write_person"]
