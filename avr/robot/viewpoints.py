"""Candidate camera viewpoints V(rho): an even spread on the upper hemisphere around an object.

Paper 2 restricts the sensor to viewpoints "uniformly sampled on the surface of a hemisphere of
radius rho centered at the location of the object", optical axis through the object centroid,
rho = 0.6 m. Points here are a Fibonacci (golden-angle) lattice on the spherical zone between two
elevations: equal-area bands in height, golden-angle steps in azimuth, so every point covers about
the same area for any count.

Camera frame convention (OpenCV, as the `camera` site of avr.robot.mjcf): z along the optical axis
(towards the centre), x to the image right, y to the image bottom. Roll about the optical axis is
fixed by requiring x to be horizontal (the azimuth tangent), so the image "up" points up the
hemisphere; IK may add a roll about z (see avr.robot.ik.solve_ik, roll_samples).
"""
from __future__ import annotations

import dataclasses

import numpy as np

# Object centroid in the robot base frame (m): on a table in front of the robot, 5 cm above the
# base plane (the base is mounted on the table top). Our choice; paper 2 does not give it.
DEFAULT_CENTRE = (0.45, 0.0, 0.05)
GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclasses.dataclass(frozen=True)
class Viewpoints:
    """V camera poses in the robot base frame."""
    position: np.ndarray    # [V, 3] camera optical centre (m)
    rotation: np.ndarray    # [V, 3, 3] camera axes as columns (x right, y down, z optical axis)
    azimuth: np.ndarray     # [V] rad, about the centre, from base +x
    elevation: np.ndarray   # [V] rad above the horizontal through the centre
    centre: np.ndarray      # [3] the point every optical axis passes through
    radius: float

    def __len__(self) -> int:
        return len(self.position)

    @property
    def poses(self) -> np.ndarray:
        """Homogeneous transforms [V, 4, 4] (camera frame -> base frame)."""
        t = np.zeros((len(self), 4, 4))
        t[:, :3, :3] = self.rotation
        t[:, :3, 3] = self.position
        t[:, 3, 3] = 1.0
        return t


def look_at_rotation(position, centre, azimuth) -> np.ndarray:
    """Camera axes [V, 3, 3] at position [V, 3] looking at centre [3]; x = azimuth tangent."""
    z = np.asarray(centre)[None, :] - np.asarray(position)
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.stack([-np.sin(azimuth), np.cos(azimuth), np.zeros_like(azimuth)], axis=-1)
    x -= np.sum(x * z, axis=-1, keepdims=True) * z          # exact orthogonality for any centre
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def hemisphere_viewpoints(n: int, radius: float = 0.6, centre=DEFAULT_CENTRE, *,
                          min_elevation_deg: float = 15.0, max_elevation_deg: float = 90.0,
                          azimuth_offset_deg: float = 0.0) -> Viewpoints:
    """n viewpoints spread evenly (equal area) on the spherical zone of `radius` around `centre`
    between the two elevations (degrees above the horizontal), each looking at the centre.

    The table pose enters through `centre` (object centroid in the robot base frame) and the
    minimum elevation (keeps the camera above the table top).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"hemisphere_viewpoints: n={n!r}, expected a positive integer")
    if not radius > 0:
        raise ValueError(f"hemisphere_viewpoints: radius={radius!r} m, expected > 0")
    if not -90.0 <= min_elevation_deg < max_elevation_deg <= 90.0:
        raise ValueError(f"hemisphere_viewpoints: elevations [{min_elevation_deg}, "
                         f"{max_elevation_deg}] deg, expected -90 <= min < max <= 90")
    centre = np.asarray(centre, np.float64)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise ValueError(f"hemisphere_viewpoints: centre={centre.tolist()}, expected 3 finite m")
    n = int(n)
    z_lo, z_hi = np.sin(np.radians(min_elevation_deg)), np.sin(np.radians(max_elevation_deg))
    k = np.arange(n)
    height = z_hi - (k + 0.5) / n * (z_hi - z_lo)            # equal-area bands, top first
    elevation = np.arcsin(height)
    azimuth = np.mod(np.radians(azimuth_offset_deg) + k * GOLDEN_ANGLE, 2.0 * np.pi)
    direction = np.stack([np.cos(elevation) * np.cos(azimuth),
                          np.cos(elevation) * np.sin(azimuth), height], axis=-1)  # [V, 3]
    position = centre + radius * direction
    return Viewpoints(position=position, rotation=look_at_rotation(position, centre, azimuth),
                      azimuth=azimuth, elevation=elevation, centre=centre, radius=float(radius))


def roll_about_optical_axis(rotation, roll) -> np.ndarray:
    """Camera axes [..., 3, 3] rotated by roll [...] (rad) about their own z: R Rz(roll)."""
    c, s = np.cos(roll), np.sin(roll)
    rz = np.zeros(np.shape(roll) + (3, 3))
    rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1] = c, -s, s, c
    rz[..., 2, 2] = 1.0
    return np.asarray(rotation) @ rz
