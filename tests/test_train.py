"""Training infrastructure and the coarse garment estimator: the generic loop (seeding, learning,
resume, schedule), the estimator's input and heads on hand-built fixtures, the loss against its
decoded reference, and training on the session's mini synthesis (presets, checkpoint reload,
the CLI and its bad-input path)."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from garverse.cli.main import main as cli_main
from garverse.core.categories import category_spec
from garverse.garment.pca import GarmentPCA, fit_pca
from garverse.io.checkpoint import load_checkpoint
from garverse.io.config_dict import dataclass_from_dict
from garverse.io.layout import pca_file
from garverse.io.render_view import read_render_view
from garverse.io.synth_items import read_synth_index
from garverse.models.coarse import (CoarseEstimator, CoarseEstimatorConfig, class_ids_of, coarse_input,
                                    coarse_source, crop_box, load_coarse_estimator, num_parameters, sample_source)
from garverse.train.coarse import (CHECKPOINT_NAME, COARSE_PRESETS, CoarseAugment, build_coarse_estimator,
                                   coarse_loss, prepare_coarse_training, train_coarse, vertex_loss_reference)
from garverse.train.loop import SMOKE, LrSchedule, TrainConfig, batch_indices, train

from conftest import MINI_SYNTH_CATEGORY as CATEGORY

#: float32 round-off of sampled / predicted values.
ATOL = 1e-5
#: float32 round-off of bilinear sampling grids in differently sized windows (~1e-7 x window px x
#: the image's value gradient).
GRID_ATOL = 1e-4
#: A network small enough for many fast steps.
TINY_NET = CoarseEstimatorConfig(input_size=32, widths=(8, 16))


def _fake_pca(category: str, num_vertices: int, num_components: int, seed: int) -> GarmentPCA:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3 * num_vertices, num_components)))
    return GarmentPCA(category, rng.normal(size=(num_vertices, 3)), q.T, np.arange(num_components, 0, -1.0),
                      np.full(num_components, 1.0 / num_components))


def _estimator(pcas: dict, seed: int = 0, config: CoarseEstimatorConfig = TINY_NET) -> CoarseEstimator:
    torch.manual_seed(seed)
    model = CoarseEstimator(config.with_pca_models(pcas))
    model.set_pca_models(pcas, {c: np.linspace(0.5, 1.5, m.num_components) for c, m in pcas.items()})
    return model


def _randomise_heads(model: CoarseEstimator, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for head in model.heads.values():
            head.weight.copy_(torch.randn(head.weight.shape, generator=gen))
            head.bias.copy_(torch.randn(head.bias.shape, generator=gen))


class _FixedSet(torch.utils.data.Dataset):
    """A few fixed (input, class id, target) samples of the coarse batch format."""

    def __init__(self, model: CoarseEstimator, num: int, seed: int):
        gen = torch.Generator().manual_seed(seed)
        size, k = model.config.input_size, model.num_coefficients
        # Per-sample channel offsets over weak noise: samples a pooled feature can tell apart.
        self.x = torch.randn(num, 5, 1, 1, generator=gen) + 0.1 * torch.randn(num, 5, size, size, generator=gen)
        self.alpha = torch.randn(num, k, generator=gen) * model.pca[model.config.categories[0]].coefficient_scale
        self.cid = class_ids_of([model.config.categories[0]] * num)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"input": self.x[i], "class_id": self.cid[i], "alpha": self.alpha[i]}


# --- the estimator's input -------------------------------------------------------------------


def _hand_image():
    """40 x 60 image with R = 4 col, G = 4 row, B = 7; amodal rows 10-19 x cols 20-39, visible its
    top half."""
    rows, cols = np.mgrid[0:40, 0:60]
    rgb = np.stack([4 * cols, 4 * rows, np.full_like(rows, 7)], axis=-1).astype(np.uint8)
    amodal = np.zeros((40, 60), bool)
    amodal[10:20, 20:40] = True
    visible = amodal.copy()
    visible[15:] = False
    return rgb, visible, amodal


def _rgb_value(v):
    return np.asarray(v, dtype=np.float64) * 2.0 / 255.0 - 1.0


def test_coarse_input_hand_checked():
    rgb, visible, amodal = _hand_image()
    box = crop_box(amodal, margin=0.0)
    assert (box.x0, box.y0, box.side) == (20.0, 5.0, 20.0)  # centred on the 20 x 10 box, square
    assert crop_box(amodal, margin=0.25).side == pytest.approx(30.0)

    # size = side: pixel centres land on pixel centres, the crop is a copy of rows 5-24, cols 20-39.
    x = coarse_input(rgb, visible, amodal, 20, margin=0.0).numpy()
    assert x.shape == (5, 20, 20) and x.dtype == np.float32
    np.testing.assert_allclose(x[0], _rgb_value(4 * np.arange(20, 40))[None, :].repeat(20, 0), atol=ATOL)
    np.testing.assert_allclose(x[1], _rgb_value(4 * np.arange(5, 25))[:, None].repeat(20, 1), atol=ATOL)
    np.testing.assert_allclose(x[2], _rgb_value(7), atol=ATOL)
    np.testing.assert_allclose(x[3], visible[5:25, 20:40], atol=ATOL)
    np.testing.assert_allclose(x[4], amodal[5:25, 20:40], atol=ATOL)

    # size = side / 2: 2 x 2 area pooling on the origin-aligned grid; the box's rows start half a
    # pooled pixel off that grid, so rows blend two pooled rows (4 original rows each).
    x = coarse_input(rgb, visible, amodal, 10, margin=0.0).numpy()
    a = np.arange(10)
    np.testing.assert_allclose(x[0], _rgb_value(4 * (20.5 + 2 * a))[None, :].repeat(10, 0), atol=ATOL)
    np.testing.assert_allclose(x[1], _rgb_value(4 * (5.5 + 2 * a))[:, None].repeat(10, 1), atol=ATOL)
    np.testing.assert_allclose(x[4][:, 0], [0, 0, 0.5, 1, 1, 1, 1, 0.5, 0, 0], atol=ATOL)
    np.testing.assert_allclose(x[3][:, 0], [0, 0, 0.5, 1, 0.75, 0.25, 0, 0, 0, 0], atol=ATOL)


def test_coarse_input_outside_the_image_is_zero():
    rgb, _, _ = _hand_image()
    corner = np.zeros((40, 60), bool)
    corner[0:10, 0:10] = True  # box centre (5, 5), side 20 with margin 0.5: x, y in [-5, 15)
    x = coarse_input(rgb, corner, corner, 20, margin=0.5).numpy()
    assert np.all(x[:, :5, :] == 0) and np.all(x[:, :, :5] == 0)  # mid grey, no garment
    np.testing.assert_allclose(x[0, 5:, 5:], _rgb_value(4 * np.arange(0, 15))[None, :].repeat(15, 0), atol=ATOL)
    np.testing.assert_allclose(x[4, 5:15, 5:15], 1.0, atol=ATOL)


def test_coarse_input_rejects_bad_input():
    rgb, visible, amodal = _hand_image()
    with pytest.raises(ValueError, match="empty"):
        coarse_input(rgb, visible, np.zeros_like(amodal), 16)
    with pytest.raises(ValueError, match="uint8"):
        coarse_input(rgb.astype(np.float32), visible, amodal, 16)
    with pytest.raises(ValueError, match="mask_visible"):
        coarse_input(rgb, visible[:, :10], amodal, 16)


def test_source_window_samples_like_the_whole_image():
    """The training set keeps windows of the views; any moved box inside the reach samples as from
    the whole image (up to the grid's float32 round-off), and the un-augmented one is coarse_input."""
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (90, 70, 3), dtype=np.uint8)
    amodal = np.zeros((90, 70), bool)
    amodal[20:70, 15:50] = True
    visible = amodal & (rng.uniform(size=amodal.shape) < 0.8)
    box = crop_box(amodal, 0.1)
    aug = CoarseAugment()
    window = coarse_source(rgb, visible, amodal, box, 24, aug.reach)
    whole = coarse_source(rgb, visible, amodal, box, 24, reach=2.5)  # holds the whole image
    assert window.channels.shape[1] < whole.channels.shape[1]
    for dx, dy, s in [(0, 0, 1), (aug.box_shift, -aug.box_shift, aug.box_scale[1]), (-0.05, 0.05, 0.9)]:
        moved = box.moved(dx, dy, s)
        np.testing.assert_allclose(sample_source(window, moved, 24), sample_source(whole, moved, 24), atol=GRID_ATOL)
    np.testing.assert_allclose(sample_source(window, box, 24), coarse_input(rgb, visible, amodal, 24, 0.1), atol=ATOL)
    assert box.moved(0, 0, 1) == box and box.moved(0.5, 0, 1).x0 == pytest.approx(box.x0 + 0.5 * box.side)


# --- the network -----------------------------------------------------------------------------


@torch.no_grad()
def test_heads_are_selected_by_class_id():
    pcas = {"skirt": _fake_pca("skirt", 10, 3, 0), "pant": _fake_pca("pant", 12, 2, 1)}
    model = _estimator(pcas).eval()
    assert model.config.categories == ("skirt", "pant") and model.num_coefficients == 3
    x = torch.randn(3, 5, 32, 32)
    cid = torch.tensor([1, 4, 1])  # skirt, pant, skirt (docs/conventions.md class ids)
    assert [category_spec(c).class_id for c in ("skirt", "pant")] == [1, 4]
    # Zero-initialised heads predict the mean garment.
    assert torch.all(model(x, cid) == 0)
    np.testing.assert_allclose(model.decode(model(x, cid)[:1], "skirt")[0], pcas["skirt"].mean, atol=ATOL)
    model.heads["skirt"].bias.copy_(torch.tensor([1.0, 2.0, 3.0]))
    model.heads["pant"].bias.copy_(torch.tensor([5.0, 6.0]))
    scale_s, scale_p = np.linspace(0.5, 1.5, 3), np.linspace(0.5, 1.5, 2)
    want = np.array([[1, 2, 3] * scale_s, [*([5, 6] * scale_p), 0], [1, 2, 3] * scale_s])
    np.testing.assert_allclose(model(x, cid), want, atol=ATOL)
    # With random heads a mixed batch equals the samples one by one.
    _randomise_heads(model, 7)
    batch = model(x, cid)
    single = torch.cat([model(x[i:i + 1], cid[i:i + 1]) for i in range(3)])
    np.testing.assert_allclose(batch, single, atol=ATOL)
    assert batch[1, 2] == 0  # pant has 2 components
    with pytest.raises(ValueError, match=r"class ids \[0\] have no head"):
        model(x[:1], torch.tensor([0]))
    # The carried PCA models come back (float32 buffers).
    back = model.pca_models()
    np.testing.assert_allclose(back["pant"].components, pcas["pant"].components, atol=1e-6)
    assert back["pant"].category == "pant"


def test_config_checks():
    with pytest.raises(ValueError, match="class-id order"):
        CoarseEstimatorConfig(categories=("pant", "skirt"), num_vertices=(3, 3), num_components=(2, 2))
    with pytest.raises(ValueError, match="num_components"):
        CoarseEstimatorConfig(num_coefficients=2, categories=("skirt",), num_vertices=(3,), num_components=(3,))
    with pytest.raises(ValueError, match="at least one category"):
        CoarseEstimator(CoarseEstimatorConfig())


def test_vertex_loss_is_the_decoded_per_vertex_l2():
    """coarse_loss's shortcut ||a - a*||^2 / V equals decoding both garments (orthonormal U)."""
    pcas = {"skirt": _fake_pca("skirt", 50, 6, 0), "pant": _fake_pca("pant", 40, 4, 1)}
    model = _estimator(pcas)
    _randomise_heads(model, 1)
    alpha = torch.randn(4, 6)
    alpha[1:3, 4:] = 0  # pants have 4 coefficients
    batch = {"input": torch.randn(4, 5, 32, 32), "class_id": torch.tensor([1, 4, 4, 1]), "alpha": alpha}
    ref = vertex_loss_reference(model, batch)
    torch.testing.assert_close(coarse_loss(model, batch), ref, rtol=1e-4, atol=0.0)
    assert float(coarse_loss(model, batch, coefficient_weight=1.0).detach()) > float(ref.detach())


# --- the loop ----------------------------------------------------------------------------------


def test_lr_schedule():
    cos = LrSchedule("cosine", warmup_steps=4, final_factor=0.1)
    assert cos.factor(0, 100) == pytest.approx(0.2) and cos.factor(4, 100) == pytest.approx(1.0)
    assert cos.factor(99, 100) == pytest.approx(0.1)
    assert all(cos.factor(s, 100) >= cos.factor(s + 1, 100) for s in range(4, 99))
    assert LrSchedule("constant").factor(50, 100) == 1.0


def test_batch_indices_cover_each_epoch_and_resume():
    stream = batch_indices(10, 4, seed=3)
    first = [next(stream) for _ in range(10)]  # 40 draws = 4 epochs
    flat = np.concatenate([b for _, b in first])
    for e in range(4):
        assert sorted(flat[10 * e:10 * (e + 1)]) == list(range(10))
    later = batch_indices(10, 4, seed=3, start_step=6)
    for (e1, b1), (e2, b2) in zip(first[6:], [next(later) for _ in range(4)]):
        assert e1 == e2 and np.array_equal(b1, b2)
    tiny = next(batch_indices(1, 4, seed=0))[1]
    assert list(tiny) == [0, 0, 0, 0]


def _loop_config(steps: int, **kw) -> TrainConfig:
    return dataclasses.replace(SMOKE, steps=steps, batch_size=4, log_every=1, val_every=steps,
                               checkpoint_every=kw.pop("checkpoint_every", steps), learning_rate=1e-2, **kw)


def test_loop_learns_a_tiny_fixed_batch(tmp_path):
    """30 Adam steps on one fixed batch of 4 samples must cut the loss by 4x (it starts at the
    mean garment: every prediction 0)."""
    model = _estimator({"skirt": _fake_pca("skirt", 30, 4, 2)})
    data = _FixedSet(model, 4, seed=5)
    result = train(model, data, data, coarse_loss, _loop_config(30), tmp_path / "run", model.config)
    losses = [h["train_loss"] for h in result.history if "train_loss" in h]
    assert len(losses) == 30 and losses[-1] < 0.25 * losses[0]
    assert np.mean(losses[-5:]) < np.mean(losses[5:10]) < np.mean(losses[:5])
    assert result.final_val_loss < 0.25 * losses[0]  # eval mode agrees (GroupNorm: no batch statistics)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "loss_curve.png", "manifest.json", "model.safetensors", "resume.safetensors"]
    m = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert dataclass_from_dict(TrainConfig, m["config"]) == _loop_config(30)
    assert m["stage"] == "train" and m["result"]["final_train_loss"] == losses[-1]
    with pytest.raises(ValueError, match="not empty"):
        train(model, data, data, coarse_loss, _loop_config(30), tmp_path / "run", model.config)


def test_loop_is_seeded_and_resumes_exactly(tmp_path):
    def run(out, steps, resume=False):
        model = _estimator({"skirt": _fake_pca("skirt", 30, 4, 2)}, seed=1)
        data = _FixedSet(model, 6, seed=5)  # 6 samples, batch 4: batches span epochs
        return train(model, data, None, coarse_loss, _loop_config(steps, checkpoint_every=2), out, model.config,
                     resume=resume)

    full = run(tmp_path / "full", 4)
    again = run(tmp_path / "again", 4)
    run(tmp_path / "split", 2)
    resumed = run(tmp_path / "split", 4, resume=True)
    for other in (again, resumed):
        for (k, a), b in zip(full.model.state_dict().items(), other.model.state_dict().values()):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-6, msg=k)
    assert [h["train_loss"] for h in resumed.history] == pytest.approx([h["train_loss"] for h in full.history])
    with pytest.raises(ValueError, match="nothing to resume"):
        run(tmp_path / "none", 4, resume=True)


# --- on the mini synthesis ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def smoke_run(mini_synth_run, tmp_path_factory):
    root, _ = mini_synth_run
    out = tmp_path_factory.mktemp("coarse") / "smoke"
    config = COARSE_PRESETS["smoke"]
    return root, out, config, train_coarse(root, out, config, command="pytest")


@pytest.mark.slow
def test_smoke_preset_writes_a_loadable_checkpoint(smoke_run):
    root, out, config, result = smoke_run
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"{CHECKPOINT_NAME}.safetensors", "loss_curve.png", "manifest.json", "resume.safetensors"])
    model, loaded_config, pcas = load_coarse_estimator(result.checkpoint)
    assert loaded_config == result.model.config and loaded_config.categories == (CATEGORY,)
    index = read_synth_index(root)
    item = index.read_item("fine", CATEGORY, index.split[CATEGORY].test[0])
    view = read_render_view(index.item_dir("fine", CATEGORY, item.index) / item.views[0])
    x = coarse_input(view.image, view.mask_visible, view.mask_amodal, loaded_config.input_size,
                     loaded_config.crop_margin)[None]
    cid = class_ids_of([CATEGORY])
    with torch.no_grad():
        torch.testing.assert_close(model(x, cid), result.model(x, cid), rtol=0, atol=0)
    synth_pca = GarmentPCA.load(root / pca_file(CATEGORY))
    np.testing.assert_allclose(pcas[CATEGORY].mean, synth_pca.mean, atol=1e-6)
    np.testing.assert_allclose(pcas[CATEGORY].components, synth_pca.components, atol=1e-6)
    _, _, meta = load_checkpoint(result.checkpoint, type(loaded_config))
    assert meta["command"] == "pytest" and meta["data"] == str(root.resolve()) and meta["seed"] == 0
    assert meta["steps"] == config.train.steps and meta["final_train_loss"] == result.final_train_loss
    assert meta["final_val_loss"] == result.final_val_loss and meta["metrics"]["pca_floor_mm"] >= 0
    m = json.loads((out / "manifest.json").read_text())
    assert dataclass_from_dict(TrainConfig, m["config"]) == config.train


@pytest.mark.slow
def test_an_estimator_with_external_pca_decodes_as_the_trained_one(smoke_run, tmp_path):
    """The shipped form (scripts/ship_coarse.py): the network without its PCA means and components,
    which it reads from compact PCA files whose SHA-256 it records; decoding agrees with the trained
    model to the compact files' precision, and a changed or missing PCA file is refused."""
    from garverse.io.checkpoint import CheckpointError, save_checkpoint
    from garverse.models.coarse import file_sha256, strip_pca

    _, _, _, result = smoke_run
    trained = load_coarse_estimator(result.checkpoint)
    state_dict, config, meta = load_checkpoint(result.checkpoint, type(trained.config))
    pca_dir = tmp_path / "pca"
    pca_dir.mkdir()
    trained.pca_models[CATEGORY].save(pca_dir / f"{CATEGORY}.npz", compact=True)
    stripped = strip_pca(state_dict)
    assert f"pca.{CATEGORY}.components" not in stripped and f"pca.{CATEGORY}.coefficient_scale" in stripped
    path = save_checkpoint(tmp_path / "shipped", stripped, config,
                           {**meta, "external_pca": {CATEGORY: file_sha256(pca_dir / f"{CATEGORY}.npz")}})
    assert path.stat().st_size < result.checkpoint.stat().st_size
    shipped = load_coarse_estimator(path, pca_dir=pca_dir)
    x = torch.rand(2, 5, config.input_size, config.input_size) * 2 - 1
    cid = class_ids_of([CATEGORY, CATEGORY])
    with torch.no_grad():
        a, b = trained.model(x, cid), shipped.model(x, cid)
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)  # the network and its scales are unchanged
        d = (trained.model.decode(a, CATEGORY) - shipped.model.decode(b, CATEGORY)).norm(dim=-1).max()
    assert float(d) < 1e-4  # float16 components: ~2^-12 relative, far below 0.1 mm
    with pytest.raises(CheckpointError, match="missing"):
        load_coarse_estimator(path, pca_dir=tmp_path)
    other = trained.pca_models[CATEGORY]
    GarmentPCA(CATEGORY, other.mean + 0.001, other.components, other.singular_values,
               other.explained_variance_ratio).save(pca_dir / f"{CATEGORY}.npz", compact=True)
    with pytest.raises(CheckpointError, match="differs"):
        load_coarse_estimator(path, pca_dir=pca_dir)


def test_compact_pca_files_round_trip_within_their_precision(tmp_path):
    rng = np.random.default_rng(0)
    garments = rng.normal(size=(6, 50, 3)) * 0.05 + np.array([0.0, 0.0, 1.2])
    model = fit_pca(CATEGORY, garments, 4)
    model.save(tmp_path / "full.npz")
    model.save(tmp_path / "compact.npz", compact=True)
    full, compact = GarmentPCA.load(tmp_path / "full.npz"), GarmentPCA.load(tmp_path / "compact.npz")
    assert compact.components.dtype == np.float64 and (tmp_path / "compact.npz").stat().st_size < \
        (tmp_path / "full.npz").stat().st_size
    np.testing.assert_array_equal(full.components, model.components)
    np.testing.assert_array_equal(compact.components, model.compacted().components)
    # float16 keeps 11 significant bits: each entry within 2^-11 of its magnitude (|U_ij| <= 1)
    assert np.all(np.abs(compact.components - model.components) <= np.abs(model.components) * 2.0 ** -11 + 1e-7)
    np.testing.assert_allclose(compact.mean, model.mean, rtol=2.0 ** -23, atol=0)


@pytest.mark.slow
def test_samples_are_coarse_input_and_pca_targets(mini_synth_run):
    root, _ = mini_synth_run
    data = prepare_coarse_training(root, COARSE_PRESETS["smoke"])
    index, pca = data.index, data.pca_models[CATEGORY]
    assert len(data.train_set) == len(index.split[CATEGORY].train) * index.config["renders_per_sample"]
    assert data.val_set.augment.enabled is False and data.train_set.augment.enabled is True
    size, margin = data.model_config.input_size, data.model_config.crop_margin
    for ds in (data.val_set, data.train_set):
        i = 0
        item = index.read_item("fine", CATEGORY, ds.item_indices[i])
        view = read_render_view(index.item_dir("fine", CATEGORY, item.index) / ds.view_dirs[i])
        want = coarse_input(view.image, view.mask_visible, view.mask_amodal, size, margin)
        sample = ds[i]
        if ds is data.val_set:
            torch.testing.assert_close(sample["input"], want, rtol=0, atol=ATOL)
        else:  # augmented: seeded, and not the plain input
            ds.set_epoch(2)
            a, b = ds[i]["input"], ds[i]["input"]
            assert torch.equal(a, b) and not torch.allclose(a, want)
            assert a[:3].abs().max() <= 1 and a[3:].min() >= 0 and a[3:].max() <= 1
        np.testing.assert_allclose(sample["alpha"][:pca.num_components],
                                   pca.encode(item.garment_coarse_tpose.vertices), rtol=1e-5, atol=1e-7)
        assert int(sample["class_id"]) == category_spec(CATEGORY).class_id
    # An untrained estimator predicts the mean garment: its error is the mean-garment reference.
    from garverse.train.coarse import coarse_metrics

    metrics = coarse_metrics(build_coarse_estimator(data, 0).eval(), data.val_set)
    assert metrics["vertex_error_mm"] == pytest.approx(metrics["mean_garment_error_mm"], rel=1e-5)
    assert metrics["pca_floor_mm"] < metrics["mean_garment_error_mm"]


@pytest.mark.slow
@pytest.mark.parametrize("preset", sorted(COARSE_PRESETS))
def test_every_preset_trains_two_steps(preset, mini_synth_run, tmp_path):
    root, _ = mini_synth_run
    config = COARSE_PRESETS[preset]
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, steps=2, show_progress=False))
    result = train_coarse(root, tmp_path / "out", config)
    model, cfg, _ = load_coarse_estimator(result.checkpoint)
    assert cfg.input_size == config.model.input_size and num_parameters(model) > 0
    assert np.isfinite(result.final_train_loss)


@pytest.mark.slow
def test_cli_trains_end_to_end(mini_synth_run, tmp_path, capsys):
    root, _ = mini_synth_run
    out = tmp_path / "cli"
    assert cli_main(["train", "coarse", "--data", str(root), "--out", str(out), "--preset", "smoke",
                     "--steps", "2", "--seed", "4", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["steps"] == 2 and report["checkpoint"] == str(out / f"{CHECKPOINT_NAME}.safetensors")
    _, cfg, meta = load_checkpoint(out / CHECKPOINT_NAME, CoarseEstimatorConfig)
    assert meta["command"] == (f"garverse train coarse --data {root} --out {out} --preset smoke --steps 2 "
                               "--seed 4") and meta["seed"] == 4
    # Resuming to more steps continues the same run.
    assert cli_main(["train", "coarse", "--data", str(root), "--out", str(out), "--preset", "smoke",
                     "--steps", "3", "--seed", "4", "--no-progress", "--resume"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 3


@pytest.mark.slow
def test_cli_bad_input_exits_2_and_writes_nothing(mini_synth_run, tmp_path, capsys):
    root, _ = mini_synth_run

    def fails(data, message, *extra):
        out = tmp_path / "out"
        assert cli_main(["train", "coarse", "--data", str(data), "--out", str(out), "--preset", "smoke",
                         "--no-progress", *extra]) == 2
        assert message in capsys.readouterr().err
        assert not out.exists()

    fails(tmp_path / "missing", "no such synthesis directory")
    fails(root, "steps must be >= 1", "--steps", "0")
    no_pca = tmp_path / "no_pca"
    no_pca.mkdir()
    shutil.copy(root / "manifest.json", no_pca / "manifest.json")
    fails(no_pca, "no PCA model for skirt")
    no_renders = tmp_path / "no_renders"
    shutil.copytree(root, no_renders)
    index = read_synth_index(no_renders)
    shutil.rmtree(index.item_dir("fine", CATEGORY, index.split[CATEGORY].train[0]) / "renders")
    fails(no_renders, "render view listed")
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "manifest.json").write_text(json.dumps({"stage": "synth", "config": {}}))
    fails(unfinished, "incomplete synth manifest")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "note.txt").write_text("keep")
    assert cli_main(["train", "coarse", "--data", str(root), "--out", str(busy), "--preset", "smoke"]) == 2
    assert "not empty" in capsys.readouterr().err and sorted(p.name for p in busy.iterdir()) == ["note.txt"]


def test_cli_presets_are_the_coarse_presets():
    from garverse.cli.train import COARSE_PRESET_NAMES

    assert sorted(COARSE_PRESET_NAMES) == sorted(COARSE_PRESETS)
