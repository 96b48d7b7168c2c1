"""Mesh connectivity: edges, boundary loops, adjacency and rings. numpy/scipy only."""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.sparse as sp


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) directed half-edges (a -> b) in face order."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)


def _sorted_edge_keys(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(3F,) int64 keys min * n + max of the faces' undirected edges, n = 1 + the largest index:
    ordering the keys orders the edges lexicographically (as ``np.unique(axis=0)`` would, which
    sorts rows as structured values, several times slower)."""
    e = np.sort(directed_edges(faces), axis=1)
    n = int(e.max()) + 1 if len(e) else 1
    return e[:, 0] * n + e[:, 1], n


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) undirected edges, each once, sorted (min, max), in lexicographic order."""
    keys, n = _sorted_edge_keys(faces)
    u = np.unique(keys)
    return np.stack([u // n, u % n], axis=1)


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges and how many faces use each (1 = boundary, 2 = interior, >2 = non-manifold)."""
    keys, n = _sorted_edge_keys(faces)
    u, counts = np.unique(keys, return_counts=True)
    return np.stack([u // n, u % n], axis=1), counts


def is_edge_manifold(faces: np.ndarray) -> bool:
    """True when every edge has one or two faces and no half-edge repeats (consistent winding)."""
    _, counts = edge_face_counts(faces)
    if counts.max(initial=0) > 2:
        return False
    d = directed_edges(faces)
    return len(np.unique(d, axis=0)) == len(d)


def _half_edge_twins(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3F, 2) half-edges (:func:`directed_edges` order) and (3F,) index of each one's twin b -> a
    (-1 where there is none: a boundary half-edge). Raises ``ValueError`` if a half-edge occurs
    twice (an edge of more than two faces, or two faces wound against each other across an edge),
    because then "the face on the other side" is not defined."""
    d = directed_edges(faces)
    if len(d) == 0:
        return d, np.zeros(0, dtype=np.int64)
    n = int(d.max()) + 1
    key = d[:, 0] * n + d[:, 1]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    rep = np.flatnonzero(sk[1:] == sk[:-1])
    if len(rep):
        a, b = d[order[rep[0]]]
        raise ValueError(f"half-edge ({a}, {b}) occurs twice: the edge has more than two faces or its faces "
                         "are wound inconsistently (flipped face or non-orientable surface)")
    pos = np.searchsorted(sk, d[:, 1] * n + d[:, 0])
    pos = np.minimum(pos, len(sk) - 1)
    twin = np.where(sk[pos] == d[:, 1] * n + d[:, 0], order[pos], -1)
    return d, twin


def boundary_loops(faces: np.ndarray, pinched: Literal["raise", "split"] = "raise",
                   vertices: np.ndarray | None = None) -> list[np.ndarray]:
    """Ordered boundary loops following the face-induced orientation.

    A boundary half-edge a -> b is one whose twin b -> a does not exist. Each loop lists vertices
    so that (loop[i], loop[i+1]) and (loop[-1], loop[0]) are boundary half-edges; it starts at its
    smallest vertex index, and loops are sorted by it. Each loop keeps the surface on its left and
    one hole (a region no face covers) on its right.

    At a *pinched* boundary vertex b (two holes, or a hole and itself, touching at b) the faces around
    b form k > 1 wedges (fans joined by interior edges), each entered by one boundary half-edge and
    left by another. The loop that comes in along wedge W's incoming half-edge must go on along the
    hole it borders, i.e. leave through the *next wedge counter-clockwise* around b (seen from the
    outside), not through W's own outgoing half-edge (that would join two holes into one loop). For
    k = 2 the next wedge is simply the other one; for k >= 3 the wedges are ordered by the angle of
    their incoming edge around b's area-weighted normal, which needs ``vertices``. A walk that then
    comes back to a vertex it already passed (a hole touching itself, e.g. around two sheets that
    meet at one vertex) is cut there into simple loops.

    Args:
        faces: (F, 3) int64, consistently wound (every half-edge at most once).
        pinched: ``"raise"``: a pinched boundary raises ``ValueError`` (callers that need a manifold
            boundary, e.g. registration). ``"split"``: resolved as above; every returned loop is
            simple, and a pinched vertex appears in each loop through it.
        vertices: (V, 3) float64 positions, only read for vertices where three or more wedges meet.
    Raises:
        ValueError: a half-edge occurs twice (see :func:`_half_edge_twins`); ``pinched="raise"`` and
            the boundary is pinched; three or more wedges meet and ``vertices`` is ``None``.
    """
    if pinched not in ("raise", "split"):
        raise ValueError(f"pinched must be 'raise' or 'split', got {pinched!r}")
    d, twin = _half_edge_twins(faces)
    bnd = np.flatnonzero(twin < 0)
    if len(bnd) == 0:
        return []
    heads, counts = np.unique(d[bnd, 1], return_counts=True)
    if pinched == "raise" and (counts > 1).any():
        raise ValueError(f"non-manifold boundary at vertex {heads[np.argmax(counts > 1)]}")
    wedge_out = _wedge_exits(d, twin, bnd)
    succ = np.full(len(d), -1, dtype=np.int64)
    succ[bnd] = wedge_out[bnd]
    for b in heads[counts > 1].tolist():
        ins = bnd[d[bnd, 1] == b]
        if len(ins) > 2:
            ins = ins[_ccw_order(b, d[ins, 0], faces, vertices)]
        succ[ins] = wedge_out[np.roll(ins, -1)]
    loops: list[list[int]] = []
    visited = np.zeros(len(d), dtype=bool)
    for h0 in bnd.tolist():
        if visited[h0]:
            continue
        walk, h = [], h0
        while not visited[h]:
            visited[h] = True
            walk.append(int(d[h, 0]))
            h = int(succ[h])
        loops.extend(_simple_loops(walk))
    rolled = [np.roll(np.asarray(lp, dtype=np.int64), -int(np.argmin(lp))) for lp in loops]
    return sorted(rolled, key=lambda lp: tuple(lp[:2].tolist()))


def _wedge_exits(d: np.ndarray, twin: np.ndarray, bnd: np.ndarray) -> np.ndarray:
    """For each boundary half-edge a -> b (indices ``bnd``), the boundary half-edge leaving b in the
    same wedge: from its face, turn around b across interior edges until an edge has no twin."""
    # directed_edges lists edge k of face f at index k F + f; the next half-edge of that face (the
    # one leaving the head of h) is edge (k + 1) % 3 of f
    num_faces = len(d) // 3
    nxt_in_face = (np.arange(len(d)) + num_faces) % len(d)
    out_of = np.full(len(d), -1, dtype=np.int64)
    cur = bnd.copy()
    todo = np.arange(len(bnd))
    for _ in range(num_faces + 1):  # a turn crosses each face of the fan at most once
        out = nxt_in_face[cur[todo]]
        done = twin[out] < 0
        out_of[bnd[todo[done]]] = out[done]
        todo = todo[~done]
        if len(todo) == 0:
            return out_of
        cur[todo] = twin[out[~done]]
    raise ValueError("boundary walk did not terminate (inconsistent half-edge structure)")


def _ccw_order(b: int, tails: np.ndarray, faces: np.ndarray, vertices: np.ndarray | None) -> np.ndarray:
    """Order of the incoming boundary edges tails[i] -> b counter-clockwise around b's area-weighted
    normal (right-hand rule: seen from the side the normal points to)."""
    if vertices is None:
        raise ValueError(f"{len(tails)} boundary wedges meet at vertex {b}: ordering them needs vertex positions")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ring = f[(f == b).any(axis=1)]
    n = np.cross(v[ring[:, 1]] - v[ring[:, 0]], v[ring[:, 2]] - v[ring[:, 0]]).sum(axis=0)
    n = n / max(float(np.linalg.norm(n)), 1e-300)
    e = v[tails] - v[b]
    e = e - np.outer(e @ n, n)
    ref = e[0]
    angles = np.arctan2(np.cross(ref, e) @ n, e @ ref)
    return np.argsort(angles, kind="stable")


def _simple_loops(walk: list[int]) -> list[list[int]]:
    """Cut a closed vertex walk that visits some vertex twice into simple closed loops: a stack of
    the walk so far; when a vertex already on it comes again, the part since its first visit is a
    loop (popped, the vertex stays once)."""
    stack: list[int] = []
    where: dict[int, int] = {}
    loops = []
    for v in walk + [walk[0]]:
        if v in where:
            i = where[v]
            loop = stack[i:]
            for u in loop[1:]:
                del where[u]
            del stack[i + 1:]
            loops.append(loop)
        else:
            where[v] = len(stack)
            stack.append(v)
    return loops


def vertex_adjacency(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """(V, V) symmetric 0/1 adjacency matrix of the edge graph."""
    e = unique_edges(faces)
    data = np.ones(2 * len(e))
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((data, (rows, cols)), shape=(num_vertices, num_vertices))


def k_ring(faces: np.ndarray, num_vertices: int, seeds: np.ndarray, k: int) -> np.ndarray:
    """Sorted vertex indices within ``k`` edges of ``seeds`` (seeds included)."""
    adj = vertex_adjacency(faces, num_vertices)
    mask = np.zeros(num_vertices, dtype=bool)
    mask[np.asarray(seeds, dtype=np.int64)] = True
    for _ in range(k):
        mask = mask | (adj @ mask.astype(np.float64) > 0)
    return np.flatnonzero(mask)


def ring_depths(faces: np.ndarray, num_vertices: int, seeds: np.ndarray, k: int) -> np.ndarray:
    """(V,) int64 graph distance in edges from ``seeds`` (0 on the seeds) for vertices within ``k``
    edges of them, -1 beyond: ring d of a boundary strip is the vertices at depth d."""
    adj = vertex_adjacency(faces, num_vertices)
    depth = -np.ones(num_vertices, dtype=np.int64)
    depth[np.asarray(seeds, dtype=np.int64)] = 0
    mask = depth == 0
    for d in range(1, k + 1):
        grown = mask | (adj @ mask.astype(np.float64) > 0)
        if grown.sum() == mask.sum():
            break
        depth[grown & ~mask] = d
        mask = grown
    return depth


def row_edges(edges: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """The (E', 2) edges of ``edges`` whose two vertices have the same non-negative ``depth`` (from
    :func:`ring_depths`): the edges running *along* a boundary loop and its rings, not across them."""
    e = np.asarray(edges, dtype=np.int64)
    da, db = depth[e[:, 0]], depth[e[:, 1]]
    return e[(da == db) & (da >= 0)]


def uniform_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """L = I - D^-1 A (rows sum to 0); (L x)_i = x_i - mean of neighbours."""
    adj = vertex_adjacency(faces, num_vertices)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    inv = sp.diags(1.0 / np.maximum(deg, 1.0))
    return (sp.identity(num_vertices, format="csr") - inv @ adj).tocsr()


def graph_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """The combinatorial (symmetric) graph Laplacian K = D - A of the edge graph: x^T K x is the
    sum over edges of (x_i - x_j)^2."""
    adj = vertex_adjacency(faces, num_vertices)
    return (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()


def screened_smooth(values: np.ndarray, faces: np.ndarray, weights) -> np.ndarray:
    """The minimiser X of  sum_edges |X_i - X_j|^2 + sum_i w_i |X_i - V_i|^2  over a mesh's edge
    graph: (K + diag(w)) X = diag(w) V, K the graph Laplacian (:func:`graph_laplacian`), one
    sparse factorisation for all columns. ``values`` (N,) or (N, C); ``weights`` a scalar or (N,),
    >= 0 with at least one > 0 per connected component (else the system is singular). A constant
    weight w is the low-pass filter (I + K / w)^-1: constants pass unchanged, an edge-to-edge
    oscillation is damped by 1 / (1 + 4 / w) or more."""
    import scipy.sparse.linalg as spla

    v = np.asarray(values, dtype=np.float64)
    n = v.shape[0]
    w = np.broadcast_to(np.asarray(weights, dtype=np.float64), (n,))
    if (w < 0).any() or not (w > 0).any():
        raise ValueError("weights must be >= 0 and not all 0")
    solve = spla.factorized((graph_laplacian(faces, n) + sp.diags(w)).tocsc())
    cols = v.reshape(n, -1)
    out = np.stack([solve(w * cols[:, k]) for k in range(cols.shape[1])], axis=1)
    return out.reshape(v.shape)


def smooth_modes(faces: np.ndarray, num_vertices: int, num_modes: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``num_modes`` smoothest functions on the mesh's edge graph: the eigenvectors of
    :func:`graph_laplacian` with the smallest eigenvalues (the graph analogue of manifold harmonics,
    Vallet & Levy 2008), found by shift-invert Lanczos (``scipy.sparse.linalg.eigsh``).

    They depend on the connectivity only, so a template's are the same for every garment of its
    category: cached per (faces, V, num_modes), and a cache entry can be given from a file
    (:func:`remember_smooth_modes`; the templates ship theirs, ``garment.templates``). Returns
    ``(eigenvalues (M,) ascending, modes (V, M))`` float64, the columns orthonormal (mode 0 is
    constant on a connected mesh), each with its largest entry positive; M = min(num_modes, V - 1).
    Raises ``ValueError`` for fewer than 1 mode or 2 vertices."""
    if num_modes < 1 or num_vertices < 2:
        raise ValueError("need num_modes >= 1 and at least 2 vertices")
    key = _modes_key(faces, num_vertices, min(num_modes, num_vertices - 1))
    if key not in _MODES:
        _MODES[key] = _compute_smooth_modes(np.ascontiguousarray(faces, dtype=np.int64), num_vertices, key[-1])
    vals, vecs = _MODES[key]
    return vals.copy(), vecs.copy()


def remember_smooth_modes(faces: np.ndarray, num_vertices: int, eigenvalues: np.ndarray, modes: np.ndarray) -> None:
    """Cache ``(eigenvalues (M,), modes (V, M))`` as :func:`smooth_modes`' answer for this mesh and M
    (e.g. read from a file rather than recomputed)."""
    vals, vecs = np.asarray(eigenvalues, np.float64), np.asarray(modes, np.float64)
    if vecs.shape != (num_vertices, len(vals)):
        raise ValueError(f"modes must be ({num_vertices}, {len(vals)}), got {vecs.shape}")
    _MODES[_modes_key(faces, num_vertices, len(vals))] = (vals, vecs)


#: smooth_modes' cache: (sha1 of the int64 faces, shape, V, M) -> (eigenvalues, modes)
_MODES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def faces_digest(faces: np.ndarray) -> str:
    """sha1 (hex) of the faces as contiguous int64: identifies a connectivity."""
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(faces, dtype=np.int64).tobytes()).hexdigest()


def _modes_key(faces: np.ndarray, num_vertices: int, k: int) -> tuple:
    return faces_digest(faces), np.shape(faces), int(num_vertices), int(k)


def _compute_smooth_modes(faces: np.ndarray, num_vertices: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    from scipy.sparse.linalg import eigsh

    lap = graph_laplacian(faces, num_vertices).tocsc()
    if k >= num_vertices - 1 or num_vertices < 64:  # small graphs: dense, exact
        vals, vecs = np.linalg.eigh(lap.toarray())
    else:
        # K is positive semi-definite with eigenvalue 0; a shift just below it makes K - sigma I
        # positive definite for the factorisation and picks the eigenvalues nearest 0
        vals, vecs = eigsh(lap, k=k, sigma=-1e-2, which="LM", v0=np.ones(num_vertices))
    order = np.argsort(vals)[:k]
    vals, vecs = np.maximum(vals[order], 0.0), vecs[:, order]
    big = vecs[np.abs(vecs).argmax(axis=0), np.arange(vecs.shape[1])]
    vecs = vecs * np.where(big < 0, -1.0, 1.0)  # a fixed sign per mode: its largest entry positive
    return vals, vecs


def euler_characteristic(faces: np.ndarray, num_vertices: int) -> int:
    return int(num_vertices - len(unique_edges(faces)) + len(faces))
