"""Reading photos: any common format, EXIF orientation, any mode -> RGB, bounded size.

Pixel convention (docs/conventions.md): pixel (col i, row j) covers [i, i+1) x [j, j+1). A resize
by ``scale`` maps the continuous image rectangle [0, W] x [0, H] onto [0, sW] x [0, sH], so
continuous coordinates convert exactly with ``uv_original = uv_processed / scale`` (no half-pixel
shift in this convention).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from garverse.core.visibility import MASK_THRESHOLD

#: Formats we accept (Pillow format names).
SUPPORTED_FORMATS = ("JPEG", "PNG", "WEBP", "TIFF", "BMP", "MPO")
#: Shortest side below which no person can be fitted (mediapipe's pose input is 256 px).
MIN_SIDE_PX = 64
#: Longest side of the processing copy; larger photos are downscaled (results mapped back).
DEFAULT_MAX_SIDE_PX = 1280


class ImageReadError(ValueError):
    """The file is missing, not an image, truncated, of an unsupported format, or unusable."""


@dataclass(frozen=True)
class LoadedImage:
    """A photo ready for processing.

    Attributes:
        rgb: (h, w, 3) uint8 RGB, upright (EXIF orientation applied), possibly downscaled.
        original_size: (W, H) of the upright original, pixels.
        scale: processed / original size (<= 1); ``uv_original = uv_processed / scale``.
        alpha: (h, w) bool where the file had an alpha channel with any transparency (a free person
            mask for cut-out photos), else None.
        path: the file read.
    """

    rgb: np.ndarray
    original_size: tuple[int, int]
    scale: float
    alpha: np.ndarray | None
    path: Path

    @property
    def size(self) -> tuple[int, int]:
        """(w, h) of the processed copy."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])

    def processed_to_original_uv(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) continuous pixel coordinates in the processed copy -> original image."""
        return np.asarray(uv, np.float64) / self.scale

    def original_to_processed_uv(self, uv: np.ndarray) -> np.ndarray:
        return np.asarray(uv, np.float64) * self.scale

    def mask_to_original(self, mask: np.ndarray) -> np.ndarray:
        """(h, w) bool or uint8 label mask -> (H, W) of the original image (nearest neighbour)."""
        from PIL import Image

        m = np.asarray(mask)
        if self.scale == 1.0:
            return m.copy()
        im = Image.fromarray(m.astype(np.uint8))
        out = np.asarray(im.resize(self.original_size, Image.NEAREST))
        return out.astype(bool) if m.dtype == bool else out


def _to_rgb(im) -> tuple[np.ndarray, np.ndarray | None]:
    """Any Pillow mode -> (RGB uint8, alpha bool or None). Transparent parts become white."""
    from PIL import Image

    if im.mode == "P" and "transparency" in im.info:
        im = im.convert("RGBA")
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):  # 16/32-bit grayscale (TIFF/PNG)
        a = np.asarray(im, dtype=np.float64)
        hi = a.max() if a.max() > 0 else 1.0
        im = Image.fromarray(np.clip(a / hi * 255.0, 0, 255).astype(np.uint8))
    if im.mode == "F":
        a = np.asarray(im, dtype=np.float64)
        lo, hi = np.nanmin(a), np.nanmax(a)
        im = Image.fromarray(((a - lo) / max(hi - lo, 1e-12) * 255).astype(np.uint8))
    alpha = None
    if im.mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        rgba = np.asarray(im.convert("RGBA"))
        a = rgba[..., 3].astype(np.float64) / 255.0
        rgb = rgba[..., :3].astype(np.float64) * a[..., None] + 255.0 * (1.0 - a[..., None])
        if (a < 1.0).any():
            alpha = a >= MASK_THRESHOLD
        return rgb.round().astype(np.uint8), alpha
    return np.asarray(im.convert("RGB")).copy(), None


def load_image(path: str | os.PathLike, max_side_px: int = DEFAULT_MAX_SIDE_PX,
               min_side_px: int = MIN_SIDE_PX) -> LoadedImage:
    """Read a photo; raises :class:`ImageReadError` with a one-line reason on bad input."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    try:
        with Image.open(path) as im:
            fmt = im.format
            if fmt not in SUPPORTED_FORMATS:
                raise ImageReadError(f"{path}: unsupported image format {fmt} "
                                     f"(expected JPEG, PNG, WebP, TIFF or BMP)")
            im.load()  # decodes fully: truncated files raise here (LOAD_TRUNCATED_IMAGES is off)
            im = ImageOps.exif_transpose(im)
            rgb, alpha = _to_rgb(im)
    except ImageReadError:
        raise
    except UnidentifiedImageError as exc:
        raise ImageReadError(f"{path}: not an image file") from exc
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise ImageReadError(f"{path}: cannot decode image (truncated or corrupt?): {exc}") from exc
    h, w = rgb.shape[:2]
    if min(h, w) < min_side_px:
        raise ImageReadError(f"{path}: image is {w}x{h} px, too small to hold a person "
                             f"(need at least {min_side_px} px on the shortest side)")
    if float(rgb.std()) < 2.0:
        raise ImageReadError(f"{path}: image is blank (uniform colour), no person to fit")
    scale = 1.0
    if max(h, w) > max_side_px:
        scale = max_side_px / max(h, w)
        new = (max(1, round(w * scale)), max(1, round(h * scale)))
        # the exact scale of the rounded size, per axis nearly equal; use the width ratio
        scale = new[0] / w
        rgb = np.asarray(Image.fromarray(rgb).resize(new, Image.LANCZOS))
        if alpha is not None:
            alpha = np.asarray(Image.fromarray(alpha.astype(np.uint8) * 255).resize(new, Image.BILINEAR)) >= 128
    return LoadedImage(rgb, (w, h), scale, alpha, path)


def read_mask(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a user mask PNG (any mode) as (H, W) uint8: 0/1 for an 8-bit binary mask (>= 128 is
    on), or the stored values when all are <= 16 (label images).

    ``size`` (W, H): the mask must have this size (the upright original photo's).
    """
    from PIL import Image, ImageOps

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"mask not found: {path}")
    try:
        with Image.open(path) as im:
            im.load()
            im = ImageOps.exif_transpose(im)
            if im.mode in ("RGBA", "LA"):
                a = np.asarray(im.convert("RGBA"))
                m = np.where(a[..., 3] < 128, 0, a[..., :3].max(axis=-1))
            else:
                m = np.asarray(im.convert("L"))
    except (OSError, SyntaxError, ValueError) as exc:
        raise ImageReadError(f"{path}: cannot read mask: {exc}") from exc
    if size is not None and (m.shape[1], m.shape[0]) != tuple(size):
        raise ImageReadError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, photo is {size[0]}x{size[1]}")
    if m.max() > 16:  # an 8-bit binary / soft mask (0/255): threshold at half
        return (m >= 128).astype(np.uint8)
    return m.astype(np.uint8)  # already labels (0/1 binary, or small garment label ids)
