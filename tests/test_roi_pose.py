"""BlazePose's landmark network on regions we choose (vision.roi_pose), and the people it lets
find_people find: faces hidden, heads cut off by the frame, pieces of a person dropped."""

import math

import numpy as np
import pytest

from garverse.vision.roi_pose import INPUT_SIZE, PoseRoi, refine_from_heatmap, roi_from_aux, roi_from_box

from conftest import REAL_DIR as REAL, requires_real


@pytest.mark.parametrize("angle", [0.0, 0.4, -2.0, math.pi])
def test_region_maps_are_inverse_and_keep_the_region(angle):
    roi = PoseRoi((130.0, 250.0), 300.0, angle)
    rng = np.random.default_rng(0)
    crop = rng.uniform(0, INPUT_SIZE, (20, 2))
    img = roi.crop_to_image(crop)
    m = roi.image_to_crop()
    back = img @ m[:, :2].T + m[:, 2]
    np.testing.assert_allclose(back, crop, atol=1e-9)
    # the crop centre is the region centre, a crop side is the region side
    np.testing.assert_allclose(roi.crop_to_image(np.array([[INPUT_SIZE / 2, INPUT_SIZE / 2]]))[0], roi.center)
    ends = roi.crop_to_image(np.array([[0.0, 0.0], [INPUT_SIZE, 0.0]]))
    assert np.linalg.norm(ends[1] - ends[0]) == pytest.approx(300.0)


def test_region_from_auxiliary_landmarks_points_up_along_them():
    # hip centre at (200, 300), scale point 100 px to its right: the crop's up is the image's +x
    roi = roi_from_aux(np.array([200.0, 300.0]), np.array([300.0, 300.0]))
    assert roi.center == (200.0, 300.0)
    assert roi.side == pytest.approx(2 * 1.25 * 100)
    top_middle = roi.crop_to_image(np.array([[INPUT_SIZE / 2, 0.0]]))[0]
    np.testing.assert_allclose(top_middle, [200.0 + roi.side / 2, 300.0], atol=1e-9)
    # an upright person (scale point straight above the hips) gives an unrotated crop
    assert roi_from_aux(np.array([0.0, 0.0]), np.array([0.0, -50.0])).angle == pytest.approx(0.0)
    with pytest.raises(ValueError):
        roi_from_aux(np.zeros(2), np.zeros(2))


def test_region_from_box_is_upright_and_framed_like_mediapipe():
    roi = roi_from_box((10, 20, 110, 420))
    assert roi.center == (60.0, 220.0) and roi.angle == 0.0
    assert roi.side == pytest.approx(1.25 * 400)
    assert roi.bounds((300, 100)) == (0, 0, 100, 300)  # clipped to the image


def test_heatmap_refinement_by_hand():
    heat = np.full((64, 64, 2), -20.0, np.float32)
    # landmark 0 near cell (row 10, col 20): two confident cells, at cols 20 and 22 of row 10
    heat[10, 20, 0] = heat[10, 22, 0] = 20.0
    # landmark 1: nothing confident -> kept
    xy = np.array([[20 * 4 + 1.0, 10 * 4 + 1.0], [100.0, 100.0]])
    out = refine_from_heatmap(xy, heat)
    # mean cell (row 10, col 21) at MediaPipe's i / n: (21 / 64, 10 / 64) of the crop
    np.testing.assert_allclose(out[0], [21 / 64 * INPUT_SIZE, 10 / 64 * INPUT_SIZE], atol=1e-6)
    np.testing.assert_allclose(out[1], xy[1])


def test_nobody_in_a_blank_or_noise_frame():
    from garverse.vision.roi_pose import track_pose

    rng = np.random.default_rng(0)
    for img in (np.full((400, 300, 3), 128, np.uint8), rng.integers(0, 255, (400, 300, 3), dtype=np.uint8)):
        assert track_pose(img, roi_from_box((0, 0, 300, 400))) is None


def _obs(mask, uv):
    from garverse.vision.person import PersonObservation

    return PersonObservation(np.asarray(uv, float), np.ones(len(uv)), np.zeros((len(uv), 3)),
                             mask.astype(np.float32), (0, 0, mask.shape[1], mask.shape[0]))


def test_part_of_a_person_by_mask_or_box():
    from garverse.vision.detect import part_of

    big = np.zeros((100, 100), bool)
    big[10:90, 30:70] = True
    person = _obs(big, [[30, 10], [70, 90]])
    # a reading of the person's bag: its mask mostly on the person
    bag = np.zeros_like(big)
    bag[50:60, 60:75] = True  # 10 of its 15 columns on the person
    assert part_of(_obs(bag, [[60, 50], [75, 60]]), person)
    # a reading whose mask missed the person but whose box lies inside them
    assert part_of(_obs(np.zeros_like(big), [[40, 40], [60, 60]]), person)
    # a passer-by beside them
    other = np.zeros_like(big)
    other[20:80, 75:95] = True
    assert not part_of(_obs(other, [[75, 20], [95, 80]]), person)


def _rendered_front_view():
    from garverse.core.camera import PerspectiveCamera
    from garverse.render.cameras import CameraConfig
    from garverse.train.landmark_calibration import make_view

    r = make_view(81, 3, camera_config=CameraConfig(side_probability=0.0, back_probability=0.0), keep_image=True)
    f = r["intrinsics"]
    cam = PerspectiveCamera(f[0], f[1], f[2], f[3], 512, 512, r["world_to_camera"])
    return r["image"], cam.project(r["keypoints_world"])[0]


def test_head_cut_off_by_the_frame_is_found_when_mediapipe_finds_nobody(monkeypatch):
    """A rendered person whose head is cropped away; MediaPipe's own detector is made to find
    nobody anywhere (as it does on such crops of real photos), so only the tracked landmark
    network can find them: the body's keypoints must land on the rendered ones."""
    from garverse.body.keypoints import COCO23_LABELS
    from garverse.vision import detect

    image, truth = _rendered_front_view()
    shoulders = [COCO23_LABELS.index(n) for n in ("left_shoulder", "right_shoulder")]
    cut = int(truth[shoulders, 1].min() - 8)
    crop = np.ascontiguousarray(image[cut:])
    monkeypatch.setattr(detect, "run_pose", lambda *a, **k: None)
    monkeypatch.setattr(detect, "run_pose_transformed", lambda *a, **k: None)
    people, _ = detect.find_people(crop)
    uv, vis, _ = people[0].to_body_keypoints()
    body = [COCO23_LABELS.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip",
                                              "left_knee", "right_knee", "left_ankle", "right_ankle")]
    height = np.ptp(truth[body, 1])
    err = np.linalg.norm(uv[body] - (truth[body] - [0, cut]), axis=1)
    assert np.median(err) < 0.05 * height
    # the head is outside the crop: not "seen"
    assert vis[COCO23_LABELS.index("nose")] == 0.0


@requires_real("ryota.png")
def test_real_photo_cut_above_the_shoulders_and_face_hidden():
    """ryota.png cut just above the shoulders, and with the face covered: MediaPipe's solution finds
    nobody in either (checked), find_people does, on the body the whole photo shows."""
    from garverse.io.image import load_image
    from garverse.vision.detect import find_people
    from garverse.vision.person import MP, run_pose

    rgb = load_image(REAL / "ryota.png").rgb
    ref = run_pose(rgb)
    uv = ref.landmarks_uv
    body = [MP[n] for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip", "left_knee",
                            "right_knee", "left_ankle", "right_ankle")]
    height = ref.landmark_box[3] - ref.landmark_box[1]
    shoulder_v = uv[[MP["left_shoulder"], MP["right_shoulder"]], 1].min()
    mouth_v = uv[[MP["mouth_left"], MP["mouth_right"]], 1].max()
    cut = int(shoulder_v - 0.1 * (shoulder_v - mouth_v))
    head = uv[:11]
    c, r = head.mean(0), 1.5 * np.ptp(head[:, 0])
    hidden = rgb.copy()
    hidden[int(c[1] - r):int(c[1] + 1.2 * r), int(c[0] - r):int(c[0] + r)] = 60
    for img, shift in ((np.ascontiguousarray(rgb[cut:]), cut), (hidden, 0)):
        assert run_pose(img) is None
        p = find_people(img)[0][0]
        err = np.linalg.norm(p.landmarks_uv[body] - (uv[body] - [0, shift]), axis=1)
        assert np.median(err) < 0.02 * height
        # still facing the camera: the subject's left shoulder on the image right
        assert p.landmarks_uv[MP["left_shoulder"], 0] > p.landmarks_uv[MP["right_shoulder"], 0]


def test_cut_head_landmarks_are_not_seen():
    from garverse.vision.roi_pose import drop_cut_head

    uv = np.zeros((33, 2))
    uv[[11, 12]] = [[80, 0], [120, 0]]
    uv[[23, 24]] = [[85, 100], [115, 100]]  # torso 100 px long, upright
    uv[:11] = [100, -40]
    vis = np.ones(33)
    for top, seen in ((10.0, False), (25.0, False), (35.0, True), (200.0, True)):
        shifted = uv + [0, top]  # shoulders `top` px below the image's top edge
        out = drop_cut_head(shifted, vis, (400, 200))
        assert (out[:11] > 0).all() == seen, top
        np.testing.assert_array_equal(out[11:], 1.0)
    # lying on their side, head towards the image's right edge, 20 px away: cut
    side = np.stack([180 - uv[:, 1], uv[:, 0]], axis=1)
    assert (drop_cut_head(side, vis, (300, 200))[:11] == 0).all()


def test_person_box_makes_room_for_a_head_cut_off_by_the_frame():
    from garverse.recon.body_stage import HEAD_TOP_ABOVE_SHOULDERS, person_box
    from garverse.vision.person import MP

    mask = np.zeros((200, 100), bool)
    mask[0:190, 30:70] = True  # reaches the top row
    uv = np.zeros((33, 2))
    uv[[MP["left_shoulder"], MP["right_shoulder"]]] = [[60, 10], [40, 10]]
    uv[[MP["left_hip"], MP["right_hip"]]] = [[58, 90], [42, 90]]  # torso 80 px
    vis = np.ones(33)
    vis[:11] = 0.0  # head not seen
    lbox = (40.0, 10.0, 60.0, 90.0)
    assert person_box(mask, lbox, uv, vis) == (30.0, 10 - HEAD_TOP_ABOVE_SHOULDERS * 80, 70.0, 190.0)
    # without landmarks, with the head seen, or with the mask below the top row: the plain box
    assert person_box(mask, lbox) == (30.0, 0.0, 70.0, 190.0)
    seen = vis.copy()
    seen[MP["nose"]] = 1.0
    # the nose seen: room only when the top of the head would lie above the frame
    assert person_box(mask, lbox, uv, seen)[1] == 10 - HEAD_TOP_ABOVE_SHOULDERS * 80
    low = uv + [0, 60]  # shoulders 70 px down: the head (48 px) fits in the frame
    assert person_box(mask, lbox, low, seen) == (30.0, 0.0, 70.0, 190.0)
    lower = np.roll(mask, 5, axis=0)
    assert person_box(lower, lbox, uv, vis)[1] == 5.0


def test_the_cut_head_parser_reads_people_whose_head_the_frame_cut_off():
    """``head_cut_off`` by hand (the rule person_box's head room uses), and ``choose_parser``: a
    given checkpoint always, else the shipped parser, or the shipped cut-head one for a cut head."""
    from pathlib import Path

    from garverse.recon.body_stage import choose_parser, head_cut_off
    from garverse.vision.parser import shipped_parser_path
    from garverse.vision.person import MP

    mask = np.zeros((200, 100), bool)
    mask[0:190, 30:70] = True
    vis = np.ones(33)
    vis[:11] = 0.0
    uv = np.zeros((33, 2))
    assert head_cut_off(mask, uv, vis)
    assert not head_cut_off(np.roll(mask, 5, axis=0), uv, vis)  # the mask is below the top row
    seen = vis.copy()
    seen[MP["nose"]] = 1.0
    assert not head_cut_off(mask, uv, seen)
    tall = uv.copy()
    tall[[MP["left_shoulder"], MP["right_shoulder"]], 1] = 20
    tall[[MP["left_hip"], MP["right_hip"]], 1] = 120  # the head top 60 px above the shoulders
    assert head_cut_off(mask, tall, seen)  # the nose "seen", the head outside the frame
    assert not head_cut_off(mask, tall + [0, 50], seen)
    no_hips = vis.copy()
    no_hips[MP["left_hip"]] = 0.0
    assert not head_cut_off(mask, uv, no_hips)
    assert not head_cut_off(np.zeros_like(mask), uv, vis)

    whole, cut = Path(str(shipped_parser_path())), Path(str(shipped_parser_path(cut_head=True)))
    assert cut.is_file() and cut != whole
    assert Path(choose_parser(None, False)) == whole and Path(choose_parser(None, True)) == cut
    assert choose_parser("mine.safetensors", True) == "mine.safetensors"


@pytest.mark.slow
@requires_real("ryota.png")
def test_garverse_body_reads_a_photo_cut_at_the_shoulders_with_the_cut_head_parser(tmp_path):
    import json

    from PIL import Image

    from garverse.cli.main import main as cli_main
    from garverse.io.image import load_image
    from garverse.vision.person import MP, run_pose

    rgb = load_image(REAL / "ryota.png").rgb
    uv = run_pose(rgb).landmarks_uv
    shoulder_v = uv[[MP["left_shoulder"], MP["right_shoulder"]], 1].min()
    mouth_v = uv[[MP["mouth_left"], MP["mouth_right"]], 1].max()
    photo = tmp_path / "cut.png"
    Image.fromarray(np.ascontiguousarray(rgb[int(shoulder_v - 0.1 * (shoulder_v - mouth_v)):])).save(photo)
    assert cli_main(["body", str(photo), "--out", str(tmp_path / "out")]) == 0
    report = json.loads(next((tmp_path / "out").rglob("report.json")).read_text())
    assert report["parser"]["model"] == "shipped_cut_head"
    assert {g["category"] for g in report["garments"]} & {"top", "coat", "dress"}
