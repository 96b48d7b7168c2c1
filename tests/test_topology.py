"""geometry.topology: the smooth modes of a mesh's edge graph (the silhouette fit's free-form basis)."""

import numpy as np
import pytest


def test_smooth_modes_of_a_triangle_by_hand():
    """K3's Laplacian [[2,-1,-1],[-1,2,-1],[-1,-1,2]]: eigenvalues 0, 3, 3; mode 0 constant."""
    from garverse.geometry.topology import graph_laplacian, smooth_modes

    faces = np.array([[0, 1, 2]])
    np.testing.assert_array_equal(graph_laplacian(faces, 3).toarray(), [[2, -1, -1], [-1, 2, -1], [-1, -1, 2]])
    vals, modes = smooth_modes(faces, 3, 5)  # at most V - 1 = 2 modes
    np.testing.assert_allclose(vals, [0.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(np.abs(modes[:, 0]), 1 / np.sqrt(3), atol=1e-12)


def test_smooth_modes_match_a_dense_eigendecomposition():
    """Oracle: the Lanczos modes of a 12 x 10 grid are the dense solver's lowest eigenpairs."""
    from garverse.geometry.topology import graph_laplacian, smooth_modes

    nx, ny = 12, 10
    j, i = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    a = (j * nx + i).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + nx], 1), np.stack([a + 1, a + nx + 1, a + nx], 1)])
    vals, modes = smooth_modes(faces, nx * ny, 8)
    dense_vals, dense_vecs = np.linalg.eigh(graph_laplacian(faces, nx * ny).toarray())
    np.testing.assert_allclose(vals, dense_vals[:8], atol=1e-8)
    np.testing.assert_allclose(modes.T @ modes, np.eye(8), atol=1e-8)  # orthonormal
    # each mode lies in its eigenvalue's eigenspace (degenerate pairs may mix)
    lap = graph_laplacian(faces, nx * ny).toarray()
    np.testing.assert_allclose(lap @ modes, modes * vals, atol=1e-8)
    assert np.all(np.diff(vals) >= -1e-12) and vals[0] == pytest.approx(0.0, abs=1e-10)
    with pytest.raises(ValueError):
        smooth_modes(faces, nx * ny, 0)


def test_remembered_modes_are_returned_and_checked():
    from garverse.geometry.topology import remember_smooth_modes, smooth_modes

    faces = np.array([[0, 1, 2], [0, 2, 3]])
    given = np.linalg.qr(np.arange(1.0, 9.0).reshape(4, 2) ** 2)[0]
    remember_smooth_modes(faces, 4, np.array([0.0, 1.0]), given)
    vals, modes = smooth_modes(faces, 4, 2)
    np.testing.assert_array_equal(modes, given) and np.testing.assert_array_equal(vals, [0.0, 1.0])
    modes[0, 0] = 99.0  # a copy: the cache is not changed through it
    assert smooth_modes(faces, 4, 2)[1][0, 0] == given[0, 0]
    with pytest.raises(ValueError, match="modes must be"):
        remember_smooth_modes(faces, 4, np.array([0.0, 1.0]), given[:3])


def _grid_faces(nx: int, ny: int) -> np.ndarray:
    j, i = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    a = (j * nx + i).ravel()
    return np.concatenate([np.stack([a, a + 1, a + nx], 1), np.stack([a + 1, a + nx + 1, a + nx], 1)])


def test_screened_smooth_by_hand_on_an_edge():
    """Two vertices, one edge, weight w: (K + w I) x = w v with K = [[1, -1], [-1, 1]] gives
    x = (v0 + v1) / 2 ± (v0 - v1) / 2 * w / (w + 2)."""
    from garverse.geometry.topology import screened_smooth

    faces = np.array([[0, 1, 1]])  # a degenerate face: the edge 0-1 alone
    v = np.array([1.0, -1.0])
    for w in (0.5, 1.0, 4.0):
        np.testing.assert_allclose(screened_smooth(v, faces, w), [w / (w + 2), -w / (w + 2)], atol=1e-12)
    with pytest.raises(ValueError):
        screened_smooth(v, faces, 0.0)


def test_screened_smooth_keeps_constants_and_damps_ripples():
    """Properties on a 15 x 12 grid: a constant (and a weight-1 limit) passes unchanged, columns
    are filtered independently, and a checkerboard ripple on a linear ramp loses most of its
    amplitude while the ramp's mean stays."""
    from garverse.geometry.topology import graph_laplacian, screened_smooth

    nx, ny = 15, 12
    faces = _grid_faces(nx, ny)
    n = nx * ny
    const = np.tile([0.3, -0.2, 0.1], (n, 1))
    np.testing.assert_allclose(screened_smooth(const, faces, 0.5), const, atol=1e-12)
    i, j = np.arange(n) % nx, np.arange(n) // nx
    ramp = 0.01 * i
    ripple = 0.005 * (-1.0) ** (i + j)
    out = screened_smooth(np.stack([ramp + ripple, ramp], 1), faces, 0.5)
    lap = graph_laplacian(faces, n)
    rough = lambda x: float(x @ (lap @ x))  # noqa: E731  (sum over edges of squared differences)
    np.testing.assert_allclose(screened_smooth(ramp, faces, 0.5), out[:, 1], atol=1e-12)
    filtered = out[:, 0] - out[:, 1]  # the filter is linear: what became of the ripple
    assert rough(filtered) < 0.05 * rough(ripple)
    assert np.abs(filtered).max() < 0.25 * 0.005
    assert out[:, 0].mean() == pytest.approx((ramp + ripple).mean(), abs=1e-12)  # 1^T K = 0
