"""Boundary strip fitting (paper §4.4, Eq. L_boundary).

Each template boundary strip (the loop and a few edge rings around it) is cut out as its own small
mesh and deformed onto a target boundary with Chamfer + Laplacian + edge-length + normal-consistency
terms, in torch with KD-tree correspondences. The fitted strips are the landmarks of the NICP.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree

from garverse.core.garment import BoundaryLoop
from garverse.core.mesh import TriMesh
from garverse.geometry.losses import MeshRegularizer, chamfer_loss
from garverse.geometry.sampling import resample_polyline, sample_surface
from garverse.register.config import BoundaryFitConfig

log = logging.getLogger(__name__)

BoundaryTargetKind = Literal["curve", "band"]


@dataclass(frozen=True)
class BoundaryTarget:
    """Where one template boundary should go.

    Attributes:
        name: the template boundary's name (e.g. ``"hem"``).
        points: (K, 3) float64, the target's frame, metres.
        kind: ``"curve"``: points along the boundary curve (e.g. a predicted boundary cylinder's
            axis); fitted against the template *loop*. ``"band"``: points of the target surface
            inside a boundary cylinder (how the paper crops the fine mesh); fitted against the
            template *strip* surface.
    """

    name: str
    points: np.ndarray
    kind: BoundaryTargetKind = "curve"

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
            raise ValueError(f"boundary target {self.name!r} needs (K>=3, 3) points, got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"boundary target {self.name!r} has NaN or infinite points")
        object.__setattr__(self, "points", p)


def crop_to_cylinder(mesh: TriMesh, curve: np.ndarray, radius_m: float, num_samples: int = 20000,
                     seed: int = 0) -> np.ndarray:
    """(K, 3) area-uniform samples of ``mesh`` within ``radius_m`` of the closed polyline ``curve``:
    the part of the target inside a boundary cylinder (tube), as the paper's fitting target."""
    s = sample_surface(mesh.vertices, mesh.faces, num_samples, seed)
    dense = resample_polyline(curve, radius_m / 10.0)
    d, _ = cKDTree(dense).query(s.points, k=1)
    return s.points[d < radius_m]


@dataclass(frozen=True)
class StripFit:
    """Fitted strip of one boundary: ``vertex_indices`` (S,) into the template, ``positions`` (S, 3)
    in the frame the fit was run in, and the final Chamfer term (same frame, squared units)."""

    name: str
    vertex_indices: np.ndarray
    positions: np.ndarray
    final_chamfer: float


def _strip_submesh(faces: np.ndarray, strip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    inside = np.zeros(int(max(faces.max(), strip.max())) + 1, dtype=bool)
    inside[strip] = True
    sub = faces[inside[faces].all(axis=1)]
    local = -np.ones(len(inside), dtype=np.int64)
    local[strip] = np.arange(len(strip))
    return local, local[sub]


def fit_strip(vertices: np.ndarray, faces: np.ndarray, boundary: BoundaryLoop, target: BoundaryTarget,
              config: BoundaryFitConfig = BoundaryFitConfig()) -> StripFit:
    """Minimise L_boundary over the positions of ``boundary.strip_indices`` (all other vertices are
    not part of the strip mesh). ``vertices`` and ``target.points`` share one frame."""
    strip = np.unique(np.concatenate([boundary.strip_indices, boundary.vertex_indices]))
    local, sub_faces = _strip_submesh(np.asarray(faces), strip)
    loop = local[boundary.vertex_indices]
    x0 = np.asarray(vertices, dtype=np.float64)[strip]
    reg = MeshRegularizer(x0, sub_faces)
    y = torch.as_tensor(target.points)
    y_tree = cKDTree(target.points)
    x = torch.nn.Parameter(torch.as_tensor(x0.copy()))
    if target.kind == "curve":
        k = config.samples_per_edge
        t = torch.arange(k, dtype=torch.float64)[None, :, None] / k
        a, b = torch.as_tensor(loop), torch.as_tensor(np.roll(loop, -1))

        def samples(xx: torch.Tensor) -> torch.Tensor:
            return ((1 - t) * xx[a][:, None] + t * xx[b][:, None]).reshape(-1, 3)
    else:
        ss = sample_surface(x0, sub_faces, config.num_surface_samples, config.seed)
        fi = torch.as_tensor(sub_faces[ss.face_indices])
        bary = torch.as_tensor(ss.barycentric)

        def samples(xx: torch.Tensor) -> torch.Tensor:
            return (bary[:, :, None] * xx[fi]).sum(1)

    opt = torch.optim.Adam([x], lr=config.learning_rate)
    c = torch.tensor(0.0)
    for _ in range(config.num_iterations):
        opt.zero_grad()
        c1, c2 = chamfer_loss(samples(x), y, y_tree)
        c = c1 + c2
        loss = (config.chamfer_weight * c / reg.scale ** 2 + config.laplacian_weight * reg.laplacian(x)
                + config.edge_weight * reg.edge(x) + config.normal_weight * reg.normal(x))
        loss.backward()
        opt.step()
    log.debug("strip %s: chamfer %.3g after %d steps", boundary.name, float(c.detach()), config.num_iterations)
    return StripFit(boundary.name, strip, x.detach().numpy().copy(), float(c.detach()))
