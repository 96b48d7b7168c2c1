"""Render sets, appearance, cameras and previews: determinism, files, framing, consistency."""

import colorsys
import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from garverse.core import PerspectiveCamera, TriMesh
from garverse.render.appearance import (AppearanceConfig, render_colour_image, sample_appearance,
                                        supersampled_camera)
from garverse.render.cameras import CameraConfig, frame_camera, sample_camera
from garverse.render.preview import contact_sheet, labels_to_rgb, render_mesh_thumbnail, save_png
from garverse.render.rasterizer import gl_available, render_gbuffer
from garverse.io.layout import RENDER_SET_FILES
from garverse.io.records import RecordReadError
from garverse.io.render_view import NPZ_ARRAYS, read_render_view
from garverse.render.views import (RenderConfig, normals_to_rgb8, render_sample, rgb8_to_normals,
                                   save_render_set, scene_meshes)

#: Tolerances, named once.
FILL_TOL = 1e-3                 # achieved vs requested frame fill (bisection converges far below)
NORMAL_PNG_TOL = 1.0 / 255.0    # 8-bit normal encoding, per component, after renormalisation: ~1 LSB
SUPERSAMPLE_DEPTH_TOL_M = 1e-4  # depth of a hi-res render at a block vs the base render (same surface)

SIZE = 96  # small images: these tests check logic, test_render.py checks geometry


def _tube(radius=0.2, height=0.5, z=0.0) -> TriMesh:
    t = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    keep = np.abs(t.face_normals[:, 2]) < 0.5  # open tube
    return TriMesh(np.asarray(t.vertices) + [0.0, 0.0, z], np.asarray(t.faces)[keep])


def _figure():
    """A 'body' (capsule) wearing a 'skirt' (open tube) and a 'top' (a second tube)."""
    body = trimesh.creation.capsule(height=1.2, radius=0.15, count=[24, 24])
    body = TriMesh(np.asarray(body.vertices), np.asarray(body.faces))
    return body, _tube(0.2, 0.4, -0.2), _tube(0.19, 0.3, 0.3)


def _camera(size=SIZE, azimuth=20.0):
    body, skirt, top = _figure()
    v = np.concatenate([body.vertices, skirt.vertices])
    return frame_camera(v.min(0), v.max(0), azimuth, 10.0, 40.0, 0.8, size, size)


def test_render_set_masks_and_labels():
    body, skirt, top = _figure()
    rs = render_sample(skirt, body, [top], _camera(), np.random.default_rng(0))
    assert rs.image.shape == (SIZE, SIZE, 3) and rs.image.dtype == np.uint8
    assert np.all(rs.mask_visible <= rs.mask_amodal)
    assert set(np.unique(rs.full.labels)) <= {0, 1, 2, 3}
    assert {1, 2, 3} <= set(np.unique(rs.full.labels))
    assert np.array_equal(rs.full.is_foreground, rs.full.labels > 0)
    # Full-figure normals everywhere on the figure, garment normals exactly on the amodal mask.
    assert np.array_equal(np.any(rs.normals_full_camera != 0, axis=-1), rs.full.is_foreground)
    assert np.array_equal(np.any(rs.normals_garment_camera != 0, axis=-1), rs.mask_amodal)
    # Where the garment is visible, the full render and the garment-alone render see the same face.
    vis = rs.mask_visible
    assert np.array_equal(rs.full.face_index[vis], rs.garment.face_index[vis])
    # The back layer covers exactly the amodal mask, never in front of the front layer, and is
    # strictly behind it where the ray crosses both walls of the skirt tube (its middle rows).
    amodal = rs.mask_amodal
    assert np.array_equal(rs.garment_back.is_foreground, amodal)
    assert np.all(rs.garment_back.depth[amodal] >= rs.garment.depth[amodal])
    two_walls = amodal & (rs.garment_back.face_index != rs.garment.face_index)
    assert two_walls.sum() > 0.5 * amodal.sum()
    assert np.all(rs.garment_back.depth[two_walls] > rs.garment.depth[two_walls])
    assert np.median(rs.normals_garment_back_camera[two_walls][:, 2]) > 0.5


def test_occluding_other_garment_reduces_visible_only():
    body, skirt, _ = _figure()
    cam = _camera(azimuth=0.0)
    shield = TriMesh(np.array([[-0.5, -0.5, -0.3], [0.5, -0.5, -0.3], [0.0, -0.5, 0.1]]),
                     np.array([[0, 1, 2]]))  # a sheet between camera and skirt
    a = render_sample(skirt, body, [], cam, np.random.default_rng(0))
    b = render_sample(skirt, body, [shield], cam, np.random.default_rng(0))
    assert np.array_equal(a.mask_amodal, b.mask_amodal)
    assert b.mask_visible.sum() < a.mask_visible.sum()
    assert np.all(b.mask_visible <= a.mask_visible)
    assert np.any(b.full.labels == 3)


def test_colour_image_deterministic_under_seed_and_reproducible_from_dict():
    body, skirt, top = _figure()
    cam = _camera()
    a = render_sample(skirt, body, [top], cam, np.random.default_rng(7))
    b = render_sample(skirt, body, [top], cam, np.random.default_rng(7))
    c = render_sample(skirt, body, [top], cam, np.random.default_rng(8))
    assert np.array_equal(a.image, b.image) and a.appearance == b.appearance
    assert not np.array_equal(a.image, c.image)
    # The saved (JSON) appearance reproduces the image exactly.
    app = json.loads(json.dumps(a.appearance))
    again = render_colour_image(scene_meshes(skirt, body, [top]), cam, app)
    assert np.array_equal(again, a.image)


def test_other_garments_coloured_apart_from_target(rng):
    for _ in range(20):
        app = sample_appearance(rng, [2, 1, 3, 4])
        hues = [colorsys.rgb_to_hsv(*app["materials"][k]["colour_a_srgb"])[0] for k in (0, 2, 3)]
        for h in hues[1:]:
            d = abs(h - hues[0]) % 1.0
            assert min(d, 1 - d) >= 1 / 6 - 1e-6
        assert app["materials"][1]["role"] == "skin"


@pytest.mark.parametrize("pattern", ["solid", "stripes", "checks", "dots", "noise", "print"])
def test_every_pattern_and_background_renders(pattern):
    body, skirt, _ = _figure()
    cam = _camera(size=48)
    meshes = scene_meshes(skirt, body)
    images = []
    for bg in ("flat", "gradient", "noise", "image"):
        cfg = AppearanceConfig(pattern_weights=((pattern, 1.0),), background_weights=((bg, 1.0),),
                               supersample=1, sensor_noise_sigma=(0.0, 0.0))
        app = sample_appearance(np.random.default_rng(3), [m.label for m in meshes], cfg)
        assert app["materials"][0]["pattern"] == pattern and app["background"]["kind"] == bg
        img = render_colour_image(meshes, cam, app)
        assert img.shape == (48, 48, 3)
        images.append(img)
    g = render_gbuffer(meshes, cam)
    garment = g.labels == 2
    # Same seed, same garment: only the background differs between the four images.
    for img in images[1:]:
        assert np.array_equal(img[garment], images[0][garment])
        assert not np.array_equal(img[~g.is_foreground], images[0][~g.is_foreground])
    if pattern != "solid":  # a pattern varies across the garment more than lighting alone
        assert images[0][garment].std(axis=0).max() > 3.0


def test_supersampled_camera_covers_the_same_view():
    body, skirt, _ = _figure()
    cam = _camera(size=40)
    meshes = scene_meshes(skirt, body)
    lo = render_gbuffer(meshes, cam)
    hi = render_gbuffer(meshes, supersampled_camera(cam, 3))
    # Pixel (i, j) centre coincides with the centre of hi-res pixel (3i + 1, 3j + 1).
    centre = hi.depth[1::3, 1::3]
    both = lo.is_foreground & (centre > 0) & (lo.labels == hi.labels[1::3, 1::3])
    assert both.sum() > 0.97 * lo.is_foreground.sum()
    assert np.abs(lo.depth[both] - centre[both]).max() < SUPERSAMPLE_DEPTH_TOL_M


def test_save_render_set_round_trip(tmp_path):
    body, skirt, top = _figure()
    rs = render_sample(skirt, body, [top], _camera(), np.random.default_rng(1))
    files = save_render_set(tmp_path / "s0", rs)
    assert files == RENDER_SET_FILES.as_dict()
    d = tmp_path / "s0"
    assert sorted(p.name for p in d.iterdir()) == sorted(files.values())  # no temp files
    meta = json.loads((d / "render.json").read_text())
    cam = PerspectiveCamera.from_dict(meta["camera"])
    assert np.array_equal(cam.world_to_camera, rs.camera.world_to_camera) and cam.fx == rs.camera.fx
    assert meta["appearance"] == json.loads(json.dumps(rs.appearance))
    arrays = np.load(d / "maps.npz")
    assert np.array_equal(arrays["depth"], rs.full.depth)
    assert np.array_equal(arrays["normals_garment_front"], rs.normals_garment_camera)
    assert np.array_equal(arrays["normals_garment_back"], rs.normals_garment_back_camera)
    assert np.array_equal(arrays["depth_garment_back"], rs.garment_back.depth)
    assert np.array_equal(np.asarray(Image.open(d / "image.png")), rs.image)
    assert np.array_equal(np.asarray(Image.open(d / "labels.png")), rs.full.labels.astype(np.uint8))
    assert np.array_equal(np.asarray(Image.open(d / "mask_visible.png")) > 0, rs.mask_visible)
    assert np.array_equal(np.asarray(Image.open(d / "mask_amodal.png")) > 0, rs.mask_amodal)
    png = np.asarray(Image.open(d / "normals_full.png"))
    decoded = rgb8_to_normals(png)
    fg = rs.full.is_foreground
    assert np.array_equal(png.any(axis=-1), fg)
    assert np.abs(decoded[fg] - rs.normals_full_camera[fg]).max() < 2 * NORMAL_PNG_TOL


def test_normal_encoding_formula():
    n = np.array([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]])
    enc = normals_to_rgb8(n, np.ones((1, 3), bool))
    # round((n + 1) / 2 * 255): -1 -> 0, 0 -> 127.5 -> 128, 1 -> 255
    assert enc.tolist() == [[[128, 128, 0], [255, 128, 128], [128, 0, 128]]]
    assert normals_to_rgb8(n, np.zeros((1, 3), bool)).max() == 0


def test_sample_camera_fill_and_views():
    lo_b, hi_b = np.array([-0.3, -0.2, -0.9]), np.array([0.3, 0.2, 0.8])
    corners = np.array([[x, y, z] for x in (lo_b[0], hi_b[0]) for y in (lo_b[1], hi_b[1])
                        for z in (lo_b[2], hi_b[2])])
    cfg = CameraConfig(width=320, height=240)
    rng = np.random.default_rng(5)
    azimuths = []
    for _ in range(200):
        cam = sample_camera(rng, lo_b, hi_b, cfg)
        assert (cam.width, cam.height) == (320, 240)
        uv, z = cam.project(corners)
        assert np.all(z > 0)
        ext = uv.max(0) - uv.min(0)
        fill = max(ext[0] / cam.width, ext[1] / cam.height)
        assert cfg.fill_fraction[0] - FILL_TOL <= fill <= cfg.fill_fraction[1] + FILL_TOL
        assert np.all(uv > -1) and np.all(uv[:, 0] < cam.width + 1) and np.all(uv[:, 1] < cam.height + 1)
        # Roll: world up projects within roll_deg (+ perspective slack) of image up.
        up = cam.world_to_camera[:3, :3] @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(np.arctan2(abs(up[0]), -up[1])) < cfg.roll_deg + 1.0
        c = cam.center_world
        azimuths.append(np.degrees(np.arctan2(c[0], -c[1])))
    az = np.abs(np.asarray(azimuths))
    # Mostly front views (the subject faces -Y), some side and some back views.
    assert np.mean(az <= 35.5) > 0.6
    assert np.any((az > 60) & (az < 120)) and np.any(az > 155)
    # Same seed, same camera.
    a = sample_camera(np.random.default_rng(9), lo_b, hi_b, cfg)
    b = sample_camera(np.random.default_rng(9), lo_b, hi_b, cfg)
    assert np.array_equal(a.world_to_camera, b.world_to_camera) and a.fx == b.fx


def test_frame_camera_on_points_fills_exactly():
    body, skirt, _ = _figure()
    v = body.vertices
    cam = frame_camera(v.min(0), v.max(0), 0.0, 0.0, 40.0, 0.75, 128, 128, points_world=v)
    uv, _ = cam.project(v)
    assert abs((uv[:, 1].max() - uv[:, 1].min()) / 128 - 0.75) < FILL_TOL


def test_thumbnail_and_contact_sheet(tmp_path):
    body, skirt, _ = _figure()
    thumbs = [render_mesh_thumbnail([(body, (0.8, 0.7, 0.6)), (skirt, (0.1, 0.3, 0.9))], view=v,
                                    size=64) for v in ("front", "left", "top")]
    for t in thumbs:
        assert t.shape == (64, 64, 3) and t.dtype == np.uint8
        assert np.array_equal(t[0, 0], [255, 255, 255])  # background corner
        assert (t != 255).any(axis=-1).mean() > 0.1  # the subject fills part of the frame
        assert (t[..., 2] > t[..., 0] + 40).any()  # some blue skirt is in view
    sheet = contact_sheet(thumbs + [np.zeros((30, 50), np.uint8)], ["front", "left", "top", "grey"],
                          cols=3, pad=4, label_height=14)
    assert sheet.shape == (2 * (64 + 14 + 4) + 4, 3 * (64 + 4) + 4, 3)
    label_strip = sheet[4 + 64:4 + 64 + 14, 4:4 + 64]
    assert (label_strip < 128).any()  # text was drawn
    save_png(tmp_path / "sheet.png", sheet)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "sheet.png")), sheet)
    colours = labels_to_rgb(np.array([[0, 1, 2, 3]]))
    assert colours[0, 0].tolist() == [0, 0, 0] and len({tuple(c) for c in colours[0]}) == 4


@pytest.mark.skipif(not gl_available(), reason="EGL context unavailable")
def test_render_sample_backends_agree():
    body, skirt, top = _figure()
    cam = _camera(size=64)
    a = render_sample(skirt, body, [top], cam, np.random.default_rng(2), RenderConfig(backend="gl"))
    b = render_sample(skirt, body, [top], cam, np.random.default_rng(2), RenderConfig(backend="raycast"))
    assert (a.full.labels == b.full.labels).mean() > 0.99
    assert (a.mask_amodal == b.mask_amodal).mean() > 0.99
    # Colour images differ only at the few pixels whose visible face differs.
    diff = np.abs(a.image.astype(int) - b.image.astype(int)).max(axis=-1)
    assert (diff > 8).mean() < 0.02


def test_background_photos_show_no_people(rng):
    """Only people-free photos go behind the figure (a portrait there is a second, larger person)."""
    from garverse.render.appearance import BACKGROUND_PHOTO_NAMES, GREY_TEXTURE_NAMES

    assert "astronaut" not in BACKGROUND_PHOTO_NAMES
    cfg = AppearanceConfig(background_weights=(("image", 1.0),))
    names = {sample_appearance(rng, [2, 1], cfg)["background"]["image"] for _ in range(300)}
    assert names == set(BACKGROUND_PHOTO_NAMES + GREY_TEXTURE_NAMES)


def _assert_view_matches(view, rs):
    """A read-back RenderView equals the RenderSet it was written from (floats bit-exact)."""
    assert np.array_equal(view.camera.world_to_camera, rs.camera.world_to_camera)
    assert (view.camera.fx, view.camera.cy, view.size) == (rs.camera.fx, rs.camera.cy, (rs.camera.width, rs.camera.height))
    pairs = {"image": rs.image, "depth": rs.full.depth, "normals_full": rs.full.normals_camera,
             "is_backface": rs.full.is_backface, "labels": rs.full.labels, "face_index": rs.full.face_index,
             "mesh_index": rs.full.mesh_index, "mask_visible": rs.mask_visible, "mask_amodal": rs.mask_amodal,
             "depth_garment_front": rs.garment.depth, "normals_garment_front": rs.garment.normals_camera,
             "is_backface_garment_front": rs.garment.is_backface,
             "depth_garment_back": rs.garment_back.depth, "normals_garment_back": rs.garment_back.normals_camera,
             "is_backface_garment_back": rs.garment_back.is_backface}
    for name, ref in pairs.items():
        got = getattr(view, name)
        assert got.shape == ref.shape and np.array_equal(got, ref), name
    assert view.appearance == json.loads(json.dumps(rs.appearance))
    assert view.label_legend == {"background": 0, "body": 1, "target_garment": 2, "other_garments_from": 3}


@pytest.mark.parametrize("size", [256, 512])
def test_render_view_round_trip_at_training_sizes(tmp_path, size):
    """The learned stages' resolutions: render, save, read back, compare every map."""
    body, skirt, top = _figure()
    rs = render_sample(skirt, body, [top], _camera(size=size), np.random.default_rng(4),
                       RenderConfig(appearance=AppearanceConfig(supersample=1)))
    assert rs.garment_back.depth.shape == (size, size)
    save_render_set(tmp_path / "v", rs)
    view = read_render_view(tmp_path / "v")
    _assert_view_matches(view, rs)
    # The back-normal PNG decodes to the saved float map (8-bit quantisation).
    png = np.asarray(Image.open(tmp_path / "v" / RENDER_SET_FILES.normals_garment_back))
    m = view.mask_amodal
    assert np.array_equal(png.any(axis=-1), m)
    assert np.abs(rgb8_to_normals(png)[m] - view.normals_garment_back[m]).max() < 2 * NORMAL_PNG_TOL


def test_read_render_view_names_bad_files(tmp_path):
    body, skirt, _ = _figure()
    rs = render_sample(skirt, body, [], _camera(size=48), np.random.default_rng(0),
                       RenderConfig(appearance=AppearanceConfig(supersample=1)))
    d = tmp_path / "v"
    save_render_set(d, rs)
    f = RENDER_SET_FILES
    (d / f.mask_amodal).unlink()
    with pytest.raises(RecordReadError, match="mask_amodal.png: file missing"):
        read_render_view(d)
    save_render_set(d, rs)
    (d / f.arrays).write_bytes((d / f.arrays).read_bytes()[:200])
    with pytest.raises(RecordReadError, match="maps.npz: corrupt"):
        read_render_view(d)
    save_render_set(d, rs)
    with np.load(d / f.arrays) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["depth_garment_back"] = arrays["depth_garment_back"][:-1]
    np.savez(d / f.arrays, **arrays)
    with pytest.raises(RecordReadError, match="maps.npz: depth_garment_back is float32 \\(47, 48\\)"):
        read_render_view(d)
    save_render_set(d, rs)
    meta = json.loads((d / f.meta).read_text())
    meta["schema_version"] = 1
    (d / f.meta).write_text(json.dumps(meta))
    with pytest.raises(RecordReadError, match="render.json: render-set schema 1"):
        read_render_view(d)
    (d / f.meta).write_text("{")
    with pytest.raises(RecordReadError, match="render.json: corrupt"):
        read_render_view(d)
    assert set(NPZ_ARRAYS) <= set(arrays)
