"""MediaPipe's left/right swap on back views: detected and undone, front and side views kept."""


import numpy as np

from garverse.vision.person import MIRROR, MP, PersonObservation, correct_back_view, mirrored

from conftest import REAL_DIR as REAL, requires_real


def _observation(rng, facing_camera: bool, side: bool = False) -> PersonObservation:
    d = rng.normal(0.0, 0.01, (33, 3))
    sign = -1.0 if facing_camera else 1.0  # camera z forward: facing the camera = nose closer
    d[MP["nose"]] = [0.0, -0.6, 0.1 * sign]
    d[MP["left_ear"]], d[MP["right_ear"]] = [0.07, -0.62, 0.0], [-0.07, -0.62, 0.0]
    if side:
        d[MP["left_shoulder"]], d[MP["right_shoulder"]] = [0.02, -0.45, 0.18], [-0.02, -0.45, -0.18]
    else:
        d[MP["left_shoulder"]], d[MP["right_shoulder"]] = [0.18, -0.45, 0.0], [-0.18, -0.45, 0.0]
    uv = rng.uniform(100, 300, (33, 2))
    return PersonObservation(uv, np.ones(33), d, np.zeros((400, 400), np.float32), (0, 0, 400, 400))


def test_mirrored_swaps_labels_and_depth_and_is_an_involution():
    rng = np.random.default_rng(0)
    o = _observation(rng, True)
    m = mirrored(o)
    assert m.left_right_corrected and not mirrored(m).left_right_corrected
    np.testing.assert_array_equal(m.landmarks_uv[MP["left_wrist"]], o.landmarks_uv[MP["right_wrist"]])
    np.testing.assert_array_equal(m.landmarks_uv[MP["nose"]], o.landmarks_uv[MP["nose"]])
    np.testing.assert_array_equal(m.directions_camera[MP["left_knee"]] * [1, 1, -1],
                                  o.directions_camera[MP["right_knee"]])
    mm = mirrored(m)
    np.testing.assert_array_equal(mm.landmarks_uv, o.landmarks_uv)
    np.testing.assert_array_equal(mm.directions_camera, o.directions_camera)
    assert sorted(MIRROR) == list(range(33)) and all(MIRROR[MIRROR[i]] == i for i in range(33))


def test_no_face_decides_only_when_the_nose_claims_the_camera_and_the_body_faces_it():
    rng = np.random.default_rng(1)
    blank = np.full((400, 400, 3), 128, np.uint8)  # no face anywhere
    assert correct_back_view(blank, _observation(rng, True)).left_right_corrected
    assert not correct_back_view(blank, _observation(rng, False)).left_right_corrected
    assert not correct_back_view(blank, _observation(rng, True, side=True)).left_right_corrected
    hidden = _observation(rng, True)
    hidden.visibility[MP["nose"]] = 0.1
    assert not correct_back_view(blank, hidden).left_right_corrected


@requires_real("ryota.png")
def test_front_photo_is_kept():
    from garverse.io.image import load_image
    from garverse.vision.person import run_pose

    rgb = load_image(REAL / "ryota.png").rgb
    obs = run_pose(rgb)
    assert not correct_back_view(rgb, obs).left_right_corrected


def test_rendered_back_view_swap_is_undone():
    """A rendered back view; MediaPipe's reading is put in its swapped form (if it did not swap it
    already): the correction must bring the labels back onto the true keypoints."""
    from garverse.core.camera import PerspectiveCamera
    from garverse.train.landmark_calibration import make_view
    from garverse.render.cameras import CameraConfig

    r = make_view(81, 11, camera_config=CameraConfig(side_probability=0.0, back_probability=1.0),
                  keep_image=True)
    obs = r["observation"]
    assert obs is not None
    f = r["intrinsics"]
    cam = PerspectiveCamera(f[0], f[1], f[2], f[3], 512, 512, r["world_to_camera"])
    truth = cam.project(r["keypoints_world"])[0][:17]

    def err(o):
        return np.median(np.linalg.norm(o.to_body_keypoints()[0][:17] - truth, axis=1))

    bad = obs if r["status"] == "left_right_swapped" else mirrored(obs)
    fixed = correct_back_view(r["image"], bad)
    assert fixed.left_right_corrected != bad.left_right_corrected
    assert err(fixed) < 0.5 * err(bad)
