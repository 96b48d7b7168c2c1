"""MediaPipe pose (legacy ``mp.solutions.pose``, 0.10.21) behind one boundary.

This is the only module that sees MediaPipe's conventions; everything it returns is in ours:

* image landmarks: MediaPipe gives x, y normalised by the input width / height, with (0, 0) the
  top-left *corner* of the image; times the size that is our continuous pixel coordinate (pixel
  centres at i + 0.5, docs/conventions.md), plus the crop offset.
* world landmarks: metres, origin at the hip midpoint, axes x right, y down, z away from the camera
  (MediaPipe: "smaller z is closer to the camera"), i.e. already the OpenCV camera axes; we return
  them as camera-frame *directions* (the origin is not the camera).
* mask: MediaPipe's soft segmentation in [0, 1] at the input size, pasted into the full image.

Only ``model_complexity=1`` ships inside the wheel (0 and 2 download, which fails offline).
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

import numpy as np

from garverse.body.keypoints import mirror_label
from garverse.core.visibility import LANDMARK_SEEN, MASK_THRESHOLD

NUM_LANDMARKS = 33
#: MediaPipe landmark names in index order (BlazePose topology).
LANDMARK_NAMES: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
    "left_foot_index", "right_foot_index",
)
MP = {name: i for i, name in enumerate(LANDMARK_NAMES)}

#: anny COCO-23 keypoint -> MediaPipe landmark (garverse.body.keypoints order); MediaPipe's
#: foot_index is the tip of the foot, nearest anny's big toe; anny's small toes have no partner.
ANNY_TO_MEDIAPIPE: dict[str, str] = {
    **{n: n for n in ("nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
                      "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
                      "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                      "right_ankle", "left_heel", "right_heel")},
    "left_big_toe": "left_foot_index", "right_big_toe": "right_foot_index",
}

#: A landmark counts as seen when its visibility is at least this and it lies inside the image.
VISIBILITY_SEEN = LANDMARK_SEEN


@dataclass(frozen=True)
class PersonObservation:
    """One person's 2D/3D landmarks and mask, in the processed image.

    Attributes:
        landmarks_uv: (33, 2) float64 continuous pixel coordinates (u = column, v = row).
        visibility: (33,) float64 in [0, 1], MediaPipe's visibility times "inside the image".
        directions_camera: (33, 3) float64 metric landmark positions relative to the hip midpoint,
            OpenCV camera axes (x right, y down, z forward), metres. Use differences (bone
            directions); the absolute depth is unknown.
        mask: (h, w) float32 soft person mask in [0, 1] over the whole processed image.
        box: (x0, y0, x1, y1) int crop the pose ran on.
    """

    landmarks_uv: np.ndarray
    visibility: np.ndarray
    directions_camera: np.ndarray
    mask: np.ndarray
    box: tuple[int, int, int, int]
    left_right_corrected: bool = False
    """True when :func:`correct_back_view` relabelled left and right (a back view MediaPipe took
    for a front view)."""
    tracked: bool = False
    """True when the person was found by tracking the landmark network from a region
    (``vision.roi_pose``) because MediaPipe's face-anchored detector found nobody there."""

    @property
    def landmark_box(self) -> tuple[float, float, float, float]:
        seen = self.visibility >= VISIBILITY_SEEN
        uv = self.landmarks_uv[seen] if seen.sum() >= 2 else self.landmarks_uv
        return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))

    def to_body_keypoints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Landmarks in anny's COCO-23 keypoint order (garverse.body.keypoints.COCO23_LABELS).

        Returns ((23, 2) uv pixels, (23,) visibility (0 where no partner), (23, 3) camera-axis
        metric positions relative to the hip midpoint).
        """
        from garverse.body.keypoints import COCO23_LABELS

        uv = np.zeros((len(COCO23_LABELS), 2))
        vis = np.zeros(len(COCO23_LABELS))
        xyz = np.zeros((len(COCO23_LABELS), 3))
        for i, label in enumerate(COCO23_LABELS):
            if label in ANNY_TO_MEDIAPIPE:
                j = MP[ANNY_TO_MEDIAPIPE[label]]
                uv[i], vis[i], xyz[i] = self.landmarks_uv[j], self.visibility[j], self.directions_camera[j]
        return uv, vis, xyz

    @property
    def area_px(self) -> float:
        return float((self.mask >= MASK_THRESHOLD).sum())


_lock = threading.Lock()


@functools.lru_cache(maxsize=1)
def _pose_solution():
    import mediapipe as mp

    return mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1,
                                  enable_segmentation=True, min_detection_confidence=0.5)


def run_pose(rgb: np.ndarray, box: tuple[int, int, int, int] | None = None) -> PersonObservation | None:
    """MediaPipe pose on ``rgb[y0:y1, x0:x1]``; None when it finds nobody."""
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = box if box is not None else (0, 0, w, h)
    x0, y0, x1, y1 = max(0, int(x0)), max(0, int(y0)), min(w, int(x1)), min(h, int(y1))
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1])
    if crop.shape[0] < 32 or crop.shape[1] < 32:
        return None
    with _lock:  # the graph is not re-entrant
        res = _pose_solution().process(crop)
    if res.pose_landmarks is None:
        return None
    ch, cw = crop.shape[:2]
    lm = res.pose_landmarks.landmark
    uv = np.array([[x0 + p.x * cw, y0 + p.y * ch] for p in lm], np.float64)
    vis = np.array([p.visibility for p in lm], np.float64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    vis = vis * inside
    wl = res.pose_world_landmarks.landmark
    world = np.array([[p.x, p.y, p.z] for p in wl], np.float64)
    mask = np.zeros((h, w), np.float32)
    if res.segmentation_mask is not None:
        mask[y0:y1, x0:x1] = np.asarray(res.segmentation_mask, np.float32)
    return PersonObservation(uv, vis, world, mask, (x0, y0, x1, y1))


#: Each landmark's left/right partner (itself for the nose).
MIRROR: tuple[int, ...] = tuple(MP[mirror_label(n)] for n in LANDMARK_NAMES)
#: A face in the head crop at least this confident (BlazeFace short range) means a front view.
FACE_SCORE = 0.5
#: A head square less inside the image than this is cut by the frame (correct_back_view).
HEAD_INSIDE_MIN = 0.75
#: MediaPipe's nose this much closer to the camera than the mean of its ears means "facing it".
NOSE_IN_FRONT_M = 0.03


@functools.lru_cache(maxsize=1)
def _face_detector():
    import mediapipe as mp

    return mp.solutions.face_detection.FaceDetection(model_selection=0, min_detection_confidence=0.3)


def mirrored(obs: PersonObservation) -> PersonObservation:
    """The same person with left and right exchanged and facing the other way: landmark k takes
    the values of its partner MIRROR[k]; metric positions keep x, y and negate z (depth about the
    hip midpoint). Image positions, the mask and the box are unchanged."""
    m = list(MIRROR)
    d = obs.directions_camera[m].copy()
    d[:, 2] *= -1.0
    return PersonObservation(obs.landmarks_uv[m].copy(), obs.visibility[m].copy(), d, obs.mask, obs.box,
                             not obs.left_right_corrected, obs.tracked)


def head_square(obs: PersonObservation) -> tuple[float, float, float, float]:
    """The square (x0, y0, x1, y1) around the head landmarks, not clipped to the image: centred on
    the mean of the nose, eyes and ears, half-side the larger of 1.5 ear distances, half the
    shoulder distance and 16 px."""
    uv = obs.landmarks_uv
    head = uv[[MP[n] for n in ("nose", "left_eye", "right_eye", "left_ear", "right_ear")]]
    c = head.mean(0)
    ears = np.linalg.norm(uv[MP["left_ear"]] - uv[MP["right_ear"]])
    shoulders = np.linalg.norm(uv[MP["left_shoulder"]] - uv[MP["right_shoulder"]])
    half = max(1.5 * ears, 0.5 * shoulders, 16.0)
    return (float(c[0] - half), float(c[1] - half), float(c[0] + half), float(c[1] + half))


def head_inside_fraction(obs: PersonObservation, shape) -> float:
    """The fraction of :func:`head_square` inside an image of ``shape``."""
    h, w = shape[:2]
    x0, y0, x1, y1 = head_square(obs)
    inside = max(0.0, min(w, x1) - max(0.0, x0)) * max(0.0, min(h, y1) - max(0.0, y0))
    return inside / max((x1 - x0) * (y1 - y0), 1e-9)


def head_face_score(rgb: np.ndarray, obs: PersonObservation) -> float:
    """Best BlazeFace (short range) score in :func:`head_square` clipped to the image (0 if none)."""
    h, w = rgb.shape[:2]
    sx0, sy0, sx1, sy1 = head_square(obs)
    x0, y0 = int(max(0, sx0)), int(max(0, sy0))
    x1, y1 = int(min(w, sx1)), int(min(h, sy1))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return 0.0
    with _lock:
        res = _face_detector().process(np.ascontiguousarray(rgb[y0:y1, x0:x1]))
    return max((float(d.score[0]) for d in res.detections or []), default=0.0)


def correct_back_view(rgb: np.ndarray, obs: PersonObservation) -> PersonObservation:
    """Undo MediaPipe's left/right swap on back views.

    MediaPipe sometimes reads a person seen from behind as facing the camera: its labels are then
    mirrored (its "left shoulder" is the right one) and its depths reversed. The tell is a
    contradiction between its metric landmarks, which put the nose in front of the ears (closer to
    the camera by more than NOSE_IN_FRONT_M), and the image, where no face is found around the
    head. Measured on rendered views (``garverse.train.landmark_calibration.make_view``, 20 each;
    docs/body.md): front views all had a face (scores 0.61-0.90) and the nose 6-12 cm in front;
    side views mostly had no face but the nose within -2.4..+14 cm of the ears' depth; the back
    views MediaPipe swapped had no face and the nose 3.4-11 cm in front. Side views (MediaPipe's
    shoulder line deeper than wide) are left alone, as is a head that is not seen (nose or both
    ears below visibility 0.5) or is cut by the frame (less than HEAD_INSIDE_MIN of its square
    inside the image: no face can be found there, whichever way the person faces).

    A person found by tracking (``obs.tracked``) is left alone too: they were tracked because no
    face anchored MediaPipe's detector (a face hidden by a hand or a phone, a head cut off), so a
    missing face is no evidence of a back view there.
    """
    v = obs.visibility
    if obs.tracked:
        return obs
    if v[MP["nose"]] < VISIBILITY_SEEN or max(v[MP["left_ear"]], v[MP["right_ear"]]) < VISIBILITY_SEEN:
        return obs
    if head_inside_fraction(obs, rgb.shape) < HEAD_INSIDE_MIN:
        return obs
    d = obs.directions_camera
    nose_in_front = d[MP["nose"], 2] < 0.5 * (d[MP["left_ear"], 2] + d[MP["right_ear"], 2]) - NOSE_IN_FRONT_M
    shoulders = d[MP["left_shoulder"]] - d[MP["right_shoulder"]]
    # seen from the front or the back, the shoulder line runs across the image; seen from the side
    # it runs in depth and a missing (profile) face says nothing
    across = abs(shoulders[0]) >= abs(shoulders[2])
    if nose_in_front and across and head_face_score(rgb, obs) < FACE_SCORE:
        return mirrored(obs)
    return obs


def run_pose_transformed(rgb: np.ndarray, pad_fraction: float = 0.0, flip: bool = False) -> PersonObservation | None:
    """MediaPipe pose on the whole frame padded by ``pad_fraction`` of its height on every side
    (edge pixels repeated) and/or mirrored left-right, mapped back to ``rgb``'s pixels and to the
    person's own left and right (a mirrored person's "left" is their right: labels exchanged by
    MIRROR, metric x negated). For frames where MediaPipe's detector finds nobody as they are: a
    person filling the frame edge to edge, or an unusual pose it finds only mirrored."""
    h, w = rgb.shape[:2]
    p = int(round(pad_fraction * h))
    img = rgb[:, ::-1] if flip else rgb
    if p > 0:
        img = np.pad(img, ((p, p), (p, p), (0, 0)), mode="edge")
    obs = run_pose(np.ascontiguousarray(img))
    if obs is None:
        return None
    uv = obs.landmarks_uv - p
    mask = obs.mask[p:p + h, p:p + w]
    d = obs.directions_camera
    vis = obs.visibility * ((uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h))
    if flip:
        m = list(MIRROR)
        uv = np.stack([w - uv[:, 0], uv[:, 1]], 1)[m]
        vis, d = vis[m], d[m] * np.array([-1.0, 1.0, 1.0])
        mask = mask[:, ::-1]
    return PersonObservation(uv, vis, d, np.ascontiguousarray(mask, dtype=np.float32), (0, 0, w, h))
