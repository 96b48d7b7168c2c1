"""A ``garverse body PHOTO --out DIR`` directory: typed record, writer and reader.

``recon.body_stage.run_body_stage`` builds a :class:`BodyOutput` and writes it with
:func:`write_body_output` and :func:`write_body_report` (last, so that it can time the writing)
inside an atomic directory, then adds ``manifest.json``; reconstruction stages read it with :func:`read_body_output`. File names:
:data:`garverse.io.layout.BODY_OUTPUT_FILES`; docs/data_contract.md lists every file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from garverse.core.body import BodyParams
from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.io.atomic import write_json
from garverse.io.layout import BODY_OUTPUT_FILES, GARMENT_MASK_NAMES
from garverse.io.mesh_io import write_mesh
from garverse.io.records import (RecordReadError, read_body_params_file, read_camera_file, read_json_file,
                                 read_mesh_file, read_png_file, write_png)
from garverse.io.render_view import MASK_PNG_ON

#: Values of the garment label image ``masks.png`` (``vision.masks.LABELS``, visible garments).
GARMENT_LABELS: Mapping[str, int] = {"background": 0, "upper": 1, "lower": 2, "full": 3}


@dataclass(frozen=True, eq=False)
class GarmentMaskImages:
    """The six garment masks, each (H, W) bool in *original* photo pixels: upper / lower / full
    garment x visible (seen in the photo) / amodal (visible + hidden behind arms or the other
    garment). Field names are :data:`garverse.io.layout.GARMENT_MASK_NAMES`."""

    upper_visible: np.ndarray
    upper_amodal: np.ndarray
    lower_visible: np.ndarray
    lower_amodal: np.ndarray
    full_visible: np.ndarray
    full_amodal: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in GARMENT_MASK_NAMES}


@dataclass(frozen=True, eq=False)
class FoundGarment:
    """One garment the parser found: category, confidence and its masks, (H, W) bool each in
    *original* photo pixels (``masks/<category>_visible.png`` / ``_amodal.png``)."""

    category: str
    confidence: float
    visible: np.ndarray
    amodal: np.ndarray


@dataclass(frozen=True, eq=False)
class BodyOutput:
    """What ``garverse body`` found in one photo.

    Attributes:
        body: the fitted anny body, posed; world frame (metres, Z up, docs/conventions.md).
        params: its BodyParams (B = 1).
        camera: the fitting camera expressed in *original* photo pixels (OpenCV pinhole;
            ``camera.project(body.vertices)`` lands on the person in the original photo).
        person_mask: (H, W) bool, the fitted person, original pixels.
        garment_labels: (H, W) uint8 visible garment labels (:data:`GARMENT_LABELS`), original pixels.
        garment_masks: the six visible / amodal garment masks by region, original pixels.
        overlay: (h, w, 3) uint8 diagnostic picture in *processed* pixels (a downscaled copy when the
            photo's longer side exceeded ``BodyStageConfig.max_side_px``).
        report: the JSON report (people found, unseen keypoints and garments, energies, timings);
            diagnostics, documented in docs/body.md.
    """

    body: TriMesh
    params: BodyParams
    camera: PerspectiveCamera
    person_mask: np.ndarray
    garment_labels: np.ndarray
    garment_masks: GarmentMaskImages
    overlay: np.ndarray
    report: Mapping
    garments: tuple[FoundGarment, ...] = ()
    """The parser's garments (inner first), listed in ``report["garments"]``; empty on the GrabCut path."""
    parser_labels: np.ndarray | None = None
    """(H, W) uint8 the parser's label map, original pixels (values: ``report["parser"]["classes"]``)."""
    parser_colour: np.ndarray | None = None
    """(H', W, 3) uint8 the label map in colour with its legend (``masks/parser.png``; not read back)."""

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the original photo."""
        return self.camera.width, self.camera.height


def write_body_output(directory: str | os.PathLike, output: BodyOutput) -> dict[str, str]:
    """Write everything but ``report.json`` (:func:`write_body_report`) and ``manifest.json`` into
    ``directory``, each file atomically (the stage wraps the directory in ``atomic_dir``).
    Returns {key: file name}."""
    d, f = Path(directory), BODY_OUTPUT_FILES
    write_mesh(d / f.body, output.body)
    write_json(d / f.params, output.params.to_dict())
    write_json(d / f.camera, output.camera.to_dict())
    write_png(d / f.person_mask, output.person_mask.astype(np.uint8) * 255)
    write_png(d / f.garment_labels, output.garment_labels.astype(np.uint8))
    for name, m in output.garment_masks.as_dict().items():
        write_png(d / f.mask(name), m.astype(np.uint8) * 255)
    write_png(d / f.overlay, output.overlay)
    names = {**f.as_dict(), **{name: f.mask(name) for name in GARMENT_MASK_NAMES}}
    for g in output.garments:
        for kind in ("visible", "amodal"):
            write_png(d / f.garment_mask(g.category, kind), getattr(g, kind).astype(np.uint8) * 255)
            names[f"{g.category}_{kind}"] = f.garment_mask(g.category, kind)
    if output.parser_labels is not None:
        write_png(d / f.parser_labels, output.parser_labels.astype(np.uint8))
        if output.parser_colour is not None:
            write_png(d / f.parser_colour, output.parser_colour)
        else:
            names.pop("parser_colour")
    else:
        names.pop("parser_labels"), names.pop("parser_colour")
    return names


def write_body_report(directory: str | os.PathLike, report: Mapping) -> None:
    """Write ``report.json`` (JSON-able) into ``directory``, atomically."""
    write_json(Path(directory) / BODY_OUTPUT_FILES.report, dict(report))


def read_body_output(directory: str | os.PathLike) -> BodyOutput:
    """Read a ``garverse body`` directory; raises :class:`~garverse.io.records.RecordReadError`
    naming a missing, corrupt or mis-sized file."""
    d, f = Path(directory), BODY_OUTPUT_FILES
    camera = read_camera_file(d / f.camera)
    hw = (camera.height, camera.width)
    params, _ = read_body_params_file(d / f.params)

    def mask(name: str) -> np.ndarray:
        a = read_png_file(d / name, 1)
        if a.shape != hw:
            raise RecordReadError(f"{d / name}: {a.shape[1]}x{a.shape[0]} px, camera.json says {hw[1]}x{hw[0]}")
        return a

    masks = GarmentMaskImages(**{n: mask(f.mask(n)) >= MASK_PNG_ON for n in GARMENT_MASK_NAMES})
    report = read_json_file(d / f.report)
    garments = []
    for g in report.get("garments", []):
        try:
            cat, conf = str(g["category"]), float(g["confidence"])
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordReadError(f"{d / f.report}: malformed garments entry {g!r}") from exc
        garments.append(FoundGarment(cat, conf, mask(f.garment_mask(cat, "visible")) >= MASK_PNG_ON,
                                     mask(f.garment_mask(cat, "amodal")) >= MASK_PNG_ON))
    parser_labels = mask(f.parser_labels) if (d / f.parser_labels).is_file() else None
    return BodyOutput(body=read_mesh_file(d / f.body), params=params, camera=camera,
                      person_mask=mask(f.person_mask) >= MASK_PNG_ON, garment_labels=mask(f.garment_labels),
                      garment_masks=masks, overlay=read_png_file(d / f.overlay, 3), report=report,
                      garments=tuple(garments), parser_labels=parser_labels)
