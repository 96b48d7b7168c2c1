"""``ClothSimulator``: one garment against one (possibly moving) body collider, on newton's CPU solvers.

The garment is a ``TriMesh`` in the world frame (metres, Z-up). Its rest shape is its own rest
positions (or a given rest mesh of the same topology), entered per triangle: every rest triangle is
laid flat in 2D isometrically and given to Style3D as a panel, so rest edge lengths are exact and a
per-triangle rest override shortens them (used by :func:`garverse.sim.api.wrinkle` to buckle regions).

The body is a static triangle-mesh shape (``body=-1``) whose points and velocities we overwrite every
substep, followed by a BVH refit: newton then sees a deforming mesh collider. Its collision bounds are
set once to cover every body configuration the caller announces (``body_bounds_vertices``), because the
collision pipeline culls particles against the rest-pose box.

Warp runs every CPU kernel on one thread, so run one simulator per process (docs/simulation.md).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from garverse.core.extras import require_extra
from garverse.core.mesh import TriMesh
from garverse.sim.config import SimConfig

_WARP_READY = False


def _init_warp():
    """Import warp once, pointing its kernel cache at ``$WARP_CACHE_PATH`` when set.

    The first simulation on a machine compiles ~35 s of kernels; later processes load them.
    """
    global _WARP_READY
    import warp as wp

    if not _WARP_READY:
        cache = os.environ.get("WARP_CACHE_PATH")
        if cache:
            wp.config.kernel_cache_dir = cache
        # Module-load and timer lines go through warp's logger at INFO; keep our stages' output clean.
        wp.config.log_level = getattr(wp, "LOG_WARNING", 30)
        wp.init()
        _WARP_READY = True
    return wp


#: VBD's Rayleigh-like damping of membrane and bending (small: our velocity damping does the settling).
_VBD_TRI_DAMPING = 1.0e-2
_VBD_EDGE_DAMPING = 1.0e-3


def _kernels():
    """Our small warp kernels (their own module, imported only when a simulation runs)."""
    _init_warp()
    from garverse.sim import _kernels as k

    return k.wind_force_kernel, k.damp_velocity_kernel, k.set_pinned_kernel


def flatten_triangles(corners: np.ndarray) -> np.ndarray:
    """(F, 3, 2) isometric 2D layout of each (F, 3, 3) triangle: corner 0 at the origin, edge 0->1
    along +x, corner 2 in the upper half plane, so the signed 2D area is positive (both solvers drop
    triangles of non-positive rest area)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    e1 = b - a
    e2 = c - a
    len1 = np.linalg.norm(e1, axis=1)
    x_axis = e1 / np.maximum(len1, 1e-20)[:, None]
    cx = np.einsum("ij,ij->i", e2, x_axis)
    cy = np.linalg.norm(e2 - cx[:, None] * x_axis, axis=1)
    out = np.zeros((len(corners), 3, 2))
    out[:, 1, 0] = len1
    out[:, 2, 0] = cx
    out[:, 2, 1] = cy
    return out


def smooth_noise(points: np.ndarray, rng: np.random.Generator, amplitude: float, wavelength: float,
                 num_modes: int = 8) -> np.ndarray:
    """(N, 3) seeded smooth displacement field: a sum of random plane waves of the given wavelength.

    Per-vertex white noise is smoothed away by the first solver steps; a low-frequency field breaks a
    garment's symmetry at the scale of real folds. RMS amplitude per axis ≈ ``amplitude``.
    """
    k = rng.normal(size=(num_modes, 3))
    k *= (2.0 * math.pi / wavelength) / np.linalg.norm(k, axis=1, keepdims=True)
    phase = rng.uniform(0.0, 2.0 * math.pi, num_modes)
    direction = rng.normal(size=(num_modes, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    waves = np.sin(points @ k.T + phase)  # (N, M)
    return waves @ direction * (amplitude * math.sqrt(2.0 / num_modes) * math.sqrt(3.0))


def gust_profile(rng: np.random.Generator, num_terms: int = 3):
    """A seeded smooth function g(t) in [-1, 1]: normalised sum of sines of 0.3-2 Hz."""
    freqs = rng.uniform(0.3, 2.0, num_terms)
    phases = rng.uniform(0.0, 2.0 * math.pi, num_terms)
    amps = rng.uniform(0.5, 1.0, num_terms)
    amps = amps / amps.sum()

    def g(t: float) -> float:
        return float(np.sum(amps * np.sin(2.0 * math.pi * freqs * t + phases)))

    return g


class ClothSimulator:
    """A garment simulated against a body mesh collider.

    Args:
        garment: initial garment, (V, 3) world metres; faces outward-wound.
        body_vertices: (Vb, 3) initial body surface, world metres; body_faces: (Fb, 3).
        config: solver and material settings.
        rest_vertices: (V, 3) rest shape of the same topology (default: ``garment.vertices``).
        rest_face_corners: (F, 3, 3) per-triangle rest triangles, overriding ``rest_vertices`` for the
            membrane energy (used to shorten rest lengths locally; bending keeps ``rest_vertices``).
        pinned: (P,) vertex indices held kinematically (e.g. a skirt's waist ring).
        body_bounds_vertices: (N, 3) all body points the body will ever occupy (for the collider bounds);
            default ``body_vertices``.
        seed: seeds the initial perturbation and the gust profile.
    """

    def __init__(
        self,
        garment: TriMesh,
        body_vertices: np.ndarray,
        body_faces: np.ndarray,
        config: SimConfig,
        *,
        rest_vertices: np.ndarray | None = None,
        rest_face_corners: np.ndarray | None = None,
        pinned: np.ndarray | None = None,
        body_bounds_vertices: np.ndarray | None = None,
        seed: int = 0,
    ) -> None:
        wp = _init_warp()
        newton = require_extra("newton", "dataset")

        t0 = time.perf_counter()
        self.config = config
        self.faces = np.asarray(garment.faces, dtype=np.int64)
        self.num_vertices = garment.num_vertices
        rest = np.asarray(garment.vertices if rest_vertices is None else rest_vertices, dtype=np.float64)
        if rest.shape != garment.vertices.shape:
            raise ValueError(f"rest_vertices {rest.shape} do not match garment {garment.vertices.shape}")
        corners = rest[self.faces] if rest_face_corners is None else np.asarray(rest_face_corners, np.float64)
        if corners.shape != (len(self.faces), 3, 3):
            raise ValueError(f"rest_face_corners must be (F, 3, 3), got {corners.shape}")
        panel = flatten_triangles(corners)
        self.pinned = np.zeros(0, np.int64) if pinned is None else np.unique(np.asarray(pinned, np.int64))
        if len(self.pinned) and (self.pinned.min() < 0 or self.pinned.max() >= self.num_vertices):
            raise ValueError("pinned index out of range")
        rng = np.random.default_rng(seed)
        start = garment.vertices.copy()
        if config.initial_noise_m > 0:
            noise = smooth_noise(start, rng, config.initial_noise_m, config.initial_noise_wavelength_m)
            noise[self.pinned] = 0.0
            start += noise
        self._gust = gust_profile(rng)
        mat = config.material

        g = -config.gravity_m_s2 if config.gravity else 0.0
        builder = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=(0.0, 0.0, g))
        if config.solver == "style3d":
            from newton.solvers import style3d

            newton.solvers.SolverStyle3D.register_custom_attributes(builder)
            style3d.add_cloth_mesh(
                builder,
                pos=wp.vec3(0.0, 0.0, 0.0),
                rot=wp.quat_identity(),
                vel=wp.vec3(0.0, 0.0, 0.0),
                vertices=start.tolist(),
                indices=self.faces.ravel().tolist(),
                panel_verts=panel.reshape(-1, 2).tolist(),
                panel_indices=np.arange(3 * len(self.faces)).tolist(),
                density=mat.density_kg_m2,
                particle_radius=config.contact_radius_m,
                tri_aniso_ke=wp.vec3(*mat.stretch_stiffness),
                edge_aniso_ke=wp.vec3(*mat.bend_stiffness),
            )
        elif config.solver == "vbd":
            ke = float(mat.stretch_stiffness[0])
            builder.add_cloth_mesh(
                pos=wp.vec3(0.0, 0.0, 0.0),
                rot=wp.quat_identity(),
                scale=1.0,
                vel=wp.vec3(0.0, 0.0, 0.0),
                vertices=rest.tolist(),
                indices=self.faces.ravel().tolist(),
                density=mat.density_kg_m2,
                tri_ke=ke,
                tri_ka=ke,
                tri_kd=_VBD_TRI_DAMPING,
                edge_ke=mat.vbd_bend_stiffness,
                edge_kd=_VBD_EDGE_DAMPING,
                particle_radius=config.contact_radius_m,
            )
            if rest_face_corners is not None:
                if len(builder.tri_poses) != len(self.faces):
                    raise ValueError("degenerate garment triangles: cannot override their rest shape")
                # Same convention as newton's own rest geometry: D = [p1 - p0, p2 - p0] as columns.
                d = np.stack([panel[:, 1], panel[:, 2]], axis=-1)
                builder.tri_poses = np.linalg.inv(d).tolist()
                builder.tri_areas = (np.linalg.det(d) / 2.0).tolist()
            builder.particle_q = [wp.vec3(*p) for p in start.tolist()]
        else:
            raise ValueError(f"unknown solver {config.solver!r}")

        shape_cfg = newton.ModelBuilder.ShapeConfig(mu=mat.friction, margin=0.0, gap=config.contact_gap_m)
        self._body_mesh = newton.Mesh(
            np.asarray(body_vertices, np.float32), np.asarray(body_faces, np.int32).ravel(), compute_inertia=False
        )
        self._body_shape = builder.add_shape_mesh(body=-1, mesh=self._body_mesh, cfg=shape_cfg)
        if config.solver == "vbd":
            builder.color(include_bending=True)

        self.model = builder.finalize(device="cpu")
        self.model.soft_contact_ke = config.contact_stiffness
        self.model.soft_contact_kd = config.contact_damping
        self.model.soft_contact_mu = mat.friction
        self._set_body_bounds(body_vertices if body_bounds_vertices is None else body_bounds_vertices)

        if len(self.pinned):
            flags = self.model.particle_flags.numpy()
            flags[self.pinned] &= ~int(newton.ParticleFlags.ACTIVE)
            self.model.particle_flags = wp.array(flags, dtype=wp.int32, device="cpu")

        if config.solver == "style3d":
            # Its precompute prints a timing line through warp's ScopedTimer; stages log, they don't print.
            timer_was_enabled = wp.ScopedTimer.enabled
            wp.ScopedTimer.enabled = False
            try:
                self.solver = newton.solvers.SolverStyle3D(
                    self.model,
                    config=newton.solvers.SolverStyle3D.Config(
                        iterations=config.iterations, linear_iterations=config.linear_iterations
                    ),
                )
            finally:
                wp.ScopedTimer.enabled = timer_was_enabled
            if not config.self_contact:
                col = self.solver.collision
                col.stiff_vf = col.stiff_ee = col.stiff_ef = 0.0
        else:
            kwargs = {}
            if config.self_contact:
                kwargs = dict(
                    particle_enable_self_contact=True,
                    particle_self_contact_radius=mat.thickness_m * 0.5,
                    particle_self_contact_margin=mat.thickness_m * 1.5,
                )
            self.solver = newton.solvers.SolverVBD(self.model, iterations=config.iterations, **kwargs)

        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.pipeline = newton.CollisionPipeline(self.model, soft_contact_gap=config.contact_gap_m)
        self.contacts = self.pipeline.contacts()

        self._tri = self.model.tri_indices
        self._pinned_wp = wp.array(self.pinned.astype(np.int32), dtype=wp.int32, device="cpu")
        self._pinned_pos = start[self.pinned].copy()
        self._body_now = np.asarray(body_vertices, np.float64).copy()
        self.wind = config.wind
        """The wind applied from the next frame on (callers may switch a gust off mid-run)."""
        self.frame_dt = 1.0 / config.fps
        self.sim_time = 0.0
        self.num_frames = 0
        self.build_time_s = time.perf_counter() - t0

    # ---------------------------------------------------------------- body collider
    def _set_body_bounds(self, points: np.ndarray) -> None:
        """Collider bounds that contain every announced body configuration (plus the detection gap)."""
        wp = _init_warp()
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        pad = 2.0 * (self.config.contact_radius_m + self.config.contact_gap_m)
        lo = self.model.shape_collision_aabb_lower.numpy()
        hi = self.model.shape_collision_aabb_upper.numpy()
        lo[self._body_shape] = np.minimum(lo[self._body_shape], pts.min(0) - pad)
        hi[self._body_shape] = np.maximum(hi[self._body_shape], pts.max(0) + pad)
        self._bounds = (lo[self._body_shape].copy(), hi[self._body_shape].copy())
        self.model.shape_collision_aabb_lower.assign(wp.array(lo, dtype=wp.vec3, device="cpu"))
        self.model.shape_collision_aabb_upper.assign(wp.array(hi, dtype=wp.vec3, device="cpu"))
        radius = self.model.shape_collision_radius.numpy()
        radius[self._body_shape] = max(radius[self._body_shape], float(np.linalg.norm(hi - lo, axis=1).max()))
        self.model.shape_collision_radius.assign(wp.array(radius, dtype=float, device="cpu"))

    def _write_body(self, vertices: np.ndarray, velocities: np.ndarray) -> None:
        wp = _init_warp()
        mesh = self._body_mesh.mesh
        mesh.points.assign(wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device="cpu"))
        mesh.velocities.assign(wp.array(np.asarray(velocities, np.float32), dtype=wp.vec3, device="cpu"))
        mesh.refit()

    def _write_pinned(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        if not len(self.pinned):
            return
        wp = _init_warp()
        _, _, set_pinned = _kernels()
        wp.launch(
            set_pinned,
            dim=len(self.pinned),
            inputs=[
                self._pinned_wp,
                wp.array(np.asarray(positions, np.float32), dtype=wp.vec3, device="cpu"),
                wp.array(np.asarray(velocities, np.float32), dtype=wp.vec3, device="cpu"),
                self.state_0.particle_q,
                self.state_0.particle_qd,
            ],
            device="cpu",
        )

    # ---------------------------------------------------------------- stepping
    def step_frame(
        self,
        body_vertices_end: np.ndarray | None = None,
        pinned_targets_end: np.ndarray | None = None,
    ) -> None:
        """Advance one frame (``config.substeps`` solver steps).

        Args:
            body_vertices_end: (Vb, 3) body at the end of the frame; the body moves linearly from
                its current configuration over the substeps. None: the body stays still.
            pinned_targets_end: (P, 3) pinned-vertex positions at the end of the frame (order of
                ``self.pinned``, i.e. sorted indices); None: pinned vertices stay where they are.
        """
        wp = _init_warp()
        wind_kernel, damp_kernel, _ = _kernels()
        cfg = self.config
        n_sub = cfg.substeps
        dt = self.frame_dt / n_sub
        body_start = self._body_now
        moving = body_vertices_end is not None
        if moving:
            body_end = np.asarray(body_vertices_end, np.float64)
            body_vel = (body_end - body_start) / self.frame_dt
            lo, hi = self._bounds
            if np.any(body_end.min(0) < lo) or np.any(body_end.max(0) > hi):
                self._set_body_bounds(body_end)  # the body left the announced box: enlarge it
        pin_start = self._pinned_pos
        pin_moving = pinned_targets_end is not None and len(self.pinned)
        if pin_moving:
            pin_end = np.asarray(pinned_targets_end, np.float64)
            pin_vel = (pin_end - pin_start) / self.frame_dt
        else:
            pin_vel = np.zeros_like(pin_start)
        damp = math.exp(-cfg.material.damping_per_s * dt)
        w = self.wind
        wind_dir = np.asarray(w.direction, np.float64)
        wind_dir = wind_dir / max(np.linalg.norm(wind_dir), 1e-12)

        for k in range(n_sub):
            alpha = (k + 1) / n_sub
            if moving:
                self._write_body(body_start + alpha * (body_end - body_start), body_vel)
            if pin_moving:
                # The solver integrates inactive particles with the velocity we give them, so write the
                # substep-start target with the frame velocity.
                self._write_pinned(pin_start + (k / n_sub) * (pin_end - pin_start), pin_vel)
            elif len(self.pinned) and k == 0:
                self._write_pinned(pin_start, pin_vel)
            self.pipeline.collide(self.state_0, self.contacts)
            self.state_0.clear_forces()
            if w.speed_m_s > 0.0:
                speed = w.speed_m_s * (1.0 + w.gust * self._gust(self.sim_time + k * dt))
                wp.launch(
                    wind_kernel,
                    dim=self.model.tri_count,
                    inputs=[
                        self.state_0.particle_q,
                        self.state_0.particle_qd,
                        self._tri,
                        wp.vec3(*(wind_dir * speed).tolist()),
                        0.5 * w.air_density_kg_m3 * w.drag_coefficient,
                    ],
                    outputs=[self.state_0.particle_f],
                    device="cpu",
                )
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
            if damp < 1.0:
                wp.launch(damp_kernel, dim=self.model.particle_count,
                          inputs=[self.state_0.particle_qd, self.model.particle_flags, damp], device="cpu")
        if moving:
            self._body_now = body_end
        if pin_moving:
            self._pinned_pos = pin_end
        if len(self.pinned):
            self._write_pinned(self._pinned_pos, np.zeros_like(self._pinned_pos))
        self.sim_time += self.frame_dt
        self.num_frames += 1

    # ---------------------------------------------------------------- read-out
    @property
    def positions(self) -> np.ndarray:
        """(V, 3) float64 current garment positions (world metres)."""
        return self.state_0.particle_q.numpy().astype(np.float64)

    @property
    def body_vertices(self) -> np.ndarray:
        """(Vb, 3) the body as the collider currently holds it."""
        return self._body_now.copy()

    def max_speed(self) -> float:
        """Largest speed [m/s] over free (non-pinned) particles."""
        v = np.linalg.norm(self.state_0.particle_qd.numpy(), axis=1)
        if len(self.pinned):
            v[self.pinned] = 0.0
        return float(v.max(initial=0.0))

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.state_0.particle_q.numpy()).all())
