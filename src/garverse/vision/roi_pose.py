"""BlazePose's landmark network on a region we choose: people MediaPipe's detector misses.

MediaPipe's legacy pose solution (``vision.person.run_pose``) finds a person with a detector that
is anchored on the face (BlazePose, Bazarevsky et al. 2020: the detector predicts the head and the
hip centre and derives the body's region from them). A person whose face is hidden (a phone, a
hand, hair) or whose head is cut off by the frame is therefore not found, although the *landmark*
network, which runs on the region, handles partial bodies: in video it keeps tracking a person
walking out of frame. The legacy Python solution exposes no way to hand it a region, so this
module runs the same network file that ships in the mediapipe wheel
(``modules/pose_landmark/pose_landmark_full.tflite``, complexity 1, the one the solution uses)
with the LiteRT interpreter (``ai-edge-litert``), on a region of interest we choose, and tracks it
as MediaPipe does from frame to frame: the network's two auxiliary landmarks (the hip centre and
a point fixing the body's scale and direction) give the next region, until it settles.

What MediaPipe's graph does around the network, written down here because the solution's
subgraphs are compiled into the wheel (each number is that graph's):

* region: a square centred on the hip centre (auxiliary landmark 33), side 2 x 1.25 x its distance
  to the scale point (auxiliary landmark 34), rotated so that the hip -> scale-point direction is
  the crop's up (``PoseLandmarksToRoi``: alignment points 0 -> 1 at 90 degrees, scale 1.25);
* input: the region resampled to 256 x 256 RGB in [0, 1], black outside the image;
* outputs: 39 landmarks x (x, y, z, visibility, presence) in crop pixels (visibility and presence
  through a sigmoid), a pose-presence flag (a probability: the file's last op is its sigmoid; accepted at 0.5), a 256 x 256 segmentation
  (logits), a 64 x 64 x 39 heatmap that refines x, y (the sigmoid-weighted mean over a 7 x 7
  window when its peak is at least 0.5), and 39 world landmarks in metres in the crop's axes.

Conventions out of this module are ``vision.person``'s (continuous pixel coordinates, camera-axis
metres about the hip midpoint, a soft mask over the whole image): callers get a
:class:`~garverse.vision.person.PersonObservation` as from ``run_pose``.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Side of the network's square input, pixels.
INPUT_SIZE = 256
#: MediaPipe's region scale about the auxiliary landmarks' circle (PoseLandmarksToRoi).
ROI_SCALE = 1.25
#: The pose-presence flag (after its sigmoid) at which MediaPipe keeps a pose.
POSE_FLAG_MIN = 0.5
#: Heatmap refinement: window side and the peak confidence needed (RefineLandmarksFromHeatmap).
HEATMAP_KERNEL = 7
HEATMAP_MIN_CONFIDENCE = 0.5
#: Landmarks of the network's 39: the 33 BlazePose ones, then the auxiliary hip centre and scale point.
NUM_NETWORK_LANDMARKS = 39
AUX_CENTRE, AUX_SCALE = 33, 34
#: Tracking stops when the region's centre and side move less than this fraction of its side.
SETTLED = 0.01
#: Most tracking steps.
MAX_STEPS = 6
#: Head landmarks lie this many torso lengths (shoulder midpoint to hip midpoint) beyond the
#: shoulders, at least: an adult's nose is about 0.4 torso lengths above the shoulder line (anny's
#: bodies: 0.38-0.46 upright). See :func:`drop_cut_head`.
HEAD_ABOVE_SHOULDERS = 0.3
#: BlazePose head landmarks (nose, eyes, ears, mouth).
HEAD_LANDMARKS = tuple(range(11))


@dataclass(frozen=True)
class PoseRoi:
    """A square region: centre (u, v) in image pixels, side in pixels, and the rotation ``angle``
    (radians) of the crop's axes: the crop's x axis is the image direction (cos a, sin a), its
    y axis (down) is (-sin a, cos a). ``angle`` 0 is an upright crop."""

    center: tuple[float, float]
    side: float
    angle: float = 0.0

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.angle), math.sin(self.angle)
        return np.array([c, s]), np.array([-s, c])

    def image_to_crop(self) -> np.ndarray:
        """The (2, 3) affine map from image pixels to crop pixels (INPUT_SIZE square)."""
        ex, ey = self.axes()
        a = (INPUT_SIZE / self.side) * np.stack([ex, ey])
        b = INPUT_SIZE / 2.0 - a @ np.asarray(self.center, np.float64)
        return np.concatenate([a, b[:, None]], axis=1)

    def crop_to_image(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) crop pixel coordinates -> image pixel coordinates."""
        ex, ey = self.axes()
        d = (np.asarray(xy, np.float64) - INPUT_SIZE / 2.0) * (self.side / INPUT_SIZE)
        return np.asarray(self.center) + d[:, :1] * ex + d[:, 1:2] * ey

    def bounds(self, shape) -> tuple[int, int, int, int]:
        """The axis-aligned box around the region, clipped to an image of ``shape``: (x0, y0, x1, y1)."""
        corners = self.crop_to_image(np.array([[0, 0], [INPUT_SIZE, 0], [0, INPUT_SIZE], [INPUT_SIZE, INPUT_SIZE]]))
        h, w = shape[:2]
        x0, y0 = corners.min(0)
        x1, y1 = corners.max(0)
        return (int(max(0, math.floor(x0))), int(max(0, math.floor(y0))),
                int(min(w, math.ceil(x1))), int(min(h, math.ceil(y1))))


def roi_from_box(box: tuple[float, float, float, float]) -> PoseRoi:
    """An upright first region for a person box (x0, y0, x1, y1): centred on it, its longer side
    times ROI_SCALE, as MediaPipe frames a detected person."""
    x0, y0, x1, y1 = box
    return PoseRoi(((x0 + x1) / 2.0, (y0 + y1) / 2.0), ROI_SCALE * max(x1 - x0, y1 - y0, 1.0), 0.0)


def roi_from_aux(centre: np.ndarray, scale_point: np.ndarray) -> PoseRoi:
    """MediaPipe's region from the two auxiliary landmarks (image pixels): centred on the hip
    centre, side 2 x ROI_SCALE x the distance to the scale point, the crop's up along it."""
    d = np.asarray(scale_point, np.float64) - np.asarray(centre, np.float64)
    r = float(np.hypot(*d))
    if r < 1e-6:
        raise ValueError("degenerate pose region: the auxiliary landmarks coincide")
    ey = -d / r  # the crop's y axis (down) points from the scale point to the hip centre
    return PoseRoi((float(centre[0]), float(centre[1])), 2.0 * ROI_SCALE * r, math.atan2(-ey[0], ey[1]))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -60.0, 60.0)))


def landmark_model_path() -> Path:
    import mediapipe

    return Path(mediapipe.__file__).parent / "modules" / "pose_landmark" / "pose_landmark_full.tflite"


_lock = threading.Lock()


@functools.lru_cache(maxsize=1)
def _interpreter():
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as e:  # pragma: no cover - the dependency is in the project's requirements
        raise RuntimeError("the pose region network needs the LiteRT interpreter: pip install ai-edge-litert") from e
    path = landmark_model_path()
    if not path.is_file():
        raise RuntimeError(f"MediaPipe's pose landmark network is missing: {path}")
    it = Interpreter(model_path=str(path), num_threads=1)
    it.allocate_tensors()
    outs = {tuple(d["shape"][1:]): d["index"] for d in it.get_output_details()}
    index = {
        "landmarks": outs[(NUM_NETWORK_LANDMARKS * 5,)],
        "flag": outs[(1,)],
        "segmentation": outs[(INPUT_SIZE, INPUT_SIZE, 1)],
        "heatmap": outs[(64, 64, NUM_NETWORK_LANDMARKS)],
        "world": outs[(NUM_NETWORK_LANDMARKS * 3,)],
    }
    return it, it.get_input_details()[0]["index"], index


@dataclass(frozen=True)
class RoiPose:
    """The network's reading of one region, mapped to image pixels.

    Attributes:
        landmarks_uv: (39, 2) image pixels (continuous coordinates).
        visibility: (39,) in [0, 1].
        world: (39, 3) metres about the hip midpoint, x right, y down, z away from the camera.
        mask: (h, w) float32 soft person mask over the image.
        flag: the pose-presence score in [0, 1].
    """

    landmarks_uv: np.ndarray
    visibility: np.ndarray
    world: np.ndarray
    mask: np.ndarray
    flag: float


def refine_from_heatmap(xy: np.ndarray, heatmap: np.ndarray) -> np.ndarray:
    """MediaPipe's heatmap refinement: each landmark's (x, y) in crop pixels becomes the mean cell
    position over a HEATMAP_KERNEL window of its heatmap channel weighted by the cells' sigmoid
    confidence, when that window's peak confidence is at least HEATMAP_MIN_CONFIDENCE. Cells are
    indexed as MediaPipe does (cell i at normalised i / n)."""
    hh, hw, n = heatmap.shape
    out = np.array(xy, np.float64, copy=True)
    off = HEATMAP_KERNEL // 2
    for k in range(min(n, len(out))):
        col, row = int(out[k, 0] / INPUT_SIZE * hw), int(out[k, 1] / INPUT_SIZE * hh)
        if not (0 <= col < hw and 0 <= row < hh):
            continue
        r0, r1, c0, c1 = max(0, row - off), min(hh, row + off + 1), max(0, col - off), min(hw, col + off + 1)
        conf = _sigmoid(heatmap[r0:r1, c0:c1, k].astype(np.float64))
        total = conf.sum()
        if conf.max() < HEATMAP_MIN_CONFIDENCE or total <= 0:
            continue
        rows, cols = np.mgrid[r0:r1, c0:c1]
        out[k, 0] = (cols * conf).sum() / total / hw * INPUT_SIZE
        out[k, 1] = (rows * conf).sum() / total / hh * INPUT_SIZE
    return out


def pose_on_roi(rgb: np.ndarray, roi: PoseRoi) -> RoiPose:
    """Run the landmark network on ``roi`` of the uint8 RGB image ``rgb``."""
    import cv2

    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (h, w, 3) RGB image, got shape {rgb.shape}")
    h, w = rgb.shape[:2]
    m = roi.image_to_crop()
    crop = cv2.warpAffine(np.ascontiguousarray(rgb), m, (INPUT_SIZE, INPUT_SIZE), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    x = (crop.astype(np.float32) / 255.0)[None]
    it, inp, idx = _interpreter()
    with _lock:  # one interpreter, not re-entrant
        it.set_tensor(inp, x)
        it.invoke()
        raw = it.get_tensor(idx["landmarks"]).reshape(NUM_NETWORK_LANDMARKS, 5).astype(np.float64)
        flag = float(it.get_tensor(idx["flag"]).reshape(-1)[0])  # a probability already (the network ends in a sigmoid)
        seg = it.get_tensor(idx["segmentation"])[0, :, :, 0].copy()
        heat = it.get_tensor(idx["heatmap"])[0].copy()
        world = it.get_tensor(idx["world"]).reshape(NUM_NETWORK_LANDMARKS, 3).astype(np.float64)
    xy = refine_from_heatmap(raw[:, :2], heat)
    uv = roi.crop_to_image(xy)
    ex, ey = roi.axes()
    world_img = np.concatenate([world[:, :1] * ex + world[:, 1:2] * ey, world[:, 2:3]], axis=1)
    mask = cv2.warpAffine(_sigmoid(seg).astype(np.float32), m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return RoiPose(uv, _sigmoid(raw[:, 3]), world_img, mask.astype(np.float32), flag)


def drop_cut_head(uv: np.ndarray, visibility: np.ndarray, shape) -> np.ndarray:
    """Visibility with the head landmarks set to 0 when the frame cuts the head off.

    On a person cut just above the shoulders the network still places a head, squeezed into the
    image above (or beside) the shoulders, with a high visibility (on a rendered view cut 8 px
    above the shoulders: the nose 12 px *below* a shoulder, visibility 1.0). A head needs room:
    when the image border lies less than HEAD_ABOVE_SHOULDERS torso lengths beyond the shoulder
    midpoint, along the hips -> shoulders direction, the head is out of frame and the landmarks
    drawn for it are not seen."""
    shoulders = 0.5 * (uv[11] + uv[12])
    hips = 0.5 * (uv[23] + uv[24])
    up = shoulders - hips
    torso = float(np.hypot(*up))
    vis = np.array(visibility, np.float64, copy=True)
    if torso < 1e-6:
        return vis
    d = up / torso
    h, w = shape[:2]
    # distance from the shoulder midpoint to the image border along d
    steps = []
    for k, size in ((0, w), (1, h)):
        if d[k] > 1e-9:
            steps.append((size - shoulders[k]) / d[k])
        elif d[k] < -1e-9:
            steps.append(-shoulders[k] / d[k])
    room = min(steps) if steps else np.inf
    if room < HEAD_ABOVE_SHOULDERS * torso:
        vis[list(HEAD_LANDMARKS)] = 0.0
    return vis


def settled(a: PoseRoi, b: PoseRoi) -> bool:
    move = math.hypot(a.center[0] - b.center[0], a.center[1] - b.center[1])
    return move < SETTLED * a.side and abs(a.side - b.side) < SETTLED * a.side


def track_pose(rgb: np.ndarray, roi: PoseRoi, max_steps: int = MAX_STEPS):
    """Track a person from a first region as MediaPipe tracks from frame to frame: read the
    region, move it to the one the auxiliary landmarks give, until it settles (or ``max_steps``).

    Returns (:class:`~garverse.vision.person.PersonObservation`, the final flag) or None when the
    network's pose flag drops below POSE_FLAG_MIN (nobody there).
    """
    from garverse.vision.person import NUM_LANDMARKS, PersonObservation

    h, w = rgb.shape[:2]
    reading = None
    for _ in range(max(1, max_steps)):
        reading = pose_on_roi(rgb, roi)
        if reading.flag < POSE_FLAG_MIN:
            return None
        try:
            nxt = roi_from_aux(reading.landmarks_uv[AUX_CENTRE], reading.landmarks_uv[AUX_SCALE])
        except ValueError:
            return None
        if settled(roi, nxt):
            break
        roi = nxt
    uv = reading.landmarks_uv[:NUM_LANDMARKS]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    vis = drop_cut_head(uv, reading.visibility[:NUM_LANDMARKS] * inside, rgb.shape)
    obs = PersonObservation(uv.copy(), vis, reading.world[:NUM_LANDMARKS].copy(), reading.mask, roi.bounds(rgb.shape),
                            tracked=True)
    return obs, reading.flag
