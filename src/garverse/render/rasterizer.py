"""Exact (non-antialiased) G-buffer rendering of labelled meshes through a pinhole camera.

Two backends behind one interface (``render_gbuffer``):

- ``"gl"``: moderngl over an EGL standalone context (Mesa llvmpipe on CPU machines). Fast.
- ``"raycast"``: open3d ``RaycastingScene`` (Embree), one ray per pixel centre. Slower, needs no GL;
  it is both the fallback and the reference the GL path is tested against.

Conventions follow docs/conventions.md exactly: OpenCV camera frame (+x right, +y down, +z forward),
pixel (col i, row j) sampled at its centre (i + 0.5, j + 0.5), depth = camera z in metres (0 where
empty), normals unit in the camera frame and turned toward the camera (n . p_camera < 0 for the
visible side). The OpenCV -> GL conversion happens only in :func:`opencv_to_gl_projection`.

``layer="farthest"`` renders the last surface along each pixel-centre ray instead of the first
(the back layer of a garment, as PIFuHD / ICON back normal maps): GL reverses its depth test, ray
casting keeps the largest of all intersections (``RaycastingScene.list_intersections``); both use
the same rays as the ordinary render, so front and back maps are pixel-aligned, and the back
layer's normals are turned away from the camera (as a viewer behind the object would see them).
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from garverse.core.camera import PerspectiveCamera
from garverse.core.extras import require_extra
from garverse.core.mesh import TriMesh
from garverse.geometry.normals import face_normals, vertex_normals

logger = logging.getLogger(__name__)

Backend = Literal["auto", "gl", "raycast"]
NormalMode = Literal["smooth", "flat"]
DepthLayer = Literal["nearest", "farthest"]
"""Which surface along each pixel ray a render keeps: "nearest" is the ordinary (front) render;
"farthest" keeps the last surface along the ray (the back layer of a closed or layered object)
and turns its normal *away* from the camera, as a viewer behind the object would see it."""

#: Label map values (docs/rendering.md): background, body, the target garment, and other garments
#: worn with it (3, 4, ... in the order given).
LABEL_BACKGROUND = 0
LABEL_BODY = 1
LABEL_TARGET_GARMENT = 2
LABEL_OTHER_GARMENT_FIRST = 3


@dataclass(frozen=True)
class LabelledMesh:
    """A world-frame mesh with the integer label it writes into label maps.

    Attributes:
        mesh: world frame, metres.
        label: >= 1 (0 is background); several meshes may share a label.
        vertex_normals_world: optional (V, 3) unit vertex normals, world frame; computed
            (area-weighted) when absent. Pass them to share one computation across several renders.
    """

    mesh: TriMesh
    label: int
    vertex_normals_world: np.ndarray | None = None

    def __post_init__(self) -> None:
        if int(self.label) < 1:
            raise ValueError(f"mesh labels must be >= 1 (0 is background), got {self.label}")
        if self.vertex_normals_world is not None and np.shape(self.vertex_normals_world) != (
                self.mesh.num_vertices, 3):
            raise ValueError("vertex_normals_world must be (V, 3)")

    def with_normals(self) -> "LabelledMesh":
        """The same mesh with its vertex normals computed once and attached."""
        if self.vertex_normals_world is not None:
            return self
        return LabelledMesh(self.mesh, self.label, vertex_normals(self.mesh.vertices, self.mesh.faces))

    def smooth_normals_world(self) -> np.ndarray:
        if self.vertex_normals_world is not None:
            return np.asarray(self.vertex_normals_world, dtype=np.float64)
        return vertex_normals(self.mesh.vertices, self.mesh.faces)


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel result of one render. Shapes (H, W[, 3]); rows top to bottom (image order).

    The surface of a pixel is the nearest along its ray, or the farthest for a
    ``layer="farthest"`` render (see :func:`render_gbuffer`), whose viewer looks from behind.

    Attributes:
        depth: float32 camera-frame z, metres; 0 where no surface.
        points_camera: (H, W, 3) float32 camera-frame surface points (the pixel-centre ray scaled
            to ``depth``), metres; 0 where empty.
        normals_camera: (H, W, 3) float32 unit normals in the camera frame (OpenCV axes), turned
            toward the viewer (the camera; for the farthest layer, away from it) when the viewer
            sees the back of a face; 0 where empty.
        is_backface: bool, True where the side the viewer sees is the back (inside) of a face.
        labels: int32 label of the visible mesh; 0 background.
        mesh_index: int32 index into the input mesh list; -1 where empty.
        face_index: int32 face index within that mesh; -1 where empty.
    """

    depth: np.ndarray
    points_camera: np.ndarray
    normals_camera: np.ndarray
    is_backface: np.ndarray
    labels: np.ndarray
    mesh_index: np.ndarray
    face_index: np.ndarray

    @property
    def is_foreground(self) -> np.ndarray:
        """(H, W) bool: some surface is visible."""
        return self.mesh_index >= 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape


def opencv_to_gl_projection(camera: PerspectiveCamera, near: float, far: float) -> np.ndarray:
    """(4, 4) float64 matrix: OpenCV camera-frame points -> GL clip coordinates.

    The single place where OpenCV meets GL. NDC is chosen as ``x_ndc = 2u/W - 1``,
    ``y_ndc = 2v/H - 1`` (no y flip): GL window row y then *is* image row v, so the framebuffer's
    memory order (bottom row first in GL's terms) is image order (top row first) and GL's
    pixel-centre sampling at (i + 0.5, j + 0.5) is the convention's pixel centre. ``z_ndc`` maps camera
    z in [near, far] to [-1, 1]; ``w_clip = z``. Because v grows with camera +y, a face whose outward
    normal points at the camera (n_z < 0) appears clockwise in window coordinates.
    """
    if not 0.0 < near < far:
        raise ValueError(f"need 0 < near < far, got {near}, {far}")
    w, h = float(camera.width), float(camera.height)
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * camera.fx / w
    p[0, 2] = 2.0 * camera.cx / w - 1.0
    p[1, 1] = 2.0 * camera.fy / h
    p[1, 2] = 2.0 * camera.cy / h - 1.0
    p[2, 2] = (far + near) / (far - near)
    p[2, 3] = -2.0 * far * near / (far - near)
    p[3, 2] = 1.0
    return p


def gl_clip_to_pixels(clip: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 4) clip coordinates -> (N, 2) pixel coordinates (u, v) under the NDC choice above."""
    ndc = clip[:, :2] / clip[:, 3:4]
    return np.stack([(ndc[:, 0] + 1.0) * 0.5 * width, (ndc[:, 1] + 1.0) * 0.5 * height], axis=1)


def _near_far(meshes: Sequence[LabelledMesh], camera: PerspectiveCamera) -> tuple[float, float]:
    """Depth range hugging the scene, so the 24-bit depth buffer resolves millimetre layers
    (a garment 2 mm over the skin) at several metres."""
    z = np.concatenate([camera.world_to_camera_points(m.mesh.vertices)[:, 2] for m in meshes]
                       + [np.zeros(0)])
    z_max = float(z.max()) if z.size else 1.0
    far = max(z_max * 1.05 + 1e-3, 1e-2)
    z_front = z[z > 0]
    near = float(z_front.min()) * 0.9 if z_front.size else far * 1e-3
    # Geometry behind the camera is clipped by GL and missed by rays alike.
    return max(near, far * 1e-4), far


# --------------------------------------------------------------------------------------------
# GL backend
# --------------------------------------------------------------------------------------------

_VERTEX_SHADER = """
#version 330
uniform mat4 u_proj;
in vec3 in_pos;      // camera frame, metres
in vec3 in_normal;   // camera frame, unit (per vertex, or per corner for flat shading)
out vec3 v_pos;
out vec3 v_normal;
void main() {
    v_pos = in_pos;
    v_normal = in_normal;
    gl_Position = u_proj * vec4(in_pos, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform float u_label;
uniform float u_mesh_index;
uniform float u_view_sign;  // +1: nearest layer (viewer at the camera); -1: farthest (viewer behind)
in vec3 v_pos;
in vec3 v_normal;
// Two float attachments cleared to 0, so empty pixels decode to depth 0, label 0, ids -1.
// Ids are stored + 1 as floats: exact below 2^24 faces.
layout(location = 0) out vec4 out_ids;      // camera z, label, mesh index + 1, face index + 1
layout(location = 1) out vec4 out_normal;   // xyz camera-facing normal, w = is_backface
void main() {
    // front_face is set to CW (see opencv_to_gl_projection), so gl_FrontFacing means the outward
    // side of the face is toward the camera. The viewer of the farthest layer looks from behind
    // (along +z), so for it the outward side shows when the face is *not* front facing.
    bool outside_seen = (u_view_sign > 0.0) ? gl_FrontFacing : !gl_FrontFacing;
    vec3 n = normalize(v_normal);
    if (!outside_seen) n = -n;
    out_ids = vec4(v_pos.z, u_label, u_mesh_index + 1.0, float(gl_PrimitiveID) + 1.0);
    out_normal = vec4(n, outside_seen ? 0.0 : 1.0);
}
"""


class _GLState:
    """One EGL context per process (a context does not survive fork), its program and framebuffers."""

    def __init__(self) -> None:
        moderngl = require_extra("moderngl", "dataset")  # heavy/optional: imported where used

        self.moderngl = moderngl
        self.ctx = moderngl.create_standalone_context(backend="egl")
        self.program = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self._fbos: dict[tuple[int, int], tuple] = {}

    def framebuffer(self, width: int, height: int):
        key = (width, height)
        if key not in self._fbos:
            colour = [self.ctx.texture((width, height), 4, dtype="f4") for _ in range(2)]
            depth = self.ctx.depth_renderbuffer((width, height))
            self._fbos[key] = (self.ctx.framebuffer(color_attachments=colour, depth_attachment=depth),
                               colour, depth)
            # Keep at most a few sizes alive (thumbnails, maps, supersampled colour).
            if len(self._fbos) > 4:
                old = next(iter(self._fbos))
                fbo, cols, dep = self._fbos.pop(old)
                fbo.release(); dep.release()
                for c in cols:
                    c.release()
        return self._fbos[key][0]


_GL_STATE: dict[int, _GLState] = {}
#: Pid of the process that first initialised EGL here; a forked child inherits it.
_GL_OWNER_PID: list[int] = []
_GL_AVAILABLE: dict[int, bool] = {}


class ForkedEGLError(RuntimeError):
    """EGL was initialised before this process was forked from its parent."""


def _gl_state() -> _GLState:
    pid = os.getpid()
    if _GL_OWNER_PID and _GL_OWNER_PID[0] != pid:
        # Mesa's EGL/llvmpipe state does not survive fork(): creating a context in the child hangs
        # (seen with Mesa 22.3), even after the parent released its context. Fail loudly instead.
        raise ForkedEGLError(
            f"EGL was initialised in process {_GL_OWNER_PID[0]} before it forked this one; use a "
            "'spawn' or 'forkserver' multiprocessing context for render workers")
    if pid not in _GL_STATE:
        _GL_STATE[pid] = _GLState()
        _GL_OWNER_PID[:] = [pid]
    return _GL_STATE[pid]


def gl_available() -> bool:
    """True when an EGL context can be created in this process (checked once per process)."""
    pid = os.getpid()
    if pid not in _GL_AVAILABLE:
        try:
            _gl_state()
            _GL_AVAILABLE[pid] = True
        except Exception as exc:  # any failure (no libEGL, no device, forked) means: ray cast
            logger.warning("EGL rendering unavailable (%s); falling back to ray casting", exc)
            _GL_AVAILABLE[pid] = False
    return _GL_AVAILABLE[pid]


def _corner_array(lm: LabelledMesh, camera: PerspectiveCamera, mode: NormalMode) -> np.ndarray:
    """Unindexed (3F, 6) float32 camera-frame positions and normals, one row per face corner.

    Unindexed so flat shading and gl_PrimitiveID (= face index) need no special cases.
    """
    mesh = lm.mesh
    r = camera.world_to_camera[:3, :3]
    pos = camera.world_to_camera_points(mesh.vertices).astype(np.float32)
    corners = mesh.faces.reshape(-1)
    out = np.empty((len(corners), 6), np.float32)
    out[:, :3] = pos[corners]
    if mode == "smooth":
        out[:, 3:] = (lm.smooth_normals_world() @ r.T).astype(np.float32)[corners]
    else:
        out[:, 3:] = np.repeat((face_normals(mesh.vertices, mesh.faces) @ r.T).astype(np.float32), 3, axis=0)
    return out


def _render_gl(meshes: Sequence[LabelledMesh], camera: PerspectiveCamera, mode: NormalMode,
               layer: DepthLayer = "nearest") -> GBuffer:
    st = _gl_state()
    ctx, prog = st.ctx, st.program
    w, h = camera.width, camera.height
    fbo = st.framebuffer(w, h)
    fbo.use()
    ctx.enable(st.moderngl.DEPTH_TEST)
    ctx.disable(st.moderngl.CULL_FACE)
    ctx.front_face = "cw"
    # The farthest layer reverses the depth test (keep the largest window depth, cleared to 0):
    # the same rays and pixel centres as the ordinary render, the last fragment along each.
    farthest = layer == "farthest"
    ctx.depth_func = ">" if farthest else "<"
    # Float attachments clear to (0, 0, 0, 0) exactly; ids are decoded with w/coverage below.
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=0.0 if farthest else 1.0)
    near, far = _near_far(meshes, camera)
    prog["u_proj"].write(opencv_to_gl_projection(camera, near, far).T.astype(np.float32).tobytes())
    prog["u_view_sign"].value = -1.0 if farthest else 1.0
    for k, lm in enumerate(meshes):
        if lm.mesh.num_faces == 0:
            continue
        vbo = ctx.buffer(_corner_array(lm, camera, mode).tobytes())
        vao = ctx.vertex_array(prog, [(vbo, "3f 3f", "in_pos", "in_normal")])
        prog["u_label"].value = float(lm.label)
        prog["u_mesh_index"].value = float(k)
        vao.render(st.moderngl.TRIANGLES)
        vao.release()
        vbo.release()
    ids, nrm = (np.frombuffer(fbo.read(components=4, attachment=i, dtype="f4"), dtype=np.float32)
                .reshape(h, w, 4) for i in range(2))
    depth = np.ascontiguousarray(ids[..., 0])
    # The stored ids are integers in float32: the casts are exact, no rounding needed.
    return GBuffer(
        depth=depth,
        points_camera=(_pixel_rays_camera_f32(camera) * depth[..., None]),
        normals_camera=np.ascontiguousarray(nrm[..., :3]),
        is_backface=nrm[..., 3] > 0.5,
        labels=ids[..., 1].astype(np.int32),
        mesh_index=ids[..., 2].astype(np.int32) - 1,
        face_index=ids[..., 3].astype(np.int32) - 1,
    )


# --------------------------------------------------------------------------------------------
# Ray-casting backend (fallback and reference)
# --------------------------------------------------------------------------------------------

def pixel_rays_camera(camera: PerspectiveCamera) -> np.ndarray:
    """(H, W, 3) float64 camera-frame ray directions through pixel centres, scaled so z = 1."""
    u = np.arange(camera.width) + 0.5
    v = np.arange(camera.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy,
                     np.ones_like(uu)], axis=-1)


@functools.lru_cache(maxsize=8)
def _rays_cached(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    u = ((np.arange(width) + 0.5 - cx) / fx).astype(np.float32)
    v = ((np.arange(height) + 0.5 - cy) / fy).astype(np.float32)
    out = np.ones((height, width, 3), np.float32)
    out[..., 0] = u[None, :]
    out[..., 1] = v[:, None]
    out.setflags(write=False)
    return out


def _pixel_rays_camera_f32(camera: PerspectiveCamera) -> np.ndarray:
    """Read-only float32 version of :func:`pixel_rays_camera`, cached per intrinsics."""
    return _rays_cached(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)


def _farthest_hits(scene, rays: np.ndarray) -> dict[str, np.ndarray]:
    """The last intersection along each ray, in ``RaycastingScene.cast_rays``' output format."""
    import open3d as o3d

    hits = {k: v.numpy() for k, v in scene.list_intersections(o3d.core.Tensor(rays)).items()
            if k != "ray_splits"}
    n = len(rays)
    out = {"t_hit": np.full(n, np.inf, np.float32), "geometry_ids": np.zeros(n, np.uint32),
           "primitive_ids": np.zeros(n, np.uint32), "primitive_uvs": np.zeros((n, 2), np.float32)}
    if hits["t_hit"].size:
        # Sorted by ray, then t: the last entry of each ray's run is its farthest hit.
        order = np.lexsort((hits["t_hit"], hits["ray_ids"]))
        ray = hits["ray_ids"][order]
        last = order[np.r_[ray[1:] != ray[:-1], True]]
        rid = hits["ray_ids"][last]
        for k in out:
            out[k][rid] = hits[k][last]
    return out


def _render_raycast(meshes: Sequence[LabelledMesh], camera: PerspectiveCamera, mode: NormalMode,
                    layer: DepthLayer = "nearest") -> GBuffer:
    import open3d as o3d  # heavy/optional: imported where used

    h, w = camera.height, camera.width
    scene = o3d.t.geometry.RaycastingScene()
    geom_to_mesh: dict[int, int] = {}
    # Everything in the camera frame so rays start at the origin and t (for z = 1 directions) is z.
    for k, lm in enumerate(meshes):
        if lm.mesh.num_faces == 0:
            continue
        gid = scene.add_triangles(
            o3d.core.Tensor(camera.world_to_camera_points(lm.mesh.vertices).astype(np.float32)),
            o3d.core.Tensor(lm.mesh.faces.astype(np.uint32)))
        geom_to_mesh[int(gid)] = k
    d = pixel_rays_camera(camera).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(d), d], axis=1).astype(np.float32)
    if layer == "farthest":
        hit = _farthest_hits(scene, rays)
    else:
        hit = {k: v.numpy() for k, v in scene.cast_rays(o3d.core.Tensor(rays)).items()}
    t = hit["t_hit"].astype(np.float64)
    covered = np.isfinite(t)
    gids = hit["geometry_ids"]
    prim = hit["primitive_ids"].astype(np.int64)
    bary = hit["primitive_uvs"].astype(np.float64)  # weights of vertices 1 and 2
    # +1: the viewer looks along the rays (nearest layer); -1: from behind, against them.
    view_sign = -1.0 if layer == "farthest" else 1.0

    n_pix = h * w
    mesh_index = np.full(n_pix, -1, np.int32)
    face_index = np.full(n_pix, -1, np.int32)
    labels = np.zeros(n_pix, np.int32)
    normals = np.zeros((n_pix, 3))
    back = np.zeros(n_pix, bool)
    r = camera.world_to_camera[:3, :3]
    for gid, k in geom_to_mesh.items():
        sel = covered & (gids == gid)
        if not sel.any():
            continue
        mesh = meshes[k].mesh
        f = prim[sel]
        mesh_index[sel] = k
        face_index[sel] = f
        labels[sel] = meshes[k].label
        fn_cam = face_normals(mesh.vertices, mesh.faces)[f] @ r.T
        if mode == "smooth":
            vn_cam = meshes[k].smooth_normals_world() @ r.T
            tri = mesh.faces[f]
            b = bary[sel]
            n = ((1.0 - b[:, 0] - b[:, 1])[:, None] * vn_cam[tri[:, 0]]
                 + b[:, 0:1] * vn_cam[tri[:, 1]] + b[:, 1:2] * vn_cam[tri[:, 2]])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        else:
            n = fn_cam
        # Back face: the geometric normal points away from the viewer (along its viewing direction).
        is_back = view_sign * np.einsum("ij,ij->i", fn_cam, d[sel]) > 0.0
        n[is_back] *= -1.0
        normals[sel] = n
        back[sel] = is_back
    depth = np.where(covered, t, 0.0).reshape(h, w).astype(np.float32)
    return GBuffer(
        depth=depth,
        points_camera=_pixel_rays_camera_f32(camera) * depth[..., None],
        normals_camera=normals.reshape(h, w, 3).astype(np.float32),
        is_backface=back.reshape(h, w), labels=labels.reshape(h, w),
        mesh_index=mesh_index.reshape(h, w), face_index=face_index.reshape(h, w),
    )


def render_gbuffer(meshes: Sequence[LabelledMesh], camera: PerspectiveCamera,
                   normal_mode: NormalMode = "smooth", backend: Backend = "auto",
                   layer: DepthLayer = "nearest") -> GBuffer:
    """Render depth, camera-frame normals, labels, mesh and face ids of ``meshes`` (exact, no AA).

    Args:
        meshes: world-frame meshes with labels; list order defines ``GBuffer.mesh_index``.
        camera: OpenCV pinhole camera; output maps are (camera.height, camera.width).
        normal_mode: "smooth" interpolates area-weighted vertex normals; "flat" uses face normals.
        backend: "gl" (EGL), "raycast" (open3d), or "auto" (gl when available, else raycast).
        layer: "nearest" (default) keeps the first surface along each pixel-centre ray, normals
            turned toward the camera. "farthest" keeps the last one (GL: reversed depth test;
            ray casting: the largest of all intersections), normals turned *away* from the camera
            (``n . ray >= 0`` for flat normals) and ``is_backface`` meaning the side a viewer
            behind it sees is the inside of the face. Where a ray meets one surface only, both
            layers hold it (with opposite normals).
    """
    if backend == "auto":
        backend = "gl" if gl_available() else "raycast"
    if layer not in ("nearest", "farthest"):
        raise ValueError(f"unknown depth layer {layer!r}")
    if backend == "gl":
        return _render_gl(meshes, camera, normal_mode, layer)
    if backend == "raycast":
        return _render_raycast(meshes, camera, normal_mode, layer)
    raise ValueError(f"unknown backend {backend!r}")
