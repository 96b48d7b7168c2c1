"""Typed records of a synthesis (``garverse synth``) and their writers and readers.

One record per database item (paper §3.1): :class:`StyleItem` (S), :class:`DetailItem` (L_C, L_F),
:class:`DeformationItem` (D_T, D_F), :class:`FineItem` (M_D, M_C, M_L), and the run's
:class:`SynthIndex` (counts, train/test split). Every mesh is in the world frame of
docs/conventions.md (metres, Z up, subject faces -Y) with its category's template topology and
vertex order. Writers write an item's data files, then its ``item.json`` (last: its presence marks
the item complete); ``synth.items`` calls them inside an atomic directory. Readers raise
:class:`garverse.io.records.RecordReadError` naming the missing or corrupt file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from garverse.core.body import BodyParams
from garverse.core.mesh import TriMesh
from garverse.io.atomic import write_json
from garverse.io.layout import (DATABASES, DEFORMATION_FILES, DETAIL_FILES, FINE_FILES, ITEM_RECORD,
                                MANIFEST, RENDER_SET_FILES, STYLE_FILES, item_dir)
from garverse.io.mesh_io import write_mesh
from garverse.io.records import (RecordReadError, read_body_params_file, read_json_file,
                                 read_mesh_file, require_key)

@dataclass(frozen=True, eq=False)
class StyleItem:
    """Garment Style database item: a sampled style, its garment program and the draped garment.

    Attributes:
        category, index: which item.
        garment: S, the program output draped on the static mean body (rest pose); world, metres.
        program: the garment program's output before draping; world, metres.
        style: the sampled style vector, ``{parameter: value}`` in ``garment.style`` order and units
            (docs/dataset.md, "Style spaces").
    """

    category: str
    index: int
    garment: TriMesh
    program: TriMesh
    style: Mapping[str, float]


@dataclass(frozen=True, eq=False)
class DetailItem:
    """Local Detail database pair: L_F (wrinkled by simulation) and L_C (its Taubin-smoothed copy),
    world frame on the mean rest body, metres; L_F - L_C holds only the folds (paper Eq. 1)."""

    category: str
    index: int
    coarse: TriMesh
    """L_C."""
    fine: TriMesh
    """L_F."""
    source_style: int
    """Index of the style item that was wrinkled."""


@dataclass(frozen=True, eq=False)
class DeformationItem:
    """Garment Deformation database pair on a sampled body.

    Attributes:
        rest: D_T, the style garment carried to the shaped body in the rest pose; world, metres.
        posed: D_F, D_T simulated while the body moved to its pose; world, metres.
        body_posed: the posed anny body mesh; world, metres.
        body: the body's BodyParams (B = 1; translation 0).
        pose_kind: the pose sampler's kind (``garverse.body.poses.POSE_KINDS``).
        source_style: index of the style item carried to the body.
    """

    category: str
    index: int
    rest: TriMesh
    posed: TriMesh
    body_posed: TriMesh
    body: BodyParams
    pose_kind: str
    source_style: int


@dataclass(frozen=True)
class FineSources:
    """Database items a fine garment was composed from (docs/dataset.md, "Fine composition")."""

    style: tuple[int, ...]
    """Style items mixed into M_C."""
    style_weights: tuple[float, ...]
    """Their convex weights (sum 1)."""
    detail: int
    deformation: int


@dataclass(frozen=True, eq=False)
class FineItem:
    """Fine dataset sample (paper Eqs. 1-3, 7-10) with its rendered views.

    Attributes:
        garment_posed: M_D, the fine garment on the posed body; world, metres.
        garment_coarse_tpose: M_C, the coarse garment (interpolated styles) in the rest pose.
        garment_fine_tpose: M_L = M_C + L_F - L_C, rest pose.
        body_posed: the posed body mesh; world, metres.
        body: BodyParams (B = 1) of that body.
        pose_kind: the pose sampler's kind.
        others: other garments worn with the target (render labels 3, 4, ...); world, metres.
        style: M_C's style vector (the sources' style vectors mixed with the same weights).
        sources: the database items it was composed from.
        views: render-view directories relative to the item directory (``renders/view_XX``); read
            one with :func:`garverse.io.render_view.read_render_view`.
    """

    category: str
    index: int
    garment_posed: TriMesh
    garment_coarse_tpose: TriMesh
    garment_fine_tpose: TriMesh
    body_posed: TriMesh
    body: BodyParams
    pose_kind: str
    others: tuple[TriMesh, ...]
    style: Mapping[str, float]
    sources: FineSources
    views: tuple[str, ...] = ()


def _write_record(directory: Path, database: str, category: str, index: int, body: dict,
                  files: dict, extra: Mapping) -> dict:
    record = {"database": database, "category": category, "index": index, **dict(extra or {}), **body,
              "files": files}
    write_json(directory / ITEM_RECORD, record)
    return record


def _body_json(params: BodyParams, pose_kind: str) -> dict:
    return {**params.to_dict(), "pose_kind": pose_kind}


def write_style_item(directory: str | os.PathLike, item: StyleItem, extra: Mapping | None = None) -> dict:
    """Write ``item`` into ``directory``; ``extra``: further JSON-able record fields (seeds, simulation
    statistics, timings). Returns the item record (``item.json``)."""
    d, f = Path(directory), STYLE_FILES
    write_mesh(d / f.garment, item.garment)
    write_mesh(d / f.program, item.program)
    return _write_record(d, "style", item.category, item.index, {"style": dict(item.style)}, f.as_dict(), extra)


def write_detail_item(directory: str | os.PathLike, item: DetailItem, extra: Mapping | None = None) -> dict:
    """Write ``item`` (see :func:`write_style_item`)."""
    d, f = Path(directory), DETAIL_FILES
    write_mesh(d / f.coarse, item.coarse)
    write_mesh(d / f.fine, item.fine)
    return _write_record(d, "detail", item.category, item.index, {"source_style": item.source_style},
                         f.as_dict(), extra)


def write_deformation_item(directory: str | os.PathLike, item: DeformationItem, extra: Mapping | None = None) -> dict:
    """Write ``item`` (see :func:`write_style_item`)."""
    d, f = Path(directory), DEFORMATION_FILES
    write_mesh(d / f.rest, item.rest)
    write_mesh(d / f.posed, item.posed)
    write_mesh(d / f.body_posed, item.body_posed)
    write_json(d / f.body, _body_json(item.body, item.pose_kind))
    body = {"source_style": item.source_style, "pose_kind": item.pose_kind,
            "phenotypes": item.body.phenotypes[0].double().tolist()}
    return _write_record(d, "deformation", item.category, item.index, body, f.as_dict(), extra)


def write_fine_item(directory: str | os.PathLike, item: FineItem, extra: Mapping | None = None) -> dict:
    """Write ``item``'s meshes and body, then its record. The views named in ``item.views`` must
    already be in ``directory`` (``render.views.save_render_set``); a missing one raises."""
    d, f = Path(directory), FINE_FILES
    for v in item.views:
        if not (d / v / RENDER_SET_FILES.meta).is_file():
            raise FileNotFoundError(f"{d / v}: view listed in the fine item but not written")
    write_mesh(d / f.garment_posed, item.garment_posed)
    write_mesh(d / f.garment_coarse_tpose, item.garment_coarse_tpose)
    write_mesh(d / f.garment_fine_tpose, item.garment_fine_tpose)
    write_mesh(d / f.body_posed, item.body_posed)
    others = [f.other(j) for j in range(len(item.others))]
    for name, mesh in zip(others, item.others):
        write_mesh(d / name, mesh)
    write_json(d / f.body, _body_json(item.body, item.pose_kind))
    s = item.sources
    body = {"sources": {"style": list(s.style), "style_weights": list(s.style_weights), "detail": s.detail,
                        "deformation": s.deformation},
            "style": dict(item.style), "pose_kind": item.pose_kind,
            "phenotypes": item.body.phenotypes[0].double().tolist(),
            "renders": [{"dir": v, "files": RENDER_SET_FILES.as_dict()} for v in item.views]}
    return _write_record(d, "fine", item.category, item.index, body, {**f.as_dict(), "others": others}, extra)


def read_item_record(directory: str | os.PathLike, database: str | None = None) -> dict:
    """The ``item.json`` of an item directory (checked to belong to ``database`` when given)."""
    path = Path(directory) / ITEM_RECORD
    rec = read_json_file(path)
    for key in ("database", "category", "index"):
        require_key(path, rec, key)
    if database is not None and rec["database"] != database:
        raise RecordReadError(f"{path}: a {rec['database']!r} item, expected {database!r}")
    return rec


def _same_topology(directory: Path, names: tuple[str, ...], meshes: tuple[TriMesh, ...]) -> None:
    for name, m in zip(names[1:], meshes[1:]):
        if m.num_vertices != meshes[0].num_vertices or not np.array_equal(m.faces, meshes[0].faces):
            raise RecordReadError(f"{directory / name}: topology differs from {directory / names[0]}")


def _style_vector(path: Path, rec: dict) -> dict[str, float]:
    return {str(k): float(v) for k, v in require_key(path, rec, "style").items()}


def read_style_item(directory: str | os.PathLike) -> StyleItem:
    d, f = Path(directory), STYLE_FILES
    rec = read_item_record(d, "style")
    garment, program = read_mesh_file(d / f.garment), read_mesh_file(d / f.program)
    _same_topology(d, (f.garment, f.program), (garment, program))
    return StyleItem(rec["category"], int(rec["index"]), garment, program, _style_vector(d / ITEM_RECORD, rec))


def read_detail_item(directory: str | os.PathLike) -> DetailItem:
    d, f = Path(directory), DETAIL_FILES
    rec = read_item_record(d, "detail")
    coarse, fine = read_mesh_file(d / f.coarse), read_mesh_file(d / f.fine)
    _same_topology(d, (f.coarse, f.fine), (coarse, fine))
    return DetailItem(rec["category"], int(rec["index"]), coarse, fine,
                      int(require_key(d / ITEM_RECORD, rec, "source_style")))


def read_deformation_item(directory: str | os.PathLike) -> DeformationItem:
    d, f = Path(directory), DEFORMATION_FILES
    rec = read_item_record(d, "deformation")
    rest, posed = read_mesh_file(d / f.rest), read_mesh_file(d / f.posed)
    _same_topology(d, (f.rest, f.posed), (rest, posed))
    params, body_json = read_body_params_file(d / f.body)
    return DeformationItem(rec["category"], int(rec["index"]), rest, posed, read_mesh_file(d / f.body_posed),
                           params, str(require_key(d / f.body, body_json, "pose_kind")),
                           int(require_key(d / ITEM_RECORD, rec, "source_style")))


def read_fine_item(directory: str | os.PathLike) -> FineItem:
    d, f = Path(directory), FINE_FILES
    path = d / ITEM_RECORD
    rec = read_item_record(d, "fine")
    names = (f.garment_posed, f.garment_coarse_tpose, f.garment_fine_tpose)
    meshes = tuple(read_mesh_file(d / n) for n in names)
    _same_topology(d, names, meshes)
    params, body_json = read_body_params_file(d / f.body)
    others = tuple(read_mesh_file(d / n) for n in require_key(path, require_key(path, rec, "files"), "others"))
    src = require_key(path, rec, "sources")
    try:
        sources = FineSources(tuple(int(i) for i in src["style"]), tuple(float(w) for w in src["style_weights"]),
                              int(src["detail"]), int(src["deformation"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordReadError(f"{path}: malformed 'sources': {exc!r}") from exc
    views = tuple(str(r["dir"]) for r in require_key(path, rec, "renders"))
    for v in views:
        if not (d / v).is_dir():
            raise RecordReadError(f"{d / v}: render view listed in {path} is missing")
    return FineItem(rec["category"], int(rec["index"]), *meshes, read_mesh_file(d / f.body_posed), params,
                    str(require_key(d / f.body, body_json, "pose_kind")), others, _style_vector(path, rec),
                    sources, views)


#: Reader of each database's items.
ITEM_READERS = {"style": read_style_item, "detail": read_detail_item, "deformation": read_deformation_item,
                "fine": read_fine_item}


@dataclass(frozen=True)
class Split:
    """Train / test fine-sample indices of one category (disjoint, together all fine samples)."""

    train: tuple[int, ...]
    test: tuple[int, ...]


@dataclass(frozen=True)
class SynthIndex:
    """What a synthesis root holds, from its ``manifest.json``.

    Attributes:
        root: the synthesis directory.
        categories: garment categories synthesised.
        counts: ``counts[database][category]`` items.
        split: fine-sample split per category.
        config: the resolved ``SynthConfig`` as JSON (``garverse.synth.config.SynthConfig.from_dict``
            rebuilds it where the synth stage may be imported).
    """

    root: Path
    categories: tuple[str, ...]
    counts: Mapping[str, Mapping[str, int]]
    split: Mapping[str, Split]
    config: Mapping

    def item_dir(self, database: str, category: str, index: int) -> Path:
        return item_dir(self.root, database, category, index)

    def read_item(self, database: str, category: str, index: int):
        """The typed record of one item (:data:`ITEM_READERS`)."""
        return ITEM_READERS[database](self.item_dir(database, category, index))


def read_synth_index(root: str | os.PathLike) -> SynthIndex:
    """Index of a finished synthesis at ``root`` (raises :class:`RecordReadError` on a bad manifest)."""
    root = Path(root)
    path = root / MANIFEST
    m = read_json_file(path)
    if m.get("stage") != "synth":
        raise RecordReadError(f"{path}: not a synth manifest (stage {m.get('stage')!r})")
    try:
        config = m["config"]
        counts = {db: {c: int(n) for c, n in m["databases"][db]["counts"].items()} for db in DATABASES}
        split = {c: Split(tuple(s["train"]), tuple(s["test"])) for c, s in m["split"].items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordReadError(f"{path}: incomplete synth manifest (unfinished run?): {exc!r}") from exc
    return SynthIndex(root, tuple(config["categories"]), counts, split, config)
