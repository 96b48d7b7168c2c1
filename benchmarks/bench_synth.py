"""Time and peak memory of each synthesis step, per category, and the resulting throughput.

Each measured item runs in a fresh worker process (as in ``garverse synth``), so the peak RSS is
that of one worker; the process start-up (imports, anny load) is excluded from the item time.

    .venv/bin/python benchmarks/bench_synth.py [--categories skirt pant] [--repeats 3] [--preset default]

Prints one table row per (category, step): median wall time over ``--repeats`` items (different
item indices, so different styles / poses) and the largest peak RSS, then fine samples per hour
for 2 worker processes: every fine sample costs its own composition + renders plus its share of
the databases (``*_per_fine`` ratios of the config).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

from _machine import print_machine
from garverse.synth.config import DATABASES


def _measure(db: str, config, category: str, index: int, root: str) -> tuple[float, float]:
    import resource


    from garverse.core.compute import configure_threads


    configure_threads()
    from garverse.synth import items

    # Warm-up outside the timing: imports, anny, warp kernels (compiled once, cached on disk).
    from garverse.body.anny_body import get_body
    from garverse.garment.bodyfit import mean_body_context

    get_body()
    mean_body_context()
    t0 = time.perf_counter()
    items.ITEM_FUNCTIONS[db](config, category, index, Path(root))
    wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return wall, peak_mb


def timing_config(preset, categories, repeats: int):
    """The preset with every source database exactly ``repeats`` items long.

    The benchmark makes items 0 .. repeats-1 of each database, and a fine item draws its style,
    detail and deformation sources from the config's database sizes; with the preset's sizes it would
    read items that were never made. Item functions use the counts only to draw sources, so the
    timings are those of the preset's items; the throughput uses the preset's real ratios.
    """
    config = dataclasses.replace(preset, categories=tuple(categories), workers=1, num_fine=repeats,
                                 style_per_fine=1.0, detail_per_fine=1.0, deformation_per_fine=1.0,
                                 min_style=repeats)
    assert all(config.count(db) == repeats for db in DATABASES), {db: config.count(db) for db in DATABASES}
    return config


def main() -> None:
    from garverse.core.categories import CATEGORIES
    from garverse.synth.config import PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--categories", nargs="+", default=list(CATEGORIES))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    args = ap.parse_args()
    repeats = max(1, args.repeats)
    preset = PRESETS[args.preset]
    config = timing_config(preset, args.categories, repeats)
    print_machine("workers: 1 process at a time, torch 1 thread")
    ctx = mp.get_context("spawn")
    rows = []
    with tempfile.TemporaryDirectory() as tmp, cf.ProcessPoolExecutor(1, mp_context=ctx, max_tasks_per_child=1) as pool:
        for cat in args.categories:
            per_db = {}
            for db in DATABASES:
                results = [pool.submit(_measure, db, config, cat, i, tmp).result() for i in range(repeats)]
                walls = [w for w, _ in results]
                per_db[db] = statistics.median(walls)
                rows.append((cat, db, statistics.median(walls), max(m for _, m in results), len(walls)))
                print(f"{cat:6s} {db:12s} median {per_db[db]:7.2f} s  peak RSS {rows[-1][3]:7.0f} MB  (n={len(walls)})",
                      flush=True)
            cost = per_db["fine"] + sum(per_db[db] * (preset.count(db) / preset.count("fine"))
                                        for db in ("style", "detail", "deformation"))
            print(f"{cat:6s} cost per fine sample {cost:.1f} s -> {2 * 3600 / cost:.0f} fine samples/hour "
                  f"with 2 workers", flush=True)

    print("\n| category | step | median s | peak RSS MB | n |\n|---|---|---|---|---|")
    for cat, db, wall, mem, n in rows:
        print(f"| {cat} | {db} | {wall:.2f} | {mem:.0f} | {n} |")


if __name__ == "__main__":
    main()
