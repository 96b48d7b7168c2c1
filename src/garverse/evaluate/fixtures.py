"""Analytic shapes and a garment-like fixture, for metric checks, the registration protocol and
tests, used until (and beside) the real category templates of ``garverse.garment.templates``."""

from __future__ import annotations

import numpy as np

from garverse.core.garment import BoundaryLoop, GarmentTemplate
from garverse.core.mesh import TriMesh
from garverse.geometry.topology import boundary_loops, k_ring


def plane_patch(size_m: float = 1.0, num_cells: int = 10, z_m: float = 0.0) -> TriMesh:
    """Square [0, size]^2 at height z, normals +Z, (num_cells+1)^2 vertices."""
    t = np.linspace(0.0, size_m, num_cells + 1)
    x, y = np.meshgrid(t, t, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z_m)], axis=1)
    idx = np.arange(v.shape[0]).reshape(num_cells + 1, num_cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return TriMesh(v, f)


def box_mesh(extents_m=(1.0, 1.0, 1.0), center_m=(0.0, 0.0, 0.0)) -> TriMesh:
    import trimesh

    m = trimesh.creation.box(extents=extents_m)
    return TriMesh(np.asarray(m.vertices) + np.asarray(center_m), np.asarray(m.faces))


def sphere_mesh(radius_m: float = 1.0, subdivisions: int = 5) -> TriMesh:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius_m)
    return TriMesh(np.asarray(m.vertices), np.asarray(m.faces))


def mobius_strip(radius_m: float = 0.3, half_width_m: float = 0.05, num_segments: int = 48) -> TriMesh:
    """A Möbius strip: the segment of half-width ``half_width_m`` normal to a circle of ``radius_m``
    (z = 0) turning by pi once around it. Non-orientable, so no winding of its faces is consistent:
    the two faces across the seam traverse their shared edge the same way (a repeated half-edge), and
    no hole capping can give a closed, consistently wound surface. One boundary loop."""
    th = np.linspace(0.0, 2 * np.pi, num_segments, endpoint=False)
    radial = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1)
    d = np.cos(th / 2)[:, None] * radial + np.sin(th / 2)[:, None] * np.array([0.0, 0.0, 1.0])
    v = np.concatenate([radius_m * radial + half_width_m * d, radius_m * radial - half_width_m * d])
    top, bot = np.arange(num_segments), num_segments + np.arange(num_segments)
    # after a full turn the direction d has flipped: segment N-1 joins top to bottom and back
    top_next, bot_next = np.r_[top[1:], bot[0]], np.r_[bot[1:], top[0]]
    f = np.concatenate([np.stack([top, bot, bot_next], 1), np.stack([top, bot_next, top_next], 1)])
    return TriMesh(v, f)


def tube_grid_faces(num_rows: int, num_cols: int) -> np.ndarray:
    """Faces of a (rows x cols) grid closed around the columns, CCW seen from outside when rows go
    down (-Z) and columns go counter-clockwise seen from above."""
    idx = np.arange(num_rows * num_cols).reshape(num_rows, num_cols)
    a = idx[:-1]
    b = np.roll(idx, -1, axis=1)[:-1]
    c = np.roll(idx, -1, axis=1)[1:]
    d = idx[1:]
    # row r+1 is lower; (a, d, c) and (a, c, b) are CCW seen from outside
    return np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])


def skirt_vertices(num_rows: int, num_cols: int, *, waist_radius_m: float = 0.16, hem_radius_m: float = 0.26,
                   length_m: float = 0.55, waist_z_m: float = 0.0, fold_amplitude_m: float = 0.0,
                   num_folds: int = 8, fold_phase: float = 0.0, tilt_m: float = 0.0,
                   hem_wave_m: float = 0.0) -> np.ndarray:
    """(rows*cols, 3) vertices of a flared skirt-like tube: waist ring at the top, hem at the bottom.

    ``fold_amplitude_m`` adds radial folds growing towards the hem (cloth-like), ``tilt_m`` shifts
    the hem sideways (+X), ``hem_wave_m`` makes the hem height vary around the loop.
    """
    s = np.linspace(0.0, 1.0, num_rows)[:, None]           # 0 at waist, 1 at hem
    th = np.linspace(0.0, 2 * np.pi, num_cols, endpoint=False)[None, :]
    r = waist_radius_m + (hem_radius_m - waist_radius_m) * s + fold_amplitude_m * s ** 1.5 * np.sin(
        num_folds * th + fold_phase)
    z = waist_z_m - length_m * s + hem_wave_m * s ** 2 * np.cos(2 * th + 0.3)
    x = r * np.cos(th) + tilt_m * s ** 2
    y = r * np.sin(th)
    return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=-1).reshape(-1, 3)


def skirt_template(num_rows: int = 40, num_cols: int = 96, strip_rings: int = 3, **shape) -> GarmentTemplate:
    """A skirt-category :class:`GarmentTemplate` on a tube grid with boundaries ``waist`` and ``hem``
    (loops in face-induced order, strips = ``strip_rings`` edge rings)."""
    v = skirt_vertices(num_rows, num_cols, **shape)
    f = tube_grid_faces(num_rows, num_cols)
    loops = boundary_loops(f)
    boundaries = []
    for loop in loops:
        name = "waist" if loop[0] < num_cols else "hem"
        strip = k_ring(f, len(v), loop, strip_rings)
        boundaries.append(BoundaryLoop(name, loop, strip))
    boundaries.sort(key=lambda b: b.name != "waist")
    grid = {"body": np.arange(num_rows * num_cols).reshape(num_rows, num_cols)}
    return GarmentTemplate("skirt", TriMesh(v, f), tuple(boundaries), {}, grid)
