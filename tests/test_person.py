"""Person detection + MediaPipe boundary on real photos, and the CLI end to end / on bad input."""

import argparse
import json

import numpy as np
import pytest
from PIL import Image

from conftest import REAL_DIR as REAL, requires_real

pytestmark = requires_real("ryota.png", "ryota_mask.png")


def _ryota():
    from garverse.io.image import load_image

    return load_image(REAL / "ryota.png").rgb


def test_landmarks_in_our_conventions():
    from garverse.vision.person import MP, run_pose

    rgb = _ryota()
    obs = run_pose(rgb)
    gt = np.asarray(Image.open(REAL / "ryota_mask.png").convert("L")) > 127
    # facing the camera: the subject's left shoulder is on the image right, the head is up
    assert obs.landmarks_uv[MP["left_shoulder"], 0] > obs.landmarks_uv[MP["right_shoulder"], 0]
    assert obs.directions_camera[MP["nose"], 1] < obs.directions_camera[MP["left_hip"], 1]
    assert obs.directions_camera[MP["left_shoulder"], 0] > obs.directions_camera[MP["right_shoulder"], 0]
    for name in ("nose", "left_hip", "right_knee", "left_ankle"):
        u, v = obs.landmarks_uv[MP[name]]
        assert gt[int(v), int(u)], name
    from garverse.geometry.iou import mask_iou

    assert mask_iou(obs.mask >= 0.5, gt) > 0.9


def test_two_people_side_by_side_found():
    from garverse.vision.detect import find_people

    rgb = _ryota()
    two = np.concatenate([rgb, rgb[:, ::-1]], axis=1)
    people, _ = find_people(two)
    assert len(people) == 2
    centres = sorted((p.landmark_box[0] + p.landmark_box[2]) / 2 for p in people)
    assert centres[0] < 512 < centres[1]


def _args(photo, out, **kw):
    return argparse.Namespace(photo=str(photo), out=str(out), person=0, person_mask=None, grabcut=False,
                              parser_model=None,
                              garment_mask=None, max_side=None, iterations=kw.get("iterations"))


def test_cli_writes_everything(tmp_path):
    from garverse.cli.body import run
    from garverse.core.body import BodyParams
    from garverse.core.camera import PerspectiveCamera

    out = tmp_path / "ryota"
    assert run(_args(REAL / "ryota.png", out, iterations=25)) == 0
    for name in ("body.ply", "params.json", "camera.json", "masks.png", "overlay.png", "report.json",
                 "person_mask.png", "manifest.json", "masks/upper_visible.png"):
        assert (out / name).is_file(), name
    cam = PerspectiveCamera.from_dict(json.loads((out / "camera.json").read_text()))
    params = BodyParams.from_dict(json.loads((out / "params.json").read_text()))
    report = json.loads((out / "report.json").read_text())
    assert cam.width == 512 and params.pose_rotvec.shape[1:] == (104, 3)
    assert set(report["timings_s"]) >= {"detect_and_pose", "body_fit", "garment_masks", "total"}
    assert report["left_right_corrected"] is False  # a front view
    labels = np.asarray(Image.open(out / "masks.png"))
    assert (labels == 1).sum() > 5000 and (labels == 2).sum() > 5000  # hoodie and trousers


@pytest.mark.parametrize("kind", ["not_image", "truncated", "blank", "no_person"])
def test_cli_bad_input_leaves_nothing(tmp_path, kind):
    from garverse.cli.body import main

    p = tmp_path / "in.png"
    if kind == "not_image":
        p.write_text("not an image")
    elif kind == "truncated":
        Image.open(REAL / "ryota.png").convert("RGB").save(tmp_path / "full.jpg")
        p = tmp_path / "t.jpg"
        p.write_bytes((tmp_path / "full.jpg").read_bytes()[:3000])
    elif kind == "blank":
        Image.fromarray(np.full((300, 300, 3), 200, np.uint8)).save(p)
    else:  # smooth noise: an image, but nobody in it
        rng = np.random.default_rng(0)
        Image.fromarray(rng.integers(0, 255, (300, 300, 3), dtype=np.uint8)).save(p)
    out = tmp_path / "out"
    assert main([str(p), "--out", str(out)]) == 2
    assert not out.exists()
    assert [x.name for x in tmp_path.iterdir() if x.name.startswith(".out")] == []


@pytest.mark.parametrize("pad,flip", [(0.0, True), (0.25, False), (0.25, True)])
def test_padded_and_mirrored_pose_maps_back(pad, flip):
    """The fallback's transforms undone: the same landmarks, the person's own left and right."""
    from garverse.vision.person import MP, run_pose, run_pose_transformed

    rgb = _ryota()
    a, b = run_pose(rgb), run_pose_transformed(rgb, pad, flip)
    seen = a.visibility > 0.5
    err = np.linalg.norm(a.landmarks_uv - b.landmarks_uv, axis=1)[seen]
    assert np.median(err) < 4.0 and err.max() < 15.0
    assert b.landmarks_uv[MP["left_shoulder"], 0] > b.landmarks_uv[MP["right_shoulder"], 0]
    assert b.directions_camera[MP["left_shoulder"], 0] > b.directions_camera[MP["right_shoulder"], 0]
    assert b.mask.shape == rgb.shape[:2]
    from garverse.geometry.iou import mask_iou

    assert mask_iou(a.mask >= 0.5, b.mask >= 0.5) > 0.9


def test_find_people_falls_back_to_transformed_frames(monkeypatch):
    from garverse.vision import detect
    from garverse.vision.person import run_pose_transformed

    rgb = _ryota()
    tried = []

    answering = {(0.25, False), (0.25, True)}

    def some(img, pad=0.0, flip=False):
        tried.append((pad, flip))
        return run_pose_transformed(img, pad, flip) if (pad, flip) in answering else None

    monkeypatch.setattr(detect, "run_pose", lambda *a, **k: None)
    monkeypatch.setattr(detect, "_tracked", lambda *a, **k: None)  # the fallback after tracking
    monkeypatch.setattr(detect, "run_pose_transformed", some)
    people, _ = detect.find_people(rgb)
    assert len(people) == 1 and set(tried) == set(detect.FALLBACK_TRANSFORMS)
    # one reading alone is not confirmed: nobody
    answering = {(0.25, False)}
    with pytest.raises(detect.NoPersonError):
        detect.find_people(rgb)
