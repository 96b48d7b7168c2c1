"""Benchmark: wall time of each metric on ~10k-vertex meshes (medians of several runs).

Meshes: an icosphere of 10,242 vertices (r = 0.3 m) against a bumpy copy of it (same topology,
radial bumps of 5 mm), metres. Each metric runs ``--repeats`` times; the median and the spread
(min, max) are printed, with the sample counts used.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_metrics.py --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import machine_info, print_machine


def _timed(fn, repeats: int) -> dict:
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return {"median_s": float(np.median(runs)), "min_s": min(runs), "max_s": max(runs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--num-samples", type=int, default=100_000, help="surface samples per mesh (the default)")
    ap.add_argument("--num-volume-samples", type=int, default=200_000, help="box samples for IoU (the default)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    print_machine()

    from garverse.evaluate.fixtures import sphere_mesh
    from garverse.evaluate.metrics import silhouette_iou
    from garverse.geometry.metrics import boundary_iou, surface_metrics, volume_iou
    from garverse.geometry.nearest import MeshProximity
    from garverse.geometry.sampling import sample_surface

    a = sphere_mesh(0.3, 5)
    v = a.vertices
    bump = 0.005 * np.sin(7 * v[:, 0] / 0.3) * np.cos(5 * v[:, 1] / 0.3)
    b = a.with_vertices(v * (1 + bump / 0.3)[:, None])
    # open versions for boundary IoU: the loops where each surface crosses z = 0.2 m
    t = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    ring = np.stack([0.22 * np.cos(t), 0.22 * np.sin(t), np.full_like(t, 0.2)], 1)
    g = np.random.default_rng(0)
    mask_a = g.random((512, 512)) < 0.5
    mask_b = mask_a ^ (g.random((512, 512)) < 0.05)
    pts = sample_surface(v, a.faces, args.num_samples, 0).points

    cases = {
        "sample_surface (N per mesh)": lambda: sample_surface(v, a.faces, args.num_samples, 0),
        "closest points (N queries, BVH build included)": lambda: MeshProximity(b.vertices, b.faces).closest(pts),
        "surface_metrics (chamfer + NC + F-scores)": lambda: surface_metrics(a, b, args.num_samples, 0),
        "volume_iou (M box samples, winding number)": lambda: volume_iou(a, b, args.num_volume_samples, 0),
        "boundary_iou (M samples, 2 loops)": lambda: boundary_iou([ring], [ring * 1.01], 0.01,
                                                                  args.num_volume_samples, 0),
        "silhouette_iou (512 x 512)": lambda: silhouette_iou(mask_a, mask_b),
    }
    out = {"num_vertices": int(a.num_vertices), "num_faces": int(a.num_faces), "repeats": args.repeats,
           "num_samples": args.num_samples, "num_volume_samples": args.num_volume_samples, "machine": machine_info(), "timings": {}}
    print(f"meshes: {a.num_vertices} vertices, {a.num_faces} faces; N = {args.num_samples}, "
          f"M = {args.num_volume_samples}; medians of {args.repeats} runs")
    for name, fn in cases.items():
        fn()  # warm-up: imports, lazy initialisation
        r = _timed(fn, args.repeats)
        out["timings"][name] = r
        print(f"{name:50s} median {r['median_s'] * 1000:9.1f} ms  (min {r['min_s'] * 1000:.1f}, "
              f"max {r['max_s'] * 1000:.1f})", flush=True)
    if args.json:
        from garverse.io.atomic import write_json

        write_json(args.json, out)
    else:
        print(json.dumps(out["timings"]))


if __name__ == "__main__":
    main()
