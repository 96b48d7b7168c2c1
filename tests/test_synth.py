"""The synthesis stage end to end on a tiny run: structure, manifests, topology across databases,
no body penetration, determinism under a seed, resume, and bad input through the CLI."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from garverse.cli.main import main as cli_main
from garverse.garment.templates import get_template
from garverse.geometry.collision import count_inside
from garverse.io.layout import RENDER_SET_FILES
from garverse.io.mesh_io import read_mesh
from garverse.io.render_view import read_render_view
from garverse.io.synth_items import DeformationItem, DetailItem, FineItem, StyleItem, read_synth_index
from garverse.synth import items as synth_items
from garverse.synth.config import DATABASES, SYNTH_SCHEMA_VERSION, SynthConfig, transfer_flag
from garverse.synth.runner import run_synth

from conftest import MINI_SYNTH_CATEGORY as CATEGORY, mini_synth_config

#: The module's fixture is the session's mini synthesis (~75 s on 2 cores, shared with test_train).
pytestmark = pytest.mark.slow

CONFIG = mini_synth_config()


@pytest.fixture(scope="module")
def run_dir(mini_synth_run):
    return mini_synth_run


def test_manifest_schema(run_dir):
    root, manifest = run_dir
    m = json.loads((root / "manifest.json").read_text())
    assert m["schema_version"] == 1 and m["stage"] == "synth"
    assert m["synth_schema_version"] == SYNTH_SCHEMA_VERSION
    assert m["config"]["seed"] == 0 and m["config"]["categories"] == [CATEGORY]
    # The manifest reloads into the run's config, distributions included.
    assert SynthConfig.from_dict(m["config"]) == CONFIG
    assert m["config"]["camera"]["width"] == 64 and "image_size" not in m["config"]
    assert set(m["databases"]) == set(DATABASES)
    split = m["split"][CATEGORY]
    assert sorted(split["train"] + split["test"]) == list(range(CONFIG.count("fine")))
    assert len(split["test"]) >= 1 and not set(split["train"]) & set(split["test"])
    assert m["pca"][CATEGORY]["num_components"] == CONFIG.count("style") - 1
    for db in DATABASES:
        dbm = json.loads((root / db / "manifest.json").read_text())
        assert len(dbm["items"]) == CONFIG.count(db)
        for key, rec in dbm["items"].items():
            assert rec["database"] == db and rec["category"] == CATEGORY
            d = root / db / key
            if db == "fine":
                from garverse.garment.style import style_space

                assert list(rec["style"]) == list(style_space(CATEGORY).names)
                assert set(rec["sources"]) == {"style", "style_weights", "detail", "deformation"}
            for f in rec["files"].values():
                for name in (f if isinstance(f, list) else [f]):
                    assert (d / name).is_file()


def test_topology_identical_across_databases(run_dir):
    root, _ = run_dir
    faces = get_template(CATEGORY).mesh.faces
    files = {"style": ["garment.ply"], "detail": ["coarse.ply", "fine.ply"],
             "deformation": ["rest.ply", "posed.ply"],
             "fine": ["garment_posed.ply", "garment_coarse_tpose.ply", "garment_fine_tpose.ply"]}
    for db, names in files.items():
        for d in sorted((root / db / CATEGORY).iterdir()):
            for n in names:
                mesh = read_mesh(d / n)
                assert np.array_equal(mesh.faces, faces), (db, d.name, n)
                assert np.isfinite(mesh.vertices).all()


def test_no_body_penetration_after_synthesis(run_dir):
    root, _ = run_dir
    for d in sorted((root / "fine" / CATEGORY).iterdir()):
        g, b = read_mesh(d / "garment_posed.ply"), read_mesh(d / "body_posed.ply")
        # Only where the posed body overlaps itself (hand on hip) may a few vertices stay inside
        # (see compose.resolve_collisions); bound them at 0.5 % of the garment.
        assert count_inside(g.vertices, b.vertices, b.faces) <= 0.005 * g.num_vertices
    for d in sorted((root / "style" / CATEGORY).iterdir()):
        from garverse.garment.bodyfit import mean_body_context

        ctx = mean_body_context()
        assert count_inside(read_mesh(d / "garment.ply").vertices, ctx.vertices_rest, ctx.faces) == 0


def test_renders_exist_and_match_camera(run_dir):
    root, _ = run_dir
    from PIL import Image

    for d in sorted((root / "fine" / CATEGORY).iterdir()):
        rec = json.loads((d / "item.json").read_text())
        assert len(rec["renders"]) == CONFIG.renders_per_sample
        view = d / rec["renders"][0]["dir"]
        img = np.asarray(Image.open(view / "image.png"))
        assert img.shape == (64, 64, 3)
        amodal = np.asarray(Image.open(view / "mask_amodal.png")) > 0
        visible = np.asarray(Image.open(view / "mask_visible.png")) > 0
        assert amodal.sum() > 0 and not (visible & ~amodal).any()


def test_deterministic_under_seed(run_dir, tmp_path):
    root, _ = run_dir
    # Recompute one style item (a simulation) and one fine item (composition + renders) elsewhere.
    synth_items.make_style_item(CONFIG, CATEGORY, 0, tmp_path)
    a = (root / "style" / CATEGORY / "00000" / "garment.ply").read_bytes()
    b = (tmp_path / "style" / CATEGORY / "00000" / "garment.ply").read_bytes()
    assert a == b
    for db in ("style", "detail", "deformation"):
        shutil.copytree(root / db, tmp_path / "copy" / db)
    synth_items.make_fine_item(CONFIG, CATEGORY, 1, tmp_path / "copy")
    for name in ("garment_posed.ply", "renders/view_00/image.png", "renders/view_00/normals_garment_front.png",
                 "renders/view_00/normals_garment_back.png", "renders/view_00/maps.npz"):
        assert (root / "fine" / CATEGORY / "00001" / name).read_bytes() == \
            (tmp_path / "copy" / "fine" / CATEGORY / "00001" / name).read_bytes()


def test_resume_skips_finished_items(run_dir):
    root, _ = run_dir
    before = {p: p.stat().st_mtime_ns for p in root.rglob("item.json")}
    run_synth(CONFIG, root)
    after = {p: p.stat().st_mtime_ns for p in root.rglob("item.json")}
    assert before == after


def test_resume_with_other_seed_is_refused(run_dir):
    root, _ = run_dir
    with pytest.raises(ValueError, match="another configuration"):
        run_synth(dataclasses.replace(CONFIG, seed=5), root)


@pytest.mark.parametrize("field,value", [
    ("camera", dataclasses.replace(CONFIG.camera, fov_y_deg=(20.0, 30.0))),
    ("camera", dataclasses.replace(CONFIG.camera, width=96, height=96)),
    ("appearance", dataclasses.replace(CONFIG.appearance, background_weights=(("flat", 1.0),))),
    ("phenotypes", dataclasses.replace(CONFIG.phenotypes, age=(0.5, 0.6))),
    ("deformation_transfer", "index"),
    ("transfer_smoothing_iterations", 0),
])
def test_resume_with_other_distribution_is_refused(run_dir, field, value):
    root, _ = run_dir
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    with pytest.raises(ValueError, match=rf"another configuration \(differs in \['{field}'\]\)"):
        run_synth(dataclasses.replace(CONFIG, **{field: value}), root)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


def test_a_config_from_before_the_deformation_transfer_composed_by_index():
    d = dataclasses.asdict(CONFIG)
    assert SynthConfig.from_dict(json.loads(json.dumps(d))).deformation_transfer == "nearest"
    assert transfer_flag(d) == ""
    del d["deformation_transfer"]
    assert SynthConfig.from_dict(json.loads(json.dumps(d))).deformation_transfer == "index"
    assert transfer_flag(d) == " --deformation-transfer index"  # the flag that remakes such a run
    with pytest.raises(ValueError, match="deformation_transfer must be one of"):
        dataclasses.replace(CONFIG, deformation_transfer="closest")


def test_a_config_from_before_the_transfer_smoothing_did_not_smooth():
    d = dataclasses.asdict(CONFIG)
    assert SynthConfig.from_dict(json.loads(json.dumps(d))).transfer_smoothing_iterations == 5
    del d["transfer_smoothing_iterations"]
    assert SynthConfig.from_dict(json.loads(json.dumps(d))).transfer_smoothing_iterations == 0
    assert transfer_flag(d) == " --transfer-smoothing 0"  # session 18's data
    d["deformation_transfer"] = "index"  # smoothing applies to the closest-point transfer only
    assert transfer_flag(d) == " --deformation-transfer index"
    with pytest.raises(ValueError, match="transfer_smoothing_iterations must be >= 0"):
        dataclasses.replace(CONFIG, transfer_smoothing_iterations=-1)


def test_resume_of_older_schema_is_refused(run_dir, tmp_path):
    root, _ = run_dir
    m = json.loads((root / "manifest.json").read_text())
    m["synth_schema_version"] = 1
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match="synth schema 1"):
        run_synth(CONFIG, tmp_path)


def test_readers_read_the_synthesis(run_dir):
    """Every item of the mini run reads into its typed record, consistent with the run's config."""
    root, _ = run_dir
    index = read_synth_index(root)
    assert index.categories == (CATEGORY,) and SynthConfig.from_dict(index.config) == CONFIG
    assert {db: index.counts[db][CATEGORY] for db in DATABASES} == {db: CONFIG.count(db) for db in DATABASES}
    assert sorted(index.split[CATEGORY].train + index.split[CATEGORY].test) == list(range(CONFIG.count("fine")))
    faces = get_template(CATEGORY).mesh.faces
    types = {"style": StyleItem, "detail": DetailItem, "deformation": DeformationItem, "fine": FineItem}
    for db in DATABASES:
        for i in range(CONFIG.count(db)):
            item = index.read_item(db, CATEGORY, i)
            assert isinstance(item, types[db]) and (item.category, item.index) == (CATEGORY, i)
            if db == "deformation":
                assert np.array_equal(item.rest.faces, faces) and item.body.pose_rotvec.shape[1:] == (104, 3)
    fine = index.read_item("fine", CATEGORY, 0)
    assert np.array_equal(fine.garment_posed.faces, faces) and len(fine.others) == 1
    assert fine.sources.deformation < CONFIG.count("deformation") and abs(sum(fine.sources.style_weights) - 1) < 1e-9
    assert len(fine.views) == CONFIG.renders_per_sample
    view = read_render_view(index.item_dir("fine", CATEGORY, 0) / fine.views[0])
    assert view.image.shape == (64, 64, 3) and view.normals_garment_back.shape == (64, 64, 3)
    amodal = view.mask_amodal
    assert amodal.sum() > 0 and np.array_equal(view.depth_garment_back > 0, amodal)
    assert np.all(view.depth_garment_back[amodal] >= view.depth_garment_front[amodal])
    assert np.array_equal(view.mask_visible, view.labels == 2) and not (view.mask_visible & ~amodal).any()
    # The camera in the view sees the posed garment where the amodal mask is: every vertex projects
    # into the mask or next to it (at 64 px a tenth of the vertices lie on the silhouette's edge,
    # between pixel centres that the garment does not cover).
    uv, z = view.camera.project(fine.garment_posed.vertices)
    px = np.clip(np.floor(uv).astype(int), 0, 63)
    near_mask = binary_dilation(amodal, iterations=1)
    assert np.all(z > 0) and near_mask[px[:, 1], px[:, 0]].mean() > 0.99 and amodal[px[:, 1], px[:, 0]].mean() > 0.8
    assert sorted(p.name for p in (index.item_dir("fine", CATEGORY, 0) / fine.views[0]).iterdir()) == \
        sorted(RENDER_SET_FILES.as_dict().values())


def test_cli_bad_input(tmp_path, capsys):
    assert cli_main(["synth", "--preset", "mini", "--category", "hat", "--out", str(tmp_path / "a")]) == 2
    assert "unknown garment category" in capsys.readouterr().err
    assert cli_main(["synth", "--preset", "mini", "--count", "0", "--out", str(tmp_path / "b")]) == 2
    assert "count must be positive" in capsys.readouterr().err
    assert cli_main(["synth", "--preset", "mini", "--image-size", "16", "--out", str(tmp_path / "b")]) == 2
    assert "image_size >= 32" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli_main(["synth", "--preset", "mini", "--deformation-transfer", "closest", "--out", str(tmp_path / "b")])
    assert e.value.code == 2 and "invalid choice: 'closest'" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli_main(["synth", "--preset", "mini", "--out", str(blocker / "sub")]) == 2
    assert "not writable" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "manifest.json").write_text("{not json")
    assert cli_main(["synth", "--preset", "mini", "--category", CATEGORY, "--out", str(corrupt)]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert sorted(p.name for p in corrupt.iterdir()) == ["manifest.json"]  # nothing half-written
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_preview_sheets(run_dir, tmp_path):
    from garverse.synth.preview import write_preview

    paths = write_preview(run_dir[0], tmp_path, max_items=2, size=64)
    assert sorted(p.name for p in paths) == sorted(f"{db}_{CATEGORY}.png" for db in DATABASES)


def test_blown_up_style_items_are_not_used(run_dir, tmp_path):
    """A style item whose drape blew up (many edges stretched > 100 %) is kept but not used: the
    PCA leaves it out and fine samples, detail and deformation pairs draw from the others."""
    from garverse.io.mesh_io import write_mesh
    from garverse.core.mesh import TriMesh

    root, _ = run_dir
    shutil.copytree(root / "style", tmp_path / "style")
    config = dataclasses.replace(CONFIG, min_style=3)  # a third style item: a copy of the second
    shutil.copytree(tmp_path / "style" / CATEGORY / "00001", tmp_path / "style" / CATEGORY / "00002")
    n = config.count("style")
    assert n == 3 and synth_items.usable_styles(config, tmp_path, CATEGORY) == list(range(n))
    bad = tmp_path / "style" / CATEGORY / "00000"
    g = read_mesh(bad / "garment.ply")
    v = g.vertices.copy()
    v[::2] *= 3.0  # every other vertex flung out: most edges stretched far beyond 100 %
    write_mesh(bad / "garment.ply", TriMesh(v, g.faces))
    rec = json.loads((bad / "item.json").read_text())
    rec["sim"].pop("stretched_edge_fraction", None)  # as in items written before the field: measured
    (bad / "item.json").write_text(json.dumps(rec))
    assert synth_items.style_blow_up(tmp_path, CATEGORY, 0) > synth_items.BLOWN_UP_EDGE_FRACTION
    synth_items._usable_styles.cache_clear()  # finished style items never change within a run; this one did
    assert synth_items.usable_styles(config, tmp_path, CATEGORY) == list(range(1, n))
    from garverse.synth.runner import fit_pca_models

    report = fit_pca_models(tmp_path, config)
    assert report[CATEGORY]["blown_up_styles"] == [0] and report[CATEGORY]["num_garments"] == n - 1
