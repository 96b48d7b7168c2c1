"""Garment masks: IoU metric, user override, automatic masks on a synthetic two-colour person."""

import numpy as np
import pytest

from garverse.body.keypoints import K

from conftest import real_photo
from garverse.geometry.iou import mask_iou
from garverse.vision.masks import LABELS, garment_masks, masks_from_labels


def test_mask_iou_hand_computed():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True   # 8 px
    b[1:3] = True  # 8 px, 4 shared
    assert mask_iou(a, b) == 4 / 12
    assert mask_iou(a, a) == 1.0 and mask_iou(a, ~a) == 0.0
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def test_user_labels_override():
    lab = np.zeros((5, 5), np.uint8)
    lab[:2] = LABELS["upper"]
    lab[3:] = LABELS["lower"]
    m = masks_from_labels(lab)
    assert m.source == "user" and m.upper_visible[:2].all() and m.lower_visible[3:].all()
    np.testing.assert_array_equal(m.label_image(), lab)


def _synthetic_person(top=(200, 30, 30), bottom=(30, 30, 200)):
    """A 200x120 'person': red shirt rows 40-110, blue trousers rows 110-190, skin head."""
    h, w = 200, 120
    rgb = np.full((h, w, 3), 235, np.uint8)
    rng = np.random.default_rng(0)
    person = np.zeros((h, w), bool)
    person[40:110, 30:90] = True
    person[110:190, 35:85] = True
    person[10:40, 48:72] = True
    rgb[40:110, 30:90] = top
    rgb[110:190, 35:85] = bottom
    rgb[10:40, 48:72] = (230, 180, 150)
    rgb = np.clip(rgb.astype(int) + rng.integers(-8, 8, rgb.shape), 0, 255).astype(np.uint8)
    kp = np.zeros((23, 2))
    vis = np.zeros(23)
    for name, (u, v) in {"nose": (60, 25), "left_shoulder": (80, 45), "right_shoulder": (40, 45),
                         "left_hip": (72, 108), "right_hip": (48, 108), "left_knee": (72, 150),
                         "right_knee": (48, 150), "left_ankle": (72, 185), "right_ankle": (48, 185)}.items():
        kp[K[name]] = (u, v)
        vis[K[name]] = 1.0
    return rgb, person, kp, vis


def test_automatic_masks_two_garments():
    rgb, person, kp, vis = _synthetic_person()
    m = garment_masks(rgb, person, kp, vis)
    truth_upper = np.zeros_like(person)
    truth_upper[40:110, 30:90] = True
    truth_lower = np.zeros_like(person)
    truth_lower[110:190, 35:85] = True
    assert m.layout == "upper+lower"
    assert mask_iou(m.upper_visible, truth_upper) > 0.85
    assert mask_iou(m.lower_visible, truth_lower) > 0.85
    assert not (m.upper_visible & m.lower_visible).any()
    assert not m.upper_visible[10:38].any()  # the face is not garment


def test_same_colour_is_full_length():
    rgb, person, kp, vis = _synthetic_person(bottom=(200, 30, 30))
    m = garment_masks(rgb, person, kp, vis)
    assert m.layout == "full" and m.full_visible.sum() > 0.7 * (person[40:190].sum())
    assert not m.upper_visible.any()


def test_waist_up_view_finds_upper_and_reports_lower_unseen():
    """A waist-up photo (astronaut-like): hips and legs out of view -> upper mask from the shoulders
    alone, lower garment empty and reported unseen (not absent)."""
    rgb, person, kp, vis = _synthetic_person()
    rgb, person = rgb[:100].copy(), person[:100].copy()  # cut at row 100, above the hips
    vis = vis.copy()
    for name in ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"):
        vis[K[name]] = 0.0
    m = garment_masks(rgb, person, kp, vis)
    truth_upper = np.zeros_like(person)
    truth_upper[40:100, 30:90] = True
    assert m.unseen == ("lower",)
    assert not m.lower_visible.any() and not m.full_visible.any()
    assert mask_iou(m.upper_visible, truth_upper) > 0.8
    assert not m.upper_visible[10:38].any()



def test_masks_do_not_depend_on_what_ran_before():
    """GrabCut's k-means draws from OpenCV's global RNG: the masks must not change with its state
    (unseeded, ryota's moved by 21-100 pixels, the astronaut's by 13,500)."""

    import cv2

    from garverse.io.image import load_image
    from garverse.vision.person import run_pose

    rgb = load_image(real_photo("ryota.png")).rgb
    obs = run_pose(rgb)
    uv, vis, _ = obs.to_body_keypoints()
    person = obs.mask >= 0.5
    first = garment_masks(rgb, person, uv, vis)
    for seed in (1, 2, 3):
        cv2.setRNGSeed(seed)
        cv2.kmeans(np.random.default_rng(seed).random((500, 3), np.float32), 4, None,
                   (cv2.TERM_CRITERIA_MAX_ITER, 5, 0), 3, cv2.KMEANS_RANDOM_CENTERS)
        again = garment_masks(rgb, person, uv, vis)
        for name in ("upper_visible", "lower_visible", "full_visible", "upper_amodal", "lower_amodal"):
            np.testing.assert_array_equal(getattr(first, name), getattr(again, name), err_msg=name)


def test_bare_legs_below_a_dress_are_not_garment():
    """Skin-coloured pixels (the face's colour) are 'probably not garment': the legs below a
    knee-length dress stay out of its mask."""
    h, w = 200, 120
    skin = (225, 175, 145)
    rgb = np.full((h, w, 3), 90, np.uint8)
    person = np.zeros((h, w), bool)
    person[10:40, 48:72] = True      # head
    person[40:150, 30:90] = True     # dress, shoulders to knees
    person[150:195, 40:56] = True    # bare shins
    person[150:195, 64:80] = True
    rgb[person] = skin
    rgb[40:150, 30:90] = (40, 120, 60)
    rgb = np.clip(rgb.astype(int) + np.random.default_rng(0).integers(-6, 6, rgb.shape), 0, 255).astype(np.uint8)
    kp, vis = np.zeros((23, 2)), np.zeros(23)
    for name, (u, v) in {"nose": (60, 25), "left_shoulder": (80, 45), "right_shoulder": (40, 45),
                         "left_hip": (72, 100), "right_hip": (48, 100), "left_knee": (72, 145),
                         "right_knee": (48, 145), "left_ankle": (72, 190), "right_ankle": (48, 190)}.items():
        kp[K[name]], vis[K[name]] = (u, v), 1.0
    m = garment_masks(rgb, person, kp, vis)
    assert m.layout == "full"
    dress = np.zeros_like(person)
    dress[40:150, 30:90] = True
    assert mask_iou(m.full_visible, dress) > 0.9
    assert m.full_visible[155:195].sum() < 0.05 * person[155:195].sum()


def test_colour_overlap_hand_computed():
    from garverse.vision.masks import colour_overlap

    a = np.array([[10, 130, 130]] * 4 + [[200, 130, 130]] * 4, float)   # two bins, half each
    b = np.array([[10, 130, 130]] * 8, float)                          # all in the first
    assert colour_overlap(a, a) == pytest.approx(1.0)
    assert colour_overlap(a, b) == pytest.approx(np.sqrt(0.5))         # sqrt(0.5 * 1) + sqrt(0.5 * 0)
    assert colour_overlap(b, np.array([[200, 130, 130]] * 3, float)) == 0.0
    assert colour_overlap(a, np.zeros((0, 3))) == 0.0


def test_striped_dress_is_one_garment():
    """A dress in two-colour stripes: both cores hold both colours -> one full-length garment."""
    rgb, person, kp, vis = _synthetic_person()
    for r in range(40, 190, 12):
        rgb[r:r + 6][person[r:r + 6]] = (30, 30, 200)
        rgb[r + 6:r + 12][person[r + 6:r + 12]] = (200, 30, 30)
    rgb[10:40, 48:72] = (230, 180, 150)
    m = garment_masks(rgb, person, kp, vis)
    assert m.layout == "full"


def test_lower_amodal_reaches_the_waist_under_the_top():
    """Trousers run up under the shirt to the waist: the amodal lower mask takes the body's pelvis
    from WAISTBAND_ABOVE_HIPS of the torso above the hips down (not above it)."""
    from garverse.vision.masks import WAISTBAND_ABOVE_HIPS

    rgb, person, kp, vis = _synthetic_person()
    torso_body = np.zeros_like(person)
    torso_body[42:122, 34:86] = True
    legs_body = np.zeros_like(person)
    legs_body[118:190, 37:83] = True
    m = garment_masks(rgb, person, kp, vis, torso_body, legs_body)
    hip_y, sh_y = 108, 45
    waist = int(hip_y - WAISTBAND_ABOVE_HIPS * (hip_y - sh_y))
    assert m.lower_amodal[waist + 1:110, 40:80].mean() > 0.95      # hidden by the shirt, still trousers
    assert not m.lower_amodal[:waist - 1].any()
    assert not m.lower_visible[waist + 1:108, 40:80].any()          # the shirt is what is seen there
    assert m.upper_amodal[60:100, 40:80].all()
