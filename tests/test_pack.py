"""Packed LOD databases (``io.lod_pack``, ``synth.pack``): the offset coding's error bound and its
failure modes, and a synthesis that unpacks a packed mini run instead of simulating and composes
the same fine samples."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from garverse.cli.main import main as cli_main
from garverse.io.lod_pack import QUANTUM_M, PackError, decode_offsets, encode_offsets
from garverse.io.mesh_io import read_mesh
from garverse.io.synth_items import read_synth_index
from garverse.synth.pack import PACKED_DATABASES, open_pack, pack_databases
from garverse.synth.runner import run_synth

from conftest import MINI_SYNTH_CATEGORY as CATEGORY, mini_synth_config

CONFIG = mini_synth_config()


def test_offsets_round_trip_within_half_a_quantum(rng):
    ref = rng.normal(size=(500, 3))
    v = ref + rng.normal(scale=0.2, size=(500, 3))
    out = decode_offsets(encode_offsets(v, ref), ref)
    assert np.abs(out - v).max() <= QUANTUM_M / 2 + 1e-12
    # A hand-computed case: 0.12 mm and -0.03 mm offsets at a 0.05 mm quantum are 2 and -1 steps.
    ref2 = np.zeros((2, 3))
    v2 = np.array([[1.2e-4, 0.0, 0.0], [-3e-5, 0.0, 5e-5]])
    np.testing.assert_allclose(decode_offsets(encode_offsets(v2, ref2), ref2),
                               [[1e-4, 0, 0], [-5e-5, 0, 5e-5]], atol=1e-15)


def test_offsets_smooth_fields_compress(rng):
    # Neighbouring vertices moving alike (a lattice's offsets) code to far less than float32.
    t = np.linspace(0, 1, 6000)
    v = np.stack([np.sin(3 * t), np.cos(2 * t), t], axis=1) * 0.3
    assert encode_offsets(v, np.zeros_like(v)).nbytes < 0.2 * v.astype(np.float32).nbytes


def test_offsets_wide_differences_use_32_bits():
    # Values within int16 whose successive differences are not (alternating +-1.5 m).
    v = np.zeros((6, 3))
    v[::2, 0], v[1::2, 0] = 1.5, -1.5
    blob = encode_offsets(v, np.zeros_like(v))
    assert blob[0] == 4
    np.testing.assert_allclose(decode_offsets(blob, np.zeros_like(v)), v, atol=QUANTUM_M)


def test_offsets_bad_input():
    z = np.zeros((4, 3))
    with pytest.raises(PackError, match="int16 range"):
        encode_offsets(z + [2.0, 0, 0], z)
    with pytest.raises(PackError, match="must both be"):
        encode_offsets(z, np.zeros((5, 3)))
    with pytest.raises(PackError, match="not finite"):
        encode_offsets(z + np.nan, z)
    blob = encode_offsets(z + 0.1, z)
    with pytest.raises(PackError, match="does not match"):
        decode_offsets(blob, np.zeros((5, 3)))
    broken = blob.copy()
    broken[8:] = 0
    with pytest.raises(PackError, match="corrupt"):
        decode_offsets(broken, z)


@pytest.fixture(scope="module")
def packed(mini_synth_run, tmp_path_factory):
    root, _ = mini_synth_run
    out = tmp_path_factory.mktemp("pack")
    return root, out, pack_databases(root, out, command="test")


@pytest.mark.slow
def test_pack_manifest(packed):
    root, out, m = packed
    entry = m["categories"][CATEGORY]
    assert entry["counts"] == {db: CONFIG.count(db) for db in PACKED_DATABASES}
    assert (out / "manifest.json").is_file() and (out / entry["meshes"]).is_file()
    # Every mesh of the three databases is in the npz, nothing else (no fine samples, no bodies).
    with np.load(out / entry["meshes"], allow_pickle=False) as data:
        roles = {"style": 2, "detail": 2, "deformation": 2}
        assert len(data.files) == sum(roles[db] * CONFIG.count(db) for db in PACKED_DATABASES)


@pytest.mark.slow
def test_synthesis_from_pack_does_not_simulate_and_matches(packed, tmp_path, monkeypatch):
    root, out, _ = packed
    import garverse.sim.api as sim_api

    def refuse(*a, **k):
        raise AssertionError("simulated although the pack holds the item")

    for name in ("drape", "deform", "wrinkle"):
        monkeypatch.setattr(sim_api, name, refuse)
    new = tmp_path / "from_pack"
    manifest = run_synth(CONFIG, new, pack=open_pack(out))
    assert manifest["pack"]["made_by"] == "test"
    idx_a, idx_b = read_synth_index(root), read_synth_index(new)
    assert idx_a.counts == idx_b.counts and idx_a.split == idx_b.split
    for db in PACKED_DATABASES:
        for i in range(CONFIG.count(db)):
            a = json.loads((idx_a.item_dir(db, CATEGORY, i) / "item.json").read_text())
            b = json.loads((idx_b.item_dir(db, CATEGORY, i) / "item.json").read_text())
            assert a == b
            for name in a["files"].values():
                if name.endswith(".ply"):
                    va = read_mesh(idx_a.item_dir(db, CATEGORY, i) / name).vertices
                    vb = read_mesh(idx_b.item_dir(db, CATEGORY, i) / name).vertices
                    # Quantised meshes are within half a step; the posed body is anny's, recomputed.
                    assert np.abs(va - vb).max() <= QUANTUM_M / 2 + 1e-6, (db, i, name)
    for i in range(CONFIG.count("fine")):
        va = read_mesh(idx_a.item_dir("fine", CATEGORY, i) / "garment_posed.ply").vertices
        vb = read_mesh(idx_b.item_dir("fine", CATEGORY, i) / "garment_posed.ply").vertices
        # The fine composition from 0.025 mm-perturbed inputs: nearly all vertices move as little; a
        # few (the nearest-body-vertex choices of the skinning transfer, the push-out) jump by mm.
        err = np.linalg.norm(va - vb, axis=1)
        assert np.median(err) < 1e-4 and np.percentile(err, 99) < 5e-4


@pytest.mark.slow
def test_pack_refuses_other_settings_and_corruption(packed, tmp_path):
    _, out, _ = packed
    pack = open_pack(out)
    with pytest.raises(PackError, match=r"differs in \['seed'\]"):
        pack.check_compatible(dataclasses.replace(CONFIG, seed=3))
    with pytest.raises(PackError, match="style count"):
        pack.check_compatible(dataclasses.replace(CONFIG, min_style=5))
    pack.check_compatible(dataclasses.replace(CONFIG, num_fine=2, workers=2))  # fine-stage fields are free
    broken = tmp_path / "broken"
    shutil.copytree(out, broken)
    (broken / f"{CATEGORY}.json").write_text("{}")
    with pytest.raises(PackError, match="checksum"):
        open_pack(broken).has("style", CATEGORY, 0)
    with pytest.raises(PackError, match="no pack here"):
        open_pack(tmp_path / "nothing")


def test_cli_missing_pack_is_a_clear_error(tmp_path, capsys):
    rc = cli_main(["synth", "--preset", "mini", "--out", str(tmp_path / "o"), "--pack", str(tmp_path / "none_here")])
    assert rc == 2
    assert "no pack here" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_an_unfinished_run_packs_its_finished_items(mini_synth_run, tmp_path):
    root, _ = mini_synth_run
    partial = tmp_path / "partial"
    shutil.copytree(root / "style", partial / "style")  # still simulating: no run manifest, no later databases
    m = pack_databases(partial, tmp_path / "pack")
    assert m["categories"][CATEGORY]["counts"] == {"style": CONFIG.count("style"), "detail": 0, "deformation": 0}
    pack = open_pack(tmp_path / "pack")
    assert pack.has("style", CATEGORY, 0) and not pack.has("detail", CATEGORY, 0)


def test_category_file_is_reproducible(tmp_path, rng):
    from garverse.io.lod_pack import read_category_npz, write_category_npz

    blobs = {"style/00001/garment": encode_offsets(rng.uniform(-1, 1, size=(50, 3)), np.zeros((50, 3))),
             "style/00000/program": encode_offsets(rng.uniform(-1, 1, size=(50, 3)), np.zeros((50, 3)))}
    write_category_npz(tmp_path / "a.npz", blobs)
    write_category_npz(tmp_path / "b.npz", dict(reversed(list(blobs.items()))))
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = read_category_npz(tmp_path / "a.npz")
    assert set(back) == set(blobs) and all(np.array_equal(back[k], blobs[k]) for k in blobs)
