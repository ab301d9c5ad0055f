"""One scan -> one object's description (stages scene -> sensor -> segmentation -> features).

`observe` scans the whole tabletop (avr.aor.sensor), segments it (avr.aor.segmentation: table
plane removal + Euclidean clustering), picks the cluster of the object expected at a given table
position and describes it by its FPFH bag (avr.aor.fpfh). `locate_objects` gives those expected
positions from an overview scan (segment centroids), so that nothing downstream reads the true
object positions. Host NumPy.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from avr.aor import fpfh, objects, segmentation, sensor
from avr.aor.fpfh import FeatureParams

# A segment with fewer points (or no keypoint feature) is "missed": too little of the object is
# visible to describe it (the segmentation's own minimum cluster size is 20 points).
MIN_SEGMENT_POINTS = 30


@dataclass(frozen=True)
class PerceptionSettings:
    """Camera, noise and FPFH front end of the recogniser."""
    width: int = 160
    height: int = 120
    noise: bool = True
    normal_radius: float = fpfh.NORMAL_RADIUS
    fpfh_radius: float = fpfh.FEATURE_RADIUS
    keypoint_leaf: float = fpfh.KEYPOINT_LEAF
    segment_gate: float = 0.08       # m: the segment nearest the object centre, within this
    cluster_radius: float = 0.015    # m: Euclidean clustering distance (segmentation)
    # Intra-class variation of test objects: every scan by `observe` sees each object scaled by
    # 1 + instance_jitter * N(0, 1) (clipped to +-2.5 sigma) radially and, independently,
    # vertically. Training views (`train_documents`) always use the prototypes (jitter 0), as
    # the VP-tree is trained on the class models M_c and tested on real instances.
    instance_jitter: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.instance_jitter < 0.4:
            raise ValueError(f"PerceptionSettings: instance_jitter must be in [0, 0.4), got "
                             f"{self.instance_jitter}")

    @property
    def intrinsics(self) -> sensor.Intrinsics:
        return sensor.Intrinsics.d415(self.width, self.height)

    @property
    def depth_noise(self) -> sensor.DepthNoise:
        return sensor.DepthNoise() if self.noise else sensor.DepthNoise.none()

    @property
    def feature_params(self) -> FeatureParams:
        return FeatureParams(self.normal_radius, self.fpfh_radius, self.keypoint_leaf)


@dataclass(frozen=True)
class Observation:
    """What one scan tells about one object."""
    features: np.ndarray   # [K, 33] FPFH bag of the object's segment (K = 0: missed)
    centroid: np.ndarray   # [3] segment centroid, table frame (NaN when missed)
    num_points: int = 0    # points in the segment

    @property
    def seen(self) -> bool:
        return self.features.shape[0] > 0


def describe_segment(points, camera_position, settings: PerceptionSettings) -> Observation:
    """FPFH bag of an already segmented object cloud [P, 3]."""
    points = np.asarray(points, np.float64)
    if len(points) < MIN_SEGMENT_POINTS:
        return Observation(np.zeros((0, fpfh.FPFH_DIM)), np.full(3, np.nan), len(points))
    feats = settings.feature_params.bag(points, camera_position)
    if feats.shape[0] == 0:
        return Observation(feats, np.full(3, np.nan), len(points))
    return Observation(feats, points.mean(0), len(points))


def jitter_scene(scene: objects.Scene, jitter: float, rng) -> objects.Scene:
    """The scene with every object's radial and height scale multiplied by 1 + jitter * N(0, 1)
    (clipped to +-2.5 sigma), drawn from rng."""
    if jitter <= 0:
        return scene
    z = np.clip(rng.standard_normal((len(scene.objects), 2)), -2.5, 2.5)
    placed = tuple(dataclasses.replace(po, radial_scale=po.radial_scale * (1 + jitter * a),
                                       height_scale=po.height_scale * (1 + jitter * b))
                   for po, (a, b) in zip(scene.objects, z))
    return dataclasses.replace(scene, objects=placed)


def observe(scene: objects.Scene, pose, object_xy, settings: PerceptionSettings, rng) -> Observation:
    """Scan the whole scene (table included), segment it (table-plane removal + Euclidean
    clustering) and describe the segment of the object expected at `object_xy` [2] (the cluster
    whose centroid is nearest in the table plane, within settings.segment_gate).

    With settings.instance_jitter > 0 every object is first rescaled at random (`jitter_scene`).
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    scene = jitter_scene(scene, settings.instance_jitter, rng)
    cloud = sensor.scan(scene, pose, rng=rng, noise=settings.depth_noise,
                        intrinsics=settings.intrinsics, include_table=True)
    missed = Observation(np.zeros((0, fpfh.FPFH_DIM)), np.full(3, np.nan), 0)
    if len(cloud.points) == 0:
        return missed
    clusters = segmentation.segment_scene(cloud.points, radius=settings.cluster_radius)
    if not clusters:
        return missed
    xy = np.asarray(object_xy, np.float64)[:2]
    gaps = np.array([np.hypot(*(c.centroid[:2] - xy)) for c in clusters])
    best = int(np.argmin(gaps))
    if gaps[best] > settings.segment_gate:
        return missed
    return describe_segment(clusters[best].points, cloud.camera_position, settings)


def single_object_scene(class_idx: int, yaw: float = 0.0, xy=(0.0, 0.0)) -> objects.Scene:
    return objects.Scene((objects.PlacedObject(int(class_idx), float(xy[0]), float(xy[1]),
                                               float(yaw)),))


def locate_objects(scene: objects.Scene, pose, settings: PerceptionSettings, rng) -> np.ndarray:
    """Object positions [N, 2] (table frame) estimated from one overview scan of the scene: the
    table-plane centroids of the segments (largest first). With settings.instance_jitter > 0 the
    scene is the jittered one, as for every test scan.

    The recognition episodes centre each object's hemisphere and pick its segment by these
    estimates, never by the true positions."""
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    scene = jitter_scene(scene, settings.instance_jitter, rng)
    cloud = sensor.scan(scene, pose, rng=rng, noise=settings.depth_noise,
                        intrinsics=settings.intrinsics, include_table=True)
    if len(cloud.points) == 0:
        return np.zeros((0, 2))
    clusters = segmentation.segment_scene(cloud.points, radius=settings.cluster_radius)
    clusters = sorted(clusters, key=lambda c: -len(c.points))
    return np.array([c.centroid[:2] for c in clusters]).reshape(-1, 2)
