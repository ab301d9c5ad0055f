"""The static recogniser in the loop: scan -> segment -> FPFH bag -> VP-tree top match (host NumPy).

Glue over the perception modules (avr.aor.sensor, segmentation, fpfh, vocab_tree), used for the
training views of the tree, the scans that estimate Pr(o | v, h) and the test scans of episodes.

Yaw from a match. A VP-tree document is one training view: class c at yaw 0 seen from a camera at
azimuth a_doc (about the object) and some elevation. FPFH bags are invariant to rotating the whole
scene, so a test segment of an object at yaw r seen from azimuth a_test looks like the documents
with a_doc = a_test - r: the top document gives the yaw estimate r_hat = a_test - a_doc. Training
every yaw as well would only add copies of the same relative geometry.

Equivariance of the observation model. For the same reason the scans of hypothesis (c, r) from a
viewpoint at azimuth a are distributed as the scans of (c, 0) from azimuth a - r, with every yaw
estimate shifted by r. With viewpoint azimuths on the 30-degree yaw grid, scans of yaw 0 from the
12 relative azimuths x the elevations give Pr(o | v, h) for all 12 yaws (avr.aor.obsmodel).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avr.aor import fpfh, objects, segmentation, sensor

# A segment with fewer points (or no keypoint feature) is "missed": too little of the object is
# visible to describe it (the segmentation's own minimum cluster size is 20 points).
MIN_SEGMENT_POINTS = 30


@dataclass(frozen=True)
class ViewGrid:
    """Viewpoints on rings of a hemisphere about a centre: azimuths [deg] x elevations [deg]."""
    azimuths_deg: tuple
    elevations_deg: tuple
    radius: float

    @property
    def azimuth(self) -> np.ndarray:
        """[V] radians, elevation-major (all azimuths of the lowest ring first)."""
        return np.deg2rad(np.tile(np.asarray(self.azimuths_deg, np.float64), len(self.elevations_deg)))

    @property
    def elevation(self) -> np.ndarray:
        return np.deg2rad(np.repeat(np.asarray(self.elevations_deg, np.float64), len(self.azimuths_deg)))

    @property
    def num(self) -> int:
        return len(self.azimuths_deg) * len(self.elevations_deg)

    def poses(self, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Camera poses T_table_camera [V, 4, 4] looking at `centre`."""
        return np.stack([sensor.viewpoint_pose(a, e, self.radius, centre)
                         for a, e in zip(self.azimuth, self.elevation)])

    def positions(self, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Sensor positions [V, 3]."""
        return self.poses(centre)[:, :3, 3]


@dataclass(frozen=True)
class PerceptionSettings:
    width: int = 160
    height: int = 120
    noise: bool = True
    normal_radius: float = fpfh.NORMAL_RADIUS
    fpfh_radius: float = fpfh.FEATURE_RADIUS
    keypoint_leaf: float = fpfh.KEYPOINT_LEAF
    segment_gate: float = 0.08       # m: the segment nearest the object centre, within this

    @property
    def intrinsics(self) -> sensor.Intrinsics:
        return sensor.Intrinsics.d415(self.width, self.height)

    @property
    def depth_noise(self) -> sensor.DepthNoise:
        return sensor.DepthNoise() if self.noise else sensor.DepthNoise.none()


@dataclass(frozen=True)
class Observation:
    """What one scan tells about one object."""
    features: np.ndarray   # [K, 33] FPFH bag of the object's segment (K = 0: missed)
    centroid: np.ndarray   # [3] segment centroid (NaN when missed)

    @property
    def seen(self) -> bool:
        return self.features.shape[0] > 0


def observe(scene: objects.Scene, pose, centre, settings: PerceptionSettings, rng) -> Observation:
    """Scan the whole scene (table included), segment it, describe the segment of the object
    standing at `centre` (the cluster whose centroid is nearest it in the table plane)."""
    cloud = sensor.scan(scene, pose, rng=rng, noise=settings.depth_noise,
                        intrinsics=settings.intrinsics, include_table=True)
    missed = Observation(np.zeros((0, fpfh.FPFH_DIM)), np.full(3, np.nan))
    if len(cloud.points) == 0:
        return missed
    clusters = segmentation.segment_scene(cloud.points)
    if not clusters:
        return missed
    centre = np.asarray(centre, np.float64)
    gaps = [np.hypot(*(c.centroid[:2] - centre[:2])) for c in clusters]
    best = int(np.argmin(gaps))
    segment = clusters[best]
    if gaps[best] > settings.segment_gate or segment.size < MIN_SEGMENT_POINTS:
        return missed
    feats = fpfh.fpfh_bag(segment.points, cloud.camera_position, settings.normal_radius,
                          settings.fpfh_radius, settings.keypoint_leaf)
    if feats.shape[0] == 0:
        return missed
    return Observation(feats, segment.centroid)


def single_object_scene(class_idx: int, yaw: float = 0.0, xy=(0.0, 0.0)) -> objects.Scene:
    return objects.Scene((objects.PlacedObject(int(class_idx), float(xy[0]), float(xy[1]),
                                               float(yaw)),))


def train_documents(class_ids, grid: ViewGrid, settings: PerceptionSettings, seed: int,
                    progress=None):
    """Training views of the VP-tree: every class at yaw 0 from every grid viewpoint.

    Returns (features: list of [K_d, 33], labels [D, 3] int (class, yaw_idx = 0, view), doc
    azimuth [D] rad). Views where the object is not segmented are skipped.
    """
    poses = grid.poses()
    feats, labels, azimuth = [], [], []
    for c in class_ids:
        scene = single_object_scene(c)
        for k, pose in enumerate(poses):
            rng = np.random.default_rng([seed, 1, int(c), k])
            ob = observe(scene, pose, (0.0, 0.0, 0.0), settings, rng)
            if progress is not None:
                progress()
            if ob.seen:
                feats.append(ob.features)
                labels.append((int(c), 0, k))
                azimuth.append(grid.azimuth[k])
    return feats, np.array(labels, np.int64).reshape(-1, 3), np.array(azimuth)


def classify(vp_tree, doc_labels, doc_azimuth, observation: Observation, camera_azimuth: float):
    """Top match as (class, yaw [rad]); class -1 when the object was missed."""
    if not observation.seen:
        return -1, 0.0
    ranked, _, _ = vp_tree.query(observation.features, top=1)
    top = int(ranked[0])
    return int(doc_labels[top, 0]), float(np.mod(camera_azimuth - doc_azimuth[top], 2 * np.pi))
