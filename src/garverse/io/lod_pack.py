"""Compact storage of the simulated LOD databases (a *pack*): template-topology vertex offsets.

The three basic databases (Garment Style, Local Detail, Garment Deformation; paper §3.1) cost
1-2.5 minutes of one core per item to simulate, the fine samples composed from them a few seconds.
A pack keeps the simulated items small enough to commit, so the fine dataset can be regenerated
from them in one command (``garverse synth --preset train``). Layout of a pack directory::

    PACK/manifest.json        format, quantum, the synthesis config, per category: counts, file, sha256
    PACK/<category>.npz       one uint8 array per mesh: ``<database>/<index:05d>/<role>``
    PACK/<category>.json      the items' records (item.json) and, for deformation items, body.json

Each mesh is stored as its offset from a *reference* mesh of the same topology (the template, or
an item it was made from; :mod:`garverse.synth.pack` chooses), quantised to ``quantum_m``
(0.05 mm by default, so the error is <= 0.025 mm per coordinate), delta-coded along the vertex
order per coordinate, byte-shuffled and zlib-compressed: neighbouring lattice vertices move alike,
so the differences are small and compress to about a quarter of float32.

Why written here: no maintained library does lossy quantised mesh-offset coding without extra
dependencies (Draco has no maintained wheel for this Python), and this is 40 lines of numpy.
Loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import os
import zlib
from pathlib import Path

import numpy as np

#: Version of the pack layout (``manifest.json`` ``pack_format``).
PACK_FORMAT = 1
#: Default quantisation step of the offsets [m].
QUANTUM_M = 5.0e-5
PACK_MANIFEST = "manifest.json"


class PackError(ValueError):
    """A pack that cannot be written or read (out-of-range offset, corrupt or mismatched data)."""


def mesh_key(database: str, index: int, role: str) -> str:
    """The array name of one mesh in a category's npz."""
    return f"{database}/{int(index):05d}/{role}"


def encode_offsets(vertices: np.ndarray, reference: np.ndarray, quantum_m: float = QUANTUM_M) -> np.ndarray:
    """(V, 3) vertices as a uint8 blob of their quantised offsets from ``reference`` (V, 3).

    Raises :class:`PackError` when an offset exceeds the int16 range (+-1.638 m at 0.05 mm)."""
    v, r = np.asarray(vertices, np.float64), np.asarray(reference, np.float64)
    if v.shape != r.shape or v.ndim != 2 or v.shape[1] != 3:
        raise PackError(f"vertices {v.shape} and reference {r.shape} must both be (V, 3)")
    if not np.isfinite(v).all():
        raise PackError("vertices are not finite")
    q = np.round((v - r) / quantum_m).astype(np.int64)
    if np.abs(q).max(initial=0) > np.iinfo(np.int16).max:
        raise PackError(f"offset {np.abs(v - r).max():.3f} m beyond the int16 range at {quantum_m} m")
    d = np.diff(q.T, axis=1, prepend=0)  # (3, V): per-coordinate differences along the vertex order
    width = 2 if np.abs(d).max(initial=0) <= np.iinfo(np.int16).max else 4
    d = np.ascontiguousarray(d.astype(np.int16 if width == 2 else np.int32))
    shuffled = d.view(np.uint8).reshape(3, -1, width).transpose(2, 0, 1)  # low bytes, then high bytes
    header = np.array([width], np.uint8).tobytes() + np.array([len(v)], np.uint32).tobytes()
    return np.frombuffer(header + zlib.compress(shuffled.tobytes(), 9), np.uint8)


def decode_offsets(blob: np.ndarray, reference: np.ndarray, quantum_m: float = QUANTUM_M) -> np.ndarray:
    """Inverse of :func:`encode_offsets`: (V, 3) float64 vertices."""
    raw = np.asarray(blob, np.uint8).tobytes()
    if len(raw) < 5:
        raise PackError("mesh blob too short")
    width, n = raw[0], int(np.frombuffer(raw[1:5], np.uint32)[0])
    r = np.asarray(reference, np.float64)
    if width not in (2, 4) or n != len(r):
        raise PackError(f"mesh blob of {n} vertices (width {width}) does not match a reference of {len(r)}")
    try:
        data = np.frombuffer(zlib.decompress(raw[5:]), np.uint8)
    except zlib.error as exc:
        raise PackError(f"corrupt mesh blob: {exc}") from exc
    if data.size != 3 * n * width:
        raise PackError("corrupt mesh blob: wrong size")
    d = data.reshape(width, 3, n).transpose(1, 2, 0).copy().view(np.int16 if width == 2 else np.int32)[..., 0]
    q = np.cumsum(d.astype(np.int64), axis=1).T
    return r + q * quantum_m


def write_category_npz(path: str | os.PathLike, blobs: dict[str, np.ndarray]) -> None:
    """Write a category's mesh blobs as an npz (stored, not deflated: the blobs are compressed
    already), atomically and byte-for-byte reproducible: entries in sorted order with a fixed
    timestamp (``np.savez`` stamps the current time), so re-packing unchanged items gives the same
    file and version control stores it once."""
    import io
    import zipfile

    from garverse.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
            for name in sorted(blobs):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(blobs[name]), allow_pickle=False)
                zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue())


def read_category_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise PackError(f"{path}: pack file missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise PackError(f"{path}: not a pack file: {exc}") from exc


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
