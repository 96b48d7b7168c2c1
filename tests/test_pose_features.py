"""The parser's body-part features from MediaPipe's pose network (``vision.pose_features``): the
square framing, the maps on a real photo, their alignment with the parser's crop, training and
parsing with them."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from garverse.vision.parser import PARSER_CLASSES, GarmentParser, ParserConfig

#: A portrait network: the crop is the central 64 of the square's 96 columns.
PORTRAIT = ParserConfig(96, 64, widths=(8, 8, 8, 8, 8), blocks=(1, 1, 1, 1), expansion=2, decoder_width=8,
                        pose_features=True)


def _maps(batch: int, fill: float = 0.0) -> dict[str, torch.Tensor]:
    from garverse.vision.pose_features import POSE_MAPS

    return {k: torch.full((batch, c, n, n), fill) for k, (c, n) in POSE_MAPS.items()}


def test_square_frame_hand_computed():
    from garverse.vision.pose_features import square_frame

    # a 70 x 100 portrait frame centred at x = 45: the square is 100 wide about the same centre
    assert square_frame((10, 20, 80, 120)) == pytest.approx((-5.0, 20.0, 95.0, 120.0))
    assert square_frame((0, 0, 50, 50)) == pytest.approx((0, 0, 50, 50))
    with pytest.raises(ValueError, match="portrait"):
        square_frame((0, 0, 100, 50))
    with pytest.raises(ValueError, match="portrait"):
        ParserConfig(64, 96, pose_features=True)


def test_pose_maps_on_a_real_photo():
    """On the astronaut photo (a person filling the middle of the frame) the maps have their
    documented shapes, repeat exactly, and the person-segmentation channel is higher on her than in
    the top corners (sky)."""
    import cv2
    import skimage.data

    from garverse.vision.pose_features import POSE_MAPS, pose_maps

    rgb = cv2.resize(skimage.data.astronaut(), (320, 320), interpolation=cv2.INTER_AREA)
    a, b = pose_maps(rgb), pose_maps(rgb)
    for k, (c, n) in POSE_MAPS.items():
        assert a[k].shape == (c, n, n) and a[k].dtype == np.float32 and np.isfinite(a[k]).all()
        assert np.allclose(a[k], b[k], atol=1e-5)
    seg = a["s4"][87]
    assert seg[24:56, 24:48].mean() > seg[:8, :8].mean() + 2.0
    with pytest.raises(ValueError, match="square"):
        pose_maps(rgb[:, :200])


def test_parser_reads_only_the_maps_of_its_own_columns():
    """The maps cover the square; the parser keeps the central columns, those of its portrait
    crop: a change in the square's side columns changes nothing, one in the middle does."""
    torch.manual_seed(0)
    net = GarmentParser(PORTRAIT).eval()
    x = torch.randn(1, 3, 96, 64)
    base = _maps(1)
    side, middle = _maps(1), _maps(1)
    for k, m in side.items():
        n = m.shape[-1]
        # the square's 96 px map to n cells; its outer 16 px a side are n / 6 cells (+1 cell of
        # bilinear reach kept clear)
        edge = n // 6 - 1
        m[..., :edge] = 5.0
        m[..., n - edge:] = 5.0
        middle[k][..., n // 2 - 1:n // 2 + 1] = 5.0
    with torch.no_grad():
        y0, ys, ym = net(x, base), net(x, side), net(x, middle)
    assert y0.shape == (1, len(PARSER_CLASSES), 96, 64)
    assert torch.allclose(y0, ys, atol=1e-6)
    assert not torch.allclose(y0, ym, atol=1e-3)
    with pytest.raises(ValueError, match="pose features"):
        net(x)


def test_dataset_crop_is_the_squares_middle(tmp_path):
    """Oracle: without augmentation a pose-feature sample's image and labels are those of the plain
    parser's framing (the square's central columns are the portrait crop)."""
    from conftest import ccp_copy

    from garverse.train.parser import ParserAugment, ParserDataset, load_ccp_split, read_ccp

    imgs, labs = load_ccp_split(read_ccp(ccp_copy(tmp_path / "ccp")), "train")
    off = ParserAugment(enabled=False)
    plain = ParserDataset(imgs, labs, dataclasses.replace(PORTRAIT, pose_features=False), off)[0]
    pose = ParserDataset(imgs, labs, PORTRAIT, off)[0]
    # equal up to OpenCV's fixed-point (1/32 px) sample positions, which round differently at a
    # few columns of the two warps' different offsets
    diff = (plain["image"] - pose["image"]).abs()
    assert float(diff.max()) < 0.1 and float(diff.mean()) < 0.01
    assert torch.equal(plain["labels"], pose["labels"])
    assert pose["pose_s4"].shape == (88, 64, 64) and pose["pose_s16"].shape == (48, 16, 16)
    aug = ParserDataset(imgs, labs, PORTRAIT, ParserAugment(), seed=1)
    a, b = aug[1], aug[1]
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["pose_s8"], b["pose_s8"])


def test_train_and_parse_with_pose_features(tmp_path):
    """``garverse train parser --pose-features`` trains (smoke), records the flag in its command and
    config, and the checkpoint parses a photo (mirror-averaged) into probabilities."""
    from conftest import ccp_copy

    from garverse.vision.parser import load_parser, parse_frame

    data = ccp_copy(tmp_path / "ccp", n_train=6, n_val=3)
    cmd = [sys.executable, "-m", "garverse", "train", "parser", "--data", str(data), "--out", str(tmp_path / "run"),
           "--preset", "smoke", "--pose-features", "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["steps"] == 3
    p = load_parser(tmp_path / "run" / "garment_parser.safetensors")
    assert p.config.pose_features
    from garverse.io.checkpoint import load_checkpoint

    meta = load_checkpoint(tmp_path / "run" / "garment_parser.safetensors", ParserConfig).metadata
    assert "--pose-features" in meta["command"]
    rgb = np.random.default_rng(0).integers(0, 256, (90, 60, 3), dtype=np.uint8)
    prob = parse_frame(p, rgb, (0, 0, 60, 90))
    assert prob.shape == (len(PARSER_CLASSES), 64, 64)
    assert prob.sum(0) == pytest.approx(np.ones((64, 64)), abs=1e-4)
