"""Time and peak memory of one render set (issue 2 item 9): a ~10k-vertex garment-like tube on the
13.7k-vertex mean anny body, 512x512. Printed, never asserted.

    .venv/bin/python benchmarks/bench_render.py [--repeats 7] [--backend auto|gl|raycast]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
import tracemalloc

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from _machine import print_machine


def _hip_tube(body_vertices: np.ndarray, num_rings: int = 63, num_around: int = 160):
    """An open tube (skirt-like, ~10k vertices) around the hips, fitted to the torso's extent."""
    from garverse.core import TriMesh

    torso = body_vertices[np.abs(body_vertices[:, 0]) < 0.22]
    rings = []
    for k, z in enumerate(np.linspace(0.02, -0.40, num_rings)):
        s = torso[np.abs(torso[:, 2] - z) < 0.03]
        c = 0.5 * (s.min(0) + s.max(0))
        a = 0.5 * (s.max(0) - s.min(0))[:2] + 0.025 + 0.06 * (k / (num_rings - 1)) ** 2
        t = np.linspace(0, -2 * np.pi, num_around, endpoint=False)  # clockwise from above: outward faces
        rings.append(np.stack([c[0] + a[0] * np.cos(t), c[1] + a[1] * np.sin(t), np.full_like(t, z)], 1))
    i = np.arange(num_around)
    faces = []
    for r in range(num_rings - 1):
        a0, a1 = r * num_around + i, r * num_around + (i + 1) % num_around
        faces += [np.stack([a0, a1, a0 + num_around], 1), np.stack([a1, a1 + num_around, a0 + num_around], 1)]
    return TriMesh(np.concatenate(rings), np.concatenate(faces))


def _time(fn, repeats: int) -> tuple[tuple[float, float], object]:
    """Median (wall, process CPU) seconds. CPU time (all threads, llvmpipe's included) is the
    steadier figure on a shared machine; wall time is what a worker waits."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return (float(np.median(walls)), float(np.median(cpus))), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backend", choices=["auto", "gl", "raycast"], default="auto")
    args = ap.parse_args(argv)
    print_machine()

    from garverse.body.anny_body import get_body
    from garverse.core import TriMesh
    from garverse.render.appearance import render_colour_image, sample_appearance
    from garverse.render.cameras import CameraConfig, sample_camera
    from garverse.render.rasterizer import gl_available, render_gbuffer
    from garverse.render.views import RenderConfig, render_sample, save_render_set, scene_meshes

    body_model = get_body()
    state = body_model.forward(body_model.default_params())
    body = TriMesh(state.vertices_posed[0].detach().numpy().astype(np.float64), body_model.faces)
    garment = _hip_tube(body.vertices)
    v = np.concatenate([body.vertices, garment.vertices])
    cam = sample_camera(np.random.default_rng(0), v.min(0), v.max(0), CameraConfig(),
                        points_world=v[::8])
    backend = args.backend
    if backend == "auto":
        backend = "gl" if gl_available() else "raycast"
    config = RenderConfig(backend=backend)
    meshes = scene_meshes(garment, body)
    print(f"backend={backend}  garment {garment.num_vertices} v / {garment.num_faces} f, "
          f"body {body.num_vertices} v / {body.num_faces} f, {cam.width}x{cam.height}")

    render_sample(garment, body, [], cam, np.random.default_rng(1), config)  # warm-up (context, images)
    rows = []
    t, _ = _time(lambda: render_gbuffer(meshes, cam, "smooth", backend), args.repeats)
    rows.append(("full-scene G-buffer (depth, normals, labels, face ids)", t))
    t, _ = _time(lambda: render_gbuffer(meshes[:1], cam, "smooth", backend), args.repeats)
    rows.append(("garment-alone G-buffer (amodal)", t))
    app = sample_appearance(np.random.default_rng(2), [m.label for m in meshes], config.appearance)
    t, _ = _time(lambda: render_colour_image(meshes, cam, app, backend), args.repeats)
    rows.append((f"colour image (supersample {config.appearance.supersample})", t))
    seeds = iter(range(100, 100 + args.repeats))
    t, rs = _time(lambda: render_sample(garment, body, [], cam, np.random.default_rng(next(seeds)), config),
                  args.repeats)
    rows.append(("render_sample total", t))
    with tempfile.TemporaryDirectory() as d:
        t, _ = _time(lambda: save_render_set(d, rs), args.repeats)
        size = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d))
    rows.append((f"save_render_set ({size / 1e6:.2f} MB on disk)", t))
    for name, (wall, cpu) in rows:
        print(f"  {name:<58s} median wall {wall * 1e3:8.1f} ms   cpu {cpu * 1e3:8.1f} ms")
    print(f"  load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")

    tracemalloc.start()
    render_sample(garment, body, [], cam, np.random.default_rng(3), config)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"  peak Python/numpy allocation during render_sample: {peak / 2**20:.1f} MiB")
    print(f"  process max RSS (incl. torch, anny, llvmpipe): "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
