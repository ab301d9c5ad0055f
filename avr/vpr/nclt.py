"""NCLT loader (University of Michigan North Campus Long-Term dataset) for users who have the data.

Layout (facts in ../shared/reference/nclt.md):

    <root>/<session>/lb3/Cam{0..5}/<utime>.tiff     RGB 1616 x 1232, stored sideways
    <root>/<session>/groundtruth_<session>.csv       (or <root>/groundtruth_<session>.csv)
                                                     no header: utime [us], x, y, z, roll, pitch, yaw

Pipeline (`load_workspace`): list a camera's images (file name = capture utime), read the ground
truth (NaN rows dropped), match every image to the nearest pose in time (images farther than
`max_dt_s` from any pose are dropped), cut a stretch of the trajectory by travel distance into C
equal routes, pick L frames per route equally spaced in travel distance, and load them rotated
90 degrees clockwise (upright: 1232 wide x 1616 tall) and resized to `size` x `size`.

The paper's sessions: 2012-05-26 (classifier), 2012-05-11 (planner), 2012-03-31 (test).
Cam1..Cam5 look horizontally (Cam0 points at the sky).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

SESSIONS = {"classifier": "2012-05-26", "planner": "2012-05-11", "test": "2012-03-31"}
NATIVE_SHAPE = (1232, 1616, 3)       # (rows, cols, channels) as stored (sideways)


class NCLTError(ValueError):
    """A missing or malformed NCLT file; the message names the path (and line)."""


def list_images(root, session: str, camera: int = 5):
    """Sorted (utime [N] int64 microseconds, paths [N]) of <root>/<session>/lb3/Cam<camera>/*.tiff."""
    folder = Path(root) / session / "lb3" / f"Cam{camera}"
    if not folder.is_dir():
        raise NCLTError(f"{folder}: no such image folder (expected <root>/<session>/lb3/Cam0..5)")
    items = []
    for p in folder.glob("*.tiff"):
        try:
            items.append((int(p.stem), p))
        except ValueError:
            raise NCLTError(f"{p}: image file name is not an integer utime") from None
    if not items:
        raise NCLTError(f"{folder}: no .tiff images")
    items.sort()
    return np.array([u for u, _ in items], np.int64), [p for _, p in items]


def ground_truth_path(root, session: str) -> Path:
    for p in (Path(root) / session / f"groundtruth_{session}.csv",
              Path(root) / f"groundtruth_{session}.csv"):
        if p.is_file():
            return p
    raise NCLTError(f"{Path(root) / session / f'groundtruth_{session}.csv'}: ground truth not found")


def read_ground_truth(path) -> np.ndarray:
    """[P, 7] float64 rows (utime, x, y, z, roll, pitch, yaw), sorted by utime, NaN rows dropped."""
    path = Path(path)
    rows = []
    with open(path) as fh:
        for line_no, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            parts = line.split(",")
            if len(parts) != 7:
                raise NCLTError(f"{path}:{line_no}: expected 7 comma-separated columns "
                                f"(utime,x,y,z,roll,pitch,yaw), got {len(parts)}")
            try:
                rows.append([float(v) for v in parts])
            except ValueError:
                raise NCLTError(f"{path}:{line_no}: non-numeric value in {line!r}") from None
    gt = np.array(rows, np.float64).reshape(-1, 7)
    gt = gt[np.isfinite(gt).all(axis=1)]
    if len(gt) == 0:
        raise NCLTError(f"{path}: no valid (non-NaN) pose rows")
    return gt[np.argsort(gt[:, 0], kind="stable")]


def nearest_pose(utimes: np.ndarray, gt: np.ndarray):
    """Index into gt of the pose nearest in time to each utime [N] -> (index [N], |dt| [N] seconds)."""
    t = gt[:, 0]
    utimes = np.asarray(utimes, np.float64)
    hi = np.clip(np.searchsorted(t, utimes), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(utimes), int)
    lo = np.maximum(hi - 1, 0)
    pick = np.where(np.abs(t[lo] - utimes) <= np.abs(t[hi] - utimes), lo, hi)
    return pick.astype(np.int64), np.abs(t[pick] - utimes) * 1e-6


def load_image(path) -> np.ndarray:
    """One NCLT image as upright RGB uint8 [1616, 1232, 3] (stored sideways: rotate 90 deg clockwise)."""
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise NCLTError(f"{path}: cannot read image")
    return np.ascontiguousarray(cv2.rotate(cv2.cvtColor(img, cv2.COLOR_BGR2RGB),
                                           cv2.ROTATE_90_CLOCKWISE))


def travel_distance(xy: np.ndarray) -> np.ndarray:
    """Cumulative planar travel distance [N] (metres) along positions xy [N, 2]."""
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def cut_routes(distance: np.ndarray, num_routes: int, route_length: int,
               start_m: float = 0.0, length_m: float | None = None) -> np.ndarray:
    """Frame indices [C, L] of C equal-length routes over travel distances [start, start + length].

    distance: [N] non-decreasing cumulative travel distance of the matched images. Route c covers
    [start + c D / C, start + (c + 1) D / C) and its L frames are the images nearest to L targets
    equally spaced in distance inside it (an image may repeat if the data are sparser than L).
    """
    distance = np.asarray(distance, np.float64)
    if length_m is None:
        length_m = float(distance[-1]) - start_m
    if start_m < 0 or length_m <= 0 or start_m + length_m > distance[-1] + 1e-9:
        raise NCLTError(f"workspace [{start_m}, {start_m + length_m}] m outside the trajectory "
                        f"[0, {distance[-1]:.1f}] m")
    seg = length_m / num_routes
    offsets = (np.arange(route_length) + 0.5) / route_length * seg               # [L]
    targets = start_m + np.arange(num_routes)[:, None] * seg + offsets[None, :]  # [C, L]
    idx = np.clip(np.searchsorted(distance, targets), 1, len(distance) - 1)
    lo = idx - 1
    pick = np.where(np.abs(distance[lo] - targets) <= np.abs(distance[idx] - targets), lo, idx)
    return pick.astype(np.int64)


def load_workspace(root, session: str, *, camera: int = 5, num_routes: int = 4,
                   route_length: int = 225, size: int = 32, start_m: float = 0.0,
                   length_m: float | None = None, max_dt_s: float = 0.1, progress=None):
    """Images of one workspace: uint8 [C, L, size, size, 3] plus a dict of metadata.

    metadata: utime [C, L], xy [C, L, 2] (ground-truth position of each frame), distance [C, L].
    """
    import cv2
    utimes, paths = list_images(root, session, camera)
    gt = read_ground_truth(ground_truth_path(root, session))
    pose, dt = nearest_pose(utimes, gt)
    keep = dt <= max_dt_s
    if keep.sum() < 2:
        raise NCLTError(f"{root}/{session}: fewer than 2 images within {max_dt_s} s of a pose")
    utimes, pose = utimes[keep], pose[keep]
    paths = [p for p, k in zip(paths, keep) if k]
    xy = gt[pose, 1:3]
    dist = travel_distance(xy)
    frames = cut_routes(dist, num_routes, route_length, start_m, length_m)        # [C, L]
    out = np.empty((num_routes, route_length, size, size, 3), np.uint8)
    cache = {}
    for c in range(num_routes):
        for f in range(route_length):
            i = int(frames[c, f])
            if i not in cache:
                cache = {i: cv2.resize(load_image(paths[i]), (size, size),
                                       interpolation=cv2.INTER_AREA)}
            out[c, f] = cache[i]
        if progress is not None:
            progress(route_length)
    meta = {"utime": utimes[frames], "xy": xy[frames], "distance": dist[frames]}
    return out, meta
