"""Where MediaPipe's landmarks sit on anny: rest-frame offsets learned on synthetic renders.

The body fit (``garverse.body.fit``) compares MediaPipe's 2D landmarks with anny's regressed COCO
keypoints. The two are not the same points: on clothed anny renders MediaPipe's shoulders sit ~3 %
of the torso size outside anny's, its ears ~3 % inside, its hips ~3 % below and its ankles ~3 %
above (medians over held-out views, printed by this module). Taken as equal, those biases bend the
fit (a body ~7 % too wide at the shoulders) and come back in its COCO keypoints.

Model (one 3-vector per keypoint, metres, anny's rest frame): MediaPipe's landmark k on a posed
body is anny's keypoint k with its regressor's vertices shifted by o_k at rest, i.e.

    x_k^MP = K_k LBS(X + o_k) = x_k + (sum_j w_kj R_j) o_k,     w_kj = sum_n K_kn W_nj,

K the keypoint regressor, W the skinning weights, R_j the bone rotations. The fit applies it by
shifting its keypoint moments (``reduced_rig``: m_kf += s_kf o_k), at no cost per iteration, and
still reports anny's own COCO keypoints.

Learning: clothed anny bodies (random adult shape, sampled pose, a category template and its
companion garment posed by transferred skinning, random appearance and background) rendered from
random cameras (``garverse.render``); MediaPipe pose on the crop around the rendered person (as the
detector's proposals give it); views where MediaPipe found someone else or swapped left and right
are dropped (counted); then

    min_o  sum_views sum_k v_k huber(|pi(x_k + R_k o_k) - u_k| / s) / sum v_k
           + lambda mean_k |o_k|^2 / sigma^2

(s the view's true torso size in pixels, v_k MediaPipe's visibility >= 0.5, huber delta 0.05,
lambda 1e-6, sigma 2 cm: a weak pull to zero for keypoints seen in few views), by L-BFGS, on 80 % of the views; the other 20 % measure it.

    python -m garverse.train.landmark_calibration [--views 240] [--workers 2] [--seed 0]
        [--out src/garverse/assets/mediapipe_landmark_offsets.json]

This module holds the model (the offsets, their objective and fit, the asset's reader and writer);
the trainer that renders and detects the views is ``garverse.train.landmark_calibration``.

The shipped asset (``load_landmark_offsets``) records its views, seed and held-out figures.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from garverse.core.visibility import LANDMARK_SEEN

ASSET = Path(__file__).resolve().parents[1] / "assets" / "mediapipe_landmark_offsets.json"
SCHEMA_VERSION = 1
HUBER_DELTA = 0.05
OFFSET_PRIOR_M = 0.02
OFFSET_PRIOR_WEIGHT = 1e-6
#: Depth clamp [m] of the projections (views keep the body in front of the camera).
MIN_DEPTH_M = 1e-6


@dataclass(frozen=True)
class CalibrationData:
    """Views for the calibration (N views, 23 anny COCO keypoints).

    Attributes:
        keypoints_world: (N, 23, 3) true anny keypoints, world frame, metres.
        keypoint_rotations: (N, 23, 3, 3) blended bone rotations sum_j w_kj R_j (rest -> posed).
        world_to_camera: (N, 4, 4); intrinsics (N, 4) fx, fy, cx, cy (pixels).
        landmarks_uv: (N, 23, 2) MediaPipe's landmarks in anny's keypoint order, pixels.
        visibility: (N, 23) MediaPipe's visibility (0 where no partner).
        torso_px: (N,) true torso size (mean shoulder-to-opposite-hip distance), pixels.
    """

    keypoints_world: np.ndarray
    keypoint_rotations: np.ndarray
    world_to_camera: np.ndarray
    intrinsics: np.ndarray
    landmarks_uv: np.ndarray
    visibility: np.ndarray
    torso_px: np.ndarray

    def __len__(self) -> int:
        return len(self.torso_px)

    def subset(self, index: np.ndarray) -> CalibrationData:
        return CalibrationData(*(getattr(self, f)[index] for f in self.__dataclass_fields__))


def project(points_world: np.ndarray, world_to_camera: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(N, K, 3) world points, (N, 4, 4), (N, 4) -> (N, K, 2) pixels (OpenCV pinhole)."""
    import torch

    from garverse.geometry.projection import project_points

    uv, _ = project_points(torch.as_tensor(points_world), torch.as_tensor(world_to_camera),
                           torch.as_tensor(intrinsics), MIN_DEPTH_M)
    return uv.numpy()


def torso_size_px(uv: np.ndarray) -> np.ndarray:
    """(..., >=13, 2) COCO-order keypoints -> (...,) mean of the shoulder-to-opposite-hip distances."""
    return 0.5 * (np.linalg.norm(uv[..., 5, :] - uv[..., 12, :], axis=-1)
                  + np.linalg.norm(uv[..., 6, :] - uv[..., 11, :], axis=-1))


def keypoint_rotation_weights(body) -> np.ndarray:
    """(23, J) w_kj = sum_n K_kn W_nj: how each keypoint's regressor is skinned."""
    from garverse.body.keypoints import keypoint_weights

    return (keypoint_weights(body).double() @ body.skin_weights.double()).numpy()


def landmark_offset_residuals(data: CalibrationData, offsets: np.ndarray) -> np.ndarray:
    """(N, 23) |pi(x_k + R_k o_k) - u_k| / s per view and keypoint (NaN where not seen)."""
    pred = project(data.keypoints_world + np.einsum("nkij,kj->nki", data.keypoint_rotations, offsets),
                   data.world_to_camera, data.intrinsics)
    r = np.linalg.norm(pred - data.landmarks_uv, axis=-1) / data.torso_px[:, None]
    return np.where(data.visibility >= LANDMARK_SEEN, r, np.nan)


def fit_landmark_offsets(data: CalibrationData, iterations: int = 200) -> np.ndarray:
    """The offsets o (23, 3) metres minimising the robust objective of the module docstring."""
    import torch

    from garverse.geometry.projection import project_points

    kp = torch.as_tensor(data.keypoints_world)
    rot = torch.as_tensor(data.keypoint_rotations)
    w2c = torch.as_tensor(data.world_to_camera)
    intr = torch.as_tensor(data.intrinsics)
    uv = torch.as_tensor(data.landmarks_uv)
    vis = torch.as_tensor(np.where(data.visibility >= LANDMARK_SEEN, data.visibility, 0.0))
    s = torch.as_tensor(data.torso_px)
    o = torch.zeros(kp.shape[1], 3, dtype=torch.float64, requires_grad=True)
    lam = OFFSET_PRIOR_WEIGHT / OFFSET_PRIOR_M ** 2

    def loss():
        pred, _ = project_points(kp + torch.einsum("nkij,kj->nki", rot, o), w2c, intr, MIN_DEPTH_M)
        r = (pred - uv).norm(dim=-1) / s[:, None]
        hub = torch.where(r < HUBER_DELTA, 0.5 * r ** 2, HUBER_DELTA * (r - 0.5 * HUBER_DELTA))
        return (vis * hub).sum() / vis.sum().clamp_min(1e-9) + lam * (o ** 2).sum(-1).mean()

    opt = torch.optim.LBFGS([o], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure():
        opt.zero_grad()
        v = loss()
        v.backward()
        return v

    opt.step(closure)
    out = o.detach().numpy().copy()
    out[vis.sum(0).numpy() == 0] = 0.0  # keypoints never observed (anny's small toes)
    return out


def summarise(data: CalibrationData, offsets: np.ndarray) -> dict:
    """Held-out figures: median residual and fraction within 0.1 torso per COCO-17 keypoint."""
    from garverse.body.keypoints import COCO17_LABELS

    out = {}
    for name, o in (("without_offsets", np.zeros_like(offsets)), ("with_offsets", offsets)):
        r = landmark_offset_residuals(data, o)[:, :17]
        out[name] = {"median_residual_torso": float(np.nanmedian(r)),
                     "within_0.1_torso": float(np.nanmean(r < 0.1) if np.isfinite(r).any() else 0.0),
                     "per_keypoint_median": {k: round(float(np.nanmedian(r[:, i])), 4)
                                             for i, k in enumerate(COCO17_LABELS)}}
    return out


def save_offsets(path: Path, offsets: np.ndarray, provenance: dict) -> None:
    from garverse.body.keypoints import COCO23_LABELS
    from garverse.io.atomic import write_json

    write_json(path, {"schema_version": SCHEMA_VERSION, "frame": "anny rest frame (world axes), metres",
                      "labels": list(COCO23_LABELS), "offsets_m": np.round(offsets, 6).tolist(),
                      **provenance})


def load_landmark_offsets(path: str | os.PathLike | None = None) -> np.ndarray:
    """(23, 3) float64 offsets of MediaPipe's landmarks from anny's COCO keypoints (rest frame, m)."""
    from garverse.body.keypoints import COCO23_LABELS

    p = Path(path) if path is not None else ASSET
    d = json.loads(p.read_text())
    if d.get("schema_version") != SCHEMA_VERSION or tuple(d.get("labels", ())) != COCO23_LABELS:
        raise ValueError(f"{p}: not a schema-{SCHEMA_VERSION} landmark offset file for anny's COCO-23 keypoints")
    o = np.asarray(d["offsets_m"], np.float64)
    if o.shape != (len(COCO23_LABELS), 3) or not np.isfinite(o).all():
        raise ValueError(f"{p}: offsets_m must be a finite (23, 3) array")
    return o


