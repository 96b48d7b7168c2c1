"""``manifest.json`` for every stage directory: schema version, package version, config, items."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import garverse
from garverse.io.atomic import write_json

SCHEMA_VERSION = 1


class ManifestError(ValueError):
    """A manifest is unreadable, of another schema, or does not match the requested run."""


def config_to_dict(config: Any) -> dict:
    if dataclasses.is_dataclass(config):
        return json.loads(json.dumps(dataclasses.asdict(config), default=str))
    return dict(config)


def new_manifest(stage: str, config: Any, **extra) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "stage": stage,
        "garverse_version": garverse.__version__,
        "config": config_to_dict(config),
        **extra,
        "items": {},
    }


def read_manifest(path: str | os.PathLike) -> dict:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ManifestError(f"corrupt or unreadable manifest {path}: {exc}") from exc
    if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION or "items" not in data:
        raise ManifestError(
            f"manifest {path} has an unknown schema (expected schema_version {SCHEMA_VERSION} with 'items')")
    return data


def write_manifest(path: str | os.PathLike, manifest: dict) -> None:
    write_json(path, manifest)
