"""``garverse evaluate PRED GT [--out DIR]``: metrics of meshes or of directories of meshes."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".off", ".stl")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "evaluate", help="Chamfer / normal consistency / F-score / volume IoU of predicted vs ground-truth meshes",
        description="Compare PRED with GT (two mesh files, or two directories whose mesh files are paired by "
                    "relative path). Prints a Markdown table; with --out writes metrics.json and metrics.md.")
    p.add_argument("pred", type=Path)
    p.add_argument("gt", type=Path)
    p.add_argument("--out", type=Path, default=None, help="directory for metrics.json and metrics.md")
    p.add_argument("--num-samples", type=int, default=100_000, help="surface samples per mesh")
    p.add_argument("--num-volume-samples", type=int, default=200_000, help="uniform points for volume IoU")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=run)
    return p


def _pairs(pred: Path, gt: Path) -> list[tuple[str, Path, Path]]:
    if pred.is_file() and gt.is_file():
        return [(pred.stem, pred, gt)]
    if pred.is_dir() and gt.is_dir():
        found = sorted(p.relative_to(gt) for p in gt.rglob("*") if p.suffix.lower() in MESH_SUFFIXES)
        if not found:
            raise ValueError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) under {gt}")
        missing = [str(r) for r in found if not (pred / r).is_file()]
        if missing:
            raise ValueError(f"{len(missing)} ground-truth meshes have no prediction in {pred}, e.g. {missing[0]}")
        return [(str(r.with_suffix("")), pred / r, gt / r) for r in found]
    raise ValueError(f"PRED and GT must both be mesh files or both directories: {pred}, {gt}")


def markdown_table(rows: dict[str, dict], mean: dict) -> str:
    keys = list(mean)
    lines = ["| item | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in list(rows.items()) + [("**mean**", mean)]:
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.4g}" for k in keys) + " |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from garverse.evaluate.metrics import evaluate_meshes
    from garverse.io.atomic import atomic_dir, write_bytes, write_json
    from garverse.io.mesh_io import read_mesh

    pairs = _pairs(args.pred, args.gt)
    loaded = [(n, read_mesh(p), read_mesh(g)) for n, p, g in pairs]  # all inputs checked before any work
    rows = {}
    for name, pred, gt in loaded:
        rows[name] = evaluate_meshes(pred, gt, args.num_samples, args.num_volume_samples, args.seed).as_dict()
        log.info("%s: chamfer %.3f mm", name, rows[name]["chamfer_mm"])
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in next(iter(rows.values()))}
    table = markdown_table(rows, mean)
    if args.out is not None:
        with atomic_dir(args.out) as tmp:
            write_json(tmp / "metrics.json", {"items": rows, "mean": mean, "num_items": len(rows),
                                              "num_samples": args.num_samples, "seed": args.seed})
            write_bytes(tmp / "metrics.md", table.encode())
    print(table, end="")
    return 0
