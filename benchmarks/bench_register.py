"""Benchmark: our NICP vs ``trimesh.registration.nricp_amberg`` on the same inputs, one run.

Both get the same coarse template (~10k vertices), the same implicit-like target (marching cubes of
the capped ground truth) and the same landmarks (our fitted boundary strips). Reported: wall time
and final Chamfer to the ground truth of each, and the ratios.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_register.py --rows 100 --cols 100
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=100)
    ap.add_argument("--cols", type=int, default=100)
    ap.add_argument("--noise", action="store_true", help="realistic (noised, smoothed) target")
    ap.add_argument("--skip-trimesh", action="store_true")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--protocol-templates", action="store_true",
                    help="instead: the evaluation protocol on the real category templates (noise-free and realistic)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    if args.protocol_templates:
        return protocol_templates(args)
    import trimesh

    from garverse.evaluate.fixtures import skirt_template
    from garverse.evaluate.metrics import surface_metrics
    from garverse.evaluate.protocol import NOISE_FREE, REALISTIC, implicit_like_target
    from garverse.register import BoundaryTarget, RegistrationConfig, fit_strip, nicp
    from garverse.register.nicp import _normaliser

    coarse = skirt_template(args.rows, args.cols)
    gt = skirt_template(args.rows, args.cols, fold_amplitude_m=0.025, num_folds=7, tilt_m=0.05,
                        hem_wave_m=0.04, length_m=0.6, hem_radius_m=0.30).mesh
    target = implicit_like_target(gt, REALISTIC if args.noise else NOISE_FREE)
    cfg = RegistrationConfig()

    # shared landmarks: our boundary strip fits (not part of either timing)
    c, s = _normaliser(coarse.mesh.vertices)
    idx, pos = [], []
    for b in coarse.boundaries:
        curve = gt.vertices[b.vertex_indices]
        f = fit_strip((coarse.mesh.vertices - c) / s, coarse.mesh.faces, b,
                      BoundaryTarget(b.name, (curve - c) / s), cfg.boundary)
        idx.append(f.vertex_indices); pos.append(f.positions * s + c)
    lm, first = np.unique(np.concatenate(idx), return_index=True)
    lp = np.concatenate(pos)[first]

    out = {"num_vertices": coarse.mesh.num_vertices, "num_target_vertices": target.num_vertices,
           "start_chamfer_mm": surface_metrics(coarse.mesh, gt).chamfer_mm}
    t = time.perf_counter()
    ours = nicp(coarse.mesh, target, lm, lp, cfg.nicp)
    out["ours_seconds"] = time.perf_counter() - t
    out["ours_chamfer_mm"] = surface_metrics(coarse.mesh.with_vertices(ours.vertices), gt).chamfer_mm
    out["ours_iterations_per_stage"] = list(ours.iterations_per_stage)
    no_polish = RegistrationConfig().nicp.__class__(polish_iterations=0)
    t = time.perf_counter()
    lin = nicp(coarse.mesh, target, lm, lp, no_polish)
    out["ours_linear_only_seconds"] = time.perf_counter() - t
    out["ours_linear_only_chamfer_mm"] = surface_metrics(coarse.mesh.with_vertices(lin.vertices), gt).chamfer_mm
    print(json.dumps(out, indent=1), flush=True)

    if not args.skip_trimesh:
        src = trimesh.Trimesh(coarse.mesh.vertices, coarse.mesh.faces, process=False)
        tgt = trimesh.Trimesh(target.vertices, target.faces, process=False)
        t = time.perf_counter()
        v_tm = trimesh.registration.nricp_amberg(src, tgt, source_landmarks=lm, target_positions=lp)
        out["trimesh_seconds"] = time.perf_counter() - t
        out["trimesh_chamfer_mm"] = surface_metrics(coarse.mesh.with_vertices(np.asarray(v_tm)), gt).chamfer_mm
        out["speedup"] = out["trimesh_seconds"] / out["ours_seconds"]
        out["chamfer_ratio_ours_over_trimesh"] = out["ours_chamfer_mm"] / out["trimesh_chamfer_mm"]
    print(json.dumps(out, indent=1))
    if args.json:
        from garverse.io.atomic import write_json

        write_json(args.json, out)


def protocol_templates(args) -> None:
    """Coarse = the category template at rest; ground truth = it with fold-like waves and a sway;
    targets made as marching cubes would (noise-free and realistic); boundary targets = the true
    boundary curves ("curve") and the target surface inside 15 mm tubes around them ("band")."""
    from garverse.evaluate.protocol import NOISE_FREE, REALISTIC, deformed_ground_truth, run_protocol
    from garverse.garment.templates import get_template
    from garverse.register import registration_config

    out = {}
    for cat in ("skirt", "dress", "pant", "top", "coat"):
        tpl = get_template(cat)
        gt = deformed_ground_truth(tpl, seed=1)
        for label, spec, kind in (("noise_free", NOISE_FREE, "curve"), ("realistic", REALISTIC, "curve"),
                                  ("realistic_band", REALISTIC, "band")):
            r = run_protocol(tpl, gt, spec, registration_config(cat), boundary_kind=kind).as_dict()
            out[f"{cat}/{label}"] = r
            print(f"{cat:6s} {label:15s} V={tpl.mesh.num_vertices:5d} CD {r['before']['chamfer_mm']:6.2f} -> "
                  f"{r['after']['chamfer_mm']:5.2f} mm ({100 * r['chamfer_reduction']:4.1f}% less)  NC "
                  f"{r['before']['normal_consistency']:.3f} -> {r['after']['normal_consistency']:.3f}  boundary "
                  f"median {r['boundary_error_median_mm']:.2f} mm (p90 {r['boundary_error_p90_mm']:.2f}, start "
                  f"{r['boundary_error_before_median_mm']:.2f})  {sum(r['seconds'].values()):.1f} s", flush=True)
    if args.json:
        from garverse.io.atomic import write_json

        write_json(args.json, out)


if __name__ == "__main__":
    main()
