"""The implicit fine garment M_I as a mesh (paper §4.3): marching cubes over the occupancy of
``models.implicit.ImplicitSurface``, the network queried **only in a narrow band** around the posed
coarse garment M_P (issue 9).

Grid: voxel centres ``origin + voxel_m (i, j, k)`` over the axis-aligned box of the hole-capped
M_P grown by ``padding_m`` (default: ``band_m`` plus two voxels; :data:`DENSE_PADDING_M` for a
dense grid). Each voxel's occupancy is

- the network's s(p), if p lies within ``band_m`` of capped M_P (|d(p)| <= band_m, d the signed
  distance of ``models.implicit.coarse_prior``);
- else capped M_P's own: 1 inside (d < 0), 0 outside.

The band is found hierarchically, so that only a small part of the grid's distances is computed
either: blocks of ``block_voxels``³ voxels get d at their centre; a block with |d| > band_m + r
(r the distance from its centre to its farthest voxel centre) has all its voxels farther than
band_m from M_P and on one side of it (the segment to any of them is shorter than |d|, so it does
not cross the surface), so the block takes that side; the other blocks split into eight (while
their side is even) and the test repeats on the halves, a coarse-to-fine octree; only the cells
left at the end get per-voxel distances. The result equals the per-voxel rule above exactly
(tested against it, :func:`band_occupancy_reference`).

The mesh is marching cubes (``skimage.measure.marching_cubes``, Lewiner) of that field at
``level`` (0.5) on the grid padded by one empty voxel (so it is closed), faces counter-clockwise
seen from outside (docs/conventions.md). ``band_m = math.inf`` evaluates the network on every voxel
(the dense grid the band is compared against). The network queries of the band grow with the
garment's area over the voxel's square, the dense grid's with the box's volume over the voxel's
cube (docs/implicit.md gives measured counts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.geometry.collision import inside_mask
from garverse.geometry.closing import cap_holes
from garverse.models.implicit import (CoarsePrior, ImplicitSurface, ImplicitView, capped_signed_distance,
                                      query_occupancy, unsigned_distance)

#: Padding (m) of a dense grid (``band_m`` infinite) beyond the coarse garment's box.
DENSE_PADDING_M = 0.05
#: The voxels of a 256³ grid: the dense evaluation a PIFu-style extraction runs.
DENSE_256_QUERIES = 256 ** 3

#: ``occupancy_fn(points_world (N, 3) metres, prior) -> (N,) occupancy in [0, 1]``.
OccupancyFn = Callable[[np.ndarray, CoarsePrior], np.ndarray]


@dataclass(frozen=True, eq=False)
class FineSurface:
    """What :func:`extract_surface` returns.

    Attributes:
        mesh: M_I, the level set's closed triangle mesh, world frame, metres, faces CCW seen from
            outside (empty when the field does not cross ``level``).
        num_queries: points the network evaluated.
        num_voxels: voxels of the grid (the queries of a dense evaluation of the same grid).
        grid_shape: (nx, ny, nz) voxels.
        origin_m: (3,) world position of voxel (0, 0, 0)'s centre.
        voxel_m: voxel side, metres.
        band_m: half-width of the band (inf: dense).
    """

    mesh: TriMesh
    num_queries: int
    num_voxels: int
    grid_shape: tuple[int, int, int]
    origin_m: np.ndarray
    voxel_m: float
    band_m: float


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """(nx, ny, nz) float64 ``occupancy`` with voxel (i, j, k) at ``origin_m + voxel_m (i, j, k)``,
    and the number of voxels whose value ``occupancy_fn`` gave."""

    occupancy: np.ndarray
    origin_m: np.ndarray
    voxel_m: float
    num_queries: int


def _grid(closed: TriMesh, voxel_m: float, padding_m: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    lo = closed.vertices.min(0) - padding_m
    hi = closed.vertices.max(0) + padding_m
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel_m).astype(int) + 1)
    return lo, shape


def _check(band_m: float, voxel_m: float, block_voxels: int) -> None:
    if not voxel_m > 0 or not band_m >= 0 or block_voxels < 1:
        raise ValueError(f"need voxel_m > 0, band_m >= 0, block_voxels >= 1 (got {voxel_m}, {band_m}, {block_voxels})")


def _default_padding(band_m: float, voxel_m: float) -> float:
    return (DENSE_PADDING_M if math.isinf(band_m) else band_m) + 2.0 * voxel_m


def _cell_bounds(first: np.ndarray, size: int, n: np.ndarray, origin: np.ndarray,
                 voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(centre (K, 3) world, radius (K,)) of cells of ``size``³ voxels from voxel index ``first``,
    over their voxels inside the grid (a cell at the far edge may be partial)."""
    last = np.minimum(first + size, n) - 1
    return origin + 0.5 * (first + last) * voxel_m, 0.5 * np.linalg.norm(last - first, axis=1) * voxel_m


def _cull(first: np.ndarray, size: int, n: np.ndarray, origin: np.ndarray, voxel_m: float, closed: TriMesh,
          band_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(signed distance at each cell's centre, far (K,) bool): a far cell (|d| > band_m + r) has
    all its voxels outside the band and on its centre's side of M_P (module docstring)."""
    centre, radius = _cell_bounds(first, size, n, origin, voxel_m)
    sdf, _ = grid_signed_distance(centre, first // size, closed)
    return sdf, np.abs(sdf) > band_m + radius


def _cell_voxels(first: np.ndarray, size: int, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((K * size³, 3) voxel indices of the cells, cell-major; (K * size³,) bool: inside the grid)."""
    idx = (first[:, None, :] + np.indices((size,) * 3).reshape(3, -1).T[None]).reshape(-1, 3)
    return idx, (idx < n).all(1)


#: Two lattice neighbours are on one side of the surface when their distances to it sum to more
#: than the segment between them plus this (metres): the distances' round-off, with room to spare.
SAME_SIDE_SLACK_M = 1e-6


def grid_signed_distance(points: np.ndarray, lattice: np.ndarray, closed: TriMesh) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~garverse.models.implicit.capped_signed_distance` of (K, 3) ``points`` (world) to a
    closed mesh, the points being the nodes of a lattice (``lattice``: their (K, 3) int indices:
    voxel centres, or cell centres), with the winding number asked once per region instead of once
    per point.

    Two lattice neighbours whose distances to the surface sum to more than the length of the
    segment between them lie on one side of it (were the segment to cross the surface at x, their
    distances would be at most their distances to x, which sum to its length), and the winding
    number of a closed mesh is constant off its surface (it jumps only across it). So the points
    split into the connected components of such pairs, and each component takes the sign of the
    winding number at its point farthest from the surface. On the fine level's bands only the
    voxels within about a fifth of a voxel of the surface stay alone: the winding numbers, the most
    expensive half of the prior (4 s of every 6.5 s for 200k points by a capped coarse coat), drop
    by an order of magnitude. No library does this (libigl and open3d answer point by point),
    hence this. Tested equal to the per-point signs (also through ``band_occupancy_reference``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ijk = np.asarray(lattice, dtype=np.int64).reshape(-1, 3)
    dist, closest = unsigned_distance(p, closed)
    n = len(p)
    if n == 0:
        return dist, closest
    lo = ijk.min(0)
    span = ijk.max(0) - lo + 2
    key = np.ravel_multi_index((ijk - lo).T, span)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    rows, cols = [], []
    for axis in range(3):
        nb = ijk - lo
        nb[:, axis] += 1
        nkey = np.ravel_multi_index(nb.T, span)
        pos = np.minimum(np.searchsorted(sorted_key, nkey), n - 1)
        hit = np.flatnonzero(sorted_key[pos] == nkey)
        j = order[pos[hit]]
        length = np.linalg.norm(p[hit] - p[j], axis=1)
        safe = dist[hit] + dist[j] > length + SAME_SIDE_SLACK_M
        rows.append(hit[safe])
        cols.append(j[safe])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n)).tocsr()
    _, label = connected_components(graph, directed=False)
    by_label = np.lexsort((-dist, label))  # each region's farthest point first
    first = by_label[np.r_[True, label[by_label][1:] != label[by_label][:-1]]]
    inside = inside_mask(p[first], closed.vertices, closed.faces)[label]  # labels 0..K-1, ``first`` in their order
    return np.where(inside, -dist, dist), closest


def band_occupancy(occupancy_fn: OccupancyFn, coarse_mesh: TriMesh, band_m: float, voxel_m: float,
                   padding_m: float | None = None, block_voxels: int = 4, chunk_points: int = 1 << 20
                   ) -> OccupancyGrid:
    """The narrow-band occupancy grid (module docstring) of ``occupancy_fn`` around the posed
    coarse garment ``coarse_mesh`` (world, metres; open, capped here). ``band_m = math.inf``: every
    voxel is queried."""
    _check(band_m, voxel_m, block_voxels)
    closed = cap_holes(coarse_mesh)
    pad = _default_padding(band_m, voxel_m) if padding_m is None else float(padding_m)
    origin, shape = _grid(closed, voxel_m, pad)
    n = np.array(shape)
    occ = np.zeros(shape, dtype=np.float64)
    queries = 0

    def evaluate(idx: np.ndarray) -> None:
        """Per-voxel rule on the (K, 3) voxel indices ``idx``."""
        nonlocal queries
        for start in range(0, len(idx), chunk_points):
            ijk = idx[start:start + chunk_points]
            p = origin + ijk * voxel_m
            sdf, closest = grid_signed_distance(p, ijk, closed)
            value = (sdf < 0).astype(np.float64)
            near = np.abs(sdf) <= band_m
            if near.any():
                value[near] = occupancy_fn(p[near], CoarsePrior(sdf[near], (p - closest)[near]))
                queries += int(near.sum())
            occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = value

    if math.isinf(band_m):
        evaluate(np.indices(shape).reshape(3, -1).T)
        return OccupancyGrid(occ, origin, float(voxel_m), queries)
    b = block_voxels
    nb = -(-n // b)
    blocks = np.indices(tuple(nb)).reshape(3, -1).T
    first = blocks * b
    sdf_block, far = _cull(first, b, n, origin, voxel_m, closed, band_m)
    inside = (sdf_block < 0).reshape(tuple(nb))
    occ[...] = np.repeat(np.repeat(np.repeat(inside, b, 0), b, 1), b, 2)[:n[0], :n[1], :n[2]]
    first, size = first[~far], b
    # coarse to fine: a kept cell of even side splits into eight, and those far from M_P take their
    # own centre's side (each may differ from its parent's), down to cells of 2 (or an odd side):
    # cells of one voxel would be the per-voxel evaluation itself
    while len(first) and size > 2 and size % 2 == 0:
        size //= 2
        first = (first[:, None, :] + size * np.indices((2, 2, 2)).reshape(3, -1).T[None]).reshape(-1, 3)
        first = first[(first < n).all(1)]
        sdf_cell, far = _cull(first, size, n, origin, voxel_m, closed, band_m)
        idx, ok = _cell_voxels(first[far], size, n)
        occ[idx[ok, 0], idx[ok, 1], idx[ok, 2]] = np.repeat(sdf_cell[far] < 0, size ** 3)[ok]
        first = first[~far]
    if len(first):
        idx, ok = _cell_voxels(first, size, n)
        evaluate(idx[ok])
    return OccupancyGrid(occ, origin, float(voxel_m), queries)


def band_occupancy_reference(occupancy_fn: OccupancyFn, coarse_mesh: TriMesh, band_m: float, voxel_m: float,
                             padding_m: float | None = None) -> OccupancyGrid:
    """Slow, obvious oracle of :func:`band_occupancy`: every voxel's signed distance, then the
    per-voxel rule."""
    closed = cap_holes(coarse_mesh)
    pad = _default_padding(band_m, voxel_m) if padding_m is None else float(padding_m)
    origin, shape = _grid(closed, voxel_m, pad)
    p = origin + np.indices(shape).reshape(3, -1).T * voxel_m
    sdf, closest = capped_signed_distance(p, closed)
    near = np.abs(sdf) <= band_m
    value = (sdf < 0).astype(np.float64)
    if near.any():
        value[near] = occupancy_fn(p[near], CoarsePrior(sdf[near], (p - closest)[near]))
    return OccupancyGrid(value.reshape(shape), origin, float(voxel_m), int(near.sum()))


def occupancy_to_mesh(grid: OccupancyGrid, level: float = 0.5) -> TriMesh:
    """Marching cubes of ``grid`` at ``level``, padded by one empty voxel (a closed surface), world
    vertices, faces CCW seen from outside; an empty mesh when nothing crosses ``level``."""
    from skimage.measure import marching_cubes

    vol = np.pad(grid.occupancy, 1, mode="constant", constant_values=0.0)
    if not (vol.max() > level > vol.min()):
        return TriMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    verts, faces, _, _ = marching_cubes(vol, level=level, spacing=(grid.voxel_m,) * 3, allow_degenerate=False)
    # skimage's triangles (gradient_direction="descent") are counter-clockwise seen from the side
    # of *higher* values, the inside of an occupancy: reversed, they are CCW seen from outside.
    return TriMesh(grid.origin_m - grid.voxel_m + verts, faces[:, ::-1].astype(np.int64))


def extract_band_surface(occupancy_fn: OccupancyFn, coarse_mesh: TriMesh, band_m: float, voxel_m: float, *,
                         padding_m: float | None = None, block_voxels: int = 4, level: float = 0.5,
                         chunk_points: int = 1 << 20) -> FineSurface:
    """M_I of any occupancy function (world points + their coarse prior -> occupancy), queried in
    the band ``band_m`` around ``coarse_mesh`` (module docstring)."""
    grid = band_occupancy(occupancy_fn, coarse_mesh, band_m, voxel_m, padding_m, block_voxels, chunk_points)
    return FineSurface(occupancy_to_mesh(grid, level), grid.num_queries, int(grid.occupancy.size),
                       tuple(grid.occupancy.shape), grid.origin_m, grid.voxel_m, float(band_m))


def worn_on_body(occupancy_fn: OccupancyFn, body: TriMesh) -> OccupancyFn:
    """``occupancy_fn`` with the body filled in: a point inside capped M_P (prior d < 0) and inside
    the posed ``body`` (world metres, outward winding; winding number > 0.5) is occupied, whatever
    the network says. A garment worn over the body encloses the body parts its coarse garment
    encloses, so the fine surface may not cut into them; on real photos the network's surface sank
    into the shoulders and lost short sleeves (the registration then pulled the sleeves onto the
    arms as frills). Only the points inside M_P that the network does not already call certainly
    inside (occupancy < 1) are tested against the body."""
    bv, bf = np.asarray(body.vertices, dtype=np.float64), np.asarray(body.faces, dtype=np.int64)

    def fn(points: np.ndarray, prior: CoarsePrior) -> np.ndarray:
        occ = np.array(occupancy_fn(points, prior), dtype=np.float64, copy=True)
        ask = np.flatnonzero((prior.signed_distance_m < 0) & (occ < 1.0))
        if len(ask):
            inside = inside_mask(points[ask], bv, bf)
            occ[ask[inside]] = 1.0
        return occ

    return fn


def extract_surface(model: ImplicitSurface, view: ImplicitView, coarse_mesh: TriMesh, band_m: float = 0.05,
                    voxel_m: float = 0.005, *, padding_m: float | None = None, block_voxels: int = 4,
                    level: float = 0.5, chunk_points: int = 65536, body: TriMesh | None = None) -> FineSurface:
    """M_I of a trained :class:`~garverse.models.implicit.ImplicitSurface` on one image
    (``view``: ``models.implicit.implicit_view``), the network evaluated only within ``band_m``
    (metres) of the posed coarse garment ``coarse_mesh`` M_P (world, metres, open) on a
    ``voxel_m`` grid; ``band_m = math.inf`` for the dense evaluation. With the posed ``body``, the
    body inside M_P is filled in (:func:`worn_on_body`). The image is encoded once; the model is
    put in eval mode."""
    import torch

    model.eval()
    with torch.no_grad():
        device = next(model.parameters()).device
        features = model.encode(view.image[None].to(device))

    def occupancy_fn(points: np.ndarray, prior: CoarsePrior) -> np.ndarray:
        return query_occupancy(model, view, points, prior, chunk_points, features)

    if body is not None:
        occupancy_fn = worn_on_body(occupancy_fn, body)
    # ``chunk_points`` bounds the network's batches; the band's distances go in larger chunks (its
    # default), so that the signs' regions (``grid_signed_distance``) span more of the band
    return extract_band_surface(occupancy_fn, coarse_mesh, band_m, voxel_m, padding_m=padding_m,
                                block_voxels=block_voxels, level=level)
