"""Training the coarse garment estimator (paper §4.1) on a synthesis (``garverse synth``).

Data (read only through ``garverse.io``: :func:`~garverse.io.synth_items.read_synth_index`,
``read_fine_item``, :func:`~garverse.io.render_view.read_render_view`, the layout's ``pca_file``):
one sample per (fine item, render view) of a split of the synthesis manifest (``train`` to train,
``test`` to validate). Input: :func:`garverse.models.coarse.coarse_input` of the view's colour
image, visible and amodal masks. Target: the PCA coefficients ``alpha* = U^T (M_C - T_g)`` of
the item's T-posed coarse garment M_C (``FineItem.garment_coarse_tpose``) under the category's
model ``pca/<category>.npz`` (paper Eq. 4; ``GarmentPCA.encode``).

Loss (:func:`coarse_loss`; the paper states none): the per-vertex mean squared distance between
the decoded garments, in mm²,

    L_vertex = (1/V) sum_v || G(alpha)_v - G(alpha*)_v ||^2 = || alpha - alpha* ||^2 / V,

the equality holding because G is linear with orthonormal rows U (``||U^T d|| = ||d||``): the
decoded per-vertex L2 *is* a coefficient L2 scaled by 1/V, so no decoding is needed to train.
M_C need not lie in the PCA span; its residual is a constant the loss cannot change. An optional
coefficient term adds ``coefficient_weight * mean_k ((alpha_k - alpha*_k) / s_k)^2`` on the
standardised coefficients (s_k: :attr:`CoarseEstimator`'s ``coefficient_scale``, the k-th
coefficient's spread in the style database, ``singular_value_k / sqrt(N_style)``).

Reported on the validation split (:func:`coarse_metrics`): the mean per-vertex Euclidean error in
mm of G(alpha) against M_C itself, beside two references: the mean garment (alpha = 0) and the PCA
floor G(alpha*).

Augmentation for the synthetic-to-real gap (:class:`CoarseAugment`, seeded by (seed, epoch,
sample)): the crop box moved and scaled, brightness / contrast / saturation jitter and pixel noise
on the colour channels, and the masks dilated or eroded by one pixel (real masks from ``garverse
body`` are imperfect).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping, Sequence

import numpy as np
import torch
from torch.nn import functional as F

from garverse.core.categories import Category, category_spec
from garverse.garment.pca import GarmentPCA
from garverse.io.config_dict import dataclass_to_dict
from garverse.io.layout import pca_file
from garverse.io.render_view import read_render_view
from garverse.io.synth_items import SynthIndex
from garverse.models.coarse import (CoarseEstimator, CoarseEstimatorConfig, CoarseSource, CropBox, coarse_source,
                                    crop_box, sample_source)
from garverse.train.fine_data import open_synthesis
from garverse.train.loop import SHIP, SMOKE, TrainConfig, TrainResult, check_out_dir, seed_everything, train

log = logging.getLogger(__name__)

#: Name of the trained model's checkpoint in the output directory.
CHECKPOINT_NAME = "coarse_estimator"


@dataclass(frozen=True)
class CoarseAugment:
    """Seeded augmentation of a training sample; every factor is drawn uniformly from its
    (low, high) range.

    Attributes:
        enabled: augment at all (off for validation).
        box_shift: the crop centre moves by up to this fraction of the box side, in x and in y.
        box_scale: range of the factor scaling the crop side.
        brightness: range of the factor multiplying the colours.
        contrast: range of the factor pushing colours from (> 1) or pulling them to their mean.
        saturation: likewise about each pixel's luminance.
        noise_std: Gaussian pixel noise, in [0, 1] colour units.
        mask_morph_prob: probability that both masks are dilated (or, as likely, eroded) by one
            input pixel.
    """

    enabled: bool = True
    box_shift: float = 0.05
    box_scale: tuple[float, float] = (0.9, 1.1)
    brightness: tuple[float, float] = (0.75, 1.25)
    contrast: tuple[float, float] = (0.75, 1.25)
    saturation: tuple[float, float] = (0.7, 1.3)
    noise_std: float = 0.02
    mask_morph_prob: float = 0.3

    def __post_init__(self) -> None:
        for name in ("box_scale", "brightness", "contrast", "saturation"):
            low, high = getattr(self, name)
            if not 0.0 < low <= high:
                raise ValueError(f"{name} range must satisfy 0 < low <= high, got {(low, high)}")
        if self.box_shift < 0 or self.noise_std < 0 or not 0.0 <= self.mask_morph_prob <= 1.0:
            raise ValueError("box_shift and noise_std must be >= 0, mask_morph_prob in [0, 1]")

    @property
    def reach(self) -> float:
        """Side of the region any moved box stays in, in box sides (about the box centre)."""
        return 2.0 * self.box_shift + self.box_scale[1] if self.enabled else 1.0


@dataclass(frozen=True)
class CoarseTrainConfig:
    """A coarse-estimator training run: the loop's config, the architecture, the augmentation."""

    train: TrainConfig = field(default_factory=lambda: SHIP)
    model: CoarseEstimatorConfig = field(default_factory=CoarseEstimatorConfig)
    """Architecture (its PCA fields are filled from the synthesis)."""
    augment: CoarseAugment = field(default_factory=CoarseAugment)
    coefficient_weight: float = 0.0
    """Weight of the standardised-coefficient term beside the vertex loss (module docstring)."""
    categories: tuple[Category, ...] = ()
    """Categories to train (a head each); empty: all of the synthesis's."""

    def __post_init__(self) -> None:
        if self.coefficient_weight < 0:
            raise ValueError(f"coefficient_weight must be >= 0, got {self.coefficient_weight}")


#: Presets: ``smoke`` (a few steps of a small network: tests, checking a pipeline) and ``ship``
#: (the shipped estimator; docs/training.md).
COARSE_PRESETS: dict[str, CoarseTrainConfig] = {
    "smoke": CoarseTrainConfig(train=SMOKE, model=CoarseEstimatorConfig(input_size=64, widths=(8, 16, 32, 64))),
    # 6,000 steps (60 epochs of the train synthesis's 1,600 views): 72 min on one thread, beside the
    # normal estimator's run on the other core (docs/training.md, "The shipped run")
    "ship": CoarseTrainConfig(train=dataclasses.replace(SHIP, steps=6000)),
}


def load_pca_models(index: SynthIndex, categories: Sequence[str]) -> dict[str, GarmentPCA]:
    """The synthesis's PCA model of each category (``ValueError`` naming a missing file)."""
    out = {}
    for c in categories:
        path = index.root / pca_file(c)
        if not path.is_file():
            raise ValueError(f"{path}: no PCA model for {c} in the synthesis {index.root}")
        try:
            out[c] = GarmentPCA.load(path)
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: unreadable PCA model: {exc}") from exc
        if out[c].category != c:
            raise ValueError(f"{path}: holds a {out[c].category} model, expected {c}")
    return out


def coefficient_scales(index: SynthIndex, pca_models: Mapping[str, GarmentPCA]) -> dict[str, np.ndarray]:
    """{category: (K,) singular_values / sqrt(N_style)}: each coefficient's RMS over the style
    garments the model was fitted on (floored at 1e-6 m)."""
    return {c: np.maximum(m.singular_values / math.sqrt(max(index.counts["style"][c], 1)), 1e-6)
            for c, m in pca_models.items()}


class CoarseDataset(torch.utils.data.Dataset):
    """(fine item, view) samples of one split. ``dataset[i]`` is a dict: ``input`` (5, S, S)
    float32 (:func:`~garverse.models.coarse.coarse_input`, augmented when ``augment.enabled``),
    ``class_id`` int64, ``alpha`` (K,) float32 target coefficients (0 beyond the category's K_c),
    ``sample`` int64 index.

    Each view is reduced once to the :class:`~garverse.models.coarse.CoarseSource` that every
    moved box samples from (exactly :func:`coarse_input` when not augmented).

    Attributes:
        categories, item_indices, view_dirs: per sample, which fine item and view.
        vertices_coarse: per sample, M_C's (V, 3) float64 vertices (world, m) when kept, else empty.
    """

    def __init__(self, sources: Sequence[CoarseSource], boxes: Sequence[CropBox], categories: Sequence[str],
                 alphas: np.ndarray, input_size: int, augment: CoarseAugment, seed: int,
                 item_indices: Sequence[int] = (), view_dirs: Sequence[str] = (),
                 vertices_coarse: Sequence[np.ndarray] = ()):
        self.sources, self.boxes = list(sources), list(boxes)
        self.categories = list(categories)
        self.class_ids = torch.tensor([category_spec(c).class_id for c in self.categories], dtype=torch.int64)
        self.alphas = torch.as_tensor(np.asarray(alphas, dtype=np.float32))
        self.input_size, self.augment, self.seed = int(input_size), augment, int(seed)
        self.item_indices, self.view_dirs = list(item_indices), list(view_dirs)
        self.vertices_coarse = list(vertices_coarse)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.sources)

    def set_epoch(self, epoch: int) -> None:
        """Augmentations of the coming draws follow (seed, epoch, sample)."""
        self.epoch = int(epoch)

    def __getitem__(self, i: int) -> dict:
        box = self.boxes[i]
        aug = self.augment
        if not aug.enabled:
            x = sample_source(self.sources[i], box, self.input_size)
        else:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            s = aug.box_shift
            box = box.moved(rng.uniform(-s, s), rng.uniform(-s, s), rng.uniform(*aug.box_scale))
            x = augment_channels(sample_source(self.sources[i], box, self.input_size), aug, rng)
        return {"input": x, "class_id": self.class_ids[i], "alpha": self.alphas[i],
                "sample": torch.tensor(i, dtype=torch.int64)}


def mirror_channels(x: torch.Tensor, negate: tuple[int, ...]) -> torch.Tensor:
    """A (C, H, W) crop mirrored left-right (a copy), with the channels ``negate`` (those holding a
    camera-frame x) negated: the normal estimator's and the implicit surface's mirror augmentation
    (``train.normals.mirror_normal_sample``, ``train.implicit.mirror_implicit_sample``)."""
    out = torch.flip(x, dims=(-1,))
    out[list(negate)] *= -1.0
    return out


def augment_channels(x: torch.Tensor, aug: CoarseAugment, rng: np.random.Generator) -> torch.Tensor:
    """Colour jitter and noise on the RGB channels and one-pixel mask morphology of a
    (5, S, S) input, drawn from ``rng`` (values stay in the input's ranges)."""
    x = x.clone()
    c = x[:3] * 0.5 + 0.5  # [0, 1] colours
    c = c * rng.uniform(*aug.brightness)
    mean = c.mean()
    c = (c - mean) * rng.uniform(*aug.contrast) + mean
    lum = (c * torch.tensor([0.299, 0.587, 0.114])[:, None, None]).sum(0, keepdim=True)
    c = lum + (c - lum) * rng.uniform(*aug.saturation)
    if aug.noise_std > 0:
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        c = c + aug.noise_std * torch.randn(c.shape, generator=gen)
    x[:3] = (c.clamp(0.0, 1.0) - 0.5) * 2.0
    if rng.uniform() < aug.mask_morph_prob:
        m = x[3:5][None]
        x[3:5] = (F.max_pool2d(m, 3, 1, 1) if rng.uniform() < 0.5 else -F.max_pool2d(-m, 3, 1, 1))[0]
    return x


def load_coarse_dataset(index: SynthIndex, split: Literal["train", "test"], pca_models: Mapping[str, GarmentPCA],
                        model_config: CoarseEstimatorConfig, augment: CoarseAugment, seed: int,
                        keep_vertices: bool = False) -> CoarseDataset:
    """Samples of ``split`` of every category of ``pca_models``; ``ValueError`` when a fine item
    has no render views. A view whose amodal mask is empty is skipped (logged)."""
    size, K = model_config.input_size, model_config.num_coefficients
    sources, boxes, cats, alphas, items, views, verts = [], [], [], [], [], [], []
    for cat, pca in pca_models.items():
        for i in getattr(index.split[cat], split):
            item = index.read_item("fine", cat, i)
            if not item.views:
                raise ValueError(f"{index.item_dir('fine', cat, i)}: fine item has no render views "
                                 "(synthesised with renders_per_sample = 0?)")
            alpha = np.zeros(K, dtype=np.float64)
            alpha[:pca.num_components] = pca.encode(item.garment_coarse_tpose.vertices)
            for v in item.views:
                view = read_render_view(index.item_dir("fine", cat, i) / v)
                try:
                    box = crop_box(view.mask_amodal, model_config.crop_margin)
                except ValueError:
                    log.warning("%s: empty amodal mask, view skipped", index.item_dir("fine", cat, i) / v)
                    continue
                sources.append(coarse_source(view.image, view.mask_visible, view.mask_amodal, box, size,
                                             augment.reach))
                boxes.append(box)
                cats.append(cat)
                alphas.append(alpha)
                items.append(i)
                views.append(v)
                if keep_vertices:
                    verts.append(item.garment_coarse_tpose.vertices)
    return CoarseDataset(sources, boxes, cats, np.reshape(alphas, (-1, K)), size, augment, seed, items, views, verts)


def _per_sample(model: CoarseEstimator, class_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) vertex counts V_c and (B, K) coefficient scales (0 beyond K_c) of each sample's category."""
    cfg = model.config
    num_v = torch.zeros(class_ids.shape[0], dtype=torch.float32, device=class_ids.device)
    scale = torch.zeros(class_ids.shape[0], cfg.num_coefficients, device=class_ids.device)
    for cat, v in zip(cfg.categories, cfg.num_vertices):
        rows = class_ids == category_spec(cat).class_id
        s = model.pca[cat].coefficient_scale
        num_v[rows] = float(v)
        scale[rows, :s.shape[0]] = s
    return num_v, scale


def coarse_loss(model: CoarseEstimator, batch: Mapping[str, torch.Tensor], coefficient_weight: float = 0.0
                ) -> torch.Tensor:
    """Batch mean of ``1e6 * ||alpha - alpha*||^2 / V_c`` (the decoded per-vertex mean squared
    distance, mm²; module docstring) plus ``coefficient_weight`` x the standardised coefficient
    MSE over the category's K_c coefficients."""
    alpha = model(batch["input"], batch["class_id"])
    diff = alpha - batch["alpha"]
    num_v, scale = _per_sample(model, batch["class_id"])
    loss = (diff.square().sum(dim=1) / num_v).mean() * 1e6
    if coefficient_weight > 0:
        valid = scale > 0
        z = torch.where(valid, diff / scale.clamp_min(1e-12), torch.zeros_like(diff))
        loss = loss + coefficient_weight * (z.square().sum(dim=1) / valid.sum(dim=1)).mean()
    return loss


def vertex_loss_reference(model: CoarseEstimator, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Slow reference of :func:`coarse_loss`'s vertex term: decode both garments and average the
    squared per-vertex distances (mm²)."""
    alpha = model(batch["input"], batch["class_id"])
    out = []
    for b in range(alpha.shape[0]):
        cat = next(c for c in model.config.categories if category_spec(c).class_id == int(batch["class_id"][b]))
        d = model.decode(alpha[b:b + 1], cat) - model.decode(batch["alpha"][b:b + 1], cat)
        out.append(d.square().sum(-1).mean() * 1e6)
    return torch.stack(out).mean()


@torch.no_grad()
def coarse_metrics(model: CoarseEstimator, dataset: CoarseDataset, batch_size: int = 16) -> dict[str, float]:
    """Mean per-vertex Euclidean error (mm) over the dataset's samples (each sample's error is the
    mean over its V vertices of ``||G(alpha)_v - M_C,v||``), for the prediction
    (``vertex_error_mm``), the mean garment (``mean_garment_error_mm``) and the PCA floor
    G(alpha*) (``pca_floor_mm``). Needs ``keep_vertices``."""
    if len(dataset.vertices_coarse) != len(dataset):
        raise ValueError("coarse_metrics needs a dataset loaded with keep_vertices=True")
    errors = {"vertex_error_mm": [], "mean_garment_error_mm": [], "pca_floor_mm": []}
    device = next(model.parameters()).device
    for start in range(0, len(dataset), batch_size):
        idx = list(range(start, min(start + batch_size, len(dataset))))
        samples = [dataset[i] for i in idx]
        x = torch.stack([s["input"] for s in samples])
        cid = torch.stack([s["class_id"] for s in samples])
        pred = model(x.to(device), cid.to(device)).cpu()
        for j, i in enumerate(idx):
            cat = dataset.categories[i]
            gt = torch.as_tensor(dataset.vertices_coarse[i])
            for key, a in (("vertex_error_mm", pred[j]), ("mean_garment_error_mm", torch.zeros_like(pred[j])),
                           ("pca_floor_mm", dataset.alphas[i])):
                g = model.decode(a[None].to(device), cat)[0].cpu().double()
                errors[key].append(float((g - gt).norm(dim=-1).mean()) * 1000.0)
    return {k: float(np.mean(v)) for k, v in errors.items()}


@dataclass(frozen=True)
class CoarseData:
    """What :func:`prepare_coarse_training` read: the datasets, the PCA models and the model config."""

    index: SynthIndex
    pca_models: Mapping[str, GarmentPCA]
    coefficient_scales: Mapping[str, np.ndarray]
    model_config: CoarseEstimatorConfig
    train_set: CoarseDataset
    val_set: CoarseDataset


def prepare_coarse_training(data_dir: str | os.PathLike, config: CoarseTrainConfig) -> CoarseData:
    """Read the synthesis at ``data_dir`` into training and validation sets (``ValueError`` naming
    what is missing: the directory, its manifest, a category, a PCA model, render views)."""
    data_dir = Path(data_dir)
    index, categories = open_synthesis(data_dir, config.categories)
    categories = sorted(categories, key=lambda c: category_spec(c).class_id)
    pca_models = load_pca_models(index, categories)
    scales = coefficient_scales(index, pca_models)
    model_config = config.model.with_pca_models(pca_models)
    seed = config.train.seed
    train_set = load_coarse_dataset(index, "train", pca_models, model_config, config.augment, seed)
    val_set = load_coarse_dataset(index, "test", pca_models, model_config,
                                  dataclasses.replace(config.augment, enabled=False), seed, keep_vertices=True)
    if len(train_set) == 0:
        raise ValueError(f"{data_dir}: no training samples (train split empty or without usable views)")
    return CoarseData(index, pca_models, scales, model_config, train_set, val_set)


def build_coarse_estimator(data: CoarseData, seed: int) -> CoarseEstimator:
    """A freshly initialised (seeded) estimator carrying ``data``'s PCA models."""
    seed_everything(seed)
    model = CoarseEstimator(data.model_config)
    model.set_pca_models(data.pca_models, data.coefficient_scales)
    return model


def train_coarse(data_dir: str | os.PathLike, out_dir: str | os.PathLike, config: CoarseTrainConfig,
                 command: str | None = None, resume: bool = False) -> TrainResult:
    """Train the coarse estimator on the synthesis at ``data_dir``; writes ``out_dir`` (see
    :func:`garverse.train.loop.train`; the model is ``coarse_estimator.safetensors``, loaded by
    :func:`garverse.models.coarse.load_coarse_estimator`). Bad input raises ``ValueError``
    before anything is written."""
    check_out_dir(out_dir, resume)
    data = prepare_coarse_training(data_dir, config)
    model = build_coarse_estimator(data, config.train.seed)
    counts = {"train_samples": len(data.train_set), "val_samples": len(data.val_set),
              "categories": list(data.model_config.categories)}
    log.info("coarse estimator: %d train / %d val samples of %s", counts["train_samples"], counts["val_samples"],
             ", ".join(counts["categories"]))
    metadata = {"command": command, "data": str(Path(data_dir).resolve()), **counts,
                "coarse_config": dataclass_to_dict(config)}
    extra = {"inputs": {"data": str(data_dir)}, "coarse_config": dataclass_to_dict(config), "data_counts": counts}
    loss_fn = functools.partial(coarse_loss, coefficient_weight=config.coefficient_weight)
    metrics_fn = functools.partial(coarse_metrics, batch_size=config.train.batch_size)
    return train(model, data.train_set, data.val_set, loss_fn, config.train, out_dir, data.model_config,
                 metrics_fn=metrics_fn, metadata=metadata, manifest_extra=extra, name=CHECKPOINT_NAME,
                 loss_label="per-vertex mean squared distance [mm²]", resume=resume)
