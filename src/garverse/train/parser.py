"""Training the garment parser (``vision.parser``) on real labelled photos: the Clothing Co-Parsing
copy in ``shared/data/ccp`` (``garverse train parser --data DIR``).

Data: ``images/<id>.jpg``, ``labels/<id>.png`` (CCP label ids 0..58), ``labels.json`` and
``split.json`` (``train`` to train, ``val`` to validate). CCP labels map to the parser's classes
(:func:`ccp_class_lut`): the five garment categories as ``labels.json`` ``garverse_categories``
lists them, ``skin``, ``hair``, footwear (boots, clogs, flats, heels, loafers, pumps, sandals,
shoes, sneakers, wedges, socks), every other accessory as ``other``, ``null`` as background; the
``unclear`` labels (bodysuit, romper, tights, stockings, underwear) are ignored.

Sample framing: the labelled person's box (every non-null label) framed by
``vision.parser.person_frame``, as inference frames a detected person; augmentation
(:class:`ParserAugment`, seeded by (seed, epoch, sample)) moves, scales, rotates and mirrors the
frame, and imitates what users send: greyscale copies, colour casts, brightness / contrast /
saturation changes, blur, noise and JPEG artefacts.

Loss (:func:`parser_loss`): class-weighted cross-entropy (weights ``(median_freq / freq_c)^p``
over the training labels, ``p`` = :attr:`ParserTrainConfig.class_weight_power`, Eigen & Fergus
ICCV 2015's median frequency balancing softened) plus ``dice_weight`` x (1 - mean soft Dice over
the classes present in the batch), which targets the IoU we report.
Metrics (:func:`parser_metrics`): per-class IoU on the val split at the network's resolution, their
mean over the garment classes, and the IoU of the union of garments.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from torch.nn import functional as F

from garverse.io.config_dict import dataclass_to_dict
from garverse.vision.parser import (GARMENT_CLASSES, IGNORE_LABEL, PAD_RGB, PARSER_CLASSES, GarmentParser, ParserConfig,
                                    crop_affine, normalise_rgb, person_frame)
from garverse.train.loop import BASE, SMOKE, LrSchedule, TrainConfig, TrainResult, check_out_dir, seed_everything, train

log = logging.getLogger(__name__)

#: Name of the trained model's checkpoint in the output directory.
CHECKPOINT_NAME = "garment_parser"
#: CCP label names that are footwear (and socks, worn on the feet).
FOOTWEAR_NAMES = ("boots", "clogs", "flats", "heels", "loafers", "pumps", "sandals", "shoes", "sneakers",
                  "wedges", "socks")


@dataclass(frozen=True)
class ParserAugment:
    """Seeded augmentation; every factor is drawn uniformly from its (low, high) range.

    Attributes:
        enabled: augment at all (off for validation).
        frame_scale: factor on the framed crop's side (> 1: the person smaller in the crop).
        frame_shift: the crop centre moves by up to this fraction of its side, in x and in y.
        rotation_deg: in-plane rotation range.
        mirror_prob: left-right mirror (the classes have no sides).
        greyscale_prob: a greyscale copy (users send them; sleeves were lost on one by GrabCut).
        colour_cast: per-channel gain range (white balance, tinted light).
        brightness / contrast / saturation: colour jitter ranges.
        blur_prob: Gaussian blur of sigma in ``blur_sigma`` (focus, motion, small photos).
        noise_std: up to this Gaussian pixel noise (in 0..255 units).
        jpeg_prob: re-encode as JPEG of quality in ``jpeg_quality``.
        cut_head_prob: the photo cut off above a line ``cut_head_at`` (fractions of the labelled
            person's height from its top: across the neck and shoulders), as users' photos cropped
            at the shoulders are; half of these keep the whole person's frame (the rows above the
            line are then padding, as when ``garverse body`` makes room for the cut-off head,
            ``recon.body_stage.person_box``), half are framed on what is left.
        hide_face_prob: a flat grey box (a phone, a hand) over the head, rows ``hide_face_at`` of the
            person's height, as wide as the head's labelled pixels there; its pixels are ignored by
            the loss.
    """

    enabled: bool = True
    frame_scale: tuple[float, float] = (0.85, 1.4)
    frame_shift: float = 0.08
    rotation_deg: float = 8.0
    mirror_prob: float = 0.5
    greyscale_prob: float = 0.15
    colour_cast: tuple[float, float] = (0.85, 1.15)
    brightness: tuple[float, float] = (0.65, 1.35)
    contrast: tuple[float, float] = (0.7, 1.3)
    saturation: tuple[float, float] = (0.6, 1.4)
    blur_prob: float = 0.15
    blur_sigma: tuple[float, float] = (0.5, 1.5)
    noise_std: float = 6.0
    jpeg_prob: float = 0.3
    jpeg_quality: tuple[int, int] = (25, 85)
    cut_head_prob: float = 0.0
    cut_head_at: tuple[float, float] = (0.10, 0.22)
    hide_face_prob: float = 0.0
    hide_face_at: tuple[float, float] = (0.02, 0.13)


#: The default augmentation plus people cut off at the shoulders and faces hidden (issue 11: users'
#: photos; detection finds such people since ``vision.roi_pose``): ``garverse train parser
#: --cut-head-augment``. Not in the ship preset: the shipped parser for heads cut off by the frame
#: (``vision.parser.SHIPPED_PARSER_CUT_HEAD``) is the shipped one fine-tuned with it (docs/parser.md).
CUT_AND_HIDDEN = ParserAugment(cut_head_prob=0.2, hide_face_prob=0.1)


def cut_or_hide(rgb: np.ndarray, labels: np.ndarray, box: Sequence[float], aug: ParserAugment,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]:
    """The photo (and labels) with the head cut off or hidden (``aug.cut_head_prob`` /
    ``aug.hide_face_prob``) and the person box to frame: the labelled ``box`` or, for half the cut
    photos, the labelled box of what is left. Always draws the same number of random values."""
    u_cut, u_at, u_frame, u_hide, u_hat = rng.random(5)
    x0, y0, x1, y1 = box
    height = y1 - y0
    if u_cut < aug.cut_head_prob:
        lo, hi = aug.cut_head_at
        row = int(round(y0 + (lo + (hi - lo) * u_at) * height))
        rgb, labels = rgb.copy(), labels.copy()
        rgb[:max(row, 0)] = PAD_RGB
        labels[:max(row, 0)] = 0
        if u_frame < 0.5:
            box = labelled_box(labels)
        return rgb, labels, tuple(map(float, box))
    if u_hide < aug.hide_face_prob:
        lo, hi = aug.hide_face_at
        r0 = int(round(y0 + lo * height))
        r1 = int(round(y0 + (lo + (hi - lo) * (0.5 + 0.5 * u_hat)) * height))
        head = labels[max(r0, 0):max(r1, 0)] != 0
        cols = np.nonzero(head.any(0))[0]
        if len(cols):
            rgb, labels = rgb.copy(), labels.copy()
            rgb[max(r0, 0):max(r1, 0), cols.min():cols.max() + 1] = 60
            labels[max(r0, 0):max(r1, 0), cols.min():cols.max() + 1] = IGNORE_LABEL
    return rgb, labels, tuple(map(float, box))


@dataclass(frozen=True)
class ParserTrainConfig:
    """A garment-parser training run: the loop's config, the architecture, augmentation, loss."""

    train: TrainConfig = field(default_factory=lambda: PARSER_SHIP_LOOP)
    model: ParserConfig = field(default_factory=ParserConfig)
    augment: ParserAugment = field(default_factory=ParserAugment)
    class_weight_power: float = 0.5
    """Exponent of the median-frequency class weights (0: unweighted)."""
    dice_weight: float = 0.5
    presence_weight: float = 0.3
    """Weight of the image-level presence loss (binary cross-entropy of
    ``ParserConfig.image_head``'s logits against :func:`presence_targets`), EncNet's semantic
    encoding loss (Zhang et al. CVPR 2018, who weigh it 0.2); unused without the head."""
    limit_train: int | None = None
    """Train on the first N training photos only (None: all)."""
    limit_val: int | None = None

    def __post_init__(self) -> None:
        if self.class_weight_power < 0 or self.dice_weight < 0 or self.presence_weight < 0:
            raise ValueError("class_weight_power, dice_weight and presence_weight must be >= 0")


#: The from-scratch run's loop (preset ``scratch``, the parser shipped in sessions 7-12): 6,000 steps
#: of 8 crops (about 59 epochs of CCP train; ~0.9 s a step on one thread of this project's 2-core
#: machines, so ~1.5 h); docs/training.md.
PARSER_SHIP_LOOP = dataclasses.replace(BASE, steps=6000, batch_size=8, learning_rate=2e-3, weight_decay=1e-5,
                                       log_every=50, val_every=1000, checkpoint_every=500,
                                       schedule=LrSchedule("cosine", warmup_steps=300, final_factor=0.02))
#: The shipped parser's loop (preset ``ship``, with the pose network's maps): 3,000 steps, ~1.2 s a
#: step at 384 x 256 (the pose network runs on every crop), so ~1 h; docs/parser.md, sessions 13, 20.
PARSER_POSE_LOOP = dataclasses.replace(PARSER_SHIP_LOOP, steps=3000)
_SHIP_NET = ParserConfig(widths=(16, 24, 48, 96, 160), decoder_width=64)
#: Presets: ``smoke`` (a few steps of a tiny network on a few photos: tests), ``ship`` (the shipped
#: parser since session 20: the network at 384 x 256 with the pose network's body-part maps,
#: ``vision.pose_features``, and the image-level head, ``ParserConfig.image_head``) and ``scratch``
#: (the network at 320 x 224 without either, from the photos alone: the parser of sessions 7-12,
#: which the shipped cut-head parser was fine-tuned from). The parser of sessions 13-19 was ``ship``
#: at 320 x 224 without the head (docs/parser.md).
PARSER_PRESETS: dict[str, ParserTrainConfig] = {
    "smoke": ParserTrainConfig(train=SMOKE, model=ParserConfig(64, 64, widths=(8, 8, 8, 8, 8), blocks=(1, 1, 1, 1),
                                                               expansion=2, decoder_width=8),
                               limit_train=6, limit_val=3),
    "ship": ParserTrainConfig(train=PARSER_POSE_LOOP, model=dataclasses.replace(
        _SHIP_NET, input_height=384, input_width=256, pose_features=True, image_head=True)),
    "scratch": ParserTrainConfig(model=_SHIP_NET),
}


class CCPReadError(ValueError):
    """The CCP directory is missing or incomplete."""


@dataclass(frozen=True)
class CCPData:
    """The CCP copy's metadata: label names, category lists and split."""

    root: Path
    label_names: dict[int, str]
    categories: dict[str, tuple[int, ...]]
    split: dict[str, tuple[str, ...]]


def read_ccp(root: str | os.PathLike) -> CCPData:
    """``labels.json`` and ``split.json`` of a CCP copy (README in ``shared/data/ccp``)."""
    root = Path(root)
    try:
        meta = json.loads((root / "labels.json").read_text())
        split = json.loads((root / "split.json").read_text())
        names = {int(k): v for k, v in meta.items() if k.isdigit()}
        cats = {c: tuple(int(i) for i in v) for c, v in meta["garverse_categories"].items()}
        sp = {k: tuple(split[k]) for k in ("train", "val")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CCPReadError(f"{root}: not a CCP copy (labels.json / split.json: {exc})") from exc
    missing = [c for c in GARMENT_CLASSES + ("unclear",) if c not in cats]
    if missing:
        raise CCPReadError(f"{root}/labels.json: garverse_categories lacks {missing}")
    return CCPData(root, names, cats, sp)


def ccp_class_lut(data: CCPData) -> np.ndarray:
    """(256,) uint8: CCP label id -> parser class index (:data:`PARSER_CLASSES`) or IGNORE_LABEL."""
    lut = np.full(256, IGNORE_LABEL, np.uint8)
    idx = {c: i for i, c in enumerate(PARSER_CLASSES)}
    for lid, name in data.label_names.items():
        if lid == 0:
            lut[lid] = idx["background"]
        elif name == "skin":
            lut[lid] = idx["skin"]
        elif name == "hair":
            lut[lid] = idx["hair"]
        elif name in FOOTWEAR_NAMES:
            lut[lid] = idx["footwear"]
        else:
            lut[lid] = idx["other"]
    for cat in GARMENT_CLASSES:
        lut[list(data.categories[cat])] = idx[cat]
    lut[list(data.categories["unclear"])] = IGNORE_LABEL
    return lut


def labelled_box(labels: np.ndarray) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) box of a label image's non-background pixels (the person)."""
    ys, xs = np.nonzero(labels != 0)
    if not len(ys):
        h, w = labels.shape
        return 0.0, 0.0, float(w), float(h)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def _photometric(rgb: np.ndarray, aug: ParserAugment, rng: np.random.Generator) -> np.ndarray:
    import cv2

    x = rgb.astype(np.float32)
    if rng.random() < aug.greyscale_prob:
        x = np.repeat(x @ np.float32([0.299, 0.587, 0.114])[:, None], 3, axis=2)
    else:
        x *= rng.uniform(*aug.colour_cast, size=3).astype(np.float32)
        grey = x @ np.float32([0.299, 0.587, 0.114])
        x = grey[..., None] + rng.uniform(*aug.saturation) * (x - grey[..., None])
    x *= rng.uniform(*aug.brightness)
    mean = x.mean()
    x = mean + rng.uniform(*aug.contrast) * (x - mean)
    if rng.random() < aug.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(*aug.blur_sigma))
    if aug.noise_std > 0:
        x += rng.normal(0.0, rng.uniform(0, aug.noise_std), x.shape).astype(np.float32)
    out = np.clip(x, 0, 255).astype(np.uint8)
    if rng.random() < aug.jpeg_prob:
        q = int(rng.integers(aug.jpeg_quality[0], aug.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def frame_sample(rgb: np.ndarray, labels: np.ndarray | None, frame: Sequence[float], out_hw: tuple[int, int],
                 rotation_deg: float = 0.0, mirror: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Crop ``frame`` (x0, y0, x1, y1) of ``rgb`` (and ``labels``, nearest) to ``out_hw``, rotated
    about the frame's centre and optionally mirrored; outside the photo: :data:`PAD_RGB` and
    background."""
    import cv2

    a = np.vstack([crop_affine(frame, out_hw), [0, 0, 1]])
    oh, ow = out_hw
    if rotation_deg or mirror:
        c = ((ow - 1) / 2, (oh - 1) / 2)
        r = np.vstack([cv2.getRotationMatrix2D(c, rotation_deg, 1.0), [0, 0, 1]])
        if mirror:
            r = np.array([[-1, 0, ow - 1], [0, 1, 0], [0, 0, 1]], float) @ r
        a = r @ a
    m = a[:2]
    img = cv2.warpAffine(rgb, m, (ow, oh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=PAD_RGB)
    lab = None
    if labels is not None:
        lab = cv2.warpAffine(labels, m, (ow, oh), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0)
    return img, lab


class ParserDataset(torch.utils.data.Dataset):
    """CCP photos as parser samples ``{"image": (3, H, W) float32, "labels": (H, W) int64}``,
    augmented (seeded by (seed, epoch, index)) when ``augment.enabled``."""

    def __init__(self, images: Sequence[np.ndarray], labels: Sequence[np.ndarray], model: ParserConfig,
                 augment: ParserAugment, seed: int = 0):
        self.images, self.labels = list(images), list(labels)
        self.model, self.augment, self.seed, self.epoch = model, augment, seed, 0
        self.boxes = [labelled_box(lab) for lab in self.labels]

    def __len__(self) -> int:
        return len(self.images)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, i: int) -> dict:
        out_hw = (self.model.input_height, self.model.input_width)
        frame = person_frame(self.boxes[i], out_hw[0] / out_hw[1])
        aug = self.augment
        rgb, labels = self.images[i], self.labels[i]
        rot, mirror = 0.0, False
        if aug.enabled:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            if aug.cut_head_prob > 0 or aug.hide_face_prob > 0:
                # its own stream, so the other draws stay those of runs without it
                rgb, labels, box = cut_or_hide(rgb, labels, self.boxes[i], aug,
                                               np.random.default_rng([self.seed, self.epoch, i, 1]))
                frame = person_frame(box, out_hw[0] / out_hw[1])
            x0, y0, x1, y1 = frame
            s = rng.uniform(*aug.frame_scale)
            cx = (x0 + x1) / 2 + rng.uniform(-1, 1) * aug.frame_shift * (x1 - x0)
            cy = (y0 + y1) / 2 + rng.uniform(-1, 1) * aug.frame_shift * (y1 - y0)
            hw, hh = s * (x1 - x0) / 2, s * (y1 - y0) / 2
            frame = (cx - hw, cy - hh, cx + hw, cy + hh)
            rot = rng.uniform(-aug.rotation_deg, aug.rotation_deg)
            mirror = bool(rng.random() < aug.mirror_prob)
        if self.model.pose_features:
            # the square about the frame (the pose network's view), augmented as a whole; the
            # parser's crop is its central columns (vision.pose_features)
            from garverse.vision.pose_features import central_columns, pose_maps, square_frame

            h, w = out_hw
            img, lab = frame_sample(rgb, labels, square_frame(frame), (h, h), rot, mirror)
            if aug.enabled:
                img = _photometric(img, aug, rng)
            maps = pose_maps(img)
            cols = central_columns(h, w)
            img, lab = np.ascontiguousarray(img[:, cols]), np.ascontiguousarray(lab[:, cols])
            return {"image": normalise_rgb(img), "labels": torch.from_numpy(lab.astype(np.int64)),
                    **{f"pose_{k}": torch.from_numpy(v) for k, v in maps.items()}}
        img, lab = frame_sample(rgb, labels, frame, out_hw, rot, mirror)
        if aug.enabled:
            img = _photometric(img, aug, rng)
        return {"image": normalise_rgb(img), "labels": torch.from_numpy(lab.astype(np.int64))}


def load_ccp_split(data: CCPData, split: str, limit: int | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(images, parser-class label maps) of a split, in the split's order."""
    from PIL import Image

    lut = ccp_class_lut(data)
    ids = data.split[split][:limit] if limit is not None else data.split[split]
    images, labels = [], []
    for pid in ids:
        ip, lp = data.root / "images" / f"{pid}.jpg", data.root / "labels" / f"{pid}.png"
        try:
            rgb = np.asarray(Image.open(ip).convert("RGB"))
            lab = np.asarray(Image.open(lp))
        except OSError as exc:
            raise CCPReadError(f"{data.root}: photo {pid}: {exc}") from exc
        if lab.shape != rgb.shape[:2]:
            raise CCPReadError(f"{lp}: label size {lab.shape} differs from the photo's {rgb.shape[:2]}")
        images.append(rgb)
        labels.append(lut[lab])
    return images, labels


def load_synth_views(root: str | os.PathLike, split: str = "train") -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(images, parser-class label maps) of every render view of a synthesis's ``split`` fine
    samples (``garverse synth``): render label 1 (the anny body) -> skin, 2 (the target garment)
    -> its category, 3+ (the companion garment) -> the category's companion."""
    from garverse.core.categories import category_spec
    from garverse.io.records import read_png_file
    from garverse.io.synth_items import read_item_record, read_synth_index

    index = read_synth_index(root)
    idx = {c: i for i, c in enumerate(PARSER_CLASSES)}
    images, labels = [], []
    for cat in index.categories:
        spec = category_spec(cat)
        lut = np.full(256, idx["other"], np.uint8)
        lut[0], lut[1], lut[2] = idx["background"], idx["skin"], idx[cat]
        if spec.companion is not None:
            lut[3:] = idx[spec.companion]
        for i in getattr(index.split[cat], split):
            d = index.item_dir("fine", cat, i)
            for view in read_item_record(d, "fine").get("renders", []):
                v = d / view["dir"]
                images.append(read_png_file(v / view["files"]["image"], 3))
                labels.append(lut[read_png_file(v / view["files"]["labels"], 1)])
    if not images:
        raise ValueError(f"{root}: no render views in the {split} split")
    return images, labels


def class_weights(labels: Sequence[np.ndarray], power: float) -> torch.Tensor:
    """(C,) median-frequency weights ``(median_c f_c / f_c)^power`` over the labelled pixels."""
    counts = np.zeros(len(PARSER_CLASSES))
    for lab in labels:
        counts += np.bincount(lab[lab != IGNORE_LABEL].ravel(), minlength=len(PARSER_CLASSES))[:len(PARSER_CLASSES)]
    freq = counts / max(counts.sum(), 1)
    freq = np.where(freq > 0, freq, freq[freq > 0].min() if (freq > 0).any() else 1.0)
    return torch.tensor((np.median(freq) / freq) ** power, dtype=torch.float32)


#: A class is present in a crop (:func:`presence_targets`) when it covers at least this fraction of
#: the crop's labelled person pixels (every label but background and ignored): garment slivers
#: below it (a top's collar under a coat) are no garment a reader would name.
PRESENCE_TARGET_MIN_FRACTION = 0.01


def presence_targets(labels: torch.Tensor, num_classes: int = len(PARSER_CLASSES)) -> torch.Tensor:
    """(B, C) float 0/1: which classes each (B, H, W) label crop holds (:data:`PRESENCE_TARGET_MIN_FRACTION`
    of its person pixels; background: any background pixel)."""
    b = labels.shape[0]
    flat = labels.reshape(b, -1).long()
    counts = torch.zeros(b, num_classes + 1, dtype=torch.float32)
    counts.scatter_add_(1, flat.clamp_max(num_classes), torch.ones_like(flat, dtype=torch.float32))
    counts = counts[:, :num_classes]  # the last column gathered the ignored pixels
    person = counts[:, 1:].sum(1, keepdim=True)
    out = (counts >= PRESENCE_TARGET_MIN_FRACTION * person.clamp_min(1.0)) & (counts > 0)
    out[:, 0] = counts[:, 0] > 0
    return out.float()


def parser_outputs(model: GarmentParser, batch: Mapping[str, torch.Tensor]
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The model's (pixel logits, presence logits or None) of a collated batch
    (``GarmentParser.logits_and_presence``), with its pose maps (the ``pose_<key>`` entries of
    :class:`ParserDataset` samples) when it has them."""
    pose = {k[5:]: v for k, v in batch.items() if k.startswith("pose_")}
    return model.logits_and_presence(batch["image"], pose if pose else None)


def parser_loss(model: GarmentParser, batch: Mapping[str, torch.Tensor], weights: torch.Tensor,
                dice_weight: float, presence_weight: float = 0.0) -> torch.Tensor:
    """Weighted cross-entropy + ``dice_weight`` x (1 - mean soft Dice of the batch's classes)
    [+ ``presence_weight`` x the presence head's binary cross-entropy, with ``image_head``]."""
    logits, presence = parser_outputs(model, batch)
    target = batch["labels"]
    ce = F.cross_entropy(logits, target, weight=weights.to(logits), ignore_index=IGNORE_LABEL)
    if presence is not None and presence_weight > 0:
        ce = ce + presence_weight * F.binary_cross_entropy_with_logits(
            presence, presence_targets(target, logits.shape[1]).to(presence))
    if dice_weight == 0:
        return ce
    valid = (target != IGNORE_LABEL).unsqueeze(1)
    prob = logits.softmax(1) * valid
    onehot = F.one_hot(target.clamp_max(logits.shape[1] - 1), logits.shape[1]).permute(0, 3, 1, 2) * valid
    inter = (prob * onehot).sum((0, 2, 3))
    denom = prob.sum((0, 2, 3)) + onehot.sum((0, 2, 3))
    present = onehot.sum((0, 2, 3)) > 0
    dice = (2 * inter[present] + 1.0) / (denom[present] + 1.0)
    return ce + dice_weight * (1.0 - dice.mean())


def confusion(pred: np.ndarray, target: np.ndarray, num_classes: int = len(PARSER_CLASSES)) -> np.ndarray:
    """(C, C) counts [target, predicted] over the non-ignored pixels."""
    keep = target != IGNORE_LABEL
    return np.bincount(target[keep].astype(np.int64) * num_classes + pred[keep], minlength=num_classes ** 2
                       ).reshape(num_classes, num_classes)


def iou_from_confusion(conf: np.ndarray) -> dict[str, float]:
    """Per-class IoU (classes absent from both prediction and labels left out), their mean over the
    garment classes and the IoU of the union of garment classes."""
    tp = np.diag(conf).astype(float)
    union = conf.sum(0) + conf.sum(1) - tp
    out = {f"iou_{c}": float(tp[i] / union[i]) for i, c in enumerate(PARSER_CLASSES) if union[i]}
    g = [PARSER_CLASSES.index(c) for c in GARMENT_CLASSES]
    present = [out[f"iou_{c}"] for c in GARMENT_CLASSES if f"iou_{c}" in out]
    out["miou_garments"] = float(np.mean(present)) if present else 0.0
    inter = conf[np.ix_(g, g)].sum()
    union_g = conf[g].sum() + conf[:, g].sum() - inter
    out["iou_garment_union"] = float(inter / union_g) if union_g else 1.0
    return out


def parser_metrics(model: GarmentParser, dataset: ParserDataset, batch_size: int = 16) -> dict[str, float]:
    """IoUs (:func:`iou_from_confusion`) over ``dataset`` at the network's resolution."""
    from torch.utils.data import default_collate

    conf = np.zeros((len(PARSER_CLASSES),) * 2, np.int64)
    g = [PARSER_CLASSES.index(c) for c in GARMENT_CLASSES]
    right = total = 0
    for start in range(0, len(dataset), batch_size):
        batch = default_collate([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
        logits, presence = parser_outputs(model, batch)
        pred = logits.argmax(1).numpy()
        for p, lab in zip(pred, batch["labels"].numpy()):
            conf += confusion(p, lab)
        if presence is not None:
            hit = (presence[:, g] > 0) == (presence_targets(batch["labels"], logits.shape[1])[:, g] > 0.5)
            right, total = right + int(hit.sum()), total + hit.numel()
    out = iou_from_confusion(conf)
    if total:
        out["presence_accuracy"] = right / total
    return out


def train_parser(data_dir: str | os.PathLike, out_dir: str | os.PathLike, config: ParserTrainConfig,
                 command: str | None = None, resume: bool = False,
                 synthetic: str | os.PathLike | None = None, init: str | os.PathLike | None = None) -> TrainResult:
    """Train the parser on CCP at ``data_dir`` (plus, with ``synthetic``, the render views of a
    synthesis's train split: :func:`load_synth_views`); writes ``out_dir``
    (``garverse.train.loop.train``; the model is ``garment_parser.safetensors``, loaded by
    ``vision.parser.load_parser``); ``init``: start from that parser's weights (fine-tuning).
    Validation is on CCP val only. Bad input raises
    ``ValueError`` before anything is written."""
    check_out_dir(out_dir, resume)
    data = read_ccp(data_dir)
    tr_img, tr_lab = load_ccp_split(data, "train", config.limit_train)
    n_synth = 0
    if synthetic is not None:
        s_img, s_lab = load_synth_views(synthetic, "train")
        tr_img, tr_lab, n_synth = tr_img + s_img, tr_lab + s_lab, len(s_img)
    va_img, va_lab = load_ccp_split(data, "val", config.limit_val)
    weights = class_weights(tr_lab, config.class_weight_power)
    seed_everything(config.train.seed)
    model = GarmentParser(config.model)
    if init is not None:  # fine-tune: start from a trained parser of the same architecture
        from garverse.vision.parser import load_parser

        start = load_parser(init)
        if start.config != config.model:
            raise ValueError(f"--init {init}: a parser of another architecture than the preset's")
        model.load_state_dict(start.model.state_dict())
    train_set = ParserDataset(tr_img, tr_lab, config.model, config.augment, config.train.seed)
    val_set = ParserDataset(va_img, va_lab, config.model, dataclasses.replace(config.augment, enabled=False))
    counts = {"train_photos": len(tr_img) - n_synth, "val_photos": len(va_img),
              "parameters": int(sum(p.numel() for p in model.parameters())), "synthetic_views": n_synth}
    log.info("garment parser: %d train / %d val photos, %d parameters, %d synthetic views", *counts.values())
    metadata = {"command": command, "data": str(Path(data_dir).resolve()),
                "synthetic": None if synthetic is None else str(Path(synthetic).resolve()),
                "init": None if init is None else str(Path(init).resolve()), **counts,
                "classes": list(PARSER_CLASSES), "class_weights": weights.tolist(),
                "parser_config": dataclass_to_dict(config)}
    extra = {"inputs": {"data": str(data_dir), "synthetic": None if synthetic is None else str(synthetic)},
             "parser_config": dataclass_to_dict(config), "data_counts": counts}
    loss_fn = functools.partial(parser_loss, weights=weights, dice_weight=config.dice_weight,
                                presence_weight=config.presence_weight)
    metrics_fn = functools.partial(parser_metrics, batch_size=config.train.batch_size)
    return train(model, train_set, val_set, loss_fn, config.train, out_dir, config.model, metrics_fn=metrics_fn,
                 metadata=metadata, manifest_extra=extra, name=CHECKPOINT_NAME,
                 loss_label="weighted cross-entropy + Dice" + (" + presence" if config.model.image_head else ""),
                 resume=resume)
