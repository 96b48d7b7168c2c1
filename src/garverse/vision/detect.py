"""Find the people in a photo, so that MediaPipe pose (single-person) can run on each one.

MediaPipe's pose detector returns at most one person and, on a wide frame with two people, often
none, so we propose person boxes first with detectors that ship inside installed wheels (nothing is
downloaded):

* OpenCV's HOG + linear SVM pedestrian detector (Dalal & Triggs, CVPR 2005; the coefficients are
  compiled into OpenCV) for standing, mostly full-body people;
* MediaPipe's BlazeFace face detector (short- and full-range models ship in the wheel), whose box
  is grown to a body box with rough anthropometric ratios (a standing adult is ~7.5 head heights
  tall and ~3 head widths wide at the shoulders); this also catches partial views.

Each proposal (plus the whole frame) is cropped and given to MediaPipe pose; results describing the
same person are merged; on wide (or tall) frames, square windows the detectors did not explain are
tried as well. MediaPipe's own person detector is anchored on the face, so a person whose face is
hidden or whose head is cut off by the frame is not found that way: for a proposal MediaPipe finds
nobody in, and after the MediaPipe attempts for the whole frame (then, if that finds nobody, the
frame extended above its top edge, where a cut-off head would be), the pose landmark network is
tracked from that region instead (``vision.roi_pose``); a reading of someone already found changes
nothing. A reading that lies mostly inside a larger person (MediaPipe run on a
crop of someone's handbag or arm) is part of that person and dropped. People are listed largest
first (mask area).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from garverse.core.visibility import LANDMARK_SEEN, MASK_THRESHOLD
from garverse.geometry.iou import box_iou
from garverse.vision.person import PersonObservation, correct_back_view, run_pose, run_pose_transformed

logger = logging.getLogger(__name__)

#: Longest side of the copy the box detectors run on (speed; people stay >= 128 px tall for HOG).
DETECT_MAX_SIDE_PX = 800
#: Two observations whose landmark boxes overlap more than this are the same person.
SAME_PERSON_IOU = 0.4
#: (pad fraction of the height, mirrored) of the whole-frame retries when nobody was found.
FALLBACK_TRANSFORMS: tuple[tuple[float, bool], ...] = ((0.0, True), (0.25, False), (0.25, True),
                                                        (0.5, False), (0.5, True))
#: Two fallback readings within this fraction of the landmark box confirm each other.
FALLBACK_AGREEMENT = 0.03


class NoPersonError(ValueError):
    """No person was found in the photo."""


#: HOG people-detector SVM scores below this are dropped (not a landmark visibility).
HOG_MIN_SCORE = 0.3
#: A smaller reading is part of a larger person when this fraction of its mask lies in the larger
#: one's mask, or its landmark box lies (by area) this much inside the larger one's landmark box.
#: Measured on CCP (single-person street photos, 390 scanned): the readings MediaPipe made of a
#: crop of the main person's handbag or arm had 0.43-0.94 of their mask, or their whole box,
#: inside that person; the passers-by found beside them had 0.0 of either.
PART_OF_MASK = 0.3
PART_OF_BOX = 0.9
#: Head-room above the frame for a person cut at the shoulders: the first region of the pose
#: tracking from the whole frame is also tried grown upwards by this fraction of the frame height.
CUT_HEAD_ROOM = 0.25


@dataclass(frozen=True)
class Proposal:
    """A candidate person box (x0, y0, x1, y1) in processed-image pixels and who proposed it."""

    box: tuple[float, float, float, float]
    source: str
    score: float


def hog_proposals(rgb: np.ndarray) -> list[Proposal]:
    import cv2

    h, w = rgb.shape[:2]
    s = min(1.0, DETECT_MAX_SIDE_PX / max(h, w))
    small = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA) if s < 1 else rgb
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    boxes, weights = hog.detectMultiScale(gray, winStride=(8, 8), padding=(16, 16), scale=1.08)
    out = []
    for (x, y, bw, bh), wt in zip(boxes, np.ravel(weights) if len(boxes) else []):
        if float(wt) < HOG_MIN_SCORE:
            continue
        out.append(Proposal((x / s, y / s, (x + bw) / s, (y + bh) / s), "hog", float(wt)))
    return out


def face_proposals(rgb: np.ndarray) -> list[Proposal]:
    import mediapipe as mp

    h, w = rgb.shape[:2]
    out = []
    for selection in (1, 0):  # full range (people up to ~5 m), then short range (close-ups)
        with mp.solutions.face_detection.FaceDetection(model_selection=selection,
                                                       min_detection_confidence=0.5) as fd:
            res = fd.process(np.ascontiguousarray(rgb))
        for det in res.detections or []:
            bb = det.location_data.relative_bounding_box
            fx, fy, fw, fh = bb.xmin * w, bb.ymin * h, bb.width * w, bb.height * h
            # head height ~1.3 face-box heights; body ~7.5 heads tall, ~3 face widths wide
            cx = fx + fw / 2
            box = (cx - 2.2 * fw, fy - 0.6 * fh, cx + 2.2 * fw, fy + 9.0 * fh)
            out.append(Proposal(box, f"face{selection}", float(det.score[0])))
        if out:
            break
    return out


def grow_box(box, rgb_shape, frac: float) -> tuple[int, int, int, int]:
    """A crop around ``box`` (x0, y0, x1, y1) grown by ``frac`` and widened to >= 0.6 of its height,
    clipped to the image: integer pixel bounds."""
    h, w = rgb_shape[:2]
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    # square-ish crops suit MediaPipe's detector (it letterboxes to 224x224)
    side_w = max(bw, 0.6 * bh) * (1 + frac)
    side_h = bh * (1 + frac)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return (max(0, int(cx - side_w / 2)), max(0, int(cy - side_h / 2)),
            min(w, int(np.ceil(cx + side_w / 2))), min(h, int(np.ceil(cy + side_h / 2))))


def _fallback_pose(rgb: np.ndarray) -> PersonObservation | None:
    """Last resort when nobody was found: MediaPipe's detector misses some people who fill the
    frame edge to edge (it wants a margin) or whose pose it finds only mirrored. The whole frame
    is retried under each of FALLBACK_TRANSFORMS; the first reading that another transform
    confirms (median landmark distance below FALLBACK_AGREEMENT of its landmark box's longer
    side) is taken. Unconfirmed readings were wrong bodies: on 80 rendered views, of the 5 people
    missed, 4 were read, 2 of them confirmed (PA-MPJPE 70 / 74 mm), the 2 others (207 / 255 mm)
    not (docs/body.md)."""
    readings = [o for o in (run_pose_transformed(rgb, pad, flip) for pad, flip in FALLBACK_TRANSFORMS)
                if o is not None]
    for o in readings:
        x0, y0, x1, y1 = o.landmark_box
        size = max(x1 - x0, y1 - y0, 1.0)
        if any(np.median(np.linalg.norm(o.landmarks_uv - q.landmarks_uv, axis=1)) < FALLBACK_AGREEMENT * size
               for q in readings if q is not o):
            return o
    return None


def _tracked(rgb: np.ndarray, box) -> PersonObservation | None:
    """The pose landmark network tracked from the region around ``box`` (vision.roi_pose), or None."""
    from garverse.vision.roi_pose import roi_from_box, track_pose

    r = track_pose(rgb, roi_from_box(box))
    return None if r is None else r[0]


def part_of(small: PersonObservation, large: PersonObservation) -> bool:
    """Whether the reading ``small`` is a piece of the person ``large`` (see PART_OF_MASK)."""
    a, b = small.mask >= MASK_THRESHOLD, large.mask >= MASK_THRESHOLD
    if a.sum() > 0 and (a & b).sum() / a.sum() >= PART_OF_MASK:
        return True
    x0, y0, x1, y1 = small.landmark_box
    X0, Y0, X1, Y1 = large.landmark_box
    inter = max(0.0, min(x1, X1) - max(x0, X0)) * max(0.0, min(y1, Y1) - max(y0, Y0))
    return inter >= PART_OF_BOX * max((x1 - x0) * (y1 - y0), 1e-9)


def find_people(rgb: np.ndarray) -> tuple[list[PersonObservation], list[Proposal]]:
    """All people found, largest first, and the box proposals that were tried.

    Raises :class:`NoPersonError` when nobody is found.
    """
    proposals = hog_proposals(rgb) + face_proposals(rgb)
    found: list[PersonObservation] = []

    def add(obs: PersonObservation | None, replace: bool = True) -> None:
        if obs is None or (obs.visibility >= LANDMARK_SEEN).sum() < 6:
            return
        for i, other in enumerate(found):
            if box_iou(obs.landmark_box, other.landmark_box) > SAME_PERSON_IOU:
                if replace and obs.visibility.sum() > other.visibility.sum():  # keep the better-seen copy
                    found[i] = obs
                return
        found.append(obs)

    add(run_pose(rgb))
    for prop in sorted(proposals, key=lambda p: -p.score):
        # a proposal whose centre already lies in a found person's box is that person
        cx, cy = (prop.box[0] + prop.box[2]) / 2, (prop.box[1] + prop.box[3]) / 2
        if any(b[0] <= cx <= b[2] and b[1] <= cy <= b[3] for b in (o.landmark_box for o in found)):
            continue
        obs = run_pose(rgb, grow_box(prop.box, rgb.shape, 0.25))
        add(obs if obs is not None else _tracked(rgb, prop.box), replace=obs is not None)
    # Last resort for wide frames the detectors missed (small faces, non-pedestrian poses): square
    # windows of the image height at half-height strides, skipping those centred on someone found.
    h, w = rgb.shape[:2]
    if w > 1.3 * h or h > 1.3 * w:
        side = min(h, w)
        steps = range(0, max(h, w) - side + 1, max(1, side // 2))
        for off in list(steps) + [max(h, w) - side]:
            box = (off, 0, off + side, h) if w > h else (0, off, w, off + side)
            cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
            if any(b[0] <= cx <= b[2] and b[1] <= cy <= b[3] for b in (o.landmark_box for o in found)):
                continue
            add(run_pose(rgb, box))
    # A hidden face or a head cut off by the frame: track from the whole frame, also when only a
    # piece of the person (a leg, a bag) was read from a proposal; a reading of someone already
    # found is a copy and changes nothing.
    for box in ((0, 0, w, h), (0, -CUT_HEAD_ROOM * h, w, h)):
        obs = _tracked(rgb, box)
        add(obs, replace=False)
        if obs is not None:
            break
    if not found:
        add(_fallback_pose(rgb))
    if not found:
        raise NoPersonError("no person found in the photo")
    found = [correct_back_view(rgb, o) for o in found]
    found.sort(key=lambda o: -o.area_px)
    found = [o for k, o in enumerate(found) if not any(part_of(o, big) for big in found[:k])]
    logger.info("found %d person(s) from %d proposals", len(found), len(proposals))
    return found, proposals
