"""Registration on hard cases (issue 9): styles far from the category template and posed garments,
registered from the default template and from a style-matched start, with the settings before the
issue-9 guards ("old") and the current defaults ("new").

Cases (``CASES``): a garment program's output at a style far from the template (shorts vs the
full-length trousers template, long narrow sleeves vs the T-shirt's short wide ones, a tall stand
collar vs a binding, a long flared skirt), draped on the mean rest body (``sim.api.drape``,
``DRAPE_FAST``; cached in ``--cache``), optionally posed (``garment.posing.pose_garment`` with a pose
from ``body.poses.sample_pose``: arms raised, a walking stride) and pushed out of the posed body.
Targets: the evaluation protocol's realistic, capped and re-meshed copy of that ground truth
(``register.protocol.run_protocol``), boundary targets = the ground truth's own loops.
Starts: ``default``: the category template (posed like the ground truth); ``matched``: the same
style's undraped program output (posed likewise), i.e. a style-matched coarse estimate.

Reported per (case, start, settings): Chamfer to the ground truth (mm), p99 / max vertex distances
both ways (mm), flipped faces against the ground truth (same topology) and against the start (the
coarse garment it was registered from; the draped ground truth's own fold-overs, flipped against the
undraped style-matched start, are printed per case as ``gt folds``), the worst boundary strip's
p90 distance to the ground-truth surface (mm, and which strip), the largest edge stretch against the
ground truth (registered / ground-truth edge length, 99.9th percentile), the pre-alignment scale and
seconds.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_register_hard.py [--cases ...] [--settings old,new]
        [--starts default,matched] [--render DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import machine_info, print_machine


@dataclass(frozen=True)
class Case:
    category: str
    style: dict = field(default_factory=dict)
    pose: str | None = None
    pose_seed: int = 0
    drape: bool = True
    """False: the ground truth is the program output with fold-like waves (``deformed_ground_truth``)."""


CASES: dict[str, Case] = {
    "pant_shorts": Case("pant", {"leg_length": 0.0}),
    "pant_skinny_walk": Case("pant", {"leg_width": 0.0}, "walking", 3),
    "top_long_narrow": Case("top", {"sleeve_length": 1.0, "sleeve_width": 0.0}),
    # its drape blows up at the collar (DRAPE_FAST): waves instead
    "top_high_collar": Case("top", {"collar_height": 0.08, "collar_fold": 0.0, "neck_width": 0.0}, drape=False),
    "top_arms_raised": Case("top", {"sleeve_length": 1.0, "sleeve_width": 0.0}, "arms_raised", 1),
    "skirt_long_walk": Case("skirt", {"length": 0.9, "flare": 0.3}, "walking", 3),
    "coat_arms_raised": Case("coat", {}, "arms_raised", 1),
}


def legacy_config(cfg):
    """The registration settings before the issue-9 guards: every guard term off."""
    from garverse.register.config import legacy_registration_config

    return legacy_registration_config(cfg)


def _posed_body(kind: str, seed: int):
    import torch

    from garverse.body.anny_body import get_body
    from garverse.body.poses import sample_pose
    from garverse.core.body import BodyParams

    body = get_body()
    pose = sample_pose(np.random.default_rng(seed), body, kind)
    params = BodyParams(torch.full((1, 6), 0.5), torch.as_tensor(pose)[None], torch.zeros(1, 3))
    with torch.no_grad():
        st = body.forward(params)
    return st.bone_transforms[0], st.vertices_posed[0].double().numpy()


def build_case(name: str, case: Case, cache: Path):
    """(ground truth TriMesh, {start name: GarmentTemplate}) for one case."""
    from garverse.core.mesh import TriMesh
    from garverse.garment.bodyfit import mean_body_context
    from garverse.garment.posing import pose_garment, resolve_collisions
    from garverse.garment.program import run_program
    from garverse.garment.style import style_space
    from garverse.garment.templates import assemble_template, get_template, topology
    from garverse.sim.api import drape
    from garverse.sim.config import DRAPE_FAST

    cat = case.category
    ctx, topo, space = mean_body_context(), topology(cat), style_space(cat)
    template = get_template(cat)
    style = space.as_dict(space.default)
    style.update(case.style)
    program = run_program(topo, cat, style, ctx.measurements, ctx.vertices_rest, ctx.faces).vertices
    key = "_".join([cat] + [f"{k}{v:g}" for k, v in sorted(case.style.items())]) or cat
    path = cache / f"drape_{key}.npy"
    if not case.drape:
        from garverse.register.protocol import deformed_ground_truth

        gt_v = deformed_ground_truth(assemble_template(cat, program), amplitude_m=0.01, seed=1).vertices
    else:
        if not path.is_file():
            sim = drape(TriMesh(program, topo.faces), ctx.vertices_rest, ctx.faces, template.held, DRAPE_FAST, seed=1)
            np.save(path, sim.vertices)
        gt_v = np.load(path)
        grow = np.ptp(gt_v, axis=0).max() / np.ptp(program, axis=0).max()
        if grow > 1.2:
            raise RuntimeError(f"{name}: the drape blew up (extent {grow:.2f}x the program's); delete {path} "
                               "or use drape=False")
    starts = {"default": template.mesh.vertices, "matched": program}
    if case.pose is not None:
        bone_t, body_posed = _posed_body(case.pose, case.pose_seed)

        def posed(v):
            return resolve_collisions(pose_garment(v, topo.faces, ctx, bone_t, None, 10), body_posed, ctx.faces)

        gt_v = posed(gt_v)
        starts = {k: posed(v) for k, v in starts.items()}
    return TriMesh(gt_v, topo.faces), {k: assemble_template(cat, v) for k, v in starts.items()}


def strip_p90_mm(registered, template, gt) -> dict[str, float]:
    """Per boundary: p90 of the distances (mm) of its strip vertices (loop + rings) to the gt surface."""
    from garverse.geometry.metrics import point_to_surface

    d = 1000.0 * point_to_surface(registered.vertices, gt)[0]
    return {b.name: float(np.percentile(d[np.union1d(b.strip_indices, b.vertex_indices)], 90))
            for b in template.boundaries}


def edge_stretch(registered, gt) -> float:
    """99.9th percentile of registered / ground-truth edge length (same topology)."""
    from garverse.geometry.topology import unique_edges

    e = unique_edges(registered.faces)
    lr = np.linalg.norm(registered.vertices[e[:, 0]] - registered.vertices[e[:, 1]], axis=1)
    lg = np.linalg.norm(gt.vertices[e[:, 0]] - gt.vertices[e[:, 1]], axis=1)
    return float(np.percentile(lr / np.maximum(lg, 1e-9), 99.9))


def run_one(start, gt, cfg, spec):
    from garverse.geometry.metrics import flipped_face_fraction, vertex_distances
    from garverse.register.protocol import run_protocol

    t0 = time.perf_counter()
    res = run_protocol(start, gt, spec, cfg, num_samples=50_000)
    secs = time.perf_counter() - t0
    reg = res.registered
    vd = vertex_distances(reg, gt)
    strips = strip_p90_mm(reg, start, gt)
    worst = max(strips, key=strips.get)
    return reg, {
        "chamfer_before_mm": res.before["chamfer_mm"], "chamfer_mm": res.after["chamfer_mm"],
        "p99_reg_to_gt_mm": vd.pred_to_gt_p99_mm, "max_reg_to_gt_mm": vd.pred_to_gt_max_mm,
        "p99_gt_to_reg_mm": vd.gt_to_pred_p99_mm, "max_gt_to_reg_mm": vd.gt_to_pred_max_mm,
        "flipped_pct": 100.0 * flipped_face_fraction(reg, gt),
        "flipped_vs_start_pct": 100.0 * flipped_face_fraction(reg, start.mesh),
        "strip_p90_mm": strips[worst], "worst_strip": worst, "strip_p90_by_boundary_mm": strips,
        "stretch_p999": edge_stretch(reg, gt), "prealign_scale": res.prealign_scale,
        "boundary_median_mm": res.boundary_error_median_mm, "seconds": secs}


def render(path: Path, reg, gt) -> None:
    from PIL import Image

    from garverse.render.preview import render_mesh_thumbnail

    tiles = []
    for view in ("front", "back", "left"):
        tiles.append(np.concatenate([render_mesh_thumbnail([(gt, (0.6, 0.75, 0.9))], view, 384),
                                     render_mesh_thumbnail([(reg, (0.9, 0.7, 0.5))], view, 384)], axis=0))
    Image.fromarray(np.concatenate(tiles, axis=1)).save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="runs/bench_register_hard", help="draped ground truths are kept here")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--starts", default="default,matched")
    ap.add_argument("--settings", default="old,new")
    ap.add_argument("--spec", choices=["noise_free", "realistic"], default="realistic")
    ap.add_argument("--render", default=None, help="write ground truth / result PNGs here")
    ap.add_argument("--save", default=None, help="write registered meshes (NPZ) here")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from garverse.core.compute import configure_threads
    from garverse.register import registration_config
    from garverse.register.protocol import NOISE_FREE, REALISTIC

    configure_threads()
    print_machine()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    spec = {"noise_free": NOISE_FREE, "realistic": REALISTIC}[args.spec]
    rows: dict = {"machine": machine_info()}
    cols = ("chamfer_before_mm", "chamfer_mm", "p99_reg_to_gt_mm", "max_reg_to_gt_mm", "p99_gt_to_reg_mm",
            "max_gt_to_reg_mm", "flipped_pct", "flipped_vs_start_pct", "strip_p90_mm", "stretch_p999",
            "prealign_scale", "seconds")
    print("| case | start | settings | " + " | ".join(cols) + " | worst strip |")
    print("|" + "---|" * (len(cols) + 4))
    for name in args.cases.split(","):
        case = CASES[name]
        gt, starts = build_case(name, case, cache)
        from garverse.geometry.metrics import flipped_face_fraction

        rows[f"{name}/gt_folds_pct"] = folds = 100.0 * flipped_face_fraction(gt, starts["matched"].mesh)
        print(f"| {name} | gt folds: {folds:.2g} % of faces flipped against the matched start |", flush=True)
        for start_name in args.starts.split(","):
            for setting in args.settings.split(","):
                cfg = registration_config(case.category)
                if setting == "old":
                    cfg = legacy_config(cfg)
                reg, row = run_one(starts[start_name], gt, cfg, spec)
                rows[f"{name}/{start_name}/{setting}"] = row
                print(f"| {name} | {start_name} | {setting} | " + " | ".join(
                    f"{row[c]:.3g}" if isinstance(row[c], float) else str(row[c]) for c in cols)
                      + f" | {row['worst_strip']} |", flush=True)
                if args.render:
                    Path(args.render).mkdir(parents=True, exist_ok=True)
                    render(Path(args.render) / f"{name}_{start_name}_{setting}.png", reg, gt)
                if args.save:
                    Path(args.save).mkdir(parents=True, exist_ok=True)
                    np.savez(Path(args.save) / f"{name}_{start_name}_{setting}.npz", registered=reg.vertices,
                             gt=gt.vertices, start=starts[start_name].mesh.vertices, faces=gt.faces)
    if args.json:
        from garverse.io.atomic import write_json

        write_json(args.json, rows)


if __name__ == "__main__":
    main()
