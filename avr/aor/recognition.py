"""The static recogniser in the loop: scan -> segment -> FPFH bag -> VP-tree ranking (host NumPy).

Glue over the perception modules (avr.aor.sensor, segmentation, fpfh, vocab_tree), used for the
training views of the tree, the scans that estimate Pr(o | v, h) (avr.aor.obsmodel) and the test
scans of episodes.

Viewpoints. `ViewGrid` is the viewpoint set V(rho) of paper 2: rings of azimuths x elevations on
the hemisphere of radius rho about the point `look_height` above the object's base, every camera
looking at that point (OpenCV camera axes, image "up" = table +z, `geometry.look_at`). Index
v = elevation_index * num_azimuths + azimuth_index (elevation-major).

Yaw from a match. A VP-tree document is one training view: class c at yaw 0 seen from a camera at
azimuth a_doc about the object and some elevation. A view of class c at yaw r from azimuth a is
the view of c at yaw 0 from azimuth a - r, rotated about the object's vertical axis, and FPFH bags
are invariant to that rotation. So the document with a_doc = a_test - r stands for hypothesis
(c, r): `Recogniser.rank` turns the documents' L1 distances into a ranking of the 276 hypotheses
H(c, r) (yaw r = a_test - a_doc, rounded to the 30 degree grid), and the top document gives the
yaw estimate r_hat = a_test - a_doc. Training every yaw as well would only add copies of the same
relative geometry (with other noise draws). For a rotationally symmetric class every yaw of the
class gets the class's best distance (the yaw is undefined).

Equivariance of the observation model. For the same reason the scans of hypothesis (c, r) from a
viewpoint at azimuth a are distributed as the scans of (c, 0) from azimuth a - r, with every yaw
estimate shifted by r. With viewpoint azimuths on the 30-degree yaw grid, scans of yaw 0 from the
12 relative azimuths x the elevations give Pr(o | v, h) for all 12 yaws (avr.aor.obsmodel).

Caching. `build_recogniser(..., cache_dir=...)` stores the trained database as
`<cache_dir>/vptree-<key>.npz`, the key hashing every input (classes, grid, settings, tree size,
seed) and the source of the perception modules, so that a rerun only redoes what changed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avr.aor import fpfh, objects, segmentation, sensor
from avr.aor.vocab_tree import FeatureParams, VocabTree, VPTree

# A segment with fewer points (or no keypoint feature) is "missed": too little of the object is
# visible to describe it (the segmentation's own minimum cluster size is 20 points).
MIN_SEGMENT_POINTS = 30

# Modules whose source enters the cache keys (a code change invalidates cached stages).
_PERCEPTION_MODULES = ("objects", "geometry", "sensor", "segmentation", "fpfh", "vocab_tree",
                       "recognition")


# ----------------------------------------------------------------------------------------------
# Viewpoints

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


# ----------------------------------------------------------------------------------------------
# One scan -> one object's observation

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


# ----------------------------------------------------------------------------------------------
# The recogniser (VP-tree + document azimuths)

@dataclass(frozen=True, eq=False)
class Recogniser:
    """The VP-tree over training views of classes at yaw 0 from `train_grid`."""
    vp_tree: VPTree
    doc_azimuth: np.ndarray          # [D] rad: camera azimuth of each document (training view)
    class_ids: tuple                 # catalogue class indices in the database
    settings: PerceptionSettings
    train_grid: ViewGrid

    @property
    def doc_labels(self) -> np.ndarray:
        """[D, 3] int (class, yaw index = 0, training view index)."""
        return self.vp_tree.doc_labels

    def observe(self, scene, pose, object_xy, rng) -> Observation:
        return observe(scene, pose, object_xy, self.settings, rng)

    def distances(self, observation: Observation) -> np.ndarray:
        """L1 distance [D] in [0, 2] of the observation to every document (2 when missed)."""
        if not observation.seen:
            return np.full(self.vp_tree.num_docs, 2.0)
        return self.vp_tree.distances(observation.features)

    def hypothesis_distances(self, observation: Observation, cam_azimuth: float) -> np.ndarray:
        """Best L1 distance per hypothesis h = class * 12 + yaw_idx [276]; inf for classes not in
        the database (and everywhere when missed). Symmetric classes: the class's best for all yaws."""
        out = np.full(objects.num_hypotheses(), np.inf)
        if not observation.seen:
            return out
        dist = self.distances(observation)                                         # [D]
        cls = self.doc_labels[:, 0]
        step = 2.0 * np.pi / objects.NUM_YAWS
        r = np.round(np.mod(cam_azimuth - self.doc_azimuth, 2.0 * np.pi) / step).astype(np.int64)
        h = objects.hypothesis_index(cls, r % objects.NUM_YAWS)
        np.minimum.at(out, h, dist)
        for c in self.class_ids:
            if objects.catalogue()[c].symmetric:
                rows = slice(c * objects.NUM_YAWS, (c + 1) * objects.NUM_YAWS)
                out[rows] = out[rows].min()
        return out

    def rank(self, observation: Observation, cam_azimuth: float):
        """Ranked hypotheses: (h [M] best first, L1 distances [M]) over the M = 12 * len(class_ids)
        hypotheses of the database's classes (h = class * 12 + yaw_idx); empty when missed."""
        d = self.hypothesis_distances(observation, cam_azimuth)
        finite = np.nonzero(np.isfinite(d))[0]
        order = finite[np.argsort(d[finite], kind="stable")]
        return order, d[order]

    def classify(self, observation: Observation, cam_azimuth: float):
        """Top document as (class index, yaw estimate [rad] in [0, 2 pi)); (-1, 0.0) when missed."""
        if not observation.seen:
            return -1, 0.0
        top = int(np.argmin(self.distances(observation)))
        return int(self.doc_labels[top, 0]), float(np.mod(cam_azimuth - self.doc_azimuth[top], 2 * np.pi))

    def save(self, path) -> None:
        meta = dict(class_ids=list(self.class_ids), settings=dataclasses.asdict(self.settings),
                    train_grid=dataclasses.asdict(self.train_grid))
        self.vp_tree.save(path, extra=dict(doc_azimuth=self.doc_azimuth, meta=np.array(json.dumps(meta))))

    @classmethod
    def load(cls, path) -> "Recogniser":
        vp, extra = VPTree.load(path, return_extra=True)
        try:
            meta = json.loads(str(extra["meta"]))
            grid = meta["train_grid"]
            return cls(vp, extra["doc_azimuth"], tuple(meta["class_ids"]),
                       PerceptionSettings(**meta["settings"]),
                       ViewGrid(tuple(grid["azimuths_deg"]), tuple(grid["elevations_deg"]),
                                grid["radius"], grid["look_height"]))
        except (KeyError, TypeError) as err:
            raise ValueError(f"{path}: not a recogniser file (missing {err})") from err


# ----------------------------------------------------------------------------------------------
# Cache keys

def source_digest(modules=_PERCEPTION_MODULES) -> str:
    """sha256 of the source files of avr.aor modules (cache invalidation on code change)."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for m in modules:
        h.update((here / f"{m}.py").read_bytes())
    return h.hexdigest()


def cache_key(stage: str, inputs: dict, modules=_PERCEPTION_MODULES) -> str:
    """Short hash of a stage's inputs (JSON-able) and the perception sources."""
    text = json.dumps({"stage": stage, "inputs": inputs, "source": source_digest(modules)},
                      sort_keys=True, default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def json_default(obj):
    """json.dumps default for cache keys and metadata: dataclasses, arrays, NumPy scalars."""
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cache key: cannot encode {type(obj).__name__}")


def _progress_bar(total: int, desc: str, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, mininterval=2.0, file=sys.stderr)


# ----------------------------------------------------------------------------------------------
# Training

def train_documents(class_ids, grid: ViewGrid, settings: PerceptionSettings, seed: int,
                    progress: bool = False):
    """Training views of the VP-tree: every class at yaw 0 from every grid viewpoint, through the
    same scan -> segment -> FPFH path as test scans.

    Returns (features: list of [K_d, 33], labels [D, 3] int (class, yaw_idx = 0, view), doc
    azimuth [D] rad). Views where the object is not segmented are skipped.
    """
    poses = grid.poses()
    settings = dataclasses.replace(settings, instance_jitter=0.0)   # train on the prototypes
    feats, labels, azimuth = [], [], []
    bar = _progress_bar(len(class_ids) * grid.num, "VP-tree training views", progress)
    for c in class_ids:
        scene = single_object_scene(c)
        for k, pose in enumerate(poses):
            rng = np.random.default_rng([seed, 1, int(c), k])
            ob = observe(scene, pose, (0.0, 0.0), settings, rng)
            if bar is not None:
                bar.update(1)
            if ob.seen:
                feats.append(ob.features)
                labels.append((int(c), 0, k))
                azimuth.append(grid.azimuth[k])
    if bar is not None:
        bar.close()
    return feats, np.array(labels, np.int64).reshape(-1, 3), np.array(azimuth)


def build_recogniser(classes=None, train_grid: ViewGrid | None = None,
                     settings: PerceptionSettings | None = None, branching: int = 8, depth: int = 4,
                     seed: int = 0, cache_dir=None, progress: bool = True) -> Recogniser:
    """Train (or load from `cache_dir`) the VP-tree recogniser.

    classes: names or catalogue indices (default all 23). train_grid: default 12 azimuths x
    elevations 15/35/55/75 deg at 0.6 m looking 8 cm above the base. branching/depth: the
    vocabulary tree (Atanasov: 16 / 5; smaller default for CPU).
    """
    class_ids = tuple(range(objects.num_classes())) if classes is None else \
        tuple(objects.class_index(c) for c in classes)
    if not class_ids:
        raise ValueError("build_recogniser: no classes given")
    train_grid = train_grid or ViewGrid.ring(30.0, (15.0, 35.0, 55.0, 75.0), 0.6, 0.08)
    settings = settings or PerceptionSettings()
    path = None
    if cache_dir is not None:
        # Training ignores instance_jitter (prototypes only): it stays out of the key.
        key = cache_key("vptree", dict(classes=class_ids, grid=train_grid,
                                       settings=dataclasses.replace(settings, instance_jitter=0.0),
                                       branching=branching, depth=depth, seed=seed))
        path = Path(cache_dir) / f"vptree-{key}.npz"
        if path.is_file():
            return dataclasses.replace(Recogniser.load(path), settings=settings)
    feats, labels, azimuth = train_documents(class_ids, train_grid, settings, seed, progress)
    if not feats:
        raise ValueError("build_recogniser: no training view produced any feature (objects out of view?)")
    rng = np.random.default_rng([seed, 3])
    tree = VocabTree.build(np.concatenate(feats), branching, depth, rng, progress=False)
    vp = VPTree.build(tree, feats, labels, settings.feature_params)
    rec = Recogniser(vp, azimuth, class_ids, settings, train_grid)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.npz")
        rec.save(tmp)
        tmp.replace(path)
    return rec
