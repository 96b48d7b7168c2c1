"""The package's layering (README "Package layout", shared/STYLE.md): a module imports only its own
package and the floors below it, and no stage imports another stage. Checked on the source's import
statements (top level and inside functions alike)."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "garverse"

#: Floors from the bottom; packages on one floor may not import each other (the stages).
FLOORS: tuple[tuple[str, ...], ...] = (
    ("core",),
    ("geometry",),
    ("io",),
    ("body",),
    ("garment",),
    ("vision",),
    ("sim",),
    ("render",),
    ("models",),
    ("synth", "register", "evaluate", "recon", "train"),
    ("cli",),
)
FLOOR = {pkg: i for i, floor in enumerate(FLOORS) for pkg in floor}


def _imports(path: Path) -> set[str]:
    """The garverse subpackages a module imports."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for n in names:
            parts = n.split(".")
            if parts[0] == "garverse" and len(parts) > 1 and parts[1] in FLOOR:
                out.add(parts[1])
    return out


def _modules():
    return sorted(p for p in SRC.rglob("*.py") if p.relative_to(SRC).parts[0] in FLOOR)


def test_every_package_has_a_floor():
    packages = {p.name for p in SRC.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert packages <= set(FLOOR), packages - set(FLOOR)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(SRC)))
def test_imports_go_down_only(path):
    own = path.relative_to(SRC).parts[0]
    bad = sorted(pkg for pkg in _imports(path) if pkg != own and FLOOR[pkg] >= FLOOR[own])
    assert not bad, f"garverse.{own} (floor {FLOOR[own]}) imports {bad}"
