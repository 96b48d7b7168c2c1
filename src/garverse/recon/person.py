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
VISIBILITY_SEEN = 0.5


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
        return float((self.mask >= 0.5).sum())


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
