"""Benchmark of ``garverse body`` on the real photos (issue 4): timings and accuracy.

    .venv/bin/python benchmarks/bench_body.py [--runs 3] [--out /tmp/garverse_bench_body]
    .venv/bin/python benchmarks/bench_body.py --synthetic SYNTH_DIR [--out DIR]

Prints, per photo, the median over runs of each step's wall time, and:
* coco_000000000785: PCK@0.1 of the fitted body's projected 17 COCO keypoints against the ground
  truth, threshold 0.1 x torso size, torso size = mean of the two shoulder-to-opposite-hip
  distances of the ground truth (pixels); the same for MediaPipe's own landmarks (the ceiling of a
  fit to them); person-mask IoU against the COCO polygon;
* ryota: person-mask IoU against ryota_mask.png.
Overlays are left in the output directory. Wall times are inflated by other load on a shared
machine, so the process CPU time of each photo and the load average are printed beside them.

``--synthetic DIR`` (a ``garverse synth`` output with renders) instead runs the body stage on every
``DIR/fine/<category>/<i>/renders/view_XX/image.png`` and compares with the true body and masks:
* MPJPE (mm) over :data:`MPJPE_JOINTS` (anny bone heads: hips, knees, ankles, shoulders, elbows,
  wrists, neck, head), each body in its own camera's frame (fitting camera / render camera), after
  subtracting the hip midpoint (root): mean_j |x_j - y_j|; PA-MPJPE the same after the similarity
  (rotation, translation, scale) Procrustes alignment of the fitted joints onto the true ones;
* garment-mask IoU of the category's mask (top/coat -> upper, skirt/pant -> lower, dress -> full;
  when the predicted layout differs, e.g. "full" for a top, the predicted mask of that layout is
  used, so a layout error costs IoU) against the rendered target-garment ``mask_visible.png``
  (visible) and ``mask_amodal.png`` (amodal).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
from PIL import Image, ImageDraw

from _machine import print_machine
from garverse.recon.body_stage import BodyStageConfig, run_body_stage
from garverse.geometry.iou import mask_iou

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


#: anny bones whose heads are the joints of the synthetic MPJPE.
MPJPE_JOINTS = ("upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R",
                "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R",
                "neck01", "head")
#: Below this person-mask IoU with the rendered person, the person found is someone else (a person
#: in the background photo, e.g. the astronaut) and the view counts as a detection failure.
WRONG_PERSON_MASK_IOU = 0.5
CATEGORY_PART = {"top": "upper", "coat": "upper", "skirt": "lower", "pant": "lower", "dress": "full"}


def mpjpe_mm(pred: np.ndarray, true: np.ndarray, root: list[int]) -> tuple[float, float]:
    """(MPJPE, PA-MPJPE) in mm of (N, 3) metre joints; MPJPE root-aligned on the mean of ``root``."""
    from garverse.evaluate.joints import mpjpe, pa_mpjpe

    return 1000 * mpjpe(pred, true, root), 1000 * pa_mpjpe(pred, true)


def _joints_camera(body, params, world_to_camera) -> np.ndarray:
    with torch.no_grad():
        j = body.forward(params).joints_posed[0].double().numpy()
    j = j[[body.bone_index(b) for b in MPJPE_JOINTS]]
    w2c = np.asarray(world_to_camera, np.float64)
    return j @ w2c[:3, :3].T + w2c[:3, 3]


def run_synthetic(root: Path, out: Path, garment_masks: str = "parser", per_category: int | None = None,
                  split: str | None = None, parser_model: str | None = None) -> None:
    from garverse.body.anny_body import get_body
    from garverse.geometry.iou import box_iou
    from garverse.core.body import BodyParams
    from garverse.recon.body_stage import body_part_masks, process_photo, render_overlay

    body = get_body()
    rows = []
    views = sorted(root.glob("fine/*/*/renders/view_*/image.png"))
    if split is not None:  # only the synthesis's train or test split (a parser trained on renders)
        from garverse.io.synth_items import read_synth_index

        index = read_synth_index(root)
        views = [v for v in views if int(v.parent.parent.parent.name) in
                 getattr(index.split[v.parent.parent.parent.parent.name], split)]
    if per_category is not None:  # the first N samples of each category
        keep = {}
        for v in views:
            sample = v.parent.parent.parent
            keep.setdefault(sample.parent.name, [])
            if sample not in keep[sample.parent.name]:
                keep[sample.parent.name].append(sample)
        chosen = {s for ss in keep.values() for s in ss[:per_category]}
        views = [v for v in views if v.parent.parent.parent in chosen]
    stage = BodyStageConfig(garment_masks=garment_masks, parser_model=parser_model)
    if not views:
        raise SystemExit(f"no renders under {root}/fine/*/*/renders/view_*/image.png")
    for img_path in views:
        view = img_path.parent
        sample = view.parent.parent
        cat = sample.parent.name
        key = f"{cat}/{sample.name}/{view.name}"
        labels = np.asarray(Image.open(view / "labels.png"))
        try:
            res = process_photo(img_path, stage)
            # backgrounds are real photos that may show people (the astronaut): like COCO's
            # annotation, the truth names the person to evaluate -- the one whose landmark box
            # best overlaps the rendered person's box
            ys, xs = np.nonzero(labels > 0)
            truth_box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
            overlaps = [box_iou(b, truth_box) for b in res.people_boxes]
            best = int(np.argmax(overlaps))
            if best != 0:
                print(f"{key}: {res.num_people} people found, evaluating #{best} (the rendered one)")
                res = process_photo(img_path, dataclasses.replace(stage, person=best))
            person_iou = mask_iou(res.person_mask, labels > 0)
            if person_iou < WRONG_PERSON_MASK_IOU:
                raise ValueError(f"the rendered person was not found (person-mask IoU {person_iou:.2f} "
                                 f"with the rendered one; {res.num_people} person(s) found)")
        except ValueError as exc:  # no person found, or only people of the background photo
            print(f"{key}: failed: {exc}")
            rows.append({"key": key, "category": cat, "failed": True, "reason": str(exc)})
            continue
        true_params = BodyParams.from_dict(json.loads((sample / "body.json").read_text()))
        cam = json.loads((view / "render.json").read_text())["camera"]
        jt = _joints_camera(body, true_params, cam["world_to_camera"])
        jp = _joints_camera(body, res.fit.params, res.fit.camera.world_to_camera)
        root_ids = [MPJPE_JOINTS.index("upperleg01.L"), MPJPE_JOINTS.index("upperleg01.R")]
        e, pa = mpjpe_mm(jp, jt, root_ids)
        part = CATEGORY_PART[cat]
        m = res.masks
        vis_t = np.asarray(Image.open(view / "mask_visible.png")) > 127
        amo_t = np.asarray(Image.open(view / "mask_amodal.png")) > 127
        if m.source == "parser":  # the found garment that overlaps the target most (any category)
            best = max(m.garments, key=lambda g: (g.visible & vis_t).sum(), default=None)
            part = "parser"
        elif m.layout == "full":
            part = "full"
        elif part == "full":  # a dress read as top + skirt
            part = "upper+lower"

        def pred(kind):
            if part == "parser":
                return getattr(best, kind) if best is not None else np.zeros_like(vis_t)
            if part == "upper+lower":
                return getattr(m, f"upper_{kind}") | getattr(m, f"lower_{kind}")
            return getattr(m, f"{part}_{kind}")

        row = {"key": key, "category": cat, "failed": False, "mpjpe_mm": e, "pa_mpjpe_mm": pa,
               "layout": m.layout, "found": (best.category if best is not None else None) if part == "parser"
               else m.layout, "iou_visible": mask_iou(pred("visible"), vis_t),
               "iou_amodal": mask_iou(pred("amodal"), amo_t),
               "unseen_keypoints": len(res.fit.unseen_keypoints), "seconds": sum(
                   v for k, v in res.timings_s.items() if "." not in k)}
        rows.append(row)
        print(f"{key}: MPJPE {e:.0f} mm, PA-MPJPE {pa:.0f} mm, layout {m.layout}, IoU visible "
              f"{row['iou_visible']:.3f} amodal {row['iou_amodal']:.3f}")
        outline, _, _ = body_part_masks(res.fit, body.faces, body.skin_weights.numpy(), body.bone_labels,
                                        res.image.size)
        (out / "synthetic").mkdir(parents=True, exist_ok=True)
        Image.fromarray(render_overlay(res, outline)).save(out / "synthetic" / (key.replace("/", "_") + ".png"))
    ok = [r for r in rows if not r["failed"]]
    print(f"\nsynthetic: {len(ok)} of {len(rows)} views fitted (failures excluded from the means)")
    for cat in sorted({r["category"] for r in rows}) + ["all"]:
        sel = [r for r in ok if cat in ("all", r["category"])]
        if not sel:
            continue
        f = {k: np.mean([r[k] for r in sel]) for k in ("mpjpe_mm", "pa_mpjpe_mm", "iou_visible", "iou_amodal")}
        print(f"  {cat:6s} n={len(sel):2d}  MPJPE {f['mpjpe_mm']:.0f} mm  PA-MPJPE {f['pa_mpjpe_mm']:.0f} mm  "
              f"mask IoU visible {f['iou_visible']:.3f} amodal {f['iou_amodal']:.3f}  "
              f"layouts {dict(zip(*np.unique([r['layout'] for r in sel], return_counts=True)))}")
    (out / "synthetic").mkdir(parents=True, exist_ok=True)
    (out / "synthetic" / "results.json").write_text(json.dumps(rows, indent=1))
    print(f"  overlays and results.json: {out / 'synthetic'}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default="/tmp/garverse_bench_body")
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--synthetic", default=None, help="garverse synth output directory (with renders)")
    ap.add_argument("--garment-masks", default="parser", choices=("parser", "grabcut"))
    ap.add_argument("--per-category", type=int, default=None, help="--synthetic: the first N samples per category")
    ap.add_argument("--split", default=None, choices=("train", "test"), help="--synthetic: only this split's samples")
    ap.add_argument("--parser-model", default=None, help="garment parser checkpoint (default: the shipped one)")
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    data = Path(args.data)
    out = Path(args.out)
    if args.synthetic:
        run_synthetic(Path(args.synthetic), out, args.garment_masks, args.per_category, args.split, args.parser_model)
        return
    for name in ("coco_000000000785.jpg", "ryota.png"):
        timings: dict[str, list[float]] = {}
        cpu = []
        for r in range(args.runs):
            c0 = time.process_time()
            rep = run_body_stage(data / name, out / Path(name).stem, BodyStageConfig())
            cpu.append(time.process_time() - c0)
            for k, v in rep["timings_s"].items():
                timings.setdefault(k, []).append(v)
        med = {k: round(statistics.median(v), 3) for k, v in timings.items()}
        print(f"{name}: median of {args.runs} runs (s): {json.dumps(med)}")
        print(f"  process CPU time per photo (median): {statistics.median(cpu):.2f} s; "
              f"load average {os.getloadavg()[0]:.2f}")
        person = np.asarray(Image.open(out / Path(name).stem / "person_mask.png")) > 127
        if name.startswith("coco"):
            kp, poly = coco_truth(data / "coco_000000000785.json")
            score, err = pck(rep["keypoints_uv_fitted_original_px"], kp)
            print(f"  PCK@0.1 (torso) fitted body: {score:.3f}; per-keypoint error px: {np.round(err).astype(int).tolist()}")
            from garverse.io.image import load_image
            from garverse.vision.person import run_pose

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
