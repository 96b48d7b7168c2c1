"""Model checkpoints in safetensors, loadable without pickle.

One file, ``<name>.safetensors``: the tensors of a ``state_dict`` plus, in the safetensors header's
string-to-string ``__metadata__``, everything needed to rebuild the model:

=========================  =====================================================================
``garverse.format``        ``"garverse-checkpoint"``
``garverse.format_version`` ``"1"``
``garverse.config_class``  ``module.QualName`` of the model-config dataclass
``garverse.config``        the config as JSON (:func:`garverse.io.config_dict.dataclass_to_dict`)
``garverse.metadata``      free JSON (training step, data set, metrics...)
``garverse.version``       package version that wrote it
``garverse.sha256``        SHA-256 of the other ``garverse.*`` entries and the tensor data section
=========================  =====================================================================

Keeping the config in the header (not a sidecar JSON) makes the checkpoint one atomic write and one
file to copy. Loading uses ``safetensors.torch.load_file`` (never ``torch.load`` / pickle); the
checksum catches tampered or damaged tensor bytes and config edits, which safetensors itself does
not check (a truncated or malformed header it does reject).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple, TypeVar

from garverse.io.atomic import write_bytes
from garverse.io.config_dict import dataclass_from_dict, dataclass_to_dict

T = TypeVar("T")

FORMAT = "garverse-checkpoint"
FORMAT_VERSION = "1"
SUFFIX = ".safetensors"
_KEY = "garverse."


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, tampered with, or holds another model's config."""


class LoadedCheckpoint(NamedTuple):
    """What :func:`load_checkpoint` returns (unpacks as ``state_dict, config, metadata``)."""

    state_dict: dict
    """{name: torch.Tensor} on the requested device, dtypes as saved."""
    config: Any
    """The model-config dataclass instance."""
    metadata: dict
    """The JSON metadata given to :func:`save_checkpoint`."""


def checkpoint_path(path: str | os.PathLike) -> Path:
    """``path`` with the ``.safetensors`` suffix (added when absent)."""
    path = Path(path)
    return path if path.suffix == SUFFIX else path.with_name(path.name + SUFFIX)


def _class_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _data_section(blob: bytes, path: Path) -> bytes:
    """The tensor bytes after safetensors' 8-byte header length and JSON header."""
    if len(blob) < 8:
        raise CheckpointError(f"{path}: truncated ({len(blob)} bytes, not a safetensors file)")
    n = int.from_bytes(blob[:8], "little")
    if 8 + n > len(blob):
        raise CheckpointError(f"{path}: truncated (header says {n} bytes, the file has {len(blob) - 8})")
    return blob[8 + n:]


def _digest(header: Mapping[str, str], data: bytes) -> str:
    """SHA-256 over the garverse header entries (but the digest itself, canonical JSON) + the data."""
    entries = {k: v for k, v in header.items() if k.startswith(_KEY) and k != _KEY + "sha256"}
    h = hashlib.sha256(json.dumps(entries, sort_keys=True).encode())
    h.update(data)
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, state_dict: Mapping[str, Any], config: Any,
                    metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``state_dict`` (name -> torch.Tensor), the model ``config`` (a dataclass) and JSON-able
    ``metadata`` to ``<path>.safetensors``, atomically. Returns the path written.

    Tensors are saved detached, on the CPU, contiguous; tensors sharing memory (tied weights) must
    be given once (safetensors refuses aliases).
    """
    import torch
    from safetensors.torch import save

    import garverse

    path = checkpoint_path(path)
    tensors = {}
    for k, v in state_dict.items():
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"state_dict[{k!r}] is a {type(v).__name__}, not a tensor")
        tensors[str(k)] = v.detach().cpu().contiguous()
    header = {
        _KEY + "format": FORMAT, _KEY + "format_version": FORMAT_VERSION,
        _KEY + "config_class": _class_name(type(config)),
        _KEY + "config": json.dumps(dataclass_to_dict(config)),
        _KEY + "metadata": json.dumps(dict(metadata or {})),
        _KEY + "version": garverse.__version__,
    }
    # The data section does not depend on the header (offsets are relative to its start), so the
    # checksum of a first serialisation is the checksum of the final one.
    data = _data_section(save(tensors, header), path)
    header[_KEY + "sha256"] = _digest(header, data)
    blob = save(tensors, header)
    assert _data_section(blob, path) == data
    write_bytes(path, blob)
    return path


def load_checkpoint(path: str | os.PathLike, config_cls: type[T], device: str = "cpu") -> LoadedCheckpoint:
    """Read a checkpoint of :func:`save_checkpoint`: ``(state_dict, config, metadata)``.

    Raises :class:`CheckpointError` (naming the file) when it is missing, truncated, not a garverse
    checkpoint, its tensor bytes do not match the checksum, or its config is not a ``config_cls``.
    """
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    path = checkpoint_path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    blob = path.read_bytes()
    data = _data_section(blob, path)
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        state_dict = load_file(str(path), device=device)
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: corrupt safetensors file: {exc}") from exc
    if header.get(_KEY + "format") != FORMAT:
        raise CheckpointError(f"{path}: not a garverse checkpoint (no {_KEY}format header)")
    if header.get(_KEY + "format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {header.get(_KEY + 'format_version')}, "
                              f"this reader reads {FORMAT_VERSION}")
    if _digest(header, data) != header.get(_KEY + "sha256"):
        raise CheckpointError(f"{path}: contents do not match the checksum (damaged or tampered)")
    want, got = _class_name(config_cls), header.get(_KEY + "config_class")
    if got != want:
        raise CheckpointError(f"{path}: holds a {got} config, expected {want}")
    try:
        config = dataclass_from_dict(config_cls, json.loads(header[_KEY + "config"]))
        metadata = json.loads(header[_KEY + "metadata"])
    except (KeyError, ValueError) as exc:  # JSONDecodeError, ConfigDictError, the config's own checks
        raise CheckpointError(f"{path}: unreadable config or metadata: {exc}") from exc
    return LoadedCheckpoint(state_dict, config, metadata)


def load_module(path: str | os.PathLike, config_cls: type[T], build, device: str = "cpu"):
    """``(module, config, metadata)``: the checkpoint's config, ``build(config)`` (a
    ``torch.nn.Module``) on ``device`` with the checkpoint's tensors loaded strictly, in eval mode.
    Raises :class:`CheckpointError` as :func:`load_checkpoint` does, and when the tensors do not fit
    the module the config builds."""
    state_dict, config, metadata = load_checkpoint(path, config_cls, device)
    return build_module(path, state_dict, config, build, device), config, metadata


def build_module(path: str | os.PathLike, state_dict: Mapping[str, Any], config: Any, build, device: str = "cpu"):
    """``build(config)`` on ``device`` with ``state_dict`` loaded strictly, in eval mode
    (:class:`CheckpointError` naming ``path`` when the tensors do not fit)."""
    module = build(config).to(device)
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: tensors do not fit the saved config: {exc}") from exc
    module.eval()
    return module
