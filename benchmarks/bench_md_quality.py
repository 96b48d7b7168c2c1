"""Quality of the fine garments M_D of a synthesis, under several deformation transfers.

For the first ``--per-category`` fine items of each category, M_D is composed again in this process
from the item's recorded sources (styles and weights, detail pair, deformation pair; Eqs. 1-3,
7-10, as ``synth.items.make_fine_item`` does) with each transfer of ``--variants``, and compared with
M_P, the same M_C posed on the same body without offsets or detail
(``train.fine_data.posed_coarse_garment``):

- ``area``: M_D's surface area over M_P's (a sail behind a dress reads 2-4);
- ``stretch p99`` / ``p99.9`` / ``max``: quantiles over the edges of M_D's edge length over M_P's
  (the detail's folds stretch some edges whatever the transfer; spikes read 7-30);
- ``over 1.5``: the share of edges stretched over 1.5 x.

Per category, the medians over the items are printed, and ``stored`` checks that the variant equal
to the synthesis's own config gives back its stored M_D (max vertex distance, mm).

    .venv/bin/python benchmarks/bench_md_quality.py runs/train --per-category 40 \
        --variants index,nearest:0,nearest:5
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _edge_lengths(vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)


def _parse_variant(text: str) -> tuple[str, int]:
    name, _, steps = text.partition(":")
    if name not in ("index", "nearest"):
        raise argparse.ArgumentTypeError(f"a variant is index or nearest[:STEPS], got {text!r}")
    return name, int(steps or 0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("synth", help="a garverse synth root")
    ap.add_argument("--per-category", type=int, default=40)
    ap.add_argument("--categories", default=None, help="comma-separated (default: the synthesis's)")
    ap.add_argument("--variants", default="index,nearest:0,nearest:5",
                    help="comma-separated transfers: index, or nearest:STEPS (smoothing steps)")
    args = ap.parse_args(argv)

    from garverse.garment import compose
    from garverse.garment.posing import pose_garment, resolve_collisions, shape_to_body
    from garverse.geometry.normals import face_areas
    from garverse.geometry.topology import unique_edges
    from garverse.io.layout import DETAIL_FILES, item_dir
    from garverse.io.mesh_io import read_mesh
    from garverse.io.synth_items import read_synth_index
    from garverse.synth.config import SynthConfig
    from garverse.synth.items import _deformation_context, load_style
    from garverse.train.fine_data import posed_coarse_garment

    variants = [_parse_variant(v) for v in args.variants.split(",")]
    index = read_synth_index(args.synth)
    config = SynthConfig.from_dict(dict(index.config))
    own = (config.deformation_transfer,
           config.transfer_smoothing_iterations if config.deformation_transfer == "nearest" else 0)
    root = str(index.root.resolve())
    cats = args.categories.split(",") if args.categories else list(config.categories)
    smooth = config.skin_smoothing_iterations
    print(f"# {args.synth}: transfer {own[0]}" + (f", {own[1]} smoothing steps" if own[0] == "nearest" else ""))
    print("| category | variant | n | area M_D / M_P | stretch p99 | p99.9 | max | edges over 1.5 x | stored, max mm |")
    print("|---|---|---|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    for cat in cats:
        rows = {v: [] for v in variants}
        stored_err = []
        for i in range(min(args.per_category, index.counts["fine"][cat])):
            item = index.read_item("fine", cat, i)
            faces = item.garment_posed.faces
            edges = unique_edges(faces)
            m_p = posed_coarse_garment(item, smooth).vertices
            len_p = np.maximum(_edge_lengths(m_p, edges), 1e-9)
            area_p = face_areas(m_p, faces).sum()
            src = item.sources
            styles = np.stack([load_style(index.root, cat, s) for s in src.style])
            m_c = compose.interpolate_styles(styles, np.asarray(src.style_weights))
            ddir = item_dir(index.root, "detail", cat, src.detail)
            m_l = compose.add_local_detail(m_c, read_mesh(ddir / DETAIL_FILES.coarse).vertices,
                                           read_mesh(ddir / DETAIL_FILES.fine).vertices)
            dc = _deformation_context(root, cat, src.deformation, smooth, config.with_other_garments)
            for name, steps in variants:
                offsets, skinning = dc.offsets, None
                if name == "nearest":
                    shaped, skinning = shape_to_body(m_l, faces, dc.ctx, smooth)
                    offsets = compose.transfer_offsets(shaped, dc.d_rest, faces, dc.offsets)
                    offsets = compose.smooth_offsets(offsets, faces, steps)
                m_d = pose_garment(m_l, faces, dc.ctx, dc.bone_transforms, offsets, smooth, skinning)
                m_d = resolve_collisions(m_d, dc.body_posed, dc.ctx.faces)
                if (name, steps) == own:
                    stored_err.append(np.linalg.norm(m_d - item.garment_posed.vertices, axis=1).max() * 1000)
                s = _edge_lengths(m_d, edges) / len_p
                rows[(name, steps)].append((face_areas(m_d, faces).sum() / area_p, *np.quantile(s, [0.99, 0.999]), s.max(),
                                            100 * float((s > 1.5).mean())))
        for v, vals in rows.items():
            med = np.median(np.asarray(vals), axis=0)
            name = v[0] + (f":{v[1]}" if v[0] == "nearest" else "")
            stored = f"{max(stored_err):.2f}" if v == own and stored_err else ""
            print(f"| {cat} | {name} | {len(vals)} | {med[0]:.3f} | {med[1]:.2f} | {med[2]:.2f} | {med[3]:.1f} | "
                  f"{med[4]:.1f} % | {stored} |", flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
