"""Stage: one photo -> fitted anny body, camera, person and garment masks, overlay (issue 4).

``run_body_stage`` is importable and testable without the CLI; ``garverse body`` wraps it.
Output directory (written atomically: complete or absent):

  body.ply          fitted body mesh, world frame (metres, Z-up)
  params.json       BodyParams.to_dict()
  camera.json       PerspectiveCamera.to_dict() in *original* image pixels
  person_mask.png   chosen person's mask, original size (0/255)
  masks.png         garment labels, original size (0 bg, 1 upper, 2 lower, 3 full)
  masks/*.png       upper/lower/full x visible/amodal, original size (0/255)
  overlay.png       photo + landmarks + projected body outline + garment masks (processed size)
  report.json       people found, choice, unseen keypoints, fit energies, timings per step
  manifest.json     schema, version, config (``BodyStageConfig.from_dict(manifest["config"])``)

File names: ``garverse.io.layout.BODY_OUTPUT_FILES``; typed record, writer and reader:
``garverse.io.body_output`` (docs/data_contract.md).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from garverse.body.fit import FitConfig, FitResult, fit_body
from garverse.io.image import DEFAULT_MAX_SIDE_PX, LoadedImage, load_image, read_mask
from garverse.body.landmark_offsets import load_landmark_offsets
from garverse.vision.masks import GarmentMasks, garment_masks, masks_from_labels
from garverse.core.visibility import LANDMARK_SEEN, MASK_THRESHOLD

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BodyStageConfig:
    """Settings of ``garverse body``."""

    person: int = 0
    """Which person to fit, 0 = the largest (people are listed largest first in report.json)."""
    max_side_px: int = DEFAULT_MAX_SIDE_PX
    """Photos with a longer side are downscaled for processing; outputs map back to the original."""
    fit: FitConfig = field(default_factory=FitConfig)
    garment_masks: Literal["parser", "grabcut"] = "parser"
    """Where the garment masks and categories come from: the learned garment parser
    (``vision.parsed_masks``, trained on real labelled photos) or GrabCut seeded from body regions
    (``vision.masks``, categories by ``vision.categories``' rules), kept for comparison."""
    parser_model: str | None = None
    """A ``garverse train parser`` checkpoint; None: the shipped parser, and for a person whose head
    the frame cut off (:func:`head_cut_off`) the shipped parser trained for such photos."""
    landmark_offsets: Literal["none", "calibrated"] = "none"
    """"none": take MediaPipe's landmarks for anny's COCO keypoints; "calibrated": fit them where
    they sit on anny on synthetic renders (the shipped offsets of
    ``garverse.body.landmark_offsets`, trainer `garverse.train.landmark_calibration``). Not the default: on held-out renders it raises 2D
    PCK@0.1 0.837 -> 0.855 but leaves PA-MPJPE as it was (58.3 -> 57.7 mm), and on COCO 785 it
    drops PCK@0.1 0.882 -> 0.647 (COCO's knees and hips are where MediaPipe puts them, not where
    anny's regressor does)."""

    @classmethod
    def from_dict(cls, d: dict) -> "BodyStageConfig":
        """Inverse of ``dataclasses.asdict`` after a JSON round trip (a body manifest's ``config``)."""
        from garverse.io.config_dict import dataclass_from_dict

        return dataclass_from_dict(cls, d)


@dataclass
class BodyStageResult:
    image: LoadedImage
    fit: FitResult
    person_mask: np.ndarray            # (h, w) bool, processed image
    masks: GarmentMasks                # processed image
    keypoints_uv_observed: np.ndarray  # (23, 2) processed pixels
    visibility: np.ndarray             # (23,)
    num_people: int
    people_boxes: list
    timings_s: dict
    left_right_corrected: bool = False  # MediaPipe's back-view left/right swap undone
    tracked: bool = False  # found by tracking the pose network from a region (vision.roi_pose)
    parser_model: str | None = None  # the parser checkpoint that gave the masks (None: not the parser)


def _largest_component_near(mask: np.ndarray, box) -> np.ndarray:
    """Keep the connected components of ``mask`` that overlap the (grown) landmark box."""
    from scipy.ndimage import label

    lab, n = label(mask)
    if n <= 1:
        return mask
    x0, y0, x1, y1 = box
    gx, gy = 0.1 * (x1 - x0), 0.1 * (y1 - y0)
    r0, r1 = int(max(0, y0 - gy)), int(min(mask.shape[0], y1 + gy + 1))
    c0, c1 = int(max(0, x0 - gx)), int(min(mask.shape[1], x1 + gx + 1))
    ids, counts = np.unique(lab[r0:r1, c0:c1], return_counts=True)
    keep = [i for i, c in zip(ids, counts) if i > 0 and c > 0.05 * counts[ids > 0].max()]
    return np.isin(lab, keep)


def body_part_masks(fit: FitResult, faces: np.ndarray, skin_weights: np.ndarray, bone_labels,
                    size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projected (whole body, torso, legs) coverage masks of the fitted body, processed pixels."""
    import cv2

    w, h = size
    uv, z = fit.camera.project(fit.vertices_world)
    dom = np.asarray(skin_weights).argmax(1)[faces[:, 0]]
    torso_bones = {i for i, b in enumerate(bone_labels)
                   if b.startswith(("spine", "root", "pelvis", "clavicle", "shoulder01"))}
    leg_bones = {i for i, b in enumerate(bone_labels) if b.startswith(("upperleg", "lowerleg"))}
    tri = np.round((uv[faces] - 0.5) * 16).astype(np.int32)
    ok = (z[faces] > 0).all(1) & np.isfinite(uv[faces]).all((1, 2))
    out = [np.zeros((h, w), np.uint8) for _ in range(3)]
    for f in np.nonzero(ok)[0]:
        cv2.fillConvexPoly(out[0], tri[f], 1, shift=4)
        if dom[f] in torso_bones:
            cv2.fillConvexPoly(out[1], tri[f], 1, shift=4)
        elif dom[f] in leg_bones:
            cv2.fillConvexPoly(out[2], tri[f], 1, shift=4)
    return tuple(m.astype(bool) for m in out)


def process_photo(path: str | os.PathLike, config: BodyStageConfig = BodyStageConfig(),
                  person_mask_path: str | None = None,
                  garment_mask_path: str | None = None) -> BodyStageResult:
    """Everything but writing. Raises ImageReadError / NoPersonError / ValueError on bad input."""
    from garverse.body.anny_body import get_body
    from garverse.vision.detect import find_people

    timings = {}
    t = time.perf_counter()
    image = load_image(path, max_side_px=config.max_side_px)
    timings["read_image"] = time.perf_counter() - t

    t = time.perf_counter()
    people, _ = find_people(image.rgb)
    timings["detect_and_pose"] = time.perf_counter() - t
    if not 0 <= config.person < len(people):
        raise ValueError(f"--person {config.person} asked, but {len(people)} person(s) found "
                         f"(0..{len(people) - 1}, largest first)")
    obs = people[config.person]
    uv, vis, xyz = obs.to_body_keypoints()

    t = time.perf_counter()
    if person_mask_path is not None:
        user = read_mask(person_mask_path, image.original_size) > 0
        person_mask = resize_mask(user, image.size)
    elif image.alpha is not None:
        person_mask = image.alpha & _largest_component_near(obs.mask >= MASK_THRESHOLD, obs.landmark_box) \
            if (obs.mask >= MASK_THRESHOLD).any() else image.alpha
    else:
        person_mask = _largest_component_near(obs.mask >= MASK_THRESHOLD, obs.landmark_box)
    timings["person_mask"] = time.perf_counter() - t

    t = time.perf_counter()
    body = get_body()
    offsets = load_landmark_offsets() if config.landmark_offsets == "calibrated" else None
    fit = fit_body(body, uv, vis, xyz, person_mask.astype(np.float32), image.size, config.fit, offsets)
    timings["body_fit"] = time.perf_counter() - t
    timings.update({f"body_fit.{k}": v for k, v in fit.timings_s.items()})

    t = time.perf_counter()
    _, torso_m, legs_m = body_part_masks(fit, body.faces, body.skin_weights.numpy(), body.bone_labels, image.size)
    parser_used = None
    if garment_mask_path is not None:
        labels = read_mask(garment_mask_path, image.original_size)
        masks = masks_from_labels(resize_mask(labels, image.size))
    elif config.garment_masks == "parser":
        # the landmarks' and the mask's box, with room for a head the frame cut off
        box = person_box(person_mask, obs.landmark_box, obs.landmarks_uv, obs.visibility)
        parser_used = choose_parser(config.parser_model,
                                    head_cut_off(person_mask, obs.landmarks_uv, obs.visibility))
        masks = parser_masks(image.rgb, person_mask, box, uv, vis, torso_m, legs_m, parser_used)
    else:
        masks = garment_masks(image.rgb, person_mask, uv, vis, torso_m, legs_m)
    timings["garment_masks"] = time.perf_counter() - t
    return BodyStageResult(image, fit, person_mask, masks, uv, vis, len(people),
                           [list(map(float, p.landmark_box)) for p in people], timings,
                           obs.left_right_corrected, obs.tracked, parser_used)


#: The top of the head lies about this many torso lengths (shoulder midpoint to hip midpoint)
#: above the shoulder midpoint (anny's adults, upright: 0.55-0.65).
HEAD_TOP_ABOVE_SHOULDERS = 0.6


def head_cut_off(person_mask: np.ndarray, landmarks_uv: np.ndarray, visibility: np.ndarray) -> bool:
    """Whether the frame cut this person's head off: their mask reaches the image's top row, the
    shoulders and hips are seen, and either the head is not (nose below visibility 0.5) or the top
    of the head (HEAD_TOP_ABOVE_SHOULDERS torso lengths above the shoulders) lies above the frame.
    (The second: the pose network squeezes a cut head into the frame at visibility ~1; 15 of 45 CCP
    val photos cut a quarter of the way from the shoulders to the mouth had the nose "seen".)"""
    from garverse.vision.person import MP, VISIBILITY_SEEN

    ys = np.nonzero(person_mask.any(axis=1))[0]
    if not len(ys) or ys.min() > 1:
        return False
    body = [MP[n] for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
    if not (visibility[body] >= VISIBILITY_SEEN).all():
        return False
    return bool(visibility[MP["nose"]] < VISIBILITY_SEEN or _head_top_v(landmarks_uv) < 0)


def _head_top_v(landmarks_uv: np.ndarray) -> float:
    """Image row of the top of the head: HEAD_TOP_ABOVE_SHOULDERS torso lengths (shoulder midpoint
    to hip midpoint) above the shoulder midpoint of the BlazePose landmarks."""
    from garverse.vision.person import MP

    shoulders = landmarks_uv[[MP["left_shoulder"], MP["right_shoulder"]]].mean(0)
    hips = landmarks_uv[[MP["left_hip"], MP["right_hip"]]].mean(0)
    return float(shoulders[1]) - HEAD_TOP_ABOVE_SHOULDERS * float(np.linalg.norm(shoulders - hips))


def choose_parser(parser_model: str | None, cut_head: bool) -> str:
    """The parser checkpoint for a person: ``parser_model`` when given; else the shipped parser, or
    for a head the frame cut off (``cut_head``) the shipped parser trained for such photos, where it
    is installed. (The whole-person parser's garment union IoU falls from 0.80 to 0.55 on CCP val
    photos cut at the shoulders; the cut-head one gives 0.74 there and loses 0.02 of layout
    accuracy on whole photos: docs/parser.md.)"""
    from garverse.vision.parser import shipped_parser_path

    if parser_model is not None:
        return str(parser_model)
    if cut_head and shipped_parser_path(cut_head=True).is_file():
        return str(shipped_parser_path(cut_head=True))
    return str(shipped_parser_path())


def _parser_label(path: str | None) -> str | None:
    """report.json's name of a parser checkpoint: "shipped", "shipped_cut_head" or its path."""
    from garverse.vision.parser import shipped_parser_path

    if path is None:
        return None
    for label, cut in (("shipped", False), ("shipped_cut_head", True)):
        if Path(path).resolve() == Path(str(shipped_parser_path(cut_head=cut))).resolve():
            return label
    return str(path)


def person_box(person_mask: np.ndarray, landmark_box, landmarks_uv: np.ndarray | None = None,
               visibility: np.ndarray | None = None) -> tuple[float, float, float, float]:
    """The box of a person: their landmarks' box and their mask's box together.

    With the BlazePose landmarks (33) given: when the head is not seen (nose below visibility 0.5)
    and the person's mask reaches the image's top row, the frame cut the head off, and the box is
    grown upwards to where the top of the head would be (HEAD_TOP_ABOVE_SHOULDERS): the garment
    parser then frames the body as it was trained to, on whole people, with grey padding where the
    head is."""
    x0, y0, x1, y1 = map(float, landmark_box)
    ys, xs = np.nonzero(person_mask)
    if len(ys):
        x0, y0 = min(x0, xs.min()), min(y0, ys.min())
        x1, y1 = max(x1, xs.max() + 1.0), max(y1, ys.max() + 1.0)
    if landmarks_uv is not None and visibility is not None and head_cut_off(person_mask, landmarks_uv, visibility):
        y0 = min(y0, _head_top_v(landmarks_uv))
    return x0, y0, x1, y1


def parser_masks(rgb: np.ndarray, person_mask: np.ndarray, box, keypoints_uv: np.ndarray,
                 visibility: np.ndarray, torso_mask_body: np.ndarray, legs_mask_body: np.ndarray,
                 parser_model: str | None = None) -> GarmentMasks:
    """The garment parser's masks of one person (``vision.parsed_masks``); ``box`` is the person's
    box (:func:`person_box`) the parser is framed on."""
    from garverse.body.keypoints import K
    from garverse.core.visibility import LANDMARK_USABLE
    from garverse.vision.masks import lower_body_region
    from garverse.vision.parsed_masks import masks_from_parsed, parse_person
    from garverse.vision.parser import load_parser

    lower_body, waist_row = lower_body_region(keypoints_uv, visibility, torso_mask_body, legs_mask_body)
    parsed = parse_person(load_parser(parser_model), rgb, person_mask, box, torso_mask_body, lower_body, waist_row)
    hips_seen = min(visibility[K["left_hip"]], visibility[K["right_hip"]]) >= LANDMARK_USABLE
    return masks_from_parsed(parsed, () if hips_seen else ("lower",))


def resize_mask(m: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``m`` (H, W) resized to ``size`` (W, H) by nearest neighbour (bool stays bool)."""
    from PIL import Image

    if (m.shape[1], m.shape[0]) == tuple(size):
        return m.copy()
    out = np.asarray(Image.fromarray(m.astype(np.uint8)).resize(size, Image.NEAREST))
    return out.astype(bool) if m.dtype == bool else out


def render_overlay(res: BodyStageResult, body_outline: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8: photo, garment masks tinted, body outline, observed (green) and fitted (red)
    keypoints."""
    import cv2

    # the photo is desaturated and dimmed so that the tints read on any garment colour (an orange
    # tint on the astronaut's orange suit was invisible); visible masks are filled, amodal ones
    # outlined, both in colours no photo region keeps after desaturation
    rgb = res.image.rgb.astype(np.float64)
    img = 0.35 * rgb + 0.65 * rgb.mean(axis=2, keepdims=True)
    img *= 0.8
    tints = {"upper": (255, 40, 160), "lower": (40, 200, 255), "full": (170, 255, 40)}
    for name, colour in tints.items():
        m = getattr(res.masks, f"{name}_visible")
        img[m] = 0.4 * img[m] + 0.6 * np.asarray(colour)
    img = np.ascontiguousarray(img.astype(np.uint8))
    for name, colour in tints.items():
        m = getattr(res.masks, f"{name}_amodal").astype(np.uint8)
        cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cs, -1, colour, 1, lineType=cv2.LINE_AA)
    if res.masks.source == "parser":
        legend = [f"{g.category} ({g.confidence:.2f})" for g in res.masks.garments] + \
            [f"{n}: unseen" for n in res.masks.unseen] + ["masks: parser"]
    else:
        parts = ("full",) if res.masks.layout == "full" else ("upper", "lower")
        legend = [f"{n}: {'unseen' if n in res.masks.unseen else ('found' if getattr(res.masks, n + '_visible').any() else 'none')}"
                  for n in parts] + [f"layout {res.masks.layout}"]
    if res.left_right_corrected:
        legend.append("back view: left/right relabelled")
    if res.tracked:
        legend.append("person: tracked (no face found)")
    for i, line in enumerate(legend):
        cv2.putText(img, line, (6, 16 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    img = np.ascontiguousarray(img.astype(np.uint8))
    cs, _ = cv2.findContours(body_outline.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, cs, -1, (255, 255, 0), 2, lineType=cv2.LINE_AA)
    r = max(2, round(max(img.shape[:2]) / 200))
    for p, v in zip(res.keypoints_uv_observed, res.visibility):
        if v >= LANDMARK_SEEN:
            cv2.circle(img, tuple(np.round(p - 0.5).astype(int)), r + 1, (0, 255, 0), 1, cv2.LINE_AA)
    for p in res.fit.keypoints_uv[:17]:
        if np.isfinite(p).all():
            cv2.circle(img, tuple(np.round(p - 0.5).astype(int)), r, (255, 0, 0), -1, cv2.LINE_AA)
    return img


def camera_in_original_pixels(cam, scale: float, original_size: tuple[int, int]):
    """The fitting camera re-expressed for the original image (u_orig = u_proc / scale)."""
    from garverse.core.camera import PerspectiveCamera

    return PerspectiveCamera(cam.fx / scale, cam.fy / scale, cam.cx / scale, cam.cy / scale,
                             int(original_size[0]), int(original_size[1]), cam.world_to_camera)


def body_stage_manifest(config: BodyStageConfig, photo: str | os.PathLike) -> dict:
    """The ``manifest.json`` of a body output: schema, version, resolved config, input photo."""
    from garverse.io.config_dict import dataclass_to_dict
    from garverse.io.manifest import new_manifest

    return new_manifest("body", dataclass_to_dict(config), inputs={"image": str(Path(photo).resolve())})


def run_body_stage(path: str | os.PathLike, out_dir: str | os.PathLike,
                   config: BodyStageConfig = BodyStageConfig(), person_mask_path: str | None = None,
                   garment_mask_path: str | None = None) -> dict:
    """Process ``path`` and write ``out_dir`` atomically; returns the report dict."""
    from garverse.body.anny_body import get_body
    from garverse.core.mesh import TriMesh
    from garverse.io.atomic import atomic_dir
    from garverse.io.body_output import (BodyOutput, FoundGarment, GarmentMaskImages, write_body_output,
                                         write_body_report)
    from garverse.vision.parsed_masks import labels_colour_image
    from garverse.vision.parser import PARSER_CLASSES
    from garverse.io.layout import BODY_OUTPUT_FILES
    from garverse.io.manifest import write_manifest

    t0 = time.perf_counter()
    res = process_photo(path, config, person_mask_path, garment_mask_path)
    body = get_body()
    t = time.perf_counter()
    outline, _, _ = body_part_masks(res.fit, body.faces, body.skin_weights.numpy(), body.bone_labels, res.image.size)
    overlay = render_overlay(res, outline)
    res.timings_s["overlay"] = time.perf_counter() - t
    img = res.image
    report = {
        "image": str(img.path), "original_size": list(img.original_size),
        "processed_size": list(img.size), "scale": img.scale,
        "num_people": res.num_people, "people_landmark_boxes_processed_px": res.people_boxes,
        "person": config.person,
        "left_right_corrected": res.left_right_corrected,
        "person_found_by": "tracked" if res.tracked else "mediapipe",
        "unseen_keypoints": res.fit.unseen_keypoints,
        "garment_layout": res.masks.layout, "garment_mask_source": res.masks.source,
        "unseen_garments": list(res.masks.unseen),
        "garments": [{"category": g.category, "confidence": round(g.confidence, 4), "evidence": g.evidence,
                      "files": {k: BODY_OUTPUT_FILES.garment_mask(g.category, k) for k in ("visible", "amodal")}}
                     for g in res.masks.garments],
        **({} if res.masks.parser_labels is None else {"parser": {
            "classes": list(PARSER_CLASSES), "model": _parser_label(res.parser_model)}}),
        "fit_energies": res.fit.losses,
        "keypoints_uv_fitted_original_px": img.processed_to_original_uv(res.fit.keypoints_uv).tolist(),
    }
    t = time.perf_counter()
    output = BodyOutput(
        body=TriMesh(res.fit.vertices_world, body.faces), params=res.fit.params,
        camera=camera_in_original_pixels(res.fit.camera, img.scale, img.original_size),
        person_mask=img.mask_to_original(res.person_mask).astype(bool),
        garment_labels=img.mask_to_original(res.masks.label_image()),
        garment_masks=GarmentMaskImages(**{k: img.mask_to_original(m).astype(bool)
                                           for k, m in res.masks.as_dict().items()}),
        overlay=overlay, report=report,
        garments=tuple(FoundGarment(g.category, g.confidence, img.mask_to_original(g.visible).astype(bool),
                                    img.mask_to_original(g.amodal).astype(bool)) for g in res.masks.garments),
        parser_labels=None if res.masks.parser_labels is None else img.mask_to_original(res.masks.parser_labels),
        parser_colour=None if res.masks.parser_labels is None else labels_colour_image(res.masks.parser_labels))
    with atomic_dir(out_dir) as tmp:
        write_body_output(tmp, output)
        res.timings_s["write"] = time.perf_counter() - t
        res.timings_s["total"] = time.perf_counter() - t0
        report["timings_s"] = res.timings_s
        write_body_report(tmp, report)
        write_manifest(tmp / BODY_OUTPUT_FILES.manifest, body_stage_manifest(config, path))
    return report
