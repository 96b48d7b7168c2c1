"""``garverse body PHOTO --out DIR``: fitted body, camera, person and garment masks, overlay."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
import json
import logging
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("body", help="fit the anny body and garment masks to a photo",
                              description=__doc__.splitlines()[0])
    p.add_argument("photo", help="JPEG, PNG, WebP, TIFF or BMP photo")
    p.add_argument("--out", required=True, help="output directory (replaced atomically)")
    p.add_argument("--person", type=int, default=0,
                   help="which person to fit, 0 = largest (see report.json for the list)")
    p.add_argument("--person-mask", default=None, help="PNG person mask overriding the automatic one")
    p.add_argument("--garment-mask", default=None,
                   help="PNG label image overriding the garment masks (1 upper, 2 lower, 3 full)")
    p.add_argument("--max-side", type=int, default=None,
                   help="longest side processed (larger photos are downscaled, results mapped back)")
    p.add_argument("--iterations", type=int, default=None, help="body-fit L-BFGS evaluations")
    add_mask_arguments(p)
    p.set_defaults(run=run)
    return p


def add_mask_arguments(p: argparse.ArgumentParser) -> None:
    """``--grabcut`` and ``--parser-model`` (``garverse body`` and ``garverse reconstruct``)."""
    p.add_argument("--grabcut", action="store_true",
                   help="garment masks from GrabCut seeded by body regions, categories by rules (the earlier "
                        "method, for comparison) instead of the learned garment parser")
    p.add_argument("--parser-model", default=None,
                   help="garment parser checkpoint (garverse train parser); default: the shipped parser")


def mask_settings(args: argparse.Namespace) -> dict:
    """The ``BodyStageConfig`` fields of :func:`add_mask_arguments`; ``ValueError`` for a missing model."""
    if args.parser_model and not Path(args.parser_model).is_file():
        raise ValueError(f"--parser-model {args.parser_model}: no such file")
    return {"garment_masks": "grabcut" if args.grabcut else "parser", "parser_model": args.parser_model}


def run(args) -> int:
    from garverse.core.compute import configure_threads
    from garverse.recon.body_stage import BodyStageConfig, run_body_stage

    configure_threads()
    cfg = BodyStageConfig(person=args.person, **mask_settings(args))
    if args.max_side:
        cfg = dataclasses.replace(cfg, max_side_px=args.max_side)
    if args.iterations:
        cfg = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, iterations=args.iterations))
    report = run_body_stage(args.photo, args.out, cfg, args.person_mask, args.garment_mask)
    t = report["timings_s"]
    garments = ", ".join(f"{g['category']} ({g['confidence']:.2f})" for g in report["garments"]) \
        or report["garment_layout"]
    print(f"{args.out}: {report['num_people']} person(s), fitted #{args.person}; "
          f"garments {garments} (unseen: {', '.join(report['unseen_garments']) or 'none'}); "
          f"unseen keypoints: {', '.join(report['unseen_keypoints']) or 'none'}")
    print("timings (s): " + json.dumps({k: round(v, 3) for k, v in t.items()}))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m garverse.cli.body``), same error handling as garverse.cli.main."""
    parser = argparse.ArgumentParser(prog="garverse")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["body", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.run(args) or 0)
    except (ValueError, OSError) as exc:
        print(f"garverse body: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
