"""Training the geometry-aware boundary predictor (``models.boundary``, paper §4.4) on a synthesis.

Data (through ``garverse.io`` only), one sample per (fine item, render view) of a split, every
category of the synthesis; ``train`` trains, ``test`` validates. Computed once per fine item and kept
in memory (:class:`BoundaryItem`):

- the **posed coarse garment**: the item's M_C (``garment_coarse_tpose``, on the mean rest body)
  carried to the item's body and posed without deformation offsets, as the synthesis poses a
  companion garment (``garment.posing.pose_garment(M_C, faces, body_context(phenotypes),
  bone_transforms, None, skin_smoothing_iterations)`` + ``resolve_collisions``; bodies are shared
  by the items drawing one deformation item, so each is rebuilt once);
- its normalisation cube (``models.boundary.bounding_cube``) and point cloud (``cloud_features``);
- the **ground truth**: each template boundary loop of the posed fine garment M_D
  (``garment_posed``) as a closed polyline, and a pool of query points with their cylinder
  occupancies (:func:`sample_queries`, ``models.boundary.cylinder_occupancy``, radius
  ``BoundaryPredictorConfig.radius_m``);
- the coarse prior's occupancy on the same points (cylinders about the posed coarse loops): the
  reference a prediction must beat.

Per view: the crop of the render's image, masks and ground-truth front / back garment normal maps
(the paper trains on rendered normals; :func:`garverse.models.boundary.image_input`), its box and
camera. Each step draws ``num_queries`` of an item's pool (seeded by (seed, epoch, sample)).

Loss (:func:`boundary_loss`): binary cross-entropy on the logits (default), or the paper's L1 between
o_i and the ground truth, over the category's boundaries. Metrics (:func:`boundary_metrics`) on the
test split: per boundary the occupancy IoU = TP / (TP + FP + FN) over the first ``num_eval`` pool
points of every test sample (counts pooled over samples), beside the coarse prior's; and the curve
distance: the mean distance (mm) from the curve points of ``models.boundary.boundary_curves`` to the
ground-truth polyline, with the coarse loop's for reference.

Augmentation (train split): the coarse estimator's colour jitter, noise and mask morphology on the
RGB and mask channels (``train.coarse.augment_channels``); the crop box is not moved (each view's
crop is sampled once and stored, float16, to keep 1,600 views in ~0.6 GB).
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

from garverse.core.categories import category_spec
from garverse.io.config_dict import dataclass_to_dict
from garverse.io.synth_items import FineItem, SynthIndex
from garverse.models.boundary import (MAX_BOUNDARIES, OCCUPANCY_THRESHOLD, BoundaryCurveConfig, BoundaryInputs,
                                      BoundaryPredictor, BoundaryPredictorConfig, boundary_curves, boundary_mask,
                                      bounding_cube, cloud_features, cylinder_occupancy, image_input,
                                      occupancy_function, polyline_closest)
from garverse.train.coarse import CoarseAugment, augment_channels
from garverse.train.fine_data import BodyCache, cropped_views, open_synthesis, posed_coarse_garment, split_items
from garverse.train.loop import SHIP, SMOKE, LrSchedule, TrainConfig, TrainResult, check_out_dir, seed_everything, train

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "boundary_predictor"


@dataclass(frozen=True)
class QuerySampling:
    """The query-point pool of a fine item (world, metres) and how many points a step draws.

    The pool mixes, in these fractions: points near the ground-truth boundaries (uniform in arc
    length along each loop, the loops sharing equally, plus isotropic Gaussian noise of
    ``near_boundary_sigma_m``); near the coarse loops (``near_coarse_sigma_m``: where
    :func:`~garverse.models.boundary.boundary_curves` searches); near the fine garment's surface
    (area-uniform samples + ``surface_sigma_m``); the rest uniform in the normalisation cube.
    """

    num_pool: int = 16384
    num_queries: int = 2048
    """Points per sample in a training step (the first ones for the validation loss)."""
    num_eval: int = 8192
    """Points per test sample in the IoU metric (the pool's first)."""
    near_boundary: float = 0.4
    near_boundary_sigma_m: float = 0.015
    near_coarse: float = 0.2
    near_coarse_sigma_m: float = 0.04
    surface: float = 0.3
    surface_sigma_m: float = 0.02

    def __post_init__(self) -> None:
        if not 1 <= self.num_queries <= self.num_pool or not 1 <= self.num_eval <= self.num_pool:
            raise ValueError("num_queries and num_eval must be in [1, num_pool]")
        fractions = (self.near_boundary, self.near_coarse, self.surface)
        if min(fractions) < 0 or sum(fractions) > 1.0 + 1e-9:
            raise ValueError(f"fractions {fractions} must be >= 0 and sum to <= 1")


@dataclass(frozen=True)
class BoundaryTrainConfig:
    """A boundary-predictor training run: the loop's config, the architecture, the queries, the loss."""

    train: TrainConfig = field(default_factory=lambda: dataclasses.replace(
        SHIP, steps=6000, batch_size=8, val_every=1000, checkpoint_every=500,
        schedule=LrSchedule("cosine", warmup_steps=300)))
    model: BoundaryPredictorConfig = field(default_factory=BoundaryPredictorConfig)
    queries: QuerySampling = field(default_factory=QuerySampling)
    augment: CoarseAugment = field(default_factory=lambda: CoarseAugment(box_shift=0.0, box_scale=(1.0, 1.0)))
    """Colour / mask augmentation; the box fields must stay 0 shift and scale 1 (the crop is stored)."""
    loss: Literal["bce", "l1"] = "bce"
    """``bce``: cross-entropy on the logits; ``l1``: the paper's L1 between o_i and the ground truth."""
    curves: BoundaryCurveConfig = field(default_factory=BoundaryCurveConfig)
    """How the curve metric extracts curves (:func:`~garverse.models.boundary.boundary_curves`)."""
    curve_samples: int = 16
    """Test samples the curve metric runs on, evenly spaced over the split (it queries ~10^5 points
    per boundary)."""

    def __post_init__(self) -> None:
        if self.augment.box_shift != 0.0 or tuple(self.augment.box_scale) != (1.0, 1.0):
            raise ValueError("the boundary data stores each crop once: augment.box_shift must be 0, box_scale (1, 1)")

    def without_triplane(self) -> "BoundaryTrainConfig":
        """The 2D-only ablation (ReEF-like): the same run with ``model.use_triplane=False``."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, use_triplane=False))


_SMOKE_MODEL = BoundaryPredictorConfig(input_size=64, image_widths=(8, 8, 16, 16, 24), image_decoder_width=8,
                                       image_feature_dim=8, num_cloud_points=512, point_hidden=16,
                                       point_feature_dim=8, plane_resolution=32, triplane_widths=(8, 16),
                                       plane_channels=8, decoder_hidden=(32, 32))
#: ``smoke``: a few steps of a tiny network (tests); ``ship``: the run to ship (docs/boundaries.md).
BOUNDARY_PRESETS: dict[str, BoundaryTrainConfig] = {
    "smoke": BoundaryTrainConfig(train=SMOKE, model=_SMOKE_MODEL,
                                 queries=QuerySampling(num_pool=2048, num_queries=256, num_eval=1024),
                                 curves=BoundaryCurveConfig(grid_spacing_m=0.01, section_spacing_m=0.03),
                                 curve_samples=1),
    "ship": BoundaryTrainConfig(),
}


# --- per-item data -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BoundaryItem:
    """What every view of one fine item shares (module docstring). Arrays: world frame, metres.

    Attributes:
        name: ``<category>/<index:05d>``.
        category, class_id: the garment category and its class id.
        boundary_names: the category's boundaries, in slot order.
        gt_loops: (K_j, 3) float64 per boundary: the posed fine garment's loops (M_D).
        coarse_loops: (K_j, 3) float64 per boundary: the posed coarse garment's loops.
        cube: (4,) float32 normalisation cube of the posed coarse garment.
        cloud: (P, NUM_CLOUD_CHANNELS) float32 its point cloud.
        query: (Q, 3) float32 query pool.
        occupancy: (Q, MAX_BOUNDARIES) bool ground truth (False in slots the category lacks).
        coarse_occupancy: (Q, MAX_BOUNDARIES) bool cylinders about the coarse loops (the prior).
    """

    name: str
    category: str
    class_id: int
    boundary_names: tuple[str, ...]
    gt_loops: tuple[np.ndarray, ...]
    coarse_loops: tuple[np.ndarray, ...]
    cube: np.ndarray
    cloud: np.ndarray
    query: np.ndarray
    occupancy: np.ndarray
    coarse_occupancy: np.ndarray


def _arc_points(loop: np.ndarray, num: int, rng: np.random.Generator) -> np.ndarray:
    """(num, 3) points uniform in arc length on a closed polyline."""
    seg = np.roll(loop, -1, 0) - loop
    length = np.linalg.norm(seg, axis=1)
    k = rng.choice(len(loop), size=num, p=length / length.sum())
    return loop[k] + rng.random((num, 1)) * seg[k]


def sample_queries(gt_loops, coarse_loops, gt_vertices: np.ndarray, faces: np.ndarray, cube: np.ndarray,
                   sampling: QuerySampling, rng: np.random.Generator) -> np.ndarray:
    """(num_pool, 3) float64 query pool of one item (:class:`QuerySampling`), in random order (so
    any prefix is a sample of the same mixture)."""
    from garverse.geometry.sampling import sample_surface

    n = sampling.num_pool
    counts = [int(round(f * n)) for f in (sampling.near_boundary, sampling.near_coarse, sampling.surface)]
    parts = []
    for loops, num, sigma in ((gt_loops, counts[0], sampling.near_boundary_sigma_m),
                              (coarse_loops, counts[1], sampling.near_coarse_sigma_m)):
        share = np.diff(np.linspace(0, num, len(loops) + 1).round().astype(int))
        for loop, m in zip(loops, share):
            if m:
                parts.append(_arc_points(loop, m, rng) + rng.normal(0.0, sigma, (m, 3)))
    if counts[2]:
        s = sample_surface(gt_vertices, faces, counts[2], rng).points
        parts.append(s + rng.normal(0.0, sampling.surface_sigma_m, s.shape))
    rest = n - sum(len(p) for p in parts)
    parts.append(cube[:3] + cube[3] * rng.uniform(-1.0, 1.0, (max(rest, 0), 3)))
    pool = np.concatenate(parts)[:n]
    return pool[rng.permutation(len(pool))]


def make_boundary_item(item: FineItem, model: BoundaryPredictorConfig, sampling: QuerySampling,
                       smooth_iterations: int, seed: int, bodies: BodyCache | None = None) -> BoundaryItem:
    """The per-item data of one fine item (:class:`BoundaryItem`), seeded by (seed, class id, index)."""
    from garverse.garment.templates import get_template

    spec = category_spec(item.category)
    template = get_template(item.category)
    names = tuple(b.name for b in template.boundaries)
    if names != spec.boundaries:
        raise ValueError(f"{item.category}: template boundaries {names} differ from the spec's {spec.boundaries}")
    rng = np.random.default_rng([seed, spec.class_id, item.index])
    coarse = posed_coarse_garment(item, smooth_iterations, bodies).vertices
    gt = item.garment_posed.vertices
    faces = item.garment_posed.faces
    gt_loops = tuple(gt[b.vertex_indices] for b in template.boundaries)
    coarse_loops = tuple(coarse[b.vertex_indices] for b in template.boundaries)
    cube = bounding_cube(coarse, model.cube_margin)
    cloud = cloud_features(coarse, faces, coarse_loops, model.num_cloud_points, model.proximity_sigma_m, rng)
    query = sample_queries(gt_loops, coarse_loops, gt, faces, cube, sampling, rng)
    occ = np.zeros((len(query), MAX_BOUNDARIES), dtype=bool)
    prior = np.zeros_like(occ)
    for j, (g, c) in enumerate(zip(gt_loops, coarse_loops)):
        occ[:, j] = cylinder_occupancy(query, g, model.radius_m)
        prior[:, j] = cylinder_occupancy(query, c, model.radius_m)
    return BoundaryItem(f"{item.category}/{item.index:05d}", item.category, spec.class_id, names, gt_loops,
                        coarse_loops, cube, cloud, query.astype(np.float32), occ, prior)


@dataclass(frozen=True, eq=False)
class BoundaryView:
    """One render view: its crop (float16, :data:`~garverse.models.boundary.IMAGE_CHANNELS`), box,
    camera tensors and the index of its :class:`BoundaryItem`."""

    name: str
    item: int
    image: torch.Tensor
    box: torch.Tensor
    world_to_camera: torch.Tensor
    intrinsics: torch.Tensor


class BoundaryDataset(torch.utils.data.Dataset):
    """``dataset[i]``: the :class:`~garverse.models.boundary.BoundaryInputs` fields of view i
    (``image``, ``box``, ``world_to_camera``, ``intrinsics``, ``cube``, ``cloud``, ``class_ids``),
    ``query`` (N, 3), ``occupancy`` (N, MAX_BOUNDARIES) float, ``sample``."""

    def __init__(self, items: list[BoundaryItem], views: list[BoundaryView], sampling: QuerySampling,
                 augment: CoarseAugment, seed: int):
        self.items, self.views, self.sampling, self.augment, self.seed = items, views, sampling, augment, int(seed)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.views)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def inputs(self, i: int) -> BoundaryInputs:
        """Un-augmented inputs of view i as a batch of one."""
        s = self._sample(i, None)
        return BoundaryInputs(*(s[k][None] for k in BoundaryInputs._fields))

    def _sample(self, i: int, rng: np.random.Generator | None) -> dict:
        v = self.views[i]
        it = self.items[v.item]
        image = v.image.float()
        if rng is not None:
            image = torch.cat([augment_channels(image[:5], self.augment, rng), image[5:]])
            q = rng.choice(len(it.query), self.sampling.num_queries, replace=False)
        else:
            q = np.arange(self.sampling.num_queries)
        return {"image": image, "box": v.box, "world_to_camera": v.world_to_camera, "intrinsics": v.intrinsics,
                "cube": torch.from_numpy(it.cube), "cloud": torch.from_numpy(it.cloud),
                "class_ids": torch.tensor(it.class_id, dtype=torch.int64),
                "query": torch.from_numpy(it.query[q]), "occupancy": torch.from_numpy(it.occupancy[q]).float(),
                "sample": torch.tensor(i, dtype=torch.int64)}

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, i]) if self.augment.enabled else None
        return self._sample(i, rng)


def load_boundary_dataset(index: SynthIndex, split: Literal["train", "test"], model: BoundaryPredictorConfig,
                          sampling: QuerySampling, augment: CoarseAugment, seed: int) -> BoundaryDataset:
    """Samples of ``split`` of every category of the synthesis (views with an empty amodal mask skipped)."""
    smooth = int(index.config.get("skin_smoothing_iterations", 10))
    bodies = BodyCache()
    items, views = [], []
    t0 = time.perf_counter()
    for cat, i, item_dir, fine in split_items(index, split):
        kept = []
        for v, view, box in cropped_views(item_dir, fine.views, model.crop_margin):
            image = image_input(view.image, view.mask_visible, view.mask_amodal, view.normals_garment_front,
                                view.normals_garment_back, box, model.input_size)
            cam = view.camera
            kept.append(BoundaryView(f"{cat}/{i:05d}/{v}", len(items), image.half(),
                                     torch.tensor([box.x0, box.y0, box.side], dtype=torch.float32),
                                     torch.as_tensor(cam.world_to_camera, dtype=torch.float32),
                                     torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float32)))
        if not kept:
            continue
        items.append(make_boundary_item(fine, model, sampling, smooth, seed, bodies))
        views.extend(kept)
        if len(items) % 50 == 0:
            log.info("boundary data (%s): %d items, %d views, %.0f s", split, len(items), len(views),
                     time.perf_counter() - t0)
    log.info("boundary data (%s): %d items, %d views in %.1f s", split, len(items), len(views),
             time.perf_counter() - t0)
    return BoundaryDataset(items, views, sampling, augment, seed)


# --- loss and metrics --------------------------------------------------------------------------


def boundary_loss(model: BoundaryPredictor, batch: Mapping[str, torch.Tensor],
                  kind: Literal["bce", "l1"] = "bce") -> torch.Tensor:
    """Mean over the query points and the category's boundaries (the slots it has) of the binary
    cross-entropy of the logits (``bce``) or of |o_i - o_i*| (``l1``, the paper's)."""
    logits = model(BoundaryInputs.from_batch(batch), batch["query"])
    target = batch["occupancy"]
    mask = boundary_mask(batch["class_ids"])[:, None, :].expand_as(target).to(logits.dtype)
    if kind == "bce":
        per = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    else:
        per = (torch.sigmoid(logits) - target).abs()
    return (per * mask).sum() / mask.sum().clamp_min(1.0)


def iou(tp: int, fp: int, fn: int) -> float:
    """TP / (TP + FP + FN); 1 when both sets are empty."""
    union = tp + fp + fn
    return 1.0 if union == 0 else tp / union


def boundary_metrics(model: BoundaryPredictor, dataset: BoundaryDataset, curves: BoundaryCurveConfig,
                     curve_samples: int, num_eval: int | None = None) -> dict[str, float]:
    """Test-split metrics (module docstring).

    Keys: ``iou/<category>/<boundary>`` (counts pooled over the test samples) and their mean ``iou``;
    ``coarse_iou`` (the coarse loops' cylinders as the prediction, same points); over
    ``curve_samples`` samples evenly spaced over the split, ``curve_mm`` = mean over (sample,
    boundary) of the mean distance from the predicted curve points to the ground-truth polyline, in
    mm (boundaries with no curve point are left out and counted in ``curve_coverage``, the mean
    fraction of sections with a point), and ``coarse_curve_mm`` the same for the coarse loop's
    vertices.
    """
    num_eval = dataset.sampling.num_eval if num_eval is None else num_eval
    counts: dict[tuple[str, str], np.ndarray] = {}
    for i in range(len(dataset)):
        v = dataset.views[i]
        it = dataset.items[v.item]
        inputs = dataset.inputs(i)
        q = torch.from_numpy(it.query[:num_eval])[None]
        pred = (torch.sigmoid(model(inputs, q))[0] > OCCUPANCY_THRESHOLD).numpy()
        gt, prior = it.occupancy[:num_eval], it.coarse_occupancy[:num_eval]
        for j, name in enumerate(it.boundary_names):
            c = counts.setdefault((it.category, name), np.zeros(6, dtype=np.int64))
            for k, p in enumerate((pred[:, j], prior[:, j])):
                c[3 * k:3 * k + 3] += [(p & gt[:, j]).sum(), (p & ~gt[:, j]).sum(), (~p & gt[:, j]).sum()]
    out = {f"iou/{cat}/{name}": iou(*c[:3]) for (cat, name), c in counts.items()}
    out["iou"] = float(np.mean(list(out.values()))) if out else float("nan")
    out["coarse_iou"] = float(np.mean([iou(*c[3:]) for c in counts.values()])) if counts else float("nan")
    dist, coarse_dist, coverage = [], [], []
    picked = np.unique(np.linspace(0, len(dataset) - 1, min(curve_samples, len(dataset))).round().astype(int))
    for i in picked.tolist() if len(dataset) else []:
        it = dataset.items[dataset.views[i].item]
        found = boundary_curves(occupancy_function(model, dataset.inputs(i)),
                                dict(zip(it.boundary_names, it.coarse_loops)), curves)
        for name, g, c in zip(it.boundary_names, it.gt_loops, it.coarse_loops):
            curve = found[name]
            coverage.append(curve.coverage)
            if len(curve.points):
                dist.append(1e3 * polyline_closest(curve.points, g)[0].mean())
            coarse_dist.append(1e3 * polyline_closest(c, g)[0].mean())
    nan = float("nan")
    out["curve_mm"] = float(np.mean(dist)) if dist else nan
    out["curve_coverage"] = float(np.mean(coverage)) if coverage else nan
    out["coarse_curve_mm"] = float(np.mean(coarse_dist)) if coarse_dist else nan
    return out


def train_boundary(data_dir: str | os.PathLike, out_dir: str | os.PathLike, config: BoundaryTrainConfig,
                   command: str | None = None, resume: bool = False) -> TrainResult:
    """Train the boundary predictor on the synthesis at ``data_dir``; writes ``out_dir``
    (``boundary_predictor.safetensors``, loaded by ``models.boundary.load_boundary_predictor``,
    ``resume.safetensors``, ``loss_curve.png``, ``manifest.json``). Bad input raises
    ``ValueError`` before anything is written."""
    check_out_dir(out_dir, resume)
    data_dir = Path(data_dir)
    index, _ = open_synthesis(data_dir)
    seed = config.train.seed
    t0 = time.perf_counter()
    train_set = load_boundary_dataset(index, "train", config.model, config.queries, config.augment, seed)
    val_set = load_boundary_dataset(index, "test", config.model, config.queries,
                                    dataclasses.replace(config.augment, enabled=False), seed)
    load_s = time.perf_counter() - t0
    if len(train_set) == 0:
        raise ValueError(f"{data_dir}: no training samples (train split empty or without usable views)")
    seed_everything(seed)
    model = BoundaryPredictor(config.model)
    counts = {"train_samples": len(train_set), "val_samples": len(val_set), "train_items": len(train_set.items),
              "val_items": len(val_set.items), "categories": list(index.categories), "data_load_s": round(load_s, 1)}
    log.info("boundary predictor: %d train / %d val samples (data read in %.1f s)", len(train_set), len(val_set),
             load_s)
    metadata = {"command": command, "data": str(data_dir.resolve()), **counts,
                "boundary_config": dataclass_to_dict(config)}
    extra = {"inputs": {"data": str(data_dir)}, "boundary_config": dataclass_to_dict(config), "data_counts": counts}
    loss_fn = functools.partial(boundary_loss, kind=config.loss)
    metrics_fn = functools.partial(boundary_metrics, curves=config.curves, curve_samples=config.curve_samples)
    label = "BCE" if config.loss == "bce" else "L1"
    return train(model, train_set, val_set, loss_fn, config.train, out_dir, config.model, metrics_fn=metrics_fn,
                 metadata=metadata, manifest_extra=extra, name=CHECKPOINT_NAME,
                 loss_label=f"boundary-cylinder occupancy {label}", resume=resume)
