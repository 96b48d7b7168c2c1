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
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import dataclasses

    from PIL import Image

    from garverse.io.layout import RECONSTRUCTION_FILES as F
    from garverse.recon.reconstruct import ReconstructConfig, reconstruct_photo

    meta = json.loads((CCP / "labels.json").read_text())
    cats = {c: np.asarray(v) for c, v in meta["garverse_categories"].items()}
    val = json.loads((CCP / "split.json").read_text())["val"][:args.limit]
    cfg = ReconstructConfig()
    if args.no_fit:
        cfg = dataclasses.replace(cfg, silhouette_fit=None)
    ious, right, rows = [], [], []
    for pid in val:
        labels = np.asarray(Image.open(CCP / "labels" / f"{pid}.png"))
        unclear = np.isin(labels, cats["unclear"])
        out = Path(args.out) / pid
        try:
            report = reconstruct_photo(CCP / "images" / f"{pid}.jpg", out, cfg)
        except (ValueError, OSError) as exc:
            report = None
            print(json.dumps({"photo": pid, "error": str(exc)}), flush=True)
        found = {}
        for g in (report or {"garments": []})["garments"]:
            region = g["region"]
            gt = np.isin(labels, np.concatenate([cats[c] for c in REGION_CATEGORIES[region]]))
            pred = np.asarray(Image.open(out / F.garment(g["category"], "silhouette"))) > 127
            keep = ~unclear
            inter, union = (pred & gt & keep).sum(), ((pred | gt) & keep).sum()
            iou = float(inter / union) if union else 1.0
            counts = {c: int(np.isin(labels, cats[c]).sum()) for c in REGION_CATEGORIES[region]}
            truth = max(counts, key=counts.get) if max(counts.values()) > 0 else None
            found[g["category"]] = {"iou": round(iou, 4), "labelled": truth}
            ious.append(iou)
            if truth is not None:
                right.append(truth == g["category"])
        if report is None:  # every labelled garment region is missed
            for cs in (("top", "coat"), ("pant", "skirt"), ("dress",)):
                if np.isin(labels, np.concatenate([cats[c] for c in cs])).any():
                    ious.append(0.0)
        rows.append({"photo": pid, "garments": found})
        print(json.dumps(rows[-1]), flush=True)
    print(f"CCP val, {len(val)} photos: garment silhouette IoU median {statistics.median(ious):.3f}, "
          f"mean {statistics.mean(ious):.3f} over {len(ious)} garments; category right "
          f"{sum(right)}/{len(right)}")


if __name__ == "__main__":
    main()
