"""The panel layout of each category (data, not code paths): lattice sizes and which outline
edges are open; the lattice sizes and boundary names are the category specs'
(``garverse.core.categories``). Three shapes cover the five categories:

- ``tube``  (skirt): a rectangle sewn at both sides -> waist, hem.
- ``trousers`` (pant): a waist band over two legs with a crotch gap -> waist, left/right leg.
- ``tee`` (top, coat, dress): a torso under a yoke that continues into two sleeves -> neck, hem,
  left/right cuff (a dress calls its sleeve ends arm openings; at sleeve length 0 they sit at the
  armhole).
"""

from __future__ import annotations

import numpy as np

from garverse.core.categories import Category, category_spec
from garverse.garment.layout import Edge, PanelLayout

def _horizontal(edge: Edge) -> bool:
    return edge[0][0] == edge[1][0]


def make_layout(category: Category) -> PanelLayout:
    spec = category_spec(category)
    dims, order = spec.layout, spec.boundaries
    if dims.kind == "tube":
        rows, cols = dims.rows, dims.cols
        mask = np.ones((rows, cols), dtype=bool)

        def is_open(e: Edge) -> bool:
            return _horizontal(e)  # top row = waist, bottom row = hem; the sides are seams

        def name_loop(rc: np.ndarray) -> str:
            return "waist" if rc[:, 0].mean() > rows / 2 else "hem"

        return PanelLayout(rows, cols, mask, is_open, name_loop, order, is_held=lambda r, c: r == rows)

    if dims.kind == "trousers":
        leg, band, lc, gap = dims.leg_rows, dims.band_rows, dims.leg_cols, dims.gap_cols
        rows, cols = leg + band, 2 * lc + gap
        mask = np.ones((rows, cols), dtype=bool)
        mask[:leg, lc:lc + gap] = False  # the crotch gap between the legs

        def is_open(e: Edge) -> bool:
            (r0, _), _ = e
            return _horizontal(e) and (r0 == rows or r0 == 0)  # waist and leg openings

        def name_loop(rc: np.ndarray) -> str:
            if rc[:, 0].mean() > rows / 2:
                return "waist"
            return "left_leg" if rc[:, 1].mean() > cols / 2 else "right_leg"  # +c is +X = left

        return PanelLayout(rows, cols, mask, is_open, name_loop, order, is_held=lambda r, c: r == rows)

    tr, yr, tc, sc, nc = dims.torso_rows, dims.yoke_rows, dims.torso_cols, dims.sleeve_cols, dims.neck_cols
    body_rows, cr = tr + yr, dims.collar_rows
    rows, cols = body_rows + cr, tc + 2 * sc
    mask = np.zeros((rows, cols), dtype=bool)
    mask[:tr, sc:sc + tc] = True
    mask[tr:body_rows, :] = True
    neck0, neck1 = sc + (tc - nc) // 2, sc + (tc + nc) // 2
    mask[body_rows:, neck0:neck1] = True  # the collar band (no rows when collar_rows is 0)

    def is_open(e: Edge) -> bool:
        (r0, c0), (r1, c1) = e
        if _horizontal(e):
            return r0 == 0 or (r0 == rows and neck0 <= c0 and c1 <= neck1)
        if r0 >= body_rows:
            return False  # the collar's ends are sewn: a band around the neck
        return c0 == 0 or c0 == cols  # cuffs

    # The sleeve ends' names (cuffs, or a dress's arm openings) are the spec's left_/right_ loops.
    sleeve_end = {n.split("_", 1)[0]: n for n in order if n.startswith(("left_", "right_"))}

    def name_loop(rc: np.ndarray) -> str:
        r_mean, c_mean = rc[:, 0].mean(), rc[:, 1].mean()
        if np.all(rc[:, 1] == 0) or np.all(rc[:, 1] == cols):
            return sleeve_end["left" if c_mean > cols / 2 else "right"]
        if rc[:, 0].min() == 0 and rc[:, 0].max() == rows:
            return "opening"  # hem, front edges and neckline in one loop (a front opening)
        return "neck" if r_mean > rows / 2 else "hem"

    def is_held(r: int, c: int) -> bool:
        return r == body_rows and neck0 <= c <= neck1

    cut = (sc + tc // 2, rows) if dims.front_opening else None
    return PanelLayout(rows, cols, mask, is_open, name_loop, order, is_held=is_held, front_cut=cut)
