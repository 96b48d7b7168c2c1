"""Image input: formats, EXIF orientation, modes, downscaling with exact mapping back, rejections."""

import numpy as np
import pytest
from PIL import Image

from garverse.io.image import ImageReadError, load_image, read_mask


def _photo(w=120, h=80):
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    a[:10, :10] = (255, 0, 0)  # a red marker in the top-left corner
    return a


@pytest.mark.parametrize("ext", ["jpg", "png", "webp", "tiff", "bmp"])
def test_formats(tmp_path, ext):
    p = tmp_path / f"x.{ext}"
    Image.fromarray(_photo()).save(p)
    im = load_image(p)
    assert im.rgb.shape == (80, 120, 3) and im.rgb.dtype == np.uint8 and im.scale == 1.0


def test_exif_orientation_rotates(tmp_path):
    p = tmp_path / "rot.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    Image.fromarray(_photo()).save(p, exif=exif, quality=95)
    im = load_image(p)
    assert im.rgb.shape == (120, 80, 3) and im.original_size == (80, 120)
    # the top-left red marker ends up top-right after a 90° clockwise turn
    assert im.rgb[2:8, -8:-2, 0].mean() > 200 and im.rgb[2:8, -8:-2, 1].mean() < 60


def test_modes(tmp_path):
    g = tmp_path / "g.png"
    Image.fromarray(_photo()[..., 0]).save(g)
    assert load_image(g).rgb.shape == (80, 120, 3)
    pal = tmp_path / "p.png"
    Image.fromarray(_photo()).convert("P").save(pal)
    assert load_image(pal).rgb.shape == (80, 120, 3)
    rgba = np.dstack([_photo(), np.full((80, 120), 255, np.uint8)])
    rgba[:, :60, 3] = 0
    p = tmp_path / "a.png"
    Image.fromarray(rgba).save(p)
    im = load_image(p)
    assert im.alpha is not None and not im.alpha[:, :60].any() and im.alpha[:, 60:].all()
    assert (im.rgb[:, :60] == 255).all()  # transparent -> white


def test_downscale_maps_back(tmp_path):
    p = tmp_path / "big.png"
    Image.fromarray(_photo(400, 200)).save(p)
    im = load_image(p, max_side_px=100)
    assert im.size == (100, 50) and im.scale == pytest.approx(0.25)
    uv = np.array([[0.0, 0.0], [50.0, 25.0], [100.0, 50.0]])
    np.testing.assert_allclose(im.processed_to_original_uv(uv), [[0, 0], [200, 100], [400, 200]])
    m = np.zeros((50, 100), bool)
    m[:, 50:] = True
    big = im.mask_to_original(m)
    assert big.shape == (200, 400) and big[:, 200:].all() and not big[:, :200].any()


def test_rejections(tmp_path):
    with pytest.raises(ImageReadError, match="not found"):
        load_image(tmp_path / "none.png")
    (tmp_path / "t.png").write_text("hello")
    with pytest.raises(ImageReadError, match="not an image"):
        load_image(tmp_path / "t.png")
    Image.fromarray(_photo(30, 30)).save(tmp_path / "small.png")
    with pytest.raises(ImageReadError, match="too small"):
        load_image(tmp_path / "small.png")
    Image.fromarray(np.full((100, 100, 3), 128, np.uint8)).save(tmp_path / "blank.png")
    with pytest.raises(ImageReadError, match="blank"):
        load_image(tmp_path / "blank.png")
    Image.fromarray(_photo(300, 300)).save(tmp_path / "full.jpg", quality=95)
    data = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "trunc.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="truncated|decode"):
        load_image(tmp_path / "trunc.jpg")


def test_read_mask(tmp_path):
    m = np.zeros((20, 30), np.uint8)
    m[5:10] = 255
    Image.fromarray(m).save(tmp_path / "m.png")
    r = read_mask(tmp_path / "m.png", (30, 20))
    assert set(np.unique(r)) == {0, 1} and r[5:10].all()
    with pytest.raises(ImageReadError, match="photo is"):
        read_mask(tmp_path / "m.png", (31, 20))
