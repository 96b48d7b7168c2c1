"""The three simulations the LOD databases need (paper §3.1), behind one small interface.

- :func:`drape`: Garment Style database — a T-posed garment settles under gravity on the static rest
  body, so loose garments hang instead of floating.
- :func:`deform`: Garment Deformation database — the garment starts on the rest body and follows the
  body moving through keyframes to a target pose (deformation beyond skinning: gravity, contact,
  sliding, wind), then settles.
- :func:`wrinkle`: Local Detail database L_F — fine folds from locally shortened rest lengths
  (seeded regions, compressed along a seeded direction), a seeded gust and a light perturbation.

Every call ends with :func:`garverse.geometry.collision.push_out_of_body` and returns one
:class:`SimResult`. Same inputs and seed give bit-identical results (warp's CPU kernels are
single-threaded and deterministic).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from garverse.core.mesh import TriMesh
from garverse.geometry.collision import count_inside, push_out_of_body
from garverse.geometry.topology import unique_edges
from garverse.sim.config import SimConfig, Wind

log = logging.getLogger(__name__)


@dataclass
class SimResult:
    """Outcome of one simulation.

    Attributes:
        vertices: (V, 3) float64 final garment positions, world metres (after the push-out).
        num_frames: frames simulated.
        wall_time_s: wall-clock time of the whole call (build + simulation + post-process).
        max_stretch: max over edges of |l / l_rest - 1|, l_rest from the garment's rest shape
            (for :func:`wrinkle` the uncompressed rest shape, so compression shows up here).
        num_inside_body: final garment vertices inside the final body (winding number > 0.5).
        stats: extra figures: build_time_s, s_per_frame, num_inside_before_pushout, max_speed_m_s,
            mean_stretch, p99_stretch, max_stretch_edge (vertex pair), is_finite, and per-call details.
    """

    vertices: np.ndarray
    num_frames: int
    wall_time_s: float
    max_stretch: float
    num_inside_body: int
    stats: dict = field(default_factory=dict)


def stretched_edge_fraction(vertices: np.ndarray, rest_vertices: np.ndarray, faces: np.ndarray,
                            limit: float = 1.0) -> float:
    """Fraction of the unique edges stretched or compressed by more than ``limit`` (1.0 = 100 %):
    near 0 for a settled drape, several per cent where a simulation blew up."""
    strain = np.abs(edge_strain(vertices, rest_vertices, faces))
    return float(np.mean(strain > limit)) if len(strain) else 0.0


def edge_strain(vertices: np.ndarray, rest_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(E,) relative edge-length change l / l_rest - 1 over the unique edges of ``faces``."""
    e = unique_edges(faces)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    rest = np.linalg.norm(rest_vertices[e[:, 0]] - rest_vertices[e[:, 1]], axis=1)
    return length / np.maximum(rest, 1e-12) - 1.0


def _finish(sim, rest_vertices, body_vertices, body_faces, config, t_start, stats) -> SimResult:
    raw = sim.positions
    finite = bool(np.isfinite(raw).all())
    inside_before = count_inside(raw, body_vertices, body_faces) if finite else -1
    out = raw
    if finite and config.push_out_margin_m > 0:
        out = push_out_of_body(raw, body_vertices, body_faces, config.push_out_margin_m)
    inside_after = count_inside(out, body_vertices, body_faces) if finite else -1
    strain = np.abs(edge_strain(out, rest_vertices, sim.faces))
    edges = unique_edges(sim.faces)
    worst = edges[int(np.argmax(strain))] if len(strain) else np.zeros(2, np.int64)
    sim_s = stats.pop("_sim_s")
    stats.update(
        build_time_s=sim.build_time_s,
        sim_time_s=sim_s,
        s_per_frame=sim_s / max(sim.num_frames, 1),
        num_inside_before_pushout=inside_before,
        num_pushed=int(np.count_nonzero(np.any(out != raw, axis=1))) if finite else 0,
        max_speed_m_s=sim.max_speed() if finite else float("nan"),
        mean_stretch=float(strain.mean()),
        p99_stretch=float(np.percentile(strain, 99)) if len(strain) else 0.0,
        stretched_edge_fraction=float(np.mean(strain > 1.0)) if len(strain) else 0.0,
        max_stretch_edge=worst.tolist(),
        is_finite=finite,
        solver=config.solver,
        num_vertices=sim.num_vertices,
    )
    result = SimResult(
        vertices=out,
        num_frames=sim.num_frames,
        wall_time_s=time.perf_counter() - t_start,
        max_stretch=float(strain.max(initial=0.0)),
        num_inside_body=inside_after,
        stats=stats,
    )
    log.info(
        "%s: %d frames, %.2f s (%.3f s/frame), stretch %.3f, inside %d->%d",
        stats.get("kind"), result.num_frames, result.wall_time_s, stats["s_per_frame"], result.max_stretch,
        inside_before, inside_after,
    )
    return result


def _run_until_rest(sim, config: SimConfig) -> int:
    """Step up to ``max_frames``, stopping early once the cloth is at rest (see SimConfig)."""
    for f in range(config.max_frames):
        sim.step_frame()
        if not sim.is_finite():
            log.warning("simulation diverged at frame %d", f)
            break
        if config.rest_speed_m_s > 0 and f + 1 >= config.min_frames and sim.max_speed() < config.rest_speed_m_s:
            break
    return sim.num_frames


def drape(
    garment: TriMesh,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    pinned: np.ndarray | None,
    config: SimConfig,
    *,
    rest_vertices: np.ndarray | None = None,
    seed: int = 0,
) -> SimResult:
    """Rest-pose draping under gravity against a static body.

    Args:
        garment: (V, 3) world-metre garment around the body (its own positions are the rest shape
            unless ``rest_vertices`` is given).
        body_vertices: (Vb, 3) body surface, world metres; body_faces: (Fb, 3), outward winding.
        pinned: vertex indices held in place (e.g. a skirt's waist ring) or None.
        config: simulation settings; ``max_frames``/``min_frames``/``rest_speed_m_s`` bound the run.
        seed: seeds the initial perturbation.
    """
    from garverse.sim.cloth import ClothSimulator

    t0 = time.perf_counter()
    rest = garment.vertices if rest_vertices is None else np.asarray(rest_vertices, np.float64)
    sim = ClothSimulator(garment, body_vertices, body_faces, config, rest_vertices=rest, pinned=pinned, seed=seed)
    t1 = time.perf_counter()
    _run_until_rest(sim, config)
    stats = {"kind": "drape", "_sim_s": time.perf_counter() - t1}
    return _finish(sim, rest, np.asarray(body_vertices, np.float64), body_faces, config, t0, stats)


def _interpolate_keyframes(seq: np.ndarray, s: float) -> np.ndarray:
    """Piecewise-linear interpolation of (K, N, 3) keyframes at s in [0, K-1]."""
    k = len(seq)
    if k == 1:
        return seq[0]
    s = min(max(s, 0.0), k - 1.0)
    i = min(int(np.floor(s)), k - 2)
    a = s - i
    return (1.0 - a) * seq[i] + a * seq[i + 1]


def deform(
    garment_rest: TriMesh,
    body_vertices_sequence: np.ndarray,
    body_faces: np.ndarray,
    pinned: np.ndarray | None,
    config: SimConfig,
    *,
    pinned_targets_sequence: np.ndarray | None = None,
    rest_vertices: np.ndarray | None = None,
    seed: int = 0,
) -> SimResult:
    """The garment follows the body from keyframe 0 (rest) to keyframe K-1 (target pose).

    The body is interpolated linearly between keyframes over ``config.transition_frames`` frames
    (and linearly within each frame over the substeps), then held for ``config.settle_frames``.

    Args:
        garment_rest: (V, 3) garment fitting the body of keyframe 0 (also its rest shape unless
            ``rest_vertices`` is given).
        body_vertices_sequence: (K, Vb, 3) body keyframes, K >= 1, world metres.
        pinned: vertex indices moved kinematically, or None.
        pinned_targets_sequence: (K, P, 3) positions of ``pinned`` (in the given order) at each
            keyframe; None keeps pinned vertices where they start.
    """
    from garverse.sim.cloth import ClothSimulator

    t0 = time.perf_counter()
    seq = np.asarray(body_vertices_sequence, np.float64)
    if seq.ndim != 3 or seq.shape[2] != 3:
        raise ValueError(f"body_vertices_sequence must be (K, V, 3), got {seq.shape}")
    pin_seq = None
    pinned_sorted = None
    if pinned is not None and pinned_targets_sequence is not None:
        pinned = np.asarray(pinned, np.int64)
        pin_seq = np.asarray(pinned_targets_sequence, np.float64)
        if pin_seq.shape != (len(seq), len(pinned), 3):
            raise ValueError(f"pinned_targets_sequence must be {(len(seq), len(pinned), 3)}, got {pin_seq.shape}")
        if len(np.unique(pinned)) != len(pinned):
            raise ValueError("pinned indices must be unique")
        # The simulator stores pinned vertices sorted; reorder the targets to match.
        order = np.argsort(pinned)
        pinned_sorted = pinned[order]
        pin_seq = pin_seq[:, order]
    rest = garment_rest.vertices if rest_vertices is None else np.asarray(rest_vertices, np.float64)
    sim = ClothSimulator(
        garment_rest, seq[0], body_faces, config, rest_vertices=rest,
        pinned=pinned_sorted if pinned_sorted is not None else pinned,
        body_bounds_vertices=seq.reshape(-1, 3), seed=seed,
    )
    t1 = time.perf_counter()
    n_t = max(config.transition_frames, 1)
    k = len(seq)
    for f in range(1, n_t + 1):
        s = f / n_t * (k - 1)
        sim.step_frame(
            _interpolate_keyframes(seq, s),
            None if pin_seq is None else _interpolate_keyframes(pin_seq, s),
        )
        if not sim.is_finite():
            log.warning("deform diverged at frame %d", f)
            break
    if sim.is_finite():
        for _ in range(config.settle_frames):
            sim.step_frame()
    stats = {"kind": "deform", "_sim_s": time.perf_counter() - t1, "num_keyframes": k}
    return _finish(sim, rest, seq[-1], body_faces, config, t0, stats)


def compressed_rest_corners(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    compressions: np.ndarray,
    directions: np.ndarray,
) -> np.ndarray:
    """(F, 3, 3) rest triangles shortened along a direction inside soft spherical regions.

    For region r with centre c_r, radius ρ_r, compression κ_r and unit direction d_r, a face with
    centroid x gets weight w_r = cos²(π/2 · min(|x - c_r| / ρ_r, 1)) and its edge vectors e map to
    e - κ_r w_r (e·d_r) d_r (regions applied in order). Shortening along one direction makes the
    cloth buckle into folds across it, which isotropic shrinking does not.
    """
    corners = rest_vertices[faces].copy()
    centroid = corners.mean(axis=1)
    for c, rho, kappa, d in zip(centres, radii, compressions, directions):
        dist = np.linalg.norm(centroid - c, axis=1) / rho
        w = np.cos(0.5 * np.pi * np.minimum(dist, 1.0)) ** 2
        edges = corners - corners[:, :1]
        along = edges @ d
        edges -= (kappa * w)[:, None, None] * along[..., None] * d[None, None, :]
        corners = corners[:, :1] + edges
    return corners


def wrinkle(
    garment: TriMesh,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    config: SimConfig,
    rng: np.random.Generator | int,
    *,
    pinned: np.ndarray | None = None,
    rest_vertices: np.ndarray | None = None,
) -> SimResult:
    """Fine wrinkles and folds on a T-posed garment (Local Detail database L_F).

    ``config.wrinkle_num_regions`` regions, centred on random non-pinned garment vertices, get
    their rest lengths shortened along a random direction (:func:`compressed_rest_corners`); a
    random horizontal gust blows (unless ``config.wind`` already has a speed); then the garment
    settles on the static body for ``config.max_frames``. All randomness comes from ``rng``
    (a Generator or an int seed), so a seed gives bit-identical output. The region parameters are
    returned in ``stats``.
    """
    from garverse.sim.cloth import ClothSimulator

    t0 = time.perf_counter()
    rng = np.random.default_rng(rng)
    rest = garment.vertices if rest_vertices is None else np.asarray(rest_vertices, np.float64)
    free = np.setdiff1d(np.arange(garment.num_vertices), np.asarray(pinned if pinned is not None else [], np.int64))
    n_reg = config.wrinkle_num_regions
    centres = rest[rng.choice(free, size=n_reg, replace=len(free) < n_reg)]
    radii = rng.uniform(*config.wrinkle_region_radius_m, size=n_reg)
    comps = rng.uniform(*config.wrinkle_compression, size=n_reg)
    dirs = rng.normal(size=(n_reg, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    corners = compressed_rest_corners(rest, garment.faces, centres, radii, comps, dirs)
    cfg = config
    if config.wind.speed_m_s <= 0 and config.wrinkle_gust_speed_m_s > 0:
        ang = rng.uniform(0, 2 * np.pi)
        cfg = replace(
            config,
            wind=Wind(direction=(float(np.cos(ang)), float(np.sin(ang)), 0.0),
                      speed_m_s=config.wrinkle_gust_speed_m_s, gust=0.8),
        )
    sim_seed = int(rng.integers(2**31 - 1))
    sim = ClothSimulator(
        garment, body_vertices, body_faces, cfg, rest_vertices=rest, rest_face_corners=corners,
        pinned=pinned, seed=sim_seed,
    )
    t1 = time.perf_counter()
    # Gust for the first half, calm for the second, so the folds settle instead of being held by wind.
    gust_frames = cfg.max_frames // 2 if cfg is not config else 0
    for _ in range(gust_frames):
        sim.step_frame()
    sim.wind = config.wind if cfg is not config else cfg.wind
    _run_until_rest(sim, replace(cfg, max_frames=cfg.max_frames - gust_frames,
                                 min_frames=max(cfg.min_frames - gust_frames, 0)))
    stats = {
        "kind": "wrinkle",
        "_sim_s": time.perf_counter() - t1,
        "regions": {
            "centres": centres.tolist(), "radii_m": radii.tolist(),
            "compressions": comps.tolist(), "directions": dirs.tolist(),
        },
        "wind": dataclasses.asdict(cfg.wind),
        "sim_seed": sim_seed,
    }
    return _finish(sim, rest, np.asarray(body_vertices, np.float64), body_faces, cfg, t0, stats)
