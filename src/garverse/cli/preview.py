"""``garverse preview``: contact sheets (PNG) of a synthesis, one per database and category."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("preview", help="write contact sheets of a synthesised dataset")
    p.add_argument("root", help="directory written by garverse synth")
    p.add_argument("--out", default=None, help="where the PNGs go (default: ROOT/preview)")
    p.add_argument("--max-items", type=int, default=8, help="items per sheet")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from garverse.synth.preview import write_preview

    for path in write_preview(args.root, args.out, args.max_items):
        print(path)
    return 0
