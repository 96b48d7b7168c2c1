"""What the trainers that learn from a synthesis's fine samples share: opening the synthesis,
walking a split's items and their cropped render views, and rebuilding an item's posed coarse
garment M_P (the coarse level the fine networks condition on).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Iterator, Literal, Sequence

import torch

from garverse.core.mesh import TriMesh
from garverse.io.render_view import RenderView, read_render_view
from garverse.io.synth_items import FineItem, SynthIndex, read_synth_index
from garverse.models.coarse import CropBox, crop_box

log = logging.getLogger(__name__)


def open_synthesis(data_dir: str | os.PathLike, categories: Sequence[str] = ()) -> tuple[SynthIndex, tuple[str, ...]]:
    """(the synthesis's index, the categories to train: ``categories`` or all of its own);
    ``ValueError`` naming the directory when it is missing or lacks a category."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"{data_dir}: no such synthesis directory")
    index = read_synth_index(data_dir)
    chosen = tuple(categories) or tuple(index.categories)
    missing = sorted(set(chosen) - set(index.categories))
    if missing:
        raise ValueError(f"{data_dir}: the synthesis has no {', '.join(missing)} "
                         f"(it has {', '.join(index.categories)})")
    return index, chosen


def split_items(index: SynthIndex, split: Literal["train", "test"],
                categories: Sequence[str] | None = None) -> Iterator[tuple[str, int, Path, FineItem]]:
    """(category, index, item directory, item) of every fine item of ``split``, category by category."""
    for cat in categories if categories is not None else index.categories:
        for i in getattr(index.split[cat], split):
            yield cat, i, index.item_dir("fine", cat, i), index.read_item("fine", cat, i)


def cropped_views(item_dir: Path, views: Sequence[str], crop_margin: float) -> Iterator[tuple[str, RenderView, CropBox]]:
    """(view name, view, crop box around its amodal mask) of an item's views; a view with an empty
    amodal mask (the garment left the frame) is logged and skipped."""
    for v in views:
        view = read_render_view(item_dir / v)
        try:
            box = crop_box(view.mask_amodal, crop_margin)
        except ValueError:
            log.warning("%s: empty amodal mask, view skipped", item_dir / v)
            continue
        yield v, view, box


class BodyCache:
    """Rebuilt bodies (rest context, bone transforms), keyed by the exact body parameters: the fine
    items drawing one deformation item share its body, ~1 s to rebuild."""

    def __init__(self) -> None:
        self._cache: dict[bytes, tuple] = {}

    def get(self, item: FineItem) -> tuple:
        from garverse.body.anny_body import get_body
        from garverse.garment.bodyfit import body_context

        b = item.body
        key = b.phenotypes.numpy().tobytes() + b.pose_rotvec.numpy().tobytes() + b.translation.numpy().tobytes()
        if key not in self._cache:
            ctx = body_context(b.phenotypes[0].double().numpy())
            with torch.no_grad():
                bone_t = get_body().forward(b).bone_transforms[0]
            self._cache[key] = (ctx, bone_t)
        return self._cache[key]


def posed_coarse_garment(item: FineItem, smooth_iterations: int, bodies: BodyCache | None = None) -> TriMesh:
    """M_P of a fine item: its T-posed coarse garment M_C carried to its body and posed by the
    transferred skinning (Eqs. 7-10, no deformation offsets), pushed out of the posed body; world
    frame, metres, M_C's topology. The fine networks are trained conditioned on it."""
    from garverse.garment.posing import pose_garment, resolve_collisions

    ctx, bone_t = (bodies or BodyCache()).get(item)
    m_c = item.garment_coarse_tpose
    posed = pose_garment(m_c.vertices, m_c.faces, ctx, bone_t, None, smooth_iterations)
    return TriMesh(resolve_collisions(posed, item.body_posed.vertices, item.body_posed.faces), m_c.faces)
