"""Garment masks and categories on CCP val (issue 11): the learned garment parser against today's
GrabCut masks with rule-based categories, on the same person detection, side by side.

    .venv/bin/python benchmarks/bench_parser.py [--limit 90] [--split val] [--parser CKPT]
                                                [--out /tmp/garverse_bench_parser]

For each photo, MediaPipe finds the person (``vision.detect.find_people``, the largest, its mask as
``garverse body`` keeps it); then
* **parser**: ``vision.parsed_masks.parse_person`` (the default of ``garverse body``);
* **grabcut**: ``vision.masks.garment_masks`` (visible masks; no body fit, so no amodal masks are
  compared) with ``vision.categories.guess_categories``.

Ground truth: CCP's pixel labels mapped to our categories (``labels.json`` ``garverse_categories``),
``unclear`` pixels ignored. A category is *present* in the labels when it covers at least
``PRESENCE_MIN_FRACTION`` of the labelled person's pixels (the threshold the parser uses; CCP's
stray pixels of a garment, e.g. a glimpse of a top under a coat, do not count).

Figures (per method):
* IoU per category: per photo where the category is present in the labels or predicted, IoU of
  its predicted mask against its labelled mask; mean over those photos;
* union IoU: all garment masks together against all labelled garments, mean over photos;
* presence accuracy: over (photo, category) pairs, predicted presence == labelled presence; and
  the share of photos whose whole set of categories is right;
* layout accuracy: "two-piece" (an upper garment -- top or coat -- and a lower one -- pant or
  skirt) against "one-piece" (anything else: a dress, a long coat alone...), labelled vs predicted;
* per-garment confusion: each labelled garment (category present) against the predicted category
  covering most of its pixels ("missed" when none covers 10 %);
* parser time per photo (median; parse + refine + read, one thread).
Contact sheets (photo | labels in the parser's classes, unclear white | parser | grabcut) of every
photo are written to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import print_machine

CCP = Path(__file__).resolve().parents[2] / "shared" / "data" / "ccp"
CATS = ("top", "coat", "pant", "skirt", "dress")


def layout_of(cats) -> str:
    cats = set(cats)
    return "two-piece" if cats & {"top", "coat"} and cats & {"pant", "skirt"} else "one-piece"


def iou(a: np.ndarray, b: np.ndarray, keep: np.ndarray) -> float:
    u = ((a | b) & keep).sum()
    return float(((a & b) & keep).sum() / u) if u else 1.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--split", default="val", choices=("val", "train"))
    ap.add_argument("--parser", default=None,
                    help="parser checkpoint for every photo (default: the shipped one, and the shipped cut-head one "
                         "where the frame cut the head off, as garverse body chooses)")
    ap.add_argument("--out", default="/tmp/garverse_bench_parser")
    ap.add_argument("--cut-head", action="store_true",
                    help="remove each photo's rows above a line a quarter of the way from the shoulders to the "
                         "mouth (of the intact photo's reading), in the photo and its labels: people cut off "
                         "at the shoulders")
    ap.add_argument("--no-grabcut", action="store_true", help="the parser only (faster)")
    ap.add_argument("--no-head-room", action="store_true",
                    help="frame the parser on the person's box only (no room made for a head cut off by the frame)")
    ap.add_argument("--presence-power", type=float, default=None,
                    help="override vision.parsed_masks.PRESENCE_POWER (parsers with the image-level head)")
    args = ap.parse_args()
    if args.presence_power is not None:
        import garverse.vision.parsed_masks as pm_module

        pm_module.PRESENCE_POWER = args.presence_power
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import cv2
    from PIL import Image

    from garverse.core.visibility import MASK_THRESHOLD
    from garverse.recon.body_stage import _largest_component_near, choose_parser, head_cut_off, person_box
    from garverse.vision.categories import guess_categories
    from garverse.vision.detect import NoPersonError, find_people
    from garverse.vision.masks import garment_masks
    from garverse.vision.parsed_masks import PRESENCE_MIN_FRACTION, labels_colour_image, parse_person
    from garverse.vision.parser import CLASS_COLOURS, PARSER_CLASSES, ensemble_parsers, load_parser

    from garverse.train.parser import ccp_class_lut, read_ccp
    from garverse.vision.parser import IGNORE_LABEL

    class_lut = ccp_class_lut(read_ccp(CCP))
    meta = json.loads((CCP / "labels.json").read_text())
    cats = {c: np.asarray(v) for c, v in meta["garverse_categories"].items()}
    ids = json.loads((CCP / "split.json").read_text())[args.split][:args.limit]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    methods = ("parser",) if args.no_grabcut else ("parser", "grabcut")
    per_cat = {m: {c: [] for c in CATS} for m in methods}
    union = {m: [] for m in methods}
    pairs = {m: [] for m in methods}
    sets = {m: [] for m in methods}
    layouts = {m: [] for m in methods}
    confusion = {m: {c: {p: 0 for p in CATS + ("missed",)} for c in CATS} for m in methods}
    times, failures, garment_rows = [], [], []
    cut_head_photos = 0  # photos the cut-head parser read
    for pid in ids:
        rgb = np.asarray(Image.open(CCP / "images" / f"{pid}.jpg").convert("RGB"))
        lab = np.asarray(Image.open(CCP / "labels" / f"{pid}.png"))
        if args.cut_head:
            uv0 = find_people(rgb)[0][0].landmarks_uv
            shoulder_v, mouth_v = min(uv0[11, 1], uv0[12, 1]), max(uv0[9, 1], uv0[10, 1])
            cut = int(max(0, shoulder_v - 0.25 * (shoulder_v - mouth_v)))
            rgb, lab = np.ascontiguousarray(rgb[cut:]), np.ascontiguousarray(lab[cut:])
        keep = ~np.isin(lab, cats["unclear"])
        gt = {c: np.isin(lab, cats[c]) for c in CATS}
        n_person = max(int((lab != 0).sum()), 1)
        gt_present = {c for c in CATS if gt[c].sum() >= PRESENCE_MIN_FRACTION * n_person}
        gt_union = np.any([gt[c] for c in CATS], axis=0)
        pred: dict[str, dict[str, np.ndarray]] = {}
        try:
            people, _ = find_people(rgb)
        except NoPersonError:
            people = []
        if people:
            obs = people[0]
            uv, vis, _ = obs.to_body_keypoints()
            pm = _largest_component_near(obs.mask >= MASK_THRESHOLD, obs.landmark_box)
            t = time.perf_counter()
            box = person_box(pm, obs.landmark_box) if args.no_head_room else \
                person_box(pm, obs.landmark_box, obs.landmarks_uv, obs.visibility)
            # as garverse body: the shipped parser, or the cut-head one where the frame cut the head off
            cut_head = head_cut_off(pm, obs.landmarks_uv, obs.visibility)
            cut_head_photos += int(cut_head and args.parser is None)
            if args.parser is not None and "," in args.parser:  # an ensemble of checkpoints
                parser = ensemble_parsers([load_parser(x) for x in args.parser.split(",")])
            else:
                parser = load_parser(choose_parser(args.parser, cut_head))
            parsed = parse_person(parser, rgb, pm, box)
            times.append(time.perf_counter() - t)
            pred["parser"] = {g.category: g.visible for g in parsed.garments}
            garment_rows += [{"photo": pid, "category": g.category, "confidence": round(g.confidence, 3),
                              "area_fraction": g.evidence["area_fraction"], "presence": g.evidence.get("presence"),
                              "labelled": g.category in gt_present}
                             for g in parsed.garments]
            if not args.no_grabcut:
                gm = garment_masks(rgb, pm, uv, vis)
                pred["grabcut"] = {}
                for g in guess_categories(gm, uv, vis):
                    pred["grabcut"][g.category] = getattr(gm, f"{g.region}_visible")
            parser_img = labels_colour_image(parsed.labels)[:rgb.shape[0]]
        else:
            failures.append(pid)
            pred = {m: {} for m in methods}
            parser_img = np.zeros_like(rgb)
        row = {"photo": pid, "labelled": sorted(gt_present)}
        for m in methods:
            p = pred[m]
            empty = np.zeros(lab.shape, bool)
            for c in CATS:
                if c in gt_present or c in p:
                    per_cat[m][c].append(iou(p.get(c, empty), gt[c], keep))
            pu = np.any([v for v in p.values()], axis=0) if p else empty
            union[m].append(iou(pu, gt_union, keep))
            pairs[m] += [(c in p) == (c in gt_present) for c in CATS]
            sets[m].append(set(p) == gt_present)
            layouts[m].append(layout_of(p) == layout_of(gt_present))
            for c in gt_present:
                cover = {q: int((v & gt[c]).sum()) for q, v in p.items()}
                best = max(cover, key=cover.get) if cover else None
                confusion[m][c][best if best is not None and cover[best] >= 0.1 * gt[c].sum() else "missed"] += 1
            row[m] = {"found": sorted(p), "union_iou": round(union[m][-1], 3)}
        print(json.dumps(row), flush=True)
        # contact sheet: photo | labels | parser | grabcut
        lut = np.array([CLASS_COLOURS[c] for c in PARSER_CLASSES] + [(255, 255, 255)], np.uint8)
        gt_cls = class_lut[lab]
        gt_img = lut[np.where(gt_cls == IGNORE_LABEL, len(PARSER_CLASSES), gt_cls)]
        gc_img = np.zeros_like(rgb)
        for c, v in pred.get("grabcut", {}).items():
            gc_img[v] = lut[PARSER_CLASSES.index(c)]
        sheet = np.concatenate([rgb, gt_img, parser_img, gc_img], 1)
        for k, name in enumerate(("photo", "labels", "parser", "grabcut")):
            cv2.putText(sheet, name, (k * rgb.shape[1] + 5, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2)
        Image.fromarray(sheet).save(out / f"{pid}.jpg", quality=85)

    def mean(v):
        return round(float(np.mean(v)), 3) if v else None

    summary = {"photos": len(ids), "no_person_found": failures,
               "parser_seconds_median": round(statistics.median(times), 3) if times else None,
               "cut_head_parser_photos": cut_head_photos}
    for m in methods:
        summary[m] = {"iou_per_category": {c: mean(per_cat[m][c]) for c in CATS},
                      "iou_per_category_n": {c: len(per_cat[m][c]) for c in CATS},
                      "union_iou": mean(union[m]), "presence_accuracy_pairs": mean(pairs[m]),
                      "presence_all_right": mean(sets[m]), "layout_accuracy": mean(layouts[m]),
                      "confusion": confusion[m]}
    print(json.dumps(summary, indent=1))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "garments.json").write_text(json.dumps(garment_rows, indent=0))


if __name__ == "__main__":
    main()
