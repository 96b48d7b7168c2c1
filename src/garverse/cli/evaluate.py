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
        "evaluate", help="Chamfer / normal consistency / F-score / volume IoU / vertex distances of predicted vs "
                         "ground-truth meshes",
        description="Compare PRED with GT (two mesh files, or two directories whose mesh files are paired by "
                    "relative path). Prints a Markdown table; with --out writes metrics.json and metrics.md. "
                    "A metric that cannot be computed for an item (e.g. volume IoU of a mesh whose holes "
                    "cannot be capped) is n/a, with its reason listed below the table and in metrics.json; the others are still reported.")
    p.add_argument("pred", type=Path)
    p.add_argument("gt", type=Path)
    p.add_argument("--out", type=Path, default=None, help="directory for metrics.json and metrics.md")
    p.add_argument("--num-samples", type=int, default=100_000, help="surface samples per mesh")
    p.add_argument("--num-volume-samples", type=int, default=200_000, help="uniform points for volume IoU")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--template", type=Path, default=None,
                   help="mesh with the predictions' faces, posed like them (e.g. the coarse garment registration "
                        "started from), or a directory of such meshes paired with GT by relative path: enables "
                        "the flipped-face fraction")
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


def _mean(values: list) -> float | None:
    got = [v for v in values if v is not None]
    return float(np.mean(got)) if got else None


def markdown_table(rows: dict[str, dict], mean: dict) -> str:
    """Per-item rows and the mean over the items where each metric is available; ``n/a`` = unavailable."""
    keys = list(mean)
    lines = ["| item | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in list(rows.items()) + [("**mean**", mean)]:
        lines.append(f"| {name} | " + " | ".join("n/a" if r[k] is None else f"{r[k]:.4g}" for k in keys) + " |")
    return "\n".join(lines) + "\n"


def unavailable_lines(unavailable: dict[str, dict[str, str]]) -> str:
    """One Markdown bullet per (metric, reason): how many items, which ones (up to 5)."""
    by_reason: dict[tuple[str, str], list[str]] = {}
    for item, reasons in unavailable.items():
        for metric, reason in reasons.items():
            by_reason.setdefault((metric, reason), []).append(item)
    if not by_reason:
        return ""
    lines = ["", "Unavailable metrics:"]
    for (metric, reason), items in sorted(by_reason.items()):
        shown = ", ".join(items[:5]) + (", ..." if len(items) > 5 else "")
        lines.append(f"- {metric} on {len(items)} of {len(unavailable)} items ({shown}): {reason}")
    return "\n".join(lines) + "\n"


def _template_for(template: Path | None, gt_root: Path, gt: Path) -> Path | None:
    if template is None or template.is_file():
        return template
    rel = gt.relative_to(gt_root) if gt_root.is_dir() else Path(gt.name)
    path = template / rel
    if not path.is_file():
        raise ValueError(f"no template mesh {path} for ground truth {gt}")
    return path


def run(args: argparse.Namespace) -> int:
    from garverse.evaluate.metrics import evaluate_meshes
    from garverse.io.atomic import atomic_dir, write_bytes, write_json
    from garverse.io.mesh_io import read_mesh

    pairs = _pairs(args.pred, args.gt)
    template_paths = [_template_for(args.template, args.gt, g) for _, _, g in pairs]
    # all inputs read before any work
    loaded = [(n, read_mesh(p), read_mesh(g), None if t is None else read_mesh(t))
              for (n, p, g), t in zip(pairs, template_paths)]
    rows, unavailable = {}, {}
    for name, pred, gt, template in loaded:
        m = evaluate_meshes(pred, gt, args.num_samples, args.num_volume_samples, args.seed, template)
        rows[name], unavailable[name] = m.as_dict(), dict(m.unavailable)
        log.info("%s: chamfer %s mm%s", name, rows[name]["chamfer_mm"],
                 f", unavailable: {', '.join(m.unavailable)}" if m.unavailable else "")
    keys = next(iter(rows.values()))
    mean = {k: _mean([r[k] for r in rows.values()]) for k in keys}
    num_available = {k: sum(r[k] is not None for r in rows.values()) for k in keys}
    text = markdown_table(rows, mean) + unavailable_lines(unavailable)
    if args.out is not None:
        with atomic_dir(args.out) as tmp:
            write_json(tmp / "metrics.json", {
                "items": {n: {**r, "unavailable": unavailable[n]} for n, r in rows.items()},
                "mean": mean, "num_available": num_available, "num_items": len(rows),
                "num_samples": args.num_samples, "seed": args.seed,
                "template": None if args.template is None else str(args.template)})
            write_bytes(tmp / "metrics.md", text.encode())
    print(text, end="")
    return 0
