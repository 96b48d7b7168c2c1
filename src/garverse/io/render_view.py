"""One rendered view of a fine sample (``renders/view_XX``): typed record, writer and reader.

``render.views.save_render_set`` turns a rendered ``RenderSet`` into a :class:`RenderView` and
writes it with :func:`write_render_view`; learned stages read it back with
:func:`read_render_view`. File names: :data:`garverse.io.layout.RENDER_SET_FILES`. Frames and
encodings follow docs/conventions.md (OpenCV camera frame, pixel centres at (i + 0.5, j + 0.5),
depth = camera z in metres, 0 where empty); docs/data_contract.md lists every file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from garverse.core.camera import PerspectiveCamera
from garverse.io.atomic import write_json
from garverse.io.layout import RENDER_SET_FILES
from garverse.io.records import (RecordReadError, read_camera_file, read_json_file, read_npz_file,
                                 read_png_file, require_key, write_npz, write_png)

#: Version of the on-disk render-set layout. 2: the garment's back layer (``*_garment_back``) and
#: ``is_backface_garment_*`` were added, the garment's front maps renamed ``*_garment_front``.
RENDER_SET_SCHEMA_VERSION = 2

#: A PNG mask pixel is on from this value (masks are written 0 / 255).
MASK_PNG_ON = 128

NORMAL_ENCODING = "png: round((n + 1) / 2 * 255), camera frame (OpenCV), (0,0,0) = empty"
BACK_LAYER = ("farthest surface of the garment alone along each pixel-centre ray (reversed depth "
              "test), normals turned away from the camera")


def normals_to_rgb8(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals -> uint8 ``round((n + 1) / 2 * 255)`` (docs/conventions.md);
    pixels outside ``mask`` are (0, 0, 0), which no unit normal encodes to."""
    enc = np.rint((np.clip(normals, -1.0, 1.0) + 1.0) * 0.5 * 255.0).astype(np.uint8)
    return np.where(mask[..., None], enc, 0).astype(np.uint8)


def rgb8_to_normals(rgb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normals_to_rgb8` up to quantisation (renormalised); 0 where (0, 0, 0)."""
    n = rgb.astype(np.float64) / 255.0 * 2.0 - 1.0
    valid = rgb.any(axis=-1, keepdims=True)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return np.where(valid, n, 0.0)


@dataclass(frozen=True, eq=False)
class RenderView:
    """All maps of one view. Every map is (H, W[, 3]) in image row order, H, W = camera height, width.

    Full figure (body + target garment + other garments, nearest surface):
        depth: float32 camera z, metres, 0 on background.
        normals_full: (H, W, 3) float32 unit camera-frame normals turned toward the camera, 0 empty.
        is_backface: bool, the visible side is the inside of its face (normal flipped).
        labels: uint8, ``label_legend`` values (0 background, 1 body, 2 target garment, 3+ others).
        face_index: int32 face within the mesh of ``mesh_index``; -1 empty.
        mesh_index: int8, 0 target garment, 1 body, 2+ other garments (in ``FineItem.others``
            order); -1 empty.
        mask_visible: bool, the target garment is the nearest surface (``labels == 2``).
    Target garment alone (amodal):
        mask_amodal: bool, the garment covers the pixel when rendered alone.
        depth_garment_front, normals_garment_front, is_backface_garment_front: its nearest surface,
            as above (normals toward the camera, n_z < 0 where the outside faces it).
        depth_garment_back, normals_garment_back, is_backface_garment_back: its farthest surface
            along the same ray (the last depth layer, as PIFuHD / ICON back normal maps), depth >=
            the front's (equal where the ray meets one sheet), normals turned *away* from the camera
            (n_z > 0 on a surface facing away), ``is_backface_garment_back`` where a viewer behind
            the garment sees the inside of that face. Both layers are non-empty exactly on
            ``mask_amodal``.
    Other:
        camera: intrinsics (pixels) and world_to_camera (world metres -> OpenCV camera).
        image: (H, W, 3) uint8 sRGB shaded colour image.
        appearance: JSON-able parameters that reproduce ``image`` (``render.appearance``).
        label_legend: ``{"background": 0, "body": 1, "target_garment": 2, "other_garments_from": 3}``.
    """

    camera: PerspectiveCamera
    image: np.ndarray
    depth: np.ndarray
    normals_full: np.ndarray
    is_backface: np.ndarray
    labels: np.ndarray
    face_index: np.ndarray
    mesh_index: np.ndarray
    mask_visible: np.ndarray
    mask_amodal: np.ndarray
    depth_garment_front: np.ndarray
    normals_garment_front: np.ndarray
    is_backface_garment_front: np.ndarray
    depth_garment_back: np.ndarray
    normals_garment_back: np.ndarray
    is_backface_garment_back: np.ndarray
    appearance: Mapping
    label_legend: Mapping[str, int]

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) pixels."""
        return self.camera.width, self.camera.height


#: maps.npz arrays and their dtypes (the record's fields of the same names).
NPZ_ARRAYS: dict[str, type] = {
    "depth": np.float32, "normals_full": np.float32, "is_backface": np.bool_, "labels": np.uint8,
    "face_index": np.int32, "mesh_index": np.int8,
    "depth_garment_front": np.float32, "normals_garment_front": np.float32, "is_backface_garment_front": np.bool_,
    "depth_garment_back": np.float32, "normals_garment_back": np.float32, "is_backface_garment_back": np.bool_,
}


def write_render_view(directory: str | os.PathLike, view: RenderView) -> dict[str, str]:
    """Write ``view`` into ``directory`` (each file atomically); returns {key: file name}.

    PNGs: colour image (RGB), normal maps (8-bit encoding above: full figure, garment front and
    back), masks (0 / 255), label map (raw values). NPZ: the float / integer maps of
    :data:`NPZ_ARRAYS`. JSON: schema version, camera, label legend, appearance, file list.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    f = RENDER_SET_FILES
    write_png(d / f.image, view.image)
    write_png(d / f.normals_full, normals_to_rgb8(view.normals_full, view.mesh_index >= 0))
    write_png(d / f.normals_garment_front, normals_to_rgb8(view.normals_garment_front, view.mask_amodal))
    write_png(d / f.normals_garment_back, normals_to_rgb8(view.normals_garment_back, view.mask_amodal))
    write_png(d / f.mask_visible, view.mask_visible.astype(np.uint8) * 255)
    write_png(d / f.mask_amodal, view.mask_amodal.astype(np.uint8) * 255)
    write_png(d / f.labels, view.labels.astype(np.uint8))
    write_npz(d / f.arrays, **{k: np.asarray(getattr(view, k)).astype(t) for k, t in NPZ_ARRAYS.items()})
    write_json(d / f.meta, {
        "schema_version": RENDER_SET_SCHEMA_VERSION,
        "camera": view.camera.to_dict(),
        "image_size": [view.camera.width, view.camera.height],
        "labels": dict(view.label_legend),
        "normal_encoding": NORMAL_ENCODING,
        "garment_back_layer": BACK_LAYER,
        "files": f.as_dict(),
        "appearance": view.appearance,
    })
    return f.as_dict()


def read_render_view(directory: str | os.PathLike) -> RenderView:
    """Read a view written by :func:`write_render_view`; raises
    :class:`~garverse.io.records.RecordReadError` naming a missing, corrupt or mis-shaped file."""
    d = Path(directory)
    f = RENDER_SET_FILES
    meta_path = d / f.meta
    meta = read_json_file(meta_path)
    version = meta.get("schema_version")
    if version != RENDER_SET_SCHEMA_VERSION:
        raise RecordReadError(f"{meta_path}: render-set schema {version}, this reader reads "
                              f"{RENDER_SET_SCHEMA_VERSION} (re-render the dataset)")
    camera = read_camera_file(meta_path, require_key(meta_path, meta, "camera"))
    hw = (camera.height, camera.width)
    arrays = read_npz_file(d / f.arrays, list(NPZ_ARRAYS))
    for k, t in NPZ_ARRAYS.items():
        want = hw + ((3,) if k.startswith("normals") else ())
        if arrays[k].shape != want or arrays[k].dtype != t:
            raise RecordReadError(f"{d / f.arrays}: {k} is {arrays[k].dtype} {arrays[k].shape}, expected "
                                  f"{np.dtype(t)} {want}")
    image = read_png_file(d / f.image, 3)
    masks = {k: read_png_file(d / getattr(f, k), 1) >= MASK_PNG_ON for k in ("mask_visible", "mask_amodal")}
    for path, a in ((d / f.image, image), (d / f.mask_visible, masks["mask_visible"]),
                    (d / f.mask_amodal, masks["mask_amodal"])):
        if a.shape[:2] != hw:
            raise RecordReadError(f"{path}: {a.shape[1]}x{a.shape[0]} px, the camera is {hw[1]}x{hw[0]}")
    return RenderView(camera=camera, image=image, **arrays, **masks,
                      appearance=require_key(meta_path, meta, "appearance"),
                      label_legend={str(k): int(v) for k, v in require_key(meta_path, meta, "labels").items()})
