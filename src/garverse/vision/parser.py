"""The garment parser: a small encoder-decoder segmentation network in plain torch, trained from
scratch on CPU on real labelled photos (CCP, ``garverse train parser``), that labels every pixel of a
person crop with one of :data:`PARSER_CLASSES`.

Why hand-written: no torchvision or segmentation library is installed, and no pretrained weights
can be downloaded; the network is small enough (about 0.5 M parameters) to train here in under
two hours and to run in well under 0.5 s per photo on two cores.

Architecture (MobileNetV2-style inverted residual blocks, Sandler et al. CVPR 2018, in a U-Net,
Ronneberger et al. MICCAI 2015): a stride-2 stem, four encoder stages at strides 4, 8, 16 and 32,
a context block of dilated depthwise convolutions at stride 32, and a decoder that upsamples by 2
and adds the projected skip connection at each stride down to 4; logits at stride 4 are upsampled
bilinearly to the input size (and, at inference, to the photo's size). Two extra input channels
hold the normalised pixel coordinates (CoordConv, Liu et al. NeurIPS 2018): a person crop is framed
the same way in training and inference, so where a pixel lies in it is informative (hair high,
shoes low).

Input framing: :func:`person_frame` (the person's box grown by :data:`FRAME_MARGIN`, widened or
heightened to the network's aspect ratio).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

#: The parser's classes, in label order (label value = index).
PARSER_CLASSES: tuple[str, ...] = ("background", "skin", "hair", "top", "coat", "pant", "skirt", "dress",
                                   "footwear", "other")
#: Label value of pixels that are neither counted nor penalised (CCP's ``unclear`` labels).
IGNORE_LABEL = 255
#: Garment classes, which are also our garment categories.
GARMENT_CLASSES: tuple[str, ...] = ("top", "coat", "pant", "skirt", "dress")
#: Colours of the label map PNG's legend (RGB), by class.
CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "background": (0, 0, 0), "skin": (240, 190, 160), "hair": (90, 50, 20), "top": (255, 40, 160),
    "coat": (250, 170, 30), "pant": (40, 120, 255), "skirt": (40, 220, 220), "dress": (150, 255, 40),
    "footwear": (120, 120, 120), "other": (160, 60, 255)}
#: Grey that pads a frame reaching past the photo (training and inference alike).
PAD_RGB = (124, 116, 104)
#: The person's box is grown by this fraction of its height on each side before framing.
FRAME_MARGIN = 0.06
#: ImageNet-style normalisation of the RGB input (statistics of natural photos).
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ParserConfig:
    """The network's shape; saved in its checkpoint (``garverse.io.checkpoint``)."""

    input_height: int = 320
    input_width: int = 224
    """Input size (H, W) of the person crop (portrait, 10:7: a standing person's box)."""
    widths: tuple[int, ...] = (16, 24, 40, 80, 128)
    """Channels of the stem (stride 2) and of the stages at strides 4, 8, 16, 32."""
    blocks: tuple[int, ...] = (1, 2, 3, 2)
    """Inverted residual blocks per stage (strides 4, 8, 16, 32)."""
    expansion: int = 4
    """Inverted residual expansion factor."""
    decoder_width: int = 48
    """Channels of the decoder."""
    coord_channels: bool = True
    """Append the normalised (x, y) pixel coordinates to the RGB input."""
    num_classes: int = len(PARSER_CLASSES)
    pose_features: bool = False
    """Add the pose network's body-part maps (``vision.pose_features``) to the encoder's stages at
    strides 4, 8 and 16 (each through a learned 1x1 convolution). Needs a portrait input."""
    image_head: bool = False
    """An image-level head on the stride-32 context features (EncNet's context encoding, Zhang et
    al. CVPR 2018): their global average gates the features' channels (squeeze-and-excitation, the
    whole crop's evidence reaching every pixel) and predicts which classes the crop holds (one
    logit per class, trained with :attr:`garverse.train.parser.ParserTrainConfig.presence_weight`)."""

    def __post_init__(self) -> None:
        if len(self.widths) != len(self.blocks) + 1:
            raise ValueError("widths must have one entry more than blocks (the stem)")
        if self.input_height % 32 or self.input_width % 32:
            raise ValueError("input_height and input_width must be multiples of 32")
        if self.num_classes != len(PARSER_CLASSES):
            raise ValueError(f"num_classes must be {len(PARSER_CLASSES)} (PARSER_CLASSES)")
        if self.pose_features and (self.input_height < self.input_width or len(self.widths) < 4):
            raise ValueError("pose_features needs a portrait input (input_height >= input_width) and "
                             "stages at strides 4, 8 and 16")


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1, dilation: int = 1,
             act: bool = True) -> nn.Sequential:
    pad = dilation * (k // 2)
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, groups=groups, bias=False),
                               nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    """1x1 expand -> 3x3 depthwise (stride, dilation) -> 1x1 project; residual when shapes match."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int, dilation: int = 1):
        super().__init__()
        hidden = cin * expansion
        self.body = nn.Sequential(_conv_bn(cin, hidden, 1), _conv_bn(hidden, hidden, 3, stride, hidden, dilation),
                                  _conv_bn(hidden, cout, 1, act=False))
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(x)
        return x + y if self.residual else y


class MobileUNet(nn.Module):
    """(B, in_channels, H, W) -> (B, out_channels, H, W): the parser's encoder-decoder (module
    docstring), shared by the other dense predictors (``models.normals``). H and W multiples of 32."""

    def __init__(self, in_channels: int, out_channels: int, widths: Sequence[int], blocks: Sequence[int],
                 expansion: int, decoder_width: int, coord_channels: bool):
        super().__init__()
        w, e = tuple(widths), expansion
        if len(w) != len(blocks) + 1:
            raise ValueError("widths must have one entry more than blocks (the stem)")
        self.coord_channels = coord_channels
        cin = in_channels + (2 if coord_channels else 0)
        self.stem = _conv_bn(cin, w[0], 3, 2)
        self.stages = nn.ModuleList()
        for i, n in enumerate(blocks):
            stage = [InvertedResidual(w[i], w[i + 1], 2, e)]
            stage += [InvertedResidual(w[i + 1], w[i + 1], 1, e) for _ in range(n - 1)]
            self.stages.append(nn.Sequential(*stage))
        # context at stride 32: dilated depthwise blocks widen the receptive field over the whole crop
        self.context = nn.Sequential(InvertedResidual(w[-1], w[-1], 1, e, 2), InvertedResidual(w[-1], w[-1], 1, e, 4))
        d = decoder_width
        self.lateral = nn.ModuleList([_conv_bn(c, d, 1) for c in w[1:]])
        self.fuse = nn.ModuleList([nn.Sequential(_conv_bn(d, d, 3, groups=d), _conv_bn(d, d, 1))
                                   for _ in w[1:-1]])
        self.head = nn.Conv2d(d, out_channels, 1)

    def encode(self, x: torch.Tensor, extra: Sequence[torch.Tensor | None] | None = None) -> list[torch.Tensor]:
        """The encoder's features at strides 4, 8, 16 and 32 (the last after the context block);
        ``extra[i]``, when given, is added to the output of encoder stage i (stride 2^(i + 2))."""
        if self.coord_channels:
            b, _, h, w_ = x.shape
            ys = torch.linspace(-1, 1, h, dtype=x.dtype, device=x.device).view(1, 1, h, 1).expand(b, 1, h, w_)
            xs = torch.linspace(-1, 1, w_, dtype=x.dtype, device=x.device).view(1, 1, 1, w_).expand(b, 1, h, w_)
            x = torch.cat([x, xs, ys], 1)
        feats = []
        y = self.stem(x)
        for i, stage in enumerate(self.stages):
            y = stage(y)
            if extra is not None and i < len(extra) and extra[i] is not None:
                y = y + extra[i]
            feats.append(y)
        feats[-1] = self.context(feats[-1])
        return feats

    def decode(self, feats: Sequence[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        """Logits at ``size`` (H, W) from :meth:`encode`'s features."""
        y = self.lateral[-1](feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            y = F.interpolate(y, size=feats[i].shape[-2:], mode="bilinear", align_corners=False)
            y = self.fuse[i](y + self.lateral[i](feats[i]))
        return F.interpolate(self.head(y), size=size, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor, extra: Sequence[torch.Tensor | None] | None = None) -> torch.Tensor:
        """``extra[i]``, when given, is added to the output of encoder stage i (stride 2^(i + 2))."""
        return self.decode(self.encode(x, extra), x.shape[-2:])


def _stage_of_stride(stride: int) -> int:
    """The encoder stage whose output is at ``stride`` (stage i: stride 2^(i + 2))."""
    return stride.bit_length() - 3


class GarmentParser(MobileUNet):
    """(B, 3, H, W) normalised RGB [+ pose maps] -> (B, num_classes, H, W) logits (module docstring).

    With ``config.pose_features`` the forward pass also takes ``pose``: the pose network's maps of
    the square crop whose central columns the input is (``vision.pose_features``), a dict of
    (B, C, n, n) tensors; each is resampled to the square at its stride, its central columns kept
    (those of the input), projected to the stage's width and added to the stage's output.

    With ``config.image_head``, :meth:`logits_and_presence` also gives (B, num_classes) logits of
    which classes the crop holds (``ParserConfig.image_head``); ``forward`` gives the pixel logits.
    """

    def __init__(self, config: ParserConfig = ParserConfig()):
        super().__init__(3, config.num_classes, config.widths, config.blocks, config.expansion,
                         config.decoder_width, config.coord_channels)
        self.config = config
        if config.pose_features:
            from garverse.vision.pose_features import POSE_MAP_STRIDE, POSE_MAPS

            self.pose_proj = nn.ModuleDict({
                k: _conv_bn(POSE_MAPS[k][0], config.widths[_stage_of_stride(stride) + 1], 1, act=False)
                for k, stride in POSE_MAP_STRIDE.items()})
        if config.image_head:
            c = config.widths[-1]
            self.excite = nn.Linear(c, c)
            self.presence = nn.Linear(c, config.num_classes)

    def logits_and_presence(self, x: torch.Tensor, pose: dict[str, torch.Tensor] | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, C, H, W) pixel logits and (B, C) class-presence logits (None without
        ``config.image_head``)."""
        extra: list[torch.Tensor | None] | None = None
        if self.config.pose_features:
            if pose is None:
                raise ValueError("this parser was trained with pose features: pass pose=pose maps")
            from garverse.vision.pose_features import POSE_MAP_STRIDE, central_columns

            h, w = x.shape[-2:]
            extra = [None] * len(self.stages)
            for k, stride in POSE_MAP_STRIDE.items():
                m = F.interpolate(pose[k].to(x), size=(h // stride, h // stride), mode="bilinear",
                                  align_corners=False)
                extra[_stage_of_stride(stride)] = self.pose_proj[k](m[..., central_columns(h, w, stride)])
        feats = self.encode(x, extra)
        presence = None
        if self.config.image_head:
            g = feats[-1].mean((2, 3))
            feats[-1] = feats[-1] * torch.sigmoid(self.excite(g))[:, :, None, None]
            presence = self.presence(g)
        return self.decode(feats, x.shape[-2:]), presence

    def forward(self, x: torch.Tensor, pose: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        return self.logits_and_presence(x, pose)[0]


def normalise_rgb(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 normalised by :data:`RGB_MEAN` / :data:`RGB_STD`."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
    return (x - torch.tensor(RGB_MEAN).view(3, 1, 1)) / torch.tensor(RGB_STD).view(3, 1, 1)


def person_frame(box: Sequence[float], aspect_hw: float, margin: float = FRAME_MARGIN
                 ) -> tuple[float, float, float, float]:
    """The crop (x0, y0, x1, y1), float pixels, that frames a person's box (x0, y0, x1, y1): grown
    by ``margin`` of its height on every side, then widened (or heightened) about its centre to
    the height / width ratio ``aspect_hw``. May extend past the image (padded when cropped)."""
    x0, y0, x1, y1 = map(float, box)
    pad = margin * max(y1 - y0, 1.0)
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    cx, cy, bw, bh = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
    if bh / max(bw, 1e-6) > aspect_hw:
        bw = bh / aspect_hw
    else:
        bh = bw * aspect_hw
    return cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2


def crop_affine(frame: Sequence[float], out_hw: tuple[int, int]) -> np.ndarray:
    """(2, 3) affine matrix mapping image pixels to the ``out_hw`` crop of ``frame`` (pixel centres
    at +0.5 on both sides, so the frame's edges land on the crop's edges)."""
    x0, y0, x1, y1 = frame
    oh, ow = out_hw
    sx, sy = ow / (x1 - x0), oh / (y1 - y0)
    # u_out + 0.5 = s (u_in + 0.5 - x0)
    return np.array([[sx, 0.0, sx * (0.5 - x0) - 0.5], [0.0, sy, sy * (0.5 - y0) - 0.5]])


#: Where the shipped parser lives (``garverse train parser --preset ship``; provenance beside it).
SHIPPED_PARSER = "parser/garment_parser.safetensors"
#: The shipped parser for people whose head the frame cut off: the shipped one fine-tuned with
#: ``--cut-head-augment`` (provenance beside it; docs/parser.md, session 11).
SHIPPED_PARSER_CUT_HEAD = "parser_cut_head/garment_parser.safetensors"


def shipped_parser_path(cut_head: bool = False):
    """Path of the shipped parser checkpoint, or of the one for photos that cut the head off (either
    may be absent in a development tree)."""
    from importlib.resources import files

    return files("garverse.assets").joinpath(SHIPPED_PARSER_CUT_HEAD if cut_head else SHIPPED_PARSER)


@dataclass(frozen=True, eq=False)
class LoadedParser:
    """A parser network (eval mode) and its config."""

    model: nn.Module
    """A :class:`GarmentParser` or a :class:`ParserEnsemble` (``logits_and_presence``)."""
    config: ParserConfig


class ParserEnsemble(nn.Module):
    """Parsers of one input framing read together: ``logits_and_presence`` gives the log of their
    mean class probabilities (so a softmax of it is the mean) and the mean of the presence logits
    of those that have the image-level head (None when none has)."""

    def __init__(self, models: Sequence[GarmentParser]):
        super().__init__()
        self.members = nn.ModuleList(models)

    def logits_and_presence(self, x: torch.Tensor, pose: dict[str, torch.Tensor] | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        outs = [m.logits_and_presence(x, pose if m.config.pose_features else None) for m in self.members]
        prob = torch.stack([o[0].softmax(1) for o in outs]).mean(0)
        pres = [o[1] for o in outs if o[1] is not None]
        return prob.clamp_min(1e-12).log(), (torch.stack(pres).mean(0) if pres else None)

    def forward(self, x: torch.Tensor, pose: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        return self.logits_and_presence(x, pose)[0]


def ensemble_parsers(parsers: Sequence[LoadedParser]) -> LoadedParser:
    """One :class:`LoadedParser` that averages ``parsers``' probabilities (they must frame the crop
    alike: the same input size; the pose maps are computed once when any of them takes them)."""
    parsers = list(parsers)
    if len(parsers) == 1:
        return parsers[0]
    first = parsers[0].config
    for p in parsers[1:]:
        if (p.config.input_height, p.config.input_width) != (first.input_height, first.input_width):
            raise ValueError("an ensemble's parsers must share the input size")
    pose = any(p.config.pose_features for p in parsers)
    config = dataclasses.replace(next(p.config for p in parsers if p.config.pose_features == pose),
                                 image_head=any(p.config.image_head for p in parsers))
    return LoadedParser(ParserEnsemble([p.model for p in parsers]).eval(), config)


def load_parser(path=None, device: str = "cpu") -> LoadedParser:
    """The parser of a ``garverse train parser`` checkpoint (default: the shipped one), cached per
    path. Raises ``garverse.io.checkpoint.CheckpointError`` (a ``ValueError``) naming the file when
    it is missing, damaged, or not a parser."""
    from pathlib import Path

    return _load_parser_cached(str(Path(path if path is not None else shipped_parser_path()).resolve()), device)


@functools.lru_cache(maxsize=2)
def _load_parser_cached(path: str, device: str) -> LoadedParser:
    from garverse.io.checkpoint import load_module

    model, config, _ = load_module(path, ParserConfig, GarmentParser, device)
    return LoadedParser(model, config)


def parse_frame(parser: LoadedParser, rgb: np.ndarray, frame: Sequence[float], mirror_average: bool = True
                ) -> np.ndarray:
    """(C, h, w) float32 class probabilities of the crop ``frame`` (x0, y0, x1, y1) of ``rgb`` at the
    network's input size; ``mirror_average`` also parses the mirrored crop and averages (classes
    have no sides; test-time flip)."""
    return parse_frame_and_presence(parser, rgb, frame, mirror_average)[0]


def parse_frame_and_presence(parser: LoadedParser, rgb: np.ndarray, frame: Sequence[float],
                             mirror_average: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`parse_frame`'s probabilities and the image-level head's (C,) float32 class-presence
    probabilities (``ParserConfig.image_head``; mirror-averaged too), or None without the head."""
    import cv2

    cfg = parser.config
    out_hw = (cfg.input_height, cfg.input_width)
    flags = cv2.INTER_AREA if (frame[3] - frame[1]) > 2 * out_hw[0] else cv2.INTER_LINEAR
    pose = None
    if cfg.pose_features:
        from garverse.vision.pose_features import central_columns, pose_maps, square_frame

        sq_hw = (cfg.input_height, cfg.input_height)
        square = cv2.warpAffine(np.ascontiguousarray(rgb), crop_affine(square_frame(frame), sq_hw),
                                (sq_hw[1], sq_hw[0]), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=PAD_RGB)
        crop = np.ascontiguousarray(square[:, central_columns(cfg.input_height, cfg.input_width)])
        maps = [pose_maps(square)] + ([pose_maps(np.ascontiguousarray(square[:, ::-1]))] if mirror_average else [])
        pose = {k: torch.from_numpy(np.stack([m[k] for m in maps])) for k in maps[0]}
    else:
        crop = cv2.warpAffine(np.ascontiguousarray(rgb), crop_affine(frame, out_hw), (out_hw[1], out_hw[0]),
                              flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=PAD_RGB)
    x = normalise_rgb(crop)[None]
    if mirror_average:
        x = torch.cat([x, x.flip(-1)])
    with torch.no_grad():
        logits, presence = parser.model.logits_and_presence(x.to(next(parser.model.parameters()).device), pose)
        p = logits.softmax(1).cpu()
    q = None if presence is None else torch.sigmoid(presence).cpu().mean(0).numpy().astype(np.float32)
    if mirror_average:
        p = 0.5 * (p[0] + p[1].flip(-1))
    else:
        p = p[0]
    return p.numpy().astype(np.float32), q


def probabilities_to_image(prob: np.ndarray, frame: Sequence[float], size: tuple[int, int]) -> np.ndarray:
    """(C, H, W) probabilities in image pixels (``size`` = (W, H)) of crop probabilities ``prob``
    (C, h, w) of ``frame``; outside the frame: background."""
    import cv2

    c, h, w = prob.shape
    width, height = size
    a = crop_affine(frame, (h, w))
    out = np.empty((c, height, width), np.float32)
    for k in range(c):
        out[k] = cv2.warpAffine(prob[k], a, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=1.0 if k == 0 else 0.0)
    return out
