"""Garment masks and categories of one person from the learned garment parser (``vision.parser``):
the default of ``garverse body`` (``BodyStageConfig.garment_masks = "parser"``; the GrabCut path of
``vision.masks`` stays available as ``"grabcut"``).

1. **Parse**: the person's box (landmarks and person mask) is framed as in training
   (``person_frame``), parsed with the mirrored crop averaged in, and the class probabilities are
   mapped back to the photo.
2. **Refine at full resolution**: each class probability is guided-filtered with the photo as the
   guide (He, Sun & Tang, ECCV 2010 / TPAMI 2013; OpenCV contrib's ``ximgproc.guidedFilter``), so
   the mask edges follow the photo's edges rather than the network's stride-4 grid, then the
   label map is the per-pixel argmax.
3. **This person only**: the person's pixels are the connected components of non-background labels
   that overlap the person's MediaPipe mask (another person touching the crop is dropped).
4. **Garments = the category classifier**: each garment class with at least
   :data:`PRESENCE_MIN_FRACTION` of the person's pixels is a garment of that category, its
   confidence the mean probability of its class over its pixels (at least :data:`MIN_CONFIDENCE`).
   A parser with the image-level head (``ParserConfig.image_head``) has its pixel probabilities
   reweighed first by the crop's class-presence probabilities (:func:`presence_weighted`). Two confusions the parser makes
   on one garment are merged: the smaller of skirt / pant when under :data:`MERGE_BELOW` of the
   larger (a skirt's shadowed folds read as trousers and back), and a "skirt" under a dress (a
   dress's lower half) when smaller than the dress.
5. **Amodal masks**: body-guided as in ``vision.masks``: the fitted body's torso (tops, coats), legs
   and pelvis (trousers, skirts) or both (dresses) inside the garment's rows are added to what is
   seen (arms, bags and other garments hide them).

Masks are (H, W) bool in the processed image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.core.categories import Category, category_spec
from garverse.vision.parser import CLASS_COLOURS, GARMENT_CLASSES, PARSER_CLASSES, LoadedParser, \
    parse_frame_and_presence, person_frame, probabilities_to_image

#: A garment class covering less of the person's pixels than this is not a garment (stray pixels).
PRESENCE_MIN_FRACTION = 0.02
#: A garment whose class's mean probability over its pixels is below this is not a garment (on 80
#: CCP *train* photos, 0.5 dropped 7 of 35 garments the labels lack and 2 of 168 they have).
MIN_CONFIDENCE = 0.5
#: Exponent on the image-level head's presence probability q_c (``ParserConfig.image_head``) that
#: reweighs each garment class's pixel probabilities, p'_c = p_c q_c^a / sum_k p_k q_k^a (q = 1 for
#: the other classes; 0: the pixels alone decide). 0: on 80 CCP train photos 1 lost presence accuracy
#: (0.865 -> 0.853) and layout (0.863 -> 0.838) with the head's parser at 320 x 224 (docs/parser.md).
PRESENCE_POWER = 0.0
#: Of two lower garments (skirt / pant) the smaller is merged into the larger below this area ratio.
MERGE_BELOW = 0.35
#: Guided filter radius (fraction of the person's box height) and regulariser (guide in 0..1).
GUIDED_RADIUS_FRACTION = 0.006
GUIDED_EPS = 1e-3
#: Components of a garment class smaller than this fraction of its largest one are dropped.
COMPONENT_MIN_FRACTION = 0.05
#: A non-background component belongs to the person when this fraction of it lies in their mask.
PERSON_OVERLAP_MIN = 0.3
#: The parser's person pixels are kept within the person's (MediaPipe) mask grown by this fraction
#: of its height (None: not limited).
PERSON_MASK_MARGIN: float | None = 0.03
#: Layering order of categories (inner first), shared with reconstruction.
LAYER_ORDER: tuple[Category, ...] = ("pant", "skirt", "dress", "top", "coat")


@dataclass(frozen=True, eq=False)
class ParsedGarment:
    """One garment found by the parser.

    Attributes:
        category: its category (the parser's class).
        confidence: mean probability of its class over its visible pixels, in [0, 1].
        visible: (H, W) bool, the pixels where it is seen.
        amodal: (H, W) bool, visible plus the parts hidden by arms, bags or other garments.
        evidence: area fraction of the person, merged classes.
    """

    category: Category
    confidence: float
    visible: np.ndarray
    amodal: np.ndarray
    evidence: dict


@dataclass(frozen=True, eq=False)
class ParsedPerson:
    """The parser's reading of one person: the label map (indices into ``PARSER_CLASSES``, this
    person's pixels only; 0 elsewhere), the person's pixels, and the garments (layering order)."""

    labels: np.ndarray
    person: np.ndarray
    garments: tuple[ParsedGarment, ...]


def _guided(prob: np.ndarray, rgb: np.ndarray, radius: int) -> np.ndarray:
    import cv2

    guide = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    out = np.empty_like(prob)
    for k in range(prob.shape[0]):
        out[k] = cv2.ximgproc.guidedFilter(guide, prob[k], radius, GUIDED_EPS)
    return out


def _components_overlapping(mask: np.ndarray, ref: np.ndarray, min_overlap: float) -> np.ndarray:
    from scipy.ndimage import label

    lab, n = label(mask)
    if n == 0:
        return mask
    size = np.bincount(lab.ravel(), minlength=n + 1)
    inside = np.bincount(lab[ref].ravel(), minlength=n + 1)
    keep = (inside >= min_overlap * np.maximum(size, 1)) & (np.arange(n + 1) > 0)
    if not keep.any():  # the person mask missed them all: keep the component it overlaps most
        keep[int(np.argmax(inside[1:])) + 1] = inside[1:].max() > 0
    return keep[lab]


def _dilate(mask: np.ndarray, fraction: float) -> np.ndarray:
    """``mask`` grown by ``fraction`` of its rows' extent (an elliptical structuring element)."""
    import cv2

    rows = np.nonzero(mask.any(axis=1))[0]
    r = max(1, int(round(fraction * (rows.max() - rows.min() + 1))))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def _drop_small_components(mask: np.ndarray) -> np.ndarray:
    from scipy.ndimage import label

    lab, n = label(mask)
    if n <= 1:
        return mask
    size = np.bincount(lab.ravel(), minlength=n + 1)
    size[0] = 0
    return (size >= COMPONENT_MIN_FRACTION * size.max())[lab] & mask


def amodal_mask(category: str, visible: np.ndarray, torso: np.ndarray | None, lower_body: np.ndarray | None,
                waist_row: int | None = None) -> np.ndarray:
    """``visible`` plus the body part the garment covers (torso: top, coat; legs and pelvis: pant,
    skirt; both: dress) inside its rows (a lower garment's from ``waist_row`` when given)."""
    parts = {"top": (torso,), "coat": (torso,), "pant": (lower_body,), "skirt": (lower_body,),
             "dress": (torso, lower_body)}[category]
    if not visible.any() or any(p is None for p in parts):
        return visible.copy()
    rows = np.nonzero(visible.any(axis=1))[0]
    r0 = rows.min() if waist_row is None or category not in ("pant", "skirt") else min(rows.min(), waist_row)
    band = np.zeros_like(visible)
    band[r0:rows.max() + 1] = True
    out = visible.copy()
    for p in parts:
        out |= p & band
    return out


def parse_person(parser: LoadedParser, rgb: np.ndarray, person_mask: np.ndarray, box,
                 torso_mask_body: np.ndarray | None = None, lower_body_mask: np.ndarray | None = None,
                 waist_row: int | None = None) -> ParsedPerson:
    """The parser's garments of one person (module docstring).

    Args:
        rgb: (H, W, 3) uint8 processed photo. person_mask: (H, W) bool, the person's MediaPipe mask.
        box: (x0, y0, x1, y1) the person's box (e.g. landmarks and mask together), pixels.
        torso_mask_body, lower_body_mask: (H, W) bool projections of the fitted body's torso and
            legs + pelvis (amodal masks); None: amodal = visible. waist_row: where a lower
            garment's hidden waistband reaches.
    """
    h, w = person_mask.shape
    cfg = parser.config
    frame = person_frame(box, cfg.input_height / cfg.input_width)
    crop_prob, presence = parse_frame_and_presence(parser, rgb, frame)
    if presence is not None and PRESENCE_POWER:
        crop_prob = presence_weighted(crop_prob, presence, PRESENCE_POWER)
    # only the frame's window of the photo can hold the person: map back, filter and read there
    x0, y0 = max(0, int(np.floor(frame[0]))), max(0, int(np.floor(frame[1])))
    x1, y1 = min(w, int(np.ceil(frame[2]))), min(h, int(np.ceil(frame[3])))
    shifted = (frame[0] - x0, frame[1] - y0, frame[2] - x0, frame[3] - y0)
    prob = probabilities_to_image(crop_prob, shifted, (x1 - x0, y1 - y0))
    radius = max(2, int(round(GUIDED_RADIUS_FRACTION * (box[3] - box[1]))))
    prob = _guided(prob, rgb[y0:y1, x0:x1], radius)
    full = np.zeros((len(PARSER_CLASSES), h, w), np.float32)
    full[0] = 1.0
    full[:, y0:y1, x0:x1] = prob
    return read_garments(full, person_mask, torso_mask_body, lower_body_mask, waist_row, presence)


def presence_weighted(prob: np.ndarray, presence: np.ndarray, power: float) -> np.ndarray:
    """(C, h, w) class probabilities reweighed by the image-level presence probabilities (C,):
    garment class c's by ``presence[c] ** power``, the others unchanged, renormalised per pixel
    (:data:`PRESENCE_POWER`)."""
    q = np.ones(len(prob), np.float32)
    for c in GARMENT_CLASSES:
        i = PARSER_CLASSES.index(c)
        q[i] = max(float(presence[i]), 1e-6) ** power
    out = prob * q[:, None, None]
    return out / np.maximum(out.sum(0, keepdims=True), 1e-12)


def read_garments(prob: np.ndarray, person_mask: np.ndarray, torso_mask_body: np.ndarray | None = None,
                  lower_body_mask: np.ndarray | None = None, waist_row: int | None = None,
                  presence: np.ndarray | None = None) -> ParsedPerson:
    """Steps 3-5 of the module docstring on (C, H, W) class probabilities in photo pixels.

    Which garments there are is decided on the argmax labels (presence and confidence); the pixels
    of a garment class that fails are then re-read without it (the argmax over the remaining
    classes: a hoodie's cuffs read as "coat" at low confidence become the top's). Confidence and
    presence are those of the first reading, so re-read pixels (of low probability for their
    second choice) do not drag a kept garment's confidence down. ``presence``: the image-level
    head's (C,) probabilities, kept in each garment's evidence."""
    labels = prob.argmax(0).astype(np.uint8)
    person = _components_overlapping(labels != 0, person_mask.astype(bool), PERSON_OVERLAP_MIN)
    if PERSON_MASK_MARGIN is not None and person_mask.any():
        person &= _dilate(person_mask.astype(bool), PERSON_MASK_MARGIN)
    n_person = max(int(person.sum()), 1)
    idx = {c: PARSER_CLASSES.index(c) for c in GARMENT_CLASSES}

    def read(excluded: set[str]):
        scores = prob.copy()
        for c in excluded:
            scores[idx[c]] = -1.0
        lab = scores.argmax(0).astype(np.uint8)
        lab[~person] = 0
        masks = {c: _drop_small_components(lab == idx[c]) for c in GARMENT_CLASSES}
        merged: dict[str, list[str]] = {c: [] for c in GARMENT_CLASSES}

        def merge(small: str, big: str) -> None:
            masks[big] |= masks[small]
            lab[masks[small]] = idx[big]
            masks[small] = np.zeros_like(masks[small])
            merged[big].append(small)

        area = {c: int(m.sum()) for c, m in masks.items()}
        if area["skirt"] and area["pant"]:
            small, big = sorted(("skirt", "pant"), key=area.get)
            if area[small] < MERGE_BELOW * area[big]:
                merge(small, big)
        if area["dress"] and masks["skirt"].any() and area["skirt"] < area["dress"]:
            merge("skirt", "dress")
        return lab, masks, merged

    labels, masks, merged = read(set())
    stats, dropped = {}, set()
    for c in GARMENT_CLASSES:
        m = masks[c]
        if not m.any():
            continue
        stats[c] = (float(m.sum()) / n_person, float(prob[idx[c]][m].mean()))
        if stats[c][0] < PRESENCE_MIN_FRACTION or stats[c][1] < MIN_CONFIDENCE:
            dropped.add(c)
    if dropped:
        labels, masks, merged2 = read(dropped)
        merged = {c: sorted(set(merged[c]) | set(merged2[c])) for c in GARMENT_CLASSES}
    garments = []
    for c in LAYER_ORDER:
        if c in dropped or c not in stats or not masks[c].any():
            continue
        m = masks[c]
        evidence = {"area_fraction": round(float(m.sum()) / n_person, 4), "merged": merged[c]}
        if presence is not None:
            evidence["presence"] = round(float(presence[idx[c]]), 4)
        garments.append(ParsedGarment(c, stats[c][1], m, amodal_mask(c, m, torso_mask_body, lower_body_mask, waist_row),
                                      evidence))
    return ParsedPerson(labels, person, tuple(garments))


def masks_from_parsed(parsed: ParsedPerson, unseen: tuple[str, ...] = ()):
    """``vision.masks.GarmentMasks`` of a parsed person: the six region masks summarise the
    garments (upper: top; lower: pant, skirt; full: dress, coat), ``garments`` holds each one;
    ``layout`` lists the categories, inner first ("pant+top+coat")."""
    from garverse.vision.masks import GarmentMasks

    shape = parsed.labels.shape
    reg = {f"{r}_{k}": np.zeros(shape, bool) for r in ("upper", "lower", "full") for k in ("visible", "amodal")}
    for g in parsed.garments:
        r = category_spec(g.category).region
        reg[f"{r}_visible"] |= g.visible
        reg[f"{r}_amodal"] |= g.amodal
    layout = "+".join(g.category for g in parsed.garments) or "none"
    return GarmentMasks(**reg, layout=layout, source="parser", unseen=unseen, garments=parsed.garments,
                        parser_labels=parsed.labels)


def labels_colour_image(labels: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: a parser label map in ``vision.parser.CLASS_COLOURS`` with a legend strip
    of the classes along the bottom."""
    import cv2

    lut = np.array([CLASS_COLOURS[c] for c in PARSER_CLASSES], np.uint8)
    img = lut[np.clip(labels, 0, len(PARSER_CLASSES) - 1)]
    h, w = labels.shape
    scale = max(0.35, w / 900)
    rows = 2
    strip = np.full((int(rows * 22 * scale / 0.45), w, 3), 255, np.uint8)
    per_row = (len(PARSER_CLASSES) + rows - 1) // rows
    cell = w // per_row
    for i, c in enumerate(PARSER_CLASSES):
        r, k = divmod(i, per_row)
        y = int((r + 0.5) * strip.shape[0] / rows)
        x = k * cell + 4
        sq = max(6, int(12 * scale / 0.45))
        cv2.rectangle(strip, (x, y - sq // 2), (x + sq, y + sq // 2), tuple(int(v) for v in lut[i]), -1)
        cv2.rectangle(strip, (x, y - sq // 2), (x + sq, y + sq // 2), (0, 0, 0), 1)
        cv2.putText(strip, c, (x + sq + 3, y + sq // 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([img, strip], 0)
