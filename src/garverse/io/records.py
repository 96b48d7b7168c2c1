"""Reading the files of the data contract with one error type that names the file.

The typed records themselves live beside their writers and readers:
:mod:`garverse.io.synth_items` (style / detail / deformation / fine items and the run index),
:mod:`garverse.io.render_view` (one rendered view) and :mod:`garverse.io.body_output`
(a ``garverse body`` directory). File names come from :mod:`garverse.io.layout`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from garverse.core.body import BodyParams
from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.io.atomic import atomic_path
from garverse.io.mesh_io import MeshReadError, read_mesh


class RecordReadError(ValueError):
    """A file of a record directory is missing, unreadable, corrupt, or not what the contract says.

    The message starts with the offending file's path.
    """


def read_json_file(path: str | os.PathLike) -> dict:
    """A JSON object from ``path``; raises :class:`RecordReadError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise RecordReadError(f"{path}: file missing")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordReadError(f"{path}: corrupt or unreadable JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise RecordReadError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def read_mesh_file(path: str | os.PathLike) -> TriMesh:
    """A mesh (world frame, metres, as written); raises :class:`RecordReadError` naming the file."""
    try:
        return read_mesh(path)
    except MeshReadError as exc:
        raise RecordReadError(str(exc)) from exc


def read_png_file(path: str | os.PathLike, channels: int | None = None) -> np.ndarray:
    """(H, W) or (H, W, C) uint8 pixels of a PNG; ``channels`` (1 or 3) is checked when given."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise RecordReadError(f"{path}: file missing")
    try:
        with Image.open(path) as im:
            im.load()
            a = np.asarray(im)
    except (OSError, SyntaxError, ValueError) as exc:
        raise RecordReadError(f"{path}: corrupt or unreadable PNG: {exc}") from exc
    got = 1 if a.ndim == 2 else a.shape[2]
    if a.dtype != np.uint8 or (channels is not None and got != channels):
        raise RecordReadError(f"{path}: expected a {channels}-channel 8-bit PNG, got {a.dtype} {a.shape}")
    return a


def read_npz_file(path: str | os.PathLike, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of an NPZ file (loaded without pickle)."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise RecordReadError(f"{path}: file missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise RecordReadError(f"{path}: arrays {missing} missing (has {sorted(z.files)})")
            return {k: z[k] for k in keys}
    except RecordReadError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise RecordReadError(f"{path}: corrupt or unreadable NPZ: {exc}") from exc


def read_body_params_file(path: str | os.PathLike) -> tuple[BodyParams, dict]:
    """(``BodyParams.from_dict`` of the file, the whole JSON object)."""
    d = read_json_file(path)
    try:
        return BodyParams.from_dict(d), d
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise RecordReadError(f"{path}: not a BodyParams file: {exc!r}") from exc


def read_camera_file(path: str | os.PathLike, d: dict | None = None) -> PerspectiveCamera:
    """``PerspectiveCamera.from_dict`` of the file (or of ``d``, read from it earlier)."""
    d = read_json_file(path) if d is None else d
    try:
        return PerspectiveCamera.from_dict(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordReadError(f"{path}: not a camera: {exc!r}") from exc


def require_key(path: Path, d: dict, key: str):
    """``d[key]`` of the JSON file ``path``, or a :class:`RecordReadError` naming both."""
    if key not in d:
        raise RecordReadError(f"{path}: key {key!r} missing")
    return d[key]


def write_png(path: str | os.PathLike, pixels: np.ndarray) -> None:
    """Write (H, W) or (H, W, 3) uint8 pixels as PNG, atomically."""
    from PIL import Image

    a = np.ascontiguousarray(pixels)
    if a.dtype != np.uint8:
        raise TypeError(f"write_png expects uint8, got {a.dtype}")
    with atomic_path(path) as tmp:
        Image.fromarray(a).save(tmp, format="PNG")


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Write a compressed NPZ, atomically."""
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
