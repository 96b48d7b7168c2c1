"""Pinhole camera in the OpenCV convention (see docs/conventions.md).

Camera frame: +x right, +y down, +z forward (into the scene). Pixel (col, row) = (u, v); the centre
of pixel (i, j) is at continuous coordinates (i + 0.5, j + 0.5), so an image of width W spans
u in [0, W]. Projection: u = fx * x / z + cx, v = fy * y / z + cy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PerspectiveCamera:
    """Intrinsics in pixels and a world-to-camera rigid transform.

    Attributes:
        fx, fy, cx, cy: focal lengths and principal point, pixels.
        width, height: image size, pixels.
        world_to_camera: (4, 4) float64 rigid transform, world (metres, Z-up) -> camera (OpenCV).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_camera: np.ndarray

    def __post_init__(self) -> None:
        m = np.asarray(self.world_to_camera, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"world_to_camera must be (4, 4), got {m.shape}")
        object.__setattr__(self, "world_to_camera", m)

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) K matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_to_world(self) -> np.ndarray:
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
        return out

    @property
    def center_world(self) -> np.ndarray:
        return self.camera_to_world[:3, 3]

    def world_to_camera_points(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) camera-frame points."""
        p = np.asarray(points_world, dtype=np.float64)
        return p @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points -> ((N, 2) pixel coordinates (u, v), (N,) depth z in metres)."""
        pc = self.world_to_camera_points(points_world)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * pc[:, 0] / z + self.cx
            v = self.fy * pc[:, 1] / z + self.cy
        return np.stack([u, v], axis=1), z

    def to_dict(self) -> dict:
        return {
            "model": "pinhole_opencv",
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "width": self.width, "height": self.height,
            "world_to_camera": self.world_to_camera.tolist(),
        }

    @staticmethod
    def from_dict(d: dict) -> "PerspectiveCamera":
        return PerspectiveCamera(
            float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
            int(d["width"]), int(d["height"]), np.asarray(d["world_to_camera"], dtype=np.float64),
        )

    @staticmethod
    def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray, fov_y_deg: float,
                width: int, height: int) -> "PerspectiveCamera":
        """Camera at ``eye`` looking at ``target``; ``up`` is the world direction that appears up."""
        eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)  # camera +x (right) = forward x up, since camera +y points down
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("look_at: up is parallel to the viewing direction")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        r = np.stack([x, y, z], axis=0)
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = -r @ eye
        f = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2.0)
        return PerspectiveCamera(f, f, width / 2.0, height / 2.0, width, height, m)
