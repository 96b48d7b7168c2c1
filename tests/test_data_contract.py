"""The data contract (docs/data_contract.md): typed records written by the real writers and read
back, clear errors naming bad files, configs reloading from their manifests, checkpoints without
pickle. Synthesis outputs are checked on the real mini run in tests/test_synth.py."""

import dataclasses
import json
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import torch

from garverse.core.body import BodyParams
from garverse.core.camera import PerspectiveCamera
from garverse.core.mesh import TriMesh
from garverse.io import layout
from garverse.io.body_output import (BodyOutput, GarmentMaskImages, read_body_output, write_body_output,
                                     write_body_report)
from garverse.io.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from garverse.io.config_dict import ConfigDictError, dataclass_from_dict, dataclass_to_dict
from garverse.io.records import RecordReadError
from garverse.io.synth_items import (DeformationItem, DetailItem, FineItem, FineSources, StyleItem,
                                     read_deformation_item, read_detail_item, read_fine_item, read_style_item,
                                     write_deformation_item, write_detail_item, write_fine_item,
                                     write_style_item)

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


# ------------------------------------------------------------------------------------------------
# small data
# ------------------------------------------------------------------------------------------------

def _mesh(rng, n=7) -> TriMesh:
    """A small fan of triangles with random vertices (any topology will do for I/O)."""
    faces = np.array([[0, i, i + 1] for i in range(1, n - 1)])
    return TriMesh(rng.normal(size=(n, 3)), faces)


def _params(rng, num_bones=5) -> BodyParams:
    return BodyParams(torch.tensor(rng.uniform(size=(1, 6)), dtype=torch.float32),
                      torch.tensor(rng.normal(size=(1, num_bones, 3)), dtype=torch.float32),
                      torch.tensor(rng.normal(size=(1, 3)), dtype=torch.float32))


def _assert_mesh_equal(read: TriMesh, written: TriMesh) -> None:
    """PLY stores float32 vertices: the read mesh is the written one rounded to float32, exactly."""
    assert np.array_equal(read.vertices, written.vertices.astype(np.float32))
    assert np.array_equal(read.faces, written.faces)


def _assert_params_equal(a: BodyParams, b: BodyParams) -> None:
    for name in ("phenotypes", "pose_rotvec", "translation"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


# ------------------------------------------------------------------------------------------------
# synthesis items
# ------------------------------------------------------------------------------------------------

def test_style_and_detail_items_round_trip(tmp_path, rng):
    s = StyleItem("skirt", 3, _mesh(rng), _mesh(rng), {"length": 0.25, "ease": 0.01})
    rec = write_style_item(tmp_path / "s", s, {"seed_entropy": 7})
    assert rec["files"] == layout.STYLE_FILES.as_dict() and rec["seed_entropy"] == 7
    got = read_style_item(tmp_path / "s")
    assert (got.category, got.index, dict(got.style)) == ("skirt", 3, {"length": 0.25, "ease": 0.01})
    _assert_mesh_equal(got.garment, s.garment)
    _assert_mesh_equal(got.program, s.program)

    d = DetailItem("pant", 0, _mesh(rng), _mesh(rng), source_style=2)
    write_detail_item(tmp_path / "d", d)
    got = read_detail_item(tmp_path / "d")
    assert (got.category, got.index, got.source_style) == ("pant", 0, 2)
    _assert_mesh_equal(got.coarse, d.coarse)
    _assert_mesh_equal(got.fine, d.fine)
    # A database's reader refuses another database's item.
    with pytest.raises(RecordReadError, match="item.json: a 'detail' item, expected 'style'"):
        read_style_item(tmp_path / "d")


def test_deformation_and_fine_items_round_trip(tmp_path, rng):
    params = _params(rng)
    dfm = DeformationItem("top", 1, _mesh(rng), _mesh(rng), _mesh(rng, 9), params, "walking", 4)
    rec = write_deformation_item(tmp_path / "f", dfm)
    assert rec["phenotypes"] == params.phenotypes[0].double().tolist()
    got = read_deformation_item(tmp_path / "f")
    assert (got.category, got.index, got.pose_kind, got.source_style) == ("top", 1, "walking", 4)
    for name in ("rest", "posed", "body_posed"):
        _assert_mesh_equal(getattr(got, name), getattr(dfm, name))
    _assert_params_equal(got.body, params)

    # A fine item with two views (written first, as make_fine_item does) and one other garment.
    d = tmp_path / "fine"
    views = (layout.FINE_FILES.view(0), layout.FINE_FILES.view(1))
    for v in views:
        (d / v).mkdir(parents=True)
        (d / v / layout.RENDER_SET_FILES.meta).write_text("{}")
    base = _mesh(rng)
    fine = FineItem("dress", 5, base, base.with_vertices(base.vertices + 1), base.with_vertices(base.vertices * 2),
                    _mesh(rng, 9), params, "sitting", (_mesh(rng, 5),), {"length": 0.5},
                    FineSources((0, 2), (0.25, 0.75), 1, 0), views)
    rec = write_fine_item(d, fine)
    assert rec["files"]["others"] == ["other_0.ply"] and [r["dir"] for r in rec["renders"]] == list(views)
    got = read_fine_item(d)
    assert (got.category, got.index, got.pose_kind, got.views) == ("dress", 5, "sitting", views)
    assert got.sources == fine.sources and dict(got.style) == {"length": 0.5}
    for name in ("garment_posed", "garment_coarse_tpose", "garment_fine_tpose", "body_posed"):
        _assert_mesh_equal(getattr(got, name), getattr(fine, name))
    assert len(got.others) == 1
    _assert_mesh_equal(got.others[0], fine.others[0])
    _assert_params_equal(got.body, params)
    # A view that was listed but never written is refused by the writer.
    with pytest.raises(FileNotFoundError, match="view_02"):
        write_fine_item(tmp_path / "other", dataclasses.replace(fine, views=(layout.FINE_FILES.view(2),)))


def test_item_readers_name_missing_and_corrupt_files(tmp_path, rng):
    m = _mesh(rng)
    write_detail_item(tmp_path / "d", DetailItem("skirt", 0, m, m, 0))
    (tmp_path / "d" / "fine.ply").unlink()
    with pytest.raises(RecordReadError, match="fine.ply"):
        read_detail_item(tmp_path / "d")
    write_detail_item(tmp_path / "d", DetailItem("skirt", 0, m, _mesh(rng, 9), 0))
    with pytest.raises(RecordReadError, match="fine.ply: topology differs from .*coarse.ply"):
        read_detail_item(tmp_path / "d")
    write_deformation_item(tmp_path / "f", DeformationItem("top", 1, m, m, m, _params(rng), "walking", 0))
    (tmp_path / "f" / "body.json").write_text('{"phenotypes": [[0.5]]')
    with pytest.raises(RecordReadError, match="body.json: corrupt"):
        read_deformation_item(tmp_path / "f")
    (tmp_path / "f" / "item.json").unlink()
    with pytest.raises(RecordReadError, match="item.json: file missing"):
        read_deformation_item(tmp_path / "f")


# ------------------------------------------------------------------------------------------------
# body output
# ------------------------------------------------------------------------------------------------

def _body_output(rng, w=40, h=30) -> BodyOutput:
    masks = {n: rng.random((h, w)) > 0.5 for n in layout.GARMENT_MASK_NAMES}
    cam = PerspectiveCamera(55.0, 55.0, w / 2, h / 2, w, h, np.eye(4))
    return BodyOutput(body=_mesh(rng, 11), params=_params(rng), camera=cam, person_mask=rng.random((h, w)) > 0.3,
                      garment_labels=rng.integers(0, 4, (h, w)).astype(np.uint8),
                      garment_masks=GarmentMaskImages(**masks),
                      overlay=rng.integers(0, 256, (h // 2, w // 2, 3)).astype(np.uint8),
                      report={"garment_layout": "upper+lower"})


def test_body_output_round_trip(tmp_path, rng):
    out = _body_output(rng)
    files = write_body_output(tmp_path, out)
    write_body_report(tmp_path, out.report)
    assert files["upper_amodal"] == "masks/upper_amodal.png"
    got = read_body_output(tmp_path)
    _assert_mesh_equal(got.body, out.body)
    _assert_params_equal(got.params, out.params)
    assert got.camera.to_dict() == out.camera.to_dict() and got.size == (40, 30)
    for name in ("person_mask", "garment_labels", "overlay"):
        assert np.array_equal(getattr(got, name), getattr(out, name)), name
    for name, m in out.garment_masks.as_dict().items():
        assert np.array_equal(getattr(got.garment_masks, name), m), name
    assert got.report == out.report


def test_body_output_round_trip_with_parser_garments(tmp_path, rng):
    from garverse.io.body_output import FoundGarment

    out = _body_output(rng)
    h, w = out.person_mask.shape
    garments = tuple(FoundGarment(c, conf, rng.random((h, w)) > 0.5, rng.random((h, w)) > 0.4)
                     for c, conf in (("pant", 0.8), ("coat", 0.61)))
    report = dict(out.report, garments=[{"category": g.category, "confidence": g.confidence} for g in garments])
    out = dataclasses.replace(out, garments=garments, parser_labels=rng.integers(0, 10, (h, w)).astype(np.uint8),
                              parser_colour=rng.integers(0, 256, (h + 5, w, 3)).astype(np.uint8), report=report)
    files = write_body_output(tmp_path, out)
    write_body_report(tmp_path, out.report)
    assert files["coat_amodal"] == "masks/coat_amodal.png" and files["parser_labels"] == "masks/parser_labels.png"
    got = read_body_output(tmp_path)
    assert [(g.category, g.confidence) for g in got.garments] == [("pant", 0.8), ("coat", 0.61)]
    for a, b in zip(got.garments, garments):
        assert np.array_equal(a.visible, b.visible) and np.array_equal(a.amodal, b.amodal)
    assert np.array_equal(got.parser_labels, out.parser_labels)
    (tmp_path / "masks" / "coat_visible.png").unlink()
    with pytest.raises(RecordReadError, match="coat_visible.png: file missing"):
        read_body_output(tmp_path)
    with pytest.raises(ValueError, match="unknown category|not a garment category|category"):
        layout.BODY_OUTPUT_FILES.garment_mask("hat", "visible")


def test_body_output_reader_names_bad_files(tmp_path, rng):
    out = _body_output(rng)
    write_body_output(tmp_path, out)
    with pytest.raises(RecordReadError, match="report.json: file missing"):
        read_body_output(tmp_path)
    write_body_report(tmp_path, out.report)
    (tmp_path / "masks" / "lower_visible.png").write_bytes(b"\x89PNG\r\n")
    with pytest.raises(RecordReadError, match="lower_visible.png: corrupt"):
        read_body_output(tmp_path)
    write_body_output(tmp_path, dataclasses.replace(out, person_mask=out.person_mask[:-1]))
    with pytest.raises(RecordReadError, match="person_mask.png: 40x29 px, camera.json says 40x30"):
        read_body_output(tmp_path)


def test_body_stage_config_reloads_from_its_manifest(tmp_path):
    from garverse.body.fit import FitConfig
    from garverse.io.manifest import read_manifest, write_manifest
    from garverse.recon.body_stage import BodyStageConfig, body_stage_manifest

    cfg = BodyStageConfig(person=1, max_side_px=900, fit=FitConfig(iterations=12, w_silhouette=0.25),
                          landmark_offsets="calibrated")
    write_manifest(tmp_path / "manifest.json", body_stage_manifest(cfg, tmp_path / "photo.png"))
    m = read_manifest(tmp_path / "manifest.json")
    assert m["stage"] == "body" and m["inputs"]["image"].endswith("photo.png")
    assert BodyStageConfig.from_dict(m["config"]) == cfg
    assert BodyStageConfig.from_dict(m["config"]) != BodyStageConfig()
    bad = dict(m["config"], landmark_offsets="learned")
    with pytest.raises(ConfigDictError, match="landmark_offsets: 'learned' is not one of"):
        BodyStageConfig.from_dict(bad)


@pytest.mark.skipif(not (REAL / "ryota.png").is_file(), reason="shared real photos absent")
def test_body_stage_output_reads_back(tmp_path):
    """The real stage's directory reads into a BodyOutput consistent with its report and config."""
    from garverse.body.fit import FitConfig
    from garverse.io.manifest import read_manifest
    from garverse.recon.body_stage import BodyStageConfig, run_body_stage

    cfg = BodyStageConfig(fit=FitConfig(iterations=10, shape_iterations=2))
    report = run_body_stage(REAL / "ryota.png", tmp_path / "out", cfg)
    out = read_body_output(tmp_path / "out")
    assert out.report == json.loads(json.dumps(report))
    assert out.size == tuple(report["original_size"]) == out.person_mask.shape[::-1]
    assert out.params.pose_rotvec.shape[1:] == (104, 3) and out.body.num_vertices == 13718
    # The camera is in original pixels: the fitted body projects onto the person mask.
    uv, z = out.camera.project(out.body.vertices)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < out.size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < out.size[1]) & (z > 0)
    px = np.floor(uv[inside]).astype(int)
    assert inside.mean() > 0.9 and out.person_mask[px[:, 1], px[:, 0]].mean() > 0.8
    labels = out.garment_labels
    assert np.array_equal(labels == 1, out.garment_masks.upper_visible)
    assert BodyStageConfig.from_dict(read_manifest(tmp_path / "out" / "manifest.json")["config"]) == cfg


# ------------------------------------------------------------------------------------------------
# config dicts
# ------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Inner:
    mode: Literal["a", "b"] = "a"
    pair: tuple[float, float] = (0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class _Outer:
    name: str = "x"
    count: int = 1
    inner: _Inner = _Inner()
    weights: tuple[tuple[Literal["a", "b"], float], ...] = (("a", 1.0),)
    limit: float | None = None


def test_dataclass_from_dict_round_trip_and_errors():
    c = _Outer("y", 3, _Inner("b", (0.5, 2.0)), (("b", 0.25), ("a", 3.0)), 7.5)
    d = dataclass_to_dict(c)
    assert d["inner"] == {"mode": "b", "pair": [0.5, 2.0]} and d["weights"] == [["b", 0.25], ["a", 3.0]]
    again = dataclass_from_dict(_Outer, json.loads(json.dumps(d)))
    assert again == c and isinstance(again.inner.pair, tuple) and isinstance(again.weights[0], tuple)
    assert dataclass_from_dict(_Outer, {}) == _Outer()  # missing keys: defaults
    assert dataclass_from_dict(_Outer, {"limit": None, "inner": {"pair": [1, 2]}}).inner.pair == (1.0, 2.0)
    for bad, match in [({"colour": 1}, r"unknown keys \['colour'\]"),
                       ({"inner": {"mode": "c"}}, r"_Outer.inner.mode: 'c' is not one of"),
                       ({"inner": {"pair": [1.0]}}, r"_Outer.inner.pair: expected 2 items"),
                       ({"count": 1.5}, r"_Outer.count: expected an integer"),
                       ({"count": True}, r"_Outer.count: expected an integer"),
                       ({"weights": [["a", "heavy"]]}, r"_Outer.weights\[0\]\[1\]: expected a number")]:
        with pytest.raises(ConfigDictError, match=match):
            dataclass_from_dict(_Outer, bad)


def test_package_configs_round_trip_through_json():
    from garverse.body.fit import FitConfig
    from garverse.body.phenotypes import PhenotypeRanges
    from garverse.render.appearance import AppearanceConfig
    from garverse.recon.reconstruct import ReconstructConfig
    from garverse.render.cameras import CameraConfig
    from garverse.sim.config import PRESETS as SIM_PRESETS
    from garverse.synth.config import PRESETS as SYNTH_PRESETS

    configs = [FitConfig(), AppearanceConfig(pattern_weights=(("dots", 1.0),)), CameraConfig(width=300, height=200),
               PhenotypeRanges(age=(0.5, 0.6)), *SIM_PRESETS.values(), *SYNTH_PRESETS.values(),
               ReconstructConfig()]  # nested: the silhouette fit and its free-form stage
    for c in configs:
        assert dataclass_from_dict(type(c), json.loads(json.dumps(dataclass_to_dict(c)))) == c, type(c).__name__


# ------------------------------------------------------------------------------------------------
# checkpoints
# ------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _NetConfig:
    channels: int = 3
    hidden: int = 4
    activation: Literal["relu", "gelu"] = "relu"
    kernel: tuple[int, int] = (3, 3)


class _Net(torch.nn.Module):
    def __init__(self, cfg: _NetConfig):
        super().__init__()
        self.conv = torch.nn.Conv2d(cfg.channels, cfg.hidden, cfg.kernel)
        self.head = torch.nn.Linear(cfg.hidden, 2)
        self.register_buffer("steps", torch.tensor([5], dtype=torch.int64))

    def forward(self, x):
        return self.head(self.conv(x).mean(dim=(2, 3)))


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = _NetConfig(hidden=6, activation="gelu", kernel=(3, 1))
    net = _Net(cfg)
    path = save_checkpoint(tmp_path / "net", net.state_dict(), cfg, {"epoch": 3, "loss": 0.125})
    assert path == tmp_path / "net.safetensors" and sorted(p.name for p in tmp_path.iterdir()) == ["net.safetensors"]
    state, cfg2, meta = load_checkpoint(path, _NetConfig)
    assert cfg2 == cfg and meta == {"epoch": 3, "loss": 0.125}
    assert state.keys() == net.state_dict().keys()
    for k, v in net.state_dict().items():
        assert state[k].dtype == v.dtype and torch.equal(state[k], v), k
    other = _Net(cfg2)
    other.load_state_dict(state)
    x = torch.randn(2, 3, 8, 8)
    assert torch.equal(other(x), net(x))


def test_checkpoint_loads_without_pickle(tmp_path, monkeypatch):
    cfg = _NetConfig()
    path = save_checkpoint(tmp_path / "net.safetensors", _Net(cfg).state_dict(), cfg, {})

    def no_pickle(*args, **kwargs):
        raise AssertionError("torch.load / pickle used")

    monkeypatch.setattr(torch, "load", no_pickle)
    monkeypatch.setattr("pickle.load", no_pickle)
    monkeypatch.setattr("pickle.loads", no_pickle)
    assert load_checkpoint(path, _NetConfig).config == cfg


def test_checkpoint_damage_gives_clear_errors(tmp_path):
    cfg = _NetConfig()
    path = save_checkpoint(tmp_path / "net", _Net(cfg).state_dict(), cfg, {"epoch": 1})
    blob = path.read_bytes()
    bad = tmp_path / "bad.safetensors"

    bad.write_bytes(blob[:-7])  # truncated tensor data
    with pytest.raises(CheckpointError, match="bad.safetensors: corrupt safetensors file"):
        load_checkpoint(bad, _NetConfig)
    bad.write_bytes(blob[:40])  # truncated header
    with pytest.raises(CheckpointError, match="bad.safetensors: truncated"):
        load_checkpoint(bad, _NetConfig)
    flipped = bytearray(blob)
    flipped[-3] ^= 0x10  # one tensor bit
    bad.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="do not match the checksum"):
        load_checkpoint(bad, _NetConfig)
    # An edited config in the header (same length, so the file stays valid safetensors).
    edited = blob.replace(b'\\"hidden\\": 4', b'\\"hidden\\": 9')
    assert edited != blob and len(edited) == len(blob)
    bad.write_bytes(edited)
    with pytest.raises(CheckpointError, match="do not match the checksum"):
        load_checkpoint(bad, _NetConfig)
    with pytest.raises(CheckpointError, match="holds a .*_NetConfig config, expected .*_Inner"):
        load_checkpoint(path, _Inner)
    with pytest.raises(CheckpointError, match="missing.safetensors: checkpoint not found"):
        load_checkpoint(tmp_path / "missing", _NetConfig)
