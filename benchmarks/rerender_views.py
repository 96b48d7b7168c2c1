"""More views of a ``garverse synth`` run's fine samples, in the same layout (benchmark input).

    .venv/bin/python benchmarks/rerender_views.py SYNTH_DIR OUT_DIR [--views 8] [--seed 123]

Writes ``OUT_DIR/fine/<category>/<i>/renders/view_XX/`` (render sets from cameras drawn like the
synthesis's) beside a copy of each sample's ``body.json``, so that ``bench_body.py --synthetic
OUT_DIR`` measures the body stage on many views of the same bodies.
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from garverse.io.mesh_io import read_mesh
from garverse.render.cameras import CameraConfig, sample_camera
from garverse.render.views import render_sample, save_render_set


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("synth_dir")
    ap.add_argument("out_dir")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    samples = sorted(p for p in Path(args.synth_dir).glob("fine/*/*") if (p / "garment_posed.ply").is_file())
    if not samples:
        raise SystemExit(f"no fine samples under {args.synth_dir}/fine/*/*")
    for s in samples:
        garment, body = read_mesh(s / "garment_posed.ply"), read_mesh(s / "body_posed.ply")
        others = [read_mesh(p) for p in sorted(s.glob("other_*.ply"))]
        allv = np.concatenate([body.vertices, garment.vertices] + [o.vertices for o in others])
        out = Path(args.out_dir) / s.relative_to(args.synth_dir)
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(s / "body.json", out / "body.json")
        for v in range(args.views):
            cam = sample_camera(rng, allv.min(0), allv.max(0), CameraConfig(), points_world=allv)
            save_render_set(out / "renders" / f"view_{v:02d}", render_sample(garment, body, others, cam, rng))
        print(out)


if __name__ == "__main__":
    main()
