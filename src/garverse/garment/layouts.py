"""The panel layout of each category (data, not code paths): lattice sizes and which outline
edges are open. Three shapes cover the five categories:

- ``tube``  (skirt): a rectangle sewn at both sides -> waist, hem.
- ``trousers`` (pant): a waist band over two legs with a crotch gap -> waist, left/right leg.
- ``tee`` (top, coat, dress): a torso under a yoke that continues into two sleeves -> neck, hem,
  left/right cuff (a dress calls its sleeve ends arm openings; at sleeve length 0 they sit at the
  armhole).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from garverse.core.categories import Category
from garverse.garment.layout import Edge, PanelLayout

LayoutKind = Literal["tube", "trousers", "tee"]


@dataclass(frozen=True)
class LayoutDims:
    """Lattice sizes (cells). Unused fields are 0 for a kind.

    tube:     rows, cols (= cells across one panel).
    trousers: leg_rows (hem->crotch), band_rows (crotch->waist), leg_cols (per leg), gap_cols.
    tee:      torso_rows (hem->armpit), yoke_rows (armpit->shoulder, = sleeve width rows),
              torso_cols, sleeve_cols (per sleeve, armhole->cuff), neck_cols (neck opening width).
    """

    kind: LayoutKind
    rows: int = 0
    cols: int = 0
    leg_rows: int = 0
    band_rows: int = 0
    leg_cols: int = 0
    gap_cols: int = 0
    torso_rows: int = 0
    yoke_rows: int = 0
    torso_cols: int = 0
    sleeve_cols: int = 0
    neck_cols: int = 0


#: One fixed lattice per category. Sizes put every template in the 4k-12k vertex range with edge
#: lengths of ~1-2.5 cm on the mean body.
CATEGORY_DIMS: dict[str, LayoutDims] = {
    "skirt": LayoutDims("tube", rows=60, cols=48),
    "pant": LayoutDims("trousers", leg_rows=72, band_rows=18, leg_cols=22, gap_cols=4),
    "top": LayoutDims("tee", torso_rows=40, yoke_rows=16, torso_cols=44, sleeve_cols=30, neck_cols=16),
    "coat": LayoutDims("tee", torso_rows=64, yoke_rows=16, torso_cols=48, sleeve_cols=32, neck_cols=16),
    "dress": LayoutDims("tee", torso_rows=76, yoke_rows=16, torso_cols=48, sleeve_cols=16, neck_cols=18),
}

BOUNDARY_ORDER: dict[str, tuple[str, ...]] = {
    "skirt": ("waist", "hem"),
    "pant": ("waist", "left_leg", "right_leg"),
    "top": ("neck", "hem", "left_cuff", "right_cuff"),
    "coat": ("neck", "hem", "left_cuff", "right_cuff"),
    "dress": ("neck", "hem", "left_arm", "right_arm"),
}


def _horizontal(edge: Edge) -> bool:
    return edge[0][0] == edge[1][0]


def make_layout(category: Category) -> PanelLayout:
    dims = CATEGORY_DIMS[category]
    order = BOUNDARY_ORDER[category]
    if dims.kind == "tube":
        rows, cols = dims.rows, dims.cols
        mask = np.ones((rows, cols), dtype=bool)

        def is_open(e: Edge) -> bool:
            return _horizontal(e)  # top row = waist, bottom row = hem; the sides are seams

        def name_loop(rc: np.ndarray) -> str:
            return "waist" if rc[:, 0].mean() > rows / 2 else "hem"

        return PanelLayout(rows, cols, mask, is_open, name_loop, order)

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

        return PanelLayout(rows, cols, mask, is_open, name_loop, order)

    tr, yr, tc, sc, nc = dims.torso_rows, dims.yoke_rows, dims.torso_cols, dims.sleeve_cols, dims.neck_cols
    rows, cols = tr + yr, tc + 2 * sc
    mask = np.zeros((rows, cols), dtype=bool)
    mask[:tr, sc:sc + tc] = True
    mask[tr:, :] = True
    neck0, neck1 = sc + (tc - nc) // 2, sc + (tc + nc) // 2

    def is_open(e: Edge) -> bool:
        (r0, c0), (r1, c1) = e
        if _horizontal(e):
            return r0 == 0 or (r0 == rows and neck0 <= c0 and c1 <= neck1)
        return c0 == 0 or c0 == cols  # cuffs

    def name_loop(rc: np.ndarray) -> str:
        r_mean, c_mean = rc[:, 0].mean(), rc[:, 1].mean()
        if np.all(rc[:, 1] == 0) or np.all(rc[:, 1] == cols):
            side = "left" if c_mean > cols / 2 else "right"
            return f"{side}_{'arm' if category == 'dress' else 'cuff'}"
        return "neck" if r_mean > rows / 2 else "hem"

    return PanelLayout(rows, cols, mask, is_open, name_loop, order)
