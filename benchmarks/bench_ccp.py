"""``garverse reconstruct`` on CCP val photos against their pixel labels (issue 8's real-photo
benchmark): the silhouette IoU of each reconstructed garment's projection with its labelled mask,
and whether its category matches the labels.

    .venv/bin/python benchmarks/bench_ccp.py [--limit 90] [--out /tmp/garverse_bench_ccp] [--no-fit]
        [--level coarse|fine] [--registration full|quick|refine] [--body-weight W] [--split val|train]
        [--no-free-form] [--body-deep-weight W] [--layering body|sheet|vertex] [--no-covered-hidden]
        [--no-shown-under]

The last four are session 14's settings of the fit and the layering (docs/silhouette.md, "The
layer order"), to compare each with what came before.

``--level coarse`` (default) measures the coarse garments, ``fine`` the fine level's (the shipped
fine networks, registered with ``register.curve_targets.register_to_curves``): the same files, so
the same measures.

A garment's labelled mask is the union of the CCP labels of the categories of its region (upper:
top + coat; lower: pant + skirt; full: dress + coat), as listed in ``ccp/labels.json``
``garverse_categories``; CCP's ``unclear`` pixels are ignored (neither counted nor penalised). The
predicted mask is the garment's visible silhouette (``<category>_silhouette.png``, original photo
size). The category is counted right when it is the labelled category with the most pixels in its
region. Photos where reconstruction fails count as IoU 0 for every labelled garment region. Also
printed: each garment against its own category's labels where that category is labelled (the
measure for a top under a coat, whose visible part is small against the upper region), and per photo
all garments together (the union of the silhouettes against the union of the garment labels).

``--garment-masks labels`` is an oracle that isolates the 3D fit from the parser: the photo's CCP
labels, as one-hot class probabilities in the parser's classes (``train.parser.ccp_class_lut``;
unclear pixels as background), go through the parser's own reading (``read_garments``: presence,
merges, amodal completion) in place of the network's output. Its IoU is what the coarse estimator,
posing and silhouette fit reach with a perfect parser; the gap to the ``parser`` figure is the
parser's (issue 11).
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
    ap.add_argument("--limit", type=int, default=90, help="the first N photos of the split")
    ap.add_argument("--split", default="val", choices=("val", "train"),
                    help="val (report) or train (choose settings on these, not on val)")
    ap.add_argument("--out", default="/tmp/garverse_bench_ccp")
    ap.add_argument("--no-fit", action="store_true")
    ap.add_argument("--fit-side-px", type=int, default=None,
                    help="the coarse silhouette fit's raster, long side in pixels (default ReconstructConfig's)")
    ap.add_argument("--no-free-form", action="store_true",
                    help="the silhouette fit without its free-form stage (PCA and placement only, as before session 12)")
    ap.add_argument("--garment-masks", default="parser", choices=("parser", "grabcut", "labels"))
    ap.add_argument("--level", choices=("coarse", "fine"), default="coarse")
    ap.add_argument("--registration", choices=("full", "quick", "refine"), default=None)
    ap.add_argument("--parser-model", default=None,
                    help="garment parser checkpoint for every photo (default: the shipped choice, "
                         "recon.body_stage.choose_parser)")
    ap.add_argument("--body-weight", type=float, default=None,
                    help="the silhouette fit's w_body (default: the shipped config's; 0: no body term)")
    ap.add_argument("--body-deep-weight", type=float, default=None,
                    help="the silhouette fit's w_deep (default: the shipped config's; 0: off)")
    ap.add_argument("--layering", choices=("body", "sheet", "vertex"), default=None,
                    help="how outer garments are laid over inner ones (default: the shipped config's)")
    ap.add_argument("--no-shown-under", action="store_true",
                    help="the silhouette fit lets a garment cover where garments worn under it are seen, "
                         "when its amodal mask has them (as before session 14)")
    ap.add_argument("--no-covered-hidden", action="store_true",
                    help="the silhouette fit counts pixels of garments worn over a garment as outside it "
                         "unless its amodal mask has them (as before session 14)")
    ap.add_argument("--implicit-model", default=None,
                    help="the fine level's implicit surface checkpoint (default: the shipped one)")
    ap.add_argument("--displacement-smoothing", type=float, default=None,
                    help="the fine level's low-pass on the registered displacement (default FineConfig's; 0: off)")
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
    from garverse.register.curve_targets import register_to_curves

    meta = json.loads((CCP / "labels.json").read_text())
    cats = {c: np.asarray(v) for c, v in meta["garverse_categories"].items()}
    val = json.loads((CCP / "split.json").read_text())[args.split][:args.limit]
    cfg = dataclasses.replace(ReconstructConfig(), level=args.level)
    if args.layering:
        cfg = dataclasses.replace(cfg, layering=args.layering)
    if args.registration:
        cfg = dataclasses.replace(cfg, fine=dataclasses.replace(cfg.fine, registration=args.registration))
    if args.implicit_model:
        cfg = dataclasses.replace(cfg, fine=dataclasses.replace(cfg.fine, implicit_model=args.implicit_model))
    if args.displacement_smoothing is not None:
        cfg = dataclasses.replace(cfg, fine=dataclasses.replace(cfg.fine,
                                                                displacement_smoothing=args.displacement_smoothing))
    oracle = {"labels": None}
    if args.garment_masks == "labels":
        _install_label_oracle(oracle)
    cfg = dataclasses.replace(cfg, body=dataclasses.replace(
        cfg.body, garment_masks="parser" if args.garment_masks == "labels" else args.garment_masks,
        parser_model=args.parser_model))
    if args.no_fit:
        cfg = dataclasses.replace(cfg, silhouette_fit=None)
    else:
        fit = {"shown_under_outside": False} if args.no_shown_under else {}
        fit |= {"covered_hidden": False} if args.no_covered_hidden else {}
        fit |= {"free_form": None} if args.no_free_form else {}
        fit |= {"max_side_px": args.fit_side_px} if args.fit_side_px is not None else {}
        fit |= {k: v for k, v in (("body_weight", args.body_weight), ("body_deep_weight", args.body_deep_weight))
                if v is not None}
        cfg = dataclasses.replace(cfg, silhouette_fit=dataclasses.replace(cfg.silhouette_fit, **fit))
    ious, right, rows, cat_ious, union_ious, own_ious, inside = [], [], [], [], [], {}, []
    for pid in val:
        labels = np.asarray(Image.open(CCP / "labels" / f"{pid}.png"))
        oracle["labels"] = labels
        keep = ~np.isin(labels, cats["unclear"])
        n_person = max(int((labels != 0).sum()), 1)
        labelled = {c: np.isin(labels, cats[c]) for c in CATEGORIES}
        present = {c for c, m in labelled.items() if m.sum() >= PRESENCE_MIN_FRACTION * n_person}
        out = Path(args.out) / pid
        try:
            report = reconstruct_photo(CCP / "images" / f"{pid}.jpg", out, cfg, registrar=register_to_curves)
        except (ValueError, OSError) as exc:
            report = None
            print(json.dumps({"photo": pid, "error": str(exc)}), flush=True)

        def iou(pred, gt):
            inter, union = (pred & gt & keep).sum(), ((pred | gt) & keep).sum()
            return float(inter / union) if union else 1.0

        found = {}
        pred_union = np.zeros(labels.shape, bool)
        for g in (report or {"garments": []})["garments"]:
            region = g["region"]
            if g.get("inside_body") is not None:
                inside.append(g["inside_body"])
            gt = np.any([labelled[c] for c in REGION_CATEGORIES[region]], axis=0)
            pred = np.asarray(Image.open(out / F.garment(g["category"], "silhouette"))) > 127
            pred_union |= pred
            if labelled[g["category"]].sum() >= PRESENCE_MIN_FRACTION * n_person:
                own_ious.setdefault(g["category"], []).append(iou(pred, labelled[g["category"]]))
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
        union_ious.append(iou(pred_union, np.any([labelled[c] for c in CATEGORIES], axis=0)))
        if report is None:  # every labelled garment region is missed
            for cs in (("top", "coat"), ("pant", "skirt"), ("dress",)):
                if np.isin(labels, np.concatenate([cats[c] for c in cs])).any():
                    ious.append(0.0)
        rows.append({"photo": pid, "garments": found, "labelled": sorted(present)})
        print(json.dumps(rows[-1]), flush=True)
    print(f"CCP {args.split}, {len(val)} photos: garment silhouette IoU (region labels) median {statistics.median(ious):.3f}, "
          f"mean {statistics.mean(ious):.3f} over {len(ious)} garments; category right "
          f"{sum(right)}/{len(right)}")
    print(f"per-category IoU (each reconstructed garment against its category's labels; labelled garments "
          f"missed and garments the labels lack count 0): median {statistics.median(cat_ious):.3f}, "
          f"mean {statistics.mean(cat_ious):.3f} over {len(cat_ious)}")
    own = [x for v in own_ious.values() for x in v]
    print("own-category IoU (each reconstructed garment whose category is labelled, against those labels): "
          + ", ".join(f"{c} {statistics.median(v):.3f} (n={len(v)})" for c, v in own_ious.items())
          + (f"; all: median {statistics.median(own):.3f}, mean {statistics.mean(own):.3f} over {len(own)}" if own else ""))
    if inside:
        print(f"garment area inside the posed body (report.json inside_body): median {statistics.median(inside):.4f}, "
              f"mean {statistics.mean(inside):.4f}, max {max(inside):.4f} over {len(inside)} garments")
    print(f"all garments together (union of the silhouettes against the union of the garment labels, per photo): "
          f"median {statistics.median(union_ious):.3f}, mean {statistics.mean(union_ious):.3f} over {len(union_ious)}")

def _install_label_oracle(oracle: dict) -> None:
    """Replace the body stage's parser masks by the read of ``oracle["labels"]`` (module docstring)."""
    from PIL import Image

    import garverse.recon.body_stage as body_stage
    from garverse.body.keypoints import K
    from garverse.core.visibility import LANDMARK_USABLE
    from garverse.train.parser import ccp_class_lut, read_ccp
    from garverse.vision.masks import lower_body_region
    from garverse.vision.parsed_masks import masks_from_parsed, read_garments
    from garverse.vision.parser import IGNORE_LABEL, PARSER_CLASSES

    lut = ccp_class_lut(read_ccp(CCP))

    def label_masks(rgb, person_mask, landmark_box, keypoints_uv, visibility, torso_mask_body, legs_mask_body,
                    parser_model=None):
        h, w = person_mask.shape
        lab = lut[np.asarray(Image.fromarray(oracle["labels"]).resize((w, h), Image.NEAREST))]
        lab[lab == IGNORE_LABEL] = 0
        prob = np.eye(len(PARSER_CLASSES), dtype=np.float32)[lab].transpose(2, 0, 1)
        lower_body, waist_row = lower_body_region(keypoints_uv, visibility, torso_mask_body, legs_mask_body)
        # the labels are the whole person: the person mask only guards against a stray component
        parsed = read_garments(prob, person_mask | (lab != 0), torso_mask_body, lower_body, waist_row)
        hips_seen = min(visibility[K["left_hip"]], visibility[K["right_hip"]]) >= LANDMARK_USABLE
        return masks_from_parsed(parsed, () if hips_seen else ("lower",))

    body_stage.parser_masks = label_masks


if __name__ == "__main__":
    main()
