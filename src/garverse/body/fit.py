"""Fit anny shape, pose and placement to one person's 2D/3D landmarks and mask (issue 4).

Inputs are already in our conventions (``garverse.recon.person`` converts MediaPipe's): keypoints
in anny's COCO-23 order as continuous pixel coordinates, a visibility per keypoint, metric
landmark positions in camera axes (used only for bone *directions*), and a soft person mask.

Camera (documented, fixed during the fit): an OpenCV pinhole at the world origin looking along world
+Y with world +Z up (so a subject facing the camera faces -Y, our rest orientation), centred
principal point, focal length from an assumed field of view of ``fov_long_side_deg`` (50°) across the
image's longer side — a typical photo lens; monocular scale and depth are ambiguous, so the body's
distance absorbs a wrong guess. The body moves (root rotation + translation), not the camera.

Energy (all terms batched over B hypotheses, torch, L-BFGS):

* 2D reprojection: sum_k v_k * rho(|pi(X_k) - x_k|^2 / s^2) / sum_k v_k, with v_k MediaPipe's
  visibility (0 below 0.3), s the person's torso size in pixels and rho the Geman-McClure function
  rho(r2) = r2 / (r2 + sigma^2) (sigma = 1 torso size), robust to a wrong landmark;
* bone directions: sum_b w_b (1 - cos(d_b^body, d_b^mediapipe)) over limb, shoulder, hip and trunk
  segments in camera axes (MediaPipe's metric world landmarks), w_b = min visibility of the ends;
* joint limits: squared excess over :class:`garverse.body.poses.JointLimits` (anatomical frames);
* pose prior: sum ((a - a_relaxed) / sigma)^2 over the fitted joints' anatomical angles, a_relaxed a
  relaxed standing pose, sigma 40° for limbs and 15° for spine / neck;
* shape prior: |phenotypes - 0.5|^2;
* silhouette: mean over projected vertices of D(pi(v))^2 / s^2, D the Euclidean distance transform of
  the person mask's complement (pixels; 0 inside the mask and outside the image, so partial views and
  clothing do not pull the body), plus a weak coverage term (mean squared distance from mask pixels
  to the nearest projected vertex) that fills the mask. This is a soft, rasteriser-free silhouette.

Keypoints whose visibility is below 0.5 (or outside the image) are reported as unseen; the body
there follows the prior.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from garverse.body.anny_body import AnnyBody, lbs
from garverse.body.keypoints import COCO23_LABELS, K, keypoint_weights
from garverse.body.poses import JointLimits, _rest_offsets_deg
from garverse.core.body import BodyParams
from garverse.core.camera import PerspectiveCamera

logger = logging.getLogger(__name__)

#: World -> camera rotation of the fitting camera: camera x = world X, camera y (down) = world -Z,
#: camera z (forward) = world +Y.
WORLD_TO_CAMERA_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: Bones whose rotation is fitted (others stay at rest). The root carries the global orientation.
FIT_BONES: tuple[str, ...] = (
    "root", "spine04", "spine02", "spine01", "neck01", "head",
    "clavicle.L", "clavicle.R", "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R",
    "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R",
)

#: Segments compared by direction (keypoint label pairs).
BONE_PAIRS: tuple[tuple[str, str], ...] = (
    ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
    ("right_shoulder", "left_shoulder"), ("right_hip", "left_hip"),
    ("left_hip", "left_shoulder"), ("right_hip", "right_shoulder"),
)

SEEN_VISIBILITY = 0.5


@dataclass(frozen=True)
class FitConfig:
    """Body-fit settings (defaults run in ~1-2 s on one CPU core)."""

    fov_long_side_deg: float = 50.0
    """Assumed horizontal-or-vertical field of view across the longer image side, degrees."""
    iterations: int = 60
    """L-BFGS evaluations with the shape fixed (cheap: only the needed vertices are skinned)."""
    shape_iterations: int = 10
    """L-BFGS evaluations that also move the phenotypes (full forward pass each)."""
    learning_rate: float = 0.06
    w_keypoints: float = 1.0
    w_bone_directions: float = 0.05
    w_limits: float = 10.0
    w_pose_prior: float = 0.0005
    w_shape_prior: float = 0.05
    w_silhouette: float = 0.3
    w_coverage: float = 0.05
    robust_sigma: float = 1.0
    num_silhouette_vertices: int = 1500
    num_coverage_pixels: int = 400
    seed: int = 0


@dataclass
class FitResult:
    """Fitted body and camera.

    Attributes:
        params: BodyParams (B=1), world frame.
        camera: the fitting camera (see module docstring), processed-image pixels.
        vertices_world: (V, 3) float64 posed vertices.
        keypoints_world: (23, 3) float64 fitted COCO-23 keypoints.
        keypoints_uv: (23, 2) float64 their projections (processed-image pixels).
        unseen_keypoints: labels not seen in the photo (fitted from the prior only).
        losses: final value of each energy term.
        seconds: wall time of the fit.
    """

    params: BodyParams
    camera: PerspectiveCamera
    vertices_world: np.ndarray
    keypoints_world: np.ndarray
    keypoints_uv: np.ndarray
    unseen_keypoints: list[str]
    losses: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


def fitting_camera(width: int, height: int, fov_long_side_deg: float = 50.0) -> PerspectiveCamera:
    f = 0.5 * max(width, height) / np.tan(np.deg2rad(fov_long_side_deg) / 2.0)
    m = np.eye(4)
    m[:3, :3] = WORLD_TO_CAMERA_ROTATION
    return PerspectiveCamera(f, f, width / 2.0, height / 2.0, width, height, m)


def _project(points_world: torch.Tensor, cam: PerspectiveCamera) -> tuple[torch.Tensor, torch.Tensor]:
    r = torch.as_tensor(cam.world_to_camera[:3, :3], dtype=points_world.dtype)
    t = torch.as_tensor(cam.world_to_camera[:3, 3], dtype=points_world.dtype)
    pc = points_world @ r.T + t
    z = pc[..., 2].clamp_min(1e-3)
    u = cam.fx * pc[..., 0] / z + cam.cx
    v = cam.fy * pc[..., 1] / z + cam.cy
    return torch.stack([u, v], dim=-1), pc


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def _rotation_from_axes(left: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rotation whose columns are (left, forward', up) made orthonormal: body X -> left, Z -> up."""
    z = up / np.linalg.norm(up)
    x = left - (left @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _rotvec_from_matrix(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def _torso_size_px(uv: np.ndarray, vis: np.ndarray) -> float:
    pairs = [("left_shoulder", "right_hip"), ("right_shoulder", "left_hip"),
             ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip")]
    sizes = []
    for a, b in pairs[:2]:
        if min(vis[K[a]], vis[K[b]]) >= 0.3:
            sizes.append(np.linalg.norm(uv[K[a]] - uv[K[b]]))
    if sizes:
        return float(np.mean(sizes))
    seen = vis >= 0.3
    if seen.sum() >= 2:  # fall back: a fraction of the landmark extent
        ext = uv[seen].max(0) - uv[seen].min(0)
        return float(max(ext.max() / 3.0, 10.0))
    return 50.0


def fit_body(body: AnnyBody, keypoints_uv: np.ndarray, visibility: np.ndarray,
             keypoints_camera: np.ndarray, mask: np.ndarray | None,
             image_size: tuple[int, int], config: FitConfig = FitConfig()) -> FitResult:
    """Fit one person.

    Args:
        keypoints_uv: (23, 2) observed keypoints in anny COCO-23 order, pixels.
        visibility: (23,) in [0, 1]; 0 for keypoints without an observation.
        keypoints_camera: (23, 3) metric positions in camera axes (only differences are used).
        mask: (H, W) person mask in [0, 1] (or None to skip the silhouette terms).
        image_size: (W, H) pixels.
    """
    t_start = time.perf_counter()
    width, height = image_size
    cam = fitting_camera(width, height, config.fov_long_side_deg)
    lim = JointLimits.for_body(body)
    gen = torch.Generator().manual_seed(config.seed)

    vis = np.where(np.asarray(visibility) >= 0.3, np.asarray(visibility), 0.0)
    uv_obs = torch.as_tensor(keypoints_uv, dtype=torch.float32)
    vis_t = torch.as_tensor(vis, dtype=torch.float32)
    s_px = _torso_size_px(keypoints_uv, vis)
    dirs_obs = torch.as_tensor(keypoints_camera, dtype=torch.float32)

    fit_idx = [body.bone_index(b) for b in FIT_BONES]
    frames = torch.as_tensor(lim.frames[fit_idx], dtype=torch.float32)
    lower = torch.as_tensor(lim.lower[fit_idx], dtype=torch.float32)
    upper = torch.as_tensor(lim.upper[fit_idx], dtype=torch.float32)
    # relaxed standing in anatomical coordinates relative to the rest pose (prior mean / init)
    offsets = _rest_offsets_deg(body)
    relaxed = torch.zeros(len(FIT_BONES), 3)
    relaxed_deg = {"upperarm01": (0.0, 12.0, 0.0), "lowerarm01": (15.0, 0.0, 0.0),
                   "upperleg01": (0.0, 2.0, 0.0), "lowerleg01": (3.0, 0.0, 0.0)}
    for i, bone in enumerate(FIT_BONES):
        base = bone.split(".")[0]
        if base in relaxed_deg:
            relaxed[i] = torch.tensor(np.deg2rad(np.asarray(relaxed_deg[base]) - offsets[bone]),
                                      dtype=torch.float32)
    sigma = torch.full((len(FIT_BONES), 3), np.deg2rad(40.0))
    for i, bone in enumerate(FIT_BONES):
        if bone.startswith(("spine", "neck", "head", "clavicle")):
            sigma[i] = np.deg2rad(15.0)
    is_root = torch.tensor([b == "root" for b in FIT_BONES])

    # -- initial global orientation from MediaPipe's metric torso, depth from bone lengths
    def has(*names):
        return all(vis[K[n]] >= 0.3 for n in names)

    r_wc = WORLD_TO_CAMERA_ROTATION
    kc = np.asarray(keypoints_camera, np.float64)
    if has("left_shoulder", "right_shoulder"):
        left = kc[K["left_shoulder"]] - kc[K["right_shoulder"]]
    elif has("left_hip", "right_hip"):
        left = kc[K["left_hip"]] - kc[K["right_hip"]]
    else:
        left = np.array([1.0, 0.0, 0.0])  # assume facing the camera: its left is camera +x
    if has("left_shoulder", "right_shoulder", "left_hip", "right_hip"):
        up = (kc[K["left_shoulder"]] + kc[K["right_shoulder"]] - kc[K["left_hip"]] - kc[K["right_hip"]]) / 2
    else:
        up = np.array([0.0, -1.0, 0.0])
    body_to_camera = _rotation_from_axes(left, up)
    root_rot = _rotvec_from_matrix(r_wc.T @ body_to_camera)

    depths = []
    for a, b in BONE_PAIRS:
        if has(a, b):
            seg3 = kc[K[b]] - kc[K[a]]
            seg2 = np.linalg.norm(np.asarray(keypoints_uv)[K[b]] - np.asarray(keypoints_uv)[K[a]])
            if seg2 > 3.0:
                depths.append(cam.fx * np.linalg.norm(seg3[:2]) / seg2)
    depth = float(np.median(depths)) if depths else 3.0
    depth = float(np.clip(depth, 0.5, 50.0))

    params0 = body.default_params(1)
    phen_logit = torch.zeros(1, 6, requires_grad=True)
    angles = relaxed.clone()[None]
    angles[0, is_root] = torch.tensor(root_rot, dtype=torch.float32)
    angles.requires_grad_(True)

    # anchor: hip midpoint if seen, else shoulder midpoint, else the mean of what is seen
    if has("left_hip", "right_hip"):
        anchor = ("left_hip", "right_hip")
    elif has("left_shoulder", "right_shoulder"):
        anchor = ("left_shoulder", "right_shoulder")
    else:
        anchor = None
    kw = keypoint_weights(body)

    def pose_from_angles(a: torch.Tensor) -> torch.Tensor:
        local = torch.einsum("jrc,bjr->bjc", frames, a)  # A^T a per fitted bone
        local = torch.where(is_root[None, :, None], a, local)
        pose = torch.zeros(a.shape[0], body.num_bones, 3)
        pose[:, fit_idx] = local
        return pose

    with torch.no_grad():
        params0.pose_rotvec = pose_from_angles(angles)
        st0 = body.forward(params0)
        kp0 = torch.einsum("kv,bvd->bkd", kw, st0.vertices_posed)[0].double().numpy()
    if anchor is not None:
        a_uv = (np.asarray(keypoints_uv)[K[anchor[0]]] + np.asarray(keypoints_uv)[K[anchor[1]]]) / 2
        a_body = (kp0[K[anchor[0]]] + kp0[K[anchor[1]]]) / 2
    else:
        seen = vis >= 0.3
        a_uv = np.asarray(keypoints_uv)[seen].mean(0) if seen.any() else np.array([width / 2, height / 2])
        a_body = kp0[:17].mean(0)
    ray = np.array([(a_uv[0] - cam.cx) / cam.fx, (a_uv[1] - cam.cy) / cam.fy, 1.0]) * depth
    translation0 = r_wc.T @ ray - a_body
    trans = torch.tensor(translation0[None], dtype=torch.float32, requires_grad=True)

    # -- silhouette fields
    sil_field = None
    cover_pts = None
    if mask is not None:
        from scipy.ndimage import distance_transform_edt

        m = np.asarray(mask) >= 0.5
        if m.any():
            dist_out = distance_transform_edt(~m).astype(np.float32) / s_px
            sil_field = torch.from_numpy(dist_out)[None, None]
            ys, xs = np.nonzero(m)
            rng = np.random.default_rng(config.seed)
            pick = rng.choice(len(xs), size=min(config.num_coverage_pixels, len(xs)), replace=False)
            cover_pts = torch.tensor(np.stack([xs[pick] + 0.5, ys[pick] + 0.5], 1), dtype=torch.float32)
    sil_vertices = torch.randperm(body.num_vertices, generator=gen)[:config.num_silhouette_vertices]
    kp_support = torch.nonzero(kw.abs().sum(0) > 0).squeeze(1)
    subset = torch.unique(torch.cat([kp_support, sil_vertices]))
    kw_sub = kw[:, subset]
    sil_in_subset = torch.searchsorted(subset, torch.unique(sil_vertices))

    pairs = torch.tensor([[K[a], K[b]] for a, b in BONE_PAIRS])
    pair_w = torch.minimum(vis_t[pairs[:, 0]], vis_t[pairs[:, 1]])
    dirs_obs_b = _unit(dirs_obs[pairs[:, 1]] - dirs_obs[pairs[:, 0]])
    r_wc_t = torch.as_tensor(r_wc, dtype=torch.float32)

    def energy(kp_world, verts_sub_world, a, phen):
        uv, _ = _project(kp_world, cam)
        r2 = ((uv - uv_obs) ** 2).sum(-1) / s_px ** 2
        sig2 = config.robust_sigma ** 2
        e_kp = (vis_t * (r2 / (r2 + sig2)) * sig2).sum(-1) / vis_t.sum().clamp_min(1e-6)
        d_body = _unit((kp_world[:, pairs[:, 1]] - kp_world[:, pairs[:, 0]]) @ r_wc_t.T)
        e_dir = (pair_w * (1 - (d_body * dirs_obs_b).sum(-1))).sum(-1) / pair_w.sum().clamp_min(1e-6)
        excess = torch.relu(a - upper) + torch.relu(lower - a)
        excess = torch.where(is_root[None, :, None], torch.zeros_like(excess), excess)
        e_lim = (excess ** 2).sum((-1, -2))
        prior = ((a - relaxed) / sigma) ** 2
        e_prior = torch.where(is_root[None, :, None], torch.zeros_like(prior), prior).sum((-1, -2))
        e_shape = ((phen - 0.5) ** 2).sum(-1)
        terms = {"keypoints": e_kp, "bone_directions": e_dir, "limits": e_lim,
                 "pose_prior": e_prior, "shape_prior": e_shape}
        if sil_field is not None:
            vuv, _ = _project(verts_sub_world, cam)
            grid = torch.stack([vuv[..., 0] / width * 2 - 1, vuv[..., 1] / height * 2 - 1], -1)
            d = torch.nn.functional.grid_sample(sil_field.expand(vuv.shape[0], -1, -1, -1),
                                                grid[:, None], align_corners=False,
                                                padding_mode="zeros")[:, 0, 0]
            terms["silhouette"] = (d ** 2).mean(-1)
            dd = torch.cdist(cover_pts[None].expand(vuv.shape[0], -1, -1), vuv)
            terms["coverage"] = (dd.min(-1).values / s_px).pow(2).mean(-1)
        else:
            terms["silhouette"] = torch.zeros(kp_world.shape[0])
            terms["coverage"] = torch.zeros(kp_world.shape[0])
        w = {"keypoints": config.w_keypoints, "bone_directions": config.w_bone_directions,
             "limits": config.w_limits, "pose_prior": config.w_pose_prior,
             "shape_prior": config.w_shape_prior, "silhouette": config.w_silhouette,
             "coverage": config.w_coverage}
        total = sum(w[k] * v for k, v in terms.items())
        return total, terms

    def posed_subset(a, t, rest):
        params = BodyParams(params0.phenotypes, pose_from_angles(a), t)
        rbp = rest["rest_bone_poses"]
        delta = body.pose_to_delta_transforms(params, rbp)
        bt, _ = body.model.get_bone_transforms(delta, rbp)
        v = lbs(rest["rest_vertices"][:, subset], body.skin_weights[subset], bt)
        return v

    # stage 1: shape fixed at the mean, only the needed vertices skinned; L-BFGS with a Wolfe line
    # search converges in far fewer evaluations than Adam on this small least-squares problem
    with torch.no_grad():
        rest = body._rest_model(torch.full((1, 6), 0.5))
    terms: dict = {}
    mean_shape = torch.full((1, 6), 0.5)

    def closure_stage1():
        nonlocal terms
        opt.zero_grad()
        v = posed_subset(angles, trans, rest)
        kp = torch.einsum("kv,bvd->bkd", kw_sub, v)
        total, terms = energy(kp, v[:, sil_in_subset], angles, mean_shape)
        total = total.sum()
        total.backward()
        return total

    opt = torch.optim.LBFGS([angles, trans], lr=1.0, max_iter=config.iterations,
                            history_size=20, line_search_fn="strong_wolfe")
    opt.step(closure_stage1)
    # stage 2: phenotypes (and a little pose) with the full rest model each step
    if config.shape_iterations > 0:
        def closure_stage2():
            nonlocal terms
            opt.zero_grad()
            phen = torch.sigmoid(phen_logit)
            rest2 = body._rest_model(phen)
            v = posed_subset(angles, trans, rest2)
            kp = torch.einsum("kv,bvd->bkd", kw_sub, v)
            total, terms = energy(kp, v[:, sil_in_subset], angles, phen)
            total = total.sum()
            total.backward()
            return total

        opt = torch.optim.LBFGS([phen_logit, angles, trans], lr=1.0, max_iter=config.shape_iterations,
                                history_size=10, line_search_fn="strong_wolfe")
        opt.step(closure_stage2)

    with torch.no_grad():
        a = angles.clamp(lower, upper)
        a = torch.where(is_root[None, :, None], angles, a)
        params = BodyParams(torch.sigmoid(phen_logit).detach().clone(), pose_from_angles(a).detach(),
                            trans.detach().clone())
        st = body.forward(params)
        kp_w = torch.einsum("kv,bvd->bkd", kw, st.vertices_posed)[0]
        kp_uv, _ = _project(kp_w, cam)
    # small toes have no MediaPipe partner: not "unseen", just never observed
    unseen = [COCO23_LABELS[i] for i in range(len(COCO23_LABELS))
              if visibility[i] < SEEN_VISIBILITY and "small_toe" not in COCO23_LABELS[i]]
    seconds = time.perf_counter() - t_start
    logger.info("body fit: %.2f s, losses %s", seconds, {k: round(float(v[0].detach()), 5) for k, v in terms.items()})
    return FitResult(params, cam, st.vertices_posed[0].double().numpy(), kp_w.double().numpy(),
                     kp_uv.double().numpy(), unseen, {k: float(v[0].detach()) for k, v in terms.items()}, seconds)
