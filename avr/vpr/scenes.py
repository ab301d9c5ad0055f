"""Synthetic cross-season route images (NumPy + OpenCV): outdoor-like routes with no landmarks.

A workspace is one long path of K L frames (one frame per metre, say), cut into K routes of L
frames (the place classes). A side-looking camera sees layers at different depths, each a smooth
random profile of the path coordinate, moving with parallax 1 / depth:

    sky (clouds) | far hills | tree line (canopy height, gaps, trunks) | fences | bushes | grass | path

The geometry (profiles, textures) belongs to the workspace and is the same in every season; what
changes between seasons is what changes between NCLT sessions: illumination and colour
temperature, sky, foliage colour and density (bare trees in early spring), snow on the ground,
fog, precipitation, sensor noise, and a small viewpoint jitter (lateral, vertical, zoom). Nothing
on a route is unique: every feature is a draw from the same random process on every route, so
single views are ambiguous and a place is recognised only by the combination of its profiles.

`difficulty` (one knob, >= 0) scales the seasonal shift (each season's parameters are blended
from the reference season by min(1, difficulty)) and the per-frame nuisance (viewpoint jitter,
random illumination changes). The configs set it once, from the single-view test accuracy of
the classifier alone (docs/vpr.md, "Difficulty calibration"), never from the planner results.

All randomness is seeded: `render_workspace(cfg, workspace, season, seed)` is deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d, gaussian_filter

PROFILE_RES = 0.05          # profile samples per unit of layer coordinate (units / sample)
RENDER_BATCH = 64           # frames rendered per vectorised call (bounds memory)


@dataclass(frozen=True)
class Season:
    """Appearance of one season (one NCLT-like session)."""
    name: str
    sky_top: tuple            # RGB in [0, 1]
    sky_bottom: tuple
    clouds: float             # cloud cover 0..1
    sun: float                # global illumination gain
    tint: tuple               # per-channel colour temperature gains
    hill: tuple               # far hills colour
    foliage: tuple            # canopy colour
    foliage_density: float    # 1 full canopy, ~0.3 bare branches
    branches: tuple           # colour of bare branches / trunks
    grass: tuple
    path: tuple
    bush: tuple
    snow: float               # fraction of ground covered by snow
    fog: float                # max fog blend per frame
    precipitation: float      # flakes / drops per 1000 pixels
    noise: float              # sensor noise sigma (in [0, 1] intensity units)


SEASONS = {
    # 2012-05-26 (classifier domain): late spring, sunny, full foliage.
    "late_spring": Season("late_spring", (0.30, 0.50, 0.90), (0.70, 0.82, 0.95), 0.2, 1.05,
                          (1.0, 1.0, 1.0), (0.45, 0.55, 0.65), (0.18, 0.42, 0.12), 1.0,
                          (0.30, 0.22, 0.15), (0.35, 0.60, 0.20), (0.55, 0.52, 0.48),
                          (0.15, 0.35, 0.10), 0.0, 0.05, 0.0, 0.02),
    # 2012-05-11 (planner domain): spring, overcast, fresh lighter foliage.
    "spring": Season("spring", (0.55, 0.60, 0.68), (0.80, 0.82, 0.85), 0.7, 0.90,
                     (0.97, 1.0, 1.03), (0.50, 0.56, 0.60), (0.30, 0.52, 0.18), 0.85,
                     (0.32, 0.25, 0.18), (0.40, 0.58, 0.25), (0.52, 0.50, 0.48),
                     (0.22, 0.42, 0.15), 0.0, 0.15, 0.3, 0.03),
    # 2012-03-31 (test domain): early spring, low sun, bare trees, snow remnants, haze.
    "early_spring": Season("early_spring", (0.45, 0.55, 0.75), (0.85, 0.80, 0.72), 0.5, 0.80,
                           (1.08, 0.98, 0.88), (0.55, 0.55, 0.58), (0.40, 0.36, 0.22), 0.35,
                           (0.28, 0.22, 0.18), (0.50, 0.45, 0.30), (0.50, 0.48, 0.46),
                           (0.35, 0.32, 0.22), 0.30, 0.25, 0.8, 0.04),
    # Not used by the paper's protocol; available for extra domains.
    "winter": Season("winter", (0.60, 0.65, 0.72), (0.90, 0.90, 0.92), 0.8, 0.95,
                     (0.95, 1.0, 1.08), (0.70, 0.72, 0.76), (0.30, 0.28, 0.25), 0.25,
                     (0.22, 0.20, 0.18), (0.85, 0.87, 0.90), (0.60, 0.60, 0.62),
                     (0.30, 0.30, 0.28), 0.9, 0.35, 2.0, 0.04),
}


@dataclass(frozen=True)
class SceneConfig:
    num_routes: int = 4          # K
    route_length: int = 225      # L frames per route
    image_size: int = 32         # rendered images are image_size x image_size RGB
    supersample: int = 2         # render at this factor, then area-downsample (anti-aliasing)
    view_span: float = 10.0      # path units seen across the image by the parallax-1 layer
    difficulty: float = 1.0      # nuisance / domain-shift knob (see module doc)


REFERENCE_SEASON = "late_spring"


def shifted_season(name: str, difficulty: float) -> Season:
    """Season `name` with its shift from the reference season scaled by min(1, difficulty).

    difficulty 0: every season looks like the reference; 1 (and above): the full seasonal change.
    """
    ref, target = SEASONS[REFERENCE_SEASON], SEASONS[name]
    w = float(np.clip(difficulty, 0.0, 1.0))
    vals = {}
    for f in Season.__dataclass_fields__:
        a, b = getattr(ref, f), getattr(target, f)
        if f == "name":
            vals[f] = b
        elif isinstance(a, tuple):
            vals[f] = tuple(float(x + w * (y - x)) for x, y in zip(a, b))
        else:
            vals[f] = float(a + w * (b - a))
    return Season(**vals)


def _smooth_noise(rng, n: int, scale: float) -> np.ndarray:
    """[n] zero-mean, unit-std Gaussian-filtered white noise with correlation length `scale` samples."""
    pad = int(4 * scale) + 1
    z = gaussian_filter1d(rng.standard_normal(n + 2 * pad), scale, mode="wrap")[pad:-pad]
    return (z - z.mean()) / (z.std() + 1e-9)


@dataclass(frozen=True)
class Geometry:
    """Season-independent profiles of one workspace, sampled every PROFILE_RES layer units."""
    origin: float                    # layer coordinate of sample 0
    hills: np.ndarray                # far hill height (fraction of image height)
    canopy: np.ndarray               # tree canopy height
    trees: np.ndarray                # tree presence 0..1
    species: np.ndarray              # canopy colour variation -1..1
    bushes: np.ndarray               # bush height
    fence: np.ndarray                # fence presence 0/1
    patches: np.ndarray              # grass colour variation
    path_width: np.ndarray           # path band height (fraction of image height)
    texture: np.ndarray = field(repr=False, default=None)   # [T_rows, T_cols] in [0, 1]
    snow_texture: np.ndarray = field(repr=False, default=None)


def make_geometry(cfg: SceneConfig, seed: int) -> Geometry:
    rng = np.random.default_rng([seed, 17])
    length = cfg.num_routes * cfg.route_length
    margin = 3 * cfg.view_span + 20
    origin = -margin
    n = int((length * 1.3 + 2 * margin) / PROFILE_RES)     # covers parallax up to 1.3
    s = 1.0 / PROFILE_RES                                   # samples per unit

    def prof(scale_units):
        return _smooth_noise(rng, n, scale_units * s)

    hills = 0.10 + 0.05 * prof(25.0) + 0.015 * prof(4.0)
    canopy = 0.20 + 0.06 * prof(8.0) + 0.035 * np.abs(prof(0.6))
    trees = 1.0 / (1.0 + np.exp(-2.5 * (prof(12.0) + 0.5)))
    species = np.tanh(prof(15.0))
    bushes = np.clip(0.05 + 0.05 * prof(2.0), 0, None) * (prof(10.0) > 0.2)
    fence = (prof(20.0) > 0.8).astype(np.float64)
    patches = np.tanh(prof(4.0))
    path_width = 0.12 + 0.04 * prof(30.0)
    texture = gaussian_filter(rng.standard_normal((64, 4096)), (1.5, 1.5), mode="wrap")
    texture = (texture - texture.min()) / (np.ptp(texture) + 1e-9)
    snow = gaussian_filter(rng.standard_normal((64, 4096)), (3.0, 6.0), mode="wrap")
    snow = (snow - snow.min()) / (np.ptp(snow) + 1e-9)
    return Geometry(origin, hills, canopy, trees, species, bushes, fence, patches, path_width,
                    texture, snow)


def _sample(profile: np.ndarray, origin: float, coord: np.ndarray) -> np.ndarray:
    idx = np.clip(((coord - origin) / PROFILE_RES).astype(np.int64), 0, len(profile) - 1)
    return profile[idx]


def _tex(texture: np.ndarray, rows: np.ndarray, coord: np.ndarray, scale: float) -> np.ndarray:
    """Sample a wrapped 2D texture at image rows [1, H, 1] and layer coordinates [B, 1, W]."""
    r = (rows.astype(np.int64) * 2) % texture.shape[0]
    c = (np.floor(coord * scale)).astype(np.int64) % texture.shape[1]
    return texture[r, c]


def _col(v):
    return np.asarray(v, dtype=np.float64)


def render_frames(cfg: SceneConfig, geo: Geometry, season: Season, positions: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 images [B, S, S, 3] at path coordinates `positions` [B] (frames)."""
    d = cfg.difficulty
    positions = np.asarray(positions, dtype=np.float64)
    b = positions.shape[0]
    size = cfg.image_size * cfg.supersample
    rows = np.arange(size, dtype=np.float64)[None, :, None]                  # [1, H, 1]
    cols = (np.arange(size, dtype=np.float64)[None, None, :] / size - 0.5)    # [1, 1, W]

    def per_frame(x):                                                          # [B] -> [B, 1, 1]
        return np.asarray(x, dtype=np.float64).reshape(b, 1, 1)

    # Viewpoint jitter: lateral (path units), vertical (rows), zoom.
    du = per_frame(rng.normal(size=b) * 0.4 * d)
    dv = per_frame(rng.normal(size=b) * 0.03 * d * size)
    zoom = per_frame(1.0 + rng.normal(size=b) * 0.04 * d)
    span = cfg.view_span * zoom
    pos = per_frame(positions) + du

    def layer(parallax):
        return parallax * pos + cols * span                                    # [B, 1, W]

    horizon = 0.42 * size + dv                                                  # [B, 1, 1]
    # Sky with clouds.
    t = np.clip(rows / np.maximum(horizon, 1.0), 0, 1)[..., None]              # [B, H, 1, 1]
    sky = (1 - t) * _col(season.sky_top) + t * _col(season.sky_bottom)         # [B, H, 1, 3]
    cloud_coord = layer(0.05) + per_frame(rng.uniform(0, 50, b))               # clouds drift
    cloud = _tex(geo.texture, rows + 7, cloud_coord, 40.0)[..., None]          # [B, H, W, 1]
    cover = np.clip((cloud - (1 - season.clouds)) * 3, 0, 1)
    img = sky * (1 - cover) + cover * _col([0.85, 0.86, 0.88])                 # [B, H, W, 3]
    # Far hills.
    v = layer(0.15)
    hill_top = horizon - _sample(geo.hills, geo.origin, v) * size
    img = np.where((rows >= hill_top)[..., None], _col(season.hill), img)
    # Tree line.
    v = layer(0.5)
    base = horizon + 0.06 * size
    height = _sample(geo.canopy, geo.origin, v) * _sample(geo.trees, geo.origin, v)
    top = base - height * size
    canopy = (rows >= top) & (rows < base)
    tex = _tex(geo.texture, rows, v, 30.0)
    density = season.foliage_density
    leaves = canopy & (tex < density + 0.15 * (1 - density))
    shade = (0.75 + 0.5 * tex)[..., None]
    species = _sample(geo.species, geo.origin, v)[..., None]
    foliage = _col(season.foliage) * (1 + 0.25 * species)
    img = np.where(leaves[..., None], foliage * shade, img)
    trunk_col = np.abs(((v * 1.7) % 1.0) - 0.5) < 0.05
    trunks = canopy & trunk_col & (rows > top + 0.3 * (base - top))
    branches = canopy & ~leaves & (tex > 0.72)
    img = np.where((trunks | branches)[..., None], _col(season.branches), img)
    # Ground: grass with patches, path, snow.
    ground = rows >= base
    v1 = layer(1.0)
    patch = _sample(geo.patches, geo.origin, v1)[..., None]
    gtex = _tex(geo.texture, rows + 31, v1, 12.0)[..., None]
    grass = _col(season.grass) * (0.8 + 0.25 * patch + 0.3 * (gtex - 0.5))
    img = np.where(ground[..., None], grass, img)
    path_top = size - _sample(geo.path_width, geo.origin, v1) * size
    on_path = rows >= path_top
    ptex = _tex(geo.texture, rows + 3, v1, 25.0)[..., None]
    img = np.where(on_path[..., None], _col(season.path) * (0.85 + 0.3 * ptex), img)
    snow_amount = season.snow
    if snow_amount > 0:
        stex = _tex(geo.snow_texture, rows, v1, 8.0)
        snowy = ground & ~on_path & (stex > 1.0 - snow_amount)
        img = np.where(snowy[..., None], _col([0.92, 0.93, 0.96]), img)
    # Fences (parallax 1) and bushes (parallax 1.2, in front).
    fence = _sample(geo.fence, geo.origin, v1) > 0.5
    post = fence & (np.abs(((v1 / 1.5) % 1.0) - 0.5) < 0.06)
    fence_zone = (rows > base + 0.04 * size) & (rows < base + 0.22 * size)
    rail = fence & (np.abs(rows - (base + 0.09 * size)) < 0.012 * size + 0.5)
    img = np.where(((post & fence_zone) | rail)[..., None], _col(season.branches) * 0.8, img)
    v2 = layer(1.2)
    bush_top = 0.78 * size - _sample(geo.bushes, geo.origin, v2) * size
    bush = (rows >= bush_top) & (rows < 0.8 * size)
    btex = _tex(geo.texture, rows + 50, v2, 20.0)[..., None]
    img = np.where(bush[..., None], _col(season.bush) * (0.7 + 0.6 * btex), img)
    # Illumination: gain, colour temperature, gamma, each with a per-frame random part.
    gain = season.sun * (1.0 + rng.normal(size=b) * 0.08 * d)
    gamma = 1.0 + rng.normal(size=b) * 0.08 * d
    img = np.clip(img * gain.reshape(b, 1, 1, 1) * _col(season.tint), 0, 1) ** gamma.reshape(
        b, 1, 1, 1)
    # Weather: fog / haze blend, precipitation, sensor noise.
    fog = rng.uniform(0, season.fog, b).reshape(b, 1, 1, 1)
    img = (1 - fog) * img + fog * _col([0.78, 0.79, 0.80])
    n_flakes = rng.poisson(season.precipitation * size * size / 1000.0 * b)
    if n_flakes:
        img[rng.integers(0, b, n_flakes), rng.integers(0, size, n_flakes),
            rng.integers(0, size, n_flakes)] = 0.95
    img = np.clip(img + rng.normal(0, season.noise, img.shape), 0, 1).astype(np.float32)
    if cfg.supersample > 1:
        img = np.stack([cv2.resize(im, (cfg.image_size, cfg.image_size),
                                   interpolation=cv2.INTER_AREA) for im in img])
    return (img * 255 + 0.5).astype(np.uint8)


def render_workspace(cfg: SceneConfig, workspace: int, season: str, seed: int = 0,
                     progress=None) -> np.ndarray:
    """All frames of one workspace in one season: uint8 [K, L, S, S, 3] (route c, frame f)."""
    if season not in SEASONS:
        raise KeyError(f"unknown season {season!r}; known: {sorted(SEASONS)}")
    geo = make_geometry(cfg, seed=1000 * seed + workspace)
    look = shifted_season(season, cfg.difficulty)
    rng = np.random.default_rng([seed, workspace, sorted(SEASONS).index(season), 99])
    k, length = cfg.num_routes, cfg.route_length
    out = np.empty((k, length, cfg.image_size, cfg.image_size, 3), np.uint8)
    for c in range(k):
        for f0 in range(0, length, RENDER_BATCH):
            f = np.arange(f0, min(f0 + RENDER_BATCH, length))
            out[c, f] = render_frames(cfg, geo, look, c * length + f, rng)
        if progress is not None:
            progress(length)
    return out
