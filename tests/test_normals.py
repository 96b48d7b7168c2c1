"""The garment normal estimator (issue 9): output conventions, the angular error, the loss's
oracle values, input/target alignment on a render view, and the smoke training run."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from garverse.cli.main import main as cli_main
from garverse.io.render_view import read_render_view
from garverse.io.synth_items import read_synth_index
from garverse.models.coarse import coarse_input, crop_box
from garverse.models.normals import (NormalEstimator, NormalEstimatorConfig, angular_error_deg,
                                     load_normal_estimator)
from garverse.train.normals import (NORMAL_PRESETS, NormalTrainConfig, load_normal_dataset, mirror_normal_sample,
                                    normal_loss, normal_metrics,
                                    train_normals)

TINY = NORMAL_PRESETS["smoke"].model


def test_outputs_are_unit_normals_with_the_layer_signs():
    torch.manual_seed(0)
    out = NormalEstimator(TINY)(torch.randn(2, 5, 64, 64))
    assert out.shape == (2, 6, 64, 64)
    for k in (0, 3):
        torch.testing.assert_close(out[:, k:k + 3].norm(dim=1), torch.ones(2, 64, 64), atol=1e-5, rtol=0)
    assert (out[:, 2] < 0).all() and (out[:, 5] > 0).all()  # front faces the camera, back faces away


def test_angular_error_hand_computed():
    a = torch.tensor([[1.0, 0.0, 0.0]]).T[None, :, :, None]  # (1, 3, 1, 1)
    b = torch.tensor([[1.0, 1.0, 0.0]]).T[None, :, :, None]
    assert angular_error_deg(a, b).item() == pytest.approx(45.0, abs=1e-4)
    assert angular_error_deg(a, -a).item() == pytest.approx(180.0, abs=1e-3)


class _Fixed(torch.nn.Module):
    """A 'model' that returns a fixed prediction (an oracle for the loss)."""

    def __init__(self, pred):
        super().__init__()
        self.pred = pred

    def forward(self, x):
        return self.pred


def test_loss_is_zero_for_the_truth_and_known_for_a_rotation():
    n = torch.zeros(1, 7, 4, 4)
    n[:, 2], n[:, 5], n[:, 6] = -1.0, 1.0, 1.0  # front faces the camera, back away, all garment
    batch = {"input": torch.zeros(1, 5, 4, 4), "target": n}
    assert normal_loss(_Fixed(n[:, :6]), batch).item() == pytest.approx(0.0, abs=1e-7)
    # Both layers rotated by 90 degrees: (1 - cos) = 1 and L1 = |1| + |1| = 2 per layer.
    rotated = torch.zeros(1, 6, 4, 4)
    rotated[:, 0], rotated[:, 3] = 1.0, 1.0
    assert normal_loss(_Fixed(rotated), batch).item() == pytest.approx(2 * (1 + 2), abs=1e-5)
    # Pixels off the garment (weight 0) do not count.
    n_off = n.clone()
    n_off[:, 6] = 0.0
    n_off[:, 6, 0, 0] = 1.0
    pred = n[:, :6].clone()
    pred[:, :, 1:, :] = rotated[:, :, 1:, :]
    assert normal_loss(_Fixed(pred), {"input": batch["input"], "target": n_off}).item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.slow
def test_samples_line_up_with_the_view(mini_synth_run):
    root, _ = mini_synth_run
    index = read_synth_index(root)
    cfg = dataclasses.replace(TINY, input_size=64)
    ds = load_normal_dataset(index, "test", cfg, dataclasses.replace(NORMAL_PRESETS["smoke"].augment, enabled=False), 0)
    assert len(ds) >= 1
    cat, item, view_dir = ds.names[0].split("/", 2)
    view = read_render_view(index.item_dir("fine", cat, int(item)) / view_dir)
    sample = ds[0]
    # The input is exactly the coarse estimator's input.
    torch.testing.assert_close(sample["input"], coarse_input(view.image, view.mask_visible, view.mask_amodal, 64,
                                                             cfg.crop_margin))
    # The weight channel is the amodal mask cropped the same way (the input's amodal channel).
    torch.testing.assert_close(sample["target"][6], sample["input"][4])
    # Inside the garment the target normals are unit and signed as the layers are.
    full = sample["target"][6] >= 0.999
    assert full.any()
    front, back = sample["target"][0:3][:, full], sample["target"][3:6][:, full]
    assert (front[2] <= 1e-6).float().mean() > 0.9 and (back[2] >= -1e-6).float().mean() > 0.9
    box = crop_box(view.mask_amodal, cfg.crop_margin)
    assert math.isfinite(box.side)


def test_mirror_flips_every_channel_and_negates_the_normals_x():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(5, 3, 4, generator=g), torch.rand(7, 3, 4, generator=g)
    mx, my = mirror_normal_sample(x, y)
    # hand-computed: column j of the mirror is column 3 - j of the original
    for j in range(4):
        torch.testing.assert_close(mx[:, :, j], x[:, :, 3 - j])
        torch.testing.assert_close(my[[1, 2, 4, 5, 6], :, j], y[[1, 2, 4, 5, 6], :, 3 - j])
        torch.testing.assert_close(my[[0, 3], :, j], -y[[0, 3], :, 3 - j])
    # an involution, and the inputs are left as they were
    back = mirror_normal_sample(mx, my)
    torch.testing.assert_close(back[0], x)
    torch.testing.assert_close(back[1], y)
    # the normals stay unit: a mirror is a reflection
    n = torch.nn.functional.normalize(y[0:3], dim=0)
    torch.testing.assert_close(mirror_normal_sample(x, torch.cat([n, y[3:]]))[1][0:3].norm(dim=0),
                               torch.ones(3, 4))
    with pytest.raises(ValueError, match="mirror_probability"):
        NormalTrainConfig(mirror_probability=1.5)


@pytest.mark.slow
def test_training_samples_are_mirrored_with_their_probability(mini_synth_run):
    root, _ = mini_synth_run
    index = read_synth_index(root)
    cfg = dataclasses.replace(TINY, input_size=64)
    # augmentation that changes nothing but the mirror
    still = dataclasses.replace(NORMAL_PRESETS["smoke"].augment, box_shift=0.0, box_scale=(1.0, 1.0),
                                brightness=(1.0, 1.0), contrast=(1.0, 1.0), saturation=(1.0, 1.0),
                                noise_std=0.0, mask_morph_prob=0.0)
    plain = load_normal_dataset(index, "train", cfg, still, 0, mirror_probability=0.0)
    always = load_normal_dataset(index, "train", cfg, still, 0, mirror_probability=1.0)
    assert len(plain) >= 1
    for i in range(min(len(plain), 3)):
        a, b = plain[i], always[i]
        mx, my = mirror_normal_sample(a["input"], a["target"])
        torch.testing.assert_close(b["input"], mx)
        torch.testing.assert_close(b["target"], my)
    # validation (augmentation off) is never mirrored
    val = load_normal_dataset(index, "train", cfg, dataclasses.replace(still, enabled=False), 0, mirror_probability=1.0)
    torch.testing.assert_close(val[0]["target"], plain[0]["target"])


@pytest.mark.slow
def test_smoke_training_writes_a_loadable_checkpoint(mini_synth_run, tmp_path):
    root, _ = mini_synth_run
    result = train_normals(root, tmp_path / "run", NORMAL_PRESETS["smoke"], command="test")
    loaded = load_normal_estimator(result.checkpoint)
    assert loaded.config == NORMAL_PRESETS["smoke"].model and loaded.metadata["command"] == "test"
    for k in ("front_angle_deg", "back_angle_deg", "front_constant_angle_deg"):
        assert 0.0 <= result.metrics[k] <= 180.0
    m = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert m["result"]["metrics"] == result.metrics
    # The metric is a real one: a perfect oracle scores 0 degrees.
    ds = load_normal_dataset(read_synth_index(root), "test", loaded.config,
                             dataclasses.replace(NORMAL_PRESETS["smoke"].augment, enabled=False), 0)

    class Oracle(torch.nn.Module):
        def forward(self, x):
            idx = [int(i) for i in self.current]
            return torch.stack([torch.nn.functional.normalize(ds[i]["target"][k:k + 3], dim=0, eps=1e-9)
                                for i in idx for k in (0, 3)]).reshape(len(idx), 6, *x.shape[-2:])

    oracle = Oracle()
    oracle.current = list(range(len(ds)))
    assert normal_metrics(oracle, ds, batch_size=len(ds))["front_angle_deg"] == pytest.approx(0.0, abs=0.05)


@pytest.mark.slow
def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    rc = cli_main(["train", "normals", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                   "--preset", "smoke", "--no-progress"])
    assert rc == 2 and "no such synthesis directory" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_mirror_out_of_range_exits_2_and_writes_nothing(tmp_path, capsys):
    for model in ("normals", "implicit"):
        rc = cli_main(["train", model, "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--preset", "smoke",
                       "--mirror", "2", "--no-progress"])
        assert rc == 2 and "mirror_probability must be in [0, 1]" in capsys.readouterr().err
        assert not (tmp_path / "o").exists()
