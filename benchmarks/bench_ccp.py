"""``garverse reconstruct`` on CCP val photos against their pixel labels (issue 8's real-photo
benchmark): the silhouette IoU of each reconstructed garment's projection with its labelled mask,
and whether its category matches the labels.

    .venv/bin/python benchmarks/bench_ccp.py [--limit 90] [--out /tmp/garverse_bench_ccp] [--no-fit]

A garment's labelled mask is the union of the CCP labels of the categories of its region (upper:
top + coat; lower: pant + skirt; full: dress + coat), as listed in ``ccp/labels.json``
``garverse_categories``; CCP's ``unclear`` pixels are ignored (neither counted nor penalised). The
predicted mask is the garment's visible silhouette (``<category>_silhouette.png``, original photo
size). The category is counted right when it is the labelled category with the most pixels in its
region. Photos where reconstruction fails count as IoU 0 for every labelled garment region.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np

from _machine import print_machine

CCP = Path(__file__).resolve().parents[2] / "shared" / "data" / "ccp"
REGION_CATEGORIES = {"upper": ("top", "coat"), "lower": ("pant", "skirt"), "full": ("dress", "coat")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=90, help="the first N val photos")
    ap.add_argument("--out", default="/tmp/garverse_bench_ccp")
    ap.add_argument("--no-fit", action="store_true")
    ap.add_argument("--garment-masks", default="parser", choices=("parser", "grabcut"))
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import dataclasses

    from PIL import Image

    from garverse.core.categories import CATEGORIES
    from garverse.io.layout import RECONSTRUCTION_FILES as F
    from garverse.vision.parsed_masks import PRESENCE_MIN_FRACTION
    from garverse.recon.reconstruct import ReconstructConfig, reconstruct_photo

    meta = json.loads((CCP / "labels.json").read_text())
    cats = {c: np.asarray(v) for c, v in meta["garverse_categories"].items()}
    val = json.loads((CCP / "split.json").read_text())["val"][:args.limit]
    cfg = ReconstructConfig()
    cfg = dataclasses.replace(cfg, body=dataclasses.replace(cfg.body, garment_masks=args.garment_masks))
    if args.no_fit:
        cfg = dataclasses.replace(cfg, silhouette_fit=None)
    ious, right, rows, cat_ious = [], [], [], []
    for pid in val:
        labels = np.asarray(Image.open(CCP / "labels" / f"{pid}.png"))
        keep = ~np.isin(labels, cats["unclear"])
        n_person = max(int((labels != 0).sum()), 1)
        labelled = {c: np.isin(labels, cats[c]) for c in CATEGORIES}
        present = {c for c, m in labelled.items() if m.sum() >= PRESENCE_MIN_FRACTION * n_person}
        out = Path(args.out) / pid
        try:
            report = reconstruct_photo(CCP / "images" / f"{pid}.jpg", out, cfg)
        except (ValueError, OSError) as exc:
            report = None
            print(json.dumps({"photo": pid, "error": str(exc)}), flush=True)

        def iou(pred, gt):
            inter, union = (pred & gt & keep).sum(), ((pred | gt) & keep).sum()
            return float(inter / union) if union else 1.0

        found = {}
        for g in (report or {"garments": []})["garments"]:
            region = g["region"]
            gt = np.any([labelled[c] for c in REGION_CATEGORIES[region]], axis=0)
            pred = np.asarray(Image.open(out / F.garment(g["category"], "silhouette"))) > 127
            counts = {c: int(labelled[c].sum()) for c in REGION_CATEGORIES[region]}
            truth = max(counts, key=counts.get) if max(counts.values()) > 0 else None
            found[g["category"]] = {"iou": round(iou(pred, gt), 4), "labelled": truth,
                                    "category_iou": round(iou(pred, labelled[g["category"]]), 4)}
            ious.append(iou(pred, gt))
            if truth is not None:
                right.append(truth == g["category"])
            if g["category"] in present or labelled[g["category"]].any():
                cat_ious.append(found[g["category"]]["category_iou"])
            else:  # a garment the labels do not have
                cat_ious.append(0.0)
        cat_ious += [0.0] * len(present - set(found))  # labelled garments not reconstructed
        if report is None:  # every labelled garment region is missed
            for cs in (("top", "coat"), ("pant", "skirt"), ("dress",)):
                if np.isin(labels, np.concatenate([cats[c] for c in cs])).any():
                    ious.append(0.0)
        rows.append({"photo": pid, "garments": found, "labelled": sorted(present)})
        print(json.dumps(rows[-1]), flush=True)
    print(f"CCP val, {len(val)} photos: garment silhouette IoU (region labels) median {statistics.median(ious):.3f}, "
          f"mean {statistics.mean(ious):.3f} over {len(ious)} garments; category right "
          f"{sum(right)}/{len(right)}")
    print(f"per-category IoU (each reconstructed garment against its category's labels; labelled garments "
          f"missed and garments the labels lack count 0): median {statistics.median(cat_ious):.3f}, "
          f"mean {statistics.mean(cat_ious):.3f} over {len(cat_ious)}")

if __name__ == "__main__":
    main()
