"""Imports of optional dependencies, grouped as pip extras (``[project.optional-dependencies]``).

The base install covers reconstruction, registration and evaluation; dataset making needs the
``dataset`` extra (newton for cloth simulation, moderngl for the EGL rasteriser). Modules that use an
extra import it through :func:`require_extra` inside the function that needs it, so that
``import garverse`` and the reconstruction side work without it.
"""

from __future__ import annotations

import importlib
from types import ModuleType


def require_extra(module: str, extra: str) -> ModuleType:
    """Import ``module`` (e.g. ``"newton"``), or raise an ImportError saying which extra installs it.

    Args:
        module: dotted module name.
        extra: the garverse extra that pins it (``"dataset"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"{module} is not importable ({exc}); it belongs to the optional '{extra}' dependencies: "
            f"pip install 'garverse[{extra}]' (scripts/setup.sh installs everything)"
        ) from exc
