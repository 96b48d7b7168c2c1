"""Random perspective cameras looking at a subject (paper §3.2: paired images from varied views).

World frame per docs/conventions.md: Z up, the subject faces -Y. Azimuth 0 is the front view (camera
on the -Y side looking toward +Y); positive azimuth turns the camera toward the subject's left (+X).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from garverse.core.camera import PerspectiveCamera


@dataclass(frozen=True)
class CameraConfig:
    """How random cameras are drawn."""

    width: int = 512
    """Image width, pixels."""
    height: int = 512
    """Image height, pixels."""
    front_azimuth_deg: tuple[float, float] = (-35.0, 35.0)
    """Azimuth range of ordinary (front-ish) views; 0 = facing the subject."""
    side_probability: float = 0.15
    """Probability of a side view (azimuth +-90 deg, jittered by ``side_jitter_deg``)."""
    back_probability: float = 0.1
    """Probability of a back view (azimuth 180 deg, jittered by ``side_jitter_deg``)."""
    side_jitter_deg: float = 20.0
    """Half-range of the uniform jitter around side and back azimuths."""
    elevation_deg: tuple[float, float] = (-10.0, 25.0)
    """Camera elevation above the horizontal through the look-at point (positive = from above)."""
    fov_y_deg: tuple[float, float] = (30.0, 55.0)
    """Vertical field of view range (sets the focal length)."""
    fill_fraction: tuple[float, float] = (0.6, 0.9)
    """Fraction of the frame the subject's projected bounding box fills (the larger of its
    height/H and width/W)."""
    roll_deg: float = 4.0
    """Half-range of the uniform roll about the optical axis."""
    target_jitter: float = 0.03
    """Look-at point jitter, as a fraction of the bounding-box diagonal."""

    def __post_init__(self) -> None:
        if self.side_probability + self.back_probability > 1.0:
            raise ValueError("side_probability + back_probability must be <= 1")
        lo, hi = self.fill_fraction
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(f"fill_fraction must satisfy 0 < lo <= hi < 1, got {self.fill_fraction}")


def _bbox_corners(bbox_min: np.ndarray, bbox_max: np.ndarray) -> np.ndarray:
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.where(idx == 0, bbox_min, bbox_max)


def _camera_at(target: np.ndarray, direction: np.ndarray, distance: float, roll_rad: float,
               focal: float, width: int, height: int) -> PerspectiveCamera:
    base = PerspectiveCamera.look_at(target + distance * direction, target, np.array([0.0, 0.0, 1.0]),
                                     90.0, width, height)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    roll = np.eye(4)
    roll[:2, :2] = [[c, -s], [s, c]]
    return PerspectiveCamera(focal, focal, width / 2.0, height / 2.0, width, height,
                             roll @ base.world_to_camera)


def sample_camera(rng: np.random.Generator, bbox_min: np.ndarray, bbox_max: np.ndarray,
                  config: CameraConfig = CameraConfig(),
                  points_world: np.ndarray | None = None) -> PerspectiveCamera:
    """Draw a camera looking at the world-frame box ``[bbox_min, bbox_max]`` (metres).

    The distance makes the projected extent fill the drawn fraction of the frame
    (:func:`frame_camera`): the extent of ``points_world`` (e.g. the subject's vertices) when
    given, else of the box's corners, which overstates the subject (it never leaves the frame).
    """
    bbox_min = np.asarray(bbox_min, dtype=np.float64)
    bbox_max = np.asarray(bbox_max, dtype=np.float64)
    diag = float(np.linalg.norm(bbox_max - bbox_min))

    kind = rng.random()
    if kind < config.side_probability:
        az = rng.choice([-90.0, 90.0]) + rng.uniform(-config.side_jitter_deg, config.side_jitter_deg)
    elif kind < config.side_probability + config.back_probability:
        az = 180.0 + rng.uniform(-config.side_jitter_deg, config.side_jitter_deg)
    else:
        az = rng.uniform(*config.front_azimuth_deg)
    el = rng.uniform(*config.elevation_deg)
    fov = rng.uniform(*config.fov_y_deg)
    fill = rng.uniform(*config.fill_fraction)
    roll = np.deg2rad(rng.uniform(-config.roll_deg, config.roll_deg))
    target = 0.5 * (bbox_min + bbox_max) + rng.uniform(-1.0, 1.0, 3) * config.target_jitter * diag

    return frame_camera(bbox_min, bbox_max, az, el, fov, fill, config.width, config.height,
                        roll_deg=np.rad2deg(roll), target=target, points_world=points_world)


def frame_camera(bbox_min: np.ndarray, bbox_max: np.ndarray, azimuth_deg: float, elevation_deg: float,
                 fov_y_deg: float, fill: float, width: int, height: int, roll_deg: float = 0.0,
                 target: np.ndarray | None = None,
                 points_world: np.ndarray | None = None) -> PerspectiveCamera:
    """Camera looking at ``target`` (default: the box centre) from the given azimuth / elevation,
    at the distance where the projected extent of ``points_world`` (default: the box's corners)
    fills ``fill`` of the frame: max(extent_u / W, extent_v / H) = fill.

    The distance is solved by bisection (the projected extent falls monotonically with distance);
    the principal point is the image centre, the focal length follows from ``fov_y_deg``.
    """
    bbox_min = np.asarray(bbox_min, dtype=np.float64)
    bbox_max = np.asarray(bbox_max, dtype=np.float64)
    corners = (_bbox_corners(bbox_min, bbox_max) if points_world is None
               else np.asarray(points_world, dtype=np.float64).reshape(-1, 3))
    diag = float(np.linalg.norm(bbox_max - bbox_min))
    if target is None:
        target = 0.5 * (bbox_min + bbox_max)
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    direction = np.array([np.sin(a) * np.cos(e), -np.cos(a) * np.cos(e), np.sin(e)])
    focal = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    roll = np.deg2rad(roll_deg)

    # Distance only moves the camera along `direction`, so the rotation is fixed: precompute the
    # points in the rotated frame and bisect on the translation alone. The extent falls
    # monotonically with distance; at lo the points fill more than asked (or lie behind the
    # camera), at hi less.
    rot = _camera_at(target, direction, 1.0, roll, focal, width, height).world_to_camera[:3, :3]
    rel = (corners - target) @ rot.T        # points relative to the target, camera axes
    back = rot @ direction                   # camera moves by -distance * back in camera axes
    scale = np.array([focal / width, focal / height])

    def fill_at(distance: float) -> float:
        pc = rel + distance * (-back)
        if np.any(pc[:, 2] <= 0):
            return np.inf
        uv = pc[:, :2] / pc[:, 2:3]
        return float(np.max((uv.max(axis=0) - uv.min(axis=0)) * scale))

    lo, hi = 1e-3, max(diag, 1e-3)
    while fill_at(hi) > fill:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if fill_at(mid) > fill:
            lo = mid
        else:
            hi = mid
    return _camera_at(target, direction, hi, roll, focal, width, height)

