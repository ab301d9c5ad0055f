"""The viewpoint set V(rho) of paper 2 (stage: where the sensor can be).

`ViewGrid`: rings of azimuths x elevations on the hemisphere of radius rho about the point
`look_height` above the object's base, every camera looking at that point (OpenCV camera axes,
image "up" = table +z, `geometry.look_at`). Index v = elevation_index * num_azimuths +
azimuth_index (elevation-major). The hemisphere is centred on an object position given by the
caller: in the experiment, the position *estimated* from an overview scan (avr.aor.features.locate_objects).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avr.aor import sensor


@dataclass(frozen=True)
class ViewGrid:
    """Viewpoints on rings of a hemisphere: azimuths [deg] x elevations [deg], radius [m], looking
    at the point `look_height` [m] above the object's base. v = elevation_idx * A + azimuth_idx."""
    azimuths_deg: tuple
    elevations_deg: tuple
    radius: float = 0.6
    look_height: float = 0.0

    def __post_init__(self):
        az = tuple(float(a) for a in self.azimuths_deg)
        el = tuple(float(e) for e in self.elevations_deg)
        if not az or not el:
            raise ValueError(f"ViewGrid: azimuths {az} and elevations {el} must be non-empty")
        if not all(0.0 < e < 90.0 for e in el):
            raise ValueError(f"ViewGrid: elevations must be in (0, 90) degrees, got {el}")
        if not self.radius > 0:
            raise ValueError(f"ViewGrid: radius must be > 0, got {self.radius}")
        object.__setattr__(self, "azimuths_deg", az)
        object.__setattr__(self, "elevations_deg", el)
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "look_height", float(self.look_height))

    @classmethod
    def ring(cls, azimuth_step_deg: float, elevations_deg, radius: float = 0.6,
             look_height: float = 0.0) -> "ViewGrid":
        """Azimuths 0, step, ..., < 360 at each elevation."""
        n = int(round(360.0 / azimuth_step_deg))
        if n < 1 or abs(n * azimuth_step_deg - 360.0) > 1e-6:
            raise ValueError(f"ViewGrid.ring: azimuth step {azimuth_step_deg} must divide 360")
        return cls(tuple(azimuth_step_deg * np.arange(n)), tuple(elevations_deg), radius, look_height)

    @property
    def num_azimuths(self) -> int:
        return len(self.azimuths_deg)

    @property
    def num_elevations(self) -> int:
        return len(self.elevations_deg)

    @property
    def num(self) -> int:
        return self.num_azimuths * self.num_elevations

    @property
    def azimuth_index(self) -> np.ndarray:
        """[V] index into azimuths_deg."""
        return np.tile(np.arange(self.num_azimuths), self.num_elevations)

    @property
    def elevation_index(self) -> np.ndarray:
        """[V] index into elevations_deg."""
        return np.repeat(np.arange(self.num_elevations), self.num_azimuths)

    @property
    def azimuth(self) -> np.ndarray:
        """[V] radians, elevation-major (all azimuths of the lowest ring first)."""
        return np.deg2rad(np.asarray(self.azimuths_deg))[self.azimuth_index]

    @property
    def elevation(self) -> np.ndarray:
        """[V] radians."""
        return np.deg2rad(np.asarray(self.elevations_deg))[self.elevation_index]

    def centre(self, base_xy=(0.0, 0.0)) -> np.ndarray:
        """The hemisphere's centre [3] for an object standing at base_xy (table frame)."""
        base_xy = np.asarray(base_xy, np.float64)
        if base_xy.shape != (2,):
            raise ValueError(f"ViewGrid: base_xy must be (x, y), got shape {base_xy.shape}")
        return np.array([base_xy[0], base_xy[1], self.look_height])

    def poses(self, base_xy=(0.0, 0.0)) -> np.ndarray:
        """Camera poses T_table_camera [V, 4, 4] (OpenCV axes) around an object at base_xy."""
        c = self.centre(base_xy)
        return np.stack([sensor.viewpoint_pose(a, e, self.radius, c)
                         for a, e in zip(self.azimuth, self.elevation)])

    def positions(self, base_xy=(0.0, 0.0)) -> np.ndarray:
        """Sensor positions [V, 3] (table frame)."""
        return self.poses(base_xy)[:, :3, 3]


def camera_azimuth(camera_position, object_xy) -> float:
    """Azimuth [rad] of the camera about the object's vertical axis (table frame)."""
    d = np.asarray(camera_position, np.float64)[:2] - np.asarray(object_xy, np.float64)[:2]
    return float(np.arctan2(d[1], d[0]))
