"""``garverse register --template T --target M --target-boundaries B.npz --out DIR``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "register", help="fit a template-topology garment onto a fine target mesh (boundary fit + NICP)",
        description="Register a coarse garment (template topology, open boundaries) onto a fine target "
                    "mesh. Writes DIR/registered.ply, DIR/report.json and DIR/manifest.json, atomically.")
    p.add_argument("--template", required=True, type=Path, help="template mesh (PLY/OBJ), metres, with open boundaries")
    p.add_argument("--target", required=True, type=Path, help="target mesh (PLY/OBJ), same frame and units")
    p.add_argument("--target-boundaries", type=Path, default=None,
                   help="NPZ of (K, 3) point arrays, one per template boundary loop: points along each target "
                        "boundary curve (or, with --boundary-kind band, target surface points near it); "
                        "matched to the template's loops by centroid")
    p.add_argument("--boundary-kind", choices=("curve", "band"), default="curve",
                   help="curve: points along each boundary; band: target surface points inside a boundary "
                        "cylinder (the boundary is extracted as the crease where the garment meets the cap)")
    p.add_argument("--prealign", choices=("similarity", "rigid", "none"), default=None,
                   help="pre-align the template on its fitted boundary strips before NICP (default: the "
                        "category preset's, similarity)")
    p.add_argument("--category", default="skirt", help="garment category, picks the registration schedule")
    p.add_argument("--out", required=True, type=Path, help="output directory (replaced as a whole)")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    from garverse.io.atomic import atomic_dir, write_json
    from garverse.io.manifest import new_manifest, write_manifest
    from garverse.io.mesh_io import read_mesh, write_mesh
    from garverse.register import (RegistrationInputError, boundaries_from_topology, check_mesh,
                                   match_boundary_targets, register_garment, registration_config)

    import dataclasses

    config = registration_config(args.category)
    if args.prealign is not None:
        config = dataclasses.replace(config, prealign=args.prealign)
    template = read_mesh(args.template)
    target = read_mesh(args.target)
    check_mesh(template, "template")
    loops = boundaries_from_topology(template)
    if not loops:
        raise RegistrationInputError(f"template {args.template} has no open boundary: nothing to register")
    if args.target_boundaries is None:
        raise RegistrationInputError(
            "missing boundary annotations: pass --target-boundaries B.npz with one (K, 3) array per template "
            f"boundary ({len(loops)} here)")
    try:
        with np.load(args.target_boundaries) as npz:
            curves = [np.asarray(npz[k], dtype=np.float64) for k in sorted(npz.files)]
    except (OSError, ValueError) as exc:
        raise RegistrationInputError(f"cannot read boundary annotations {args.target_boundaries}: {exc}") from exc
    targets = match_boundary_targets(loops, template.vertices, curves, args.boundary_kind)
    result = register_garment(template, target, targets, config, boundaries=loops)

    report = {
        "num_vertices": template.num_vertices,
        "num_faces": template.num_faces,
        "topology_preserved": bool(np.array_equal(result.mesh.faces, template.faces)),
        "mean_distance_to_target_m": result.nicp.mean_distance,
        "nicp_iterations_per_stage": list(result.nicp.iterations_per_stage),
        "boundary_fit_chamfer_m2": {f.name: f.final_chamfer for f in result.strips},
        "band_rim_crease_fraction": {f.name: f.crease_fraction for f in result.strips if f.crease_fraction is not None},
        "prealignment": None if result.prealignment is None else {
            "rotation": result.prealignment.rotation.tolist(), "translation_m": result.prealignment.translation.tolist(),
            "scale": result.prealignment.scale, "rotation_angle_deg": result.prealignment.rotation_angle_deg},
        "seconds": result.seconds,
    }
    manifest = new_manifest("register", config, inputs={"template": str(args.template), "target": str(args.target),
                                                         "target_boundaries": str(args.target_boundaries)})
    manifest["config"]["category"] = args.category
    manifest["items"]["registered"] = {"mesh": "registered.ply", "report": "report.json"}
    with atomic_dir(args.out) as tmp:
        write_mesh(tmp / "registered.ply", result.mesh)
        write_json(tmp / "report.json", report)
        write_manifest(tmp / "manifest.json", manifest)
    log.info("wrote %s", args.out)
    return 0


