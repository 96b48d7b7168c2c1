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
