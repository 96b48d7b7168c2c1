"""Benchmark of ``garverse reconstruct`` (coarse level): per-stage timings warm (one process, the
models loaded once) and the cold CLI (a fresh interpreter: imports and model loading included),
and each garment's silhouette IoU against its masks; on the shared real photos and CCP val photos.

    .venv/bin/python benchmarks/bench_reconstruct.py [--runs 3] [--ccp 5] [--out /tmp/garverse_bench_recon]
        [--level coarse|fine] [--registration full|quick|refine]

``--level coarse`` (default) times issue 8's coarse level, ``fine`` issue 9's (the shipped fine
networks, registration by ``register.curve_targets.register_to_curves``).

Warm figures are medians over ``--runs`` runs per photo (the first run of the process is excluded
from them); the cold figure is the median wall time of ``--runs`` fresh ``garverse reconstruct``
processes on one photo.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _machine import print_machine

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def photos(num_ccp: int) -> list[Path]:
    out = [SHARED / "real" / "ryota.png", SHARED / "real" / "coco_000000000785.jpg"]
    split = json.loads((SHARED / "ccp" / "split.json").read_text())
    out += [SHARED / "ccp" / "images" / f"{i}.jpg" for i in split["val"][:num_ccp]]
    return [p for p in out if p.is_file()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--ccp", type=int, default=5, help="CCP val photos (the first N of the split)")
    ap.add_argument("--out", default="/tmp/garverse_bench_recon")
    ap.add_argument("--level", choices=("coarse", "fine"), default="coarse")
    ap.add_argument("--registration", choices=("full", "quick", "refine"), default=None,
                    help="fine level's registration schedule (default: FineConfig's)")
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()
    import dataclasses

    from garverse.recon.reconstruct import ReconstructConfig, reconstruct_photo
    from garverse.register.curve_targets import register_to_curves

    config = dataclasses.replace(ReconstructConfig(), level=args.level)
    if args.registration:
        config = dataclasses.replace(config, fine=dataclasses.replace(config.fine, registration=args.registration))
    extra_cli = ["--level", args.level] + (["--registration", args.registration] if args.registration else [])
    run = lambda photo, out: reconstruct_photo(photo, out, config, registrar=register_to_curves)  # noqa: E731

    todo = photos(args.ccp)
    if not todo:
        sys.exit("no photos found under ../shared/data")
    run(todo[0], Path(args.out) / "warmup")  # loads MediaPipe, anny, the renderer
    rows = []
    for p in todo:
        times, stages = [], {}
        report = None
        for r in range(args.runs):
            t = time.perf_counter()
            try:
                report = run(p, Path(args.out) / p.stem)
            except (ValueError, OSError) as exc:
                report = None
                print(f"{p.name}: {exc}")
                break
            times.append(time.perf_counter() - t)
            for k, v in report["timings_s"].items():
                stages.setdefault(k, []).append(v)
        if report is None:
            continue
        med = {k: round(statistics.median(v), 3) for k, v in stages.items() if "." not in k}
        rows.append({"photo": p.name, "warm_s": round(statistics.median(times), 3),
                     "garments": {g["category"]: g["silhouette_iou"] for g in report["garments"]}, "stages_s": med})
        print(json.dumps(rows[-1]))
    cold = []
    for _ in range(args.runs):
        t = time.perf_counter()
        subprocess.run([str(Path(sys.executable).parent / "garverse"), "reconstruct", str(todo[0]), "--out",
                        str(Path(args.out) / "cold"), *extra_cli], check=True, capture_output=True)
        cold.append(time.perf_counter() - t)
    warm = [r["warm_s"] for r in rows]
    print(f"warm: median {statistics.median(warm):.2f} s per photo over {len(rows)} photos; "
          f"cold CLI ({todo[0].name}): median {statistics.median(cold):.2f} s over {len(cold)} runs")
    ious = [v["visible"] for r in rows for v in r["garments"].values()]
    print(f"visible silhouette IoU: median {statistics.median(ious):.3f} over {len(ious)} garments")


if __name__ == "__main__":
    main()
