"""Garment categories from the garment masks' geometry: a rule-based stand-in for the learned
classifier of the garment-parser issue, behind the same interface (``GarmentGuess``).

The masks (``vision.masks``) say where the garments are: one full-length garment, or an upper and a
lower one. Which category each is follows from two measurements against the body's keypoints:

- **sleeves** (full-length garment: coat or dress): the fraction of the forearms (elbow -> wrist,
  sampled, both arms where seen) covered by the garment's amodal mask. A coat covers them (long
  sleeves), our dresses reach at most the elbow. Coat when >= 0.5.
- **legs apart** (lower garment: pant or skirt): in the rows from the crotch (hips + 35 % of the
  hip-knee height) to the garment's lowest row, the share of rows in which the visible lower mask
  is split in two or more runs across the body (trousers: a gap between the legs). Pant when
  >= 0.5; a garment ending above the crotch is a skirt.

Confidence is how far the measurement is from its threshold, mapped to [0.5, 1]: 0.5 at the
threshold, 1 at 0 or 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.body.keypoints import K
from garverse.core.categories import Category
from garverse.core.visibility import LANDMARK_USABLE

#: Forearm coverage above which a full-length garment is a coat.
COAT_SLEEVE_COVERAGE = 0.5
#: Share of split rows above which a lower garment is a pair of trousers.
PANT_SPLIT_ROWS = 0.5
#: Where the crotch is, as a fraction of the hip -> knee height below the hips.
CROTCH_BELOW_HIPS = 0.35


@dataclass(frozen=True)
class GarmentGuess:
    """One garment found in a photo.

    Attributes:
        category: its category.
        region: "upper", "lower" or "full": which of the garment masks is its.
        confidence: in [0.5, 1] for rule-based guesses (see the module docstring); 1 where the layout
            leaves one category (an upper garment is a top) or the user gave it.
        evidence: the measurement behind the guess (e.g. {"sleeve_coverage": 0.8}).
        source: "masks" (these rules), "user" (--category), or a classifier's name.
    """

    category: Category
    region: str
    confidence: float
    evidence: dict
    source: str = "masks"


def _confidence(value: float, threshold: float) -> float:
    span = threshold if value < threshold else 1.0 - threshold
    return float(0.5 + 0.5 * min(1.0, abs(value - threshold) / max(span, 1e-9)))


def sleeve_coverage(mask: np.ndarray, keypoints_uv: np.ndarray, visibility: np.ndarray,
                    samples: int = 12) -> float | None:
    """Fraction of the seen forearms' points (elbow -> wrist, ``samples`` each) inside ``mask``;
    None when no forearm is seen."""
    h, w = mask.shape
    hits = []
    for side in ("left", "right"):
        a, b = K[f"{side}_elbow"], K[f"{side}_wrist"]
        if min(visibility[a], visibility[b]) < LANDMARK_USABLE:
            continue
        for t in np.linspace(0.15, 0.85, samples):
            u, v = (1 - t) * keypoints_uv[a] + t * keypoints_uv[b]
            c, r = int(u), int(v)
            hits.append(bool(0 <= r < h and 0 <= c < w and mask[r, c]))
    return float(np.mean(hits)) if hits else None


def legs_apart(mask: np.ndarray, keypoints_uv: np.ndarray, visibility: np.ndarray) -> float | None:
    """Share of the mask's rows below the crotch in which it is split in >= 2 runs (pixels of runs
    narrower than 2 % of the image width ignored); 0 for a garment ending above the crotch; None when
    hips or knees are not seen."""
    idx = [K["left_hip"], K["right_hip"], K["left_knee"], K["right_knee"]]
    if min(visibility[i] for i in idx) < LANDMARK_USABLE or not mask.any():
        return None
    hip_y = 0.5 * (keypoints_uv[idx[0], 1] + keypoints_uv[idx[1], 1])
    knee_y = 0.5 * (keypoints_uv[idx[2], 1] + keypoints_uv[idx[3], 1])
    crotch = int(round(hip_y + CROTCH_BELOW_HIPS * (knee_y - hip_y)))
    rows = np.flatnonzero(mask.any(axis=1))
    below = rows[rows >= crotch]
    if len(below) < 3:
        return 0.0
    min_run = max(2, int(0.02 * mask.shape[1]))
    split = 0
    for r in below:
        line = mask[r].astype(np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], line, [0]])))
        runs = (edges[1::2] - edges[0::2])
        split += int((runs >= min_run).sum() >= 2)
    return split / len(below)


def _threshold_guess(region: str, key: str, value: float | None, threshold: float, above: Category,
                     below: Category) -> GarmentGuess:
    """``above`` when the measurement reaches the threshold, else ``below``; an unmeasurable garment
    (None: the body parts are not seen) is ``above`` at confidence 0.5."""
    if value is None:
        return GarmentGuess(above, region, 0.5, {key: None})
    return GarmentGuess(above if value >= threshold else below, region, _confidence(value, threshold), {key: value})


def guess_categories(masks, keypoints_uv: np.ndarray, visibility: np.ndarray) -> list[GarmentGuess]:
    """The garments of a photo from its garment masks (``vision.masks.GarmentMasks``): one full
    garment (coat or dress), or a top and / or a lower garment (pant or skirt). Garments whose masks
    are empty are not listed."""
    if masks.layout == "full":
        if not masks.full_visible.any():
            return []
        cov = sleeve_coverage(masks.full_amodal, keypoints_uv, visibility)
        guess = _threshold_guess("full", "sleeve_coverage", cov, COAT_SLEEVE_COVERAGE, "coat", "dress")
        if cov is None:  # no forearm seen: the garment most full-length garments are
            guess = GarmentGuess("dress", "full", 0.5, guess.evidence)
        return [guess]
    out = []
    if masks.upper_visible.any():
        out.append(GarmentGuess("top", "upper", 1.0, {}))
    if masks.lower_visible.any():
        split = legs_apart(masks.lower_visible, keypoints_uv, visibility)
        out.append(_threshold_guess("lower", "split_rows", split, PANT_SPLIT_ROWS, "pant", "skirt"))
    return out
