"""Benchmark: our NICP vs ``trimesh.registration.nricp_amberg`` on the same inputs.

Both get the same coarse template (~10k vertices), the same implicit-like target (marching cubes of
the capped ground truth) and the same landmarks (our fitted boundary strips). Each of the two is run
``--repeats`` times (default 3); reported: per-run wall times and the medians of wall time, of the
time ratio (trimesh / ours, per repeat) and of the final Chamfer to the ground truth.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_register.py --rows 100 --cols 100 --repeats 3
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_register.py --protocol-templates
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import machine_info, print_machine


#: --protocol-templates cases: (target spec, boundary kind, band axis, with dropped regions).
CASES = {
    "noise_free/curve": ("noise_free", "curve", "known", False),
    "noise_free/band": ("noise_free", "band", "known", False),
    "noise_free/band_est_axis": ("noise_free", "band", "estimated", False),
    "realistic/curve": ("realistic", "curve", "known", False),
    "realistic/band": ("realistic", "band", "known", False),
    "realistic/band_est_axis": ("realistic", "band", "estimated", False),
    "drop_regions/curve": ("realistic", "curve", "known", True),
    "drop_regions/band": ("realistic", "band", "known", True),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=100)
    ap.add_argument("--cols", type=int, default=100)
    ap.add_argument("--noise", action="store_true", help="realistic (noised, smoothed) target")
    ap.add_argument("--skip-trimesh", action="store_true")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each method (medians are reported)")
    ap.add_argument("--categories", default="skirt,dress,pant,top,coat", help="--protocol-templates: which")
    ap.add_argument("--cases", default=",".join(CASES), help="--protocol-templates: which cases, of " + ",".join(CASES))
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--legacy", action="store_true",
                    help="--protocol-templates: the settings before the issue-9 guards (legacy_registration_config)")
    ap.add_argument("--protocol-templates", action="store_true",
                    help="instead: the evaluation protocol on the real category templates (noise-free and realistic)")
    args = ap.parse_args()
    from garverse.core.compute import configure_threads

    configure_threads()
    print_machine()

    if args.protocol_templates:
        return protocol_templates(args)
    import trimesh

    from garverse.evaluate.fixtures import skirt_template
    from garverse.geometry.metrics import surface_metrics
    from garverse.register import BoundaryTarget, RegistrationConfig, fit_strip, nicp
    from garverse.register.nicp import normalising_frame
    from garverse.register.protocol import NOISE_FREE, REALISTIC, implicit_like_target

    coarse = skirt_template(args.rows, args.cols)
    gt = skirt_template(args.rows, args.cols, fold_amplitude_m=0.025, num_folds=7, tilt_m=0.05,
                        hem_wave_m=0.04, length_m=0.6, hem_radius_m=0.30).mesh
    target = implicit_like_target(gt, REALISTIC if args.noise else NOISE_FREE)
    cfg = RegistrationConfig()

    # shared landmarks: our boundary strip fits (not part of either timing)
    c, s = normalising_frame(coarse.mesh.vertices)
    idx, pos = [], []
    for b in coarse.boundaries:
        curve = gt.vertices[b.vertex_indices]
        f = fit_strip((coarse.mesh.vertices - c) / s, coarse.mesh.faces, b,
                      BoundaryTarget(b.name, (curve - c) / s), cfg.boundary)
        idx.append(f.vertex_indices); pos.append(f.positions * s + c)
    lm, first = np.unique(np.concatenate(idx), return_index=True)
    lp = np.concatenate(pos)[first]

    if args.repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    out = {"machine": machine_info(), "num_vertices": coarse.mesh.num_vertices, "num_target_vertices": target.num_vertices,
           "repeats": args.repeats, "start_chamfer_mm": surface_metrics(coarse.mesh, gt).chamfer_mm}
    no_polish = dataclasses.replace(cfg.nicp, polish_iterations=0)
    src = trimesh.Trimesh(coarse.mesh.vertices, coarse.mesh.faces, process=False)
    tgt = trimesh.Trimesh(target.vertices, target.faces, process=False)
    runs = {"ours": [], "ours_linear_only": [], "trimesh": []}
    for rep in range(args.repeats):
        t = time.perf_counter()
        ours = nicp(coarse.mesh, target, lm, lp, cfg.nicp)
        runs["ours"].append((time.perf_counter() - t, ours.vertices))
        t = time.perf_counter()
        lin = nicp(coarse.mesh, target, lm, lp, no_polish)
        runs["ours_linear_only"].append((time.perf_counter() - t, lin.vertices))
        if not args.skip_trimesh:
            t = time.perf_counter()
            v_tm = trimesh.registration.nricp_amberg(src, tgt, source_landmarks=lm, target_positions=lp)
            runs["trimesh"].append((time.perf_counter() - t, np.asarray(v_tm)))
        print(f"repeat {rep + 1}/{args.repeats}: " + ", ".join(
            f"{k} {v[-1][0]:.2f} s" for k, v in runs.items() if v), flush=True)
    out["ours_iterations_per_stage"] = list(ours.iterations_per_stage)
    for name, rr in runs.items():
        if not rr:
            continue
        out[f"{name}_seconds_runs"] = [r[0] for r in rr]
        out[f"{name}_seconds_median"] = float(np.median([r[0] for r in rr]))
        # the solvers are deterministic, so the Chamfer of each repeat is the same up to the metric's
        # sampling; it is evaluated per repeat with a different sampling seed and the median reported
        out[f"{name}_chamfer_mm_median"] = float(np.median([
            surface_metrics(coarse.mesh.with_vertices(r[1]), gt, seed=i).chamfer_mm for i, r in enumerate(rr)]))
    if runs["trimesh"]:
        ratios = [tm[0] / o[0] for tm, o in zip(runs["trimesh"], runs["ours"])]
        out["speedup_runs"] = ratios
        out["speedup_median"] = float(np.median(ratios))
        out["chamfer_ratio_ours_over_trimesh_median"] = out["ours_chamfer_mm_median"] / out["trimesh_chamfer_mm_median"]
    print(json.dumps(out, indent=1))
    if args.json:
        from garverse.io.atomic import write_json

        write_json(args.json, out)


def protocol_templates(args) -> None:
    """Coarse = the category template at rest; ground truth = it with fold-like waves and a sway;
    targets made as marching cubes would (noise-free; realistic = 2 mm noise + smoothing; drop_regions
    = realistic with two 3 cm balls removed away from the boundaries); boundary targets = the true
    boundary curves ("curve") or the target surface inside 15 mm tubes around them ("band", the
    tube's centre line known, or estimated from the band: "band_est_axis")."""
    from garverse.register.protocol import (NOISE_FREE, REALISTIC, deformed_ground_truth, run_protocol,
                                            thin_part_drop_regions)
    from garverse.garment.templates import get_template
    from garverse.register import registration_config

    out = {}
    specs = {"noise_free": NOISE_FREE, "realistic": REALISTIC}
    for cat in args.categories.split(","):
        tpl = get_template(cat)
        gt = deformed_ground_truth(tpl, seed=1)
        for label in args.cases.split(","):
            spec_name, kind, axis, drop = CASES[label]
            spec = specs[spec_name]
            if drop:
                spec = dataclasses.replace(spec, drop_regions=thin_part_drop_regions(gt, tpl, seed=1))
            cfg = registration_config(cat)
            if args.legacy:
                from garverse.register import legacy_registration_config

                cfg = legacy_registration_config(cfg)
            r = run_protocol(tpl, gt, spec, cfg, boundary_kind=kind, band_axis=axis).as_dict()
            out[f"{cat}/{label}"] = r
            rim = "" if r["rim_error_median_mm"] is None else (
                f"  rim {r['rim_error_median_mm']:.2f} mm, crease {100 * r['crease_fraction']:.0f}%")
            print(f"{cat:6s} {label:24s} V={tpl.mesh.num_vertices:5d} CD {r['before']['chamfer_mm']:6.2f} -> "
                  f"{r['after']['chamfer_mm']:5.2f} mm ({100 * r['chamfer_reduction']:4.1f}% less)  NC "
                  f"{r['before']['normal_consistency']:.3f} -> {r['after']['normal_consistency']:.3f}  boundary "
                  f"median {r['boundary_error_median_mm']:.2f} mm (p90 {r['boundary_error_p90_mm']:.2f}, start "
                  f"{r['boundary_error_before_median_mm']:.2f}){rim}  {sum(r['seconds'].values()):.1f} s", flush=True)
    if args.json:
        from garverse.io.atomic import write_json

        write_json(args.json, out)


if __name__ == "__main__":
    main()
