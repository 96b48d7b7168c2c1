"""Training the garment normal estimator (``models.normals``) on a synthesis's render views.

Data (through ``garverse.io`` only): one sample per (fine item, render view) of a split, every
category of the synthesis; ``train`` trains, ``test`` validates. Input: the coarse estimator's crop
(``models.coarse.coarse_input``); targets: the view's ``normals_garment_front`` and
``normals_garment_back`` cropped through the *same* box and sampling (``models.coarse.window_source``
+ ``sample_source``), with the amodal mask sampled alike as the per-pixel weight (fractional at the
garment's edge, where the bilinear sampling mixes in empty pixels, so edge pixels count less).

Loss (:func:`normal_loss`): over the weighted garment pixels, for each layer, ``(1 - cos)`` between
predicted and target normals plus their L1 distance (the ICON / PIFuHD normal nets use L1 plus a
perceptual term; with no pretrained VGG here, the cosine term stands in for direction). Metrics
(:func:`normal_metrics`): the mean angular error in degrees of the front and the back layer over
the pixels where the sampled amodal mask is >= 0.99 (fully inside the garment), and the same for a
constant prediction (the mean target normal per layer) as the reference.

Augmentation (train split, seeded by (seed, epoch, sample)): the crop box moved and scaled (targets
follow, so geometry stays aligned) and the colour jitter, noise and mask morphology of the coarse
estimator (``train.coarse.augment_channels``), and with probability ``mirror_probability`` a mirror
image (:func:`mirror_normal_sample`): input and targets flipped left-right and the normals' camera x
negated. Mirroring the crop is the reflection of the scene in the plane through the camera centre
and the crop's centre column; taking it as x -> -x in the camera frame neglects that plane's tilt
(the crop centre's angle off the optical axis, a few degrees for a person the camera looks at).
Why: the shipped estimator without it ended with train loss 1.29 against val 1.44 (1,600 views).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping

import numpy as np
import torch

from garverse.io.config_dict import dataclass_to_dict
from garverse.io.synth_items import SynthIndex
from garverse.models.coarse import CoarseSource, CropBox, coarse_source, sample_source, window_source
from garverse.models.normals import NormalEstimator, NormalEstimatorConfig, angular_error_deg
from garverse.train.coarse import CoarseAugment, augment_channels, mirror_channels
from garverse.train.fine_data import cropped_views, open_synthesis, split_items
from garverse.train.loop import SHIP, SMOKE, TrainConfig, TrainResult, check_out_dir, seed_everything, train

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "normal_estimator"
#: Target channels, in order: the two layers' normals and the amodal weight.
TARGET_CHANNELS = 7
#: A pixel counts in the metrics when its sampled amodal weight is at least this.
FULL_PIXEL = 0.99


@dataclass(frozen=True)
class NormalTrainConfig:
    """A normal-estimator training run: the loop's config, the architecture, the augmentation."""

    train: TrainConfig = field(default_factory=lambda: dataclasses.replace(SHIP, steps=6000, batch_size=8))
    model: NormalEstimatorConfig = field(default_factory=NormalEstimatorConfig)
    augment: CoarseAugment = field(default_factory=CoarseAugment)
    l1_weight: float = 1.0
    """Weight of the L1 term beside (1 - cos)."""
    mirror_probability: float = 0.0
    """Chance of a mirrored training sample (:func:`mirror_normal_sample`): off in the ship preset,
    for the reason ``train.implicit.ImplicitTrainConfig.mirror_probability`` gives."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.mirror_probability <= 1.0:
            raise ValueError(f"mirror_probability must be in [0, 1], got {self.mirror_probability}")


#: ``smoke``: a few steps of a tiny network (tests); ``ship``: the run to ship (docs/training.md).
NORMAL_PRESETS: dict[str, NormalTrainConfig] = {
    "smoke": NormalTrainConfig(train=SMOKE, model=NormalEstimatorConfig(input_size=64, widths=(8, 8, 16, 24, 32),
                                                                       decoder_width=16),
                               mirror_probability=0.5),  # the mirror's code path under test
    "ship": NormalTrainConfig(),
}


#: Target channels holding a camera-frame x (front x, back x), negated by a mirror.
X_TARGET_CHANNELS = (0, 3)


def mirror_normal_sample(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The mirror image of a (input (C, S, S), target (7, S, S)) sample: every channel flipped
    left-right, the two normal layers' x negated (module docstring)."""
    return mirror_channels(x, ()), mirror_channels(y, X_TARGET_CHANNELS)


class NormalDataset(torch.utils.data.Dataset):
    """``dataset[i]``: ``input`` (5, S, S), ``target`` (7, S, S) (front xyz, back xyz, weight),
    ``sample`` index. Each view is reduced once to the two windows every moved box samples from."""

    def __init__(self, inputs: list[CoarseSource], targets: list[CoarseSource], boxes: list[CropBox],
                 input_size: int, augment: CoarseAugment, seed: int, names: list[str],
                 mirror_probability: float = 0.0):
        self.inputs, self.targets, self.boxes = inputs, targets, boxes
        self.input_size, self.augment, self.seed, self.names = int(input_size), augment, int(seed), names
        self.mirror_probability = float(mirror_probability)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.inputs)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getitem__(self, i: int) -> dict:
        box, aug = self.boxes[i], self.augment
        rng = None
        if aug.enabled:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            s = aug.box_shift
            box = box.moved(rng.uniform(-s, s), rng.uniform(-s, s), rng.uniform(*aug.box_scale))
        x = sample_source(self.inputs[i], box, self.input_size)
        y = sample_source(self.targets[i], box, self.input_size)
        if rng is not None:
            x = augment_channels(x, aug, rng)
            if rng.uniform() < self.mirror_probability:
                x, y = mirror_normal_sample(x, y)
        return {"input": x, "target": y, "sample": torch.tensor(i, dtype=torch.int64)}


def load_normal_dataset(index: SynthIndex, split: Literal["train", "test"], config: NormalEstimatorConfig,
                        augment: CoarseAugment, seed: int, mirror_probability: float = 0.0) -> NormalDataset:
    """Samples of ``split`` of every category of the synthesis (views with an empty amodal mask
    skipped); mirrored with ``mirror_probability`` when ``augment`` is enabled."""
    inputs, targets, boxes, names = [], [], [], []
    size = config.input_size
    for cat, i, item_dir, item in split_items(index, split):
        for v, view, box in cropped_views(item_dir, item.views, config.crop_margin):
            inputs.append(coarse_source(view.image, view.mask_visible, view.mask_amodal, box, size, augment.reach))
            maps = np.concatenate([np.moveaxis(view.normals_garment_front, -1, 0),
                                   np.moveaxis(view.normals_garment_back, -1, 0),
                                   view.mask_amodal[None]]).astype(np.float32)
            targets.append(window_source(lambda src, maps=maps: maps[(slice(None),) + src], TARGET_CHANNELS,
                                         view.mask_amodal.shape, box, size, augment.reach))
            boxes.append(box)
            names.append(f"{cat}/{i:05d}/{v}")
    return NormalDataset(inputs, targets, boxes, size, augment, seed, names, mirror_probability)


def normal_loss(model: NormalEstimator, batch: Mapping[str, torch.Tensor], l1_weight: float = 1.0) -> torch.Tensor:
    """Weighted mean over garment pixels of (1 - cos) + ``l1_weight`` * L1, summed over both layers."""
    pred, target = model(batch["input"]), batch["target"]
    weight = target[:, 6]
    total = weight.sum().clamp_min(1.0)
    loss = pred.new_zeros(())
    for k in (0, 3):
        p, t = pred[:, k:k + 3], target[:, k:k + 3]
        t_unit = torch.nn.functional.normalize(t, dim=1, eps=1e-9)
        cos = (p * t_unit).sum(1)
        l1 = (p - t_unit).abs().sum(1)
        loss = loss + ((1.0 - cos + l1_weight * l1) * weight).sum() / total
    return loss


def normal_metrics(model: NormalEstimator, dataset: NormalDataset, batch_size: int = 16) -> dict[str, float]:
    """Mean angular error (deg) per layer over fully-garment pixels, and a constant prediction's."""
    errs = {"front": [], "back": []}
    targets = {"front": [], "back": []}
    for start in range(0, len(dataset), batch_size):
        batch = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        x = torch.stack([b["input"] for b in batch])
        y = torch.stack([b["target"] for b in batch])
        pred = model(x)
        full = y[:, 6] >= FULL_PIXEL
        for name, k in (("front", 0), ("back", 3)):
            errs[name].append(angular_error_deg(pred[:, k:k + 3], y[:, k:k + 3])[full])
            targets[name].append(y[:, k:k + 3].permute(0, 2, 3, 1)[full])
    out = {}
    for name in errs:
        e = torch.cat(errs[name])
        t = torch.nn.functional.normalize(torch.cat(targets[name]), dim=1)
        mean_normal = torch.nn.functional.normalize(t.mean(0, keepdim=True), dim=1)
        const = torch.rad2deg(torch.arccos((t * mean_normal).sum(1).clamp(-1, 1)))
        out[f"{name}_angle_deg"] = float(e.mean()) if e.numel() else float("nan")
        out[f"{name}_constant_angle_deg"] = float(const.mean()) if const.numel() else float("nan")
    return out


def train_normals(data_dir: str | os.PathLike, out_dir: str | os.PathLike, config: NormalTrainConfig,
                  command: str | None = None, resume: bool = False) -> TrainResult:
    """Train the normal estimator on the synthesis at ``data_dir``; writes ``out_dir``
    (``normal_estimator.safetensors``, loaded by ``models.normals.load_normal_estimator``). Bad
    input raises ``ValueError`` before anything is written."""
    check_out_dir(out_dir, resume)
    data_dir = Path(data_dir)
    index, _ = open_synthesis(data_dir)
    seed = config.train.seed
    train_set = load_normal_dataset(index, "train", config.model, config.augment, seed, config.mirror_probability)
    val_set = load_normal_dataset(index, "test", config.model, dataclasses.replace(config.augment, enabled=False),
                                  seed)
    if len(train_set) == 0:
        raise ValueError(f"{data_dir}: no training samples (train split empty or without usable views)")
    seed_everything(seed)
    model = NormalEstimator(config.model)
    counts = {"train_samples": len(train_set), "val_samples": len(val_set), "categories": list(index.categories)}
    log.info("normal estimator: %d train / %d val samples", len(train_set), len(val_set))
    metadata = {"command": command, "data": str(data_dir.resolve()), **counts,
                "normal_config": dataclass_to_dict(config)}
    extra = {"inputs": {"data": str(data_dir)}, "normal_config": dataclass_to_dict(config), "data_counts": counts}
    loss_fn = functools.partial(normal_loss, l1_weight=config.l1_weight)
    metrics_fn = functools.partial(normal_metrics, batch_size=config.train.batch_size)
    return train(model, train_set, val_set, loss_fn, config.train, out_dir, config.model, metrics_fn=metrics_fn,
                 metadata=metadata, manifest_extra=extra, name=CHECKPOINT_NAME,
                 loss_label="(1 - cos) + L1 over garment pixels, both layers", resume=resume)
