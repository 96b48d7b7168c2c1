"""``garverse reconstruct PHOTO [PHOTO ...|DIR] --out DIR``: 3D garments from photos.

The fine level by default (when its networks are available), ``--level coarse`` for the quick one."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from garverse.core.categories import CATEGORIES
from garverse.cli.body import add_mask_arguments, mask_settings

logger = logging.getLogger(__name__)

#: Photo file endings picked up from a directory argument.
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("reconstruct", help="photo(s) -> 3D garments on the fitted body",
                              description=__doc__.splitlines()[0])
    p.add_argument("photos", nargs="+", help="photos, or directories of photos")
    p.add_argument("--out", required=True,
                   help="output directory: OUT/<photo name>/person_<k>/ per person (each replaced atomically)")
    p.add_argument("--person", type=int, default=None, help="only this person (0 = largest); default: everyone found")
    p.add_argument("--category", nargs="+", choices=CATEGORIES, default=None,
                   help="garment categories to reconstruct instead of those the masks suggest")
    p.add_argument("--mask", default=None,
                   help="PNG garment label image overriding the garment masks (1 upper, 2 lower, 3 full); one photo only")
    p.add_argument("--person-mask", default=None, help="PNG person mask overriding the automatic one; one photo only")
    p.add_argument("--max-side", type=int, default=None, help="longest side processed (larger photos are downscaled)")
    p.add_argument("--no-fit", action="store_true", help="skip the silhouette fit (the plain LBS-posed garments)")
    p.add_argument("--no-free-form", action="store_true",
                   help="the silhouette fit without its free-form stage (PCA coefficients and placement only)")
    p.add_argument("--coarse-model", default="shipped",
                   help="coarse estimator checkpoint (garverse train coarse); 'shipped' (default): the shipped "
                        "estimator; 'none': each category's mean garment, fitted to the masks")
    p.add_argument("--level", choices=("fine", "coarse"), default="fine",
                   help="fine (default): refine each coarse garment with the fine-level networks when they are "
                        "available (else the coarse level, the reason in report.json); coarse: stop at the "
                        "coarse level")
    for kind, train in (("normal", "normals"), ("implicit", "implicit"), ("boundary", "boundary")):
        p.add_argument(f"--{kind}-model", default="shipped",
                       help=f"fine level: {kind} network checkpoint (garverse train {train}); 'shipped' (default): "
                            f"the shipped one")
    p.add_argument("--fine-voxel-mm", type=float, default=None,
                   help="fine level: marching-cubes voxel side in mm (default: FineConfig.voxel_m); larger is faster")
    p.add_argument("--registration", choices=("full", "quick", "refine"), default=None,
                   help="fine level: registration schedule (default: FineConfig.registration; "
                        "register.curve_targets.RegistrationPreset)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes working on a person's garments at once (default: ReconstructConfig.workers, "
                        "capped by the CPUs; 1: one after the other)")
    add_mask_arguments(p)
    p.set_defaults(run=run)
    return p


def photo_list(items: list[str]) -> list[Path]:
    """Photos named or found (non-recursively, sorted) in the named directories; ``ValueError`` for
    a missing path or a directory without photos."""
    out = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in PHOTO_SUFFIXES and q.is_file())
            if not found:
                raise ValueError(f"{p}: no photo ({', '.join(PHOTO_SUFFIXES)}) in this directory")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise ValueError(f"{p}: no such file or directory")
    return out


def run(args) -> int:
    from garverse.core.compute import configure_threads
    from garverse.recon.reconstruct import ReconstructConfig, reconstruct_photo
    from garverse.register.curve_targets import register_to_curves

    configure_threads()
    photos = photo_list(args.photos)
    if (args.mask or args.person_mask) and len(photos) != 1:
        raise ValueError("--mask / --person-mask go with exactly one photo")
    coarse_model = None if args.coarse_model == "none" else args.coarse_model
    if coarse_model not in (None, "shipped") and not Path(coarse_model).is_file():
        raise ValueError(f"--coarse-model {coarse_model}: no such file")
    base = ReconstructConfig(coarse_model=coarse_model)
    base = dataclasses.replace(base, body=dataclasses.replace(base.body, **mask_settings(args)))
    if args.no_fit:
        base = dataclasses.replace(base, silhouette_fit=None)
    elif args.no_free_form:
        base = dataclasses.replace(base, silhouette_fit=dataclasses.replace(base.silhouette_fit, free_form=None))
    if args.max_side:
        base = dataclasses.replace(base, body=dataclasses.replace(base.body, max_side_px=args.max_side))
    fine = dataclasses.replace(base.fine, normal_model=args.normal_model, implicit_model=args.implicit_model,
                               boundary_model=args.boundary_model)
    if args.fine_voxel_mm is not None:
        if not args.fine_voxel_mm > 0:
            raise ValueError(f"--fine-voxel-mm {args.fine_voxel_mm}: must be > 0")
        fine = dataclasses.replace(fine, voxel_m=args.fine_voxel_mm / 1000.0)
    if args.registration is not None:
        fine = dataclasses.replace(fine, registration=args.registration)
    base = dataclasses.replace(base, level=args.level, fine=fine)
    if args.workers is not None:
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers}: must be >= 1")
        base = dataclasses.replace(base, workers=args.workers)
    out_root = Path(args.out)
    rows, failed = [], 0
    for photo in photos:
        people = [args.person] if args.person is not None else [0]
        k = 0
        while k < len(people):
            person = people[k]
            cfg = dataclasses.replace(base, body=dataclasses.replace(base.body, person=person))
            out = out_root / photo.stem / f"person_{person:02d}"
            try:
                report = reconstruct_photo(photo, out, cfg, tuple(args.category) if args.category else None,
                                           args.person_mask, args.mask, registrar=register_to_curves)
            except (ValueError, OSError) as exc:
                failed += 1
                rows.append((photo.name, person, "failed", "", "", str(exc)))
                print(f"garverse reconstruct: {photo}: error: {exc}", file=sys.stderr)
                break
            if args.person is None and k == 0:
                people += list(range(1, report["num_people"]))
            garments = " ".join(f"{g['category']}({g['confidence']:.2f})" for g in report["garments"])
            ious = " ".join(f"{g['silhouette_iou']['visible']:.2f}" for g in report["garments"])
            rows.append((photo.name, person, f"ok ({report['level']})", garments, ious,
                         f"{report['timings_s']['total']:.1f} s"))
            k += 1
    _print_summary(rows)
    return 2 if failed else 0


def _print_summary(rows) -> None:
    head = ("photo", "person", "status", "garments (confidence)", "silhouette IoU", "time / error")
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip())
