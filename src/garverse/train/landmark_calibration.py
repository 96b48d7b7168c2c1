"""Trainer of the MediaPipe-on-anny landmark offsets (``garverse.body.landmark_offsets``, whose
docstring gives the model and the objective): renders clothed anny bodies from random cameras, runs
MediaPipe on each, fits the offsets on 80 % of the usable views and measures them on the rest.

    python -m garverse.train.landmark_calibration [--views 240] [--workers 2] [--seed 0]
        [--out src/garverse/assets/mediapipe_landmark_offsets.json] [--views-file V.npz]
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

from garverse.body.keypoints import COCO17_MIRROR
from garverse.body.landmark_offsets import (ASSET, CalibrationData, fit_landmark_offsets, keypoint_rotation_weights,
                                            save_offsets, summarise, torso_size_px)
from garverse.core.visibility import LANDMARK_SEEN
from garverse.core.compute import configure_threads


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
    from garverse.body.phenotypes import sample_phenotypes
    from garverse.core.categories import CATEGORIES, category_spec
    from garverse.core.mesh import TriMesh
    from garverse.garment.bodyfit import body_context
    from garverse.garment.posing import pose_garment, resolve_collisions
    from garverse.geometry.iou import box_iou
    from garverse.vision.detect import grow_box
    from garverse.vision.person import run_pose
    from garverse.render.cameras import CameraConfig, sample_camera
    from garverse.render.views import render_sample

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
    for cat in (category, category_spec(category).companion):
        if cat is None:
            continue
        mesh, skinning = _template_skinning(cat)
        v = pose_garment(mesh.vertices, mesh.faces, ctx, bone_t, None, 10, skinning)
        meshes.append(TriMesh(resolve_collisions(v, body_posed, ctx.faces), mesh.faces))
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
    obs = run_pose(rs.image, grow_box(truth_box, rs.image.shape, 0.25))
    if keep_image:
        record.update(image=rs.image, observation=obs)
    if obs is None:
        return {**record, "status": "no_person"}
    if box_iou(obs.landmark_box, truth_box) < 0.5:
        return {**record, "status": "other_person"}
    uv, vis, _ = obs.to_body_keypoints()
    true_uv = cam.project(kp)[0]
    record.update(landmarks_uv=uv, visibility=vis, torso_px=float(torso_size_px(true_uv[:17])))
    seen = vis[:17] >= LANDMARK_SEEN
    err = np.linalg.norm(uv[:17] - true_uv[:17], axis=1)[seen]
    err_swapped = np.linalg.norm(uv[list(COCO17_MIRROR)] - true_uv[:17], axis=1)[seen]
    if seen.sum() >= 4 and np.median(err_swapped) < 0.5 * np.median(err):
        return {**record, "status": "left_right_swapped"}
    return {**record, "status": "ok"}


def _make_view_star(args):
    configure_threads()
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
            "command": "python -m garverse.train.landmark_calibration " + " ".join(argv or sys.argv[1:])}
    save_offsets(Path(args.out), final, prov)
    print(json.dumps({"view_status_counts": counts, "held_out": held_out}, indent=1))
    print(f"offsets (mm, rest frame):\n{np.round(final * 1000, 1)}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
