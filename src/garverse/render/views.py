"""Paired renders of one fine garment sample (issue 2 item 6; paper §3.2).

A render set holds, for one camera: the full scene (body + target garment + other garments) as an
exact G-buffer (depth, camera-frame normals, labels, face ids, back-face flags), the target garment
rendered alone (its amodal mask and normals), the visible and amodal garment masks, and a shaded
colour image with randomised appearance. Label values are those of
:mod:`garverse.render.rasterizer`: 0 background, 1 body, 2 target garment, 3+ other garments.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.io.atomic import atomic_path, write_json
from garverse.render.appearance import AppearanceConfig, render_colour_image, sample_appearance
from garverse.render.preview import save_png
from garverse.render.rasterizer import (LABEL_BODY, LABEL_OTHER_GARMENT_FIRST, LABEL_TARGET_GARMENT,
                                        Backend, GBuffer, LabelledMesh, NormalMode, render_gbuffer)

#: Version of the on-disk render-set layout written by :func:`save_render_set`.
RENDER_SET_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class RenderConfig:
    """How a render set is made."""

    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    """Random appearance ranges of the colour image."""
    normal_mode: NormalMode = "smooth"
    """Normals of the maps: interpolated vertex normals ("smooth") or face normals ("flat")."""
    backend: Backend = "auto"
    """Rasteriser backend: "gl" (EGL), "raycast" (open3d) or "auto"."""


@dataclass(frozen=True)
class RenderSet:
    """All paired images of one sample under one camera. Maps are (H, W[, 3]), image row order.

    Attributes:
        camera: the camera (intrinsics, world_to_camera).
        full: G-buffer of all meshes: full-figure depth / normals, label map, face ids.
        garment: G-buffer of the target garment alone (amodal).
        image: (H, W, 3) uint8 sRGB shaded colour image.
        appearance: JSON-able parameters that reproduce ``image`` (see render.appearance).
    """

    camera: PerspectiveCamera
    full: GBuffer
    garment: GBuffer
    image: np.ndarray
    appearance: dict

    @property
    def mask_visible(self) -> np.ndarray:
        """(H, W) bool: pixels where the target garment is the front-most surface."""
        return self.full.labels == LABEL_TARGET_GARMENT

    @property
    def mask_amodal(self) -> np.ndarray:
        """(H, W) bool: pixels the target garment covers when rendered alone (visible + occluded)."""
        return self.garment.is_foreground

    @property
    def normals_garment_camera(self) -> np.ndarray:
        """(H, W, 3) float32 camera-frame normals of the garment alone (amodal), 0 outside it."""
        return self.garment.normals_camera

    @property
    def normals_full_camera(self) -> np.ndarray:
        """(H, W, 3) float32 camera-frame normals of the full figure, 0 on background."""
        return self.full.normals_camera


def scene_meshes(target_garment: TriMesh, body: TriMesh | None,
                 other_garments: Sequence[TriMesh] = ()) -> list[LabelledMesh]:
    """The labelled mesh list: target garment first, then body, then other garments (3, 4, ...),
    with vertex normals attached so the several renders of a set compute them once."""
    out = [LabelledMesh(target_garment, LABEL_TARGET_GARMENT)]
    if body is not None:
        out.append(LabelledMesh(body, LABEL_BODY))
    out += [LabelledMesh(m, LABEL_OTHER_GARMENT_FIRST + i) for i, m in enumerate(other_garments)]
    return [m.with_normals() for m in out]


def render_sample(target_garment: TriMesh, body: TriMesh | None, other_garments: Sequence[TriMesh],
                  camera: PerspectiveCamera, rng: np.random.Generator,
                  config: RenderConfig = RenderConfig()) -> RenderSet:
    """Render every paired map of one sample. All meshes world frame, metres.

    ``rng`` draws only the appearance, so the maps depend on the meshes and camera alone and the
    colour image is reproducible from ``RenderSet.appearance``.
    """
    meshes = scene_meshes(target_garment, body, other_garments)
    full = render_gbuffer(meshes, camera, config.normal_mode, config.backend)
    garment = render_gbuffer(meshes[:1], camera, config.normal_mode, config.backend)
    appearance = sample_appearance(rng, [m.label for m in meshes], config.appearance)
    image = render_colour_image(meshes, camera, appearance, config.backend)
    return RenderSet(camera=camera, full=full, garment=garment, image=image, appearance=appearance)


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


#: Files of a saved render set (names are part of the schema).
RENDER_SET_FILES = {
    "image": "image.png",
    "normals_full": "normals_full.png",
    "normals_garment": "normals_garment.png",
    "mask_visible": "mask_visible.png",
    "mask_amodal": "mask_amodal.png",
    "labels": "labels.png",
    "arrays": "maps.npz",
    "meta": "render.json",
}


def save_render_set(directory: str | os.PathLike, render_set: RenderSet) -> dict[str, str]:
    """Write a render set into ``directory`` (each file atomically); returns {key: file name}.

    PNGs: colour image (RGB), normal maps (8-bit encoding above, full figure and garment alone),
    masks (0 / 255), label map (raw label values, uint8). NPZ (float32 unless stated): ``depth``,
    ``depth_garment``, ``normals_full``, ``normals_garment``, ``labels`` (uint8),
    ``is_backface`` (bool), ``face_index`` (int32, -1 empty; index within the mesh of
    ``mesh_index``), ``mesh_index`` (int8; 0 target garment, 1 body, then other garments).
    JSON: schema version, camera intrinsics/extrinsics, label legend, appearance.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    rs = render_set
    f = RENDER_SET_FILES
    save_png(d / f["image"], rs.image)
    save_png(d / f["normals_full"], normals_to_rgb8(rs.full.normals_camera, rs.full.is_foreground))
    save_png(d / f["normals_garment"], normals_to_rgb8(rs.garment.normals_camera, rs.mask_amodal))
    save_png(d / f["mask_visible"], rs.mask_visible.astype(np.uint8) * 255)
    save_png(d / f["mask_amodal"], rs.mask_amodal.astype(np.uint8) * 255)
    labels8 = np.clip(rs.full.labels, 0, 255).astype(np.uint8)
    save_png(d / f["labels"], labels8)
    buf = io.BytesIO()
    np.savez_compressed(
        buf, depth=rs.full.depth, depth_garment=rs.garment.depth,
        normals_full=rs.full.normals_camera, normals_garment=rs.garment.normals_camera,
        labels=labels8, is_backface=rs.full.is_backface, face_index=rs.full.face_index,
        mesh_index=rs.full.mesh_index.astype(np.int8))
    with atomic_path(d / f["arrays"]) as tmp:
        tmp.write_bytes(buf.getvalue())
    write_json(d / f["meta"], {
        "schema_version": RENDER_SET_SCHEMA_VERSION,
        "camera": rs.camera.to_dict(),
        "image_size": [rs.camera.width, rs.camera.height],
        "labels": {"background": 0, "body": LABEL_BODY, "target_garment": LABEL_TARGET_GARMENT,
                   "other_garments_from": LABEL_OTHER_GARMENT_FIRST},
        "normal_encoding": "png: round((n + 1) / 2 * 255), camera frame (OpenCV), (0,0,0) = empty",
        "files": dict(f),
        "appearance": rs.appearance,
    })
    return dict(f)
