"""Fixed garment topologies from sewing-pattern-like panel layouts.

A garment is two panels (front, back) cut from the same lattice of quads and sewn together along
part of their outline, like a real garment's front and back pieces. The *cell mask* says which
lattice cells are cloth; outline edges are either sewn (front and back share the vertices) or open
(a garment boundary: hem, cuff, neck, waist, leg opening). One layout per category gives one fixed
topology per category; the style space only moves vertices.

We build this by hand because no installed library generates garment topologies with named,
ordered boundaries; the construction is a few index computations on a regular lattice.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from garverse.geometry.topology import boundary_loops, is_edge_manifold

FRONT, BACK = 0, 1

#: An outline edge of the lattice: ((r0, c0), (r1, c1)) with r0 <= r1, c0 <= c1, unit length.
Edge = tuple[tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class PanelLayout:
    """A two-panel garment layout on an (R x C)-cell lattice.

    Lattice vertex (r, c): r counts rows upward (+Z), c counts columns toward +X (the subject's left).

    Attributes:
        num_rows, num_cols: R, C cells.
        cell_mask: (R, C) bool, cells that are cloth (same for front and back).
        is_open: predicate on an outline edge; True = garment boundary, False = sewn seam.
        name_loop: maps the lattice (r, c) coordinates of a boundary loop's vertices (K, 2) to its
            boundary name.
        boundary_order: canonical boundary order of the category.
        is_held: predicate on a lattice vertex (r, c) (both panels): True where the garment rests on
            the body and a simulation holds it (a waistband, the neckline seam on the shoulders).
        front_cut: ``(c, r_top)``: the front panel is cut open along lattice column ``c`` from the
            bottom row up to row ``r_top`` (an open-front coat): the vertices on the cut are split
            into a left (+X, the cells with column >= c) and a right copy. None: no cut.
    """

    num_rows: int
    num_cols: int
    cell_mask: np.ndarray
    is_open: Callable[[Edge], bool]
    name_loop: Callable[[np.ndarray], str]
    boundary_order: tuple[str, ...]
    is_held: Callable[[int, int], bool] = lambda r, c: False
    front_cut: tuple[int, int] | None = None


@dataclass(frozen=True)
class PanelTopology:
    """The mesh a :class:`PanelLayout` defines.

    Attributes:
        faces: (F, 3) int64, counter-clockwise seen from outside.
        vertex_grid: (2, R+1, C+1) int64 vertex index of lattice vertex (side, r, c), -1 if absent.
            Sewn vertices appear with the same index in both sides.
        vertex_lattice: (V, 3) int64 (side, r, c) of each vertex (side of its first appearance).
        is_seam: (V,) bool, vertex shared by both panels.
        boundaries: name -> ordered vertex loop, in ``boundary_order``.
        cut_side: (V,) int8: +1 / -1 for the left / right copy of a vertex on the front cut, else 0
            (``vertex_grid`` holds the left copies; the right copies share their lattice position).
        held: (K,) int64 vertices the layout's ``is_held`` selects, ascending.
    """

    faces: np.ndarray
    vertex_grid: np.ndarray
    vertex_lattice: np.ndarray
    is_seam: np.ndarray
    boundaries: dict[str, np.ndarray] = field(default_factory=dict)
    cut_side: np.ndarray | None = None
    held: np.ndarray | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.vertex_lattice.shape[0])


def _outline_edges(mask: np.ndarray) -> list[Edge]:
    """Unit lattice edges with exactly one adjacent cloth cell."""
    r_cells, c_cells = mask.shape
    padded = np.zeros((r_cells + 2, c_cells + 2), dtype=bool)
    padded[1:-1, 1:-1] = mask
    edges: list[Edge] = []
    # Horizontal edge (r, c)-(r, c+1) lies between cells (r-1, c) and (r, c).
    for r in range(r_cells + 1):
        for c in range(c_cells):
            below, above = padded[r, c + 1], padded[r + 1, c + 1]
            if below != above:
                edges.append(((r, c), (r, c + 1)))
    # Vertical edge (r, c)-(r+1, c) lies between cells (r, c-1) and (r, c).
    for r in range(r_cells):
        for c in range(c_cells + 1):
            left, right = padded[r + 1, c], padded[r + 1, c + 1]
            if left != right:
                edges.append(((r, c), (r + 1, c)))
    return edges


def build_topology(layout: PanelLayout) -> PanelTopology:
    """Index the vertices, triangulate the quads, sew the seams and name the boundary loops."""
    mask = np.asarray(layout.cell_mask, dtype=bool)
    r_cells, c_cells = mask.shape
    if (r_cells, c_cells) != (layout.num_rows, layout.num_cols):
        raise ValueError("cell_mask shape does not match the layout size")

    present = np.zeros((r_cells + 1, c_cells + 1), dtype=bool)
    for dr in (0, 1):
        for dc in (0, 1):
            present[dr:dr + r_cells, dc:dc + c_cells] |= mask

    sewn = np.zeros_like(present)
    for edge in _outline_edges(mask):
        if not layout.is_open(edge):
            for r, c in edge:
                sewn[r, c] = True

    grid = -np.ones((2, r_cells + 1, c_cells + 1), dtype=np.int64)
    lattice: list[tuple[int, int, int]] = []
    for side in (FRONT, BACK):
        for r in range(r_cells + 1):
            for c in range(c_cells + 1):
                if not present[r, c]:
                    continue
                if side == BACK and sewn[r, c]:
                    grid[BACK, r, c] = grid[FRONT, r, c]
                    continue
                grid[side, r, c] = len(lattice)
                lattice.append((side, r, c))
    # The front cut: the front vertices of column c_cut up to r_top get a right copy, used by the
    # front cells left of the cut (column < c_cut, toward -X); the original is the left copy.
    grid_right = grid[FRONT].copy()
    num_plain = len(lattice)
    if layout.front_cut is not None:
        c_cut, r_top = layout.front_cut
        for r in range(r_top + 1):
            if grid[FRONT, r, c_cut] < 0 or sewn[r, c_cut]:
                raise ValueError(f"front cut at ({r}, {c_cut}) is not an unsewn front vertex")
            grid_right[r, c_cut] = len(lattice)
            lattice.append((FRONT, r, c_cut))
    vertex_lattice = np.asarray(lattice, dtype=np.int64)
    is_seam = np.zeros(len(lattice), dtype=bool)
    is_seam[grid[FRONT][sewn & present]] = True
    cut_side = np.zeros(len(lattice), dtype=np.int8)
    if layout.front_cut is not None:
        cut_side[num_plain:] = -1
        cut_side[grid[FRONT, :layout.front_cut[1] + 1, layout.front_cut[0]]] = 1

    faces = []
    rs, cs = np.nonzero(mask)
    for side in (FRONT, BACK):
        g = grid[side]
        if side == FRONT and layout.front_cut is not None:
            left_of_cut = (cs < layout.front_cut[0])[:, None]
            a, b = g[rs, cs], np.where(left_of_cut[:, 0], grid_right[rs, cs + 1], g[rs, cs + 1])
            d, e = np.where(left_of_cut[:, 0], grid_right[rs + 1, cs + 1], g[rs + 1, cs + 1]), g[rs + 1, cs]
        else:
            a, b = g[rs, cs], g[rs, cs + 1]
            d, e = g[rs + 1, cs + 1], g[rs + 1, cs]
        # Front faces outward (-Y) with (a, b, d) order since +c is +X and +r is +Z; back reversed.
        # Split each quad along the diagonal that keeps the triangulation symmetric about the
        # garment's mid column, so left/right halves mirror each other.
        flip = (cs >= c_cells / 2)
        t1 = np.where(flip[:, None], np.stack([a, b, e], 1), np.stack([a, b, d], 1))
        t2 = np.where(flip[:, None], np.stack([b, d, e], 1), np.stack([a, d, e], 1))
        tris = np.concatenate([t1, t2], axis=0)
        if side == BACK:
            tris = tris[:, ::-1]
        faces.append(tris)
    faces_arr = np.ascontiguousarray(np.concatenate(faces, axis=0), dtype=np.int64)
    if not is_edge_manifold(faces_arr):
        raise RuntimeError("panel layout produced a non-manifold mesh")

    named: dict[str, np.ndarray] = {}
    for loop in boundary_loops(faces_arr):
        name = layout.name_loop(vertex_lattice[loop][:, 1:])
        if name in named:
            raise RuntimeError(f"two boundary loops named {name!r}")
        named[name] = _canonical_start(loop, vertex_lattice, cut_side)
    if set(named) != set(layout.boundary_order):
        raise RuntimeError(f"layout boundaries {sorted(named)} != expected {sorted(layout.boundary_order)}")
    ordered = {name: named[name] for name in layout.boundary_order}
    held = np.array([i for i, (_, r, c) in enumerate(vertex_lattice) if layout.is_held(int(r), int(c))], dtype=np.int64)
    return PanelTopology(faces_arr, grid, vertex_lattice, is_seam, ordered, cut_side, held)


def _canonical_start(loop: np.ndarray, vertex_lattice: np.ndarray, cut_side: np.ndarray) -> np.ndarray:
    """Rotate a loop to start at its front-panel vertex closest to the loop's middle column.

    Gives every boundary a reproducible first vertex ("front centre" for hems, waists and necks).
    A loop that runs along a front cut (an open coat's hem, front edges and neckline) starts at the
    bottom of the left front edge: the lowest left copy on the cut.
    """
    lat = vertex_lattice[loop]
    front = lat[:, 0] == FRONT
    cols = lat[:, 2].astype(np.float64)
    rows = lat[:, 1].astype(np.float64)
    if (cut_side[loop] > 0).any():
        score = rows + np.where(cut_side[loop] > 0, 0.0, 1e6)
        return np.roll(loop, -int(np.argmin(score)))
    mid_c = 0.5 * (cols.min() + cols.max())
    mid_r = 0.5 * (rows.min() + rows.max())
    score = np.abs(cols - mid_c) + np.abs(rows - mid_r) + np.where(front, 0.0, 1e6)
    start = int(np.argmin(score))
    return np.roll(loop, -start)
