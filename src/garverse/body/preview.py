"""Quick looks at a body mesh without an OpenGL context: painter's-algorithm triangle fill.

Meant for eyeballing (pose contact sheets, fit overlays), not for training data (that is
``garverse.render``). Triangles are sorted back to front and filled with ``cv2.fillConvexPoly``,
shaded by |n . view|; 27k triangles take ~0.1 s.
"""

from __future__ import annotations

import numpy as np


def shade_projected(pixels_uv: np.ndarray, depth: np.ndarray, normals_view: np.ndarray,
                    faces: np.ndarray, width: int, height: int,
                    base_rgb: tuple[int, int, int] = (200, 200, 215)) -> tuple[np.ndarray, np.ndarray]:
    """Fill projected triangles back to front.

    Args:
        pixels_uv: (V, 2) float pixel coordinates (u = column, v = row; pixel centres at i + 0.5).
        depth: (V,) distance along the viewing direction (larger = farther).
        normals_view: (F, 3) unit face normals in the view frame (z towards the scene).
        faces: (F, 3) int vertex indices.
    Returns:
        ((H, W, 3) uint8 shaded image on black, (H, W) bool coverage mask).
    """
    import cv2

    img = np.zeros((height, width, 3), np.uint8)
    mask = np.zeros((height, width), np.uint8)
    face_depth = depth[faces].mean(axis=1)
    order = np.argsort(-face_depth)  # far first, near last (painter's algorithm)
    # fillConvexPoly takes integer vertices; 4 fractional bits keep sub-pixel accuracy, and the
    # -0.5 moves from our pixel-centre convention (centre at i + 0.5) to OpenCV's (centre at i).
    shift = 4
    tri = np.round((pixels_uv[faces] - 0.5) * (1 << shift)).astype(np.int32)
    light = np.clip(np.abs(normals_view[:, 2]), 0.15, 1.0)
    colours = (np.asarray(base_rgb, np.float64)[None, :] * light[:, None]).astype(np.uint8)
    ok = np.isfinite(pixels_uv[faces]).all(axis=(1, 2))
    for f in order:
        if not ok[f]:
            continue
        cv2.fillConvexPoly(img, tri[f], colours[f].tolist(), lineType=cv2.LINE_8, shift=shift)
        cv2.fillConvexPoly(mask, tri[f], 1, lineType=cv2.LINE_8, shift=shift)
    return img, mask.astype(bool)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals of counter-clockwise triangles."""
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render_orthographic(vertices_world: np.ndarray, faces: np.ndarray, size: int = 256,
                        view: str = "front", extent_m: float = 2.0,
                        centre_world: np.ndarray | None = None) -> np.ndarray:
    """Orthographic shaded view of a world-frame mesh (Z-up, subject faces -Y).

    ``view``: "front" looks along +Y (we see the subject's face), "side" looks along -X (the subject
    faces the viewer's left, so flexion is visible), "top" looks down -Z. ``extent_m`` is the
    side of the square viewed. Returns (size, size, 3) uint8.
    """
    v = np.asarray(vertices_world, np.float64)
    c = v.mean(axis=0) if centre_world is None else np.asarray(centre_world, np.float64)
    # rows of r: image right, image down, viewing direction (all in world coordinates)
    r = {
        "front": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
        "side": np.array([[0, 1.0, 0], [0, 0, -1], [-1, 0, 0]]),
        "top": np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]),
    }[view]
    p = (v - c) @ r.T
    scale = size / extent_m
    uv = p[:, :2] * scale + size / 2.0
    img, _ = shade_projected(uv, p[:, 2], face_normals(v, faces) @ r.T, faces, size, size)
    return img
