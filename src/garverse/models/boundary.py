"""Geometry-aware boundary prediction (paper §4.4, "Geometry-aware Boundary Prediction"): for every
named boundary i of the garment's category (``CategorySpec.boundaries``: waist, hem, cuffs, neck, leg
openings, the coat's ``opening``), an implicit **boundary-cylinder occupancy**

    o_i(p) = psi_dec(F(pi(p)), z(p), G_F(p)),    G_F(p) = (F_xy(p), F_xz(p), F_yz(p)),

for world points p (paper: f_i(F(pi(p)), F_xy, F_xz, F_yz) = o_i). Ground truth (ReEF-style, Zhu et
al. 2022): o_i(p) = 1 within ``radius_m`` of the i-th boundary loop of the posed garment seen as a
closed polyline (an implicit cylinder, :func:`cylinder_occupancy`), else 0.

**Pixel-aligned branch** (``use_pixel``): the crop of the view (the coarse estimator's box,
:func:`garverse.models.coarse.crop_box`) with :data:`IMAGE_CHANNELS` (RGB in [-1, 1], visible and
amodal masks, front and back garment normal maps, camera frame) goes through the garment parser's
MobileNetV2 U-Net (``vision.parser.MobileUNet``, as ``models.normals``) used as a feature extractor
(the paper uses PIFu's Hourglass); p is projected with the view's pinhole camera
(``geometry.projection.project_points``), mapped into the crop and its feature bilinearly sampled
(``grid_sample``); z(p) is p's camera depth relative to the normalisation cube's centre, over the
cube's half side (PIFu's depth term: pixel-aligned features alone cannot tell depth).

**Triplane branch** (``use_triplane``, the paper's psi_enc after LASA, Liu et al. 2024): a point cloud
sampled from the **posed coarse garment** (the paper samples its fine implicit mesh M_I; we use the
coarse garment, available before the implicit stage, whose template topology also says where its
boundaries roughly are) is normalised into the coarse garment's bounding cube, each point's features
(:data:`CLOUD_CHANNELS`: position, outward normal, proximity to each coarse boundary loop) go through
a shared point MLP and are mean-pooled into the pixels of three axis-aligned planes
(:func:`splat_triplane`); a small plain-torch 2D U-Net shared by the planes, with "3D-aware"
cross-plane mixing at every level (each plane also sees the other two pooled along their shared axis,
as Rodin / LASA roll-out convolutions do), turns them into feature planes, sampled bilinearly at p's
three projections (:func:`sample_triplane`).

**Decoder**: an MLP over [pixel feature, z] (pixel branch), [F_xy, F_xz, F_yz] (triplane branch)
and the category's one-hot, with :data:`MAX_BOUNDARIES` outputs: output slot j is the j-th boundary
of the sample's category (template order); slots a category lacks are :data:`INVALID_LOGIT`
(:func:`boundary_mask`). One code path serves every category.

The 2D-only ablation (ReEF-like: boundaries from pixel-aligned features only) is this module with
``use_triplane=False``: it sees the coarse garment only through the cube that normalises z (its point
cloud is unused).

**Curves for registration** (:func:`boundary_curves`): the occupancy is evaluated on discs normal to
the posed coarse garment's own boundary loops (the coarse garment knows roughly where its boundaries
are); per disc the points with o_i > 0.5 are kept and their centroid is a point of the boundary
curve, ordered by the coarse loop's arc length: the ``points`` of a
``garverse.register.boundary.BoundaryTarget(name, points, "curve")``.

Why hand-written: no pretrained backbones or point-cloud libraries can be installed here; every part
is a few lines of plain torch sized for a 2-core CPU (docs/boundaries.md gives the costs).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from garverse.core.categories import CATEGORIES, CATEGORY_SPECS, category_spec
from garverse.geometry.projection import project_points
from garverse.models.coarse import DEFAULT_CROP_MARGIN, CropBox, sample_source, window_source
from garverse.vision.parser import MobileUNet

#: Input channels of the pixel-aligned branch, in order.
IMAGE_CHANNELS: tuple[str, ...] = ("red", "green", "blue", "mask_visible", "mask_amodal",
                                   "front_x", "front_y", "front_z", "back_x", "back_y", "back_z")
NUM_IMAGE_CHANNELS = len(IMAGE_CHANNELS)
#: Output slots: the most boundaries any category has (slot j = the category's j-th boundary).
MAX_BOUNDARIES = max(len(s.boundaries) for s in CATEGORY_SPECS.values())
NUM_CATEGORIES = len(CATEGORIES)
#: Per-point channels of the coarse point cloud (:func:`cloud_features`): world position (m),
#: outward unit normal, proximity exp(-d^2 / 2 sigma^2) to each coarse boundary loop (0 for the
#: slots the category lacks).
CLOUD_CHANNELS: tuple[str, ...] = ("x", "y", "z", "normal_x", "normal_y", "normal_z") + tuple(
    f"proximity_{j}" for j in range(MAX_BOUNDARIES))
NUM_CLOUD_CHANNELS = len(CLOUD_CHANNELS)
#: The three feature planes: (name, world axis along the plane's width, axis along its height).
PLANES: tuple[tuple[str, int, int], ...] = (("xy", 0, 1), ("xz", 0, 2), ("yz", 1, 2))
#: Logit of the output slots a category does not have (probability ~2e-9).
INVALID_LOGIT = -20.0
#: Boundary-cylinder radius of the ground truth, metres (issue 9: 1-2 cm; the registration
#: benchmarks crop 15 mm tubes, docs/registration.md).
DEFAULT_RADIUS_M = 0.015
#: Occupancy threshold (o_i > this is inside the cylinder).
OCCUPANCY_THRESHOLD = 0.5


@dataclass(frozen=True)
class BoundaryPredictorConfig:
    """Architecture and inputs of a :class:`BoundaryPredictor`; saved in its checkpoint."""

    use_pixel: bool = True
    """Pixel-aligned image features F(pi(p)) and the depth term z(p)."""
    use_triplane: bool = True
    """Triplane features of the coarse point cloud G_F(p); off = the 2D-only (ReEF-like) ablation."""
    radius_m: float = DEFAULT_RADIUS_M
    """Radius of the boundary cylinders the occupancy means (training ground truth), metres."""
    input_size: int = 128
    """Side of the square image crop, pixels; a multiple of 32."""
    crop_margin: float = DEFAULT_CROP_MARGIN
    """Crop margin around the amodal box (the coarse estimator's, so its box is the same)."""
    image_widths: tuple[int, ...] = (16, 24, 32, 64, 96)
    """MobileUNet stem and stage widths (strides 2..32)."""
    image_blocks: tuple[int, ...] = (1, 1, 2, 1)
    image_expansion: int = 4
    image_decoder_width: int = 32
    image_feature_dim: int = 16
    """Channels of the pixel-aligned feature map."""
    num_cloud_points: int = 4096
    """Points sampled from the posed coarse garment."""
    proximity_sigma_m: float = 0.03
    """Length scale of the cloud's boundary-proximity channels, metres."""
    cube_margin: float = 0.1
    """The normalisation cube is the coarse garment's bounding cube grown by this fraction of its side."""
    point_hidden: int = 32
    """Hidden width of the shared point MLP."""
    point_feature_dim: int = 16
    """Point features mean-pooled into the plane pixels."""
    plane_resolution: int = 64
    """Pixels along each side of a feature plane; divisible by 2 ** (len(triplane_widths) - 1)."""
    triplane_widths: tuple[int, ...] = (16, 32, 64)
    """U-Net widths per level (each level after the first halves the resolution)."""
    plane_channels: int = 16
    """Channels of each output feature plane (G_F(p) has 3 x this)."""
    norm_groups: int = 4
    """GroupNorm groups of the triplane U-Net (batch independent)."""
    decoder_hidden: tuple[int, ...] = (128, 128, 64)
    """Hidden widths of psi_dec."""

    def __post_init__(self) -> None:
        if not (self.use_pixel or self.use_triplane):
            raise ValueError("a boundary predictor needs use_pixel or use_triplane")
        if self.input_size % 32:
            raise ValueError(f"input_size must be a multiple of 32, got {self.input_size}")
        if len(self.image_widths) != len(self.image_blocks) + 1:
            raise ValueError("image_widths must have one entry more than image_blocks (the stem)")
        if self.radius_m <= 0 or self.proximity_sigma_m <= 0 or self.cube_margin < 0:
            raise ValueError("radius_m and proximity_sigma_m must be > 0, cube_margin >= 0")
        if not self.triplane_widths or self.plane_resolution % 2 ** (len(self.triplane_widths) - 1):
            raise ValueError(f"plane_resolution {self.plane_resolution} must be divisible by "
                             f"2 ** {len(self.triplane_widths) - 1}")
        if any(w % self.norm_groups for w in self.triplane_widths):
            raise ValueError(f"triplane_widths {self.triplane_widths} must be multiples of norm_groups")
        if self.num_cloud_points < 1 or not self.decoder_hidden:
            raise ValueError("num_cloud_points must be >= 1 and decoder_hidden non-empty")


# --- boundaries, ground truth ------------------------------------------------------------------


def boundary_slots(category: str) -> tuple[str, ...]:
    """The category's boundary names in template order: output slot j is ``boundary_slots(c)[j]``."""
    return category_spec(category).boundaries


def boundary_mask(class_ids: torch.Tensor) -> torch.Tensor:
    """(B,) class ids -> (B, MAX_BOUNDARIES) bool: which output slots the sample's category has."""
    counts = torch.tensor([len(category_spec(c).boundaries) for c in CATEGORIES], device=class_ids.device)
    return torch.arange(MAX_BOUNDARIES, device=class_ids.device)[None] < counts[class_ids.long()][:, None]


def polyline_closest(points: np.ndarray, polyline: np.ndarray, closed: bool = True, max_distance: float | None = None,
                     chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest points of ``points`` on a polyline (every segment tried: the slow, obvious way;
    a loop has <= 300 segments).

    Args:
        points: (N, 3) any frame and units.
        polyline: (K, 3) vertices in order; ``closed`` joins the last to the first.
        max_distance: when given, only points that may lie within it are solved (a KD-tree over the
            vertices: a point within d of a segment is within d + half its length of an endpoint);
            the others get distance ``inf`` and arc length ``nan``.
    Returns:
        (distance (N,) float64, arc length (N,) float64 of the closest point from vertex 0 along the
        polyline's direction, in [0, length)).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(polyline, dtype=np.float64)
    b = np.roll(a, -1, axis=0) if closed else a[1:]
    a = a if closed else a[:-1]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    inv = 1.0 / np.maximum(seg_len ** 2, 1e-30)
    dist, arc = np.full(len(p), np.inf), np.full(len(p), np.nan)
    rows = np.arange(len(p))
    if max_distance is not None:
        from scipy.spatial import cKDTree

        reach = max_distance + 0.5 * float(seg_len.max(initial=0.0)) + 1e-12
        rows = rows[np.isfinite(cKDTree(np.asarray(polyline, dtype=np.float64)).query(
            p, k=1, distance_upper_bound=reach)[0])]
    for s in range(0, len(rows), chunk):
        r = rows[s:s + chunk]
        ap = p[r, None, :] - a[None]
        t = np.clip((ap * ab[None]).sum(-1) * inv[None], 0.0, 1.0)
        d2 = ((ap - t[..., None] * ab[None]) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        i = np.arange(len(k))
        dist[r] = np.sqrt(d2[i, k])
        arc[r] = start[k] + t[i, k] * seg_len[k]
    return dist, arc


def cylinder_occupancy(points: np.ndarray, polyline: np.ndarray, radius_m: float, closed: bool = True) -> np.ndarray:
    """(N,) bool ground truth: the distance of each point to the polyline (exact, :func:`polyline_closest`)
    is at most ``radius_m``, i.e. the point lies in the boundary cylinder (a tube about the loop)."""
    return polyline_closest(points, polyline, closed, max_distance=radius_m)[0] <= radius_m


#: The cloud's proximity channels are 0 beyond this many sigmas (exp(-12.5) = 4e-6).
PROXIMITY_CUTOFF_SIGMAS = 5.0


def bounding_cube(vertices: np.ndarray, margin: float) -> np.ndarray:
    """(4,) float32 (centre x, y, z, half side) of the axis-aligned bounding cube of (N, 3)
    ``vertices``, its side grown by ``margin`` (a fraction): the normalisation frame of a sample."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    half = 0.5 * float((hi - lo).max()) * (1.0 + margin)
    return np.concatenate([0.5 * (lo + hi), [max(half, 1e-6)]]).astype(np.float32)


def cloud_features(vertices: np.ndarray, faces: np.ndarray, loops: Sequence[np.ndarray], num_points: int,
                   sigma_m: float, seed: int | np.random.Generator = 0) -> np.ndarray:
    """(num_points, NUM_CLOUD_CHANNELS) float32 point cloud of a garment (:data:`CLOUD_CHANNELS`).

    Args:
        vertices, faces: the posed coarse garment (world, metres; faces counter-clockwise from outside).
        loops: its boundary loops' (K_j, 3) positions in slot order (at most MAX_BOUNDARIES).
        num_points: area-uniform samples (``geometry.sampling.sample_surface``, seeded).
        sigma_m: proximity length scale (0 beyond :data:`PROXIMITY_CUTOFF_SIGMAS` sigmas).
    """
    from garverse.geometry.sampling import sample_surface

    if len(loops) > MAX_BOUNDARIES:
        raise ValueError(f"{len(loops)} loops, at most {MAX_BOUNDARIES}")
    s = sample_surface(vertices, faces, num_points, seed)
    prox = np.zeros((num_points, MAX_BOUNDARIES))
    for j, loop in enumerate(loops):
        cutoff = PROXIMITY_CUTOFF_SIGMAS * sigma_m
        d, _ = polyline_closest(s.points, loop, max_distance=cutoff)
        prox[:, j] = np.where(d <= cutoff, np.exp(-0.5 * (np.minimum(d, cutoff) / sigma_m) ** 2), 0.0)
    return np.concatenate([s.points, s.normals, prox], axis=1).astype(np.float32)


# --- image input -------------------------------------------------------------------------------


def image_input(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray, normals_front: np.ndarray,
                normals_back: np.ndarray, box: CropBox, size: int) -> torch.Tensor:
    """(NUM_IMAGE_CHANNELS, size, size) float32 crop of a view through ``box`` (the coarse
    estimator's pooling and bilinear sampling, ``models.coarse.window_source`` + ``sample_source``).

    Args:
        rgb: (H, W, 3) uint8 sRGB; mask_visible, mask_amodal: (H, W) bool;
        normals_front, normals_back: (H, W, 3) camera-frame unit normals (a render view's
            ``normals_garment_front`` / ``_back``, or the normal estimator's), 0 off the garment.
    """
    def read(src):
        return np.concatenate([np.moveaxis(rgb[src], -1, 0) * np.float32(2.0 / 255.0) - 1.0,
                               mask_visible[src][None], mask_amodal[src][None],
                               np.moveaxis(normals_front[src], -1, 0), np.moveaxis(normals_back[src], -1, 0)]
                              ).astype(np.float32)

    return sample_source(window_source(read, NUM_IMAGE_CHANNELS, rgb.shape[:2], box, size), box, size)


def crop_grid(uv: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """(B, N, 2) image pixels (u column, v row; pixel centres at i + 0.5) -> ``grid_sample``
    coordinates (align_corners=False) of the crop ``box`` (B, 3) = (x0, y0, side): -1 / +1 are the
    crop's edges, as :func:`garverse.models.coarse.sample_source` samples it."""
    return (uv - box[:, None, :2]) * (2.0 / box[:, None, 2:3]) - 1.0


# --- triplane ------------------------------------------------------------------------------------


def to_cube(points: torch.Tensor, cube: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) world points -> cube coordinates (p - centre) / half, [-1, 1]^3 inside the cube."""
    return (points - cube[:, None, :3]) / cube[:, None, 3:4]


def triplane_pixels(q: torch.Tensor, resolution: int) -> torch.Tensor:
    """(..., N, 3) cube coordinates -> (..., 3, N) int64 flat pixel index ``row * R + col`` in each
    of :data:`PLANES`: col = floor((q_w + 1) / 2 * R), row = floor((q_h + 1) / 2 * R), clamped to
    [0, R - 1] (pixel k covers [-1 + 2k / R, -1 + 2 (k + 1) / R), grid_sample's align_corners=False)."""
    idx = ((q + 1.0) * (0.5 * resolution)).floor().long().clamp(0, resolution - 1)
    return torch.stack([idx[..., h] * resolution + idx[..., w] for _, w, h in PLANES], dim=-2)


def splat_triplane(q: torch.Tensor, features: torch.Tensor, resolution: int) -> torch.Tensor:
    """Mean-pool point features into three planes.

    Args:
        q: (B, N, 3) cube coordinates; features: (B, N, C).
    Returns:
        (B, 3, C + 1, R, R): per plane the mean feature of the points in each pixel (0 where none)
        and, last, the pixel's occupancy (1 where any point fell). Invariant to the points' order
        (a sum and a count per pixel).
    """
    b, n, c = features.shape
    r2 = resolution * resolution
    idx = triplane_pixels(q, resolution)  # (B, 3, N)
    feats = features.transpose(1, 2)  # (B, C, N)
    out = []
    for k in range(len(PLANES)):
        i = idx[:, k]
        total = feats.new_zeros(b, c, r2).scatter_add_(2, i[:, None, :].expand(b, c, n), feats)
        count = feats.new_zeros(b, 1, r2).scatter_add_(2, i[:, None, :], feats.new_ones(b, 1, n))
        out.append(torch.cat([total / count.clamp_min(1.0), (count > 0).to(feats.dtype)], 1))
    return torch.stack(out, 1).reshape(b, len(PLANES), c + 1, resolution, resolution)


def sample_triplane(planes: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """(B, 3, C, R, R) planes, (B, N, 3) cube coordinates -> (B, N, 3C) = [F_xy, F_xz, F_yz] bilinear
    (``grid_sample``, align_corners=False, zero outside the cube)."""
    out = []
    for k, (_, w, h) in enumerate(PLANES):
        grid = torch.stack([q[..., w], q[..., h]], -1)[:, :, None, :]  # (B, N, 1, 2)
        f = F.grid_sample(planes[:, k], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out.append(f[..., 0].transpose(1, 2))
    return torch.cat(out, -1)


class _ConvBlock(nn.Sequential):
    """``num_convs`` x (3x3 convolution, GroupNorm, ReLU)."""

    def __init__(self, c_in: int, c_out: int, groups: int, num_convs: int = 2):
        layers: list[nn.Module] = []
        for i in range(num_convs):
            layers += [nn.Conv2d(c_in if i == 0 else c_out, c_out, 3, 1, 1, bias=False), nn.GroupNorm(groups, c_out),
                       nn.ReLU()]
        super().__init__(*layers)


class CrossPlaneMix(nn.Module):
    """"3D-aware" mixing of three (B, 3, C, R, R) planes (:data:`PLANES` order; each plane's width
    axis is its first world axis, its height the second): each plane gets the other two averaged
    along the axis it lacks and broadcast along the one they share (Rodin's 3D-aware convolution,
    Wang et al. 2023, as LASA uses), concatenated and mixed back to C by a 1x1 convolution, added
    as a residual."""

    def __init__(self, channels: int):
        super().__init__()
        self.mix = nn.Conv2d(3 * channels, channels, 1)

    def forward(self, planes: torch.Tensor) -> torch.Tensor:
        xy, xz, yz = planes.unbind(1)  # xy: (H=y, W=x); xz: (H=z, W=x); yz: (H=z, W=y)
        r = xy.shape[-1]

        def full(t: torch.Tensor) -> torch.Tensor:
            return t.expand(-1, -1, r, r)

        ctx_xy = torch.cat([xy, full(xz.mean(2, keepdim=True)), full(yz.mean(2, keepdim=True).transpose(2, 3))], 1)
        ctx_xz = torch.cat([xz, full(xy.mean(2, keepdim=True)), full(yz.mean(3, keepdim=True))], 1)
        ctx_yz = torch.cat([yz, full(xy.mean(3, keepdim=True).transpose(2, 3)), full(xz.mean(3, keepdim=True))], 1)
        mixed = torch.stack([self.mix(c) for c in (ctx_xy, ctx_xz, ctx_yz)], 1)
        return planes + mixed


class TriplaneUNet(nn.Module):
    """(B, 3, C_in, R, R) splatted planes -> (B, 3, C_out, R, R) feature planes: a U-Net shared by
    the three planes (a plane one-hot is appended to its input): per level two 3x3 convolutions and
    cross-plane mixing (:class:`CrossPlaneMix`), average pooling down; up, FPN-style (bilinear
    upsampling, a 1x1 projection added to the skip, one 3x3 convolution: a concatenating decoder
    costs twice as much at the full-resolution level, most of a CPU step)."""

    def __init__(self, c_in: int, c_out: int, widths: Sequence[int], groups: int):
        super().__init__()
        self.down, self.mix = nn.ModuleList(), nn.ModuleList()
        c = c_in + len(PLANES)
        for w in widths:
            self.down.append(_ConvBlock(c, w, groups))
            self.mix.append(CrossPlaneMix(w))
            c = w
        self.lateral = nn.ModuleList(nn.Conv2d(widths[i + 1], widths[i], 1) for i in range(len(widths) - 1))
        self.fuse = nn.ModuleList(_ConvBlock(widths[i], widths[i], groups, 1) for i in range(len(widths) - 1))
        self.head = nn.Conv2d(widths[0], c_out, 1)

    def forward(self, planes: torch.Tensor) -> torch.Tensor:
        b, p, _, r, _ = planes.shape
        onehot = torch.eye(p, dtype=planes.dtype, device=planes.device)[None, :, :, None, None].expand(b, p, p, r, r)
        x = torch.cat([planes, onehot], 2)
        skips = []
        for i, (block, mix) in enumerate(zip(self.down, self.mix)):
            if i:
                x = F.avg_pool2d(x.flatten(0, 1), 2).unflatten(0, (b, p))
            x = mix(block(x.flatten(0, 1)).unflatten(0, (b, p)))
            skips.append(x)
        y = x.flatten(0, 1)
        for i in reversed(range(len(skips) - 1)):
            skip = skips[i].flatten(0, 1)
            y = F.interpolate(self.lateral[i](y), size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = self.fuse[i](y + skip)
        return self.head(y).unflatten(0, (b, p))


# --- the predictor -------------------------------------------------------------------------------


class BoundaryInputs(NamedTuple):
    """One batch of the predictor's inputs (all float32 but ``class_ids``; B samples).

    Attributes:
        image: (B, NUM_IMAGE_CHANNELS, S, S) crops (:func:`image_input`).
        box: (B, 3) the crop boxes (x0, y0, side) in image pixels.
        world_to_camera: (B, 4, 4) the views' world (m) -> OpenCV camera transforms.
        intrinsics: (B, 4) fx, fy, cx, cy, pixels.
        cube: (B, 4) normalisation cube (centre x, y, z, half side), world m (:func:`bounding_cube`
            of the posed coarse garment).
        cloud: (B, P, NUM_CLOUD_CHANNELS) coarse point clouds (:func:`cloud_features`).
        class_ids: (B,) int64 category class ids.
    """

    image: torch.Tensor
    box: torch.Tensor
    world_to_camera: torch.Tensor
    intrinsics: torch.Tensor
    cube: torch.Tensor
    cloud: torch.Tensor
    class_ids: torch.Tensor

    @classmethod
    def from_batch(cls, batch: Mapping[str, torch.Tensor]) -> "BoundaryInputs":
        """The inputs among a training batch's entries (same names)."""
        return cls(*(batch[k] for k in cls._fields))


class BoundaryEncoding(NamedTuple):
    """What :meth:`BoundaryPredictor.encode` computes once per sample and every query reuses."""

    image_features: torch.Tensor | None
    """(B, image_feature_dim, S, S), or None without the pixel branch."""
    planes: torch.Tensor | None
    """(B, 3, plane_channels, R, R), or None without the triplane branch."""
    inputs: BoundaryInputs


class BoundaryPredictor(nn.Module):
    """Boundary-cylinder occupancy of every boundary of the sample's category (module docstring)."""

    def __init__(self, config: BoundaryPredictorConfig = BoundaryPredictorConfig()):
        super().__init__()
        self.config = config
        c = config
        width = NUM_CATEGORIES
        if c.use_pixel:
            self.image_encoder = MobileUNet(NUM_IMAGE_CHANNELS, c.image_feature_dim, c.image_widths, c.image_blocks,
                                            c.image_expansion, c.image_decoder_width, True)
            width += c.image_feature_dim + 1
        if c.use_triplane:
            self.point_mlp = nn.Sequential(nn.Linear(NUM_CLOUD_CHANNELS, c.point_hidden), nn.ReLU(),
                                           nn.Linear(c.point_hidden, c.point_feature_dim))
            self.triplane = TriplaneUNet(c.point_feature_dim + 1, c.plane_channels, c.triplane_widths, c.norm_groups)
            width += len(PLANES) * c.plane_channels
        layers: list[nn.Module] = []
        for h in c.decoder_hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, MAX_BOUNDARIES))
        self.decoder = nn.Sequential(*layers)

    def encode(self, inputs: BoundaryInputs) -> BoundaryEncoding:
        """Image feature map and / or triplane of a batch (``inputs.cloud`` unused without the triplane)."""
        feats = planes = None
        if self.config.use_pixel:
            feats = self.image_encoder(inputs.image)
        if self.config.use_triplane:
            cloud = inputs.cloud
            q = to_cube(cloud[..., :3], inputs.cube)
            point = self.point_mlp(torch.cat([q, cloud[..., 3:]], -1))
            planes = self.triplane(splat_triplane(q, point, self.config.plane_resolution))
        return BoundaryEncoding(feats, planes, inputs)

    def decode(self, encoding: BoundaryEncoding, query: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) world query points (m) -> (B, N, MAX_BOUNDARIES) occupancy logits; slots the
        category lacks are :data:`INVALID_LOGIT`."""
        x = encoding.inputs
        parts = []
        if self.config.use_pixel:
            uv, pc = project_points(query, x.world_to_camera, x.intrinsics, min_depth_m=1e-3)
            grid = crop_grid(uv, x.box)[:, :, None, :]
            f = F.grid_sample(encoding.image_features, grid, mode="bilinear", padding_mode="zeros",
                              align_corners=False)[..., 0].transpose(1, 2)
            centre_cam = (x.world_to_camera[:, :3, :3] @ x.cube[:, :3, None])[..., 0] + x.world_to_camera[:, :3, 3]
            z = (pc[..., 2:3] - centre_cam[:, None, 2:3]) / x.cube[:, None, 3:4]
            parts += [f, z]
        if self.config.use_triplane:
            parts.append(sample_triplane(encoding.planes, to_cube(query, x.cube)))
        onehot = F.one_hot(x.class_ids.long(), NUM_CATEGORIES).to(query.dtype)
        parts.append(onehot[:, None, :].expand(-1, query.shape[1], -1))
        logits = self.decoder(torch.cat(parts, -1))
        return logits.masked_fill(~boundary_mask(x.class_ids)[:, None, :], INVALID_LOGIT)

    def forward(self, inputs: BoundaryInputs, query: torch.Tensor) -> torch.Tensor:
        """``decode(encode(inputs), query)``: (B, N, MAX_BOUNDARIES) logits; o_i = sigmoid."""
        return self.decode(self.encode(inputs), query)


def occupancy_function(model: BoundaryPredictor, inputs: BoundaryInputs, chunk: int = 32768
                       ) -> Callable[[np.ndarray], np.ndarray]:
    """For a batch of ONE sample: ``fn((N, 3) world points) -> (N, MAX_BOUNDARIES) float64``
    occupancies o_i (sigmoid), the encoding computed once, queries in chunks, no grad."""
    if inputs.image.shape[0] != 1:
        raise ValueError("occupancy_function takes the inputs of one sample (B = 1)")
    with torch.no_grad():
        enc = model.encode(inputs)

    def fn(points: np.ndarray) -> np.ndarray:
        p = torch.as_tensor(np.asarray(points), dtype=inputs.cube.dtype, device=inputs.cube.device).reshape(1, -1, 3)
        with torch.no_grad():
            out = [torch.sigmoid(model.decode(enc, p[:, s:s + chunk])) for s in range(0, p.shape[1], chunk)]
        return torch.cat(out, 1)[0].double().cpu().numpy() if out else np.zeros((0, MAX_BOUNDARIES))

    return fn


# --- curves for registration -------------------------------------------------------------------


@dataclass(frozen=True)
class BoundaryCurveConfig:
    """Where :func:`boundary_curves` looks for a boundary about the coarse loop."""

    band_radius_m: float = 0.08
    """Radius of the disc searched about each coarse-loop section (how far the true boundary may be)."""
    grid_spacing_m: float = 0.005
    """Spacing of the disc's square grid of query points."""
    section_spacing_m: float = 0.01
    """Arc length between consecutive sections (discs) along the coarse loop."""
    threshold: float = OCCUPANCY_THRESHOLD
    """A query point is in the cylinder when o_i > this."""
    arc_tolerance_m: float = 0.04
    """A disc's point counts only when its nearest coarse-loop section lies within this arc length of
    the disc's own (a disc of a small loop reaching across the opening to the far side sees that
    side's cylinder, which belongs to the far sections)."""
    smooth_sigma_m: float = 0.0
    """Gaussian smoothing (standard deviation, arc length) of each curve point's offset from its
    coarse-loop section, over the sections with points (0: none). The centroids are noisy at the
    scale of a few sections (a disc's occupied points change with the grid), and a noisy target
    curve gives a ragged registered hem; smoothing the offsets, not the points, keeps the coarse
    loop's own shape (corners of a neckline, a slit)."""

    fill_prior_weight: float = 0.0
    """With smoothing: > 0 gives a curve point at *every* section, its offset the smoothed one
    shrunk towards 0 (the coarse loop) as if a point of offset 0 and this Gaussian weight sat at
    each section: sections far (> 2 sigma) from any predicted point follow the coarse loop, those
    among predicted points follow them, with a smooth passage between (0: sections without a
    predicted point get no curve point)."""

    def __post_init__(self) -> None:
        if self.smooth_sigma_m < 0:
            raise ValueError(f"smooth_sigma_m must be >= 0, got {self.smooth_sigma_m}")
        if self.fill_prior_weight < 0 or (self.fill_prior_weight > 0 and self.smooth_sigma_m == 0):
            raise ValueError("fill_prior_weight must be >= 0, and > 0 only with smooth_sigma_m > 0")


def smooth_offsets(offsets: np.ndarray, arc: np.ndarray, length: float, sigma: float,
                   at: np.ndarray | None = None, prior_weight: float = 0.0) -> np.ndarray:
    """(K, 3) ``offsets`` at arc lengths ``arc`` (K,) along a closed loop of ``length``, smoothed:
    at each arc length of ``at`` (default ``arc``), the Gaussian-weighted mean (standard deviation
    ``sigma``, periodic arc distance) of all of them, with ``prior_weight`` more weight on an
    offset 0 (Nadaraya-Watson regression towards 0). ``sigma`` 0 returns them unchanged. A sum over
    all pairs: K is a loop's sections (at most a few hundred)."""
    offsets = np.asarray(offsets, dtype=np.float64)
    if sigma <= 0:
        return offsets.copy()
    at = arc if at is None else np.asarray(at, dtype=np.float64)
    if len(offsets) == 0:
        return np.zeros((len(at), 3))
    d = np.abs(at[:, None] - arc[None, :])
    d = np.minimum(d, length - d)
    w = np.exp(-0.5 * (d / sigma) ** 2)
    return (w @ offsets) / (w.sum(1, keepdims=True) + prior_weight)


@dataclass(frozen=True, eq=False)
class BoundaryCurve:
    """One predicted boundary.

    Attributes:
        name: the boundary's name.
        points: (K, 3) float64, world m: per section with kept points, their centroid (a point of
            the cylinder's centre line), ordered along the coarse loop (its direction and start):
            a ``register.boundary.BoundaryTarget(name, points, "curve")``.
        arc_length_m: (K,) the sections' arc length along the coarse loop, increasing.
        support: (M, 3) every kept query point, ordered by its section's arc length.
        coverage: fraction of the coarse loop's sections with kept points (0: nothing found).
    """

    name: str
    points: np.ndarray
    arc_length_m: np.ndarray
    support: np.ndarray
    coverage: float


def _arc_resample(loop: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loop -> (K, 3) points at uniform arc length, (K,) their arc lengths, (K, 3) unit tangents."""
    a = np.asarray(loop, dtype=np.float64)
    seg = np.linalg.norm(np.roll(a, -1, 0) - a, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = cum[-1]
    k = max(int(math.ceil(length / spacing)), 8)
    s = np.arange(k) * (length / k)
    closed = np.vstack([a, a[:1]])
    pts = np.stack([np.interp(s, cum, closed[:, d]) for d in range(3)], 1)
    t = np.roll(pts, -1, 0) - np.roll(pts, 1, 0)
    return pts, s, t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-15)


def _disc_offsets(radius: float, spacing: float) -> np.ndarray:
    g = np.arange(-radius, radius + 0.5 * spacing, spacing)
    a, b = np.meshgrid(g, g, indexing="ij")
    keep = a ** 2 + b ** 2 <= radius ** 2
    return np.stack([a[keep], b[keep]], 1)


def boundary_curves(occupancy: Callable[[np.ndarray], np.ndarray], coarse_loops: Mapping[str, np.ndarray],
                    config: BoundaryCurveConfig = BoundaryCurveConfig()) -> dict[str, BoundaryCurve]:
    """3D boundary curves from predicted cylinder occupancies, searched about the coarse loops.

    Args:
        occupancy: (N, 3) world points -> (N, >= len(coarse_loops)) occupancies; column j belongs to
            the j-th entry of ``coarse_loops`` (e.g. :func:`occupancy_function`).
        coarse_loops: boundary name -> (K, 3) ordered closed loop of the posed coarse garment (world
            m), in the category's slot order (template order).
    Returns:
        name -> :class:`BoundaryCurve`. For each loop: sections every ``section_spacing_m`` of arc
        length, each a disc of grid points (``grid_spacing_m``, radius ``band_radius_m``) in the plane
        normal to the loop; points with o_j > ``threshold`` whose nearest section is within
        ``arc_tolerance_m`` of their disc's are kept; a section's curve point is their centroid.
    """
    from scipy.spatial import cKDTree

    offsets = _disc_offsets(config.band_radius_m, config.grid_spacing_m)
    out = {}
    for j, (name, loop) in enumerate(coarse_loops.items()):
        centres, s, tangents = _arc_resample(loop, config.section_spacing_m)
        length = float(np.linalg.norm(np.roll(loop, -1, 0) - loop, axis=1).sum())
        helper = np.where(np.abs(tangents[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        u = np.cross(tangents, helper)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        w = np.cross(tangents, u)
        pts = (centres[:, None] + offsets[None, :, :1] * u[:, None] + offsets[None, :, 1:] * w[:, None])
        k_of = np.repeat(np.arange(len(centres)), len(offsets))
        pts = pts.reshape(-1, 3)
        inside = np.asarray(occupancy(pts))[:, j] > config.threshold
        _, nearest = cKDTree(centres).query(pts[inside], k=1)
        gap = np.abs(s[nearest] - s[k_of[inside]])
        gap = np.minimum(gap, length - gap)
        keep = np.flatnonzero(inside)[gap <= config.arc_tolerance_m]
        kk = k_of[keep]
        counts = np.bincount(kk, minlength=len(centres))
        sums = np.stack([np.bincount(kk, pts[keep, d], minlength=len(centres)) for d in range(3)], 1)
        has = counts > 0
        points = sums[has] / counts[has, None]
        arc = s[has]
        if config.fill_prior_weight > 0 and has.any():
            points = centres + smooth_offsets(points - centres[has], s[has], length, config.smooth_sigma_m,
                                              at=s, prior_weight=config.fill_prior_weight)
            arc = s
        elif config.smooth_sigma_m > 0:
            points = centres[has] + smooth_offsets(points - centres[has], s[has], length, config.smooth_sigma_m)
        out[name] = BoundaryCurve(name, points, arc, pts[keep], float(has.mean()))
    return out


def predict_boundary_curves(model: BoundaryPredictor, inputs: BoundaryInputs, coarse_loops: Mapping[str, np.ndarray],
                            config: BoundaryCurveConfig = BoundaryCurveConfig()) -> dict[str, BoundaryCurve]:
    """:func:`boundary_curves` of the model's occupancy for one sample (B = 1) and its coarse loops."""
    return boundary_curves(occupancy_function(model, inputs), coarse_loops, config)


class LoadedBoundaryPredictor(NamedTuple):
    model: BoundaryPredictor
    config: BoundaryPredictorConfig
    metadata: dict


def load_boundary_predictor(path: str | os.PathLike, device: str = "cpu") -> LoadedBoundaryPredictor:
    """The predictor of a ``garverse train boundary`` checkpoint (safetensors, no pickle), in eval mode."""
    from garverse.io.checkpoint import load_module

    model, config, meta = load_module(path, BoundaryPredictorConfig, BoundaryPredictor, device)
    return LoadedBoundaryPredictor(model, config, meta)
