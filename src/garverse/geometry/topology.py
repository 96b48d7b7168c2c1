"""Mesh connectivity: edges, boundary loops, adjacency and rings. numpy/scipy only."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) directed half-edges (a -> b) in face order."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) undirected edges, each once, sorted (min, max)."""
    e = np.sort(directed_edges(faces), axis=1)
    return np.unique(e, axis=0)


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges and how many faces use each (1 = boundary, 2 = interior, >2 = non-manifold)."""
    e = np.sort(directed_edges(faces), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges, counts


def is_edge_manifold(faces: np.ndarray) -> bool:
    """True when every edge has one or two faces and no half-edge repeats (consistent winding)."""
    _, counts = edge_face_counts(faces)
    if counts.max(initial=0) > 2:
        return False
    d = directed_edges(faces)
    return len(np.unique(d, axis=0)) == len(d)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered boundary loops following the face-induced orientation.

    A boundary half-edge a -> b is one whose twin b -> a does not exist. Each loop lists vertices
    so that (loop[i], loop[i+1]) are boundary half-edges. Raises if a boundary vertex has more than
    one outgoing boundary edge (a pinched, non-manifold boundary).
    """
    d = directed_edges(faces)
    keys = set(map(tuple, d.tolist()))
    nxt: dict[int, int] = {}
    for a, b in d.tolist():
        if (b, a) not in keys:
            if a in nxt:
                raise ValueError(f"non-manifold boundary at vertex {a}")
            nxt[a] = b
    loops = []
    seen: set[int] = set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            if v in seen or v not in nxt:
                raise ValueError("boundary edges do not form closed loops")
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        loops.append(np.asarray(loop, dtype=np.int64))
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


def uniform_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """L = I - D^-1 A (rows sum to 0); (L x)_i = x_i - mean of neighbours."""
    adj = vertex_adjacency(faces, num_vertices)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    inv = sp.diags(1.0 / np.maximum(deg, 1.0))
    return (sp.identity(num_vertices, format="csr") - inv @ adj).tocsr()


def euler_characteristic(faces: np.ndarray, num_vertices: int) -> int:
    return int(num_vertices - len(unique_edges(faces)) + len(faces))
