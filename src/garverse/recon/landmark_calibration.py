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

    python -m garverse.recon.landmark_calibration [--views 240] [--workers 2] [--seed 0]
        [--out src/garverse/assets/mediapipe_landmark_offsets.json]

The shipped asset (``load_landmark_offsets``) records its views, seed and held-out figures.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from garverse.body.keypoints import COCO17_MIRROR

logger = logging.getLogger(__name__)

ASSET = Path(__file__).resolve().parents[1] / "assets" / "mediapipe_landmark_offsets.json"
SCHEMA_VERSION = 1
HUBER_DELTA = 0.05
OFFSET_PRIOR_M = 0.02
OFFSET_PRIOR_WEIGHT = 1e-6
SEEN = 0.5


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
    pc = np.einsum("nij,nkj->nki", world_to_camera[:, :3, :3], points_world) + world_to_camera[:, None, :3, 3]
    z = np.maximum(pc[..., 2], 1e-6)
    fx, fy, cx, cy = (intrinsics[:, i, None] for i in range(4))
    return np.stack([fx * pc[..., 0] / z + cx, fy * pc[..., 1] / z + cy], -1)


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
    return np.where(data.visibility >= SEEN, r, np.nan)


def fit_landmark_offsets(data: CalibrationData, iterations: int = 200) -> np.ndarray:
    """The offsets o (23, 3) metres minimising the robust objective of the module docstring."""
    import torch

    kp = torch.as_tensor(data.keypoints_world)
    rot = torch.as_tensor(data.keypoint_rotations)
    w2c = torch.as_tensor(data.world_to_camera)
    intr = torch.as_tensor(data.intrinsics)
    uv = torch.as_tensor(data.landmarks_uv)
    vis = torch.as_tensor(np.where(data.visibility >= SEEN, data.visibility, 0.0))
    s = torch.as_tensor(data.torso_px)
    o = torch.zeros(kp.shape[1], 3, dtype=torch.float64, requires_grad=True)
    lam = OFFSET_PRIOR_WEIGHT / OFFSET_PRIOR_M ** 2

    def loss():
        x = kp + torch.einsum("nkij,kj->nki", rot, o)
        pc = torch.einsum("nij,nkj->nki", w2c[:, :3, :3], x) + w2c[:, None, :3, 3]
        z = pc[..., 2].clamp_min(1e-6)
        pred = torch.stack([intr[:, 0, None] * pc[..., 0] / z + intr[:, 2, None],
                            intr[:, 1, None] * pc[..., 1] / z + intr[:, 3, None]], -1)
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


# ---------------------------------------------------------------------------------------------
# calibration views


@functools.cache
def _template_skinning(category: str):
    from garverse.garment.bodyfit import mean_body_context
    from garverse.garment.skinning import transfer_skinning
    from garverse.garment.templates import get_template

    tmpl = get_template(category)
    mean = mean_body_context()
    return tmpl.mesh, transfer_skinning(tmpl.mesh.vertices, tmpl.mesh.faces, mean.vertices_rest,
                                        mean.skin_weights, 10)


def make_view(seed: int, index: int, image_size: int = 512, camera_config=None,
              keep_image: bool = False) -> dict:
    """Render one calibration view and run MediaPipe on it; a dict record (``status`` says whether
    it is usable: "ok", "no_person", "other_person" or "left_right_swapped").

    ``camera_config``: a ``garverse.render.cameras.CameraConfig`` (default: the synthesis cameras
    at ``image_size``); ``keep_image``: add the rendered "image" (H, W, 3) uint8 and MediaPipe's
    "observation" to the record."""
    import torch

    from garverse.body.anny_body import get_body
    from garverse.body.keypoints import keypoints_from_vertices
    from garverse.body.poses import sample_pose
    from garverse.core.body import BodyParams
    from garverse.core.categories import CATEGORIES
    from garverse.core.mesh import TriMesh
    from garverse.garment.bodyfit import body_context
    from garverse.recon.detect import _box_iou, _grow
    from garverse.recon.person import run_pose
    from garverse.render.cameras import CameraConfig, sample_camera
    from garverse.render.views import render_sample
    from garverse.synth import compose
    from garverse.synth.items import COMPANION, pose_garment, sample_phenotypes

    rng = np.random.default_rng([seed, index])
    body = get_body()
    category = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
    phen = sample_phenotypes(rng)
    pose = sample_pose(rng, body)
    params = BodyParams(torch.as_tensor(phen, dtype=torch.float32)[None], torch.as_tensor(pose)[None],
                        torch.zeros(1, 3))
    with torch.no_grad():
        st = body.forward(params)
        kp = keypoints_from_vertices(body, st.vertices_posed)[0].double().numpy()
    bone_t = st.bone_transforms[0]
    rot = np.einsum("kj,jab->kab", keypoint_rotation_weights(body), bone_t[:, :3, :3].double().numpy())
    ctx = body_context(phen)
    body_posed = st.vertices_posed[0].double().numpy()
    meshes = []
    for cat in (category, COMPANION[category]):
        if cat is None:
            continue
        mesh, skinning = _template_skinning(cat)
        v = pose_garment(mesh.vertices, mesh.faces, ctx, bone_t, None, 10, skinning)
        meshes.append(TriMesh(compose.resolve_collisions(v, body_posed, ctx.faces), mesh.faces))
    allv = np.concatenate([body_posed] + [m.vertices for m in meshes])
    cam_cfg = camera_config if camera_config is not None else CameraConfig(width=image_size, height=image_size)
    cam = sample_camera(rng, allv.min(0), allv.max(0), cam_cfg, points_world=allv)
    rs = render_sample(meshes[0], TriMesh(body_posed, ctx.faces), meshes[1:], cam, rng)
    record = {"index": index, "category": category, "keypoints_world": kp, "keypoint_rotations": rot,
              "world_to_camera": cam.world_to_camera,
              "intrinsics": np.array([cam.fx, cam.fy, cam.cx, cam.cy])}
    labels = rs.full.labels
    ys, xs = np.nonzero(labels > 0)
    truth_box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
    obs = run_pose(rs.image, _grow(truth_box, rs.image.shape, 0.25))
    if keep_image:
        record.update(image=rs.image, observation=obs)
    if obs is None:
        return {**record, "status": "no_person"}
    if _box_iou(obs.landmark_box, truth_box) < 0.5:
        return {**record, "status": "other_person"}
    uv, vis, _ = obs.to_body_keypoints()
    true_uv = cam.project(kp)[0]
    record.update(landmarks_uv=uv, visibility=vis, torso_px=float(torso_size_px(true_uv[:17])))
    seen = vis[:17] >= SEEN
    err = np.linalg.norm(uv[:17] - true_uv[:17], axis=1)[seen]
    err_swapped = np.linalg.norm(uv[list(COCO17_MIRROR)] - true_uv[:17], axis=1)[seen]
    if seen.sum() >= 4 and np.median(err_swapped) < 0.5 * np.median(err):
        return {**record, "status": "left_right_swapped"}
    return {**record, "status": "ok"}


def _make_view_star(args):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    return make_view(*args)


def collect_views(num_views: int, seed: int, workers: int = 1) -> tuple[CalibrationData, dict]:
    """Render and detect ``num_views`` views; the usable ones as CalibrationData, and counts."""
    jobs = [(seed, i) for i in range(num_views)]
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")  # the GL rasteriser is fork-unsafe
        with ctx.Pool(workers) as pool:
            records = []
            for r in pool.imap_unordered(_make_view_star, jobs):
                records.append(r)
                print(f"\rviews {len(records)}/{num_views}", end="", file=sys.stderr, flush=True)
    else:
        records = []
        for j in jobs:
            records.append(_make_view_star(j))
            print(f"\rviews {len(records)}/{num_views}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    records.sort(key=lambda r: r["index"])
    counts: dict[str, int] = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    ok = [r for r in records if r["status"] == "ok"]
    if not ok:
        raise RuntimeError(f"no usable calibration view among {num_views} ({counts})")
    fields = ("keypoints_world", "keypoint_rotations", "world_to_camera", "intrinsics", "landmarks_uv",
              "visibility", "torso_px")
    data = CalibrationData(*(np.stack([np.asarray(r[f], np.float64) for r in ok]) for f in fields))
    return data, counts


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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--holdout", type=float, default=0.2)
    ap.add_argument("--out", default=str(ASSET))
    ap.add_argument("--views-file", default=None,
                    help="NPZ of collected views: written after collecting, or read instead of rendering when it exists")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if args.views_file and Path(args.views_file).exists():
        with np.load(args.views_file) as z:
            data = CalibrationData(*(z[f] for f in CalibrationData.__dataclass_fields__))
            counts = json.loads(str(z["counts"]))
    else:
        data, counts = collect_views(args.views, args.seed, args.workers)
        if args.views_file:
            from garverse.io.atomic import atomic_path

            with atomic_path(args.views_file) as tmp, open(tmp, "wb") as fh:
                np.savez_compressed(fh, counts=json.dumps(counts),
                                    **{f: getattr(data, f) for f in CalibrationData.__dataclass_fields__})
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(data))
    n_test = max(1, int(round(args.holdout * len(data))))
    test, train = data.subset(order[:n_test]), data.subset(order[n_test:])
    offsets = fit_landmark_offsets(train)
    held_out = summarise(test, offsets)
    final = fit_landmark_offsets(data)  # shipped: all usable views
    prov = {"views_rendered": args.views, "view_status_counts": counts, "seed": args.seed,
            "views_used": len(data), "held_out_views": n_test,
            "held_out": held_out, "seconds": round(time.perf_counter() - t0, 1),
            "command": "python -m garverse.recon.landmark_calibration " + " ".join(argv or sys.argv[1:])}
    save_offsets(Path(args.out), final, prov)
    print(json.dumps({"view_status_counts": counts, "held_out": held_out}, indent=1))
    print(f"offsets (mm, rest frame):\n{np.round(final * 1000, 1)}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
