"""Garment normal estimation (paper §4.3's normal estimator): from a crop of the photo and the
garment's masks, the garment's **front and back normal maps** in the camera frame, the input of the
pixel-aligned implicit fine surface (issue 9).

**Input**: exactly the coarse estimator's (:func:`garverse.models.coarse.coarse_input`): the square
crop around the garment's amodal mask, channels R, G, B in [-1, 1], the visible mask, the amodal
mask; ``input_size`` px square.

**Output** (:class:`NormalEstimator`): (B, 6, S, S): the unit normals of the garment's nearest
surface along each pixel ray (front layer, turned toward the camera: n_z < 0) and of its farthest
surface (back layer, turned away: n_z > 0), OpenCV camera frame (x right, y down, z forward), as a
render view's ``normals_garment_front`` / ``normals_garment_back`` (docs/data_contract.md). They are
meaningful where the amodal mask is set; elsewhere the network's output is arbitrary (unit length).
The sign convention is enforced by construction: the network predicts unconstrained 3-vectors; the
front's z is mapped to ``-softplus`` and the back's to ``+softplus`` before normalising, so a front
normal always faces the camera.

**Network**: the garment parser's MobileNetV2-block U-Net (``vision.parser.MobileUNet``), 5 input
channels + CoordConv, 6 outputs. Why hand-written: no pretrained backbones can be downloaded and no
torchvision is installed; this one trains on a 2-core CPU (docs/training.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from garverse.models.coarse import DEFAULT_CROP_MARGIN, NUM_INPUT_CHANNELS
from garverse.vision.parser import MobileUNet

#: Output channels, in order.
OUTPUT_CHANNELS: tuple[str, ...] = ("front_x", "front_y", "front_z", "back_x", "back_y", "back_z")


@dataclass(frozen=True)
class NormalEstimatorConfig:
    """The network's shape and its input crop; saved in its checkpoint."""

    input_size: int = 160
    """Side of the square input crop (and of the predicted maps), pixels; a multiple of 32."""
    crop_margin: float = DEFAULT_CROP_MARGIN
    """Crop margin around the amodal box (as the coarse estimator's)."""
    widths: tuple[int, ...] = (16, 24, 40, 80, 128)
    blocks: tuple[int, ...] = (1, 2, 3, 2)
    expansion: int = 4
    decoder_width: int = 48
    coord_channels: bool = True

    def __post_init__(self) -> None:
        if self.input_size % 32:
            raise ValueError(f"input_size must be a multiple of 32, got {self.input_size}")
        if len(self.widths) != len(self.blocks) + 1:
            raise ValueError("widths must have one entry more than blocks (the stem)")


class NormalEstimator(nn.Module):
    """(B, 5, S, S) coarse-estimator input -> (B, 6, S, S) front and back unit normals (module docstring)."""

    def __init__(self, config: NormalEstimatorConfig = NormalEstimatorConfig()):
        super().__init__()
        self.config = config
        self.net = MobileUNet(NUM_INPUT_CHANNELS, len(OUTPUT_CHANNELS), config.widths, config.blocks,
                              config.expansion, config.decoder_width, config.coord_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raw = self.net(x)
        front = torch.cat([raw[:, 0:2], -F.softplus(raw[:, 2:3])], 1)
        back = torch.cat([raw[:, 3:5], F.softplus(raw[:, 5:6])], 1)
        return torch.cat([F.normalize(front, dim=1, eps=1e-6), F.normalize(back, dim=1, eps=1e-6)], 1)


def angular_error_deg(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between (..., 3, ...) unit normals along dim 1 (per pixel)."""
    cos = (F.normalize(pred, dim=1, eps=1e-9) * F.normalize(target, dim=1, eps=1e-9)).sum(1)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


class LoadedNormalEstimator(NamedTuple):
    model: NormalEstimator
    config: NormalEstimatorConfig
    metadata: dict


def load_normal_estimator(path: str | os.PathLike, device: str = "cpu") -> LoadedNormalEstimator:
    """The estimator of a ``garverse train normals`` checkpoint (no pickle), in eval mode."""
    from garverse.io.checkpoint import load_module

    model, config, meta = load_module(path, NormalEstimatorConfig, NormalEstimator, device)
    return LoadedNormalEstimator(model, config, meta)


#: The shipped normal estimator, relative to ``garverse/assets`` (``recon.fine.SHIPPED_FINE_MODELS``).
SHIPPED_ASSET = "normals/normal_estimator.safetensors"


def shipped_normal_estimator() -> Path:
    """Where the shipped normal estimator lives (:data:`SHIPPED_ASSET`, made as its
    ``provenance.json`` says; it may be absent from an install)."""
    from importlib import resources

    return Path(str(resources.files("garverse"))) / "assets" / SHIPPED_ASSET


def crop_maps_to_image(maps, box, image_hw: tuple[int, int]) -> np.ndarray:
    """(C, S, S) maps over the square crop ``box`` (``models.coarse.CropBox``, as
    ``models.coarse.sample_source`` samples it: map pixel k's centre at ``x0 + (k + 0.5) side / S``)
    -> (H, W, C) float32 in image pixels: each image pixel centre inside the box bilinearly sampled
    from the maps (edge values held at the border half-pixel), 0 outside the box."""
    h, w = image_hw
    m = torch.as_tensor(maps, dtype=torch.float32)
    out = np.zeros((h, w, m.shape[0]), np.float32)
    c0, c1 = max(0, int(np.floor(box.x0))), min(w, int(np.ceil(box.x0 + box.side)))
    r0, r1 = max(0, int(np.floor(box.y0))), min(h, int(np.ceil(box.y0 + box.side)))
    if c1 <= c0 or r1 <= r0:
        return out
    u = (np.arange(c0, c1) + 0.5 - box.x0) * (2.0 / box.side) - 1.0  # align_corners=False: +-1 = crop edges
    v = (np.arange(r0, r1) + 0.5 - box.y0) * (2.0 / box.side) - 1.0
    gu, gv = np.meshgrid(u, v, indexing="xy")
    grid = torch.as_tensor(np.stack([gu, gv], -1)[None], dtype=torch.float32)
    inside = (np.abs(gu) <= 1.0) & (np.abs(gv) <= 1.0)
    sampled = F.grid_sample(m[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    out[r0:r1, c0:c1] = np.where(inside[..., None], sampled.permute(1, 2, 0).numpy(), 0.0)
    return out


def predict_normal_maps(normal_model: LoadedNormalEstimator, rgb: np.ndarray, mask_visible: np.ndarray,
                    mask_amodal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((H, W, 3) front, (H, W, 3) back) float32 unit camera-frame normals of the garment in the
    photo's pixels from a loaded normal estimator (``models.normals.load_normal_estimator``): its
    crop (``coarse_input``) predicted and put back (:func:`crop_maps_to_image`), renormalised, 0
    off the amodal mask (as a render view's maps). The fine level's first step
    (``recon.fine``), and the implicit surface's training inputs when it trains on predicted normals
    (``train.implicit``)."""
    from garverse.models.coarse import coarse_input, crop_box

    model, cfg, _ = normal_model
    x = coarse_input(rgb, mask_visible, mask_amodal, cfg.input_size, cfg.crop_margin)
    with torch.no_grad():
        maps = model(x[None])[0]
    img = crop_maps_to_image(maps, crop_box(mask_amodal, cfg.crop_margin), mask_amodal.shape)
    out = []
    for part in (img[..., 0:3], img[..., 3:6]):
        n = part / np.maximum(np.linalg.norm(part, axis=-1, keepdims=True), 1e-6)
        out.append(np.where(mask_amodal[..., None], n, 0.0).astype(np.float32))
    return out[0], out[1]
