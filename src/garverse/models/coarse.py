"""The coarse garment estimator (paper §4.1): a CNN maps an image of a clothed person to the PCA
coefficients alpha of the garment category's statistical model G(alpha) = T_g + sum_k alpha_k U_k
(Eq. 4, :mod:`garverse.garment.pca`), i.e. to the T-posed coarse garment M_C.

**Input** (:func:`coarse_input`), the same on synthetic render views and on real photos: it reads
only the colour image and the target garment's visible and amodal masks (a render view's
``image`` / ``mask_visible`` / ``mask_amodal``; for a photo, ``garverse body``'s
``masks/<region>_visible.png`` / ``<region>_amodal.png`` with ``region =
category_spec(category).region``). Steps:

1. Crop box (:func:`crop_box`): the square centred on the amodal mask's bounding box (pixel (i, j)
   covers [i, i+1) x [j, j+1), docs/conventions.md), side = (longer box side) x (1 + 2 margin).
   It may reach outside the image.
2. Channels, in this order (:data:`INPUT_CHANNELS`): red, green, blue as ``(v / 255 - 0.5) * 2``
   (sRGB values as stored, in [-1, 1]); visible mask; amodal mask (1 on the garment, 0 off it).
   Outside the image every channel is 0 (mid grey, not garment).
3. Area pooling by the integer ``factor = max(1, floor(side / size))`` over f x f pixel blocks
   aligned to the image origin (anti-aliasing), then bilinear sampling of ``size x size`` pixel
   centres of the box (``grid_sample``, align_corners False, zero padding). Masks become
   fractional at their edges.

Result: float32 (5, size, size). Training augments (``garverse.train.coarse``) by moving the box
and jittering colours of exactly this pipeline (:func:`coarse_source` + :func:`sample_source`).

**Network** (:class:`CoarseEstimator`): a small ResNet (a stride-2 3x3 stem and stages of basic
residual blocks with GroupNorm, each stage after the first halving the resolution), global
average pooling, and one linear head per category, picked per sample by the category's class id
(docs/conventions.md "Categories"). A head outputs standardised coefficients ``z``; the model
returns ``alpha = z * coefficient_scale`` (the coefficient's spread in the style database), so a
zero head predicts the mean garment. The paper uses ResNet-50 blocks at 512 px on GPUs; this one
is sized for a 2-core CPU (docs/training.md gives its parameter count and step time).

**One file is the whole coarse model**: each category's PCA model rides in the module as buffers
(``pca.<category>.mean`` (V, 3), ``.components`` (K, 3V), ``.singular_values`` (K,),
``.explained_variance_ratio`` (K,), ``.coefficient_scale`` (K,), float32), so the checkpoint
``garverse.io.checkpoint`` writes from ``state_dict()`` holds the weights, the PCA models and the
config; :func:`load_coarse_estimator` gives them back.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from garverse.core.categories import Category, category_spec, validate_category
from garverse.garment.pca import NUM_COMPONENTS, GarmentPCA

#: Network input channels, in order (see the module docstring for their values).
INPUT_CHANNELS: tuple[str, ...] = ("red", "green", "blue", "mask_visible", "mask_amodal")
NUM_INPUT_CHANNELS = len(INPUT_CHANNELS)
#: Default crop margin on each side of the amodal box, as a fraction of its longer side.
DEFAULT_CROP_MARGIN = 0.15


@dataclass(frozen=True)
class CoarseEstimatorConfig:
    """Architecture of a :class:`CoarseEstimator` and the PCA models it carries.

    The last three fields describe the carried PCA models (one entry per category, in class-id
    order); :meth:`with_pca_models` fills them from the models.
    """

    input_size: int = 128
    """Side of the square network input, pixels (:func:`coarse_input`'s ``size``)."""
    crop_margin: float = DEFAULT_CROP_MARGIN
    """Margin added on each side of the amodal mask's box, as a fraction of its longer side."""
    widths: tuple[int, ...] = (32, 64, 128, 256)
    """Channels of the residual stages; every stage after the first halves the resolution."""
    blocks_per_stage: int = 1
    """Basic residual blocks (two 3x3 convolutions) per stage."""
    norm_groups: int = 8
    """GroupNorm groups (batch-size independent: CPU batches are small)."""
    num_coefficients: int = NUM_COMPONENTS
    """Width of the output (B, K): at least every carried PCA model's number of components; the
    coefficients a category's model lacks are 0."""
    categories: tuple[Category, ...] = ()
    """Categories with a head and a PCA model, in class-id order."""
    num_vertices: tuple[int, ...] = ()
    """Template vertices V of each category's PCA model."""
    num_components: tuple[int, ...] = ()
    """Components K_c <= ``num_coefficients`` of each category's PCA model."""

    def __post_init__(self) -> None:
        if self.input_size < 16:
            raise ValueError(f"input_size must be >= 16, got {self.input_size}")
        if self.crop_margin < 0:
            raise ValueError(f"crop_margin must be >= 0, got {self.crop_margin}")
        if not self.widths or min(self.widths) < 1 or self.blocks_per_stage < 1:
            raise ValueError("widths must be positive and non-empty, blocks_per_stage >= 1")
        if any(w % self.norm_groups for w in self.widths):
            raise ValueError(f"every width must be a multiple of norm_groups={self.norm_groups}: {self.widths}")
        if not 1 <= self.num_coefficients:
            raise ValueError(f"num_coefficients must be >= 1, got {self.num_coefficients}")
        if not len(self.categories) == len(self.num_vertices) == len(self.num_components):
            raise ValueError("categories, num_vertices and num_components must have one entry per category")
        for c in self.categories:
            validate_category(c)
        ids = [category_spec(c).class_id for c in self.categories]
        if ids != sorted(set(ids)):
            raise ValueError(f"categories must be distinct and in class-id order: {self.categories}")
        if any(not 1 <= k <= self.num_coefficients for k in self.num_components):
            raise ValueError(f"num_components {self.num_components} must be in [1, num_coefficients="
                             f"{self.num_coefficients}]")
        if any(v < 1 for v in self.num_vertices):
            raise ValueError(f"num_vertices must be positive: {self.num_vertices}")

    def with_pca_models(self, pca_models: Mapping[str, GarmentPCA]) -> "CoarseEstimatorConfig":
        """This architecture carrying ``pca_models`` ({category: model}); ``num_coefficients``
        becomes the largest number of components."""
        if not pca_models:
            raise ValueError("no PCA models given")
        cats = sorted(pca_models, key=lambda c: category_spec(c).class_id)
        return dataclasses.replace(
            self, categories=tuple(cats), num_vertices=tuple(pca_models[c].mean.shape[0] for c in cats),
            num_components=tuple(pca_models[c].num_components for c in cats),
            num_coefficients=max(pca_models[c].num_components for c in cats))


# --- input -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CropBox:
    """A square in image pixels: x (columns) in [x0, x0 + side), y (rows) in [y0, y0 + side);
    pixel (i, j) covers [i, i+1) x [j, j+1)."""

    x0: float
    y0: float
    side: float

    @property
    def centre(self) -> tuple[float, float]:
        return self.x0 + 0.5 * self.side, self.y0 + 0.5 * self.side

    def moved(self, dx: float, dy: float, scale: float) -> "CropBox":
        """The box with its centre moved by (dx, dy) sides and its side scaled by ``scale``."""
        cx, cy = self.centre
        side = self.side * scale
        return CropBox(cx + dx * self.side - 0.5 * side, cy + dy * self.side - 0.5 * side, side)


def crop_box(mask_amodal: np.ndarray, margin: float = DEFAULT_CROP_MARGIN) -> CropBox:
    """The square crop of (H, W) bool ``mask_amodal``: centred on its bounding box, side = longer
    box side x (1 + 2 margin). Raises ``ValueError`` on an empty mask."""
    m = np.asarray(mask_amodal)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        raise ValueError("the amodal garment mask is empty: no garment to crop")
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    side = max(r1 - r0, c1 - c0) * (1.0 + 2.0 * margin)
    return CropBox(0.5 * (c0 + c1) - 0.5 * side, 0.5 * (r0 + r1) - 0.5 * side, float(side))


def pool_factor(box: CropBox, size: int) -> int:
    """Area-pooling factor before sampling ``box`` at ``size`` px: max(1, floor(side / size))."""
    return max(1, int(box.side // size))


@dataclass(frozen=True, eq=False)
class CoarseSource:
    """Normalised input channels, area-pooled by ``factor``, over a window of the image.

    Attributes:
        channels: (5, h, w) float32 :data:`INPUT_CHANNELS` values; pooled pixel (i, j) of the window
            averages original pixels [f (x0 + i), f (x0 + i + 1)) x [f (y0 + j), f (y0 + j + 1)),
            0 outside the image.
        x0, y0: window origin, pooled pixels.
        factor: f.
    """

    channels: torch.Tensor
    x0: int
    y0: int
    factor: int


def _check_input(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray) -> None:
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    for name, m in (("mask_visible", mask_visible), ("mask_amodal", mask_amodal)):
        if m.shape != rgb.shape[:2] or m.dtype != np.bool_:
            raise ValueError(f"{name} must be bool {rgb.shape[:2]}, got {m.dtype} {m.shape}")


def coarse_source(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray, box: CropBox,
                  size: int, reach: float = 1.0) -> CoarseSource:
    """Channels of the window that holds ``box`` scaled by ``reach`` about its centre (plus the
    bilinear footprint), pooled by :func:`pool_factor` ``(box, size)``.

    Sampling any box inside that window from the source equals sampling it from the whole image
    (up to the float32 round-off of the grid coordinates, ~1e-7 window pixels); the training set
    keeps sources instead of whole views (``reach`` covers its box jitter).
    """
    _check_input(rgb, mask_visible, mask_amodal)
    return window_source(lambda src: np.concatenate(
        [np.moveaxis(rgb[src], -1, 0) * np.float32(2.0 / 255.0) - 1.0, mask_visible[src][None], mask_amodal[src][None]]),
        NUM_INPUT_CHANNELS, rgb.shape[:2], box, size, reach)


def window_source(read, num_channels: int, image_hw: tuple[int, int], box: CropBox, size: int,
                  reach: float = 1.0) -> CoarseSource:
    """The window of an image that holds ``box`` scaled by ``reach`` (plus the bilinear footprint),
    pooled by :func:`pool_factor` ``(box, size)``; ``read(slices)`` returns the (C, h, w) float32
    channels of the image region ``slices`` (rows, columns); outside the image they are 0. Any
    per-pixel maps of a view (the estimator's input, or a target such as normal maps) cropped
    through this and :func:`sample_source` with the same box line up pixel for pixel."""
    f = pool_factor(box, size)
    cx, cy = box.centre
    half = 0.5 * box.side * reach
    px0, py0 = math.floor((cx - half) / f) - 1, math.floor((cy - half) / f) - 1
    px1, py1 = math.ceil((cx + half) / f) + 1, math.ceil((cy + half) / f) + 1
    x0, y0, x1, y1 = px0 * f, py0 * f, px1 * f, py1 * f  # the window, original pixels
    h, w = image_hw
    window = np.zeros((num_channels, y1 - y0, x1 - x0), dtype=np.float32)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 > sx0 and sy1 > sy0:
        window[(slice(None), slice(sy0 - y0, sy1 - y0), slice(sx0 - x0, sx1 - x0))] = read(np.s_[sy0:sy1, sx0:sx1])
    channels = torch.from_numpy(window)
    if f > 1:
        channels = F.avg_pool2d(channels[None], f)[0]
    return CoarseSource(channels.contiguous(), px0, py0, f)


def sample_source(source: CoarseSource, box: CropBox, size: int) -> torch.Tensor:
    """(C, size, size) float32: the source bilinearly sampled at the ``size x size`` pixel centres
    of ``box`` (zero outside the source)."""
    f = source.factor
    _, h, w = source.channels.shape
    t = (torch.arange(size, dtype=torch.float64) + 0.5) * (box.side / size)
    gx = ((box.x0 + t) / f - source.x0) * (2.0 / w) - 1.0  # align_corners=False: -1 = left edge
    gy = ((box.y0 + t) / f - source.y0) * (2.0 / h) - 1.0
    grid = torch.stack(torch.broadcast_tensors(gx[None, :], gy[:, None]), dim=-1).to(torch.float32)
    return F.grid_sample(source.channels[None], grid[None], mode="bilinear", padding_mode="zeros",
                         align_corners=False)[0]


def coarse_input(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray, size: int,
                 margin: float = DEFAULT_CROP_MARGIN) -> torch.Tensor:
    """The estimator's input (module docstring): (5, size, size) float32 from an (H, W, 3) uint8
    sRGB image and the target garment's (H, W) bool visible and amodal masks.

    Pass the model's ``config.input_size`` and ``config.crop_margin``. Raises ``ValueError`` on
    mis-shaped arrays or an empty amodal mask.
    """
    box = crop_box(mask_amodal, margin)
    return sample_source(coarse_source(rgb, mask_visible, mask_amodal, box, size), box, size)


# --- network -----------------------------------------------------------------------------------


class _ResidualBlock(nn.Module):
    """Basic ResNet block: two 3x3 convolutions with GroupNorm, a projected shortcut when the
    shape changes; the second norm starts at 0 so the block starts as the identity."""

    def __init__(self, c_in: int, c_out: int, stride: int, groups: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(groups, c_out)
        nn.init.zeros_(self.norm2.weight)
        self.shortcut = nn.Identity() if stride == 1 and c_in == c_out else nn.Sequential(
            nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.GroupNorm(groups, c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class _CategoryPCA(nn.Module):
    """One category's PCA model as float32 buffers (saved in the state dict)."""

    def __init__(self, num_vertices: int, num_components: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(num_vertices, 3))
        self.register_buffer("components", torch.zeros(num_components, 3 * num_vertices))
        self.register_buffer("singular_values", torch.zeros(num_components))
        self.register_buffer("explained_variance_ratio", torch.zeros(num_components))
        self.register_buffer("coefficient_scale", torch.ones(num_components))


class CoarseEstimator(nn.Module):
    """Image crop -> PCA coefficients of the garment's category (see the module docstring)."""

    def __init__(self, config: CoarseEstimatorConfig):
        super().__init__()
        if not config.categories:
            raise ValueError("a CoarseEstimator needs at least one category "
                             "(CoarseEstimatorConfig.with_pca_models)")
        self.config = config
        g, w = config.norm_groups, config.widths
        self.stem = nn.Sequential(nn.Conv2d(NUM_INPUT_CHANNELS, w[0], 3, 2, 1, bias=False),
                                  nn.GroupNorm(g, w[0]), nn.ReLU())
        blocks, c_in = [], w[0]
        for i, c in enumerate(w):
            for b in range(config.blocks_per_stage):
                blocks.append(_ResidualBlock(c_in, c, 2 if i > 0 and b == 0 else 1, g))
                c_in = c
        self.stages = nn.Sequential(*blocks)
        self.heads = nn.ModuleDict()
        self.pca = nn.ModuleDict()
        for cat, v, k in zip(config.categories, config.num_vertices, config.num_components):
            head = nn.Linear(c_in, k)
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
            self.heads[cat] = head
            self.pca[cat] = _CategoryPCA(v, k)

    @property
    def num_coefficients(self) -> int:
        return self.config.num_coefficients

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 5, S, S) inputs -> (B, widths[-1]) pooled features."""
        return self.stages(self.stem(x)).mean(dim=(2, 3))

    def forward(self, x: torch.Tensor, class_ids: torch.Tensor) -> torch.Tensor:
        """(B, 5, S, S) :func:`coarse_input` stacks and (B,) int class ids -> (B, K) coefficients
        alpha in the PCA model's units (metres; ``K = num_coefficients``, entries beyond the
        category's K_c are 0). ``ValueError`` for a class id without a head."""
        if x.ndim != 4 or x.shape[1] != NUM_INPUT_CHANNELS:
            raise ValueError(f"expected (B, {NUM_INPUT_CHANNELS}, S, S) inputs, got {tuple(x.shape)}")
        class_ids = torch.as_tensor(class_ids, device=x.device).long().reshape(-1)
        if class_ids.shape[0] != x.shape[0]:
            raise ValueError(f"{x.shape[0]} inputs but {class_ids.shape[0]} class ids")
        known = {category_spec(c).class_id: c for c in self.config.categories}
        unknown = sorted(set(class_ids.tolist()) - set(known))
        if unknown:
            raise ValueError(f"class ids {unknown} have no head (this model has {list(self.config.categories)})")
        feats = self.features(x)
        out = feats.new_zeros(x.shape[0], self.num_coefficients)
        for cid, cat in known.items():
            rows = torch.nonzero(class_ids == cid).reshape(-1)
            if rows.numel():
                z = self.heads[cat](feats[rows])
                out[rows, :z.shape[1]] = z * self.pca[cat].coefficient_scale
        return out

    def set_pca_models(self, pca_models: Mapping[str, GarmentPCA],
                       coefficient_scales: Mapping[str, np.ndarray] | None = None) -> None:
        """Copy the PCA models (and each category's (K_c,) coefficient scale, default: ones) into
        the buffers; shapes must match the config."""
        for cat in self.config.categories:
            if cat not in pca_models:
                raise ValueError(f"no PCA model given for {cat}")
            m, buf = pca_models[cat], self.pca[cat]
            if m.mean.shape != buf.mean.shape or m.components.shape != buf.components.shape:
                raise ValueError(f"{cat}: PCA model of shape {m.mean.shape} / {m.components.shape}, the "
                                 f"estimator expects {tuple(buf.mean.shape)} / {tuple(buf.components.shape)}")
            scale = np.ones(m.num_components) if coefficient_scales is None else coefficient_scales[cat]
            with torch.no_grad():
                for name, value in (("mean", m.mean), ("components", m.components),
                                    ("singular_values", m.singular_values),
                                    ("explained_variance_ratio", m.explained_variance_ratio),
                                    ("coefficient_scale", scale)):
                    getattr(buf, name).copy_(torch.as_tensor(np.asarray(value, dtype=np.float64)))

    def pca_models(self) -> dict[str, GarmentPCA]:
        """The carried PCA models ({category: GarmentPCA}, float64 copies of the float32 buffers)."""
        out = {}
        for cat in self.config.categories:
            b = self.pca[cat]
            arrays = [getattr(b, n).detach().cpu().double().numpy() for n in
                      ("mean", "components", "singular_values", "explained_variance_ratio")]
            out[cat] = GarmentPCA(cat, *arrays)
        return out

    def decode(self, alpha: torch.Tensor, category: str) -> torch.Tensor:
        """(B, K) coefficients of ``category`` -> (B, V, 3) garments G(alpha) (Eq. 4), world frame,
        metres, rest pose (differentiable, float32)."""
        b = self.pca[validate_category(category)]
        k = b.components.shape[0]
        return b.mean + (alpha[:, :k] @ b.components).reshape(alpha.shape[0], *b.mean.shape)


def num_parameters(model: nn.Module) -> int:
    """Trainable parameters (PCA buffers not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def class_ids_of(categories) -> torch.Tensor:
    """(B,) int64 class ids of category names."""
    return torch.tensor([category_spec(c).class_id for c in categories], dtype=torch.int64)


class LoadedCoarseEstimator(NamedTuple):
    """What :func:`load_coarse_estimator` returns (unpacks as ``model, config, pca_models``)."""

    model: CoarseEstimator
    """In eval mode, on the requested device."""
    config: CoarseEstimatorConfig
    pca_models: dict[str, GarmentPCA]
    """{category: the PCA model its head's coefficients decode with}."""


def shipped_coarse_estimator() -> Path | None:
    """The shipped coarse estimator (``assets/coarse/coarse_estimator.safetensors``, made as its
    ``provenance.json`` says), or None when this install has none."""
    from importlib import resources

    path = Path(str(resources.files("garverse"))) / "assets" / "coarse" / "coarse_estimator.safetensors"
    return path if path.is_file() else None


#: The buffers of each category's PCA model that a shipped estimator leaves to the shipped
#: statistical models (``assets/pca/<category>.npz``); its metadata ``external_pca`` holds each
#: file's SHA-256, so the estimator never decodes with a basis other than the one it was shipped with.
EXTERNAL_PCA_BUFFERS = ("mean", "components")


def file_sha256(path: str | os.PathLike) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def strip_pca(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The state dict without the PCA models' large buffers (:data:`EXTERNAL_PCA_BUFFERS`)."""
    return {k: v for k, v in state_dict.items()
            if not (k.startswith("pca.") and k.rsplit(".", 1)[-1] in EXTERNAL_PCA_BUFFERS)}


def load_coarse_estimator(path: str | os.PathLike, device: str = "cpu",
                          pca_dir: str | os.PathLike | None = None) -> LoadedCoarseEstimator:
    """A trained coarse estimator from one checkpoint (``garverse train coarse``'s
    ``coarse_estimator.safetensors``, or the shipped one of ``scripts/ship_coarse.py``): the
    network, its config and its PCA models.

    A checkpoint whose metadata names ``external_pca`` ({category: SHA-256}) carries its PCA means
    and components in ``pca_dir`` (default: the shipped ``assets/pca``) instead; each file must
    have the recorded digest. Raises ``garverse.io.checkpoint.CheckpointError`` (a ``ValueError``)
    naming the file when it is missing, damaged, not a coarse estimator, or its PCA files differ."""
    from garverse.garment.pca import shipped_pca_dir
    from garverse.io.checkpoint import CheckpointError, build_module, load_checkpoint

    state_dict, config, metadata = load_checkpoint(path, CoarseEstimatorConfig, device)
    external = metadata.get("external_pca") or {}
    if external:
        directory = Path(pca_dir) if pca_dir is not None else shipped_pca_dir()
        if sorted(external) != sorted(config.categories):
            raise CheckpointError(f"{path}: external_pca names {sorted(external)}, the model has "
                                  f"{sorted(config.categories)}")
        state_dict = dict(state_dict)
        for cat, digest in external.items():
            f = directory / f"{cat}.npz"
            if not f.is_file() or file_sha256(f) != digest:
                raise CheckpointError(f"{path}: needs the PCA model {f} with SHA-256 {digest[:12]}..., "
                                      f"{'which differs' if f.is_file() else 'which is missing'}")
            m = GarmentPCA.load(f)
            state_dict[f"pca.{cat}.mean"] = torch.as_tensor(m.mean, dtype=torch.float32, device=device)
            state_dict[f"pca.{cat}.components"] = torch.as_tensor(m.components, dtype=torch.float32, device=device)
    model = build_module(path, state_dict, config, CoarseEstimator, device)
    return LoadedCoarseEstimator(model, config, model.pca_models())
