"""CLI entry points of register and evaluate, through the ``garverse`` dispatcher (in process, and
the installed console script for the bad-input path) and through their own parsers."""

import argparse
import json

import numpy as np
import pytest

from garverse.evaluate.fixtures import mobius_strip, skirt_template, sphere_mesh
from garverse.io.mesh_io import read_mesh, write_mesh


def _parse(module, argv):
    p = argparse.ArgumentParser()
    module.add_parser(p.add_subparsers())
    return p.parse_args(argv)


@pytest.fixture
def files(tmp_path):
    coarse = skirt_template(10, 24)
    gt = skirt_template(10, 24, fold_amplitude_m=0.01, tilt_m=0.03, length_m=0.6).mesh
    write_mesh(tmp_path / "template.ply", coarse.mesh)
    write_mesh(tmp_path / "target.ply", gt)
    np.savez(tmp_path / "b.npz", **{b.name: gt.vertices[b.vertex_indices] for b in coarse.boundaries})
    return tmp_path, coarse


def test_register_cli_writes_mesh_report_manifest(files):
    from garverse.cli.main import main

    d, coarse = files
    argv = ["register", "--template", str(d / "template.ply"), "--target", str(d / "target.ply"),
            "--target-boundaries", str(d / "b.npz"), "--out", str(d / "out")]
    assert main(argv) == 0
    out = read_mesh(d / "out" / "registered.ply")
    np.testing.assert_array_equal(out.faces, coarse.mesh.faces)
    report = json.loads((d / "out" / "report.json").read_text())
    assert report["topology_preserved"] is True
    # the target is the template's topology with mild folds: the registration lands on it
    gt = read_mesh(d / "target.ply")
    assert np.median(np.linalg.norm(out.vertices - gt.vertices, axis=1)) < 0.01
    assert report["prealignment"]["scale"] > 0
    assert json.loads((d / "out" / "manifest.json").read_text())["stage"] == "register"


def test_dispatcher_bad_input_one_line_exit_2(files, capsys):
    from garverse.cli.main import main

    d, _ = files
    base = ["register", "--template", str(d / "template.ply"), "--target", str(d / "target.ply"), "--out", str(d / "out")]
    np.savez(d / "bad.npz", hem=np.zeros((2, 3)), waist=np.zeros((5, 3)))
    for extra, needle in (([], "missing boundary annotations"), (["--target-boundaries", str(d / "nope.npz")],
                          "cannot read boundary annotations"), (["--target-boundaries", str(d / "bad.npz")], "(K>=3, 3)"),
                          (["--target-boundaries", str(d / "b.npz"), "--category", "hat"], "hat")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("garverse register: error:") and needle in err
        assert not (d / "out").exists()


def test_console_script_bad_input(files):
    # the installed entry point (not just main()): one line on stderr, exit 2, nothing written
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "garverse"
    if not exe.exists():
        pytest.skip("garverse console script not installed beside this interpreter")
    d, _ = files
    p = subprocess.run([str(exe), "register", "--template", str(d / "template.ply"), "--target", str(d / "missing.ply"),
                        "--target-boundaries", str(d / "b.npz"), "--out", str(d / "out")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "missing.ply" in p.stderr
    assert not (d / "out").exists()


@pytest.mark.parametrize("problem", ["no_boundaries", "nan_target", "scale"])
def test_register_cli_bad_input_leaves_no_output(files, problem):
    from garverse.cli import register

    d, _ = files
    target = d / "target.ply"
    argv = ["register", "--template", str(d / "template.ply"), "--out", str(d / "out")]
    if problem != "no_boundaries":
        argv += ["--target-boundaries", str(d / "b.npz")]
    if problem == "nan_target":
        target.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                          "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                          "nan 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    if problem == "scale":
        m = read_mesh(target); write_mesh(target, m.with_vertices(m.vertices * 100))
    with pytest.raises(ValueError):
        register.run(_parse(register, argv + ["--target", str(target)]))
    assert not (d / "out").exists()
    assert not [p for p in d.iterdir() if p.name.startswith(".out")]


def test_evaluate_cli_files_and_dirs(tmp_path, capsys):
    from garverse.cli import evaluate

    for sub in ("pred", "gt"):
        (tmp_path / sub).mkdir()
    write_mesh(tmp_path / "pred" / "a.ply", sphere_mesh(0.3, 2))
    write_mesh(tmp_path / "gt" / "a.ply", sphere_mesh(0.3, 2))
    write_mesh(tmp_path / "pred" / "b.ply", sphere_mesh(0.31, 2))
    write_mesh(tmp_path / "gt" / "b.ply", sphere_mesh(0.3, 2))
    args = _parse(evaluate, ["evaluate", str(tmp_path / "pred"), str(tmp_path / "gt"), "--out", str(tmp_path / "m"),
                             "--num-samples", "5000", "--num-volume-samples", "20000"])
    assert evaluate.run(args) == 0
    data = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert data["items"]["a"]["chamfer_mm"] < 1e-3
    assert data["items"]["b"]["chamfer_mm"] == pytest.approx(10.0, rel=0.05)
    assert data["mean"]["chamfer_mm"] == pytest.approx(
        (data["items"]["a"]["chamfer_mm"] + data["items"]["b"]["chamfer_mm"]) / 2)
    assert "| **mean** |" in (tmp_path / "m" / "metrics.md").read_text()
    assert "chamfer_mm" in capsys.readouterr().out
    (tmp_path / "gt" / "c.ply").write_bytes((tmp_path / "gt" / "a.ply").read_bytes())
    with pytest.raises(ValueError, match="no prediction"):
        evaluate.run(_parse(evaluate, ["evaluate", str(tmp_path / "pred"), str(tmp_path / "gt")]))


def test_evaluate_cli_reports_unavailable_metric_and_keeps_the_others(tmp_path, capsys):
    # a Möbius strip cannot be capped into a closed, consistently wound surface: its volume IoU is
    # unavailable, everything else is still reported and the command succeeds
    from garverse.cli import evaluate

    for sub in ("pred", "gt"):
        (tmp_path / sub).mkdir()
    strip = mobius_strip()
    write_mesh(tmp_path / "pred" / "strip.ply", strip.with_vertices(strip.vertices + [0.0, 0.0, 0.003]))
    write_mesh(tmp_path / "gt" / "strip.ply", strip)
    write_mesh(tmp_path / "pred" / "ball.ply", sphere_mesh(0.3, 2))
    write_mesh(tmp_path / "gt" / "ball.ply", sphere_mesh(0.3, 2))
    write_mesh(tmp_path / "template.ply", strip)
    args = _parse(evaluate, ["evaluate", str(tmp_path / "pred"), str(tmp_path / "gt"), "--out", str(tmp_path / "m"),
                             "--num-samples", "5000", "--num-volume-samples", "20000"])
    assert evaluate.run(args) == 0
    data = json.loads((tmp_path / "m" / "metrics.json").read_text())
    item = data["items"]["strip"]
    assert item["volume_iou"] is None and "occurs twice" in item["unavailable"]["volume_iou"]
    assert 0 < item["chamfer_mm"] <= 3.0 + 1e-3 and item["vertex_pred_to_gt_max_mm"] == pytest.approx(3.0, abs=1e-2)
    assert data["items"]["ball"]["volume_iou"] == 1.0
    assert data["mean"]["volume_iou"] == 1.0 and data["num_available"]["volume_iou"] == 1
    assert data["num_available"]["chamfer_mm"] == 2
    out = capsys.readouterr().out
    assert "n/a" in out and "volume_iou on 1 of 2 items (strip)" in out
    assert "flipped_face_fraction on 2 of 2 items" in out  # no --template
    # with a template of the strip's topology the flipped-face fraction is computed for it
    args = _parse(evaluate, ["evaluate", str(tmp_path / "pred" / "strip.ply"), str(tmp_path / "gt" / "strip.ply"),
                             "--template", str(tmp_path / "template.ply"), "--out", str(tmp_path / "m1"),
                             "--num-samples", "2000", "--num-volume-samples", "2000"])
    assert evaluate.run(args) == 0
    one = json.loads((tmp_path / "m1" / "metrics.json").read_text())["items"]["strip"]
    assert one["flipped_face_fraction"] == 0.0 and set(one["unavailable"]) == {"volume_iou"}
