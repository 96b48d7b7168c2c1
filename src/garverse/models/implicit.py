"""The pixel-aligned implicit fine surface (paper §4.3, issue 9): the occupancy of the hole-capped
fine garment M_I at any 3D point, from pixel-aligned image features and the point's depth,

    s = f(F(pi(p)), z(p)),   s in (0, 1)                                   (paper §4.3)

extended as issue 9 asks: the image features are those of the colour crop, the garment masks and
the front / back **normal maps**, and f is also conditioned on the **posed coarse garment** M_P
(§4.2) through the point's signed offset to it, so the network only has to learn the fine residual
in a narrow band around M_P (``recon.fine_surface`` queries it only there).

**Image input** (:func:`implicit_input`, :data:`INPUT_CHANNELS`): the coarse estimator's square crop
around the garment's amodal mask (``models.coarse.crop_box`` / ``window_source`` /
``sample_source``, the same box and sampling for every channel), 11 channels: R, G, B in [-1, 1],
the visible mask, the amodal mask, the front normals (3) and the back normals (3), camera frame
(OpenCV), 0 off the amodal mask (a render view's ``normals_garment_front`` / ``_back``; at test time
the normal estimator's, ``models.normals``).

**Point input** (:func:`query_features`, :data:`POINT_CHANNELS`), per world point p (metres):

- ``crop_x, crop_y``: pi(p), the pinhole projection (``geometry.projection.project_points``) in
  the crop's normalised coordinates, ``2 (u - x0) / side - 1`` (``grid_sample``'s convention with
  ``align_corners=False``: -1 and +1 are the crop's outer edges, so crop pixel k's centre is
  ``(2 k + 1) / S - 1``); only used to sample the feature map.
- ``depth``: z(p), the camera depth relative to the posed coarse garment's median vertex depth
  ``z_ref``, in units of the crop's half side at that depth, ``h = side z_ref / (2 f)`` metres. With
  this unit (x, y, z) are all measured in the crop's scale, so a garment twice as large seen from
  twice as far gives the same inputs (PIFu normalises depth with the image's scale likewise).
- ``coarse_sdf``: the signed distance d(p) from p to the hole-capped M_P (:func:`coarse_prior`),
  outside positive, / h.
- ``coarse_dx, coarse_dy, coarse_dz``: the offset p - c(p) to the closest point c(p) of the capped
  M_P, rotated into the camera frame, / h (|offset| = |d|).

**Network** (:class:`ImplicitSurface`): an image encoder, the parser's MobileNetV2-block U-Net
(``vision.parser.MobileUNet``, CoordConv) used as a feature extractor returning a
``feature_channels`` map at the crop's resolution, in place of the paper's stacked Hourglass
(hand-written: no torchvision or pretrained weights here, and it trains on 2 CPU cores); the map
is sampled bilinearly at pi(p) (``F.grid_sample``, zero outside the crop); an MLP takes the
sampled feature, z(p) and the 4 prior channels, with its input concatenated again before each
hidden layer (PIFu's decoder), and returns a logit. Occupancy ``s = sigmoid(logit)``, with

    logit(p) = -coarse_sdf(p) / prior_temperature + MLP(F(pi(p)), z(p), prior(p))

The first term is the coarse garment's own soft occupancy, and the MLP's last layer starts at 0,
so an untrained network predicts M_P and training learns the fine residual (the issue's coarse
conditioning); it also keeps predictions far from M_P at M_P's inside / outside, which is what the
narrow-band extraction assumes outside its band.

**Ablations** (config flags): ``use_normals=False`` zeroes the six normal channels of the image
input, ``use_coarse_prior=False`` zeroes the four prior channels and drops the prior logit term
(the paper's f(F(pi(p)), z(p)) on colour + masks + normals). Zeroing rather than removing keeps
one architecture; a zero input gives its weights no gradient, so it is the same as dropping it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.geometry.closing import cap_holes
from garverse.geometry.collision import inside_mask
from garverse.geometry.projection import camera_tensors, project_points
from garverse.models.coarse import (DEFAULT_CROP_MARGIN, CoarseSource, CropBox, coarse_source, crop_box,
                                    sample_source, window_source)
from garverse.vision.parser import MobileUNet

#: Image input channels, in order (module docstring).
INPUT_CHANNELS: tuple[str, ...] = ("red", "green", "blue", "mask_visible", "mask_amodal",
                                   "front_x", "front_y", "front_z", "back_x", "back_y", "back_z")
NUM_INPUT_CHANNELS = len(INPUT_CHANNELS)
#: The normal-map channels of the image input (zeroed by ``use_normals=False``).
NORMAL_CHANNELS = slice(5, 11)
#: Per-point input channels, in order (module docstring).
POINT_CHANNELS: tuple[str, ...] = ("crop_x", "crop_y", "depth", "coarse_sdf", "coarse_dx", "coarse_dy", "coarse_dz")
NUM_POINT_CHANNELS = len(POINT_CHANNELS)
#: The coarse-prior channels of the point input (zeroed by ``use_coarse_prior=False``).
PRIOR_CHANNELS = slice(3, 7)
#: Index of the signed distance among the point channels.
SDF_CHANNEL = 3


@dataclass(frozen=True)
class ImplicitSurfaceConfig:
    """Architecture, input crop and ablation flags of an :class:`ImplicitSurface`; saved in its
    checkpoint."""

    input_size: int = 128
    """Side of the square input crop, pixels; a multiple of 32 (the encoder's stride)."""
    crop_margin: float = DEFAULT_CROP_MARGIN
    """Crop margin around the amodal box (as the coarse and normal estimators')."""
    widths: tuple[int, ...] = (16, 24, 32, 64, 96)
    """Encoder (MobileUNet) channels of the stem and of the stages at strides 4, 8, 16, 32."""
    blocks: tuple[int, ...] = (1, 2, 2, 1)
    """Inverted residual blocks per encoder stage."""
    expansion: int = 4
    decoder_width: int = 48
    feature_channels: int = 32
    """Channels of the pixel-aligned feature map F."""
    mlp_widths: tuple[int, ...] = (128, 128, 64)
    """Hidden layers of the occupancy decoder f."""
    use_normals: bool = True
    """Feed the front / back normal maps (False: the "without normals" ablation)."""
    use_coarse_prior: bool = True
    """Condition on the posed coarse garment (False: the "without coarse prior" ablation)."""
    prior_temperature: float = 0.03
    """Temperature of the coarse garment's soft occupancy in the logit, in crop half-sides
    (about 1 cm for a garment whose crop is 0.7 m across)."""

    def __post_init__(self) -> None:
        if self.input_size < 32 or self.input_size % 32:
            raise ValueError(f"input_size must be a positive multiple of 32, got {self.input_size}")
        if len(self.widths) != len(self.blocks) + 1:
            raise ValueError("widths must have one entry more than blocks (the stem)")
        if self.feature_channels < 1 or not self.mlp_widths or min(self.mlp_widths) < 1:
            raise ValueError("feature_channels and mlp_widths must be positive (and mlp_widths non-empty)")
        if self.prior_temperature <= 0:
            raise ValueError(f"prior_temperature must be > 0, got {self.prior_temperature}")


# --- image input ---------------------------------------------------------------------------------


def _check_normals(normals: np.ndarray, hw: tuple[int, int], name: str) -> None:
    if normals.shape != tuple(hw) + (3,):
        raise ValueError(f"{name} must be (H, W, 3) = {tuple(hw) + (3,)}, got {normals.shape}")


def implicit_source(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray, normals_front: np.ndarray,
                    normals_back: np.ndarray, box: CropBox, size: int, reach: float = 1.0) -> CoarseSource:
    """The 11 :data:`INPUT_CHANNELS` of the window holding ``box`` scaled by ``reach``, pooled as
    the coarse estimator's input (``models.coarse.coarse_source``, whose 5 channels are the first
    five here; the normals are cropped through the same window, 0 off the amodal mask).

    ``rgb`` (H, W, 3) uint8 sRGB; masks (H, W) bool; normals (H, W, 3) float unit camera-frame.
    """
    base = coarse_source(rgb, mask_visible, mask_amodal, box, size, reach)
    normals = normals_source(mask_amodal, normals_front, normals_back, box, size, reach)
    # window_source depends only on (box, size, reach, image size): both windows are the same pixels
    assert (normals.x0, normals.y0, normals.factor) == (base.x0, base.y0, base.factor)
    return CoarseSource(torch.cat([base.channels, normals.channels]), base.x0, base.y0, base.factor)


def normals_source(mask_amodal: np.ndarray, normals_front: np.ndarray, normals_back: np.ndarray, box: CropBox,
                   size: int, reach: float = 1.0) -> CoarseSource:
    """The six normal channels of :func:`implicit_source` alone (its channels 5-10, the same
    window): front and back maps, 0 off the amodal mask."""
    for name, n in (("normals_front", normals_front), ("normals_back", normals_back)):
        _check_normals(np.asarray(n), mask_amodal.shape, name)
    on = mask_amodal[..., None]
    maps = np.concatenate([np.moveaxis(np.where(on, normals_front, 0.0), -1, 0),
                           np.moveaxis(np.where(on, normals_back, 0.0), -1, 0)]).astype(np.float32)
    return window_source(lambda src: maps[(slice(None),) + src], 6, mask_amodal.shape, box, size, reach)


def implicit_input(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray, normals_front: np.ndarray,
                   normals_back: np.ndarray, size: int, margin: float = DEFAULT_CROP_MARGIN
                   ) -> tuple[torch.Tensor, CropBox]:
    """((11, size, size) float32 image input, its crop box): the amodal mask's crop
    (``models.coarse.crop_box``) sampled at ``size`` px. Pass the model's ``config.input_size``
    and ``config.crop_margin``. ``ValueError`` on mis-shaped arrays or an empty amodal mask."""
    box = crop_box(mask_amodal, margin)
    src = implicit_source(rgb, mask_visible, mask_amodal, normals_front, normals_back, box, size)
    return sample_source(src, box, size), box


# --- point input ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CoarsePrior:
    """Per query point, its offset to the hole-capped posed coarse garment M_P.

    Attributes:
        signed_distance_m: (N,) float64 distance to the closest point of capped M_P, metres,
            negative inside (winding number > 0.5), positive outside.
        offset_world: (N, 3) float64 ``p - c(p)``, c(p) that closest point, world frame, metres.
    """

    signed_distance_m: np.ndarray
    offset_world: np.ndarray

    def __len__(self) -> int:
        return int(self.signed_distance_m.shape[0])

    def subset(self, index) -> "CoarsePrior":
        return CoarsePrior(self.signed_distance_m[index], self.offset_world[index])


def capped_signed_distance(points_world: np.ndarray, closed_mesh: TriMesh) -> tuple[np.ndarray, np.ndarray]:
    """((N,) signed distance, (N, 3) closest points) of points to a *closed* mesh, outside positive.

    The distance is the exact point-to-triangle distance in float64 on the face an Embree BVH
    finds (``geometry.nearest.MeshProximity.closest_exact``; libigl's AABB query gave the same
    distances three times slower); the sign is the fast winding number's (> 0.5 inside, Jacobson
    et al. 2013), which stays right where a posed garment intersects itself a little and a
    pseudo-normal sign would flip (:func:`unsigned_distance` and ``geometry.collision.inside_mask``,
    the two halves). (Not ``igl.signed_distance`` with a winding-number sign: it scales the distance by
    ``1 - 2 w``, so the fast winding number's approximation error shows in the magnitude, ~1e-4
    relative.)
    """
    distance, closest = unsigned_distance(points_world, closed_mesh)
    if len(distance) == 0:
        return distance, closest
    inside = inside_mask(np.asarray(points_world, dtype=np.float64).reshape(-1, 3), closed_mesh.vertices,
                         closed_mesh.faces)
    return np.where(inside, -distance, distance), closest


def unsigned_distance(points_world: np.ndarray, mesh: TriMesh) -> tuple[np.ndarray, np.ndarray]:
    """((N,) distance, (N, 3) closest points) of points to a mesh's triangles, float64 (the
    magnitude of :func:`capped_signed_distance`)."""
    from garverse.geometry.nearest import MeshProximity

    q = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros(0), np.zeros((0, 3))
    c = MeshProximity(mesh.vertices, mesh.faces).closest_exact(q)
    return c.distances, c.points


def coarse_prior(points_world: np.ndarray, coarse_mesh: TriMesh, is_closed: bool = False) -> CoarsePrior:
    """The coarse prior of (N, 3) world points (metres): signed distance and offset to the posed
    coarse garment ``coarse_mesh`` M_P (world, metres; an open garment, its holes are capped with
    ``geometry.closing.cap_holes`` first so that it has an inside, as the occupancy target's
    garment has; pass ``is_closed=True`` for a mesh capped already)."""
    closed = coarse_mesh if is_closed else cap_holes(coarse_mesh)
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    sdf, closest = capped_signed_distance(p, closed)
    return CoarsePrior(sdf, p - closest)


def depth_reference_m(camera: PerspectiveCamera, vertices_world: np.ndarray) -> float:
    """z_ref: the median camera depth (metres) of the posed coarse garment's vertices."""
    return float(np.median(camera.world_to_camera_points(vertices_world)[:, 2]))


def point_scale_m(camera: PerspectiveCamera, box: CropBox, depth_ref_m: float) -> float:
    """h: half the crop's side, in metres at depth ``z_ref`` (the unit of the depth and prior
    channels): ``side z_ref / (2 f)``, f the mean focal length in pixels."""
    return 0.5 * box.side * depth_ref_m / (0.5 * (camera.fx + camera.fy))


def query_features(points_world: np.ndarray, camera: PerspectiveCamera, box: CropBox, depth_ref_m: float,
                   prior: CoarsePrior | None) -> torch.Tensor:
    """(N, 7) float32 :data:`POINT_CHANNELS` of (N, 3) world points (metres) seen by ``camera``
    through the crop ``box`` (module docstring); ``prior`` None gives zero prior channels."""
    p = torch.as_tensor(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))
    w2c, intr = camera_tensors(camera, torch.float64)
    uv, pc = project_points(p, w2c, intr)
    grid = 2.0 * (uv - torch.tensor([box.x0, box.y0], dtype=torch.float64)) / box.side - 1.0
    h = point_scale_m(camera, box, depth_ref_m)
    out = torch.zeros(p.shape[0], NUM_POINT_CHANNELS, dtype=torch.float64)
    out[:, 0:2] = grid
    out[:, 2] = (pc[:, 2] - depth_ref_m) / h
    if prior is not None:
        if len(prior) != p.shape[0]:
            raise ValueError(f"{p.shape[0]} points but a prior of {len(prior)}")
        out[:, SDF_CHANNEL] = torch.as_tensor(prior.signed_distance_m) / h
        out[:, 4:7] = torch.as_tensor(prior.offset_world) @ w2c[:3, :3].T / h
    return out.to(torch.float32)


@dataclass(frozen=True, eq=False)
class ImplicitView:
    """Everything the implicit surface needs of one image: the (11, S, S) float32 input crop, the
    camera, the crop box (image pixels) and z_ref (metres) (:func:`implicit_view`)."""

    image: torch.Tensor
    camera: PerspectiveCamera
    box: CropBox
    depth_ref_m: float

    def query_features(self, points_world: np.ndarray, prior: CoarsePrior | None) -> torch.Tensor:
        """(N, 7) :data:`POINT_CHANNELS` of world points in this view."""
        return query_features(points_world, self.camera, self.box, self.depth_ref_m, prior)


def implicit_view(rgb: np.ndarray, mask_visible: np.ndarray, mask_amodal: np.ndarray, normals_front: np.ndarray,
                  normals_back: np.ndarray, camera: PerspectiveCamera, coarse_vertices_world: np.ndarray,
                  config: ImplicitSurfaceConfig) -> ImplicitView:
    """The :class:`ImplicitView` of an image (arrays as :func:`implicit_input`; ``camera`` the
    image's; the posed coarse garment's (V, 3) world vertices give z_ref)."""
    image, box = implicit_input(rgb, mask_visible, mask_amodal, normals_front, normals_back, config.input_size,
                                config.crop_margin)
    return ImplicitView(image, camera, box, depth_reference_m(camera, coarse_vertices_world))


# --- network -------------------------------------------------------------------------------------


def sample_features(feature_map: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """F(pi(p)): (B, C, H, W) feature maps bilinearly sampled at (B, N, 2) normalised crop
    coordinates (x, y; ``align_corners=False``, zero outside) -> (B, N, C)."""
    out = F.grid_sample(feature_map, grid[:, :, None, :].to(feature_map.dtype), mode="bilinear",
                        padding_mode="zeros", align_corners=False)
    return out[..., 0].transpose(1, 2)


class ImplicitSurface(nn.Module):
    """(B, 11, S, S) image input + (B, N, 7) point input -> (B, N) occupancy (module docstring)."""

    def __init__(self, config: ImplicitSurfaceConfig = ImplicitSurfaceConfig()):
        super().__init__()
        self.config = config
        self.encoder = MobileUNet(NUM_INPUT_CHANNELS, config.feature_channels, config.widths, config.blocks,
                                  config.expansion, config.decoder_width, coord_channels=True)
        d_in = config.feature_channels + 1 + (PRIOR_CHANNELS.stop - PRIOR_CHANNELS.start)
        widths = config.mlp_widths
        # PIFu's decoder: every hidden layer after the first sees the decoder's input again.
        self.hidden = nn.ModuleList([nn.Linear(d_in, widths[0])] +
                                    [nn.Linear(w_prev + d_in, w) for w_prev, w in zip(widths[:-1], widths[1:])])
        self.out = nn.Linear(widths[-1], 1)
        # A zero last layer: the untrained network predicts the coarse garment (module docstring).
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def image_input(self, image: torch.Tensor) -> torch.Tensor:
        """The image input as the encoder sees it (normal channels zeroed without ``use_normals``)."""
        if image.ndim != 4 or image.shape[1] != NUM_INPUT_CHANNELS:
            raise ValueError(f"expected (B, {NUM_INPUT_CHANNELS}, S, S) images, got {tuple(image.shape)}")
        if self.config.use_normals:
            return image
        keep = torch.ones(NUM_INPUT_CHANNELS, dtype=image.dtype, device=image.device)
        keep[NORMAL_CHANNELS] = 0.0
        return image * keep[None, :, None, None]

    def point_input(self, points: torch.Tensor) -> torch.Tensor:
        """The point input as the decoder sees it (prior channels zeroed without ``use_coarse_prior``)."""
        if points.ndim != 3 or points.shape[-1] != NUM_POINT_CHANNELS:
            raise ValueError(f"expected (B, N, {NUM_POINT_CHANNELS}) points, got {tuple(points.shape)}")
        if self.config.use_coarse_prior:
            return points
        keep = torch.ones(NUM_POINT_CHANNELS, dtype=points.dtype, device=points.device)
        keep[PRIOR_CHANNELS] = 0.0
        return points * keep

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 11, S, S) -> (B, feature_channels, S, S) pixel-aligned feature maps F."""
        return self.encoder(self.image_input(image))

    def decode(self, features: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """(B, C, S, S) feature maps + (B, N, 7) points -> (B, N) occupancy logits."""
        pts = self.point_input(points)
        x = torch.cat([sample_features(features, pts[..., 0:2]), pts[..., 2:3], pts[..., PRIOR_CHANNELS]], -1)
        h = F.relu(self.hidden[0](x))
        for layer in self.hidden[1:]:
            h = F.relu(layer(torch.cat([h, x], -1)))
        logits = self.out(h)[..., 0]
        if self.config.use_coarse_prior:
            logits = logits - pts[..., SDF_CHANNEL] / self.config.prior_temperature
        return logits

    def logits(self, image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """(B, N) occupancy logits."""
        return self.decode(self.encode(image), points)

    def forward(self, image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """s = f(F(pi(p)), z(p), prior(p)) in (0, 1): (B, N) occupancy of the hole-capped garment."""
        return torch.sigmoid(self.logits(image, points))


@torch.no_grad()
def query_occupancy(model: ImplicitSurface, view: ImplicitView, points_world: np.ndarray,
                    prior: CoarsePrior | None, chunk_points: int = 65536,
                    features: torch.Tensor | None = None) -> np.ndarray:
    """(N,) float64 occupancy of world points in ``view`` (the image encoded once, or pass its
    ``features = model.encode(view.image[None])``; points decoded ``chunk_points`` at a time).
    ``prior``: the points' :func:`coarse_prior` (None: zeros, for a model without the prior)."""
    device = next(model.parameters()).device
    if features is None:
        features = model.encode(view.image[None].to(device))
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    out = np.empty(len(p))
    for start in range(0, len(p), chunk_points):
        sl = slice(start, start + chunk_points)
        q = view.query_features(p[sl], None if prior is None else prior.subset(sl))
        out[sl] = torch.sigmoid(model.decode(features, q[None].to(device)))[0].double().cpu().numpy()
    return out


def num_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


class LoadedImplicitSurface(NamedTuple):
    model: ImplicitSurface
    config: ImplicitSurfaceConfig
    metadata: dict


def load_implicit_surface(path: str | os.PathLike, device: str = "cpu") -> LoadedImplicitSurface:
    """The network of a ``garverse train implicit`` checkpoint (safetensors, no pickle), eval mode."""
    from garverse.io.checkpoint import load_module

    model, config, meta = load_module(path, ImplicitSurfaceConfig, ImplicitSurface, device)
    return LoadedImplicitSurface(model, config, meta)
