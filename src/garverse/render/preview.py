"""Preview utilities: shaded mesh thumbnails, contact sheets with text labels, atomic PNG writes.

Used for per-database preview sheets (issue 2, item 8). Thumbnails are for people, not training:
a flat colour per mesh, a headlight plus a key light, 2x supersampling.
"""

from __future__ import annotations

import os
from typing import Literal, Sequence

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.io.atomic import atomic_path
from garverse.render.appearance import supersampled_camera
from garverse.render.cameras import frame_camera
from garverse.render.rasterizer import Backend, LabelledMesh, render_gbuffer

ThumbnailView = Literal["front", "back", "left", "right", "three_quarter", "top"]

#: (azimuth, elevation) in degrees per view; azimuth 0 faces the subject (it faces -Y), positive
#: turns toward the subject's left (+X). "top" stops short of 90 deg where look-at degenerates.
VIEW_ANGLES_DEG: dict[str, tuple[float, float]] = {
    "front": (0.0, 5.0), "back": (180.0, 5.0), "left": (90.0, 5.0), "right": (-90.0, 5.0),
    "three_quarter": (35.0, 15.0), "top": (0.0, 75.0),
}

#: Distinct sRGB colours for label maps: background black, body skin-grey, target garment red, ...
LABEL_COLOURS = np.array([
    [0, 0, 0], [200, 170, 150], [220, 40, 40], [40, 120, 220], [40, 180, 80], [230, 180, 30],
    [150, 60, 200], [30, 200, 200]], dtype=np.uint8)


def render_mesh_thumbnail(meshes_with_colours: Sequence[tuple[TriMesh, Sequence[float]]],
                          view: ThumbnailView = "front", size: int = 256,
                          background: Sequence[float] = (1.0, 1.0, 1.0), fill: float = 0.9,
                          backend: Backend = "auto") -> np.ndarray:
    """(size, size, 3) uint8 shaded view of world-frame meshes, auto-framed on their joint bounds.

    Args:
        meshes_with_colours: (mesh, sRGB colour in [0, 1]) pairs.
        view: named direction, see :data:`VIEW_ANGLES_DEG`.
        fill: fraction of the frame the bounding box fills.
    """
    meshes = [m for m, _ in meshes_with_colours if m.num_faces]
    if not meshes:
        return np.full((size, size, 3), np.rint(np.asarray(background) * 255), np.uint8)
    v = np.concatenate([m.vertices for m in meshes])
    az, el = VIEW_ANGLES_DEG[view]
    # Frame on (a subsample of) the vertices, not the box corners, so the subject fills the frame.
    cam = frame_camera(v.min(axis=0), v.max(axis=0), az, el, 30.0, fill, size, size,
                       points_world=v[:: max(1, len(v) // 4000)])
    factor = 2
    cam_hi = supersampled_camera(cam, factor)
    labelled = [LabelledMesh(m, i + 1) for i, (m, _) in enumerate(meshes_with_colours)]
    g = render_gbuffer(labelled, cam_hi, "smooth", backend)
    colours = np.array([c for _, c in meshes_with_colours], dtype=np.float64).reshape(-1, 3)
    out = np.broadcast_to(np.asarray(background, dtype=np.float64), g.normals_camera.shape).copy()
    fg = g.is_foreground
    n = g.normals_camera[fg].astype(np.float64)
    key = np.array([0.4, -0.6, -0.7])
    key /= np.linalg.norm(key)
    # Headlight (-n_z) keeps every visible surface readable; the key light gives relief.
    shade = 0.25 + 0.45 * np.clip(-n[:, 2], 0, 1) + 0.4 * np.clip(n @ key, 0, 1)
    shade = np.where(g.is_backface[fg], 0.7 * shade, shade)
    out[fg] = np.clip(colours[g.mesh_index[fg]] * shade[:, None], 0, 1)
    out = out.reshape(size, factor, size, factor, 3).mean(axis=(1, 3))
    return np.rint(out * 255).astype(np.uint8)


def labels_to_rgb(labels: np.ndarray) -> np.ndarray:
    """(H, W) integer label map -> (H, W, 3) uint8 colours (:data:`LABEL_COLOURS`, cycling)."""
    lab = np.asarray(labels, dtype=np.int64)
    idx = np.where(lab <= 0, 0, (lab - 1) % (len(LABEL_COLOURS) - 1) + 1)
    return LABEL_COLOURS[idx]


def _as_rgb_uint8(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = np.rint(np.clip(a.astype(np.float64), 0.0, 1.0) * 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.shape[2] == 4:
        a = a[..., :3]
    return a


def contact_sheet(images: Sequence[np.ndarray], labels: Sequence[str] | None = None, cols: int = 4,
                  pad: int = 4, label_height: int = 14, background: int = 255) -> np.ndarray:
    """Tile images (uint8, or float in [0, 1]; grey, RGB or RGBA) into one uint8 RGB sheet.

    Each cell is as large as the largest image; images are centred in it, and ``labels[i]`` is
    written under image ``i`` with PIL's default font.
    """
    from PIL import Image, ImageDraw

    if not images:
        raise ValueError("contact_sheet: no images")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"{len(labels)} labels for {len(images)} images")
    tiles = [_as_rgb_uint8(im) for im in images]
    cell_h = max(t.shape[0] for t in tiles)
    cell_w = max(t.shape[1] for t in tiles)
    text_h = label_height if labels is not None else 0
    cols = max(1, min(cols, len(tiles)))
    rows = (len(tiles) + cols - 1) // cols
    sheet_h = rows * (cell_h + text_h + pad) + pad
    sheet_w = cols * (cell_w + pad) + pad
    sheet = Image.new("RGB", (sheet_w, sheet_h), (background,) * 3)
    draw = ImageDraw.Draw(sheet)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        x0 = pad + c * (cell_w + pad)
        y0 = pad + r * (cell_h + text_h + pad)
        sheet.paste(Image.fromarray(t), (x0 + (cell_w - t.shape[1]) // 2, y0 + (cell_h - t.shape[0]) // 2))
        if labels is not None:
            draw.text((x0 + 2, y0 + cell_h + 1), str(labels[i]), fill=(0, 0, 0))
    return np.asarray(sheet)


def save_png(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write a uint8 grey (H, W), RGB or RGBA image, or a uint16 grey image, atomically."""
    from PIL import Image

    a = np.asarray(img)
    if a.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"save_png expects uint8 or uint16, got {a.dtype}")
    if a.dtype == np.uint16 and a.ndim != 2:
        raise ValueError("uint16 PNGs must be single-channel")
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(a)).save(tmp, format="PNG")
