"""Cost of one fine sample (composition, posing, two renders) with the per-worker deformation-item
cache (``synth.items._deformation_context``): samples whose deformation item was already cached
(hit) against those that built it (miss: what every sample cost before the cache).

The synthesis's style, detail and deformation databases are linked into a scratch root and the
samples are written there (the synthesis itself is not touched).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fine_samples.py [--synth runs/train] [--category skirt] [--samples 24]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from _machine import print_machine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--synth", default="runs/train", help="a synthesis whose databases are complete")
    ap.add_argument("--preset", default="train", help="its synth preset")
    ap.add_argument("--category", default="skirt")
    ap.add_argument("--samples", type=int, default=24)
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    from garverse.synth import items
    from garverse.synth.config import PRESETS

    config, root, cat = PRESETS[args.preset], Path(args.synth), args.category
    tmp = Path(tempfile.mkdtemp())
    try:
        for db in ("style", "detail", "deformation"):
            (tmp / db).mkdir()
            (tmp / db / cat).symlink_to((root / db / cat).resolve())
        items.make_fine_item(config, cat, 0, tmp)  # imports, templates, renderer: not counted
        hit, miss = [], []
        for i in range(1, args.samples + 1):
            before = items._deformation_context.cache_info().hits
            t = time.perf_counter()
            items.make_fine_item(config, cat, i, tmp)
            dt = time.perf_counter() - t
            (hit if items._deformation_context.cache_info().hits > before else miss).append(dt)
    finally:
        shutil.rmtree(tmp)

    def med(v):
        return f"median {statistics.median(v):.2f} s over {len(v)}" if v else "n/a"

    print(f"{cat}: deformation item cached (hit): {med(hit)}; built (miss, the cost before the cache): {med(miss)}")


if __name__ == "__main__":
    main()
