"""Warp kernels of the cloth simulator (kept apart: warp resolves kernel annotations from module
globals, so this module imports warp at the top and must not use postponed annotations)."""

import warp as wp

@wp.kernel
def wind_force_kernel(
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32, ndim=2),
    air_velocity: wp.vec3,
    half_rho_cd: float,
    f: wp.array(dtype=wp.vec3),
):
    # Quadratic drag on the normal component of the air velocity relative to the triangle,
    # F = ½ ρ C_d A |u_n| u_n, split equally over the corners. Sign-symmetric, so the face
    # orientation does not matter.
    t = wp.tid()
    i = tri[t, 0]
    j = tri[t, 1]
    k = tri[t, 2]
    c = wp.cross(q[j] - q[i], q[k] - q[i])
    area2 = wp.length(c)
    if area2 < 1.0e-12:
        return
    n = c / area2
    v = (qd[i] + qd[j] + qd[k]) / 3.0
    un = wp.dot(air_velocity - v, n)
    force = n * (half_rho_cd * 0.5 * area2 * un * wp.abs(un) / 3.0)
    wp.atomic_add(f, i, force)
    wp.atomic_add(f, j, force)
    wp.atomic_add(f, k, force)

@wp.kernel
def damp_velocity_kernel(qd: wp.array(dtype=wp.vec3), flags: wp.array(dtype=wp.int32), factor: float):
    i = wp.tid()
    if flags[i] & 1:  # ParticleFlags.ACTIVE
        qd[i] = qd[i] * factor

@wp.kernel
def set_pinned_kernel(
    idx: wp.array(dtype=wp.int32),
    target: wp.array(dtype=wp.vec3),
    target_vel: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
):
    t = wp.tid()
    q[idx[t]] = target[t]
    qd[idx[t]] = target_vel[t]

