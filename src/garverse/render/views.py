"""Paired renders of one fine garment sample (issue 2 item 6; paper §3.2).

A render set holds, for one camera: the full scene (body + target garment + other garments) as an
exact G-buffer (depth, camera-frame normals, labels, face ids, back-face flags), the target garment
rendered alone (its amodal mask; depth and normals of its front and back layers), the visible and
amodal garment masks, and a shaded colour image with randomised appearance. Label values are those of
:mod:`garverse.render.rasterizer`: 0 background, 1 body, 2 target garment, 3+ other garments.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.io.render_view import (RENDER_SET_SCHEMA_VERSION, RenderView, normals_to_rgb8,  # noqa: F401
                                     rgb8_to_normals, write_render_view)
from garverse.render.appearance import AppearanceConfig, render_colour_image, sample_appearance
from garverse.render.rasterizer import (LABEL_BACKGROUND, LABEL_BODY, LABEL_OTHER_GARMENT_FIRST,
                                        LABEL_TARGET_GARMENT, Backend, GBuffer, LabelledMesh, NormalMode,
                                        render_gbuffer)

#: Label values written into render.json (docs/rendering.md).
LABEL_LEGEND = {"background": LABEL_BACKGROUND, "body": LABEL_BODY, "target_garment": LABEL_TARGET_GARMENT,
                "other_garments_from": LABEL_OTHER_GARMENT_FIRST}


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
        garment: G-buffer of the target garment alone (amodal), nearest surface (front layer).
        garment_back: G-buffer of the target garment alone, farthest surface along each ray (back
            layer; ``render_gbuffer(..., layer="farthest")``: normals turned away from the camera).
        image: (H, W, 3) uint8 sRGB shaded colour image.
        appearance: JSON-able parameters that reproduce ``image`` (see render.appearance).
    """

    camera: PerspectiveCamera
    full: GBuffer
    garment: GBuffer
    garment_back: GBuffer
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
    def normals_garment_back_camera(self) -> np.ndarray:
        """(H, W, 3) float32 camera-frame normals of the garment's back layer, turned away from the
        camera, 0 outside the amodal mask."""
        return self.garment_back.normals_camera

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
    garment_back = render_gbuffer(meshes[:1], camera, config.normal_mode, config.backend, layer="farthest")
    appearance = sample_appearance(rng, [m.label for m in meshes], config.appearance)
    image = render_colour_image(meshes, camera, appearance, config.backend)
    return RenderSet(camera=camera, full=full, garment=garment, garment_back=garment_back, image=image,
                     appearance=appearance)


def to_render_view(render_set: RenderSet) -> RenderView:
    """The data-contract record of a render set (:class:`garverse.io.render_view.RenderView`)."""
    rs = render_set
    return RenderView(
        camera=rs.camera, image=rs.image, depth=rs.full.depth, normals_full=rs.full.normals_camera,
        is_backface=rs.full.is_backface, labels=np.clip(rs.full.labels, 0, 255).astype(np.uint8),
        face_index=rs.full.face_index, mesh_index=rs.full.mesh_index.astype(np.int8),
        mask_visible=rs.mask_visible, mask_amodal=rs.mask_amodal,
        depth_garment_front=rs.garment.depth, normals_garment_front=rs.garment.normals_camera,
        is_backface_garment_front=rs.garment.is_backface,
        depth_garment_back=rs.garment_back.depth, normals_garment_back=rs.garment_back.normals_camera,
        is_backface_garment_back=rs.garment_back.is_backface,
        appearance=rs.appearance, label_legend=LABEL_LEGEND)


def save_render_set(directory: str | os.PathLike, render_set: RenderSet) -> dict[str, str]:
    """Write a render set into ``directory`` (each file atomically); returns {key: file name}.

    The files and their contents are those of :func:`garverse.io.render_view.write_render_view`
    (names in :data:`garverse.io.layout.RENDER_SET_FILES`; docs/data_contract.md).
    """
    return write_render_view(directory, to_render_view(render_set))
