"""Pack a synthesis's simulated databases compactly, and unpack them into a new synthesis.

The Garment Style, Local Detail and Garment Deformation databases (paper §3.1) are the expensive
part of a synthesis (1-2.5 min of one core per item); the fine samples composed from them (Eqs.
1-3, 7-10) and their renders take seconds. :func:`pack_databases` stores a finished run's three
databases as template-topology offsets (:mod:`garverse.io.lod_pack`, ~0.03 MB a mesh); a run given
the pack (``run_synth(..., pack=open_pack(DIR))``, ``garverse synth --pack DIR``) unpacks those
items instead of simulating them and composes the fine samples as usual, so the shipped estimators'
training data is regenerated in one command (``garverse synth --preset train``, from ``data/lod``).

References (the mesh each offset is taken from; each is the *decoded* mesh, so quantisation errors
do not add up along the chain):

==============  =====================  ================================
database        mesh                   reference
==============  =====================  ================================
style           program                none (absolute positions)
style           garment (S)            the item's program
detail          coarse (L_C), fine     the source style garment
deformation     rest (D_T)             the source style garment
deformation     posed (D_F)            the item's D_T
==============  =====================  ================================

The posed body of a deformation item is not stored: it is the anny body of its ``body.json``. A
pack depends on nothing else: not on the shipped templates' geometry (which may change), only on the
categories' topology (checked: a pack of another topology is refused).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.io.atomic import atomic_dir, write_json
from garverse.io.config_dict import dataclass_to_dict
from garverse.io.layout import DEFORMATION_FILES, MANIFEST, database_manifest, item_dir
from garverse.io.lod_pack import (PACK_FORMAT, PACK_MANIFEST, QUANTUM_M, PackError, decode_offsets,
                                  encode_offsets, file_sha256, mesh_key, read_category_npz, write_category_npz)
from garverse.io.records import read_json_file
from garverse.io.synth_items import (DeformationItem, DetailItem, StyleItem, read_item_record, write_deformation_item,
                                     write_detail_item, write_style_item, ITEM_READERS)
from garverse.synth.config import SynthConfig

#: The databases a pack holds, in build order (fine samples are always composed anew).
PACKED_DATABASES = ("style", "detail", "deformation")
#: Config fields the three databases' items depend on: a pack serves a run only if they agree.
DATABASE_FIELDS = ("seed", "drape", "deform", "wrinkle", "phenotypes", "skin_smoothing_iterations",
                   "detail_smoothing_iterations", "pose_keyframes")
#: Record keys the item writers set themselves (the rest of a record is carried over as is).
_WRITER_KEYS = ("database", "category", "index", "files")


def _faces(category: str) -> np.ndarray:
    from garverse.garment.templates import topology

    return topology(category).faces


def _origin(category: str) -> np.ndarray:
    """The style programs' reference: absolute positions (offsets from zero)."""
    from garverse.garment.templates import topology

    return np.zeros((topology(category).num_vertices, 3))


def pack_databases(root: str | os.PathLike, out: str | os.PathLike, categories: tuple[str, ...] | None = None,
                   command: str | None = None, quantum_m: float = QUANTUM_M) -> dict:
    """Pack the finished style / detail / deformation items of the synthesis at ``root`` into ``out``.

    Every item present is packed (a run still simulating can be packed: its finished items are).
    Returns the pack manifest. Each file is written atomically, ``manifest.json`` last.
    """
    root, out = Path(root), Path(out)
    # A finished run's manifest, else (a run still simulating) its style database's: both hold the config.
    manifest_path = root / MANIFEST if (root / MANIFEST).is_file() else root / database_manifest("style")
    config = SynthConfig.from_dict(read_json_file(manifest_path)["config"])
    from garverse.core.categories import CATEGORIES

    # The categories on disk (a run resumed with more categories than it began with has them all).
    cats = tuple(categories or (c for c in CATEGORIES if (root / "style" / c).is_dir()))
    out.mkdir(parents=True, exist_ok=True)
    entries = {}
    for c in cats:
        faces = _faces(c)
        origin = _origin(c)
        blobs, records, bodies = {}, {db: {} for db in PACKED_DATABASES}, {}
        decoded_style = {}
        for db in PACKED_DATABASES:
            for i in range(config.count(db)):
                d = item_dir(root, db, c, i)
                if not (d / "item.json").is_file():
                    continue
                item = ITEM_READERS[db](d)
                for mesh in _meshes(item):
                    if not np.array_equal(mesh.faces, faces):
                        raise PackError(f"{d}: topology differs from the {c} topology")
                records[db][f"{i:05d}"] = read_item_record(d, db)
                if db == "style":
                    prog_blob = encode_offsets(item.program.vertices, origin, quantum_m)
                    prog = decode_offsets(prog_blob, origin, quantum_m)
                    garm_blob = encode_offsets(item.garment.vertices, prog, quantum_m)
                    decoded_style[i] = decode_offsets(garm_blob, prog, quantum_m)
                    blobs[mesh_key(db, i, "program")], blobs[mesh_key(db, i, "garment")] = prog_blob, garm_blob
                    continue
                if item.source_style not in decoded_style:
                    raise PackError(f"{d}: its source style item {item.source_style} is not in the run")
                base = decoded_style[item.source_style]
                if db == "detail":
                    blobs[mesh_key(db, i, "coarse")] = encode_offsets(item.coarse.vertices, base, quantum_m)
                    blobs[mesh_key(db, i, "fine")] = encode_offsets(item.fine.vertices, base, quantum_m)
                else:
                    rest_blob = encode_offsets(item.rest.vertices, base, quantum_m)
                    rest = decode_offsets(rest_blob, base, quantum_m)
                    blobs[mesh_key(db, i, "rest")] = rest_blob
                    blobs[mesh_key(db, i, "posed")] = encode_offsets(item.posed.vertices, rest, quantum_m)
                    bodies[f"{i:05d}"] = read_json_file(d / DEFORMATION_FILES.body)
        npz, side = out / f"{c}.npz", out / f"{c}.json"
        write_category_npz(npz, blobs)
        write_json(side, {"category": c, "records": records, "bodies": bodies})
        entries[c] = {"counts": {db: len(records[db]) for db in PACKED_DATABASES},
                      "meshes": npz.name, "records": side.name,
                      "sha256": {npz.name: file_sha256(npz), side.name: file_sha256(side)},
                      "bytes": npz.stat().st_size + side.stat().st_size}
    manifest = {"pack_format": PACK_FORMAT, "quantum_m": quantum_m, "made_by": command,
                "source": str(root), "config": dataclass_to_dict(config), "categories": entries}
    write_json(out / PACK_MANIFEST, manifest)
    return manifest


def _meshes(item) -> tuple[TriMesh, ...]:
    if isinstance(item, StyleItem):
        return item.garment, item.program
    if isinstance(item, DetailItem):
        return item.coarse, item.fine
    return item.rest, item.posed


@dataclass
class LodPack:
    """An opened pack (:func:`open_pack`); decodes items lazily, per category."""

    path: Path
    manifest: dict
    _blobs: dict = field(default_factory=dict)
    _side: dict = field(default_factory=dict)
    _styles: dict = field(default_factory=dict)

    @property
    def config(self) -> SynthConfig:
        return SynthConfig.from_dict(self.manifest["config"])

    @property
    def quantum_m(self) -> float:
        return float(self.manifest["quantum_m"])

    def categories(self) -> tuple[str, ...]:
        return tuple(self.manifest["categories"])

    def has(self, database: str, category: str, index: int) -> bool:
        entry = self.manifest["categories"].get(category)
        return (database in PACKED_DATABASES and entry is not None
                and f"{int(index):05d}" in self._records(category)[database])

    def check_compatible(self, config: SynthConfig) -> None:
        """Raise :class:`PackError` unless ``config`` makes the same database items as the pack's."""
        mine = self.config
        differ = [f for f in DATABASE_FIELDS if getattr(mine, f) != getattr(config, f)]
        if mine.count("style") != config.count("style"):
            differ.append(f"style count ({mine.count('style')} packed, {config.count('style')} asked)")
        if differ:
            raise PackError(f"{self.path}: packed with another database configuration (differs in {differ})")

    def _records(self, category: str) -> dict:
        return self._load(category)[1]["records"]

    def _load(self, category: str) -> tuple[dict, dict]:
        if category not in self._blobs:
            entry = self.manifest["categories"][category]
            for name in (entry["meshes"], entry["records"]):
                if file_sha256(self.path / name) != entry["sha256"][name]:
                    raise PackError(f"{self.path / name}: checksum differs from the pack manifest (corrupt or "
                                    "edited); restore it from version control")
            self._blobs[category] = read_category_npz(self.path / entry["meshes"])
            self._side[category] = read_json_file(self.path / entry["records"])
        return self._blobs[category], self._side[category]

    def _mesh(self, category: str, database: str, index: int, role: str, reference: np.ndarray) -> np.ndarray:
        blobs, _ = self._load(category)
        key = mesh_key(database, index, role)
        if key not in blobs:
            raise PackError(f"{self.path}: {category} {key} missing")
        return decode_offsets(blobs[key], reference, self.quantum_m)

    def style_garment(self, category: str, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(program, garment) vertices of style item ``index``."""
        if (category, index) not in self._styles:
            prog = self._mesh(category, "style", index, "program", _origin(category))
            self._styles[category, index] = prog, self._mesh(category, "style", index, "garment", prog)
        return self._styles[category, index]

    def unpack(self, database: str, category: str, index: int, root: str | os.PathLike) -> dict:
        """Write item ``index`` of ``database`` into the synthesis at ``root`` (atomically, as the
        simulation would have); returns its record."""
        faces = _faces(category)
        rec = dict(self._records(category)[database][f"{int(index):05d}"])
        extra = {k: v for k, v in rec.items() if k not in _WRITER_KEYS}
        target = item_dir(root, database, category, index)
        if database == "style":
            prog, garm = self.style_garment(category, index)
            item = StyleItem(category, index, TriMesh(garm, faces), TriMesh(prog, faces),
                             {str(k): float(v) for k, v in rec["style"].items()})
            with atomic_dir(target) as tmp:
                return write_style_item(tmp, item, extra)
        src = int(rec["source_style"])
        base = self.style_garment(category, src)[1]
        if database == "detail":
            item = DetailItem(category, index, TriMesh(self._mesh(category, database, index, "coarse", base), faces),
                              TriMesh(self._mesh(category, database, index, "fine", base), faces), src)
            with atomic_dir(target) as tmp:
                return write_detail_item(tmp, item, extra)
        from garverse.body.anny_body import get_body
        from garverse.core.body import BodyParams
        import torch

        body_json = self._load(category)[1]["bodies"][f"{int(index):05d}"]
        params = BodyParams.from_dict(body_json)
        body = get_body()
        with torch.no_grad():
            state = body.forward(params)
        rest = self._mesh(category, database, index, "rest", base)
        posed = self._mesh(category, database, index, "posed", rest)
        item = DeformationItem(category, index, TriMesh(rest, faces), TriMesh(posed, faces),
                               TriMesh(state.vertices_posed[0].double().numpy(), body.faces),
                               params, str(body_json["pose_kind"]), src)
        with atomic_dir(target) as tmp:
            return write_deformation_item(tmp, item, extra)


def open_pack(path: str | os.PathLike) -> LodPack:
    """Open the pack at ``path`` (raises :class:`PackError` when it is missing or of another format)."""
    path = Path(path)
    m = path / PACK_MANIFEST
    if not m.is_file():
        raise PackError(f"{path}: no pack here ({PACK_MANIFEST} missing)")
    manifest = json.loads(m.read_text())
    if manifest.get("pack_format") != PACK_FORMAT:
        raise PackError(f"{m}: pack format {manifest.get('pack_format')!r}, this version reads {PACK_FORMAT}")
    return LodPack(path, manifest)


def default_pack_dir() -> Path | None:
    """The repository's committed pack (``data/lod`` beside ``src/``), or None outside a checkout."""
    p = Path(__file__).resolve().parents[3] / "data" / "lod"
    return p if (p / PACK_MANIFEST).is_file() else None
