"""Renderer geometry: projection boundary, analytic sphere, back faces, masks, backend agreement."""

import numpy as np
import pytest
import trimesh

from garverse.core import PerspectiveCamera, TriMesh
from garverse.render.rasterizer import (LabelledMesh, gl_available, gl_clip_to_pixels,
                                        opencv_to_gl_projection, pixel_rays_camera, render_gbuffer)

#: Tolerances, named once. The icosphere (subdivision 5, r = 0.25 m) lies up to ~5e-5 m inside the
#: true sphere; depth comparisons add that inset (measured from the mesh) divided by |n_z|.
PROJECTION_TOL_PX = 1e-6       # GL matrix vs PerspectiveCamera.project (float64 arithmetic)
DEPTH_TOL_M = 1e-5             # rendered vs analytic depth, beyond the tessellation inset
NORMAL_TOL_DEG = 0.5           # rendered smooth normals vs analytic sphere normals
SILHOUETTE_BAND_PX = 0.1       # pixel centres this close to the analytic silhouette may disagree
AREA_REL_TOL = 0.01            # mask area vs pi r_px^2
CENTROID_TOL_PX = 0.05         # mask centroid vs the projected sphere centre (on axis)
UNIT_TOL = 1e-5                # |n| - 1
CROSS_AGREE_FRACTION = 0.998   # GL vs ray casting: fraction of pixels with the same mesh / face
CROSS_NORMAL_TOL_DEG = 0.05    # GL vs ray casting normals on the same face
CROSS_DEPTH_TOL_M = 1e-5       # GL vs ray casting depth on the same face

BACKENDS = [
    pytest.param("gl", marks=pytest.mark.skipif(not gl_available(), reason="EGL context unavailable")),
    "raycast",
]

SPHERE_RADIUS = 0.25
SPHERE_DISTANCE = 2.0


def _sphere(radius=SPHERE_RADIUS, centre=(0.0, 0.0, SPHERE_DISTANCE)) -> TriMesh:
    s = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return TriMesh(np.asarray(s.vertices) + np.asarray(centre), np.asarray(s.faces))


def _axis_camera(width=160, height=150, f=300.0, cx=80.5, cy=70.5) -> PerspectiveCamera:
    """Identity extrinsics (world = camera frame); a pixel centre lies on the optical axis, and the
    principal point is off the image centre so a half-pixel or flip error shows."""
    return PerspectiveCamera(f, f * 1.02, cx, cy, width, height, np.eye(4))


def _max_inset(mesh: TriMesh, centre, radius) -> float:
    """Largest distance of the faceted surface inside the sphere (at face centroids, a close bound
    for near-equilateral faces)."""
    c = mesh.vertices[mesh.faces].mean(axis=1)
    return float(radius - np.linalg.norm(c - np.asarray(centre), axis=1).min())


def _analytic_sphere_hits(camera, centre, radius, far=False):
    """Per-pixel (hit mask, depth, outward normal) of the exact sphere's near (or far) intersection,
    rays through pixel centres."""
    d = pixel_rays_camera(camera)
    c = np.asarray(centre, dtype=np.float64)
    b = d @ c
    dd = np.einsum("...i,...i->...", d, d)
    disc = b * b - dd * (c @ c - radius**2)
    hit = disc >= 0
    t = (b + (1.0 if far else -1.0) * np.sqrt(np.clip(disc, 0, None))) / dd
    n = (d * t[..., None] - c) / radius
    return hit, np.where(hit, t, 0.0), n


def _angle_deg(a, b):
    cos = np.clip(np.einsum("...i,...i->...", a, b) /
                  (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def test_gl_projection_matches_camera_project(rng):
    cam = PerspectiveCamera.look_at(np.array([0.3, -2.5, 0.4]), np.array([0.0, 0.0, 0.1]),
                                    np.array([0.0, 0.0, 1.0]), 40.0, 320, 240)
    cam = PerspectiveCamera(cam.fx * 1.1, cam.fy, 150.25, 131.75, 320, 240, cam.world_to_camera)
    pts = rng.uniform(-0.6, 0.6, (500, 3))
    near, far = 0.5, 10.0
    proj = opencv_to_gl_projection(cam, near, far)
    pc = cam.world_to_camera_points(pts)
    clip = np.concatenate([pc, np.ones((len(pc), 1))], axis=1) @ proj.T
    uv_ref, z_ref = cam.project(pts)
    assert np.abs(gl_clip_to_pixels(clip, cam.width, cam.height) - uv_ref).max() < PROJECTION_TOL_PX
    np.testing.assert_allclose(clip[:, 3], z_ref, atol=1e-12)
    # Depth range: camera z = near -> NDC -1, far -> +1.
    ends = np.array([[0.0, 0.0, near, 1.0], [0.0, 0.0, far, 1.0]]) @ proj.T
    np.testing.assert_allclose(ends[:, 2] / ends[:, 3], [-1.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_mask_depth_normals(backend):
    cam = _axis_camera()
    centre = (0.0, 0.0, SPHERE_DISTANCE)
    g = render_gbuffer([LabelledMesh(_sphere(), 2)], cam, "smooth", backend)
    hit, depth_ref, n_ref = _analytic_sphere_hits(cam, centre, SPHERE_RADIUS)

    # Silhouette: on axis the sphere projects to an ellipse (fx != fy) of semi-axes f * r / sqrt(d^2 - r^2).
    k = SPHERE_RADIUS / np.sqrt(SPHERE_DISTANCE**2 - SPHERE_RADIUS**2)
    area_ref = np.pi * (cam.fx * k) * (cam.fy * k)
    mask = g.is_foreground
    assert abs(mask.sum() - area_ref) / area_ref < AREA_REL_TOL
    jj, ii = np.nonzero(mask)
    assert abs(ii.mean() + 0.5 - cam.cx) < CENTROID_TOL_PX
    assert abs(jj.mean() + 0.5 - cam.cy) < CENTROID_TOL_PX
    # Pixel-exact: disagreements only within a hair of the analytic silhouette.
    u = np.arange(cam.width) + 0.5
    v = np.arange(cam.height) + 0.5
    rho = np.hypot((u[None, :] - cam.cx) / (cam.fx * k), (v[:, None] - cam.cy) / (cam.fy * k))
    bad = mask != hit
    assert np.all(np.abs(rho[bad] - 1.0) * cam.fx * k < SILHOUETTE_BAND_PX)

    inset = _max_inset(_sphere(), centre, SPHERE_RADIUS)
    centre_px = (int(cam.cy), int(cam.cx))
    assert abs(g.depth[centre_px] - (SPHERE_DISTANCE - SPHERE_RADIUS)) < DEPTH_TOL_M + inset
    # Away from the silhouette: at grazing rays the facets' inset becomes a large depth and normal
    # difference, which is tessellation, not rasterisation.
    inner = mask & hit & (n_ref[..., 2] < -0.3)
    err = np.abs(g.depth[inner] - depth_ref[inner])
    rays = pixel_rays_camera(cam)[inner]
    cos_incidence = np.abs(np.einsum("ij,ij->i", n_ref[inner], rays)) / np.linalg.norm(rays, axis=1)
    assert np.all(err < DEPTH_TOL_M + inset / cos_incidence)
    # The faceted surface is never in front of the true sphere.
    assert np.all(g.depth[inner] > depth_ref[inner] - DEPTH_TOL_M)
    assert np.all(g.depth[~mask] == 0)
    assert _angle_deg(g.normals_camera[inner], n_ref[inner]).max() < NORMAL_TOL_DEG
    assert np.abs(np.linalg.norm(g.normals_camera[mask], axis=-1) - 1.0).max() < UNIT_TOL
    assert np.all(g.normals_camera[mask][:, 2] < 0)  # facing the camera
    assert not g.is_backface.any()
    assert set(np.unique(g.labels)) == {0, 2}
    assert np.all(g.mesh_index[mask] == 0) and np.all(g.face_index[mask] >= 0)
    assert np.all(g.face_index[~mask] == -1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_open_hemisphere_backfaces_flipped(backend):
    cam = _axis_camera()
    sphere = _sphere()
    centroid_z = sphere.vertices[sphere.faces].mean(axis=1)[:, 2]
    far_half = TriMesh(sphere.vertices, sphere.faces[centroid_z > SPHERE_DISTANCE])
    near_half = TriMesh(sphere.vertices, sphere.faces[centroid_z < SPHERE_DISTANCE])
    hit, _, n_ref = _analytic_sphere_hits(cam, (0.0, 0.0, SPHERE_DISTANCE), SPHERE_RADIUS)

    g = render_gbuffer([LabelledMesh(far_half, 2)], cam, "smooth", backend)
    fg = g.is_foreground
    # Seen from the camera we look into the bowl: every visible pixel is the inside (back) of a face.
    assert fg.sum() > 1000 and np.all(g.is_backface == fg)
    # Flipped normals point toward the camera; on the bowl's inside that is minus the outward normal
    # at the far intersection of the ray.
    _, _, n_far = _analytic_sphere_hits(cam, (0.0, 0.0, SPHERE_DISTANCE), SPHERE_RADIUS, far=True)
    inner = fg & hit & (n_far[..., 2] > 0.3)
    assert _angle_deg(g.normals_camera[inner], -n_far[inner]).max() < NORMAL_TOL_DEG
    assert np.all(g.normals_camera[fg][:, 2] < 0)

    g_near = render_gbuffer([LabelledMesh(near_half, 2)], cam, "smooth", backend)
    assert g_near.is_foreground.sum() > 1000 and not g_near.is_backface.any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_occluder_reduces_visible_not_amodal(backend):
    cam = _axis_camera()
    target = _sphere()
    occluder = _sphere(radius=0.08, centre=(0.06, 0.02, 1.4))
    full = render_gbuffer([LabelledMesh(target, 2), LabelledMesh(occluder, 1)], cam, "flat", backend)
    alone = render_gbuffer([LabelledMesh(target, 2)], cam, "flat", backend)
    occ = render_gbuffer([LabelledMesh(occluder, 1)], cam, "flat", backend)
    visible, amodal = full.labels == 2, alone.is_foreground
    assert np.all(visible <= amodal)
    assert visible.sum() < amodal.sum()
    # The occluder lies wholly in front of and inside the target's silhouette.
    assert np.array_equal(visible, amodal & ~occ.is_foreground)
    assert np.array_equal(full.labels == 1, occ.is_foreground)
    assert np.array_equal(full.is_foreground, amodal)


def _cross_scene():
    sphere = _sphere(radius=0.3, centre=(0.0, 0.0, 0.0))
    tube = trimesh.creation.cylinder(radius=0.4, height=0.5, sections=96)
    keep = np.abs(tube.face_normals[:, 2]) < 0.5  # drop the caps: an open tube, seen inside and out
    tube = TriMesh(np.asarray(tube.vertices) + [0.05, 0.0, -0.1], np.asarray(tube.faces)[keep])
    cam = PerspectiveCamera.look_at(np.array([0.4, -2.0, 0.9]), np.array([0.0, 0.0, -0.05]),
                                    np.array([0.0, 0.0, 1.0]), 45.0, 128, 112)
    return [LabelledMesh(tube, 2), LabelledMesh(sphere, 1)], cam


@pytest.mark.skipif(not gl_available(), reason="EGL context unavailable")
@pytest.mark.parametrize("mode", ["smooth", "flat"])
def test_gl_matches_raycast_reference(mode):
    meshes, cam = _cross_scene()
    a = render_gbuffer(meshes, cam, mode, "gl")
    b = render_gbuffer(meshes, cam, mode, "raycast")
    same = (a.mesh_index == b.mesh_index) & (a.face_index == b.face_index)
    assert same.mean() > CROSS_AGREE_FRACTION
    both = same & a.is_foreground
    assert both.sum() > 2000 and a.is_backface[both].any()  # the tube's inside is in view
    assert np.array_equal(a.is_backface[both], b.is_backface[both])
    assert np.array_equal(a.labels[same], b.labels[same])
    assert np.abs(a.depth[both] - b.depth[both]).max() < CROSS_DEPTH_TOL_M
    assert _angle_deg(a.normals_camera[both], b.normals_camera[both]).max() < CROSS_NORMAL_TOL_DEG


def _render_in_child(backend):
    cam = _axis_camera(width=32, height=32, f=60.0, cx=16.0, cy=16.0)
    try:
        return int(render_gbuffer([LabelledMesh(_sphere(), 2)], cam, "flat", backend).is_foreground.sum())
    except Exception as exc:
        return type(exc).__name__


@pytest.mark.skipif(not gl_available(), reason="EGL context unavailable")
def test_forked_child_fails_loudly_or_falls_back():
    """Mesa's EGL hangs in a child forked after the parent initialised it: "gl" must raise and
    "auto" must fall back to ray casting, never hang."""
    import multiprocessing as mp

    expected = _render_in_child("gl")  # this process owns an EGL context now
    with mp.get_context("fork").Pool(1) as pool:
        auto = pool.apply_async(_render_in_child, ("auto",)).get(timeout=120)
        gl = pool.apply_async(_render_in_child, ("gl",)).get(timeout=120)
    assert gl == "ForkedEGLError"
    assert auto == expected


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_back_layer_is_the_far_intersection(backend):
    """The farthest layer of a closed sphere: the analytic far ray-sphere intersection, normals
    pointing away from the camera, deeper than the front layer on every pixel, same coverage."""
    cam = _axis_camera()
    centre = (0.0, 0.0, SPHERE_DISTANCE)
    sphere = _sphere()
    front = render_gbuffer([LabelledMesh(sphere, 2)], cam, "smooth", backend)
    back = render_gbuffer([LabelledMesh(sphere, 2)], cam, "smooth", backend, layer="farthest")
    hit, depth_ref, n_ref = _analytic_sphere_hits(cam, centre, SPHERE_RADIUS, far=True)
    mask = back.is_foreground
    # Same rays: a closed surface is met twice wherever it is met at all.
    assert np.array_equal(mask, front.is_foreground)
    assert np.all(back.depth[mask] > front.depth[mask]) and np.all(back.depth[~mask] == 0)
    centre_px = (int(cam.cy), int(cam.cx))  # the optical axis: far point at d + r
    inset = _max_inset(sphere, centre, SPHERE_RADIUS)
    assert abs(back.depth[centre_px] - (SPHERE_DISTANCE + SPHERE_RADIUS)) < DEPTH_TOL_M + inset
    inner = mask & hit & (n_ref[..., 2] > 0.3)
    rays = pixel_rays_camera(cam)[inner]
    cos_incidence = np.abs(np.einsum("ij,ij->i", n_ref[inner], rays)) / np.linalg.norm(rays, axis=1)
    err = np.abs(back.depth[inner] - depth_ref[inner])
    assert inner.sum() > 0.8 * mask.sum() and np.all(err < DEPTH_TOL_M + inset / cos_incidence)
    # The faceted surface is inside the sphere: its far side is never beyond the true one.
    assert np.all(back.depth[inner] < depth_ref[inner] + DEPTH_TOL_M)
    # Outward normals of the far side, i.e. pointing away from the camera; none is a back face.
    assert _angle_deg(back.normals_camera[inner], n_ref[inner]).max() < NORMAL_TOL_DEG
    assert np.all(back.normals_camera[inner][:, 2] > 0)
    assert np.abs(np.linalg.norm(back.normals_camera[mask], axis=-1) - 1.0).max() < UNIT_TOL
    assert not back.is_backface.any()
    assert np.all(back.mesh_index[mask] == 0) and np.all(back.labels[mask] == 2)
    # The two layers see different faces (front and back halves of the sphere).
    fz = sphere.vertices[sphere.faces].mean(axis=1)[:, 2]
    assert np.all(fz[back.face_index[inner]] > SPHERE_DISTANCE)
    assert np.all(fz[front.face_index[inner]] < SPHERE_DISTANCE)


@pytest.mark.parametrize("backend", BACKENDS)
def test_back_layer_of_single_sheet_and_flat_normals(backend):
    """Where a ray meets one sheet (the bowl of a far hemisphere) both layers hold it, with opposite
    normals; flat back-layer normals never face the camera (n . ray >= 0)."""
    cam = _axis_camera()
    sphere = _sphere()
    far_half = TriMesh(sphere.vertices, sphere.faces[sphere.vertices[sphere.faces].mean(axis=1)[:, 2] > SPHERE_DISTANCE])
    front = render_gbuffer([LabelledMesh(far_half, 2)], cam, "flat", backend)
    back = render_gbuffer([LabelledMesh(far_half, 2)], cam, "flat", backend, layer="farthest")
    fg = front.is_foreground
    assert fg.sum() > 1000 and np.array_equal(back.is_foreground, fg)
    same = fg & (front.face_index == back.face_index)
    assert same.mean() / fg.mean() > 0.99
    np.testing.assert_allclose(back.depth[same], front.depth[same], atol=CROSS_DEPTH_TOL_M)
    np.testing.assert_allclose(back.normals_camera[same], -front.normals_camera[same], atol=1e-6)
    # From the camera we see the bowl's inside (back faces); from behind, its outside.
    assert np.all(front.is_backface[fg]) and not back.is_backface.any()
    rays = pixel_rays_camera(cam)
    assert np.all(np.einsum("ij,ij->i", back.normals_camera[fg], rays[fg]) >= 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_back_layer_of_open_tube_is_its_far_wall(backend):
    """An open tube (a garment without caps) seen across its axis: the back layer is the far wall
    at depth d + sqrt(R^2 - x^2) along the central row, its outside seen from behind."""
    radius, dist = 0.3, 2.0
    t = trimesh.creation.cylinder(radius=radius, height=0.8, sections=256)
    keep = np.abs(t.face_normals[:, 2]) < 0.5
    # World = camera frame; the tube's axis along camera y (image vertical), centre at depth dist.
    rot = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    tube = TriMesh(np.asarray(t.vertices) @ rot.T + [0.0, 0.0, dist], np.asarray(t.faces)[keep])
    cam = _axis_camera()
    back = render_gbuffer([LabelledMesh(tube, 2)], cam, "smooth", backend, layer="farthest")
    front = render_gbuffer([LabelledMesh(tube, 2)], cam, "smooth", backend)
    row = int(cam.cy)
    x = (np.arange(cam.width) + 0.5 - cam.cx) / cam.fx  # ray x at z = 1
    # Ray (x, 0, 1) s meets x^2 + (z - dist)^2 = R^2 at s = (dist +- sqrt(dist^2 - (1 + x^2)(dist^2 - R^2))) / (1 + x^2).
    disc = dist**2 - (1 + x**2) * (dist**2 - radius**2)
    cols = np.nonzero(disc > 0.05 * radius**2)[0]
    s_far = (dist + np.sqrt(disc[cols])) / (1 + x[cols] ** 2)
    s_near = (dist - np.sqrt(disc[cols])) / (1 + x[cols] ** 2)
    chord_sag = radius * (1 - np.cos(np.pi / 256))  # polygon inset of a 256-gon
    assert len(cols) > 20
    assert np.all(np.abs(back.depth[row, cols] - s_far) < chord_sag / 0.2 + DEPTH_TOL_M)
    assert np.all(np.abs(front.depth[row, cols] - s_near) < chord_sag / 0.2 + DEPTH_TOL_M)
    assert np.all(back.normals_camera[row, cols, 2] > 0) and not back.is_backface[row, cols].any()
    assert not front.is_backface[row, cols].any()
