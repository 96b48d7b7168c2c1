"""Realistic, varied body poses for the anny body, within anatomical joint limits.

Pose = (J, 3) float32 rotation vectors in anny's ``local-ref`` bone frames, zero = rest pose (anny's
A-pose: arms ~48° below horizontal, elbows ~44° flexed forward); see docs/conventions.md.

Bone frames (probed, see tests/test_poses.py::test_local_axes_are_world_aligned): in the rest pose
every ``local-ref`` frame of anny 0.6.2 is aligned with the world axes to within ~3°, so a rotation
vector component ``x`` rotates about world X (subject's left), ``y`` about world Y (backwards),
``z`` about world Z (up), pivoting at the bone head. Anatomical motions are therefore defined per
joint by an orthonormal *joint frame* ``A`` (rows = anatomical axes in local coordinates, with signs
mirrored left/right), and ``rotvec_local = A.T @ (flexion, abduction, internal_rotation)``:

===================  ==========================  ==========================  ===========================
joint (bone)         axis 0 (+ =)                axis 1 (+ =)                axis 2 (+ =)
===================  ==========================  ==========================  ===========================
hip (upperleg01)     flexion: -x                 abduction: -y (L) / +y (R)  internal rot.: -z (L) / +z (R)
knee (lowerleg01)    flexion: +x                 varus: like hip             internal rot.: like hip
ankle (foot)         dorsiflexion: -x            inversion: about +/-y       adduction: about +/-z
spine, neck, head    flexion (forward): +x       lateral bend to left: +y    axial rotation to left: +z
clavicle             retraction-protraction      elevation: -y (L) / +y (R)  protraction: -z (L) / +z (R)
shoulder (upperarm01) flexion: ⊥ arm in the      abduction: -y (L) / +y (R)  internal rot.: about the rest
                     sagittal sense              (raises the arm sideways)   arm axis
elbow (lowerarm01)   flexion: about upper×fore   varus: completes the frame  pronation: about the forearm
===================  ==========================  ==========================  ===========================

The arm frames are computed from the rest skeleton (arm axes are oblique in the A-pose).

Joint limits (:class:`JointLimits`) are the adult active range-of-motion values of the AAOS tables
(Greene & Heckman, *The Clinical Measurement of Joint Motion*, AAOS 1994; also Norkin & White,
*Measurement of Joint Motion*, 5th ed.), in degrees: hip flexion 120, extension 30, abduction 45,
adduction 30, internal 45 / external 45 rotation; knee flexion 135, hyperextension 5; ankle
dorsiflexion 20, plantarflexion 50, inversion 35, eversion 15; shoulder flexion 180, extension 60,
abduction 180 (of which ~120 glenohumeral, ~60 scapular, the 2:1 scapulohumeral rhythm), internal
rotation 70, external 90; elbow flexion 150, extension 0; forearm pronation / supination 80;
thoracolumbar spine flexion 80, extension 25, lateral bend 35, rotation 45 (split evenly over the
five anny spine bones); cervical flexion 50, extension 60, lateral bend 45, rotation 80 (split over
neck01..03 and head). Limits of the hip (rest: ~5° flexed, ~5° abducted), knee (~10° flexed),
shoulder (~42° abducted) and elbow (~44° flexed) are shifted by the rest pose's own angles
(measured from the skeleton), so e.g. "elbow extension 0" means a straight arm.
Bones not in the table (fingers, toes, twist and helper bones, eyes) get a small generic box
(±20°) and the root is free (it is the global orientation).

The pose *distribution* is hand-built: per kind a mean anatomical pose (degrees, from the ROM
ranges above and the gait / sitting literature: walking hip 25° flexion to 10° extension, swing knee
up to 60°, arm swing ±20-30°, Perry & Burnfield, *Gait Analysis*, 2nd ed.; sitting hips and knees
60-90°) plus independent Gaussian jitter per degree of freedom (3° std, truncated at 2 std), random left/right mirroring where a
pose is asymmetric, and a final clamp to the limits. It is not learned from motion capture.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from garverse.body.anny_body import AnnyBody

#: Pose kinds :func:`sample_pose` knows.
POSE_KINDS: tuple[str, ...] = (
    "standing", "walking", "sitting", "arms_raised", "arms_crossed", "hands_on_hips",
    "leaning", "twisting", "t_pose", "a_pose",
)

#: Generic limit (radians) for bones without an anatomical entry (fingers, toes, twist bones, eyes).
GENERIC_LIMIT_RAD = np.deg2rad(20.0)

_SPINE = ("spine05", "spine04", "spine03", "spine02", "spine01")
_NECK = ("neck01", "neck02", "neck03", "head")


class PoseFileError(ValueError):
    """A pose file is missing, malformed, or names bones the body does not have."""


# ----------------------------------------------------------------------------------------------
# joint frames and limits

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _side_sign(side: str) -> float:
    return 1.0 if side == "L" else -1.0


@functools.lru_cache(maxsize=4)
def _rest_skeleton(body_id: int, body: "AnnyBody") -> dict[str, np.ndarray]:
    import torch

    with torch.no_grad():
        joints = body.forward(body.default_params(1)).joints_rest[0].double().numpy()
    return {label: joints[i] for i, label in enumerate(body.bone_labels)}


def _joint_frames(body: "AnnyBody") -> dict[str, np.ndarray]:
    """Bone label -> (3, 3) joint frame A (rows: anatomical axes in local coordinates)."""
    sk = _rest_skeleton(id(body), body)
    frames: dict[str, np.ndarray] = {}
    for side in ("L", "R"):
        s = _side_sign(side)
        leg = np.diag([-1.0, -s, -s])  # flexion -x, abduction -y (L), internal rotation -z (L)
        frames[f"upperleg01.{side}"] = leg
        frames[f"knee.{side}"] = np.diag([1.0, -s, -s])
        frames[f"lowerleg01.{side}"] = frames.pop(f"knee.{side}")
        frames[f"foot.{side}"] = np.diag([-1.0, -s, -s])
        frames[f"clavicle.{side}"] = np.diag([1.0, -s, -s])
        # shoulder: abduction about -y (L); flexion axis = arm x (0,-1,0) moves the arm forward;
        # internal rotation about the rest arm axis (sign mirrored so + is internal on both sides)
        arm = _unit(sk[f"lowerarm01.{side}"] - sk[f"upperarm01.{side}"])
        abd = np.array([0.0, -s, 0.0])
        flex = _unit(np.cross(arm, [0.0, -1.0, 0.0]))
        twist = np.cross(flex, abd)  # ~ the arm axis, made exactly orthogonal to flex and abd
        twist *= np.sign(twist @ (s * arm))
        frames[f"upperarm01.{side}"] = np.stack([flex, abd, twist])
        # elbow: hinge about upper x fore (rotating the forearm further along its flexion arc)
        fore = _unit(sk[f"wrist.{side}"] - sk[f"lowerarm01.{side}"])
        hinge = _unit(np.cross(arm, fore))
        frames[f"lowerarm01.{side}"] = np.stack([hinge, np.cross(fore, hinge), s * fore])
    for bone in _SPINE + _NECK:
        frames[bone] = np.eye(3)
    return frames


def rest_offsets_deg(body: "AnnyBody") -> dict[str, np.ndarray]:
    """Anatomical angles of the rest pose itself (the A-pose is not anatomical zero)."""
    sk = _rest_skeleton(id(body), body)
    out = {}
    for side in ("L", "R"):
        sgn = _side_sign(side)
        thigh = sk[f"lowerleg01.{side}"] - sk[f"upperleg01.{side}"]
        shin = sk[f"foot.{side}"] - sk[f"lowerleg01.{side}"]
        # sagittal angles (forward = +): the rest thigh is ~5° flexed and ~5° abducted, the rest
        # knee ~10° flexed
        thigh_sag = np.degrees(np.arctan2(-thigh[1], -thigh[2]))
        shin_sag = np.degrees(np.arctan2(-shin[1], -shin[2]))
        out[f"upperleg01.{side}"] = np.array(
            [thigh_sag, np.degrees(np.arctan2(sgn * thigh[0], -thigh[2])), 0.0])
        out[f"lowerleg01.{side}"] = np.array([thigh_sag - shin_sag, 0.0, 0.0])
        arm = _unit(sk[f"lowerarm01.{side}"] - sk[f"upperarm01.{side}"])
        fore = _unit(sk[f"wrist.{side}"] - sk[f"lowerarm01.{side}"])
        abduction = np.degrees(np.arccos(np.clip(-arm[2], -1, 1)))  # 0 = hanging straight down
        flexion = np.degrees(np.arccos(np.clip(arm @ fore, -1, 1)))  # 0 = straight elbow
        out[f"upperarm01.{side}"] = np.array([0.0, abduction, 0.0])
        out[f"lowerarm01.{side}"] = np.array([flexion, 0.0, 0.0])
    return out


# anatomical (absolute) limits in degrees: (min, max) per joint-frame axis
_ANATOMICAL_LIMITS_DEG: dict[str, tuple[tuple[float, float], ...]] = {
    "upperleg01": ((-30, 120), (-30, 45), (-45, 45)),
    "lowerleg01": ((-5, 135), (-5, 5), (-10, 10)),
    "foot": ((-50, 20), (-15, 35), (-15, 15)),
    "clavicle": ((-15, 15), (-10, 30), (-15, 20)),
    # glenohumeral share of the 180° abduction / flexion (scapula takes the rest, via clavicle)
    "upperarm01": ((-60, 150), (0, 150), (-90, 70)),
    "lowerarm01": ((0, 150), (-5, 5), (-80, 80)),
}
_SPINE_LIMITS_DEG = ((-25 / 5, 80 / 5), (-35 / 5, 35 / 5), (-45 / 5, 45 / 5))
_NECK_LIMITS_DEG = ((-60 / 4, 50 / 4), (-45 / 4, 45 / 4), (-80 / 4, 80 / 4))


@dataclass(frozen=True)
class JointLimits:
    """Per-bone box limits in each bone's anatomical joint frame.

    Attributes:
        bone_labels: the body's bone names, length J.
        frames: (J, 3, 3) float64 joint frames; ``anatomical = frames[j] @ rotvec_local[j]``
            (rows are the anatomical axes expressed in anny's local-ref frame; identity for bones
            without an anatomical entry, whose limits are then on the raw x/y/z components).
        lower, upper: (J, 3) float64 radians, per anatomical axis, **relative to the rest pose**
            (the A-pose's own shoulder abduction / elbow flexion is subtracted), so that the rest
            pose (zeros) is always inside. The root has (-pi, pi): it is the global orientation.
    """

    bone_labels: tuple[str, ...]
    frames: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    def to_anatomical(self, pose_rotvec: np.ndarray) -> np.ndarray:
        """(..., J, 3) local rotvecs -> (..., J, 3) anatomical-frame components (radians)."""
        return np.einsum("jab,...jb->...ja", self.frames, pose_rotvec)

    def from_anatomical(self, anatomical: np.ndarray) -> np.ndarray:
        return np.einsum("jba,...jb->...ja", self.frames, anatomical)

    def contains(self, pose_rotvec: np.ndarray, atol: float = 1e-6) -> np.ndarray:
        """(...,) bool: every bone inside its box."""
        a = self.to_anatomical(np.asarray(pose_rotvec, np.float64))
        return ((a >= self.lower - atol) & (a <= self.upper + atol)).all(axis=(-1, -2))

    @staticmethod
    def for_body(body: "AnnyBody") -> "JointLimits":
        return _limits_for(id(body), body)


@functools.lru_cache(maxsize=4)
def _limits_for(body_id: int, body: "AnnyBody") -> JointLimits:
    frames_by_bone = _joint_frames(body)
    offsets = rest_offsets_deg(body)
    j = len(body.bone_labels)
    frames = np.tile(np.eye(3), (j, 1, 1))
    lower = np.full((j, 3), -GENERIC_LIMIT_RAD)
    upper = np.full((j, 3), GENERIC_LIMIT_RAD)
    for i, label in enumerate(body.bone_labels):
        base = label.split(".")[0]
        if label == "root":
            lower[i], upper[i] = -np.pi, np.pi
            continue
        if label in _SPINE:
            lim = _SPINE_LIMITS_DEG
        elif label in _NECK:
            lim = _NECK_LIMITS_DEG
        elif base in _ANATOMICAL_LIMITS_DEG:
            lim = _ANATOMICAL_LIMITS_DEG[base]
        else:
            continue
        frames[i] = frames_by_bone[label]
        off = offsets.get(label, np.zeros(3))
        lo = np.array([a for a, _ in lim], np.float64) - off
        hi = np.array([b for _, b in lim], np.float64) - off
        lower[i], upper[i] = np.deg2rad(np.minimum(lo, 0.0)), np.deg2rad(np.maximum(hi, 0.0))
    return JointLimits(tuple(body.bone_labels), frames, lower, upper)


def clamp_to_limits(pose_rotvec: np.ndarray, body: "AnnyBody") -> np.ndarray:
    """Clamp (J, 3) or (N, J, 3) local rotvecs to :class:`JointLimits` (box in the joint frame)."""
    lim = JointLimits.for_body(body)
    p = np.asarray(pose_rotvec, np.float64)
    if p.shape[-2:] != (len(lim.bone_labels), 3):
        raise ValueError(f"pose must be (..., {len(lim.bone_labels)}, 3), got {p.shape}")
    a = np.clip(lim.to_anatomical(p), lim.lower, lim.upper)
    return lim.from_anatomical(a).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# sampling

def _mirror(d: dict[str, tuple[float, float, float]]) -> dict[str, tuple[float, float, float]]:
    """Swap L/R of an anatomical pose (the joint frames are mirrored, so values carry over);
    central bones' lateral bend and axial rotation change sign."""
    out = {}
    for k, v in d.items():
        if k.endswith(".L"):
            out[k[:-2] + ".R"] = v
        elif k.endswith(".R"):
            out[k[:-2] + ".L"] = v
        else:
            out[k] = (v[0], -v[1], -v[2])
    return out


def _spread(total: tuple[float, float, float], bones: tuple[str, ...]) -> dict[str, tuple]:
    n = len(bones)
    return {b: tuple(t / n for t in total) for b in bones}


# Arm targets (world metres, mean body, rest skeleton) for kinds where the hand must land on the
# body; solved once per body by inverse kinematics and then jittered. Torso front is at y ~ -0.13
# m and its side at |x| ~ 0.13-0.15 m between z = 0.1 and 0.4 (measured on the rest mesh), so the
# targets keep the forearms >= 4 cm in front of / beside it; in arms_crossed the left forearm lies
# in front of (more -y) and below the right one so the two do not interpenetrate.
_ARM_TARGETS: dict[str, dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]] = {
    # side: (elbow, wrist)
    "hands_on_hips": {"L": ((0.37, 0.03, 0.25), (0.19, -0.02, 0.13)),
                      "R": ((-0.37, 0.03, 0.25), (-0.19, -0.02, 0.13))},
    "arms_crossed": {"L": ((0.14, -0.19, 0.26), (-0.07, -0.27, 0.31)),
                     "R": ((-0.15, -0.19, 0.28), (0.06, -0.235, 0.37))},
}


@functools.lru_cache(maxsize=8)
def _arm_ik_deg(body_id: int, body: "AnnyBody", kind: str, side: str) -> tuple[tuple, tuple]:
    """Absolute anatomical (shoulder, elbow) angles in degrees reaching ``_ARM_TARGETS``.

    Forward kinematics of the two-bone chain with the rest skeleton, using that local-ref frames
    are world-aligned at rest (module docstring); checked against anny's forward pass in
    tests/test_poses.py. Solved with bounded least squares inside :class:`JointLimits`.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    sk = _rest_skeleton(id(body), body)
    lim = JointLimits.for_body(body)
    ua, la = lim.bone_labels.index(f"upperarm01.{side}"), lim.bone_labels.index(f"lowerarm01.{side}")
    s0, e0, w0 = sk[f"upperarm01.{side}"], sk[f"lowerarm01.{side}"], sk[f"wrist.{side}"]
    elbow_t, wrist_t = (np.asarray(t) for t in _ARM_TARGETS[kind][side])

    def fk(x):
        r_ua = Rotation.from_rotvec(lim.frames[ua].T @ x[:3]).as_matrix()
        r_la = Rotation.from_rotvec(lim.frames[la].T @ np.array([x[3], 0.0, 0.0])).as_matrix()
        elbow = s0 + r_ua @ (e0 - s0)
        return elbow, elbow + r_ua @ r_la @ (w0 - e0)

    def residual(x):
        elbow, wrist = fk(x)
        return np.concatenate([elbow - elbow_t, wrist - wrist_t])

    lo = np.r_[lim.lower[ua], lim.lower[la, 0]]
    hi = np.r_[lim.upper[ua], lim.upper[la, 0]]
    best = None
    for x0 in (np.zeros(4), np.array([0.5, -0.3, 0.8, 0.8]), np.array([-0.3, 0.3, 0.5, 1.0])):
        sol = least_squares(residual, np.clip(x0, lo + 1e-6, hi - 1e-6), bounds=(lo, hi))
        if best is None or sol.cost < best.cost:
            best = sol
    off = rest_offsets_deg(body)
    shoulder = np.degrees(best.x[:3]) + off[f"upperarm01.{side}"]
    elbow = np.array([np.degrees(best.x[3]), 0.0, 0.0]) + off[f"lowerarm01.{side}"]
    return tuple(shoulder.tolist()), tuple(elbow.tolist())


def _anatomical_mean(kind: str, rng: np.random.Generator, body: "AnnyBody") -> tuple[dict, float]:
    """Mean anatomical pose of ``kind`` in absolute degrees (before jitter) and jitter std (deg)."""
    u = rng.uniform
    p: dict[str, tuple[float, float, float]] = {}
    # relaxed arms hanging near the body (abduction ~10°, elbow ~15°) unless a kind says otherwise
    for s in ("L", "R"):
        p[f"upperarm01.{s}"] = (u(-5, 10), u(6, 15), u(0, 20))
        p[f"lowerarm01.{s}"] = (u(10, 30), 0.0, u(0, 40))
    jitter = 3.0
    if kind == "standing":
        # relaxed or contrapposto: weight on one leg, the other knee bent, pelvis/spine counter-tilt
        w = u(0, 1)
        p |= {"upperleg01.L": (u(-3, 3), u(0, 5), u(-5, 10)),
              "upperleg01.R": (u(0, 12) * w, u(0, 6) * w, u(0, 10)),
              "lowerleg01.L": (u(0, 4), 0.0, 0.0), "lowerleg01.R": (u(5, 20) * w, 0.0, 0.0),
              "foot.R": (-u(0, 8) * w, 0.0, 0.0)}
        p |= _spread((u(-3, 5), -u(0, 8) * w, u(-6, 6)), _SPINE)
        p |= _spread((u(-5, 10), u(-6, 6), u(-15, 15)), _NECK)
        if rng.random() < 0.5:
            p = _mirror(p)
    elif kind == "walking":
        # one stride phase: lead hip flexed 15-25°, trail hip extended 5-12°, one knee in swing
        swing = u(0, 1)  # 0 = double support (both knees ~straight), 1 = mid-swing of trail leg
        p |= {"upperleg01.L": (u(18, 30), u(0, 4), u(-5, 5)),
              "upperleg01.R": (-u(6, 14), u(0, 4), u(-5, 5)),
              "lowerleg01.L": (u(2, 15), 0.0, 0.0),
              "lowerleg01.R": (10 + 50 * swing, 0.0, 0.0),
              "foot.L": (u(0, 10), 0.0, 0.0), "foot.R": (-u(5, 20), 0.0, 0.0),
              # arms swing opposite to the legs
              "upperarm01.L": (-u(10, 25), u(6, 12), u(0, 15)),
              "upperarm01.R": (u(15, 30), u(6, 12), u(0, 15)),
              "lowerarm01.L": (u(10, 25), 0.0, u(10, 40)),
              "lowerarm01.R": (u(25, 50), 0.0, u(10, 40))}
        p |= _spread((u(0, 6), 0.0, u(4, 10)), _SPINE)  # thorax counter-rotation
        p |= _spread((u(0, 8), 0.0, u(-8, 0)), _NECK)
        if rng.random() < 0.5:
            p = _mirror(p)
    elif kind == "sitting":
        # seated without a chair: hips and knees 60-90°, feet roughly under the knees
        hip, knee = u(60, 90), u(60, 90)
        p |= {f"upperleg01.{s}": (hip + u(-8, 8), u(2, 12), u(-5, 5)) for s in ("L", "R")}
        p |= {f"lowerleg01.{s}": (knee + u(-8, 8), 0.0, 0.0) for s in ("L", "R")}
        p |= {f"foot.{s}": (u(-10, 10), 0.0, 0.0) for s in ("L", "R")}
        for s in ("L", "R"):  # hands resting on the thighs
            p[f"upperarm01.{s}"] = (u(20, 40), u(10, 20), u(10, 30))
            p[f"lowerarm01.{s}"] = (u(30, 60), 0.0, u(30, 60))
        p |= _spread((u(0, 20), u(-5, 5), u(-8, 8)), _SPINE)
        p |= _spread((u(-5, 10), 0.0, u(-10, 10)), _NECK)
    elif kind == "arms_raised":
        both = rng.random() < 0.6
        for s in ("L", "R") if both else ("L",):
            p[f"upperarm01.{s}"] = (u(0, 40), u(110, 150), u(-30, 0))
            p[f"clavicle.{s}"] = (0.0, u(10, 25), 0.0)
            p[f"lowerarm01.{s}"] = (u(0, 50), 0.0, u(0, 40))
        p |= _spread((u(-10, 0), 0.0, 0.0), _SPINE)
        p |= _spread((u(-15, 0), 0.0, 0.0), _NECK)
        if not both and rng.random() < 0.5:
            p = _mirror(p)
    elif kind in ("arms_crossed", "hands_on_hips"):
        for s in ("L", "R"):
            shoulder, elbow = _arm_ik_deg(id(body), body, kind, s)
            p[f"upperarm01.{s}"] = shoulder
            p[f"lowerarm01.{s}"] = (elbow[0], 0.0, u(20, 50) if kind == "arms_crossed" else u(0, 30))
        if kind == "hands_on_hips":
            p |= {f"upperleg01.{s}": (u(-3, 3), u(0, 6), u(-5, 10)) for s in ("L", "R")}
        p |= _spread((u(-3, 5), 0.0, 0.0), _SPINE)
        p |= _spread((u(-5, 10), u(-5, 5), u(-15, 15)), _NECK)
        jitter = 1.5  # the hands must stay on the body
    elif kind == "leaning":
        # forward bend at the hips and spine, or a lateral lean
        if rng.random() < 0.6:
            hip = u(10, 45)
            p |= {f"upperleg01.{s}": (hip + u(-3, 3), u(0, 5), 0.0) for s in ("L", "R")}
            p |= {f"lowerleg01.{s}": (u(0, 15), 0.0, 0.0) for s in ("L", "R")}
            p |= _spread((u(10, 50), 0.0, u(-10, 10)), _SPINE)
            p |= _spread((u(-30, 0), 0.0, 0.0), _NECK)  # looking ahead
            for s in ("L", "R"):
                p[f"upperarm01.{s}"] = (u(10, 40) + hip * 0.5, u(6, 15), u(0, 20))
        else:
            p |= _spread((0.0, u(10, 30), 0.0), _SPINE)
            p |= _spread((0.0, -u(0, 15), 0.0), _NECK)
            p |= {"upperleg01.L": (0.0, u(0, 8), 0.0), "upperleg01.R": (0.0, u(0, 8), 0.0)}
            if rng.random() < 0.5:
                p = _mirror(p)
    elif kind == "twisting":
        p |= _spread((u(0, 10), u(-5, 5), u(20, 45)), _SPINE)
        p |= _spread((0.0, 0.0, u(10, 40)), _NECK)
        p |= {"upperarm01.L": (-u(0, 25), u(15, 35), u(0, 30)),
              "upperarm01.R": (u(20, 50), u(15, 30), u(20, 50)),
              "lowerarm01.L": (u(20, 60), 0.0, u(20, 50)), "lowerarm01.R": (u(40, 90), 0.0, u(20, 50)),
              "upperleg01.L": (u(0, 8), u(0, 6), u(0, 15)), "upperleg01.R": (u(0, 8), u(0, 6), -u(0, 10))}
        if rng.random() < 0.5:
            p = _mirror(p)
    elif kind == "t_pose":
        for s in ("L", "R"):
            p[f"upperarm01.{s}"] = (u(-8, 8), u(85, 95), u(-10, 10))
            p[f"lowerarm01.{s}"] = (u(0, 10), 0.0, u(0, 20))
        p |= {f"upperleg01.{s}": (0.0, u(0, 10), 0.0) for s in ("L", "R")}
        jitter = 2.0
    elif kind == "a_pose":
        ab = u(30, 60)
        for s in ("L", "R"):
            p[f"upperarm01.{s}"] = (u(-8, 8), ab + u(-5, 5), u(-10, 10))
            p[f"lowerarm01.{s}"] = (u(0, 30), 0.0, u(0, 20))
        p |= {f"upperleg01.{s}": (0.0, u(0, 12), 0.0) for s in ("L", "R")}
        jitter = 2.0
    else:
        raise ValueError(f"unknown pose kind {kind!r}; expected one of {POSE_KINDS}")
    return p, jitter


def sample_pose(rng: np.random.Generator, body: "AnnyBody", kind: str | None = None) -> np.ndarray:
    """One pose of ``kind`` (uniformly random kind when None).

    Returns:
        (J, 3) float32 local-ref rotation vectors (radians), zero = rest pose, inside
        :class:`JointLimits`. Deterministic given the generator state.
    """
    if kind is None:
        kind = POSE_KINDS[int(rng.integers(len(POSE_KINDS)))]
    mean_deg, jitter_deg = _anatomical_mean(kind, rng, body)
    lim = JointLimits.for_body(body)
    offsets = rest_offsets_deg(body)
    index = {b: i for i, b in enumerate(lim.bone_labels)}
    anatomical = np.zeros((len(lim.bone_labels), 3))
    # anatomical defaults for every limited joint = anatomical zero (arms down, elbows straight),
    # which differs from the rest pose for the arms; kinds override
    for label, off in offsets.items():
        anatomical[index[label]] = -np.deg2rad(off)
    for label, deg in sorted(mean_deg.items()):
        anatomical[index[label]] = np.deg2rad(np.asarray(deg, np.float64) - offsets.get(label, 0.0))
    # jitter only on joints the table covers (frames != identity or spine/neck)
    covered = np.array([b == "root" or b.split(".")[0] in _ANATOMICAL_LIMITS_DEG
                        or b in _SPINE or b in _NECK for b in lim.bone_labels])
    # Gaussian jitter truncated at 2 sigma, so a kind keeps its character (a 3.5-sigma draw once
    # turned a walking stride's lead hip into a straight leg)
    noise = np.clip(rng.normal(0.0, 1.0, size=anatomical.shape), -2.0, 2.0) * np.deg2rad(jitter_deg)
    noise[~covered] = 0.0
    noise[index["root"]] = 0.0
    anatomical = np.clip(anatomical + noise, lim.lower, lim.upper)
    return lim.from_anatomical(anatomical).astype(np.float32)


def sample_poses(rng: np.random.Generator, body: "AnnyBody", n: int,
                 kinds: tuple[str, ...] | list[str] | None = None) -> tuple[np.ndarray, list[str]]:
    """``n`` poses; kinds drawn uniformly from ``kinds`` (default :data:`POSE_KINDS`).

    Returns ((n, J, 3) float32, list of the n kinds used).
    """
    kinds = tuple(POSE_KINDS if kinds is None else kinds)
    for k in kinds:
        if k not in POSE_KINDS:
            raise ValueError(f"unknown pose kind {k!r}; expected one of {POSE_KINDS}")
    used = [kinds[int(i)] for i in rng.integers(len(kinds), size=n)]
    poses = np.stack([sample_pose(rng, body, k) for k in used]) if n else \
        np.zeros((0, body.num_bones, 3), np.float32)
    return poses, used


# ----------------------------------------------------------------------------------------------
# files

def save_poses(path: str | os.PathLike, poses: np.ndarray, body: "AnnyBody") -> None:
    """Write (N, J, 3) or (J, 3) poses.

    ``.npz``: arrays ``poses`` (N, J, 3) float32 and ``bone_labels`` (J,) str.
    ``.json``: ``{"bone_labels": [...], "poses": [[[x, y, z], ...], ...]}``.
    Written atomically.
    """
    from garverse.io.atomic import atomic_path, write_json

    p = np.asarray(poses, np.float32)
    if p.ndim == 2:
        p = p[None]
    if p.shape[1:] != (body.num_bones, 3):
        raise ValueError(f"poses must be (N, {body.num_bones}, 3), got {p.shape}")
    path = Path(path)
    if path.suffix == ".npz":
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, poses=p, bone_labels=np.array(body.bone_labels))
    elif path.suffix == ".json":
        write_json(path, {"bone_labels": list(body.bone_labels), "poses": p.astype(np.float64).tolist()})
    else:
        raise ValueError(f"pose file must end in .npz or .json, got {path.name}")


def _from_named(named: dict, labels: list[str], where: str) -> np.ndarray:
    """{bone: [x, y, z]} -> (J, 3); missing bones stay at rest."""
    out = np.zeros((len(labels), 3))
    index = {b: i for i, b in enumerate(labels)}
    for bone, rv in named.items():
        if bone not in index:
            raise PoseFileError(f"{where}: unknown bone {bone!r} (anny bones are e.g. "
                                f"'upperleg01.L', 'spine01', 'head')")
        v = np.asarray(rv, np.float64)
        if v.shape != (3,):
            raise PoseFileError(f"{where}: bone {bone!r} needs a 3-vector, got shape {v.shape}")
        out[index[bone]] = v
    return out


def load_poses(path: str | os.PathLike, body: "AnnyBody | None" = None) -> np.ndarray:
    """Read poses as (N, J, 3) float32 in the body's bone order.

    Accepted formats:
      * ``.npz`` with ``poses`` (N, J, 3) or (J, 3) and ``bone_labels`` (J,) — bones may be in any
        order or a subset (missing bones stay at rest);
      * ``.json``: ``{"bone_labels": [...], "poses": [...]}`` likewise, or a bone-name -> rotvec
        mapping ``{"upperleg01.L": [x, y, z], ...}``, or a list of such mappings.
    Rotation vectors are radians in anny's local-ref frames. Raises :class:`PoseFileError` for
    unreadable files, unknown bones, wrong shapes or non-finite values.
    """
    if body is None:
        from garverse.body.anny_body import get_body

        body = get_body()
    labels = list(body.bone_labels)
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"pose file not found: {path}")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "poses" not in z or "bone_labels" not in z:
                    raise PoseFileError(f"{path}: .npz needs arrays 'poses' and 'bone_labels'")
                data = {"poses": z["poses"], "bone_labels": [str(s) for s in z["bone_labels"]]}
        elif path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            raise PoseFileError(f"pose file must end in .npz or .json, got {path.name}")
    except PoseFileError:
        raise
    except Exception as exc:  # numpy / json raise many types
        raise PoseFileError(f"cannot read pose file {path}: {exc}") from exc

    if isinstance(data, dict) and "poses" in data:
        file_labels = list(data.get("bone_labels") or [])
        try:
            arr = np.asarray(data["poses"], np.float64)
        except (TypeError, ValueError) as exc:
            raise PoseFileError(f"{path}: 'poses' is not a numeric array: {exc}") from exc
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[1] != len(file_labels):
            raise PoseFileError(f"{path}: 'poses' must be (N, {len(file_labels)}, 3) to match "
                                f"'bone_labels', got {arr.shape}")
        out = np.stack([_from_named(dict(zip(file_labels, a)), labels, str(path)) for a in arr]) \
            if len(arr) else np.zeros((0, len(labels), 3))
    elif isinstance(data, dict):
        out = _from_named(data, labels, str(path))[None]
    elif isinstance(data, list) and all(isinstance(d, dict) for d in data):
        out = np.stack([_from_named(d, labels, f"{path}[{i}]") for i, d in enumerate(data)]) \
            if data else np.zeros((0, len(labels), 3))
    else:
        raise PoseFileError(f"{path}: expected a bone -> rotvec mapping or {{'bone_labels', 'poses'}}")
    if not np.isfinite(out).all():
        raise PoseFileError(f"{path}: non-finite rotation values")
    return out.astype(np.float32)


def render_contact_sheet(path: str | os.PathLike, body: "AnnyBody", seed: int = 0,
                         per_kind: int = 3, size: int = 160) -> None:
    """PNG grid: one row per kind, ``per_kind`` samples, each drawn front and side (orthographic)."""
    import torch
    from PIL import Image, ImageDraw

    from garverse.body.preview import render_orthographic

    rng = np.random.default_rng(seed)
    rows = []
    for kind in POSE_KINDS:
        poses = np.stack([sample_pose(rng, body, kind) for _ in range(per_kind)])
        params = body.default_params(per_kind)
        params.pose_rotvec = torch.from_numpy(poses)
        with torch.no_grad():
            verts = body.forward(params).vertices_posed.numpy()
        tiles = []
        for v in verts:
            centre = np.array([0.0, 0.0, v[:, 2].mean()])
            for view in ("front", "side"):
                tiles.append(render_orthographic(v, body.faces, size, view, 2.1, centre))
        row = np.concatenate(tiles, axis=1)
        im = Image.fromarray(row)
        ImageDraw.Draw(im).text((4, 4), kind, fill=(255, 255, 0))
        rows.append(np.asarray(im))
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)


if __name__ == "__main__":  # python -m garverse.body.poses OUT.png [SEED]
    import sys

    from garverse.body.anny_body import get_body

    render_contact_sheet(sys.argv[1], get_body(), int(sys.argv[2]) if len(sys.argv) > 2 else 0)
