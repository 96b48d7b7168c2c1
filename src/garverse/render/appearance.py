"""Shaded colour images with randomised appearance: our stand-in for the paper's diffusion photos
(§3.2 pairs each fine garment with photo-like images; we have no diffusion model on a 2-core CPU).

Deferred shading in numpy over the exact G-buffer of :mod:`garverse.render.rasterizer`, so both
backends (EGL and ray casting) give the same image and the shading is one testable code path.

Everything random is drawn once by :func:`sample_appearance` into a JSON-able dict; the image is a
pure function of (meshes, camera, that dict) (:func:`render_colour_image`), so a saved dict reproduces it.
Patterns are UV-free: stripes and noise are solid (3D) textures in world coordinates; checks, dots
and image prints are triplanar projections blended by the world normal. Shading happens in linear
RGB and is encoded to sRGB at the end.
"""

from __future__ import annotations

import colorsys
import functools
from dataclasses import dataclass, replace
from typing import Literal, Sequence

import numpy as np

from garverse.core.camera import PerspectiveCamera
from garverse.render.rasterizer import (LABEL_BODY, Backend, GBuffer, LabelledMesh, render_gbuffer)

PatternKind = Literal["solid", "stripes", "checks", "dots", "noise", "print"]
BackgroundKind = Literal["flat", "gradient", "noise", "image"]

#: Colour photographs bundled with scikit-image (no download), used as backgrounds and prints.
PHOTO_NAMES: tuple[str, ...] = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field")
#: The photographs used as backgrounds: those without people. A portrait behind the figure (the
#: astronaut) put a second, larger person in the frame: in every inspected render where MediaPipe
#: found someone other than the figure (4 of 4), it had found her; which person a sample shows
#: became ambiguous.
BACKGROUND_PHOTO_NAMES: tuple[str, ...] = tuple(n for n in PHOTO_NAMES if n != "astronaut")
#: Grey textures bundled with scikit-image, tinted before use.
GREY_TEXTURE_NAMES: tuple[str, ...] = ("brick", "grass", "gravel")

#: sRGB skin tones from light to dark (hand-picked); a tone is drawn between neighbours.
SKIN_TONES_SRGB = np.array([
    [250, 224, 200], [238, 196, 164], [222, 170, 130], [196, 136, 98], [150, 96, 64],
    [104, 64, 44], [72, 46, 34]], dtype=np.float64) / 255.0

#: Inside (back-face) surfaces of garments are darker: linings and self-shadow.
BACKFACE_ALBEDO_FACTOR = 0.7


@dataclass(frozen=True)
class AppearanceConfig:
    """Ranges the appearance is drawn from."""

    pattern_weights: tuple[tuple[PatternKind, float], ...] = (
        ("solid", 0.3), ("stripes", 0.15), ("checks", 0.15), ("dots", 0.1), ("noise", 0.15),
        ("print", 0.15))
    """Relative probabilities of garment patterns."""
    background_weights: tuple[tuple[BackgroundKind, float], ...] = (
        ("flat", 0.15), ("gradient", 0.3), ("noise", 0.2), ("image", 0.35))
    """Relative probabilities of background kinds."""
    pattern_period_m: tuple[float, float] = (0.02, 0.15)
    """Period of stripes / checks / dots and tile size of prints, metres."""
    ambient: tuple[float, float] = (0.15, 0.4)
    """Ambient light intensity."""
    key_intensity: tuple[float, float] = (0.7, 1.3)
    """Directional key light intensity."""
    fill_probability: float = 0.5
    """Probability of a second, weaker directional light."""
    specular: tuple[float, float] = (0.0, 0.25)
    """Blinn-Phong specular strength of garments (skin draws from the lower half)."""
    sensor_noise_sigma: tuple[float, float] = (0.0, 0.01)
    """Std-dev of additive Gaussian noise in linear RGB."""
    supersample: int = 2
    """The colour image is rendered at this factor and box-filtered (antialiasing); 1 disables."""


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1.0 / 2.4) - 0.055)


def _choose(rng: np.random.Generator, weights: Sequence[tuple[str, float]]) -> str:
    names = [n for n, _ in weights]
    p = np.array([w for _, w in weights], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1.0
    return q


def _hsv(h: float, s: float, v: float) -> list[float]:
    return list(colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1))))


def _garment_material(rng: np.random.Generator, config: AppearanceConfig, hue: float) -> dict:
    pattern = _choose(rng, config.pattern_weights)
    sat, val = rng.uniform(0.15, 0.9), rng.uniform(0.2, 0.95)
    colour_a = _hsv(hue, sat, val)
    # Second colour: a contrasting value, sometimes a complementary hue.
    hue_b = hue + (0.5 if rng.random() < 0.4 else rng.uniform(-0.08, 0.08))
    colour_b = _hsv(hue_b, rng.uniform(0.0, 0.9), 1.15 - val + rng.uniform(-0.1, 0.1))
    mat = {
        "role": "garment",
        "pattern": pattern,
        "colour_a_srgb": colour_a,
        "colour_b_srgb": colour_b,
        "period_m": float(rng.uniform(*config.pattern_period_m)),
        "duty": float(rng.uniform(0.3, 0.6)),
        "pattern_rotation": _random_rotation(rng).tolist(),
        "pattern_offset_m": rng.uniform(0.0, 1.0, 3).tolist(),
        "specular": float(rng.uniform(*config.specular)),
        "shininess": float(rng.uniform(5.0, 60.0)),
        "noise_seed": int(rng.integers(2**31)),
        "fabric_noise": float(rng.uniform(0.0, 0.12)),
    }
    if pattern == "stripes":
        # Stripes on clothes are mostly horizontal or vertical: keep the stripe normal near an axis.
        axis = np.zeros(3)
        axis[rng.choice([0, 2])] = 1.0
        mat["stripe_normal_world"] = (axis + rng.normal(scale=0.1, size=3)).tolist()
    if pattern == "print":
        mat["print_image"] = str(rng.choice(PHOTO_NAMES + GREY_TEXTURE_NAMES))
        mat["period_m"] = float(rng.uniform(0.15, 0.5))
    return mat


def _skin_material(rng: np.random.Generator, config: AppearanceConfig) -> dict:
    t = rng.uniform(0.0, len(SKIN_TONES_SRGB) - 1.0)
    i = min(int(t), len(SKIN_TONES_SRGB) - 2)
    tone = (1 - (t - i)) * SKIN_TONES_SRGB[i] + (t - i) * SKIN_TONES_SRGB[i + 1]
    tone = np.clip(tone * rng.uniform(0.95, 1.05, 3), 0.0, 1.0)
    return {
        "role": "skin",
        "pattern": "noise",
        "colour_a_srgb": tone.tolist(),
        "colour_b_srgb": np.clip(tone * [1.0, 0.9, 0.88], 0, 1).tolist(),
        "period_m": float(rng.uniform(0.05, 0.15)),
        "pattern_rotation": _random_rotation(rng).tolist(),
        "pattern_offset_m": rng.uniform(0.0, 1.0, 3).tolist(),
        "specular": float(rng.uniform(config.specular[0], 0.5 * config.specular[1])),
        "shininess": float(rng.uniform(8.0, 25.0)),
        "noise_seed": int(rng.integers(2**31)),
        "fabric_noise": 0.0,
    }


def _light_direction(rng: np.random.Generator, strength_toward_camera: tuple[float, float]) -> list[float]:
    """Unit direction *toward* the light in the camera frame: mostly from the camera side and above
    (camera -y is up, -z is toward the camera)."""
    d = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 0.3), -rng.uniform(*strength_toward_camera)])
    return (d / np.linalg.norm(d)).tolist()


def sample_appearance(rng: np.random.Generator, labels: Sequence[int],
                      config: AppearanceConfig = AppearanceConfig()) -> dict:
    """Draw materials (one per mesh, by label: :data:`LABEL_BODY` is skin, others garments),
    lights, background and sensor noise. Returns a JSON-able dict that :func:`render_colour_image`
    reads.

    Garments after the first garment get hues at least 60 degrees away from it, so other garments
    worn with the target are coloured differently.
    """
    skin = _skin_material(rng, config)
    first_hue = float(rng.random())
    materials = []
    num_garments = 0
    for label in labels:
        if int(label) == LABEL_BODY:
            materials.append(dict(skin))
            continue
        hue = first_hue if num_garments == 0 else first_hue + rng.uniform(1 / 6, 5 / 6)
        materials.append(_garment_material(rng, config, hue))
        num_garments += 1

    warm = rng.uniform(-0.08, 0.08)
    lights = [{"direction_camera": _light_direction(rng, (0.3, 1.0)),
               "intensity": float(rng.uniform(*config.key_intensity)),
               "colour": [1.0 + warm, 1.0, 1.0 - warm]}]
    if rng.random() < config.fill_probability:
        lights.append({"direction_camera": _light_direction(rng, (0.0, 0.6)),
                       "intensity": float(rng.uniform(0.1, 0.4) * lights[0]["intensity"]),
                       "colour": [1.0 - warm, 1.0, 1.0 + warm]})

    ambient = float(rng.uniform(*config.ambient))
    ambient_colour = _hsv(rng.random(), rng.uniform(0.0, 0.15), 1.0)
    sensor_noise_sigma = float(rng.uniform(*config.sensor_noise_sigma))
    sensor_noise_seed = int(rng.integers(2**31))

    # The background is drawn last, so its kind and parameters never change the figure's draws.
    bg_kind = _choose(rng, config.background_weights)
    hue = rng.random()
    background = {
        "kind": bg_kind,
        "colour_a_srgb": _hsv(hue, rng.uniform(0.0, 0.5), rng.uniform(0.3, 0.95)),
        "colour_b_srgb": _hsv(hue + rng.uniform(-0.2, 0.2), rng.uniform(0.0, 0.6), rng.uniform(0.1, 0.9)),
        "angle_rad": float(rng.uniform(0.0, 2 * np.pi)),
        "noise_seed": int(rng.integers(2**31)),
        "noise_cells": int(rng.integers(3, 12)),
    }
    if bg_kind == "image":
        name = str(rng.choice(BACKGROUND_PHOTO_NAMES + GREY_TEXTURE_NAMES))
        background["image"] = name
        background["crop_fraction"] = float(rng.uniform(0.5, 1.0))
        background["crop_origin"] = rng.uniform(0.0, 1.0, 2).tolist()
        background["flip"] = bool(rng.random() < 0.5)
    return {
        "materials": materials,
        "ambient": ambient,
        "ambient_colour": ambient_colour,
        "lights": lights,
        "background": background,
        "sensor_noise_sigma": sensor_noise_sigma,
        "sensor_noise_seed": sensor_noise_seed,
        "supersample": int(config.supersample),
    }


# --------------------------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _bundled_image(name: str) -> np.ndarray:
    """(h, w, 3) float64 sRGB in [0, 1] from scikit-image's bundled data (grey ones replicated)."""
    import skimage.data  # heavy/optional: imported where used

    img = np.asarray(getattr(skimage.data, name)(), dtype=np.float64) / 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return img[..., :3]


def _noise_grid(seed: int, cells: int = 16) -> np.ndarray:
    return np.random.default_rng(seed).random((cells, cells, cells))


def _value_noise_3d(q: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Periodic trilinear value noise in [0, 1] at (N, 3) points in noise-cell units."""
    from scipy.ndimage import map_coordinates

    grid = _noise_grid(seed)
    out = np.zeros(len(q))
    amp_sum = 0.0
    for o in range(octaves):
        f, a = 2.0 ** o, 0.5 ** o
        out += a * map_coordinates(grid, (q * f).T, order=1, mode="grid-wrap")
        amp_sum += a
    return out / amp_sum


def _triplanar_weights(n_world: np.ndarray) -> np.ndarray:
    w = np.abs(n_world) ** 4
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)


#: For each projection axis, the two world coordinates spanning its plane.
_PLANES = ((1, 2), (0, 2), (0, 1))


def _triplanar(fn2d, q: np.ndarray, n_world: np.ndarray) -> np.ndarray:
    """Blend a 2D pattern ``fn2d(a, b) -> (N,) or (N, C)`` over the three axis planes."""
    w = _triplanar_weights(n_world)
    out = None
    for k, (i, j) in enumerate(_PLANES):
        v = fn2d(q[:, i], q[:, j])
        wk = w[:, k] if v.ndim == 1 else w[:, k:k + 1]
        out = wk * v if out is None else out + wk * v
    return out


def _image_lookup(img: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Tile ``img`` over the plane: (a, b) in tile units -> (N, 3); b grows downward in the image."""
    h, w = img.shape[:2]
    col = np.floor(np.mod(a, 1.0) * w).astype(np.int64).clip(0, w - 1)
    row = np.floor(np.mod(-b, 1.0) * h).astype(np.int64).clip(0, h - 1)
    return img[row, col]


def _albedo(mat: dict, p_world: np.ndarray, n_world: np.ndarray) -> np.ndarray:
    """(N, 3) linear-RGB albedo of a material at world points with world normals."""
    a = _srgb_to_linear(mat["colour_a_srgb"])
    b = _srgb_to_linear(mat["colour_b_srgb"])
    rot = np.asarray(mat["pattern_rotation"])
    period = float(mat["period_m"])
    offset = np.asarray(mat["pattern_offset_m"])
    q = (p_world / period + offset)
    pattern = mat["pattern"]
    n = len(p_world)
    if pattern == "solid":
        t = np.zeros(n)
    elif pattern == "stripes":
        axis = np.asarray(mat["stripe_normal_world"])
        t = (np.mod(q @ (axis / np.linalg.norm(axis)), 1.0) < mat["duty"]).astype(np.float64)
    elif pattern == "checks":
        qr = q @ rot.T
        nr = n_world @ rot.T
        t = _triplanar(lambda u, v: ((np.floor(u) + np.floor(v)) % 2.0), qr, nr)
    elif pattern == "dots":
        qr = q @ rot.T
        nr = n_world @ rot.T
        radius = 0.5 * np.sqrt(mat["duty"] / np.pi) * 2.0  # dot area fraction ~ duty
        t = _triplanar(lambda u, v: (np.hypot(u - np.round(u), v - np.round(v)) < radius)
                       .astype(np.float64), qr, nr)
    elif pattern == "noise":
        octaves = 2 if mat["role"] == "skin" else 3
        t = np.clip((_value_noise_3d(q @ rot.T, mat["noise_seed"], octaves) - 0.5) * 2.5 + 0.5, 0.0, 1.0)
    elif pattern == "print":
        img = _srgb_to_linear(_bundled_image(mat["print_image"]))
        col = _triplanar(lambda u, v: _image_lookup(img, u, v), q, n_world)
        # Tint grey textures with the base colour; photos print as they are, over the base colour.
        return col * (a / max(a.max(), 1e-6) if mat["print_image"] in GREY_TEXTURE_NAMES else 1.0)
    else:
        raise ValueError(f"unknown pattern {pattern!r}")
    albedo = (1.0 - t)[:, None] * a + t[:, None] * b
    if mat.get("fabric_noise", 0.0) > 0.0:
        fine = _value_noise_3d(p_world / 0.01, mat["noise_seed"] + 1, octaves=1)
        albedo = albedo * (1.0 + mat["fabric_noise"] * (fine - 0.5))[:, None]
    return albedo


def background_image(bg: dict, width: int, height: int) -> np.ndarray:
    """(H, W, 3) linear-RGB background described by an appearance dict's ``background`` entry."""
    kind = bg["kind"]
    a = _srgb_to_linear(bg["colour_a_srgb"])
    b = _srgb_to_linear(bg["colour_b_srgb"])
    if kind == "flat":
        return np.broadcast_to(a, (height, width, 3)).astype(np.float32)
    if kind == "gradient":
        d = np.array([np.cos(bg["angle_rad"]), np.sin(bg["angle_rad"])])
        s = (((np.arange(width) + 0.5) / width - 0.5) * d[0])[None, :] + (
            ((np.arange(height) + 0.5) / height - 0.5) * d[1])[:, None]
        t = np.clip(s / np.sqrt(0.5) + 0.5, 0, 1)[..., None]
        return ((1 - t) * a + t * b).astype(np.float32)
    from PIL import Image

    if kind == "noise":
        cells = int(bg["noise_cells"])
        g = np.random.default_rng(bg["noise_seed"]).random((cells, cells)).astype(np.float32)
        t = np.asarray(Image.fromarray(g).resize((width, height), Image.BICUBIC))[..., None]
        return ((1 - t) * a + t * b).astype(np.float32)
    if kind == "image":
        img = _bundled_image(bg["image"])
        h, w = img.shape[:2]
        side = max(8, int(bg["crop_fraction"] * min(h, w)))
        ox = int(bg["crop_origin"][0] * (w - side))
        oy = int(bg["crop_origin"][1] * (h - side))
        crop = (img[oy:oy + side, ox:ox + side] * 255).astype(np.uint8)
        pil = Image.fromarray(crop).resize((width, height), Image.BILINEAR)
        out = _srgb_to_linear(np.asarray(pil, dtype=np.float64) / 255.0)
        if bg["image"] in GREY_TEXTURE_NAMES:
            out = out * a / max(a.max(), 1e-6)
        return np.ascontiguousarray(out[:, ::-1] if bg["flip"] else out, dtype=np.float32)
    raise ValueError(f"unknown background kind {kind!r}")


# --------------------------------------------------------------------------------------------
# Shading
# --------------------------------------------------------------------------------------------

def _normalise_rows(x: np.ndarray) -> np.ndarray:
    return x / np.sqrt(np.maximum(np.einsum("ij,ij->i", x, x), 1e-24))[:, None]


def _block_mean(x: np.ndarray, s: int) -> np.ndarray:
    """Mean over s x s pixel blocks of an (H*s, W*s, ...) array (strided adds: faster than a
    reshape-reduce over non-contiguous axes)."""
    if s == 1:
        return x.astype(np.float32)
    acc = np.zeros(x[::s, ::s].shape, np.float32)
    for i in range(s):
        for j in range(s):
            acc += x[i::s, j::s]
    return acc / (s * s)


def shade_foreground(gbuffer: GBuffer, camera: PerspectiveCamera, appearance: dict) -> np.ndarray:
    """(H, W, 3) float32 linear RGB of the surfaces (0 on background): Lambert + Blinn-Phong.

    Per pixel: ``albedo * (ambient + sum_l I_l c_l max(0, n.l)) + k_s sum_l I_l max(0, n.h)^p``
    with ``n`` the camera-facing normal, ``h`` the half vector between light and view directions.
    """
    h, w = gbuffer.shape
    out = np.zeros((h * w, 3), np.float32)
    fg = gbuffer.is_foreground.reshape(-1)
    if not fg.any():
        return out.reshape(h, w, 3)
    p_cam = gbuffer.points_camera.reshape(-1, 3)[fg].astype(np.float64)
    n_cam = gbuffer.normals_camera.reshape(-1, 3)[fg].astype(np.float64)
    back = gbuffer.is_backface.reshape(-1)[fg]
    mesh_idx = gbuffer.mesh_index.reshape(-1)[fg]
    c2w = camera.camera_to_world
    p_world = p_cam @ c2w[:3, :3].T + c2w[:3, 3]
    # Patterns follow the surface's outward side; the camera-facing normal's sign does not matter
    # for triplanar weights (they use |n|).
    n_world = n_cam @ c2w[:3, :3].T
    view = _normalise_rows(-p_cam)

    albedo = np.zeros_like(p_cam)
    spec_k = np.zeros(len(p_cam))
    shininess = np.ones(len(p_cam))
    for k, mat in enumerate(appearance["materials"]):
        sel = mesh_idx == k
        if not sel.any():
            continue
        albedo[sel] = _albedo(mat, p_world[sel], n_world[sel])
        spec_k[sel] = mat["specular"]
        shininess[sel] = mat["shininess"]
    albedo[back] *= BACKFACE_ALBEDO_FACTOR

    radiance = np.broadcast_to(np.asarray(appearance["ambient_colour"]) * appearance["ambient"],
                               albedo.shape).copy()
    specular = np.zeros_like(albedo)
    for light in appearance["lights"]:
        l_dir = np.asarray(light["direction_camera"], dtype=np.float64)
        colour = np.asarray(light["colour"]) * light["intensity"]
        ndl = np.clip(n_cam @ l_dir, 0.0, None)
        radiance += ndl[:, None] * colour
        half = _normalise_rows(view + l_dir)
        ndh = np.clip(np.einsum("ij,ij->i", n_cam, half), 0.0, None)
        specular += (spec_k * ndh ** shininess * (ndl > 0))[:, None] * colour
    out[fg] = albedo * radiance + specular
    return out.reshape(h, w, 3)


def supersampled_camera(camera: PerspectiveCamera, factor: int) -> PerspectiveCamera:
    """The same view at ``factor`` x the resolution: pixel (i, j) of ``camera`` is exactly the
    block of hi-res pixels [factor*i, factor*(i+1)) x [factor*j, factor*(j+1))."""
    s = float(factor)
    return replace(camera, fx=camera.fx * s, fy=camera.fy * s, cx=camera.cx * s, cy=camera.cy * s,
                   width=camera.width * factor, height=camera.height * factor)


def render_colour_image(meshes: Sequence[LabelledMesh], camera: PerspectiveCamera, appearance: dict,
                        backend: Backend = "auto") -> np.ndarray:
    """(H, W, 3) uint8 sRGB image of ``meshes`` under ``appearance`` (from :func:`sample_appearance`).

    Surfaces are shaded at ``appearance["supersample"]`` x resolution and box-filtered; the
    background is made at output resolution and fills each pixel's uncovered fraction (it is smooth
    or a resized photo, so finer sampling would not change it). Deterministic in its inputs: the
    sensor noise is seeded from the dict.
    """
    s = max(1, int(appearance.get("supersample", 1)))
    cam_hi = supersampled_camera(camera, s)
    g = render_gbuffer(meshes, cam_hi, "smooth", backend)
    h, w = camera.height, camera.width
    fg = _block_mean(shade_foreground(g, cam_hi, appearance), s)
    coverage = _block_mean(g.is_foreground, s)
    lin = fg + (1.0 - coverage)[..., None] * background_image(appearance["background"], w, h)
    sigma = appearance["sensor_noise_sigma"]
    if sigma > 0:
        noise_rng = np.random.default_rng(appearance["sensor_noise_seed"])
        lin += sigma * noise_rng.standard_normal(lin.shape, dtype=np.float32)
    return np.rint(_linear_to_srgb(lin) * 255.0).astype(np.uint8)
