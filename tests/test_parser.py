"""The garment parser (issue 11): network, framing, training data and loss, reading garments from
probabilities, the trainer's smoke preset, the shipped weights."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import ccp_copy

from garverse.vision.parser import (GARMENT_CLASSES, IGNORE_LABEL, PARSER_CLASSES, GarmentParser, ParserConfig,
                                    crop_affine, person_frame, probabilities_to_image)

SMALL = ParserConfig(64, 64, widths=(8, 8, 8, 8, 8), blocks=(1, 1, 1, 1), expansion=2, decoder_width=8)
C = {c: i for i, c in enumerate(PARSER_CLASSES)}


def test_network_shapes_and_seeded_init():
    torch.manual_seed(0)
    a = GarmentParser(SMALL)
    torch.manual_seed(0)
    b = GarmentParser(SMALL)
    x = torch.randn(2, 3, 64, 96)  # any multiple of 32
    a.eval(), b.eval()
    with torch.no_grad():
        ya, yb = a(x), b(x)
    assert ya.shape == (2, len(PARSER_CLASSES), 64, 96)
    assert torch.allclose(ya, yb)
    with pytest.raises(ValueError, match="multiples of 32"):
        ParserConfig(100, 64)
    with pytest.raises(ValueError, match="one entry more"):
        ParserConfig(widths=(8, 8), blocks=(1, 1))


def test_person_frame_hand_computed():
    # box 100 x 200 px; margin 0.06 x 200 = 12 px each side -> 124 x 224; aspect 10:7 -> width 156.8
    x0, y0, x1, y1 = person_frame((10, 20, 110, 220), 320 / 224)
    assert (y0, y1) == pytest.approx((8.0, 232.0))
    assert (x1 - x0) == pytest.approx(224 * 224 / 320) and (x0 + x1) / 2 == pytest.approx(60.0)
    # a wide box is heightened instead
    x0, y0, x1, y1 = person_frame((0, 0, 400, 100), 2.0, margin=0.0)
    assert (x0, x1) == pytest.approx((0, 400)) and (y1 - y0) == pytest.approx(800)


def test_crop_affine_maps_frame_edges_to_crop_edges():
    """The matrix maps OpenCV pixel indices (centres at integers); the frame is in continuous
    pixels (docs/conventions.md: pixel i spans [i, i + 1)), so its corner (10, 20) is index
    (9.5, 19.5), which must land on the crop's corner, index (-0.5, -0.5)."""
    a = crop_affine((10.0, 20.0, 50.0, 100.0), (160, 80))
    edge = lambda u, v: a @ np.array([u, v, 1.0])  # noqa: E731
    assert edge(9.5, 19.5) == pytest.approx([-0.5, -0.5])
    assert edge(49.5, 99.5) == pytest.approx([79.5, 159.5])


def test_probabilities_back_to_the_image():
    """A crop's one-hot probabilities land back where the crop came from; outside the frame the
    background is certain."""
    import cv2

    h, w = 120, 90
    frame = (20.0, 10.0, 70.0, 110.0)
    truth = np.zeros((h, w), np.uint8)
    truth[40:80, 35:55] = C["top"]
    crop = cv2.warpAffine(truth, crop_affine(frame, (64, 32)), (32, 64), flags=cv2.INTER_NEAREST)
    prob = np.stack([(crop == k).astype(np.float32) for k in range(len(PARSER_CLASSES))])
    back = probabilities_to_image(prob, frame, (w, h))
    assert back.shape == (len(PARSER_CLASSES), h, w)
    lab = back.argmax(0)
    assert (lab[45:75, 38:52] == C["top"]).all()
    assert (lab[:, :15] == 0).all() and (back[0, :, :15] == 1).all()
    inside = np.zeros((h, w), bool)
    inside[12:108, 22:68] = True
    assert back[:, inside].sum(0) == pytest.approx(np.ones(inside.sum()), abs=1e-5)


def test_ccp_label_mapping(tmp_path):
    from garverse.train.parser import ccp_class_lut, read_ccp

    lut = ccp_class_lut(read_ccp(ccp_copy(tmp_path / "ccp")))
    expect = {0: "background", 2: "other", 5: "top", 13: "coat", 14: "dress", 19: "hair", 25: "pant",
              39: "footwear", 41: "skin", 42: "skirt"}
    for lid, cls in expect.items():
        assert lut[lid] == C[cls], (lid, cls)
    assert lut[6] == IGNORE_LABEL  # unclear


def test_ccp_reader_names_bad_input(tmp_path):
    from garverse.train.parser import CCPReadError, read_ccp

    with pytest.raises(CCPReadError, match="not a CCP copy"):
        read_ccp(tmp_path)


def test_dataset_augmentation_is_seeded(tmp_path):
    from garverse.train.parser import ParserAugment, ParserDataset, load_ccp_split, read_ccp

    imgs, labs = load_ccp_split(read_ccp(ccp_copy(tmp_path / "ccp")), "train")
    ds = ParserDataset(imgs, labs, SMALL, ParserAugment(), seed=3)
    a, b = ds[1], ds[1]
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["labels"], b["labels"])
    ds.set_epoch(1)
    assert not torch.equal(ds[1]["image"], a["image"])
    assert a["image"].shape == (3, 64, 64) and a["labels"].dtype == torch.int64
    assert set(np.unique(a["labels"].numpy())) <= set(range(len(PARSER_CLASSES))) | {IGNORE_LABEL}
    # without augmentation the framed labels keep the person's classes, top above trousers
    plain = ParserDataset(imgs, labs, SMALL, ParserAugment(enabled=False))[0]["labels"].numpy()
    rows_top = np.nonzero((plain == C["top"]).any(1))[0]
    rows_pant = np.nonzero((plain == C["pant"]).any(1))[0]
    assert rows_top.max() < rows_pant.min() + 2


def test_confusion_and_iou_hand_computed():
    from garverse.train.parser import confusion, iou_from_confusion

    target = np.array([[C["top"], C["top"], C["pant"], IGNORE_LABEL]])
    pred = np.array([[C["top"], C["pant"], C["pant"], C["skirt"]]])
    conf = confusion(pred, target)
    assert conf.sum() == 3  # the ignored pixel is not counted
    m = iou_from_confusion(conf)
    assert m["iou_top"] == pytest.approx(1 / 2) and m["iou_pant"] == pytest.approx(1 / 2)
    assert "iou_skirt" not in m and m["miou_garments"] == pytest.approx(0.5)
    assert m["iou_garment_union"] == pytest.approx(1.0)  # every garment pixel is some garment


def test_loss_is_small_for_right_logits_and_ignores_unclear():
    from garverse.train.parser import parser_loss

    target = torch.full((1, 32, 32), C["top"])
    target[0, :, :16] = C["background"]
    target[0, :4] = IGNORE_LABEL

    class Fixed(torch.nn.Module):
        def __init__(self, logits):
            super().__init__()
            self.logits = logits

        def logits_and_presence(self, x, pose=None):
            return self.logits, None

    good = torch.nn.functional.one_hot(target.clamp_max(9), 10).permute(0, 3, 1, 2).float() * 30
    bad = torch.roll(good, 1, dims=1)
    w = torch.ones(10)
    batch = {"image": torch.zeros(1, 3, 32, 32), "labels": target}
    assert float(parser_loss(Fixed(good), batch, w, 0.5)) < 1e-3
    assert float(parser_loss(Fixed(bad), batch, w, 0.5)) > 10
    # what the logits say on ignored pixels does not matter
    good2 = good.clone()
    good2[:, :, :4] = bad[:, :, :4]
    assert float(parser_loss(Fixed(good2), batch, w, 0.5)) == pytest.approx(float(parser_loss(Fixed(good), batch, w, 0.5)), abs=1e-5)


def _probs(labels: np.ndarray, p: float = 0.9) -> np.ndarray:
    k = len(PARSER_CLASSES)
    prob = np.full((k, *labels.shape), (1 - p) / (k - 1), np.float32)
    for c in range(k):
        prob[c][labels == c] = p
    return prob


def test_read_garments_layers_merges_and_keeps_one_person():
    from garverse.vision.parsed_masks import read_garments

    lab = np.zeros((100, 80), np.uint8)
    lab[10:45, 20:50] = C["top"]
    lab[45:90, 22:48] = C["pant"]
    lab[60:66, 30:34] = C["skirt"]        # a few "skirt" pixels inside the trousers: merged
    lab[20:60, 60:75] = C["coat"]         # someone else's coat, outside this person's mask
    lab[5:10, 28:40] = C["hair"]
    lab[14:18, 46:50] = C["dress"]        # a dress too small to count: its pixels re-read as top
    person = np.zeros_like(lab, bool)
    person[5:92, 15:55] = True
    torso = np.zeros_like(person)
    torso[12:50, 24:46] = True
    prob = _probs(lab)
    prob[C["top"], 14:18, 46:50] = 0.3  # the dress pixels' second choice
    res = read_garments(prob, person, torso_mask_body=torso)
    assert [g.category for g in res.garments] == ["pant", "top"]  # inner first
    pant, top = res.garments
    assert pant.evidence["merged"] == ["skirt"] and pant.visible[62, 31]
    assert top.confidence == pytest.approx(0.9, abs=0.01)
    assert res.labels[15, 47] == C["top"] and top.visible[15, 47]  # second choice of the dropped dress
    assert not res.person[30, 65] and (res.labels[20:60, 60:75] == 0).all()
    assert np.array_equal(top.amodal, top.visible | (torso & (np.arange(100)[:, None] < 45) & (np.arange(100)[:, None] >= 10)))
    assert np.array_equal(pant.amodal, pant.visible)  # no lower-body mask given


def test_read_garments_drops_stray_pixels():
    from garverse.vision.parsed_masks import PRESENCE_MIN_FRACTION, read_garments

    lab = np.zeros((100, 100), np.uint8)
    lab[10:90, 30:70] = C["dress"]
    lab[50:51, 30:34] = C["coat"]  # 4 px << PRESENCE_MIN_FRACTION of the person
    res = read_garments(_probs(lab), lab > 0)
    assert [g.category for g in res.garments] == ["dress"]
    assert 4 < PRESENCE_MIN_FRACTION * (lab > 0).sum()


def test_masks_from_parsed_regions_and_lookup():
    from garverse.vision.parsed_masks import masks_from_parsed, read_garments

    lab = np.zeros((60, 40), np.uint8)
    lab[5:30, 10:30] = C["coat"]
    lab[12:28, 17:23] = C["top"]
    lab[30:55, 12:28] = C["skirt"]
    m = masks_from_parsed(read_garments(_probs(lab), lab > 0))
    assert m.layout == "skirt+top+coat" and m.source == "parser"
    assert np.array_equal(m.full_visible, lab == C["coat"]) and np.array_equal(m.upper_visible, lab == C["top"])
    assert np.array_equal(m.for_category("skirt", "lower")[0], lab == C["skirt"])
    assert not m.for_category("dress", "full")[0][lab == C["skirt"]].any()
    img = m.label_image()
    assert img[20, 20] == 1 and img[40, 20] == 2 and img[6, 11] == 3


def test_train_parser_smoke_cli(tmp_path):
    """``garverse train parser --preset smoke`` trains, writes a checkpoint that loads without
    pickle and parses a photo; a second run in the same directory is refused."""
    from garverse.vision.parser import load_parser, parse_frame

    data = ccp_copy(tmp_path / "ccp", n_train=6, n_val=3)
    cmd = [sys.executable, "-m", "garverse", "train", "parser", "--data", str(data), "--out", str(tmp_path / "run"),
           "--preset", "smoke", "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["steps"] == 3 and np.isfinite(out["final_val_loss"])
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["data_counts"]["train_photos"] == 6
    p = load_parser(tmp_path / "run" / "garment_parser.safetensors")
    prob = parse_frame(p, np.zeros((48, 32, 3), np.uint8), (0, 0, 32, 48))
    assert prob.shape == (len(PARSER_CLASSES), 64, 64) and prob.sum(0) == pytest.approx(np.ones((64, 64)), abs=1e-4)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "not empty" in again.stderr


def test_load_parser_names_bad_file(tmp_path):
    from garverse.io.checkpoint import CheckpointError
    from garverse.vision.parser import load_parser

    with pytest.raises(CheckpointError, match="not found"):
        load_parser(tmp_path / "nothing.safetensors")


def test_garment_classes_are_categories():
    from garverse.core.categories import CATEGORIES

    assert set(GARMENT_CLASSES) == set(CATEGORIES)


def test_shipped_parser_on_a_real_photo(tmp_path):
    """ryota.png (a grey hoodie over black trousers, full body): the shipped parser, through
    ``garverse body``, finds a top above a pair of trousers inside the person, and the output
    directory reads back with the garments' masks and the label map."""
    from conftest import real_photo

    from garverse.io.body_output import read_body_output
    from garverse.recon.body_stage import BodyStageConfig, run_body_stage

    photo = real_photo("ryota.png")
    report = run_body_stage(photo, tmp_path / "out", BodyStageConfig())
    assert [g["category"] for g in report["garments"]] == ["pant", "top"]
    assert all(g["confidence"] > 0.5 for g in report["garments"])
    assert report["parser"]["classes"] == list(PARSER_CLASSES) and report["garment_mask_source"] == "parser"
    out = read_body_output(tmp_path / "out")
    pant, top = out.garments
    rows = lambda m: np.nonzero(m.any(1))[0]  # noqa: E731
    assert np.median(rows(top.visible)) < np.median(rows(pant.visible))
    assert not (top.visible & pant.visible).any()
    person = out.person_mask
    # the grey hoodie on black lies in the person mask; the black trousers on black spill, but no
    # garment leaves the person's mask grown by PERSON_MASK_MARGIN
    assert (top.visible & person).sum() > 0.9 * top.visible.sum()
    from garverse.vision.parsed_masks import PERSON_MASK_MARGIN, _dilate

    grown = _dilate(person, PERSON_MASK_MARGIN + 0.005)  # + the resampling to original pixels
    for g in out.garments:
        assert not (g.visible & ~grown).any()
        assert (g.amodal | g.visible).sum() == g.amodal.sum()  # amodal contains visible
    assert out.parser_labels.shape == person.shape
    assert not (top.visible & (out.parser_labels != C["top"])).any()


def test_garverse_body_grabcut_flag_keeps_the_earlier_masks(tmp_path):
    from conftest import real_photo

    from garverse.recon.body_stage import BodyStageConfig, run_body_stage

    report = run_body_stage(real_photo("ryota.png"), tmp_path / "out", BodyStageConfig(garment_masks="grabcut"))
    assert report["garment_mask_source"] == "auto" and report["garments"] == []
    assert "parser" not in report and not (tmp_path / "out" / "masks" / "parser_labels.png").exists()


def test_dropping_a_garment_does_not_cascade():
    """A low-confidence coat over much of a top is dropped and its pixels re-read as the top; the
    top keeps the confidence of its own pixels (it is not dropped in turn)."""
    from garverse.vision.parsed_masks import MIN_CONFIDENCE, read_garments

    lab = np.zeros((100, 60), np.uint8)
    lab[10:50, 10:50] = C["top"]
    lab[20:50, 10:50] = C["coat"]
    prob = _probs(lab)
    prob[:, 20:50, 10:50] = 0.02
    prob[C["coat"], 20:50, 10:50] = MIN_CONFIDENCE - 0.1
    prob[C["top"], 20:50, 10:50] = MIN_CONFIDENCE - 0.2
    res = read_garments(prob, lab > 0)
    assert [g.category for g in res.garments] == ["top"]
    top = res.garments[0]
    assert top.confidence == pytest.approx(0.9) and top.visible[10:50, 10:50].all()


def test_cut_and_hidden_head_augmentation():
    from garverse.train.parser import ParserAugment, cut_or_hide, labelled_box
    from garverse.vision.parser import IGNORE_LABEL, PAD_RGB

    rgb = np.full((200, 100, 3), 200, np.uint8)
    labels = np.zeros((200, 100), np.uint8)
    labels[20:180, 40:60] = 3  # a person 160 rows tall
    box = labelled_box(labels)
    never = ParserAugment()
    out_rgb, out_lab, out_box = cut_or_hide(rgb, labels, box, never, np.random.default_rng(0))
    assert out_box == box and (out_rgb == rgb).all() and (out_lab == labels).all()
    cut = ParserAugment(cut_head_prob=1.0, cut_head_at=(0.25, 0.25))  # the cut 40 rows below the top
    frames = set()
    for seed in range(12):
        r, lab, b = cut_or_hide(rgb, labels, box, cut, np.random.default_rng(seed))
        assert (r[:60] == PAD_RGB).all() and (r[60:] == 200).all()
        assert (lab[:60] == 0).all() and (lab[60:] == labels[60:]).all()
        frames.add(b)
        assert (rgb[:60] == 200).all()  # the input is not modified
    assert frames == {box, (40.0, 60.0, 60.0, 180.0)}  # the whole person's frame, or what is left
    hide = ParserAugment(hide_face_prob=1.0, hide_face_at=(0.0, 0.1))
    r, lab, b = cut_or_hide(rgb, labels, box, hide, np.random.default_rng(0))
    hidden = lab == IGNORE_LABEL
    rows = np.nonzero(hidden.any(1))[0]
    assert b == box and rows.min() == 20 and rows.max() < 20 + 16 and (r[hidden] == 60).all()
    assert (np.nonzero(hidden.any(0))[0] == np.arange(40, 60)).all()  # as wide as the head


def test_presence_targets_hand_computed():
    """A class is present when it covers >= 1 % of the crop's person pixels (not background, not
    ignored); background when any pixel is background."""
    from garverse.train.parser import presence_targets

    lab = torch.zeros(2, 10, 100, dtype=torch.long)
    lab[0, :5] = C["top"]                      # 500 person pixels
    lab[0, 5, :5] = C["pant"]                  # 5 of 505: 0.99 % -> absent
    lab[0, 6, :6] = C["hair"]                  # 6 of 511: 1.17 % -> present
    lab[0, 7] = IGNORE_LABEL                   # ignored: counts for nothing
    lab[1] = C["dress"]                        # no background at all
    t = presence_targets(lab)
    assert t.shape == (2, len(PARSER_CLASSES))
    want0 = {C["background"], C["top"], C["hair"]}
    assert {i for i in range(len(PARSER_CLASSES)) if t[0, i] > 0.5} == want0
    assert {i for i in range(len(PARSER_CLASSES)) if t[1, i] > 0.5} == {C["dress"]}


def test_image_head_network_and_loss():
    """With ``image_head`` the parser gives (B, C) presence logits beside the pixel logits (forward =
    the pixel logits); the presence loss is part of the training loss and pushes the presence
    logits towards the crop's classes."""
    from garverse.train.parser import parser_loss, parser_outputs, presence_targets

    cfg = dataclasses.replace(SMALL, image_head=True)
    torch.manual_seed(0)
    net = GarmentParser(cfg).eval()
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        logits, presence = net.logits_and_presence(x)
        assert torch.allclose(net(x), logits)
    assert logits.shape == (2, len(PARSER_CLASSES), 64, 64) and presence.shape == (2, len(PARSER_CLASSES))
    assert GarmentParser(SMALL).logits_and_presence(x)[1] is None
    # a few steps on one batch: the presence loss falls, and weighs in the total
    target = torch.full((2, 64, 64), C["background"])
    target[0, 10:40, 20:44] = C["coat"]
    target[1, 30:60, 16:48] = C["pant"]
    batch = {"image": x, "labels": target}
    w = torch.ones(len(PARSER_CLASSES))
    net.train()
    with torch.no_grad():
        assert float(parser_loss(net, batch, w, 0.5, 1.0)) > float(parser_loss(net, batch, w, 0.5, 0.0))
    opt = torch.optim.Adam(net.parameters(), 1e-2)
    want = presence_targets(target)
    bce = []
    for _ in range(30):
        opt.zero_grad()
        loss = parser_loss(net, batch, w, 0.5, 1.0)
        loss.backward()
        opt.step()
        with torch.no_grad():
            bce.append(float(torch.nn.functional.binary_cross_entropy_with_logits(parser_outputs(net, batch)[1], want)))
    assert bce[-1] < 0.5 * bce[0]


def test_presence_weighted_hand_computed():
    """p'_c = p_c q_c^a / sum_k p_k q_k^a over the garment classes (q = 1 elsewhere): a pixel split
    between top and coat goes to the class the whole crop is sure of; a = 0 changes nothing."""
    from garverse.vision.parsed_masks import presence_weighted

    prob = np.zeros((len(PARSER_CLASSES), 1, 2), np.float32)
    prob[C["top"], 0, 0], prob[C["coat"], 0, 0], prob[C["skin"], 0, 0] = 0.4, 0.5, 0.1
    prob[C["background"], 0, 1] = 1.0
    q = np.full(len(PARSER_CLASSES), 0.5, np.float32)
    q[C["top"]], q[C["coat"]] = 0.9, 0.1
    out = presence_weighted(prob, q, 1.0)
    z = 0.4 * 0.9 + 0.5 * 0.1 + 0.1
    assert out[C["top"], 0, 0] == pytest.approx(0.36 / z)
    assert out[C["coat"], 0, 0] == pytest.approx(0.05 / z)
    assert out[C["skin"], 0, 0] == pytest.approx(0.1 / z)
    assert out[:, 0, 1] == pytest.approx(prob[:, 0, 1])
    assert out.sum(0) == pytest.approx(np.ones((1, 2)))
    assert presence_weighted(prob, q, 0.0) == pytest.approx(prob)


def test_parser_ensemble_averages_probabilities():
    """``ensemble_parsers`` reads the mean of its members' class probabilities (and of the presence
    logits of those with the image-level head); one parser is itself; input sizes must agree."""
    from garverse.vision.parser import LoadedParser, ensemble_parsers, parse_frame_and_presence

    torch.manual_seed(0)
    a = LoadedParser(GarmentParser(SMALL).eval(), SMALL)
    head = dataclasses.replace(SMALL, image_head=True)
    b = LoadedParser(GarmentParser(head).eval(), head)
    rgb = np.random.default_rng(0).integers(0, 255, (50, 40, 3), dtype=np.uint8)
    frame = (0.0, 0.0, 40.0, 50.0)
    pa, qa = parse_frame_and_presence(a, rgb, frame)
    pb, qb = parse_frame_and_presence(b, rgb, frame)
    assert qa is None and qb.shape == (len(PARSER_CLASSES),)
    ens = ensemble_parsers([a, b])
    assert ens.config.image_head
    pe, qe = parse_frame_and_presence(ens, rgb, frame)
    assert pe == pytest.approx(0.5 * (pa + pb), abs=1e-5)
    assert qe == pytest.approx(qb, abs=1e-5)  # only b has the head
    assert ensemble_parsers([a]) is a
    other = dataclasses.replace(SMALL, input_height=96)
    with pytest.raises(ValueError, match="input size"):
        ensemble_parsers([a, LoadedParser(GarmentParser(other).eval(), other)])


def test_train_parser_input_size_flag(tmp_path):
    """``--input-size HxW`` sets the network's input; a size that is not HxW or not multiples of 32
    exits 2 with a message, writing nothing."""
    from garverse.vision.parser import load_parser

    data = ccp_copy(tmp_path / "ccp", n_train=6, n_val=3)
    base = [sys.executable, "-m", "garverse", "train", "parser", "--data", str(data), "--preset", "smoke",
            "--no-progress"]
    for bad, words in (("abc", "give HxW"), ("100x64", "multiples of 32")):
        r = subprocess.run(base + ["--out", str(tmp_path / "bad"), "--input-size", bad], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 2 and words in r.stderr
        assert not (tmp_path / "bad").exists()
    r = subprocess.run(base + ["--out", str(tmp_path / "run"), "--input-size", "96x64", "--image-head"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    from garverse.io.checkpoint import load_module
    from garverse.vision.parser import ParserConfig as PC

    cfg = load_parser(tmp_path / "run" / "garment_parser.safetensors").config
    assert (cfg.input_height, cfg.input_width, cfg.image_head) == (96, 64, True)
    meta = load_module(tmp_path / "run" / "garment_parser.safetensors", PC, GarmentParser)[2]
    assert "--input-size 96x64" in json.dumps(meta) and "--image-head" in json.dumps(meta)
