"""Fit anny shape, pose and placement to one person's 2D/3D landmarks and mask (issue 4).

Inputs are already in our conventions (``garverse.vision.person`` converts MediaPipe's): keypoints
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

Optimisation (speed: ~0.6-1 s on one idle core): the fit rotates only :data:`FIT_BONES` (20 bones:
root, spine, neck, head, clavicles, shoulders, elbows, hips, knees, ankles), so forward kinematics
and skinning run on a rig collapsed onto them (``garverse.body.reduced_rig``, exact), keypoints come
from precomputed regressor moments (no skinning of the 8.8k regressor vertices) and only
``num_silhouette_vertices`` vertices are skinned for the silhouette. Initialisation in closed form:
root rotation from MediaPipe's metric torso, depth from metric vs pixel bone lengths, translation
through the hip (or shoulder) midpoint's ray; optionally limbs along MediaPipe's metric bone
directions. Then three L-BFGS stages: global placement (root rotation + translation), pose with
the mean shape, and a short one that also moves the phenotypes (full rest model each step).
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from garverse.body import reduced_rig
from garverse.body.anny_body import AnnyBody
from garverse.body.keypoints import COCO23_LABELS, K, keypoint_weights
from garverse.body.poses import JointLimits, rest_offsets_deg
from garverse.geometry.projection import camera_tensors, project_points
from garverse.core.body import BodyParams
from garverse.core.camera import PerspectiveCamera
from garverse.core.visibility import LANDMARK_SEEN, LANDMARK_USABLE, MASK_THRESHOLD

logger = logging.getLogger(__name__)

#: World -> camera rotation of the fitting camera: camera x = world X, camera y (down) = world -Z,
#: camera z (forward) = world +Y.
WORLD_TO_CAMERA_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: Bones whose rotation is fitted (others stay at rest). The root carries the global orientation.
FIT_BONES: tuple[str, ...] = (
    "root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "head",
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

SEEN_VISIBILITY = LANDMARK_SEEN


@dataclass(frozen=True)
class FitConfig:
    """Body-fit settings (defaults run in ~0.6-1 s on one idle CPU core)."""

    fov_long_side_deg: float = 50.0
    """Assumed horizontal-or-vertical field of view across the longer image side, degrees."""
    init_limbs_from_directions: bool = True
    """Start arms and legs along MediaPipe's metric bone directions (swing only, clamped to the
    joint limits) instead of the relaxed standing pose: fewer iterations, fewer local minima
    (hands on hips stayed at the sides from a standing start)."""
    global_iterations: int = 10
    """L-BFGS iterations moving only the root rotation and translation (first stage)."""
    iterations: int = 40
    """L-BFGS iterations of the pose with the shape fixed (cheap: only the needed vertices are skinned)."""
    shape_iterations: int = 8
    """L-BFGS evaluations that also move the phenotypes (full forward pass each)."""
    learning_rate: float = 0.06
    w_keypoints: float = 1.0
    w_bone_directions: float = 0.05
    w_limits: float = 10.0
    w_pose_prior: float = 0.00005
    """Weight of the pose prior. 5e-5 (was 5e-4): on 76 held-out synthetic views 2D PCK@0.1 0.837
    vs 0.832, on COCO 785 0.882 vs 0.824 (a weaker pull to the relaxed stance lets bent knees and
    raised arms follow the landmarks); limits and the robust kernel keep poses plausible."""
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
        timings_s: wall time of each fit step (setup, pose, shape, final_forward), seconds.
    """

    params: BodyParams
    camera: PerspectiveCamera
    vertices_world: np.ndarray
    keypoints_world: np.ndarray
    keypoints_uv: np.ndarray
    unseen_keypoints: list[str]
    losses: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    timings_s: dict[str, float] = field(default_factory=dict)


def fitting_camera(width: int, height: int, fov_long_side_deg: float = 50.0) -> PerspectiveCamera:
    f = 0.5 * max(width, height) / np.tan(np.deg2rad(fov_long_side_deg) / 2.0)
    m = np.eye(4)
    m[:3, :3] = WORLD_TO_CAMERA_ROTATION
    return PerspectiveCamera(f, f, width / 2.0, height / 2.0, width, height, m)


#: Depth clamp of the fit's projections [m] (a limb swung behind the camera must not give NaNs).
MIN_DEPTH_M = 1e-3


def _project(points_world: torch.Tensor, cam: PerspectiveCamera) -> tuple[torch.Tensor, torch.Tensor]:
    w2c, intr = camera_tensors(cam, points_world.dtype)
    return project_points(points_world, w2c, intr, MIN_DEPTH_M)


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
        if min(vis[K[a]], vis[K[b]]) >= LANDMARK_USABLE:
            sizes.append(np.linalg.norm(uv[K[a]] - uv[K[b]]))
    if sizes:
        return float(np.mean(sizes))
    seen = vis >= LANDMARK_USABLE
    if seen.sum() >= 2:  # fall back: a fraction of the landmark extent
        ext = uv[seen].max(0) - uv[seen].min(0)
        return float(max(ext.max() / 3.0, 10.0))
    return 50.0


def fit_body(body: AnnyBody, keypoints_uv: np.ndarray, visibility: np.ndarray,
             keypoints_camera: np.ndarray, mask: np.ndarray | None,
             image_size: tuple[int, int], config: FitConfig = FitConfig(),
             landmark_offsets: np.ndarray | None = None) -> FitResult:
    """Fit one person.

    Args:
        keypoints_uv: (23, 2) observed keypoints in anny COCO-23 order, pixels.
        visibility: (23,) in [0, 1]; 0 for keypoints without an observation.
        keypoints_camera: (23, 3) metric positions in camera axes (only differences are used).
        mask: (H, W) person mask in [0, 1] (or None to skip the silhouette terms).
        image_size: (W, H) pixels.
        landmark_offsets: (23, 3) metres, anny's rest frame: where the observed landmarks sit
            relative to anny's COCO keypoints (``garverse.body.landmark_offsets`, trainer `garverse.train.landmark_calibration``); the
            observation terms compare the landmarks with the keypoints so shifted (the regressor's
            vertices moved by o_k at rest, then skinned), the result reports anny's own keypoints.
            None: the landmarks are anny's keypoints.
    """
    t_start = time.perf_counter()
    width, height = image_size
    cam = fitting_camera(width, height, config.fov_long_side_deg)
    lim = JointLimits.for_body(body)
    gen = torch.Generator().manual_seed(config.seed)

    vis = np.where(np.asarray(visibility) >= LANDMARK_USABLE, np.asarray(visibility), 0.0)
    uv_obs = torch.as_tensor(keypoints_uv, dtype=torch.float32)
    vis_t = torch.as_tensor(vis, dtype=torch.float32)
    s_px = _torso_size_px(keypoints_uv, vis)
    dirs_obs = torch.as_tensor(keypoints_camera, dtype=torch.float32)

    prep = prepared_fit(body)
    rig = prep.rig
    offsets_t = None if landmark_offsets is None else torch.as_tensor(landmark_offsets, dtype=torch.float32)
    if offsets_t is not None and offsets_t.shape != (len(COCO23_LABELS), 3):
        raise ValueError(f"landmark_offsets must be ({len(COCO23_LABELS)}, 3), got {tuple(offsets_t.shape)}")

    def observed_moments(vertices_rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoint moments of the observed landmarks: K LBS(X + o_k) -> m_kf + s_kf o_k."""
        m, s = prep.moments(vertices_rest)
        if offsets_t is not None:
            m = m + s[None, :, :, None] * offsets_t[None, :, None, :]
        return m, s
    fit_labels = [body.bone_labels[j] for j in rig.bone_indices]  # rig order (parents first)
    fit_idx = list(rig.bone_indices)
    frames = torch.as_tensor(lim.frames[fit_idx], dtype=torch.float32)
    lower = torch.as_tensor(lim.lower[fit_idx], dtype=torch.float32)
    upper = torch.as_tensor(lim.upper[fit_idx], dtype=torch.float32)
    # relaxed standing in anatomical coordinates relative to the rest pose (prior mean / init)
    offsets = rest_offsets_deg(body)
    relaxed = torch.zeros(len(fit_labels), 3)
    relaxed_deg = {"upperarm01": (0.0, 12.0, 0.0), "lowerarm01": (15.0, 0.0, 0.0),
                   "upperleg01": (0.0, 2.0, 0.0), "lowerleg01": (3.0, 0.0, 0.0)}
    for i, bone in enumerate(fit_labels):
        base = bone.split(".")[0]
        if base in relaxed_deg:
            relaxed[i] = torch.tensor(np.deg2rad(np.asarray(relaxed_deg[base]) - offsets[bone]),
                                      dtype=torch.float32)
    sigma = torch.full((len(fit_labels), 3), np.deg2rad(40.0))
    for i, bone in enumerate(fit_labels):
        if bone.startswith(("spine", "neck", "head", "clavicle")):
            sigma[i] = np.deg2rad(15.0)
    is_root = torch.tensor([b == "root" for b in fit_labels])

    # -- initial global orientation from MediaPipe's metric torso, depth from bone lengths
    def has(*names):
        return all(vis[K[n]] >= LANDMARK_USABLE for n in names)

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

    phen_logit = torch.zeros(1, 6, requires_grad=True)
    angles = relaxed.clone()[None]
    angles[0, is_root] = torch.tensor(root_rot, dtype=torch.float32)
    if config.init_limbs_from_directions:
        _init_limbs(angles, fit_labels, frames, lower, upper, prep, root_rot, r_wc, kc,
                    visibility)
    angles.requires_grad_(True)

    # anchor: hip midpoint if seen, else shoulder midpoint, else the mean of what is seen
    if has("left_hip", "right_hip"):
        anchor = ("left_hip", "right_hip")
    elif has("left_shoulder", "right_shoulder"):
        anchor = ("left_shoulder", "right_shoulder")
    else:
        anchor = None
    def local_from_angles(a: torch.Tensor) -> torch.Tensor:
        """(B, F, 3) anatomical angles (root: a rotation vector) -> local rotation vectors."""
        local = torch.einsum("jrc,bjr->bjc", frames, a)  # A^T a per fitted bone
        return torch.where(is_root[None, :, None], a, local)

    def pose_from_angles(a: torch.Tensor) -> torch.Tensor:
        pose = torch.zeros(a.shape[0], body.num_bones, 3)
        pose[:, fit_idx] = local_from_angles(a)
        return pose

    rest = prep.mean_rest
    m_mean, s_kp = observed_moments(rest["rest_vertices"])
    with torch.no_grad():
        rot0, tr0 = reduced_rig.bone_transforms(rig, prep.mean_frames, local_from_angles(angles),
                                                torch.zeros(1, 3))
        kp0 = reduced_rig.keypoints_from_moments(m_mean, s_kp, rot0, tr0)[0].double().numpy()
    if anchor is not None:
        a_uv = (np.asarray(keypoints_uv)[K[anchor[0]]] + np.asarray(keypoints_uv)[K[anchor[1]]]) / 2
        a_body = (kp0[K[anchor[0]]] + kp0[K[anchor[1]]]) / 2
    else:
        seen = vis >= LANDMARK_USABLE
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
        from scipy.spatial import cKDTree

        m = np.asarray(mask) >= MASK_THRESHOLD
        if m.any():
            dist_out = distance_transform_edt(~m).astype(np.float32) / s_px
            sil_field = torch.from_numpy(dist_out)[None, None]
            ys, xs = np.nonzero(m)
            rng = np.random.default_rng(config.seed)
            pick = rng.choice(len(xs), size=min(config.num_coverage_pixels, len(xs)), replace=False)
            cover_np = np.stack([xs[pick] + 0.5, ys[pick] + 0.5], 1).astype(np.float32)
            cover_pts = torch.from_numpy(cover_np)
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
            # nearest projected vertex of each mask sample: indices from a KD-tree (no gradient
            # needed), distances in torch; same value and gradient as a min over cdist, ~6x faster
            nearest = torch.stack([torch.from_numpy(cKDTree(q.detach().numpy()).query(cover_np)[1])
                                   for q in vuv])
            nn = torch.gather(vuv, 1, nearest[..., None].expand(-1, -1, 2))
            terms["coverage"] = (((cover_pts[None] - nn) ** 2).sum(-1) / s_px ** 2).mean(-1)
        else:
            terms["silhouette"] = torch.zeros(kp_world.shape[0])
            terms["coverage"] = torch.zeros(kp_world.shape[0])
        w = {"keypoints": config.w_keypoints, "bone_directions": config.w_bone_directions,
             "limits": config.w_limits, "pose_prior": config.w_pose_prior,
             "shape_prior": config.w_shape_prior, "silhouette": config.w_silhouette,
             "coverage": config.w_coverage}
        total = sum(w[k] * v for k, v in terms.items())
        return total, terms

    sil_vertices = torch.unique(torch.randperm(body.num_vertices, generator=gen)[:config.num_silhouette_vertices])
    sil_weights = rig.weights[sil_vertices]
    sil_rest_mean = rest["rest_vertices"][:, sil_vertices]

    def posed(a, t, frames, moments, sil_rest):
        """Keypoints (B, 23, 3) and silhouette vertices (B, S, 3), world frame."""
        rot, tr = reduced_rig.bone_transforms(rig, frames, local_from_angles(a), t)
        kp = reduced_rig.keypoints_from_moments(moments[0], moments[1], rot, tr)
        return kp, reduced_rig.skin(sil_rest, sil_weights, rot, tr)

    # stage 1: shape fixed at the mean; L-BFGS with a Wolfe line search converges in far fewer
    # evaluations than Adam on this small least-squares problem
    terms: dict = {}
    mean_shape = torch.full((1, 6), 0.5)
    timings: dict[str, float] = {"setup": time.perf_counter() - t_start}

    def closure_stage1():
        nonlocal terms
        opt.zero_grad()
        kp, v = posed(angles, trans, prep.mean_frames, (m_mean, s_kp), sil_rest_mean)
        total, terms = energy(kp, v, angles, mean_shape)
        total = total.sum()
        total.backward()
        return total

    # stage 0: global placement only (root rotation + translation), limbs at their initial angles
    t = time.perf_counter()
    if config.global_iterations > 0:
        root_angles = angles.detach()[:, is_root].clone().requires_grad_(True)
        limb_angles = angles.detach()

        def closure_global():
            nonlocal terms
            opt.zero_grad()
            a = torch.where(is_root[None, :, None], root_angles[:, :1].expand_as(limb_angles), limb_angles)
            kp, v = posed(a, trans, prep.mean_frames, (m_mean, s_kp), sil_rest_mean)
            total, terms = energy(kp, v, a, mean_shape)
            total = total.sum()
            total.backward()
            return total

        opt = torch.optim.LBFGS([root_angles, trans], lr=1.0, max_iter=config.global_iterations,
                                history_size=10, line_search_fn="strong_wolfe")
        opt.step(closure_global)
        with torch.no_grad():
            angles[:, is_root] = root_angles
    timings["global"] = time.perf_counter() - t
    t = time.perf_counter()
    opt = torch.optim.LBFGS([angles, trans], lr=1.0, max_iter=config.iterations,
                            history_size=20, line_search_fn="strong_wolfe")
    opt.step(closure_stage1)
    timings["pose"] = time.perf_counter() - t
    # stage 2: phenotypes (and a little pose) with the rest model re-evaluated each step
    t = time.perf_counter()
    if config.shape_iterations > 0:
        def closure_stage2():
            nonlocal terms
            opt.zero_grad()
            phen = torch.sigmoid(phen_logit)
            rest2 = body.rest_model(phen)
            kp, v = posed(angles, trans, reduced_rig.rest_frames(rig, rest2["rest_bone_poses"]),
                          observed_moments(rest2["rest_vertices"]), rest2["rest_vertices"][:, sil_vertices])
            total, terms = energy(kp, v, angles, phen)
            total = total.sum()
            total.backward()
            return total

        opt = torch.optim.LBFGS([phen_logit, angles, trans], lr=1.0, max_iter=config.shape_iterations,
                                history_size=10, line_search_fn="strong_wolfe")
        opt.step(closure_stage2)
    timings["shape"] = time.perf_counter() - t

    t = time.perf_counter()
    with torch.no_grad():
        a = angles.clamp(lower, upper)
        a = torch.where(is_root[None, :, None], angles, a)
        params = BodyParams(torch.sigmoid(phen_logit).detach().clone(), pose_from_angles(a).detach(),
                            trans.detach().clone())
        st = body.forward(params)
        kp_w = torch.einsum("kv,bvd->bkd", prep.keypoint_weights, st.vertices_posed)[0]
        kp_uv, _ = _project(kp_w, cam)
    timings["final_forward"] = time.perf_counter() - t
    # small toes have no MediaPipe partner: not "unseen", just never observed
    unseen = [COCO23_LABELS[i] for i in range(len(COCO23_LABELS))
              if visibility[i] < SEEN_VISIBILITY and "small_toe" not in COCO23_LABELS[i]]
    seconds = time.perf_counter() - t_start
    logger.info("body fit: %.2f s, losses %s", seconds, {k: round(float(v[0].detach()), 5) for k, v in terms.items()})
    return FitResult(params, cam, st.vertices_posed[0].double().numpy(), kp_w.double().numpy(),
                     kp_uv.double().numpy(), unseen, {k: float(v[0].detach()) for k, v in terms.items()},
                     seconds, timings)


#: (bone base name, keypoint at its head, keypoint at its tip) per limb, parents first.
LIMB_CHAINS: tuple[tuple[tuple[str, str, str], ...], ...] = (
    (("upperarm01", "shoulder", "elbow"), ("lowerarm01", "elbow", "wrist")),
    (("upperleg01", "hip", "knee"), ("lowerleg01", "knee", "ankle")),
)


def min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector a to unit vector b (no twist)."""
    from scipy.spatial.transform import Rotation

    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def _init_limbs(angles: torch.Tensor, fit_labels, frames: torch.Tensor, lower: torch.Tensor,
                upper: torch.Tensor, prep: "_Prepared", root_rotvec: np.ndarray,
                world_to_camera_rotation: np.ndarray, keypoints_camera: np.ndarray,
                visibility: np.ndarray) -> None:
    """Write limb angles (in place) that point each upper/lower arm and leg of the mean body along
    MediaPipe's metric direction, assuming the trunk at rest: for each bone down a chain, the
    swing G = minrot(d_rest, R_acc^T d_target) in world axes, R_acc the product of the root and
    the bones above; local rotation A^T G A (reduced_rig's G = A R A^T), then anatomical angles,
    clamped to the joint limits. Bones whose two keypoints are not both seen (>= 0.5) keep theirs.
    """
    from scipy.spatial.transform import Rotation

    kp_rest = prep.moments(prep.mean_rest["rest_vertices"])[0][0].sum(1).double().numpy()  # zero pose
    axes = prep.mean_frames.axes[0].double().numpy()
    r_root = Rotation.from_rotvec(root_rotvec).as_matrix()
    cam_to_world = world_to_camera_rotation.T
    for chain in LIMB_CHAINS:
        for side in ("left", "right"):
            r_acc = r_root
            for base, head, tip in chain:
                h, t = K[f"{side}_{head}"], K[f"{side}_{tip}"]
                if min(visibility[h], visibility[t]) < SEEN_VISIBILITY:
                    break
                f = fit_labels.index(f"{base}.{'L' if side == 'left' else 'R'}")
                d_rest = _unit_np(kp_rest[t] - kp_rest[h])
                d_target = _unit_np(cam_to_world @ (keypoints_camera[t] - keypoints_camera[h]))
                g = min_rotation(d_rest, r_acc.T @ d_target)
                local = Rotation.from_matrix(axes[f].T @ g @ axes[f]).as_rotvec()
                anat = torch.as_tensor(frames[f].double().numpy() @ local, dtype=torch.float32)
                angles[0, f] = torch.maximum(torch.minimum(anat, upper[f]), lower[f])
                # what the clamped angles really do, for the next bone down
                local_c = frames[f].double().numpy().T @ angles[0, f].double().numpy()
                r_acc = r_acc @ (axes[f] @ Rotation.from_rotvec(local_c).as_matrix() @ axes[f].T)


def _unit_np(x: np.ndarray) -> np.ndarray:
    return x / max(float(np.linalg.norm(x)), 1e-12)


@dataclass(frozen=True)
class _Prepared:
    """Per-body constants of the fit (built once per process)."""

    rig: reduced_rig.ReducedRig
    keypoint_weights: torch.Tensor          # (23, V)
    keypoint_support: torch.Tensor          # (S,) vertices the regressor reads
    keypoint_skin: torch.Tensor             # (23, F, S)
    mean_rest: dict
    mean_frames: reduced_rig.RestFrames

    def moments(self, vertices_rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return reduced_rig.keypoint_moments(self.keypoint_skin, vertices_rest[:, self.keypoint_support])


@functools.lru_cache(maxsize=2)
def _prepared_for(body_id: int, body: AnnyBody) -> _Prepared:
    rig = reduced_rig.reduce_rig(body, FIT_BONES)
    kw = keypoint_weights(body)
    support = torch.nonzero(kw.abs().sum(0) > 0).squeeze(1)
    skin_kp = reduced_rig.keypoint_skin_weights(kw[:, support], rig.weights[support])
    with torch.no_grad():
        rest = body.rest_model(torch.full((1, 6), 0.5))
    rest = {k: v.detach() for k, v in rest.items()}
    return _Prepared(rig, kw, support, skin_kp, rest, reduced_rig.rest_frames(rig, rest["rest_bone_poses"]))


def prepared_fit(body: AnnyBody) -> _Prepared:
    """The fit's per-body precomputations (reduced rig, keypoint weights; cached per body)."""
    return _prepared_for(id(body), body)
