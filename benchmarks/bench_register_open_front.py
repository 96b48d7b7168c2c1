"""Registration onto open-front coats (issue 10): the coat template (its front opening, collar and
one ``opening`` boundary loop) registered onto draped coats of other styles, through the evaluation
protocol (``register.protocol.run_protocol``: an implicit-like, capped and re-meshed target made from
the draped ground truth, whose own loops give the boundary curves).

Targets: the coat's garment program at a style, draped on the mean rest body (``sim.api.drape``,
``DRAPE_FAST``, as the Garment Style database does; cached in ``--cache``). Starts: the default
template, and the same style's (undraped) program output, i.e. a style-matched coarse estimate.
Reported per (target, start): Chamfer (mm, before / after), normal consistency, p99 and max vertex
distances both ways (mm), flipped faces against the ground truth (same topology), seconds.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_register_open_front.py [--cache runs/bench_open_front]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import print_machine

STYLES = {
    "slightly_open": {},
    "open_long": {"front_overlap": -0.16, "length": 1.0},
    "buttoned_stand_collar": {"front_overlap": 0.08, "collar_fold": 0.0, "collar_height": 0.03},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="runs/bench_open_front", help="draped targets are kept here")
    ap.add_argument("--styles", default=",".join(STYLES))
    ap.add_argument("--spec", choices=["noise_free", "realistic"], default="realistic")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from garverse.core.compute import configure_threads
    from garverse.core.mesh import TriMesh
    from garverse.garment.bodyfit import mean_body_context
    from garverse.garment.program import run_program
    from garverse.garment.style import style_space
    from garverse.garment.templates import assemble_template, get_template, topology
    from garverse.geometry.metrics import flipped_face_fraction, vertex_distances
    from garverse.register import registration_config
    from garverse.register.protocol import NOISE_FREE, REALISTIC, run_protocol
    from garverse.sim.api import drape
    from garverse.sim.config import DRAPE_FAST

    configure_threads()
    print_machine()
    ctx, topo, space = mean_body_context(), topology("coat"), style_space("coat")
    template = get_template("coat")
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    spec = {"noise_free": NOISE_FREE, "realistic": REALISTIC}[args.spec]
    rows = {}
    for name in args.styles.split(","):
        style = space.as_dict(space.default)
        style.update(STYLES[name])
        program = run_program(topo, "coat", style, ctx.measurements, ctx.vertices_rest, ctx.faces).vertices
        path = cache / f"{name}.npy"
        if not path.is_file():
            sim = drape(TriMesh(program, topo.faces), ctx.vertices_rest, ctx.faces, template.held, DRAPE_FAST, seed=1)
            np.save(path, sim.vertices)
        gt = TriMesh(np.load(path), topo.faces)
        for start_name, start in (("default_template", template), ("style_matched", assemble_template("coat", program))):
            t0 = time.perf_counter()
            res = run_protocol(start, gt, spec, registration_config("coat"))
            vd = vertex_distances(res.registered, gt)
            row = {"chamfer_before_mm": round(res.before["chamfer_mm"], 2), "chamfer_after_mm": round(res.after["chamfer_mm"], 2),
                   "normal_consistency": round(res.after["normal_consistency"], 3),
                   "p99_reg_to_gt_mm": round(vd.pred_to_gt_p99_mm, 2), "max_reg_to_gt_mm": round(vd.pred_to_gt_max_mm, 2),
                   "p99_gt_to_reg_mm": round(vd.gt_to_pred_p99_mm, 2), "max_gt_to_reg_mm": round(vd.gt_to_pred_max_mm, 2),
                   "flipped_faces": round(flipped_face_fraction(res.registered, gt), 4),
                   "boundary_error_median_mm": round(res.boundary_error_median_mm, 2),
                   "seconds": round(time.perf_counter() - t0, 1)}
            rows[f"{name}/{start_name}"] = row
            print(f"{name:24s} {start_name:17s} " + " ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
