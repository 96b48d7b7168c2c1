"""Body measurements the garment programs are built on: horizontal torso/hip sections, arm and
leg axes with their radii, and key heights, all from a rest-pose body mesh (world frame, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Half-height of the slab of body vertices used for one section [m].
SECTION_HALF_HEIGHT_M = 0.015

PART_NAMES = ("torso", "head", "arm_L", "arm_R", "leg_L", "leg_R")


def part_labels(bone_labels: list[str], skin_weights: np.ndarray) -> np.ndarray:
    """(V,) index into :data:`PART_NAMES` from each vertex's dominant bone."""
    def part_of(bone: str) -> int:
        side = bone.rsplit(".", 1)[-1] if "." in bone else ""
        if bone.startswith(("upperleg", "lowerleg", "foot", "toe")):
            return PART_NAMES.index(f"leg_{side}")
        if bone.startswith(("shoulder", "upperarm", "lowerarm", "wrist", "finger", "metacarpal")):
            return PART_NAMES.index(f"arm_{side}")
        if bone.startswith(("neck", "head", "eye")):
            return PART_NAMES.index("head")
        return PART_NAMES.index("torso")

    bone_part = np.array([part_of(b) for b in bone_labels])
    return bone_part[np.argmax(skin_weights, axis=1)]


@dataclass(frozen=True)
class Limb:
    """A limb axis polyline with a radius profile.

    Attributes:
        points: (K, 3) axis polyline from the root joint outward (shoulder->elbow->wrist, hip->knee->ankle).
        lengths: (K,) cumulative arc length along ``points`` [m].
        radius_t: (M,) sample positions along the axis [m]; radius: (M, 2) body half-widths
            along the two section axes (e_side, e_front) at those positions [m].
    """

    points: np.ndarray
    lengths: np.ndarray
    radius_t: np.ndarray
    radius: np.ndarray

    @property
    def length(self) -> float:
        return float(self.lengths[-1])

    def point(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) axis points at arc lengths t (extrapolated linearly past the ends)."""
        t = np.asarray(t, dtype=np.float64)
        seg = np.clip(np.searchsorted(self.lengths, t, side="right") - 1, 0, len(self.lengths) - 2)
        t0, t1 = self.lengths[seg], self.lengths[seg + 1]
        w = (t - t0) / np.maximum(t1 - t0, 1e-9)
        return self.points[seg] + w[:, None] * (self.points[seg + 1] - self.points[seg])

    def direction(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) unit axis directions, blended across joints to avoid kinks."""
        t = np.asarray(t, dtype=np.float64)
        seg_dirs = np.diff(self.points, axis=0)
        seg_dirs /= np.linalg.norm(seg_dirs, axis=1, keepdims=True)
        # Blend linearly between segment directions over +-4 cm around each inner joint.
        out = np.zeros((len(t), 3))
        blend = 0.04
        for i, ti in enumerate(t):
            d = seg_dirs[0].copy()
            for j in range(1, len(seg_dirs)):
                w = np.clip((ti - (self.lengths[j] - blend)) / (2 * blend), 0.0, 1.0)
                d = (1 - w) * d + w * seg_dirs[j]
            out[i] = d / np.linalg.norm(d)
        return out

    def half_widths(self, t: np.ndarray) -> np.ndarray:
        """(N, 2) body half-widths at arc length t (clamped to the measured range)."""
        t = np.asarray(t, dtype=np.float64)
        return np.stack([np.interp(t, self.radius_t, self.radius[:, k]) for k in range(2)], axis=1)


@dataclass(frozen=True)
class BodyMeasurements:
    """Heights [m] and sections of a rest-pose body (world frame, Z-up, subject faces -Y).

    Attributes:
        z_*: key heights. Sections: ``section(z, which)`` gives (cx, cy, half_x, half_y).
        arm_L / arm_R / leg_L / leg_R: limb axes with radius profiles.
        neck_base: (3,) base of the neck (front-back centre), shoulder_L/R: (3,) shoulder joints.
    """

    z_neck_base: float
    z_shoulder: float
    z_armpit: float
    z_chest: float
    z_waist: float
    z_hip: float
    z_crotch: float
    z_knee: float
    z_ankle: float
    neck_base: np.ndarray
    neck_radius: float
    arm_L: Limb
    arm_R: Limb
    leg_L: Limb
    leg_R: Limb
    _lower_pts: np.ndarray

    def section(self, z: np.ndarray) -> np.ndarray:
        """(N, 4) box-fitted ellipse (cx, cy, half_x, half_y) of the body's horizontal section at
        heights z, over torso and legs (arms and head excluded): below the crotch it is the hull
        of both legs, which a skirt must clear. Heights outside the range clamp to the nearest.
        """
        pts = self._lower_pts
        z = np.atleast_1d(np.asarray(z, dtype=np.float64))
        zs = pts[:, 2]
        out = np.zeros((len(z), 4))
        zc = np.clip(z, zs.min() + SECTION_HALF_HEIGHT_M, zs.max() - SECTION_HALF_HEIGHT_M)
        for i, zi in enumerate(zc):
            half = SECTION_HALF_HEIGHT_M
            sel = pts[np.abs(zs - zi) < half]
            while len(sel) < 8:  # sparse slabs (ankles, shoulders): widen until enough points
                half *= 1.5
                sel = pts[np.abs(zs - zi) < half]
            lo, hi = sel[:, :2].min(0), sel[:, :2].max(0)
            out[i] = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2]
        return out


def _limb(vertices: np.ndarray, mask: np.ndarray, joints: list[np.ndarray], extend_m: float) -> Limb:
    pts = np.asarray(joints, dtype=np.float64)
    # Extend past the last joint (the hand / foot) so sleeves and legs can run to the wrist/ankle.
    if extend_m > 0:
        end_dir = pts[-1] - pts[-2]
        pts = np.concatenate([pts, (pts[-1] + extend_m * end_dir / np.linalg.norm(end_dir))[None]], axis=0)
    lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    limb0 = Limb(pts, lengths, np.array([0.0, 1.0]), np.zeros((2, 2)))
    v = vertices[mask]
    # Project limb vertices onto the polyline: arc length and offset in the section frame.
    ts = np.linspace(0.0, lengths[-2] if extend_m > 0 else lengths[-1], 40)
    axis_pts = limb0.point(ts)
    dirs = limb0.direction(ts)
    radius = np.zeros((len(ts), 2))
    for i, (p, d) in enumerate(zip(axis_pts, dirs)):
        e_side, e_front = section_frame(d[None])
        rel = v - p
        along = rel @ d
        sel = np.abs(along) < SECTION_HALF_HEIGHT_M
        if sel.sum() < 5:
            radius[i] = radius[i - 1] if i else 0.03
            continue
        radius[i] = [np.abs(rel[sel] @ e_side[0]).max(), np.abs(rel[sel] @ e_front[0]).max()]
    # Smooth the measured profile (vertex slabs are noisy): Gaussian over ~3 samples (~4 cm).
    from scipy.ndimage import gaussian_filter1d

    radius = gaussian_filter1d(radius, sigma=2.0, axis=0, mode="nearest")
    return Limb(pts, lengths, ts, radius)


def section_frame(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (e_side, e_front) perpendicular to limb ``directions`` (N, 3).

    e_front is world -Y (the subject's front) made perpendicular to the axis; e_side completes a
    frame whose +side points away from the body's midline for left limbs... callers pick signs.
    """
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    front = np.array([0.0, -1.0, 0.0])
    e_front = front - (d @ front)[:, None] * d
    e_front /= np.linalg.norm(e_front, axis=1, keepdims=True)
    e_side = np.cross(e_front, d)
    e_side /= np.linalg.norm(e_side, axis=1, keepdims=True)
    return e_side, e_front


def measure_body(vertices_rest: np.ndarray, joints_rest: np.ndarray, bone_labels: list[str],
                 skin_weights: np.ndarray) -> BodyMeasurements:
    """Measure a rest-pose anny body.

    Args:
        vertices_rest: (V, 3) rest vertices [m]; joints_rest: (J, 3) bone heads [m];
        bone_labels: J names; skin_weights: (V, J).
    """
    v = np.asarray(vertices_rest, dtype=np.float64)
    j = {name: np.asarray(joints_rest[i], dtype=np.float64) for i, name in enumerate(bone_labels)}
    parts = part_labels(bone_labels, np.asarray(skin_weights))
    torso = parts == PART_NAMES.index("torso")
    legs = (parts == PART_NAMES.index("leg_L")) | (parts == PART_NAMES.index("leg_R"))

    arm_L = _limb(v, parts == PART_NAMES.index("arm_L"),
                  [j["upperarm01.L"], j["lowerarm01.L"], j["wrist.L"]], 0.02)
    arm_R = _limb(v, parts == PART_NAMES.index("arm_R"),
                  [j["upperarm01.R"], j["lowerarm01.R"], j["wrist.R"]], 0.02)
    leg_L = _limb(v, parts == PART_NAMES.index("leg_L"),
                  [j["upperleg01.L"], j["lowerleg01.L"], j["foot.L"]], 0.0)
    leg_R = _limb(v, parts == PART_NAMES.index("leg_R"),
                  [j["upperleg01.R"], j["lowerleg01.R"], j["foot.R"]], 0.0)

    torso_pts = v[torso]
    lower_pts = v[torso | legs]
    # Crotch: the lowest torso-labelled point between the thighs.
    between = torso_pts[np.abs(torso_pts[:, 0]) < 0.03]
    z_crotch = float(between[:, 2].min())
    z_neck_base = float(j["neck01"][2])
    z_shoulder = float(0.5 * (j["upperarm01.L"][2] + j["upperarm01.R"][2]))
    z_armpit = float(z_shoulder - 0.5 * (arm_L.radius[0].max() + arm_R.radius[0].max()) - 0.02)
    z_hip_joint = float(0.5 * (j["upperleg01.L"][2] + j["upperleg01.R"][2]))

    tmp = BodyMeasurements(z_neck_base, z_shoulder, z_armpit, 0, 0, 0, z_crotch, 0, 0,
                           np.zeros(3), 0.0, arm_L, arm_R, leg_L, leg_R, lower_pts)
    # Natural waist: narrowest torso section between the hip joints and the armpits.
    zz = np.linspace(z_hip_joint + 0.05, z_armpit - 0.12, 30)
    widths = tmp.section(zz)[:, 2]
    z_waist = float(zz[np.argmin(widths)])
    zz = np.linspace(z_crotch + 0.02, z_waist - 0.05, 30)
    z_hip = float(zz[np.argmax(tmp.section(zz)[:, 2])])
    zz = np.linspace(z_waist + 0.05, z_armpit, 20)
    z_chest = float(zz[np.argmax(tmp.section(zz)[:, 3])])

    head = v[parts == PART_NAMES.index("head")]
    neck_sel = head[np.abs(head[:, 2] - (z_neck_base + 0.03)) < SECTION_HALF_HEIGHT_M]
    neck_radius = float(0.5 * (np.ptp(neck_sel[:, 0]) + np.ptp(neck_sel[:, 1])) / 2) if len(neck_sel) else 0.06
    sec = tmp.section(np.array([z_neck_base]))[0]
    neck_base = np.array([0.0, sec[1], z_neck_base])
    return BodyMeasurements(
        z_neck_base=z_neck_base, z_shoulder=z_shoulder, z_armpit=z_armpit, z_chest=z_chest,
        z_waist=z_waist, z_hip=z_hip, z_crotch=z_crotch,
        z_knee=float(0.5 * (j["lowerleg01.L"][2] + j["lowerleg01.R"][2])),
        z_ankle=float(0.5 * (j["foot.L"][2] + j["foot.R"][2])),
        neck_base=neck_base, neck_radius=neck_radius,
        arm_L=arm_L, arm_R=arm_R, leg_L=leg_L, leg_R=leg_R,
        _lower_pts=lower_pts,
    )
