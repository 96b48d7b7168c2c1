"""Garment masks (upper, lower, full-length; visible and amodal) from a person mask, body keypoints
and image colours.

Method: GrabCut (Rother, Kolmogorov & Blake, SIGGRAPH 2004; OpenCV's implementation) run once per
garment on the person's crop, with its trimap seeded from body regions instead of a user box:

* sure garment: the core of its body region (upper: the shoulder-hip quadrilateral shrunk to 60 %
  towards its centre; lower: the two thigh segments hip->knee, as thick strokes, or, where a knee
  is hidden, 0.6 torso lengths below the hip along the shoulder->hip direction); a garment whose
  core is out of view (no hips: a waist-up photo) is reported in ``GarmentMasks.unseen``;
* sure not-garment: outside the (dilated) person mask, the face (disc around nose/ears), the hands
  (discs at the wrists) and the *other* garment's core;
* probably garment: the rest of the person inside the garment's plausible rows (upper: shoulders to
  mid-thigh; lower: waist down), probably not elsewhere and where the colour is the face's: pixels
  within :data:`SKIN_LAB` (CIELAB) of the median colour of a disc at the nose are bare skin unless
  GrabCut's colour models say otherwise (bare legs below a dress, hands; on 76 rendered views the
  visible-mask IoU rose 0.846 -> 0.876, dresses 0.80 -> 0.92; 18 is the low end of a plateau
  that runs to 32).

Overlaps are resolved by the waist line. A full-length garment (dress, long coat, jumpsuit) is
declared when the upper and lower cores' colour distributions overlap (Bhattacharyya coefficient
of their CIELAB histograms at least :data:`SAME_GARMENT_OVERLAP`); its mask is then the union.
Amodal masks add the fitted body's projected torso (upper) / legs (lower) inside the garment's
vertical extent: what arms, hands or the other garment hide.

All masks are (H, W) bool in the processed image; keypoints use anny's COCO-23 order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.body.keypoints import K
from garverse.core.visibility import LANDMARK_USABLE
from garverse.io.body_output import GARMENT_LABELS, GarmentMaskImages

#: Bhattacharyya coefficient of the upper and lower cores' colour histograms from which they count
#: as one garment. On 76 rendered views it was 0.64-1.00 for dresses and long coats, 0-0.43 for two
#: garments; the median-colour distance it replaced (CIELAB < 14) read 8 of 32 full-length garments
#: as two (prints and shading move the median).
SAME_GARMENT_OVERLAP = 0.5
#: Colour histogram bins (L, a, b) over OpenCV's 8-bit CIELAB.
COLOUR_HISTOGRAM_BINS = (6, 8, 8)
#: GrabCut runs on a copy whose longer side is at most this (speed).
GRABCUT_MAX_SIDE_PX = 320
GRABCUT_ITERATIONS = 3
#: Seed of OpenCV's RNG before each GrabCut (its k-means initialisation draws from it).
GRABCUT_SEED = 0
#: How far above the hips (fraction of the hip-shoulder height) a lower garment's hidden waistband reaches.
WAISTBAND_ABOVE_HIPS = 0.15
#: CIELAB distance to the face's colour under which a pixel is probably bare skin (None: no skin cue).
SKIN_LAB: float | None = 18.0
#: Label values: the body output's garment labels, plus a working label for skin and other pixels.
LABELS = {**GARMENT_LABELS, "skin_or_other": 4}


@dataclass(frozen=True, eq=False)
class GarmentMasks(GarmentMaskImages):
    """The six visible and amodal masks, (H, W) bool each (``GarmentMaskImages``), with how they were
    found; ``layout`` is "upper+lower" or "full"."""

    layout: str
    source: str  # "auto" (GrabCut), "parser" or "user"
    unseen: tuple[str, ...] = ()
    """Garments ("upper", "lower") whose body region is not in view (e.g. "lower" on a waist-up
    photo): their masks are empty because they are unseen, not because they are absent."""
    garments: tuple = ()
    """The parser's garments (``vision.parsed_masks.ParsedGarment``: category, confidence, visible
    and amodal masks), inner first; empty for the GrabCut and user paths (their garments are the
    regions, categorised by ``vision.categories.guess_categories``)."""
    parser_labels: np.ndarray | None = None
    """(H, W) uint8 the parser's label map (indices into ``vision.parser.PARSER_CLASSES``), or None."""

    def for_category(self, category: str, region: str) -> tuple[np.ndarray, np.ndarray]:
        """(visible, amodal) masks of a garment: the parser's garment of that category when there
        is one, else the region's masks."""
        for g in self.garments:
            if g.category == category:
                return g.visible, g.amodal
        return getattr(self, f"{region}_visible"), getattr(self, f"{region}_amodal")

    def label_image(self) -> np.ndarray:
        """(H, W) uint8 visible labels (:data:`LABELS`)."""
        out = np.zeros(self.upper_visible.shape, np.uint8)
        if self.source == "parser":  # one argmax label map: the regions' visible masks are disjoint
            out[self.lower_visible] = LABELS["lower"]
            out[self.upper_visible] = LABELS["upper"]
            out[self.full_visible] = LABELS["full"]
            return out
        if self.layout == "full":
            out[self.full_visible] = LABELS["full"]
        else:
            out[self.lower_visible] = LABELS["lower"]
            out[self.upper_visible] = LABELS["upper"]
        return out


def _seen(vis, *names, thr=LANDMARK_USABLE):
    return all(vis[K[n]] >= thr for n in names)


def colour_overlap(lab_a: np.ndarray, lab_b: np.ndarray) -> float:
    """Bhattacharyya coefficient sum_i sqrt(p_i q_i) of two pixel sets' normalised colour histograms
    ((N, 3) OpenCV 8-bit CIELAB, :data:`COLOUR_HISTOGRAM_BINS` bins): 1 for the same colour
    distribution, 0 for disjoint ones."""
    rng = ((0, 256), (0, 256), (0, 256))
    p, _ = np.histogramdd(lab_a, bins=COLOUR_HISTOGRAM_BINS, range=rng)
    q, _ = np.histogramdd(lab_b, bins=COLOUR_HISTOGRAM_BINS, range=rng)
    if p.sum() == 0 or q.sum() == 0:
        return 0.0
    return float(np.sqrt(p / p.sum() * (q / q.sum())).sum())


def garment_masks(rgb: np.ndarray, person_mask: np.ndarray, keypoints_uv: np.ndarray,
                  visibility: np.ndarray, torso_mask_body: np.ndarray | None = None,
                  legs_mask_body: np.ndarray | None = None) -> GarmentMasks:
    """Automatic garment masks (see module docstring).

    Args:
        person_mask: (H, W) bool. keypoints_uv: (23, 2) pixels. visibility: (23,).
        torso_mask_body, legs_mask_body: (H, W) bool projections of the fitted body's torso / legs
            (for the amodal masks); None leaves amodal = visible.
    """
    import cv2

    h, w = person_mask.shape
    pm = person_mask.astype(bool)
    empty = np.zeros_like(pm)
    if not pm.any():
        return GarmentMasks(empty, empty, empty, empty, empty, empty, "upper+lower", "auto",
                            ("upper", "lower"))
    ys, xs = np.nonzero(pm)
    pad = 10
    x0, y0 = max(0, xs.min() - pad), max(0, ys.min() - pad)
    x1, y1 = min(w, xs.max() + pad + 1), min(h, ys.max() + pad + 1)
    s = min(1.0, GRABCUT_MAX_SIDE_PX / max(x1 - x0, y1 - y0))
    cw, ch = max(8, round((x1 - x0) * s)), max(8, round((y1 - y0) * s))
    crop = cv2.resize(np.ascontiguousarray(rgb[y0:y1, x0:x1]), (cw, ch), interpolation=cv2.INTER_AREA)
    pm_c = cv2.resize(pm[y0:y1, x0:x1].astype(np.uint8), (cw, ch), interpolation=cv2.INTER_NEAREST) > 0
    kp = (np.asarray(keypoints_uv, np.float64) - [x0, y0]) * s
    vis = np.asarray(visibility)

    def pt(name):
        return kp[K[name]]

    shoulder_w = np.linalg.norm(pt("left_shoulder") - pt("right_shoulder")) if _seen(
        vis, "left_shoulder", "right_shoulder") else 0.25 * ch
    stroke = max(2, int(0.18 * shoulder_w))
    cores = {"upper": np.zeros((ch, cw), np.uint8), "lower": np.zeros((ch, cw), np.uint8)}
    if _seen(vis, "left_shoulder", "right_shoulder", "left_hip", "right_hip"):
        quad = np.array([pt("left_shoulder"), pt("right_shoulder"), pt("right_hip"), pt("left_hip")])
        c = quad.mean(0)
        cv2.fillConvexPoly(cores["upper"], np.round(c + 0.6 * (quad - c)).astype(np.int32), 1)
    elif _seen(vis, "left_shoulder", "right_shoulder"):
        a, b = pt("left_shoulder"), pt("right_shoulder")
        down = np.array([0.0, 0.6 * np.linalg.norm(a - b)])
        quad = np.array([a, b, b + down, a + down])
        c = quad.mean(0)
        cv2.fillConvexPoly(cores["upper"], np.round(c + 0.6 * (quad - c)).astype(np.int32), 1)
    for side in ("left", "right"):
        if _seen(vis, f"{side}_hip", f"{side}_knee"):
            a, b = pt(f"{side}_hip"), pt(f"{side}_knee")
        elif _seen(vis, f"{side}_hip", f"{side}_shoulder"):
            # knee hidden (a long wide skirt or trousers hide it from the landmarker): the thigh
            # continues the shoulder->hip direction for ~0.6 torso lengths (adult thigh ~ 0.8 torso)
            a = pt(f"{side}_hip")
            b = a + 0.6 * (a - pt(f"{side}_shoulder"))
        else:
            continue
        a2 = a + 0.2 * (b - a)
        cv2.line(cores["lower"], tuple(np.round(a2).astype(int)), tuple(np.round(b).astype(int)), 1, stroke)
    for k in cores:
        cores[k] &= pm_c
    not_garment = np.zeros((ch, cw), np.uint8)
    if _seen(vis, "nose"):
        r = int(0.3 * shoulder_w)
        cv2.circle(not_garment, tuple(np.round(pt("nose")).astype(int)), max(2, r), 1, -1)
    for side in ("left", "right"):
        if _seen(vis, f"{side}_wrist"):
            cv2.circle(not_garment, tuple(np.round(pt(f"{side}_wrist")).astype(int)), max(2, stroke // 2), 1, -1)
    waist_y = np.mean([pt("left_hip")[1], pt("right_hip")[1]]) if _seen(vis, "left_hip", "right_hip") else ch
    shoulder_y = np.mean([pt("left_shoulder")[1], pt("right_shoulder")[1]]) if _seen(
        vis, "left_shoulder", "right_shoulder") else 0
    knee_y = np.mean([pt(f"{s_}_knee")[1] for s_ in ("left", "right") if _seen(vis, f"{s_}_knee")]) \
        if any(_seen(vis, f"{s_}_knee") for s_ in ("left", "right")) else ch
    torso_len = max(waist_y - shoulder_y, 1.0)
    rows = np.arange(ch)[:, None] * np.ones((1, cw))
    plausible = {
        "upper": (rows >= shoulder_y - 0.4 * torso_len) & (rows <= waist_y + 0.5 * (knee_y - waist_y)),
        "lower": rows >= waist_y - 0.25 * torso_len,
    }
    bg_sure = cv2.dilate(pm_c.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    lab = cv2.cvtColor(crop, cv2.COLOR_RGB2LAB).astype(np.float32)
    skin_like = np.zeros((ch, cw), bool)
    if SKIN_LAB is not None and _seen(vis, "nose"):
        face = np.zeros((ch, cw), np.uint8)
        cv2.circle(face, tuple(np.round(pt("nose")).astype(int)), max(2, int(0.12 * shoulder_w)), 1, -1)
        face = (face > 0) & pm_c
        if face.sum() >= 5:
            skin_like = np.linalg.norm(lab - np.median(lab[face], 0), axis=-1) < SKIN_LAB
    visible = {}
    for name, other in (("upper", "lower"), ("lower", "upper")):
        if not cores[name].any():
            visible[name] = np.zeros((ch, cw), bool)
            continue
        tri = np.full((ch, cw), cv2.GC_PR_BGD, np.uint8)
        tri[pm_c & plausible[name] & ~skin_like] = cv2.GC_PR_FGD
        tri[bg_sure] = cv2.GC_BGD
        tri[(not_garment > 0) | (cores[other] > 0)] = cv2.GC_BGD
        tri[cores[name] > 0] = cv2.GC_FGD
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        # GrabCut's colour models start from k-means on OpenCV's global RNG: seed it, so that a
        # photo's masks do not depend on what ran before in the process (IoU moved by up to 0.1)
        cv2.setRNGSeed(GRABCUT_SEED)
        cv2.grabCut(np.ascontiguousarray(crop[..., ::-1]), tri, None, bgd, fgd, GRABCUT_ITERATIONS,
                    cv2.GC_INIT_WITH_MASK)
        visible[name] = ((tri == cv2.GC_FGD) | (tri == cv2.GC_PR_FGD)) & pm_c
    both = visible["upper"] & visible["lower"]
    visible["upper"] &= ~(both & (rows > waist_y))
    visible["lower"] &= ~(both & (rows <= waist_y))

    layout = "upper+lower"
    if cores["upper"].any() and cores["lower"].any():
        if colour_overlap(lab[cores["upper"] > 0], lab[cores["lower"] > 0]) >= SAME_GARMENT_OVERLAP:
            layout = "full"

    def to_full(m):
        out = np.zeros((h, w), bool)
        out[y0:y1, x0:x1] = cv2.resize(m.astype(np.uint8), (x1 - x0, y1 - y0),
                                       interpolation=cv2.INTER_NEAREST) > 0
        return out & pm

    upper, lower = to_full(visible["upper"]), to_full(visible["lower"])

    def amodal(vis_mask, body_part, top_row=None):
        if body_part is None or not vis_mask.any():
            return vis_mask.copy()
        r = np.nonzero(vis_mask.any(axis=1))[0]
        r0 = r.min() if top_row is None else min(r.min(), top_row)
        band = np.zeros_like(vis_mask)
        band[r0:r.max() + 1] = True
        return vis_mask | (body_part & band)

    lower_body, waist_row = lower_body_region(keypoints_uv, vis, torso_mask_body, legs_mask_body)
    upper_a, lower_a = amodal(upper, torso_mask_body), amodal(lower, lower_body, waist_row)
    unseen = tuple(k for k in ("upper", "lower") if not cores[k].any())
    if layout == "full":
        full, full_a = upper | lower, upper_a | lower_a
        return GarmentMasks(empty, empty, empty, empty, full, full_a, layout, "auto", unseen)
    return GarmentMasks(upper, upper_a, lower, lower_a, empty, empty, layout, "auto", unseen)


def lower_body_region(keypoints_uv: np.ndarray, visibility: np.ndarray, torso_mask_body: np.ndarray | None,
                      legs_mask_body: np.ndarray | None) -> tuple[np.ndarray | None, int | None]:
    """(body pixels a lower garment may cover, the row its waistband reaches). A lower garment
    reaches the waist even where the top hides it: from WAISTBAND_ABOVE_HIPS of the torso above
    the hips down, the body's pelvis counts with its legs. (legs, None) when hips or shoulders are
    not seen or the body masks are missing."""
    if legs_mask_body is None or torso_mask_body is None or not _seen(
            visibility, "left_hip", "right_hip", "left_shoulder", "right_shoulder"):
        return legs_mask_body, None
    h = legs_mask_body.shape[0]
    kp = np.asarray(keypoints_uv, np.float64)
    hip_y = 0.5 * (kp[K["left_hip"], 1] + kp[K["right_hip"], 1])
    sh_y = 0.5 * (kp[K["left_shoulder"], 1] + kp[K["right_shoulder"], 1])
    waist_row = int(np.clip(hip_y - WAISTBAND_ABOVE_HIPS * (hip_y - sh_y), 0, h - 1))
    return legs_mask_body | (torso_mask_body & (np.arange(h)[:, None] >= waist_row)), waist_row


def masks_from_labels(labels: np.ndarray) -> GarmentMasks:
    """User override: a label image (:data:`LABELS`: 1 upper, 2 lower, 3 full). Amodal = visible."""
    lab = np.asarray(labels)
    u, lo, f = lab == LABELS["upper"], lab == LABELS["lower"], lab == LABELS["full"]
    layout = "full" if f.any() and not (u.any() or lo.any()) else "upper+lower"
    return GarmentMasks(u, u.copy(), lo, lo.copy(), f, f.copy(), layout, "user")
