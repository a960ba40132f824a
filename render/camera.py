"""Pinhole cameras in the OpenCV convention, and the protocol's camera sampler.

Frames (``docs/protocol.md``):

- camera frame: x right, y down, z forward (OpenCV);
- ``R`` is world-to-camera: ``x_cam = R @ x_world + t`` with ``t = -R @ C``, ``C`` the
  camera centre in world coordinates;
- pixels: a point projecting to continuous ``(u, v)`` lies in pixel
  ``(floor(u), floor(v))``; the principal point of a square image of side W is
  ``(W/2, W/2)``, the corner between the four centre pixels.

In-plane rotation: turning the *image* counter-clockwise on screen by ``theta`` about its
centre gives the same image as the camera ``R' = Rz(-theta) @ R`` (see
:func:`inplane_rotation`). The minus sign is because the image y axis points down, so
the mathematically positive rotation of the (x, y) camera plane looks clockwise on screen;
``tests/test_render_camera.py`` checks it against ``cv2.getRotationMatrix2D``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Camera:
    """One view's camera: intrinsics ``K`` (3, 3), world-to-camera ``R`` (3, 3) and ``t`` (3,)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: int

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates, ``C = -R^T t`` (3,)."""
        return -self.R.T @ self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depths (N,) of world points (N, 3)."""
        return project_points(self.K, self.R, self.t, points)


def intrinsics(image_size: int, hfov_deg: float) -> np.ndarray:
    """K (3, 3) of a square image from its horizontal field of view.

    ``f = (W/2) / tan(hfov/2)``, ``cx = cy = W/2``. 49.1 deg is a 35 mm lens on a 32 mm
    sensor, the protocol's camera.
    """
    if image_size <= 0 or not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"intrinsics: need image_size > 0 and 0 < hfov_deg < 180, got {image_size}, {hfov_deg}")
    f = (image_size / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    c = image_size / 2.0
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def look_at(position: np.ndarray, target: np.ndarray = np.zeros(3), up: np.ndarray = WORLD_UP) -> np.ndarray:
    """World-to-camera R (3, 3), OpenCV axes, of a camera at ``position`` looking at ``target``.

    Rows of R are the camera axes in world coordinates: x right, y down, z forward. The
    image's "up" is the projection of ``up`` (world +z); straight above or below the
    target, where that is undefined, world +y is used instead.
    """
    position = np.asarray(position, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - position
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise ValueError("look_at: camera position coincides with the target")
    z = forward / norm
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along the up vector
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # completes a right-handed frame; points "down" in the image
    return np.stack([x, y, z])


def rot_z(theta_rad: float) -> np.ndarray:
    """Rotation (3, 3) by ``theta`` about the camera's z (optical) axis."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def inplane_rotation(theta_deg: float) -> np.ndarray:
    """Left factor for R of an image turned counter-clockwise on screen by ``theta_deg``.

    ``R_rotated_image = inplane_rotation(theta) @ R = Rz(-theta) @ R``. Matches
    ``cv2.warpAffine(img, cv2.getRotationMatrix2D(centre, theta, 1), ...)``.
    """
    return rot_z(-np.deg2rad(theta_deg))


def make_camera(position: np.ndarray, image_size: int, hfov_deg: float, roll_deg: float = 0.0) -> Camera:
    """A camera at ``position`` looking at the origin, image turned by ``roll_deg`` (CCW on screen)."""
    R = look_at(position)
    if roll_deg:
        R = inplane_rotation(roll_deg) @ R
    position = np.asarray(position, dtype=np.float64)
    return Camera(K=intrinsics(image_size, hfov_deg), R=R, t=-R @ position, image_size=image_size)


def sample_directions(rng: np.random.Generator, n: int,
                      elevation_range_deg: tuple[float, float] | None = None) -> np.ndarray:
    """n unit vectors (n, 3) uniform on the sphere, or on the zone between two elevations.

    Archimedes: z = sin(elevation) uniform in [sin lo, sin hi] and azimuth uniform is
    uniform in area on that zone; the full range [-90, 90] is the whole sphere.
    """
    lo, hi = elevation_range_deg if elevation_range_deg is not None else (-90.0, 90.0)
    z = rng.uniform(np.sin(np.deg2rad(lo)), np.sin(np.deg2rad(hi)), size=n)
    azimuth = rng.uniform(0.0, 2.0 * np.pi, size=n)
    r_xy = np.sqrt(np.clip(1.0 - z ** 2, 0.0, None))
    return np.stack([r_xy * np.cos(azimuth), r_xy * np.sin(azimuth), z], axis=1)


def sample_cameras(rng: np.random.Generator, n: int, image_size: int, hfov_deg: float = 49.1,
                   radius_range: tuple[float, float] = (1.5, 2.2),
                   elevation_range_deg: tuple[float, float] | None = None,
                   roll_range_deg: tuple[float, float] | None = None) -> list[Camera]:
    """The protocol's cameras: direction uniform on the sphere, radius U[lo, hi], looking at the origin.

    Draw order is fixed (directions, radii, then rolls if enabled), so a given generator
    state always yields the same cameras.
    """
    directions = sample_directions(rng, n, elevation_range_deg)
    radii = rng.uniform(radius_range[0], radius_range[1], size=n)
    rolls = (rng.uniform(roll_range_deg[0], roll_range_deg[1], size=n) if roll_range_deg is not None
             else np.zeros(n))
    return [make_camera(d * r, image_size, hfov_deg, roll) for d, r, roll in zip(directions, radii, rolls)]


def project_points(K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3): pixel coordinates (N, 2) and camera-frame depths z (N,)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"project_points: points must be (N, 3), got {points.shape}")
    cam = points @ R.T + t  # (N, 3) camera frame
    uvw = cam @ K.T  # (N, 3)
    return uvw[:, :2] / uvw[:, 2:3], cam[:, 2]
