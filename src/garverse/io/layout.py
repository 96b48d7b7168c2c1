"""Where every file of the data contract lives: the one place its names are written.

Writers (``synth.items``, ``render.views.save_render_set``, ``recon.body_stage``) and readers
(:mod:`garverse.io.records`, :mod:`garverse.io.render_view`, :mod:`garverse.io.body_output`) take
file names from here only. Paths are relative (to a synthesis root, an item directory, a render
view directory or a body output directory); frames, units and contents are in docs/data_contract.md.

Each layout is a frozen dataclass of file names whose defaults are the names: ``STYLE_FILES.garment``
is ``"garment.ply"``; :meth:`as_dict` gives the ``{key: name}`` mapping item records store.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

#: Synthesis databases in the order they are built (an item reads items of earlier ones only);
#: each is a directory ``<root>/<database>/`` (paper §3.1 and the fine dataset).
DATABASES: tuple[str, ...] = ("style", "detail", "deformation", "fine")
#: Stage manifest at the top of every stage directory (and of each synthesis database).
MANIFEST = "manifest.json"
#: Per-item record of a synthesis item, written last (its presence marks the item complete).
ITEM_RECORD = "item.json"
#: Synthesis sub-directory of the PCA garment models, one ``<category>.npz`` each.
PCA_DIR = "pca"
#: Fine-item sub-directory holding one directory per rendered view.
RENDERS_DIR = "renders"


class _Files:
    def as_dict(self) -> dict[str, str]:
        """{key: file name}, in field order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class StyleFiles(_Files):
    """Garment Style database item (paper §3.1, S)."""

    garment: str = "garment.ply"
    program: str = "program.ply"


@dataclass(frozen=True)
class DetailFiles(_Files):
    """Local Detail database item (L_C, L_F)."""

    coarse: str = "coarse.ply"
    fine: str = "fine.ply"


@dataclass(frozen=True)
class DeformationFiles(_Files):
    """Garment Deformation database item (D_T, D_F, the posed body and its parameters)."""

    rest: str = "rest.ply"
    posed: str = "posed.ply"
    body_posed: str = "body_posed.ply"
    body: str = "body.json"


@dataclass(frozen=True)
class FineFiles(_Files):
    """Fine dataset item (M_D, M_C, M_L, body); other garments and views are numbered (methods)."""

    garment_posed: str = "garment_posed.ply"
    garment_coarse_tpose: str = "garment_coarse_tpose.ply"
    garment_fine_tpose: str = "garment_fine_tpose.ply"
    body_posed: str = "body_posed.ply"
    body: str = "body.json"

    @staticmethod
    def other(j: int) -> str:
        """File of the ``j``-th other garment worn with the target (label 3 + j in the renders)."""
        return f"other_{j}.ply"

    @staticmethod
    def view(v: int) -> str:
        """Directory of rendered view ``v``, relative to the item directory."""
        return f"{RENDERS_DIR}/view_{v:02d}"


@dataclass(frozen=True)
class RenderSetFiles(_Files):
    """One rendered view (``renders/view_XX``), written by ``render.views.save_render_set``."""

    image: str = "image.png"
    normals_full: str = "normals_full.png"
    normals_garment_front: str = "normals_garment_front.png"
    normals_garment_back: str = "normals_garment_back.png"
    mask_visible: str = "mask_visible.png"
    mask_amodal: str = "mask_amodal.png"
    labels: str = "labels.png"
    arrays: str = "maps.npz"
    meta: str = "render.json"


#: Names of the six garment masks of a body output (``masks/<name>.png``).
GARMENT_MASK_NAMES: tuple[str, ...] = ("upper_visible", "upper_amodal", "lower_visible", "lower_amodal",
                                       "full_visible", "full_amodal")


@dataclass(frozen=True)
class BodyOutputFiles(_Files):
    """A ``garverse body PHOTO --out DIR`` directory."""

    body: str = "body.ply"
    params: str = "params.json"
    camera: str = "camera.json"
    person_mask: str = "person_mask.png"
    garment_labels: str = "masks.png"
    masks_dir: str = "masks"
    overlay: str = "overlay.png"
    report: str = "report.json"
    manifest: str = MANIFEST

    parser_labels: str = "masks/parser_labels.png"
    """The garment parser's label map (values index ``report.json`` ``parser.classes``); absent
    on the GrabCut path."""
    parser_colour: str = "masks/parser.png"
    """The same label map in colour, with its legend (for people)."""

    def mask(self, name: str) -> str:
        """File of garment mask ``name`` (one of :data:`GARMENT_MASK_NAMES`)."""
        if name not in GARMENT_MASK_NAMES:
            raise ValueError(f"unknown garment mask {name!r} (expected one of {GARMENT_MASK_NAMES})")
        return f"{self.masks_dir}/{name}.png"

    def garment_mask(self, category: str, kind: str) -> str:
        """File of one found garment's mask: ``masks/<category>_<kind>.png``, kind "visible" or
        "amodal" (the garments are listed in ``report.json`` ``garments``)."""
        from garverse.core.categories import validate_category

        if kind not in ("visible", "amodal"):
            raise ValueError(f"unknown garment mask kind {kind!r} (expected 'visible' or 'amodal')")
        return f"{self.masks_dir}/{validate_category(category)}_{kind}.png"


@dataclass(frozen=True)
class ReconstructionFiles(_Files):
    """One person's ``garverse reconstruct`` output (docs/reconstruction.md); per-garment files are
    named by :meth:`garment` from the garment's category."""

    body_glb: str = "body.glb"
    overlay: str = "overlay.png"
    views: str = "views.png"
    report: str = "report.json"

    @staticmethod
    def garment(category: str, kind: str) -> str:
        """``<category>.ply`` / ``.obj`` / ``.glb`` (kind "ply", "obj", "glb"),
        ``<category>_silhouette.png`` (kind "silhouette") or, when the fine level ran, the coarse
        garment it started from, ``<category>_coarse.ply`` (kind "coarse_ply")."""
        if kind == "silhouette":
            return f"{category}_silhouette.png"
        if kind == "coarse_ply":
            return f"{category}_coarse.ply"
        if kind not in ("ply", "obj", "glb"):
            raise ValueError(f"unknown garment file kind {kind!r}")
        return f"{category}.{kind}"


STYLE_FILES = StyleFiles()
DETAIL_FILES = DetailFiles()
DEFORMATION_FILES = DeformationFiles()
FINE_FILES = FineFiles()
RENDER_SET_FILES = RenderSetFiles()
BODY_OUTPUT_FILES = BodyOutputFiles()
RECONSTRUCTION_FILES = ReconstructionFiles()


def item_dir(root: str | os.PathLike, database: str, category: str, index: int) -> Path:
    """``<root>/<database>/<category>/<index:05d>``: one synthesis item."""
    return Path(root) / database / category / f"{index:05d}"


def database_manifest(database: str) -> str:
    """Manifest of one synthesis database, relative to the synthesis root."""
    return f"{database}/{MANIFEST}"


def pca_file(category: str) -> str:
    """PCA garment model of ``category``, relative to the synthesis root."""
    return f"{PCA_DIR}/{category}.npz"
