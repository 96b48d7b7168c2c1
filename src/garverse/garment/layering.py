"""An outfit's garments layered along the body's normals: what is under a garment goes under it.

Reconstruction fits each garment to the photo on its own, so an outfit's posed garments pass
through each other where they overlap: a top's shoulders and sleeves through its coat (8-19 % of
the top's edges on CCP val photos, ``benchmarks/bench_layering.py``), a top through the trousers'
waistband. The closest-face rule of ``garment.posing.layer_over`` cannot tell the sides apart about
an armhole (the closest coat face there is the sleeve's underside) and moves the *outer* garment,
the one the photo shows.

Here each point of a garment is placed by its body frame (``geometry.collision.BodySurface``): its
closest body point c, the outward direction n there and its height h over the skin, p = c + h n.
Seen from c along n, the garments must come in the layer order (``vision.parsed_masks.LAYER_ORDER``),
each at least ``margin`` over the one below. Two passes, as a tailor would dress the figure:

1. **Down** (:func:`clamp_under`), innermost garment last: a point of a garment whose ray c + t n
   meets a garment worn over it at t < h + margin goes down to height max(t - margin, floor) (the
   floor keeps it out of the skin); the same test at every edge's midpoint pulls both ends of an
   edge under an outer fold that dips between them. The hidden parts move, the photo's outer
   garment stays.
2. **Up** (:func:`push_over`), outermost garment last: a point of a garment whose ray meets a
   garment under it at t > h - margin (the under garment at its floor where the outer one lies on
   the skin) goes up to t + margin, the largest such t over the garments under it (each garment's
   first hit).

Each pass spreads its moves smoothly over the garment's edges (the screened Laplace solve of
``geometry.topology.screened_smooth``, pushed vertices weighted :data:`PUSH_WEIGHT`, the rest
:data:`STAY_WEIGHT`), keeping at least each vertex's own move and never going below the floor, and
repeats ``rounds`` times, as a point's closest body point changes when it moves.

The ray is the body's, not the garment's: about an armhole it runs from the armpit's skin through
the top and then the coat, whichever of their faces is closest. Ray casting is open3d's
(``RaycastingScene``, Embree): no library layers cloth without a simulation, which here would cost
minutes a garment (``sim/``), so the passes are written here.

Measured on three outfits with a top under a coat (the skier, CCP val 0103 and 0222, session 21;
docs/reconstruction.md): crossing edges top -> coat 1,005 / 1,398 / 3,110 with the closest-face
rule, 179 / 236 / 1,137 here (the rest where an arm hangs against the torso, four layers in a gap
of a few millimetres), 1.3-1.6 s for three garments on one core.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.geometry.collision import BodySurface

#: Gap [m] kept between a garment and the one under it (both layerings, ``garment.posing``).
LAYER_MARGIN_M = 0.004
#: Weight of a pushed vertex's own move against the smoothness of the moves along its edges.
PUSH_WEIGHT = 10.0
#: ... and of a vertex not pushed staying where it is: the moves spread over ~3 edges around.
STAY_WEIGHT = 0.1


@dataclass(frozen=True)
class BodyLayeringConfig:
    """Settings of :func:`wear_on_body`."""

    margin_m: float = LAYER_MARGIN_M
    """Gap kept between a garment and the one under it, along the body's normal."""
    floor_m: float = 0.002
    """Lowest height over the skin a garment is pulled down to (points already lower stay)."""
    rounds: int = 3
    """Rounds of each pass (the crossings left on the three outfits of the module docstring, measured
    with a closest-point query of the midpoints' own: 2 rounds 184 / 271 / 1,166, 3 rounds 174 /
    250 / 1,137, 4 rounds 155 / 281 / 1,135)."""
    edge_midpoints: bool = True
    """Test every edge's midpoint too in the down pass (without: 247 / 317 / 1,172)."""

    def __post_init__(self):
        if not (self.margin_m > 0 and self.floor_m >= 0 and self.rounds >= 1):
            raise ValueError(f"BodyLayeringConfig: need margin_m > 0, floor_m >= 0, rounds >= 1, got {self}")


def _scene(meshes: list[tuple[np.ndarray, np.ndarray]]):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for v, f in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)), o3d.core.Tensor(np.asarray(f, np.uint32)))
    return scene


def _first_hit(scene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(N,) distance along each ray to the first surface of ``scene`` (inf: none)."""
    import open3d as o3d

    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def _spread(need: np.ndarray, faces: np.ndarray, moved: np.ndarray, down: bool) -> np.ndarray:
    """The moves ``need`` (N,) along the normals (all <= 0 when ``down``, else all >= 0) spread
    smoothly over the mesh, keeping at least each vertex's own."""
    from garverse.geometry.topology import screened_smooth

    smooth = screened_smooth(need, faces, np.where(moved, PUSH_WEIGHT, STAY_WEIGHT))
    return np.minimum(smooth, need) if down else np.maximum(smooth, need)


def clamp_under(vertices: np.ndarray, faces: np.ndarray, over: list[tuple[np.ndarray, np.ndarray]],
                body: BodySurface, config: BodyLayeringConfig = BodyLayeringConfig()) -> np.ndarray:
    """Pass 1 of the module docstring: the garment (``vertices`` (N, 3), ``faces``) moved down, along
    the posed ``body``'s normals, under the garments ``over`` it ((V, F) pairs). Returns (N, 3)
    float64."""
    from garverse.geometry.topology import unique_edges

    x = np.array(vertices, dtype=np.float64, copy=True)
    if not over:
        return x
    scene = _scene(over)
    m, floor = config.margin_m, config.floor_m
    edges = unique_edges(np.asarray(faces))
    for _ in range(config.rounds):
        h, c, n = body.offsets(x)
        t = _first_hit(scene, c, n)
        # target height max(t - margin, floor), never above where it is (t = inf: nothing over it)
        need = np.minimum(np.maximum(t - m, np.minimum(h, floor)) - h, 0.0)
        if config.edge_midpoints and len(edges):
            # a midpoint's frame from its ends' (the mean closest point and direction): within an
            # edge (1-2 cm) the body's frame turns little, and a second closest-point query of
            # three times as many points would double the pass's time
            a, b = edges[:, 0], edges[:, 1]
            cm = 0.5 * (c[a] + c[b])
            nm = n[a] + n[b]
            nm /= np.maximum(np.linalg.norm(nm, axis=1, keepdims=True), 1e-12)
            hm = np.einsum("ij,ij->i", 0.5 * (x[a] + x[b]) - cm, nm)
            need_mid = np.minimum(np.maximum(_first_hit(scene, cm, nm) - m, np.minimum(hm, floor)) - hm, 0.0)
            np.minimum.at(need, edges[:, 0], need_mid)
            np.minimum.at(need, edges[:, 1], need_mid)
        moved = need < 0
        if not moved.any():
            break
        move = np.maximum(_spread(need, faces, moved, down=True), np.minimum(floor - h, 0.0))
        x += move[:, None] * n
    return x


def push_over(vertices: np.ndarray, faces: np.ndarray, under: list[tuple[np.ndarray, np.ndarray]],
              body: BodySurface, config: BodyLayeringConfig = BodyLayeringConfig()) -> np.ndarray:
    """Pass 2 of the module docstring: the garment moved up, along the posed ``body``'s normals,
    over the garments ``under`` it. Returns (N, 3) float64."""
    x = np.array(vertices, dtype=np.float64, copy=True)
    if not under:
        return x
    # one scene per garment under it: the ray's first hit of all of them together would be the
    # innermost (trousers at their floor), while the point must clear the outermost (the top over
    # them; CCP val 0771, dress + top + coat: the coat stayed under the top, 3,286 crossing edges)
    scenes = [_scene([g]) for g in under]
    m = config.margin_m
    for _ in range(config.rounds):
        h, c, n = body.offsets(x)
        need = np.zeros(len(x))
        for scene in scenes:
            t = _first_hit(scene, c, n)
            # a garment under it met above h - margin (t = inf: none) lifts the point to t + margin
            need = np.maximum(need, np.where(t < h + m, t + m - h, 0.0))
        moved = need > 1e-9
        if not moved.any():
            break
        x += _spread(np.where(moved, need, 0.0), faces, moved, down=False)[:, None] * n
    return x


def wear_on_body(posed: list[np.ndarray], faces: list[np.ndarray], body_vertices: np.ndarray,
                 body_faces: np.ndarray, config: BodyLayeringConfig = BodyLayeringConfig()) -> list[np.ndarray]:
    """An outfit's posed garments, innermost first (the layer order), layered by the two passes of
    the module docstring: the down pass from the second outermost garment inwards, each under all
    worn over it; then the up pass from the second innermost outwards, each over all worn under
    it. Returns the (N_k, 3) float64 vertices of each garment, in the same order."""
    body = BodySurface(body_vertices, body_faces)
    worn = [np.array(v, dtype=np.float64, copy=True) for v in posed]
    k_count = len(worn)
    for j in range(k_count - 2, -1, -1):
        worn[j] = clamp_under(worn[j], faces[j], [(worn[i], faces[i]) for i in range(j + 1, k_count)],
                              body, config)
    for k in range(1, k_count):
        worn[k] = push_over(worn[k], faces[k], [(worn[i], faces[i]) for i in range(k)], body, config)
    return worn


__all__ = ["BodyLayeringConfig", "LAYER_MARGIN_M", "PUSH_WEIGHT", "STAY_WEIGHT", "clamp_under", "push_over", "wear_on_body"]
