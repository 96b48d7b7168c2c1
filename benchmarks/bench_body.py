"""Benchmark of ``garverse body`` on the real photos (issue 4): timings and accuracy.

    .venv/bin/python benchmarks/bench_body.py [--runs 3] [--out /tmp/garverse_bench_body]

Prints, per photo, the median over runs of each step's wall time, and:
* coco_000000000785: PCK@0.1 of the fitted body's projected 17 COCO keypoints against the ground
  truth, threshold 0.1 x torso size, torso size = mean of the two shoulder-to-opposite-hip
  distances of the ground truth (pixels); the same for MediaPipe's own landmarks (the ceiling of a
  fit to them); person-mask IoU against the COCO polygon;
* ryota: person-mask IoU against ryota_mask.png.
Overlays are left in the output directory.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
from PIL import Image, ImageDraw

from garverse.body.keypoints import COCO17_LABELS
from garverse.recon.body_stage import BodyStageConfig, run_body_stage
from garverse.recon.masks import mask_iou

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def coco_truth(json_path: Path):
    d = json.loads(json_path.read_text())
    ann = d["annotations"][0]
    kp = np.array(ann["keypoints"], np.float64).reshape(-1, 3)
    w, h = d["image"]["width"], d["image"]["height"]
    m = Image.new("L", (w, h), 0)
    for poly in ann["segmentation"]:
        ImageDraw.Draw(m).polygon(poly, fill=1)
    return kp, np.asarray(m) > 0


def pck(pred_uv, kp, frac=0.1):
    torso = np.mean([np.linalg.norm(kp[5, :2] - kp[12, :2]), np.linalg.norm(kp[6, :2] - kp[11, :2])])
    v = kp[:, 2] > 0
    err = np.linalg.norm(np.asarray(pred_uv)[:17] - kp[:, :2], axis=1)
    return float((err[v] < frac * torso).mean()), err


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default="/tmp/garverse_bench_body")
    ap.add_argument("--data", default=str(DATA))
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = Path(args.data)
    out = Path(args.out)
    for name in ("coco_000000000785.jpg", "ryota.png"):
        timings: dict[str, list[float]] = {}
        for r in range(args.runs):
            rep = run_body_stage(data / name, out / Path(name).stem, BodyStageConfig())
            for k, v in rep["timings_s"].items():
                timings.setdefault(k, []).append(v)
        med = {k: round(statistics.median(v), 3) for k, v in timings.items()}
        print(f"{name}: median of {args.runs} runs (s): {json.dumps(med)}")
        person = np.asarray(Image.open(out / Path(name).stem / "person_mask.png")) > 127
        if name.startswith("coco"):
            kp, poly = coco_truth(data / "coco_000000000785.json")
            score, err = pck(rep["keypoints_uv_fitted_original_px"], kp)
            print(f"  PCK@0.1 (torso) fitted body: {score:.3f}; per-keypoint error px: {np.round(err).astype(int).tolist()}")
            from garverse.io.image import load_image
            from garverse.recon.person import run_pose

            obs = run_pose(load_image(data / name).rgb)
            uv, _, _ = obs.to_body_keypoints()
            mp_score, _ = pck(uv, kp)
            print(f"  PCK@0.1 (torso) MediaPipe landmarks themselves: {mp_score:.3f}")
            print(f"  person-mask IoU vs COCO polygon: {mask_iou(person, poly):.3f}")
        else:
            gt = np.asarray(Image.open(data / "ryota_mask.png").convert("L")) > 127
            print(f"  person-mask IoU vs ryota_mask.png: {mask_iou(person, gt):.3f}")
        print(f"  overlay: {out / Path(name).stem / 'overlay.png'}")


if __name__ == "__main__":
    main()
