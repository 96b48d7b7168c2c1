"""Contact sheets (PNG) of each database per category, for a person to check a synthesis run."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.garment.bodyfit import mean_body_context
from garverse.io.layout import (DEFORMATION_FILES, DETAIL_FILES, FINE_FILES, ITEM_RECORD, MANIFEST, RENDER_SET_FILES,
                                RENDERS_DIR, STYLE_FILES, item_dir)
from garverse.io.manifest import ManifestError, read_manifest
from garverse.io.mesh_io import read_mesh
from garverse.synth.config import DATABASES

logger = logging.getLogger(__name__)

SKIN = (0.82, 0.70, 0.60)
COLOURS = {"style": (0.30, 0.45, 0.85), "detail": (0.30, 0.70, 0.45),
           "deformation": (0.90, 0.50, 0.25), "fine": (0.85, 0.30, 0.55)}


def _tiles(root: Path, db: str, category: str, index: int, size: int) -> tuple[list[np.ndarray], list[str]]:
    from PIL import Image

    from garverse.render.preview import render_mesh_thumbnail

    d = item_dir(root, db, category, index)
    mean = mean_body_context()
    rest_body = TriMesh(mean.vertices_rest, mean.faces)
    col = COLOURS[db]
    name = f"{category} {index}"
    if db == "style":
        g = read_mesh(d / STYLE_FILES.garment)
        return ([render_mesh_thumbnail([(rest_body, SKIN), (g, col)], "front", size),
                 render_mesh_thumbnail([(rest_body, SKIN), (g, col)], "left", size)],
                [f"{name} front", f"{name} side"])
    if db == "detail":
        lc, lf = read_mesh(d / DETAIL_FILES.coarse), read_mesh(d / DETAIL_FILES.fine)
        return ([render_mesh_thumbnail([(lc, col)], "three_quarter", size),
                 render_mesh_thumbnail([(lf, col)], "three_quarter", size)], [f"{name} L_C", f"{name} L_F"])
    if db == "deformation":
        body = read_mesh(d / DEFORMATION_FILES.body_posed)
        dt, df = read_mesh(d / DEFORMATION_FILES.rest), read_mesh(d / DEFORMATION_FILES.posed)
        return ([render_mesh_thumbnail([(dt, col)], "front", size),
                 render_mesh_thumbnail([(body, SKIN), (df, col)], "front", size)], [f"{name} D_T", f"{name} D_F"])
    body = read_mesh(d / FINE_FILES.body_posed)
    g = read_mesh(d / FINE_FILES.garment_posed)
    tiles = [render_mesh_thumbnail([(body, SKIN), (g, col)], "three_quarter", size)]
    labels = [f"{name} M_D"]
    for img in sorted((d / RENDERS_DIR).glob(f"view_*/{RENDER_SET_FILES.image}"))[:1]:
        tiles.append(np.asarray(Image.open(img).convert("RGB").resize((size, size))))
        labels.append(f"{name} image")
    for img in sorted((d / RENDERS_DIR).glob(f"view_*/{RENDER_SET_FILES.normals_garment_front}"))[:1]:
        tiles.append(np.asarray(Image.open(img).convert("RGB").resize((size, size))))
        labels.append(f"{name} normals")
    return tiles, labels


def write_preview(root: str | Path, out_dir: str | Path | None = None, max_items: int = 8, size: int = 192) -> list[Path]:
    """One sheet per (database, category) present in the synthesis at ``root``; returns the paths."""
    from garverse.render.preview import contact_sheet, save_png

    root = Path(root)
    if not (root / MANIFEST).is_file():
        raise ManifestError(f"{root} holds no synthesis (no {MANIFEST})")
    manifest = read_manifest(root / MANIFEST)
    out = Path(out_dir) if out_dir is not None else root / "preview"
    written = []
    for db in DATABASES:
        for cat in manifest["config"]["categories"]:
            done = sorted(p for p in (root / db / cat).glob("[0-9]*") if (p / ITEM_RECORD).is_file())
            if not done:
                continue
            tiles, labels = [], []
            for p in done[:max_items]:
                t, lab = _tiles(root, db, cat, int(p.name), size)
                tiles += t
                labels += lab
            path = out / f"{db}_{cat}.png"
            save_png(path, contact_sheet(tiles, labels, cols=6 if db == "fine" else 4))
            written.append(path)
            logger.info("wrote %s", path)
    return written
