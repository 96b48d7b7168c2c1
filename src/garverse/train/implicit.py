"""Training the pixel-aligned implicit fine surface (``models.implicit``, paper §4.3) on a synthesis.

Data (through ``garverse.io`` only: ``read_synth_index``, ``read_fine_item``, ``read_render_view``):
one sample per (fine item, render view) of a split of the synthesis manifest (``train`` trains,
``test`` validates), every category of the synthesis (or ``categories``). Per fine item, computed
once and kept in memory (:func:`prepare_item`):

- the **posed coarse garment** M_P (:func:`posed_coarse_garment`): the item's T-posed coarse garment
  M_C (``FineItem.garment_coarse_tpose``, mean rest body) carried to the item's body by the
  dataset's own posing, ``garment.posing.pose_garment(M_C, faces, body_context(phenotypes),
  bone_transforms, None, skin_smoothing_iterations)`` + ``resolve_collisions`` (what
  ``synth.items.make_fine_item`` does for M_D, without the local detail and the deformation
  offsets T: those are the fine residual the network learns). At test time M_P comes from the
  estimated coefficients and body (§4.2); training on the ground truth's is the paper's set-up
  (it trains on ground-truth normal maps likewise).
- **query points** (:func:`sample_query_points`, PIFu-style, :class:`ImplicitSampling`): points on
  the hole-capped fine garment M_D (``garment_posed``) perturbed by isotropic Gaussians of each
  ``surface_sigmas_m``; points of the capped M_P moved along their face normal by U(-band_m,
  band_m) (the band the extraction queries); uniform points in the box around both.
- their **occupancy**: inside the hole-capped M_D, i.e. its generalised winding number > 0.5
  (``geometry.metrics.inside_mask``, the volumetric IoU's inside test; the paper closes holes with
  MeshLab), and their **coarse prior** (``models.implicit.coarse_prior`` against capped M_P).

Per view: the 11-channel crop (``models.implicit.implicit_source``: colour, masks and the view's
ground-truth ``normals_garment_front`` / ``_back``, as the paper trains), its box, camera and z_ref;
kept as the pooled window every jittered box samples from, in float16 (11 x (1.2 side)² x 2 bytes:
0.2-1.3 MB a view for 80-200 px crops; float16 is ample for 8-bit colours and normals). With a
``normal_model`` (the ship preset: the shipped normal estimator), the estimator's maps of the view
(``models.normals.predict_normal_maps``, exactly as the fine level computes them at test time) are
kept beside the true ones through the same window: a training sample reads them with probability
``predicted_normals`` (ship: 1), validation always (the test-time inputs), and the validation
metrics on the true maps are reported too (``*_true_normals``). Why: a network trained on true
normal maps trusts their detail, and the estimator's maps (23-24° mean error) do not have it; at
test time it then moved the surface in depth where the image says nothing (docs/implicit.md).

A sample draws ``points_per_sample`` of its item's points (seeded by (seed, epoch, sample); a fixed
draw for validation) and returns ``image`` (11, S, S), ``points`` (N, 7)
(``models.implicit.query_features`` in the sample's possibly moved box), ``occupancy`` (N,) 0 / 1.

Loss (:func:`implicit_loss`): binary cross-entropy of the logits (``loss = "bce"``, default), or the
paper's L1 between s and the label (``"l1"``). Metrics (:func:`implicit_metrics`) on the test
split's fixed sample points: the occupancy IoU |pred ∩ gt| / |pred ∪ gt| of ``s >= 0.5``, the same
for the coarse prior alone (inside capped M_P), and both accuracies.

Augmentation (train split; ``train.coarse.CoarseAugment``): the crop box moved and scaled (the
points' crop coordinates follow), colour jitter, noise and mask morphology on the first five
channels; and with probability ``mirror_probability`` the mirror image (:func:`mirror_implicit_sample`,
as the normal estimator's ``train.normals.mirror_normal_sample``): the crop flipped left-right with
its normal maps' x negated, and each point's ``crop_x`` and ``coarse_dx`` negated (depth, signed
distance and occupancy are unchanged by the reflection x -> -x of the camera frame). Why: 800
items; the network's val IoU stopped rising after 1,000 of its 7,000 steps (session 15's run).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping

import numpy as np
import torch
from torch.nn import functional as F

from garverse.core.camera import PerspectiveCamera
from garverse.core.categories import Category, category_spec
from garverse.core.mesh import TriMesh
from garverse.geometry.closing import cap_holes
from garverse.geometry.metrics import inside_mask
from garverse.geometry.sampling import sample_surface
from garverse.io.config_dict import dataclass_to_dict
from garverse.io.synth_items import FineItem, SynthIndex
from garverse.models.coarse import CoarseSource, CropBox, sample_source
from garverse.models.implicit import (INPUT_CHANNELS, NORMAL_CHANNELS, POINT_CHANNELS, SDF_CHANNEL, CoarsePrior,
                                      ImplicitSurface, ImplicitSurfaceConfig, coarse_prior, depth_reference_m, implicit_source, normals_source, query_features)
from garverse.models.normals import (LoadedNormalEstimator, load_normal_estimator, predict_normal_maps,
                                     shipped_normal_estimator)
from garverse.train.coarse import CoarseAugment, augment_channels, mirror_channels
from garverse.train.fine_data import BodyCache, cropped_views, open_synthesis, posed_coarse_garment, split_items
from garverse.train.loop import SHIP, SMOKE, LrSchedule, TrainConfig, TrainResult, check_out_dir, seed_everything, train

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "implicit_surface"
#: A query counts as inside when its occupancy is at least this.
OCCUPANCY_THRESHOLD = 0.5


@dataclass(frozen=True)
class ImplicitSampling:
    """Query points drawn once per fine item (module docstring) and per sample."""

    num_surface: int = 4000
    """Points on the capped fine garment, perturbed, split evenly over ``surface_sigmas_m``."""
    surface_sigmas_m: tuple[float, ...] = (0.005, 0.02)
    """Standard deviations of the isotropic Gaussian perturbations, metres."""
    num_band: int = 2000
    """Points of the capped coarse garment moved along its normal by U(-band_m, band_m)."""
    band_m: float = 0.05
    """Half-width of the band around the coarse garment, metres (as the extraction's)."""
    num_uniform: int = 500
    """Uniform points in the box around both garments."""
    uniform_padding_m: float = 0.05
    points_per_sample: int = 2048
    """Points a training sample draws from its item's."""

    def __post_init__(self) -> None:
        if min(self.num_surface, self.num_band, self.num_uniform) < 0 or self.points_per_sample < 1:
            raise ValueError("point counts must be >= 0 and points_per_sample >= 1")
        if self.num_surface + self.num_band + self.num_uniform < 1:
            raise ValueError("no query points to draw")
        if not self.surface_sigmas_m or min(self.surface_sigmas_m) <= 0 or self.band_m <= 0:
            raise ValueError("surface_sigmas_m must be positive and non-empty, band_m > 0")


@dataclass(frozen=True)
class ImplicitTrainConfig:
    """An implicit-surface training run: the loop, the architecture, the sampling, the augmentation."""

    train: TrainConfig = field(default_factory=lambda: dataclasses.replace(
        SHIP, steps=7000, batch_size=8, val_every=1000, schedule=LrSchedule("cosine", warmup_steps=300)))
    model: ImplicitSurfaceConfig = field(default_factory=ImplicitSurfaceConfig)
    sampling: ImplicitSampling = field(default_factory=ImplicitSampling)
    augment: CoarseAugment = field(default_factory=CoarseAugment)
    loss: Literal["bce", "l1"] = "bce"
    """Binary cross-entropy on the logits, or the paper's L1 on the occupancy."""
    categories: tuple[Category, ...] = ()
    """Categories to train on; empty: all of the synthesis's."""
    normal_model: str | None = None
    """A ``garverse train normals`` checkpoint, or ``"shipped"`` (``models.normals.shipped_normal_estimator``):
    its predicted normal maps of every view (``models.normals.predict_normal_maps``, as the fine
    level computes them at test time) are kept beside the true ones; validation then reads them
    (the test-time inputs) and also reports the metrics on the true maps (``*_true_normals``).
    None: the true maps only (the paper's set-up)."""
    predicted_normals: float = 0.0
    """Probability that a training sample's normal maps are the estimator's rather than the truth
    (needs ``normal_model``)."""
    mirror_probability: float = 0.0
    """Probability that a training sample is mirrored (:func:`mirror_implicit_sample`); 0: never (the
    ship preset: its command then remakes the shipped network, trained without it; trained with 0.5
    neither this network nor the normal estimator did better, session 17, docs/reconstruction.md)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.predicted_normals <= 1.0:
            raise ValueError(f"predicted_normals must be in [0, 1], got {self.predicted_normals}")
        if not 0.0 <= self.mirror_probability <= 1.0:
            raise ValueError(f"mirror_probability must be in [0, 1], got {self.mirror_probability}")
        if self.predicted_normals > 0 and self.normal_model is None:
            raise ValueError("predicted_normals > 0 needs a normal_model")


_SMOKE_MODEL = ImplicitSurfaceConfig(input_size=64, widths=(8, 8, 16, 24, 32), blocks=(1, 1, 1, 1), decoder_width=16,
                                     feature_channels=8, mlp_widths=(32, 32))
#: ``smoke``: a few steps of a tiny network on few points (tests); ``ship``: the run to ship
#: (docs/implicit.md: its size and time).
IMPLICIT_PRESETS: dict[str, ImplicitTrainConfig] = {
    "smoke": ImplicitTrainConfig(train=SMOKE, model=_SMOKE_MODEL,
                                 sampling=ImplicitSampling(num_surface=600, num_band=300, num_uniform=100,
                                                           points_per_sample=256),
                                 mirror_probability=0.5),  # the mirror's code path under test
    "ship": ImplicitTrainConfig(normal_model="shipped", predicted_normals=1.0),
}


# --- per-item geometry ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class QueryPoints:
    """One item's query points (world, metres) with their occupancy and coarse prior.

    Attributes:
        points: (N, 3) float32.
        occupancy: (N,) bool, inside the hole-capped fine garment.
        prior: their :class:`~garverse.models.implicit.CoarsePrior` (float32 arrays).
    """

    points: np.ndarray
    occupancy: np.ndarray
    prior: CoarsePrior

    def __len__(self) -> int:
        return int(self.points.shape[0])


def sample_query_points(garment: TriMesh, coarse_posed: TriMesh, sampling: ImplicitSampling,
                        rng: np.random.Generator) -> QueryPoints:
    """The query points of one item (module docstring): near the capped fine garment ``garment``
    (M_D), in the band around the capped posed coarse garment ``coarse_posed`` (M_P), uniform in
    their box; labelled by ``garment``'s capped inside test, with their prior against M_P."""
    closed_gt, closed_coarse = cap_holes(garment), cap_holes(coarse_posed)
    parts = []
    sigmas = sampling.surface_sigmas_m
    for k, sigma in enumerate(sigmas):
        n = sampling.num_surface // len(sigmas) + (1 if k < sampling.num_surface % len(sigmas) else 0)
        if n:
            s = sample_surface(closed_gt.vertices, closed_gt.faces, n, rng)
            parts.append(s.points + rng.normal(scale=sigma, size=s.points.shape))
    if sampling.num_band:
        s = sample_surface(closed_coarse.vertices, closed_coarse.faces, sampling.num_band, rng)
        parts.append(s.points + s.normals * rng.uniform(-sampling.band_m, sampling.band_m, (sampling.num_band, 1)))
    if sampling.num_uniform:
        allv = np.vstack([closed_gt.vertices, closed_coarse.vertices])
        lo, hi = allv.min(0) - sampling.uniform_padding_m, allv.max(0) + sampling.uniform_padding_m
        parts.append(lo + rng.random((sampling.num_uniform, 3)) * (hi - lo))
    points = np.concatenate(parts)
    prior = coarse_prior(points, closed_coarse, is_closed=True)
    return QueryPoints(points.astype(np.float32), inside_mask(garment, points),
                       CoarsePrior(prior.signed_distance_m.astype(np.float32), prior.offset_world.astype(np.float32)))


# --- dataset -------------------------------------------------------------------------------------


#: Image channels holding a camera-frame x (front_x, back_x), negated by a mirror.
X_IMAGE_CHANNELS = tuple(INPUT_CHANNELS.index(c) for c in ("front_x", "back_x"))
#: Point channels negated by a mirror (crop_x, coarse_dx).
X_POINT_CHANNELS = tuple(POINT_CHANNELS.index(c) for c in ("crop_x", "coarse_dx"))


def mirror_implicit_sample(image: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The mirror image of an (image (11, S, S), points (N, 7)) sample (module docstring): the
    crop flipped left-right with the normals' x negated; the points' ``crop_x`` and ``coarse_dx``
    negated. Their occupancy is the same."""
    image = mirror_channels(image, X_IMAGE_CHANNELS)
    points = points.clone()
    points[:, list(X_POINT_CHANNELS)] *= -1.0
    return image, points


@dataclass(frozen=True, eq=False)
class ViewRecord:
    """One render view of an item: its pooled 11-channel window (float16), crop box, camera, z_ref."""

    source: CoarseSource
    box: CropBox
    camera: PerspectiveCamera
    depth_ref_m: float
    item: int
    """Index of the item's :class:`QueryPoints` in the dataset."""
    name: str
    predicted: torch.Tensor | None = None
    """(6, h, w) float16: the normal estimator's front and back maps through the same window as
    ``source`` (its channels 5-10), or None."""


class ImplicitDataset(torch.utils.data.Dataset):
    """``dataset[i]``: ``image`` (11, S, S) float32, ``points`` (N, 7) float32, ``occupancy``
    (N,) float32 0 / 1, ``box`` (3,) float64 the (possibly moved) crop box's x0, y0, side in image
    pixels, ``sample`` int64 (module docstring)."""

    def __init__(self, views: list[ViewRecord], items: list[QueryPoints], input_size: int,
                 points_per_sample: int, augment: CoarseAugment, seed: int, predicted_normals: float = 0.0,
                 mirror_probability: float = 0.0):
        self.views, self.items = views, items
        self.mirror_probability = float(mirror_probability)
        """Probability that an augmented sample is mirrored (drawn from its own stream)."""
        self.input_size, self.points_per_sample = int(input_size), int(points_per_sample)
        self.augment, self.seed = augment, int(seed)
        self.predicted_normals = float(predicted_normals)
        """Probability that a sample reads its view's predicted normal maps (1: always, 0: never;
        between: drawn per sample and epoch with the augmentation's generator)."""
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.views)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _reads_predicted(self, v: ViewRecord, i: int, rng: np.random.Generator | None) -> bool:
        p = self.predicted_normals
        if p <= 0.0 or v.predicted is None:
            return False
        if p >= 1.0:
            return True
        # its own stream, so the other draws stay those of a run without predicted normals
        key = [self.seed, self.epoch, i, 1] if rng is not None else [self.seed, i, 1]
        return bool(np.random.default_rng(key).random() < p)

    def __getitem__(self, i: int) -> dict:
        v, aug = self.views[i], self.augment
        box, rng = v.box, None
        if aug.enabled:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            s = aug.box_shift
            box = box.moved(rng.uniform(-s, s), rng.uniform(-s, s), rng.uniform(*aug.box_scale))
        channels = v.source.channels
        if self._reads_predicted(v, i, rng):
            channels = torch.cat([channels[:NORMAL_CHANNELS.start], v.predicted])
        src = dataclasses.replace(v.source, channels=channels.float())
        image = sample_source(src, box, self.input_size)
        if rng is not None:
            image[:5] = augment_channels(image[:5], aug, rng)
        pts = self.items[v.item]
        draw = rng if rng is not None else np.random.default_rng([self.seed, i])
        n = self.points_per_sample
        idx = draw.choice(len(pts), size=n, replace=len(pts) < n)
        prior = CoarsePrior(pts.prior.signed_distance_m[idx].astype(np.float64),
                            pts.prior.offset_world[idx].astype(np.float64))
        points = query_features(pts.points[idx], v.camera, box, v.depth_ref_m, prior)
        # its own stream, so the other draws stay those of a run without mirroring
        if rng is not None and self.mirror_probability > 0.0 and \
                np.random.default_rng([self.seed, self.epoch, i, 2]).random() < self.mirror_probability:
            image, points = mirror_implicit_sample(image, points)
        return {"image": image, "points": points, "occupancy": torch.from_numpy(pts.occupancy[idx].astype(np.float32)),
                "box": torch.tensor([box.x0, box.y0, box.side], dtype=torch.float64),
                "sample": torch.tensor(i, dtype=torch.int64)}


def prepare_item(item: FineItem, smooth_iterations: int, sampling: ImplicitSampling,
                 rng: np.random.Generator, bodies: BodyCache | None = None) -> tuple[TriMesh, QueryPoints]:
    """(M_P, the query points) of one fine item."""
    coarse = posed_coarse_garment(item, smooth_iterations, bodies)
    return coarse, sample_query_points(item.garment_posed, coarse, sampling, rng)


def load_implicit_dataset(index: SynthIndex, split: Literal["train", "test"], categories: tuple[str, ...],
                          config: ImplicitSurfaceConfig, sampling: ImplicitSampling, augment: CoarseAugment,
                          seed: int, normal_model: LoadedNormalEstimator | None = None,
                          predicted_normals: float = 0.0, mirror_probability: float = 0.0) -> ImplicitDataset:
    """Samples of ``split`` of ``categories``; views with an empty amodal mask are skipped (logged),
    and so is an item without views. Item points are seeded by (seed, class id, item index).
    With ``normal_model``, each view also keeps the estimator's normal maps (read with probability
    ``predicted_normals``). Augmented samples are mirrored with ``mirror_probability``."""
    smooth = int(index.config.get("skin_smoothing_iterations", 10))
    views, items = [], []
    size = config.input_size
    bodies = BodyCache()
    for cat, i, item_dir, item in split_items(index, split, categories):
        if not item.views:
            log.warning("%s: fine item without render views, skipped", item_dir)
            continue
        rng = np.random.default_rng([seed, category_spec(cat).class_id, i])
        coarse, pts = prepare_item(item, smooth, sampling, rng, bodies)
        records = []
        for vd, view, box in cropped_views(item_dir, item.views, config.crop_margin):
            src = implicit_source(view.image, view.mask_visible, view.mask_amodal, view.normals_garment_front,
                                  view.normals_garment_back, box, size, augment.reach)
            src = dataclasses.replace(src, channels=src.channels.half())
            predicted = None
            if normal_model is not None:
                front, back = predict_normal_maps(normal_model, view.image, view.mask_visible, view.mask_amodal)
                # through the same window as the true maps (colour and masks are the view's)
                predicted = normals_source(view.mask_amodal, front, back, box, size, augment.reach).channels.half()
            records.append(ViewRecord(src, box, view.camera, depth_reference_m(view.camera, coarse.vertices),
                                      len(items), f"{cat}/{i:05d}/{vd}", predicted))
        if records:
            views.extend(records)
            items.append(pts)
    return ImplicitDataset(views, items, size, sampling.points_per_sample, augment, seed, predicted_normals,
                           mirror_probability)


# --- loss and metrics ----------------------------------------------------------------------------


def implicit_loss(model: ImplicitSurface, batch: Mapping[str, torch.Tensor],
                  kind: Literal["bce", "l1"] = "bce") -> torch.Tensor:
    """Mean over the batch's points of BCE(logit, label) (``"bce"``) or |s - label| (``"l1"``, the paper's)."""
    logits = model.logits(batch["image"], batch["points"])
    target = batch["occupancy"]
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits, target)
    if kind == "l1":
        return (torch.sigmoid(logits) - target).abs().mean()
    raise ValueError(f"unknown loss {kind!r}")


def occupancy_iou(pred: np.ndarray, target: np.ndarray) -> float:
    """|pred ∩ target| / |pred ∪ target| of two bool arrays (1 when both are empty)."""
    union = np.logical_or(pred, target).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred, target).sum() / union)


@torch.no_grad()
def implicit_metrics(model: ImplicitSurface, dataset: ImplicitDataset, batch_size: int = 8) -> dict[str, float]:
    """Over every point of every sample of ``dataset`` (module docstring): ``occupancy_iou`` and
    ``occupancy_accuracy`` of ``s >= 0.5``; ``coarse_prior_iou`` / ``coarse_prior_accuracy`` of
    "inside the capped posed coarse garment" (the prior's signed distance < 0)."""
    device = next(model.parameters()).device
    pred, gt, coarse = [], [], []
    for start in range(0, len(dataset), batch_size):
        samples = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        image = torch.stack([s["image"] for s in samples]).to(device)
        points = torch.stack([s["points"] for s in samples]).to(device)
        pred.append((model(image, points) >= OCCUPANCY_THRESHOLD).cpu().numpy().ravel())
        gt.append(torch.stack([s["occupancy"] for s in samples]).numpy().ravel() >= OCCUPANCY_THRESHOLD)
        coarse.append(points[..., SDF_CHANNEL].cpu().numpy().ravel() < 0)
    if not pred:
        return {}
    p, g, c = np.concatenate(pred), np.concatenate(gt), np.concatenate(coarse)
    return {"occupancy_iou": occupancy_iou(p, g), "occupancy_accuracy": float((p == g).mean()),
            "coarse_prior_iou": occupancy_iou(c, g), "coarse_prior_accuracy": float((c == g).mean())}


def _metrics_both_normals(model: ImplicitSurface, dataset: ImplicitDataset, batch_size: int) -> dict[str, float]:
    """:func:`implicit_metrics` on the predicted normal maps (the test-time inputs), and with the
    true ones under ``*_true_normals`` (comparable with a run trained without a normal model)."""
    out = implicit_metrics(model, dataset, batch_size)
    p = dataset.predicted_normals
    dataset.predicted_normals = 0.0
    try:
        truth = implicit_metrics(model, dataset, batch_size)
    finally:
        dataset.predicted_normals = p
    return {**out, **{f"{k}_true_normals": v for k, v in truth.items() if not k.startswith("coarse_prior")}}


# --- the run -------------------------------------------------------------------------------------


def train_implicit(data_dir: str | os.PathLike, out_dir: str | os.PathLike, config: ImplicitTrainConfig,
                   command: str | None = None, resume: bool = False) -> TrainResult:
    """Train the implicit surface on the synthesis at ``data_dir``; writes ``out_dir``
    (``implicit_surface.safetensors``, loaded by ``models.implicit.load_implicit_surface``; see
    ``train.loop.train``). Bad input raises ``ValueError`` before anything is written."""
    check_out_dir(out_dir, resume)
    data_dir = Path(data_dir)
    index, categories = open_synthesis(data_dir, config.categories)
    categories = tuple(sorted(categories, key=lambda c: category_spec(c).class_id))
    seed = config.train.seed
    t0 = time.perf_counter()
    normal_model = None
    if config.normal_model is not None:
        path = shipped_normal_estimator() if config.normal_model == "shipped" else Path(config.normal_model)
        if not path.is_file():
            raise ValueError(f"normal model {path} not found (train it with `garverse train normals`)")
        normal_model = load_normal_estimator(path)
    train_set = load_implicit_dataset(index, "train", categories, config.model, config.sampling, config.augment, seed,
                                      normal_model, config.predicted_normals, config.mirror_probability)
    val_set = load_implicit_dataset(index, "test", categories, config.model, config.sampling,
                                    dataclasses.replace(config.augment, enabled=False), seed, normal_model,
                                    1.0 if normal_model is not None else 0.0)
    prepare_s = time.perf_counter() - t0
    if len(train_set) == 0:
        raise ValueError(f"{data_dir}: no training samples (train split empty or without usable views)")
    seed_everything(seed)
    model = ImplicitSurface(config.model)
    counts = {"train_samples": len(train_set), "val_samples": len(val_set), "train_items": len(train_set.items),
              "val_items": len(val_set.items), "categories": list(categories),
              "prepare_seconds": round(prepare_s, 2)}
    log.info("implicit surface: %d train / %d val views (%d / %d items), data prepared in %.1f s",
             len(train_set), len(val_set), len(train_set.items), len(val_set.items), prepare_s)
    metadata = {"command": command, "data": str(data_dir.resolve()), **counts,
                "implicit_config": dataclass_to_dict(config)}
    extra = {"inputs": {"data": str(data_dir)}, "implicit_config": dataclass_to_dict(config), "data_counts": counts}
    loss_fn = functools.partial(implicit_loss, kind=config.loss)
    metrics_fn = functools.partial(implicit_metrics, batch_size=config.train.batch_size)
    if normal_model is not None:
        metrics_fn = functools.partial(_metrics_both_normals, batch_size=config.train.batch_size)
    label = "occupancy BCE" if config.loss == "bce" else "occupancy L1"
    return train(model, train_set, val_set, loss_fn, config.train, out_dir, config.model, metrics_fn=metrics_fn,
                 metadata=metadata, manifest_extra=extra, name=CHECKPOINT_NAME, loss_label=label, resume=resume)
