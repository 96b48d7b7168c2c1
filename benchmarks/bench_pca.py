"""PCA garment model capacity (paper Eq. 4, 32 components): reconstruction error on held-out
garments of each category's style space.

Garments here are garment-program outputs (no draping, so hundreds are cheap); the synthesis run's
manifest reports the same figures on its draped style database.

    .venv/bin/python benchmarks/bench_pca.py [--train 100] [--test 20] [--categories ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _machine import print_machine


def main() -> None:

    from garverse.core.categories import CATEGORIES
    from garverse.garment.bodyfit import mean_body_context
    from garverse.garment.pca import fit_pca, reconstruction_error_mm
    from garverse.garment.program import run_program
    from garverse.garment.style import style_space
    from garverse.garment.templates import topology

    from garverse.core.compute import configure_threads


    configure_threads()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=100)
    ap.add_argument("--test", type=int, default=20)
    ap.add_argument("--categories", nargs="+", default=list(CATEGORIES))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print_machine()
    ctx = mean_body_context()
    print("| category | vertices | train | test | components | explained var | train mean / max mm | test mean / max mm | s per garment |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cat in args.categories:
        rng = np.random.default_rng([args.seed, CATEGORIES.index(cat)])
        space = style_space(cat)
        garments, times = [], []
        for _ in range(args.train + args.test):
            t0 = time.perf_counter()
            garments.append(run_program(topology(cat), cat, space.as_dict(space.sample(rng)), ctx.measurements,
                                        ctx.vertices_rest, ctx.faces).vertices)
            times.append(time.perf_counter() - t0)
        x = np.stack(garments)
        model = fit_pca(cat, x[:args.train])
        tr = reconstruction_error_mm(model, x[:args.train])
        te = reconstruction_error_mm(model, x[args.train:])
        print(f"| {cat} | {x.shape[1]} | {args.train} | {args.test} | {model.num_components} | "
              f"{model.explained_variance_ratio.sum():.4f} | {tr['mean_mm']:.2f} / {tr['max_mm']:.1f} | "
              f"{te['mean_mm']:.2f} / {te['max_mm']:.1f} | {np.median(times):.2f} |", flush=True)


if __name__ == "__main__":
    main()
