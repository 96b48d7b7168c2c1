"""``garverse synth``: synthesise the LOD databases, fine garments with renders, and PCA models."""

from __future__ import annotations

import argparse
import dataclasses
import json


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="synthesise the LOD garment dataset (paper §3)",
                       description="Build the Garment Style, Local Detail and Garment Deformation databases, "
                                   "compose fine garments with paired renders, and fit the PCA garment models.")
    p.add_argument("--out", required=True, help="output directory (created; a rerun resumes it)")
    p.add_argument("--preset", choices=["mini", "default", "train"], default="default",
                   help="mini: 2 tiny samples per category (tests, quick look); default: 20 per category; train: the estimators' training data, 200 per category")
    p.add_argument("--category", action="append", default=None,
                   help="garment category (repeatable; default: all five)")
    p.add_argument("--count", type=int, default=None, help="fine samples per category (overrides the preset)")
    p.add_argument("--image-size", type=int, default=None,
                   help="render width = height in pixels (overrides the preset: mini 128, default 512)")
    p.add_argument("--seed", type=int, default=0, help="master seed (same seed -> same dataset)")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--pack", default=None, metavar="DIR|none",
                   help="packed simulated databases to unpack instead of simulating (scripts/pack_lod.py); "
                        "default for --preset train: the repository's data/lod; 'none' simulates everything")
    p.add_argument("--deformation-transfer", choices=["nearest", "index"], default=None,
                   help="how the deformation pairs' offsets reach the fine samples: nearest (the default since "
                        "session 18: at the closest point of D_T) or index (vertex by vertex, the paper's Eq. 2; "
                        "the data of networks trained before session 18)")
    p.add_argument("--transfer-smoothing", type=int, default=None, metavar="N",
                   help="with --deformation-transfer nearest: smoothing steps of the carried offsets "
                        "(default 5 since session 19; 0 is the session-18 data)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from garverse.core.categories import validate_category
    from garverse.synth.config import PRESETS
    from garverse.synth.runner import run_synth

    cfg = PRESETS[args.preset]
    changes = {"seed": args.seed, "workers": args.workers}
    if args.category:
        changes["categories"] = tuple(validate_category(c) for c in args.category)
    if args.count is not None:
        changes["num_fine"] = args.count
    if args.deformation_transfer is not None:
        changes["deformation_transfer"] = args.deformation_transfer
    if args.transfer_smoothing is not None:
        changes["transfer_smoothing_iterations"] = args.transfer_smoothing
    cfg = dataclasses.replace(cfg, **changes)
    if args.image_size is not None:
        cfg = cfg.with_image_size(args.image_size)

    pack = None
    pack_dir = args.pack
    if pack_dir is None and args.preset == "train":
        from garverse.synth.pack import default_pack_dir

        pack_dir = default_pack_dir()
    if pack_dir is not None and str(pack_dir).lower() != "none":
        from garverse.synth.pack import open_pack

        pack = open_pack(pack_dir)  # run_synth checks it against cfg before writing anything

    bars = {}
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        def progress(db: str, done: int, total: int) -> None:
            if db not in bars:
                bars[db] = tqdm(total=total, desc=f"{db:>11}", unit="item")
            bars[db].n = done
            bars[db].refresh()

    try:
        manifest = run_synth(cfg, args.out, progress, pack=pack)
    finally:
        for b in bars.values():
            b.close()
    print(json.dumps({"out": args.out, "pca": manifest["pca"],
                      "split": {c: {k: len(v) for k, v in s.items()} for c, s in manifest["split"].items()}},
                     indent=2))
    return 0
