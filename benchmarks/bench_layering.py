"""How far an outfit's garments pass through each other, in ``garverse reconstruct`` outputs.

An outfit is worn in the layer order (``vision.parsed_masks.LAYER_ORDER``: pant, skirt, dress, top,
coat; ``garment.posing.wear_in_order``). For every person directory of the given outputs and every
pair (inner, outer) of its garments, this counts the inner garment's edges that cross the outer
garment's surface: each crossing edge is a piece of an intersection curve, where the inner garment
shows through the outer one (a top's pink patches through a coat in ``views.png``). Printed per
pair, for the coarse (``<category>_coarse.ply``, when the fine level ran) and the final garments:
crossing edges, their share of the inner garment's edges, and the inner garment's edges in all.

The count is ``geometry.collision.crossing_edges`` (open3d's ray casting; tests/test_layering.py
counts a sheet crossed by a plane by hand). Well-layered garments read 0; two surfaces that cross
along a curve read about its length over the edge length.

    .venv/bin/python benchmarks/bench_layering.py OUT_DIR [OUT_DIR ...]

OUT_DIR: a ``garverse reconstruct --out`` directory (its ``<photo>/person_NN/`` folders are found),
or any folder holding reconstruction folders (``report.json`` and ``manifest.json``; e.g.
``bench_ccp.py --out``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from garverse.geometry.collision import crossing_edges


def person_dirs(roots: list[str]) -> list[Path]:
    out = []
    for r in roots:
        out += sorted(p.parent for p in Path(r).rglob("report.json") if (p.parent / "manifest.json").exists())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outputs", nargs="+", help="garverse reconstruct --out directories")
    args = ap.parse_args()
    import trimesh

    from garverse.vision.parsed_masks import LAYER_ORDER

    dirs = person_dirs(args.outputs)
    if not dirs:
        print(f"bench_layering: no reconstruction (report.json + manifest.json) under {args.outputs}",
              file=sys.stderr)
        return 2
    rows = []
    for d in dirs:
        cats = [c for c in LAYER_ORDER if (d / f"{c}.ply").exists()]
        for i, inner in enumerate(cats):
            for outer in cats[i + 1:]:
                row = {"person": str(d), "inner": inner, "outer": outer}
                for level, suffix in (("coarse", "_coarse"), ("final", "")):
                    fi, fo = d / f"{inner}{suffix}.ply", d / f"{outer}{suffix}.ply"
                    if not (fi.exists() and fo.exists()):
                        continue
                    mi, mo = trimesh.load(fi, process=False), trimesh.load(fo, process=False)
                    n, total = crossing_edges(mi.vertices, mi.faces, mo.vertices, mo.faces)
                    row[level] = {"crossing_edges": n, "share": round(n / max(total, 1), 4), "edges": total}
                rows.append(row)
                print(json.dumps(row), flush=True)
    for level in ("coarse", "final"):
        pairs: dict[str, list[float]] = {}
        for r in rows:
            if level in r:
                pairs.setdefault(f"{r['inner']} -> {r['outer']}", []).append(r[level]["share"])
        for k, v in pairs.items():
            print(f"{level} {k}: {len(v)} outfits, crossing share median {np.median(v):.4f}, max {max(v):.4f}, "
                  f"with any crossing {sum(x > 0 for x in v)}")
    print("| person | inner -> outer | coarse: crossing edges (share) | final: crossing edges (share) |")
    print("|---|---|---|---|")
    for r in rows:
        cells = [f"{r[k]['crossing_edges']} ({r[k]['share']:.3f})" if k in r else "-" for k in ("coarse", "final")]
        print(f"| {Path(r['person']).parent.name}/{Path(r['person']).name} | {r['inner']} -> {r['outer']} | "
              f"{cells[0]} | {cells[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
