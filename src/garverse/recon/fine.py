"""The fine level of ``garverse reconstruct`` (paper §4.3-4.4, issue 9): one posed coarse garment
M_P (template topology) -> the fine garment, still in template topology.

Per garment (:func:`refine_garment`):

1. **Normals** (§4.3): the normal estimator (``models.normals``) on the coarse estimator's crop
   (``models.coarse.coarse_input``) predicts front / back camera-frame normal maps; they are put
   back into the photo's pixels (:func:`crop_maps_to_image`), so that each later network crops
   them through its own box, exactly as it crops a render view's maps in training.
2. **Implicit surface** (§4.3): ``models.implicit.implicit_view`` with M_P as the coarse prior, then
   the narrow-band marching cubes of ``recon.fine_surface.extract_surface`` (network queries
   counted): the closed, hole-capped fine surface M_I.
3. **Boundaries** (§4.4): the boundary predictor's cylinders searched about M_P's own boundary
   loops (the template's, ``garment.templates.get_template(category).boundaries``) give one curve
   per boundary (``models.boundary.predict_boundary_curves``); a boundary with fewer than
   ``FineConfig.min_curve_points`` curve points keeps M_P's loop itself as its target.
4. **Registration** (§4.4): M_P (template topology, so skinning weights, files and GLB code stay
   as for the coarse level) is registered onto M_I with the curves as boundary targets; the
   displacement from M_P is then low-pass filtered over the template's edges
   (``FineConfig.displacement_smoothing``), which keeps the correction and drops M_I's ripples.
5. **Silhouette** (beyond the paper, session 17): the coarse level's free-form silhouette stage
   (``recon.silhouette_fit.fit_free_form``: smooth modes of the template's edge graph, in the image
   plane and along the normals, with the body term) moves the registered garment's outline onto its
   masks (``FineConfig.silhouette``; the layer order's hidden / outside pixels as the coarse fit's).
   The implicit surface moves little beyond M_P where the drape flares (hems, wide sleeves), and the
   registration follows it; the masks see that flare's outline.

**Why the registration is passed in** (:class:`Registrar`): ``recon`` and ``register`` are both
stages, and no stage imports another (tests/test_layers.py). The caller that may import both, the
CLI (``garverse.cli.reconstruct``), hands ``garverse.register.curve_targets.register_to_curves`` to
:func:`load_fine_models`; without it the fine level is unavailable and reconstruct keeps the coarse
level, saying why.

Models come from ``FineConfig.*_model``: a checkpoint path, or :data:`SHIPPED`, the files under
``garverse/assets`` (:data:`SHIPPED_FINE_MODELS`). Any missing or unreadable
model makes the whole fine level unavailable (:class:`FineModelsUnavailable`, its message the
reason reconstruct records).
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping, Protocol, Sequence

import numpy as np

from garverse.core.camera import PerspectiveCamera
from garverse.core.garment import BoundaryLoop
from garverse.core.mesh import TriMesh
from garverse.core.parallel import map_forked
from garverse.models.boundary import BoundaryCurveConfig, LoadedBoundaryPredictor
from garverse.models.implicit import LoadedImplicitSurface
from garverse.models.normals import SHIPPED_ASSET as SHIPPED_NORMAL_ASSET
from garverse.models.normals import LoadedNormalEstimator, crop_maps_to_image, predict_normal_maps
from garverse.recon.silhouette_fit import FreeFormConfig, SilhouetteFitConfig, fit_free_form

log = logging.getLogger(__name__)

#: ``FineConfig.*_model`` value meaning "the shipped network" (:data:`SHIPPED_FINE_MODELS`).
SHIPPED = "shipped"
#: The three networks of the fine level: kind -> its shipped file under ``garverse/assets``.
SHIPPED_FINE_MODELS: dict[str, str] = {
    "normal": SHIPPED_NORMAL_ASSET,
    "implicit": "implicit/implicit_surface.safetensors",
    "boundary": "boundary/boundary_predictor.safetensors",
}
#: The fine level's silhouette stage (``FineConfig.silhouette``): the free-form stage alone, at the
#: camera's resolution up to 384 px (the coarse fit's 128 px raster is coarser than the fine
#: garment's outline), one unit of a mode moving the garment 1 cm RMS (the coarse fit's 2 cm: the
#: fine garment starts closer) and 4x the coarse fit's smoothness weight. Chosen on test items 0-2
#: of each category (``runs/exp/fine_sil2.py``, session 17: the smoothness kept the trousers' normal
#: consistency, 0.919 at 0.05 against 0.926), checked on items 3-5: Chamfer lower in all five
#: categories, normal consistency within 0.005 (docs/reconstruction.md).
FINE_SILHOUETTE_FIT = SilhouetteFitConfig(max_side_px=384, free_form=FreeFormConfig(unit_m=0.01, smoothness_weight=0.2))
#: Boundary targets: "predicted" (the boundary predictor's curve) or "coarse_loop" (fallback).
BoundarySource = Literal["predicted", "coarse_loop"]


class RegisteredMesh(Protocol):
    """What a :class:`Registrar` returns (``register.RegistrationResult`` is one)."""

    mesh: TriMesh
    seconds: Mapping[str, float]


class Registrar(Protocol):
    """Registration of a coarse garment onto a fine target: ``garverse.register.curve_targets.register_to_curves``.

    Args:
        coarse: the garment in template topology (world, metres).
        boundaries: its template boundary loops (with strips).
        target: the fine surface (closed, world, metres).
        curves: boundary name -> (K, 3) target curve points, one per boundary.
        category: the garment category (picks the registration schedule).
        preset: ``"full"``, ``"quick"`` or ``"refine"`` (``register.curve_targets.RegistrationPreset``).
    Returns:
        an object with ``mesh`` (the coarse garment's faces exactly) and ``seconds``.
    """

    def __call__(self, coarse: TriMesh, boundaries: Sequence[BoundaryLoop], target: TriMesh,
                 curves: Mapping[str, np.ndarray], category: str, preset: str) -> RegisteredMesh: ...


@dataclass(frozen=True)
class FineConfig:
    """Settings of the fine level (``ReconstructConfig.fine``)."""

    normal_model: str | None = SHIPPED
    """``garverse train normals`` checkpoint (``normal_estimator.safetensors``); :data:`SHIPPED`:
    ``assets/normals/normal_estimator.safetensors``; None: no model (the fine level is skipped)."""
    implicit_model: str | None = SHIPPED
    """``garverse train implicit`` checkpoint; :data:`SHIPPED`: ``assets/implicit/implicit_surface.safetensors``."""
    boundary_model: str | None = SHIPPED
    """``garverse train boundary`` checkpoint; :data:`SHIPPED`: ``assets/boundary/boundary_predictor.safetensors``."""
    band_m: float = 0.04
    """Half-width of the band around the posed coarse garment where the implicit network is
    queried (metres); beyond it the coarse garment's inside / outside is taken."""
    voxel_m: float = 0.008
    """Voxel side of the marching-cubes grid (metres): the fine surface's resolution and most of
    the time (queries grow as 1 / voxel²; docs/reconstruction.md, "Fine level")."""
    curves: BoundaryCurveConfig = field(default_factory=lambda: BoundaryCurveConfig(smooth_sigma_m=0.03,
                                                                                    fill_prior_weight=0.5))
    """Where the boundary curves are searched about the coarse loops (``models.boundary``), and how
    they are smoothed: offsets from the coarse loop smoothed over 3 cm of arc, gaps filled towards
    the coarse loop (prior weight 0.5). Chosen on test items 3-4 of each category
    (``bench_fine.py --skip 2 --limit 2 --curve-smooth-mm 15 30 --curve-fill 0.5``): against the
    raw curves, Chamfer lower in 5 of 5 categories (skirt 33.3 -> 30.7 mm), normal consistency
    higher in 4, mesh boundary IoU higher in 3 (docs/boundaries.md)."""
    min_curve_points: int = 3
    """A predicted boundary with fewer curve points is replaced by the coarse loop itself."""
    registration: Literal["full", "quick", "refine"] = "refine"
    """The registration schedule of the category: whole, shortened, or for a start already in place
    (``register.curve_targets.registration_preset``). ``"refine"`` by default: M_P starts on its own
    M_I, and on one test item per category it gave the full schedule's Chamfer (within 0.4 mm) in
    about half the time (9-12 s against 16-20 s a garment; docs/reconstruction.md)."""
    cloud_seed: int = 0
    """Seed of the coarse point cloud the boundary predictor's triplane reads."""
    displacement_smoothing: float = 2.0
    """λ of a low-pass filter on the registration's displacement from M_P, d = registered - M_P:
    the fine mesh is M_P + d̃ with (I + λ K) d̃ = d, K the template's edge-graph Laplacian
    (``geometry.topology.screened_smooth``, one sparse solve, tens of ms); 0: off. The registration
    follows the marching-cubes surface M_I into its voxel- and network-scale ripples; the filter
    keeps the correction's broad shape. Chosen on test items 3-4 of each category of the train
    synthesis (``runs/exp``, session 15): λ = 2 raised NC in all five (by 0.014-0.030) with Chamfer
    within ±0.9 mm; λ = 10 and 50 raised NC a little more but cost trousers 1.4 and 3.6 mm."""
    silhouette: SilhouetteFitConfig | None = field(default_factory=lambda: FINE_SILHOUETTE_FIT)
    """The last step (module docstring, step 5): ``recon.silhouette_fit.fit_free_form`` with these
    settings (its ``free_form`` must be set); None: off (the fine level as before session 17)."""

    def __post_init__(self) -> None:
        if not (self.band_m > 0 and self.voxel_m > 0):
            raise ValueError(f"band_m and voxel_m must be > 0 (got {self.band_m}, {self.voxel_m})")
        if not self.displacement_smoothing >= 0:
            raise ValueError(f"displacement_smoothing must be >= 0, got {self.displacement_smoothing}")
        if self.min_curve_points < 3:
            raise ValueError(f"min_curve_points must be >= 3 (a curve target), got {self.min_curve_points}")
        if self.silhouette is not None and self.silhouette.free_form is None:
            raise ValueError("FineConfig.silhouette needs a free_form stage (or None for no silhouette step)")


class FineModelsUnavailable(ValueError):
    """The fine level cannot run (a model missing or unreadable, no registration function); the
    message is the reason reconstruct records as ``fine_skipped``."""


@dataclass(frozen=True, eq=False)
class FineModels:
    """What the fine level runs with: the three loaded networks (``models.normals``,
    ``models.implicit``, ``models.boundary``'s ``Loaded*`` tuples: module, config, metadata), the
    registration function, and the checkpoint each network came from (kind -> resolved path)."""

    normal: LoadedNormalEstimator
    implicit: LoadedImplicitSurface
    boundary: LoadedBoundaryPredictor
    register: Registrar
    paths: dict[str, str]


def shipped_fine_model(kind: str) -> Path:
    """Where the shipped network of ``kind`` (:data:`SHIPPED_FINE_MODELS`) lives (it may be absent)."""
    from importlib import resources

    return Path(str(resources.files("garverse"))) / "assets" / SHIPPED_FINE_MODELS[kind]


def fine_model_paths(config: FineConfig) -> dict[str, Path | None]:
    """kind -> the checkpoint path ``config`` names (None: none given)."""
    given = {"normal": config.normal_model, "implicit": config.implicit_model, "boundary": config.boundary_model}
    return {k: (shipped_fine_model(k) if v == SHIPPED else None if v is None else Path(v)) for k, v in given.items()}


def load_fine_models(config: FineConfig, register: Registrar | None) -> FineModels:
    """The fine level's models (cached per resolved path). Raises :class:`FineModelsUnavailable`
    with the reason when a model is not given, missing or unreadable, or ``register`` is None."""
    if register is None:
        raise FineModelsUnavailable("no registration function given (the fine level registers with "
                                    "garverse.register.curve_targets.register_to_curves, which "
                                    "garverse reconstruct passes)")
    paths = fine_model_paths(config)
    for kind, path in paths.items():
        if path is None:
            raise FineModelsUnavailable(f"no {kind} model given")
        if not path.is_file():
            where = "the shipped " if getattr(config, f"{kind}_model") == SHIPPED else ""
            raise FineModelsUnavailable(f"{where}{kind} model {path} not found (train it with "
                                        f"`garverse train {'normals' if kind == 'normal' else kind}`)")
    resolved = {k: str(p.resolve()) for k, p in paths.items()}
    try:
        normal, implicit, boundary = _load_networks(resolved["normal"], resolved["implicit"], resolved["boundary"])
    except ValueError as exc:  # io.checkpoint.CheckpointError: corrupt, or another model's file
        raise FineModelsUnavailable(f"cannot load a fine-level model: {exc}") from exc
    return FineModels(normal, implicit, boundary, register, resolved)


@functools.lru_cache(maxsize=2)
def _load_networks(normal: str, implicit: str, boundary: str):
    from garverse.models.boundary import load_boundary_predictor
    from garverse.models.implicit import load_implicit_surface
    from garverse.models.normals import load_normal_estimator

    return load_normal_estimator(normal), load_implicit_surface(implicit), load_boundary_predictor(boundary)


@dataclass(frozen=True, eq=False)
class FineGarment:
    """One refined garment (:func:`refine_garment`).

    Attributes:
        mesh: the registered garment, world metres, the coarse garment's (template's) faces exactly.
        surface: M_I, the extracted closed fine surface (world metres).
        normals_front, normals_back: (H, W, 3) float32 predicted camera-frame normals in the photo's
            pixels (0 outside the normal estimator's crop).
        curves: boundary name -> (K, 3) the registration's target curve (world metres).
        boundary_sources: boundary name -> "predicted" or "coarse_loop" (too few curve points).
        curve_coverage: boundary name -> fraction of the coarse loop's sections with a curve point.
        num_queries: implicit-network evaluations; num_voxels: the grid's voxels (a dense evaluation).
        grid_shape: the marching-cubes grid (nx, ny, nz).
        flipped_face_fraction: faces whose normal turned against M_P's (``geometry.metrics``).
        p99_to_surface_mm: 99th percentile of the registered vertices' distances to M_I, mm.
        silhouette: the silhouette step's record (amodal IoU before / after, RMS move, why
            skipped), or None when it is off.
        registered: the garment before the silhouette step (``mesh`` when it is off): what the
            benchmark's ``fine_no_silhouette`` row scores.
        timings_s: seconds per stage (normals, implicit_view, surface, boundaries, registration,
            metrics, total) and the registration's own steps (``registration.<step>``).
    """

    mesh: TriMesh
    surface: TriMesh
    normals_front: np.ndarray
    normals_back: np.ndarray
    curves: dict[str, np.ndarray]
    boundary_sources: dict[str, BoundarySource]
    curve_coverage: dict[str, float]
    num_queries: int
    num_voxels: int
    grid_shape: tuple[int, int, int]
    flipped_face_fraction: float
    p99_to_surface_mm: float
    timings_s: dict[str, float]
    silhouette: dict | None = None
    registered: TriMesh | None = None

    def record(self) -> dict:
        """The JSON summary reconstruct's report holds."""
        return {"num_queries": int(self.num_queries), "num_voxels": int(self.num_voxels),
                "grid_shape": [int(n) for n in self.grid_shape],
                "surface_vertices": int(self.surface.num_vertices), "surface_faces": int(self.surface.num_faces),
                "boundaries": {n: {"source": self.boundary_sources[n], "num_points": int(len(self.curves[n])),
                                   "coverage": round(float(self.curve_coverage[n]), 4)} for n in self.curves},
                "flipped_face_fraction": round(float(self.flipped_face_fraction), 5),
                "p99_to_surface_mm": round(float(self.p99_to_surface_mm), 3),
                "silhouette": self.silhouette,
                "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()}}


# --- inputs ------------------------------------------------------------------------------------


def boundary_inputs(boundary_model: LoadedBoundaryPredictor, rgb: np.ndarray, mask_visible: np.ndarray,
                    mask_amodal: np.ndarray, normals_front: np.ndarray, normals_back: np.ndarray, camera: PerspectiveCamera,
                    coarse: TriMesh, coarse_loops: Sequence[np.ndarray], category: str, seed: int):
    """The boundary predictor's ``BoundaryInputs`` (B = 1) of one garment in a photo, built as its
    training data builds them (``train.boundary``): the crop through the predictor's box, the
    camera, M_P's bounding cube and point cloud with the loops' proximities."""
    import torch

    from garverse.core.categories import category_spec
    from garverse.models.boundary import BoundaryInputs, bounding_cube, cloud_features, image_input
    from garverse.models.coarse import crop_box

    _, cfg, _ = boundary_model
    box = crop_box(mask_amodal, cfg.crop_margin)
    image = image_input(rgb, mask_visible, mask_amodal, normals_front, normals_back, box, cfg.input_size)
    cloud = cloud_features(coarse.vertices, coarse.faces, coarse_loops, cfg.num_cloud_points, cfg.proximity_sigma_m,
                           np.random.default_rng(seed))
    return BoundaryInputs(
        image[None], torch.tensor([[box.x0, box.y0, box.side]], dtype=torch.float32),
        torch.as_tensor(camera.world_to_camera, dtype=torch.float32)[None],
        torch.tensor([[camera.fx, camera.fy, camera.cx, camera.cy]], dtype=torch.float32),
        torch.from_numpy(bounding_cube(coarse.vertices, cfg.cube_margin))[None], torch.from_numpy(cloud)[None],
        torch.tensor([category_spec(category).class_id], dtype=torch.int64))


# --- one garment -------------------------------------------------------------------------------


def refine_garment(photo_rgb: np.ndarray, masks: tuple[np.ndarray, np.ndarray], camera: PerspectiveCamera,
                   coarse: TriMesh, category: str, models: FineModels, config: FineConfig = FineConfig(),
                   body: TriMesh | None = None,
                   occlusion: tuple[np.ndarray | None, np.ndarray | None] = (None, None)) -> FineGarment:
    """The fine garment of one posed coarse garment (module docstring, steps 1-4).

    Args:
        photo_rgb: (H, W, 3) uint8 sRGB photo (processed pixels, those of ``camera``).
        masks: the garment's (visible, amodal) (H, W) bool masks (the amodal is taken with the
            visible added).
        camera: the photo's camera (OpenCV, pixels of ``photo_rgb``).
        coarse: the posed coarse garment M_P in ``category``'s template topology (world, metres).
        models: :func:`load_fine_models`.
        body: the posed body (world metres), filled into M_I where M_P encloses it
            (``recon.fine_surface.worn_on_body``) and kept out of by the silhouette step; None: the
            network's surface alone, no body term.
        occlusion: (covered, shown_under) masks of the garments worn over / under this one, for the
            silhouette step (``recon.reconstruct.occlusion_masks``; None: none).
    Returns:
        :class:`FineGarment`. Raises ``ValueError`` when it cannot be refined (an empty mask, an empty
        or unusable fine surface: ``register.RegistrationInputError`` is one, a non-finite result).
    """
    from garverse.garment.templates import get_template
    from garverse.geometry.metrics import VERTEX_DISTANCE_PERCENTILE, flipped_face_fraction, point_to_surface
    from garverse.models.boundary import boundary_slots, predict_boundary_curves
    from garverse.models.implicit import implicit_view
    from garverse.recon.fine_surface import extract_surface

    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    tmpl = get_template(category)
    if not np.array_equal(coarse.faces, tmpl.mesh.faces):
        raise ValueError(f"{category}: the coarse garment is not in its template's topology")
    loops = tuple(tmpl.boundaries)
    if tuple(b.name for b in loops) != boundary_slots(category):
        raise ValueError(f"{category}: template boundaries {[b.name for b in loops]} differ from the category's "
                         f"{list(boundary_slots(category))}")
    vis = np.asarray(masks[0], dtype=bool)
    amodal = np.asarray(masks[1], dtype=bool) | vis
    if not amodal.any():
        raise ValueError(f"{category}: empty garment mask, nothing to refine")

    t = time.perf_counter()
    front, back = predict_normal_maps(models.normal, photo_rgb, vis, amodal)
    timings["normals"] = time.perf_counter() - t

    t = time.perf_counter()
    imodel, icfg, _ = models.implicit
    view = implicit_view(photo_rgb, vis, amodal, front, back, camera, coarse.vertices, icfg)
    timings["implicit_view"] = time.perf_counter() - t
    t = time.perf_counter()
    fine = extract_surface(imodel, view, coarse, band_m=config.band_m, voxel_m=config.voxel_m, body=body)
    timings["surface"] = time.perf_counter() - t
    if fine.mesh.num_faces == 0:
        raise ValueError(f"{category}: the implicit surface is empty (no level set in the band)")
    log.info("%s: fine surface %d vertices, %d network queries of %d voxels (%.1f s)", category,
             fine.mesh.num_vertices, fine.num_queries, fine.num_voxels, timings["surface"])

    t = time.perf_counter()
    coarse_loops = {b.name: coarse.vertices[b.vertex_indices] for b in loops}
    inputs = boundary_inputs(models.boundary, photo_rgb, vis, amodal, front, back, camera, coarse,
                             list(coarse_loops.values()), category, config.cloud_seed)
    predicted = predict_boundary_curves(models.boundary[0], inputs, coarse_loops, config.curves)
    curves, sources, coverage = {}, {}, {}
    for b in loops:
        c = predicted[b.name]
        coverage[b.name] = float(c.coverage)
        if len(c.points) >= config.min_curve_points:
            curves[b.name], sources[b.name] = np.asarray(c.points, dtype=np.float64), "predicted"
        else:  # nothing predicted near this loop: the coarse loop is the best boundary we have
            curves[b.name], sources[b.name] = coarse_loops[b.name].copy(), "coarse_loop"
    timings["boundaries"] = time.perf_counter() - t

    t = time.perf_counter()
    result = models.register(coarse, loops, fine.mesh, curves, category, config.registration)
    timings["registration"] = time.perf_counter() - t
    timings.update({f"registration.{k}": float(v) for k, v in result.seconds.items()})
    mesh = result.mesh
    if not np.array_equal(mesh.faces, coarse.faces) or not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{category}: the registration returned another topology or non-finite vertices")
    if config.displacement_smoothing > 0:
        from garverse.geometry.topology import screened_smooth

        t = time.perf_counter()
        d = screened_smooth(mesh.vertices - coarse.vertices, coarse.faces, 1.0 / config.displacement_smoothing)
        mesh = TriMesh(coarse.vertices + d, coarse.faces)
        timings["smoothing"] = time.perf_counter() - t
    silhouette, registered = None, mesh
    if config.silhouette is not None:
        fit = fit_free_form(mesh.vertices, mesh.faces, camera, vis, amodal, config.silhouette,
                            None if body is None else body.vertices, None if body is None else body.faces,
                            occlusion[0], occlusion[1])
        mesh = TriMesh(fit.vertices_world, coarse.faces)
        timings["silhouette"] = fit.seconds
        silhouette = {"iou_amodal_before": round(float(fit.iou_amodal_before), 4),
                      "iou_amodal_after": round(float(fit.iou_amodal_after), 4), "rms_mm": round(1000 * fit.rms_m, 3),
                      "skipped": fit.skipped}
        if not np.isfinite(mesh.vertices).all():
            raise ValueError(f"{category}: the silhouette step returned non-finite vertices")

    t = time.perf_counter()
    flipped = flipped_face_fraction(mesh, coarse)
    p99 = float(np.percentile(1000.0 * point_to_surface(mesh.vertices, fine.mesh)[0], VERTEX_DISTANCE_PERCENTILE))
    timings["metrics"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_all
    return FineGarment(mesh, fine.mesh, front, back, curves, sources, coverage, fine.num_queries, fine.num_voxels,
                       tuple(fine.grid_shape), flipped, p99, timings, silhouette, registered)


# --- a reconstructed person --------------------------------------------------------------------

#: The lazy imports of :func:`refine_garment` (closest points, marching cubes), made before the
#: garments' workers are forked so that they are made once per process, not once per photo.
WORKER_IMPORTS = ("open3d", "skimage.measure")


def refine_person(rec, config: FineConfig, register: Registrar | None, workers: int = 1, layering: str = "body"):
    """The fine level of a ``recon.reconstruct.PersonReconstruction`` (its coarse garments): a new
    one whose garments are the fine ones where :func:`refine_garment` succeeded (``level`` "fine",
    ``vertices_coarse`` the coarse garment, ``fine`` the record), collisions with the body resolved
    and layered in the same order as the coarse level, the bind pose re-derived by inverse LBS with
    the same weights. A garment that cannot be refined stays coarse with its reason
    (``fine_skipped``); when the models cannot be loaded, every garment stays coarse and
    ``rec.fine_skipped`` says why. ``workers``: processes refining the garments at once
    (``core.parallel.map_forked``; the layering follows in this process, in order). ``layering``:
    as ``recon.reconstruct.ReconstructConfig``'s (``garment.posing.wear_in_order``)."""
    import dataclasses

    import torch

    from garverse.body.anny_body import get_body, inverse_lbs
    from garverse.garment.posing import resolve_collisions, wear_in_order
    from garverse.recon.reconstruct import occlusion_masks

    t = time.perf_counter()
    try:
        models = load_fine_models(config, register)
    except FineModelsUnavailable as exc:
        log.warning("fine level skipped: %s", exc)
        return dataclasses.replace(rec, fine_skipped=str(exc),
                                   garments=[dataclasses.replace(g, fine_skipped=str(exc)) for g in rec.garments])
    timings = dict(rec.timings_s)
    timings["fine.load_models"] = time.perf_counter() - t
    res = rec.body
    body_faces = get_body().faces
    bone_t = torch.as_tensor(rec.bone_transforms, dtype=torch.float64)[None]
    body_mesh = TriMesh(rec.body_vertices_posed, body_faces)
    guesses = [g.guess for g in rec.garments]

    def refine(g) -> tuple[FineGarment | None, str | None, np.ndarray | None]:
        try:
            fine = refine_garment(res.image.rgb, res.masks.for_category(g.guess.category, g.guess.region),
                                  res.fit.camera, TriMesh(g.vertices_posed, g.faces), g.guess.category, models,
                                  config, body_mesh, occlusion_masks(res.masks, guesses, g.guess))
        except ValueError as exc:
            return None, str(exc), None
        # lifted out of the body here, in the garment's own process: it needs no other garment
        return fine, None, resolve_collisions(fine.mesh.vertices, rec.body_vertices_posed, body_faces, faces=g.faces)

    # the garments are refined independently (each on its own core), then layered in order
    t = time.perf_counter()
    refined = map_forked(refine, rec.garments, workers, preload=WORKER_IMPORTS)
    timings["fine.garments_wall"] = time.perf_counter() - t
    # refined garments (out of the body) are worn in order over the others' final meshes
    t = time.perf_counter()
    meshes = [lifted if fine is not None else g.vertices_posed for g, (fine, _, lifted) in zip(rec.garments, refined)]
    meshes = wear_in_order(meshes, [g.faces for g in rec.garments], layering, (rec.body_vertices_posed, body_faces))
    timings["fine.layering"] = time.perf_counter() - t
    garments = []
    for g, posed, (fine, reason, _) in zip(rec.garments, meshes, refined):
        t = time.perf_counter()
        rest = inverse_lbs(torch.as_tensor(posed)[None], torch.as_tensor(g.skin_weights), bone_t)[0].numpy()
        if fine is None:  # stays coarse (laid over the fine garments under it)
            log.warning("%s: fine level skipped: %s", g.guess.category, reason)
            garments.append(dataclasses.replace(g, fine_skipped=reason, vertices_posed=posed, vertices_rest=rest))
            continue
        garments.append(dataclasses.replace(g, vertices_posed=posed, vertices_rest=rest, level="fine",
                                            vertices_coarse=g.vertices_posed, fine=fine.record(), fine_skipped=None))
        # its own refinement (in whichever process ran it) and its bind pose here
        timings[f"fine.{g.guess.category}"] = fine.timings_s["total"] + time.perf_counter() - t
    return dataclasses.replace(rec, garments=garments, timings_s=timings, fine_skipped=None)


__all__ = ["SHIPPED", "SHIPPED_FINE_MODELS", "FineConfig", "FineGarment", "FineModels", "FineModelsUnavailable",
           "Registrar", "crop_maps_to_image", "fine_model_paths", "load_fine_models", "predict_normal_maps",
           "refine_garment", "refine_person", "shipped_fine_model"]
