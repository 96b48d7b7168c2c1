"""Ship the statistical garment models (paper Eq. 4) that ``garverse reconstruct`` uses without a
trained estimator: ``src/garverse/assets/pca/<category>.npz`` + ``provenance.json``.

Each category's model is fitted (``garverse.garment.pca.fit_pca``) over the style items of a
synthesis directory (``<run>/style/<category>/*``); missing items (indices < ``--count``) are first
simulated with the run's preset exactly as ``garverse synth`` would (``synth.items.make_style_item``,
the same seeds), so only the Garment Style database is needed, not a whole synthesis.

    .venv/bin/python scripts/ship_pca.py --run runs/default --preset default --count 3 [--category coat ...]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="synthesis directory holding (or receiving) the style items")
    p.add_argument("--preset", default="default", help="the synth preset the style items are made with")
    p.add_argument("--count", type=int, default=3, help="style garments per category")
    p.add_argument("--category", action="append", default=None, help="categories to re-ship (default: all)")
    args = p.parse_args()
    from garverse.core.categories import CATEGORIES
    from garverse.core.compute import configure_threads
    from garverse.garment.pca import NUM_COMPONENTS, fit_pca, reconstruction_error_mm
    from garverse.synth import items
    from garverse.synth.config import PRESETS, SYNTH_SCHEMA_VERSION

    configure_threads()
    config = replace(PRESETS[args.preset], num_fine=max(1, round(args.count / PRESETS[args.preset].style_per_fine)))
    if config.count("style") != args.count:
        config = replace(config, min_style=args.count, num_fine=1)
    run, out = Path(args.run), ROOT / "src" / "garverse" / "assets" / "pca"
    prov_path = out / "provenance.json"
    prov = json.loads(prov_path.read_text()) if prov_path.is_file() else {"models": {}, "data": {}}
    command = "scripts/ship_pca.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    for c in args.category or CATEGORIES:
        for i in range(args.count):
            if not items.is_done(run, "style", c, i):
                print(f"simulating style {c} {i}", flush=True)
                items.make_style_item(config, c, i, run)
        garments = np.stack([items.load_style(run, c, i) for i in range(args.count)])
        model = fit_pca(c, garments, NUM_COMPONENTS)
        model.save(out / f"{c}.npz")
        err = reconstruction_error_mm(model, garments)
        prov["models"][c] = {"num_components": model.num_components, "num_garments": int(len(garments)),
                             "explained_variance": float(model.explained_variance_ratio.sum()),
                             "train_error_mean_mm": err["mean_mm"], "made_by": command,
                             "style_items": f"{args.run}/style/{c}/00000..{args.count - 1:05d} (preset {args.preset}, seed {config.seed})"}
        prov["data"].setdefault("style_garments_per_category", {})[c] = int(len(garments))
        print(c, prov["models"][c], flush=True)
    prov["data"]["synth_schema_version"] = SYNTH_SCHEMA_VERSION
    prov["made_by"] = ("per category, see models.<category>.made_by; earlier ones: garverse synth --preset default "
                       "--out runs/default --workers 1 (seed 0), files copied from runs/default/pca/")
    from garverse.io.atomic import write_json

    write_json(prov_path, prov)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
