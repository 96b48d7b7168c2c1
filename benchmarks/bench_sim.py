"""Benchmark of garverse.sim: drape / deform / wrinkle of a ~5k-vertex skirt tube on the anny body.

Prints per-frame and per-call wall time and peak memory (medians over --repeats), and an estimate of
simulated samples per hour with 2 processes (warp CPU kernels are single-threaded, so one process
per core). Each measurement runs in a fresh subprocess so that peak RSS is per call; the warp
kernel cache is shared (``$WARP_CACHE_PATH`` or warp's default).

    .venv/bin/python benchmarks/bench_sim.py                     # DRAPE_FAST / DEFORM_FAST / WRINKLE_FAST
    .venv/bin/python benchmarks/bench_sim.py --repeats 3 --png out/sim_png
    .venv/bin/python benchmarks/bench_sim.py --parallel          # 2 drape processes at once (throughput)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import print_machine


# ---------------------------------------------------------------------------------------- fixtures
def load_body(pose: str = "rest") -> tuple[np.ndarray, np.ndarray]:
    """Mean anny body, (13718, 3) float64 vertices and (27420, 3) faces; pose 'rest' or 'walk'."""

    from garverse.core.compute import configure_threads


    configure_threads()
    from garverse.body.anny_body import get_body

    body = get_body()
    params = body.default_params()
    if pose == "walk":
        # A stride: left hip flexed forward (-Y is the front), right hip extended, left knee bent.
        q = params.pose_rotvec.clone()
        q[0, body.bone_index("upperleg01.L"), 0] = -0.55
        q[0, body.bone_index("upperleg01.R"), 0] = 0.30
        q[0, body.bone_index("lowerleg01.L"), 0] = 0.45
        params = type(params)(params.phenotypes, q, params.translation)
        verts = body.forward(params).vertices_posed[0]
    else:
        verts = body.forward(params).vertices_rest[0]
    return verts.detach().double().numpy(), np.asarray(body.faces, dtype=np.int64)


def skirt_tube(
    body_vertices: np.ndarray,
    num_rings: int = 50,
    num_segments: int = 100,
    z_top: float = 0.08,
    z_bottom: float = -0.40,
    ease_m: float = 0.02,
    flare: float = 0.35,
    torso_half_width_m: float = 0.25,
):
    """A flared skirt-like tube around the hips (grid topology, outward winding).

    Ring i at height z_i (z_top to z_bottom) is a circle centred on the torso slab's bounding-box
    centre with radius r_i = max_{j<=i} R(z_j) + ease + flare·(z_top - z_i), R(z) the largest
    horizontal distance of body vertices within 1 cm of z (|x| < torso_half_width_m excludes the hands).

    Returns:
        (TriMesh, waist ring vertex indices (num_segments,), hem ring indices).
    """
    from garverse.core.mesh import TriMesh

    zs = np.linspace(z_top, z_bottom, num_rings)
    torso = body_vertices[np.abs(body_vertices[:, 0]) < torso_half_width_m]
    slab = torso[np.abs(torso[:, 2] - z_top) < 0.01]
    centre = 0.5 * (slab[:, :2].min(0) + slab[:, :2].max(0))
    radii = []
    for z in zs:
        s = torso[np.abs(torso[:, 2] - z) < 0.01]
        radii.append(np.linalg.norm(s[:, :2] - centre, axis=1).max() if len(s) else 0.0)
    radii = np.maximum.accumulate(np.asarray(radii)) + ease_m + flare * (z_top - zs)
    theta = np.linspace(0.0, 2.0 * np.pi, num_segments, endpoint=False)
    verts = np.zeros((num_rings, num_segments, 3))
    verts[..., 0] = centre[0] + radii[:, None] * np.cos(theta)[None]
    verts[..., 1] = centre[1] + radii[:, None] * np.sin(theta)[None]
    verts[..., 2] = zs[:, None]
    faces = []
    for i in range(num_rings - 1):
        for j in range(num_segments):
            a = i * num_segments + j
            b = i * num_segments + (j + 1) % num_segments
            c = a + num_segments
            d = b + num_segments
            # Rings go down and angles counter-clockwise seen from +Z: (a, c, d) faces outward.
            faces += [[a, c, d], [a, d, b]]
    mesh = TriMesh(verts.reshape(-1, 3), np.asarray(faces))
    idx = np.arange(num_rings * num_segments).reshape(num_rings, num_segments)
    return mesh, idx[0], idx[-1]


# ---------------------------------------------------------------------------------------- pictures
def render_views(path: Path, garment_vertices, garment_faces, body_vertices, body_faces, size: int = 512) -> None:
    """Front (-Y) and side (+X) orthographic ray-cast views, body grey, garment blue, side by side."""
    import trimesh
    from PIL import Image

    body = trimesh.Trimesh(body_vertices, body_faces, process=False)
    cloth = trimesh.Trimesh(garment_vertices, garment_faces, process=False)
    lo = body_vertices.min(0) - 0.05
    hi = body_vertices.max(0) + 0.05
    zc = 0.5 * (lo[2] + hi[2])
    half = 0.5 * (hi[2] - lo[2])
    panels = []
    for view_dir, right in (((0, 1, 0), (1, 0, 0)), ((-1, 0, 0), (0, 1, 0))):
        d = np.asarray(view_dir, float)
        r = np.asarray(right, float)
        u = np.linspace(-half, half, size)
        v = np.linspace(zc + half, zc - half, size)
        uu, vv = np.meshgrid(u, v)
        origins = (uu[..., None] * r + vv[..., None] * np.array([0, 0, 1.0]) - 3.0 * d).reshape(-1, 3)
        dirs = np.broadcast_to(d, origins.shape)
        img = np.full((size * size, 3), 255.0)
        depth = np.full(size * size, np.inf)
        for mesh, colour in ((body, (200, 200, 200)), (cloth, (70, 110, 220))):
            locs, ray_idx, tri_idx = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
            if len(ray_idx) == 0:
                continue
            t = np.einsum("ij,j->i", locs - origins[ray_idx], d)
            closer = t < depth[ray_idx]
            ray_idx, tri_idx, t = ray_idx[closer], tri_idx[closer], t[closer]
            depth[ray_idx] = t
            shade = 0.35 + 0.65 * np.abs(mesh.face_normals[tri_idx] @ d)
            img[ray_idx] = np.asarray(colour)[None] * shade[:, None]
        panels.append(img.reshape(size, size, 3).astype(np.uint8))
    Image.fromarray(np.concatenate(panels, axis=1)).save(path)


# ---------------------------------------------------------------------------------------- one call
def run_one(kind: str, preset: str, seed: int, png_dir: str | None) -> dict:
    """Run one simulation in this process and return its figures (peak RSS of this process)."""
    from garverse.sim import api, config as sim_config

    cfg = sim_config.PRESETS[preset]
    body_v, body_f = load_body("rest")
    skirt, waist, _ = skirt_tube(body_v)
    t = time.perf_counter()
    if kind == "drape":
        res = api.drape(skirt, body_v, body_f, waist, cfg, seed=seed)
        final_body = body_v
    elif kind == "deform":
        posed_v, _ = load_body("walk")
        seq = np.stack([body_v, posed_v])
        # The waist ring follows the body: each waist vertex moves with the inverse-distance-weighted
        # displacement of its 16 nearest rest body vertices (a single nearest vertex distorts the ring
        # where the hip crease folds).
        from scipy.spatial import cKDTree

        dist, nearest = cKDTree(body_v).query(skirt.vertices[waist], k=16)
        w = 1.0 / np.maximum(dist, 1e-6)
        w /= w.sum(axis=1, keepdims=True)
        disp = seq[:, nearest] - seq[:1, nearest]  # (K, P, 16, 3)
        targets = skirt.vertices[waist][None] + np.einsum("pk,tpkd->tpd", w, disp)
        res = api.deform(skirt, seq, body_f, waist, cfg, pinned_targets_sequence=targets, seed=seed)
        final_body = posed_v
    elif kind == "wrinkle":
        # L_F is made from a draped garment (its rest shape stays the undraped one): drape first,
        # untimed, then time the wrinkle call alone.
        draped = api.drape(skirt, body_v, body_f, waist, sim_config.DRAPE_FAST, seed=seed)
        start = skirt.with_vertices(draped.vertices)
        t = time.perf_counter()
        res = api.wrinkle(start, body_v, body_f, cfg, seed, pinned=waist, rest_vertices=skirt.vertices)
        final_body = body_v
    else:
        raise ValueError(kind)
    call_s = time.perf_counter() - t
    if png_dir:
        Path(png_dir).mkdir(parents=True, exist_ok=True)
        render_views(Path(png_dir) / f"{kind}_{preset}_seed{seed}.png", res.vertices, skirt.faces, final_body, body_f)
        render_views(Path(png_dir) / f"input_{kind}.png", skirt.vertices, skirt.faces, body_v, body_f)
        if kind == "wrinkle":
            render_views(Path(png_dir) / "wrinkle_input_draped.png", start.vertices, skirt.faces, body_v, body_f)
    return {
        "kind": kind,
        "preset": preset,
        "num_vertices": skirt.num_vertices,
        "num_frames": res.num_frames,
        "call_s": call_s,
        "build_s": res.stats["build_time_s"],
        "s_per_frame": res.stats["s_per_frame"],
        "max_stretch": res.max_stretch,
        "mean_stretch": res.stats["mean_stretch"],
        "p99_stretch": res.stats["p99_stretch"],
        "max_stretch_z": float(res.vertices[res.stats["max_stretch_edge"], 2].mean()),
        "max_stretch_pinned": bool(np.isin(res.stats["max_stretch_edge"], waist).any()),
        "inside_before": res.stats["num_inside_before_pushout"],
        "inside_after": res.num_inside_body,
        "min_z": float(res.vertices[:, 2].min()),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def _spawn(kind, preset, seed, png_dir):
    cmd = [sys.executable, __file__, "--one", kind, "--preset", preset, "--seed", str(seed)]
    if png_dir:
        cmd += ["--png", png_dir]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)


def _collect(proc) -> dict:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark subprocess failed ({proc.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--kinds", default="drape,deform,wrinkle")
    ap.add_argument("--png", default=None, help="directory for front/side PNG views")
    ap.add_argument("--parallel", action="store_true", help="also run 2 drape processes at once")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--preset", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one, args.preset, args.seed, args.png)))
        return
    print_machine("each measurement in its own subprocess, torch 1 thread")
    presets = {"drape": "drape_fast", "deform": "deform_fast", "wrinkle": "wrinkle_fast"}
    rows = {}
    for kind in args.kinds.split(","):
        runs = [_collect(_spawn(kind, presets[kind], s, args.png if s == 0 else None)) for s in range(args.repeats)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if isinstance(runs[0][k], (int, float))}
        rows[kind] = med
        print(
            f"{kind:8s} preset={presets[kind]:12s} V={med['num_vertices']:.0f} frames={med['num_frames']:.0f} "
            f"s/frame={med['s_per_frame']:.3f} s/call={med['call_s']:.1f} (build {med['build_s']:.1f}) "
            f"peakRSS={med['peak_rss_mb']:.0f}MB max_stretch={med['max_stretch']:.3f} "
            f"p99_stretch={med['p99_stretch']:.3f} (worst edge z={med['max_stretch_z']:.2f}, "
            f"at a pin: {bool(med['max_stretch_pinned'])}) mean_stretch={med['mean_stretch']:.4f} "
            f"inside before/after={med['inside_before']:.0f}/{med['inside_after']:.0f}",
            flush=True,
        )
    if args.parallel:
        t = time.perf_counter()
        procs = [_spawn("drape", "drape_fast", s, None) for s in (10, 11)]
        par = [_collect(p) for p in procs]
        wall = time.perf_counter() - t
        print(f"2 drape processes in parallel: wall {wall:.1f} s, per-call {[round(r['call_s'], 1) for r in par]}")
    if rows:
        # One database sample = one simulation; two processes share the two cores.
        per_sample = statistics.mean(r["call_s"] for r in rows.values())
        print(f"estimate: {2 * 3600.0 / per_sample:.0f} simulated samples/hour with 2 processes "
              f"(mean call {per_sample:.1f} s over {', '.join(rows)}; assumes ideal 2-core scaling)")


if __name__ == "__main__":
    main()
