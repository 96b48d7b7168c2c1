"""Benchmark of the silhouette fit alone (issue 8's time target): the fits of real photos'
garments, captured from one ``reconstruct`` run at the coarse level, then rerun warm with each
setting; seconds per fit (median of ``--runs``), seconds per iteration, and the hard visible IoU
reached, so a faster setting can be seen not to cost accuracy.

    .venv/bin/python benchmarks/bench_silhouette_fit.py [--runs 3] [--ccp 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
from pathlib import Path

from _machine import print_machine
from bench_reconstruct import photos


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--ccp", type=int, default=3, help="CCP val photos (the first N of the split)")
    ap.add_argument("--variants", nargs="+", default=None, help="only these settings (by name)")
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import garverse.recon.silhouette_fit as sf
    from garverse.recon.reconstruct import RECONSTRUCT_FIT, ReconstructConfig, reconstruct_photo

    captured = []
    original = sf.fit_silhouette

    def capture(*a, **kw):
        captured.append((a, kw))
        return original(*a, **kw)

    sf.fit_silhouette = capture
    todo = photos(args.ccp)
    if not todo:
        sys.exit("no photos found under ../shared/data")
    with tempfile.TemporaryDirectory() as tmp:
        for p in todo:
            try:
                reconstruct_photo(p, Path(tmp) / p.stem, dataclasses.replace(ReconstructConfig(), level="coarse"))
            except (ValueError, OSError) as exc:
                print(f"{p.name}: {exc}")
    sf.fit_silhouette = original
    r = dataclasses.replace
    variants = {"shipped": RECONSTRUCT_FIT,
                "union": r(RECONSTRUCT_FIT, aggregation="union"),
                "20 iterations": r(RECONSTRUCT_FIT, iterations=20),
                "80 iterations": r(RECONSTRUCT_FIT, iterations=80),
                "192 px": r(RECONSTRUCT_FIT, max_side_px=192),
                "80 it, 192 px": r(RECONSTRUCT_FIT, iterations=80, max_side_px=192),
                "80 it, prior/10": r(RECONSTRUCT_FIT, iterations=80,
                                     coefficient_prior_weight=RECONSTRUCT_FIT.coefficient_prior_weight / 10)}
    if args.variants:
        variants = {k: v for k, v in variants.items() if k in args.variants}
    print(f"{len(captured)} fits from {len(todo)} photos")
    for name, cfg in variants.items():
        secs, ious = [], []
        for a, kw in captured:
            a = a[:-1] + (cfg,)
            runs = [original(*a, **kw) for _ in range(args.runs)]
            secs.append(statistics.median(r.seconds for r in runs))
            ious.append(runs[0].iou_visible_after)
        per_it = [s / max(cfg.iterations, 1) for s in secs]
        print(f"{name:>14}: fit median {statistics.median(secs):.2f} s (total {sum(secs):.1f} s), "
              f"{statistics.median(per_it) * 1e3:.0f} ms/iteration, visible IoU median "
              f"{statistics.median(ious):.3f} (min {min(ious):.3f})")


if __name__ == "__main__":
    main()
