"""The template registry: one fixed topology per category, stored as data and loaded through one
code path for all five categories.

Templates live in ``garverse/assets/templates/<category>.npz`` (vertices, faces, boundary loops,
strips, lattice) with a ``<category>.json`` beside it (metadata: counts, boundary names, style
defaults, the body they were built on, generator version). ``python -m garverse.garment.templates``
rebuilds them from the garment programs on the mean anny body in its rest pose.
"""

from __future__ import annotations

import functools
import json
import logging
from importlib import resources
from pathlib import Path

import numpy as np

from garverse.core.categories import CATEGORIES, Category, category_spec, validate_category
from garverse.core.garment import BoundaryLoop, GarmentTemplate
from garverse.core.mesh import TriMesh
from garverse.garment.layout import PanelTopology, build_topology
from garverse.garment.layouts import make_layout
from garverse.garment.style import style_space
from garverse.geometry.topology import k_ring
from garverse.io.atomic import atomic_path, write_json

logger = logging.getLogger(__name__)

#: Bumped whenever the garment programs or layouts change the templates (2: continuous collision
#: push-out and a float64 body, so the build is the same on every CPU; 3: collar bands on tops and
#: coats, the coat's front opening, held vertices, ordinary default openings).
TEMPLATE_VERSION = 3
#: Edge rings around each boundary that form its boundary strip (paper §4.4).
STRIP_RINGS = 3


def assets_dir() -> Path:
    return Path(str(resources.files("garverse"))) / "assets" / "templates"


@functools.lru_cache(maxsize=None)
def topology(category: str) -> PanelTopology:
    """The category's fixed topology (cheap; computed from the layout)."""
    return build_topology(make_layout(validate_category(category)))


def _landmarks(boundaries: dict[str, np.ndarray]) -> dict[str, int]:
    """Four landmarks per boundary at 0, 1/4, 1/2, 3/4 of the loop; ``<name>_0`` is the loop's
    canonical start (front centre for hems, waists and necks; front middle for cuffs and legs)."""
    out = {}
    for name, loop in boundaries.items():
        for q in range(4):
            out[f"{name}_{q}"] = int(loop[(q * len(loop)) // 4])
    return out


def assemble_template(category: Category, vertices: np.ndarray) -> GarmentTemplate:
    """Wrap template-topology positions into a :class:`GarmentTemplate` with boundaries and strips."""
    topo = topology(category)
    bounds = tuple(
        BoundaryLoop(name, loop, k_ring(topo.faces, topo.num_vertices, loop, STRIP_RINGS))
        for name, loop in topo.boundaries.items()
    )
    grid = {"front": topo.vertex_grid[0], "back": topo.vertex_grid[1]}
    return GarmentTemplate(category, TriMesh(vertices, topo.faces), bounds, _landmarks(topo.boundaries), grid,
                           topo.held)


def build_template(category: str) -> GarmentTemplate:
    """Run the category's garment program at the default style on the mean rest body.

    The body is evaluated in float64: the program's clearance pass makes discrete decisions (push a
    vertex or not, which body face is closest) that turn float32 round-off differences between CPUs
    (~1e-7 m) into sub-millimetre vertex differences; float64 round-off (~1e-16 m) does not reach
    them, so the build gives the shipped assets on any machine (to ~1e-12 m)."""
    import torch

    from garverse.garment.program import run_program
    from garverse.garment.bodyfit import mean_body_context

    cat = validate_category(category)
    ctx = mean_body_context(torch.float64)
    space = style_space(cat)
    res = run_program(topology(cat), cat, space.as_dict(space.default), ctx.measurements,
                      ctx.vertices_rest, ctx.faces)
    return assemble_template(cat, res.vertices)


def save_template(template: GarmentTemplate, directory: Path | None = None) -> None:
    directory = Path(directory) if directory is not None else assets_dir()
    cat = template.category
    topo = topology(cat)
    with atomic_path(directory / f"{cat}.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, vertices=template.mesh.vertices.astype(np.float64),
                                faces=template.mesh.faces.astype(np.int32))
    space = style_space(cat)
    meta = {
        "category": cat,
        "template_version": TEMPLATE_VERSION,
        "frame": "world (metres, Z-up, subject faces -Y), rest pose of the mean anny body",
        "num_vertices": template.mesh.num_vertices,
        "num_faces": template.mesh.num_faces,
        "boundaries": {b.name: {"num_vertices": int(len(b.vertex_indices)),
                                "num_strip_vertices": int(len(b.strip_indices))} for b in template.boundaries},
        "layout": category_spec(cat).layout.__dict__,
        "style": space.describe(),
        "num_seam_vertices": int(topo.is_seam.sum()),
        "num_held_vertices": int(len(topo.held)),
    }
    write_json(directory / f"{cat}.json", meta)


@functools.lru_cache(maxsize=None)
def get_template(category: str) -> GarmentTemplate:
    """Load the shipped template of ``category`` (the one registry for all categories)."""
    cat = validate_category(category)
    path = assets_dir() / f"{cat}.npz"
    if not path.is_file():
        raise FileNotFoundError(f"template asset missing: {path} (run python -m garverse.garment.templates)")
    with np.load(path) as data:
        vertices = data["vertices"].astype(np.float64)
        faces = data["faces"].astype(np.int64)
    template = assemble_template(cat, vertices)
    if not np.array_equal(template.mesh.faces, faces):
        raise RuntimeError(f"{path} does not match the {cat} layout; rebuild the templates")
    return template


#: Smooth modes shipped per template (``<category>_modes.npz``; the silhouette fit's free-form basis).
SHIPPED_MODES = 48


def save_template_modes(category: str, directory: Path | None = None, num_modes: int = SHIPPED_MODES) -> Path:
    """Write the template's ``num_modes`` smoothest modes (``geometry.topology.smooth_modes``) to
    ``<category>_modes.npz``: eigenvalues float64, modes float16 (0.8 MB a template; they only span
    the fit's displacement, so 3 significant digits are plenty), and the sha1 of the faces they
    belong to. Computing them takes 0.2-0.5 s a template; reading them, milliseconds."""
    from garverse.geometry.topology import faces_digest, smooth_modes

    t = get_template(category)
    vals, vecs = smooth_modes(t.mesh.faces, t.mesh.num_vertices, num_modes)
    path = (Path(directory) if directory is not None else assets_dir()) / f"{t.category}_modes.npz"
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, eigenvalues=vals, modes=vecs.astype(np.float16),
                                faces_sha1=np.array(faces_digest(t.mesh.faces)))
    return path


def template_smooth_modes(category: str, num_modes: int = SHIPPED_MODES) -> tuple[np.ndarray, np.ndarray]:
    """``geometry.topology.smooth_modes`` of the category's template, read from its shipped
    ``<category>_modes.npz`` when that file has ``num_modes`` modes of these very faces (and put in
    that function's cache, so later calls with the template's faces find them), computed otherwise."""
    from garverse.geometry.topology import smooth_modes

    t = get_template(category)
    _read_shipped_modes(t.category, num_modes)
    return smooth_modes(t.mesh.faces, t.mesh.num_vertices, num_modes)


@functools.lru_cache(maxsize=None)
def _read_shipped_modes(category: str, num_modes: int) -> bool:
    """Put the shipped modes of ``category`` into ``smooth_modes``' cache, once; False when there
    is no file, or it belongs to other faces or another number of modes."""
    from garverse.geometry.topology import faces_digest, remember_smooth_modes

    t = get_template(category)
    path = assets_dir() / f"{category}_modes.npz"
    if not path.is_file():
        return False
    with np.load(path) as data:
        if str(data["faces_sha1"]) != faces_digest(t.mesh.faces) or data["modes"].shape != (t.mesh.num_vertices,
                                                                                            num_modes):
            return False
        remember_smooth_modes(t.mesh.faces, t.mesh.num_vertices, data["eigenvalues"], data["modes"].astype(np.float64))
    return True


def template_metadata(category: str) -> dict:
    return json.loads((assets_dir() / f"{validate_category(category)}.json").read_text())


def main() -> None:
    from garverse.core.compute import configure_threads

    logging.basicConfig(level=logging.INFO)
    configure_threads()
    for cat in CATEGORIES:
        t = build_template(cat)
        save_template(t)
        get_template.cache_clear()
        save_template_modes(cat)
        print(f"{cat}: {t.mesh.num_vertices} vertices, boundaries {t.boundary_names}")


if __name__ == "__main__":
    main()
