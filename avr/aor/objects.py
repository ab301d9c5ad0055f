"""Procedural 3D object models, the hypothesis set H(c, r) and tabletop scenes (paper 2).

Every object class is a union of analytic surface primitives that `avr.aor.sensor` ray casts
exactly. Each primitive is a unit surface in its own local frame plus an affine map
x_object = A @ x_local + b (so a unit sphere becomes an ellipsoid, a unit torus a mug handle):

  kind     local surface                                             params
  'cone'   x^2 + y^2 = (r0 + (r1 - r0) z)^2, 0 <= z <= 1 (cylinder    (r0, r1)
           when r0 = r1)
  'disk'   z = 0, r_in <= sqrt(x^2 + y^2) <= r_out (annulus)          (r_in, r_out)
  'sphere' x^2 + y^2 + z^2 = 1, z_min <= z <= z_max (zone)            (z_min, z_max)
  'box'    boundary of the cube [-1, 1]^3                             ()
  'torus'  (|p|^2 + 1 - r^2)^2 = 4 (x^2 + y^2), kept where x >= x_min  (r, x_min)

Surfaces, not solids: a closed revolved polyline gives a hollow vessel (outer wall, rim, inner
wall, inner floor). Seen from outside every object, the first surface a ray meets is the first
point of the union of the solids, so the union of surfaces renders the union of solids exactly.

Object frame: z up, base on z = 0, the class's distinctive feature (handle, spout, head) along +x
at yaw 0. Units: metres. Hypotheses H(c, r) are class c x yaw r in 0, 30, ..., 330 degrees
(23 x 12 = 276); for rotationally symmetric classes (`symmetric`) the 12 yaws are
indistinguishable and the orientation cost is 0 (`orientation_cost`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from avr.aor import geometry

NUM_YAWS = 12
YAW_STEP_DEG = 30.0
YAWS = np.deg2rad(YAW_STEP_DEG) * np.arange(NUM_YAWS)   # [12] radians

KINDS = ("cone", "disk", "sphere", "box", "torus")
_NUM_PARAMS = 2


@dataclass(frozen=True, eq=False)
class Primitive:
    """One analytic surface: x_object = affine[:, :3] @ x_local + affine[:, 3]."""
    kind: str
    affine: np.ndarray   # [3, 4]
    params: tuple = ()

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Primitive: unknown kind {self.kind!r}; expected one of {KINDS}")
        affine = np.asarray(self.affine, dtype=np.float64)
        if affine.shape != (3, 4):
            raise ValueError(f"Primitive({self.kind}): affine must be [3, 4], got {affine.shape}")
        if abs(np.linalg.det(affine[:, :3])) < 1e-15:
            raise ValueError(f"Primitive({self.kind}): affine is singular")
        object.__setattr__(self, "affine", affine)

    def local_bounds(self) -> np.ndarray:
        """Axis-aligned box [2, 3] (min, max) enclosing the local surface."""
        p = tuple(self.params)
        if self.kind == "cone":
            r = max(p[0], p[1])
            return np.array([[-r, -r, 0.0], [r, r, 1.0]])
        if self.kind == "disk":
            return np.array([[-p[1], -p[1], 0.0], [p[1], p[1], 0.0]])
        if self.kind == "sphere":
            return np.array([[-1.0, -1.0, max(-1.0, p[0])], [1.0, 1.0, min(1.0, p[1])]])
        if self.kind == "box":
            return np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
        r = p[0]  # torus
        return np.array([[-1 - r, -1 - r, -r], [1 + r, 1 + r, r]])

    def object_bounds(self) -> np.ndarray:
        """Axis-aligned box [2, 3] in the object frame enclosing the primitive."""
        lo, hi = self.local_bounds()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        world = corners @ self.affine[:, :3].T + self.affine[:, 3]
        return np.stack([world.min(0), world.max(0)])


def sample_surface(prim: Primitive, n: int = 32) -> np.ndarray:
    """Points on a primitive's surface (object frame) on an n x n parameter grid. -> [~n*n, 3]."""
    u = np.linspace(0.0, 1.0, n)
    theta = 2.0 * np.pi * u
    p = tuple(prim.params)
    if prim.kind == "cone":
        z = u[:, None]
        r = p[0] + (p[1] - p[0]) * z
        local = np.stack([r * np.cos(theta), r * np.sin(theta), np.broadcast_to(z, (n, n))], -1)
    elif prim.kind == "disk":
        r = (p[0] + (p[1] - p[0]) * u)[:, None]
        local = np.stack([r * np.cos(theta), r * np.sin(theta), np.zeros((n, n))], -1)
    elif prim.kind == "sphere":
        z = (max(-1.0, p[0]) + (min(1.0, p[1]) - max(-1.0, p[0])) * u)[:, None]
        r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
        local = np.stack([r * np.cos(theta), r * np.sin(theta), np.broadcast_to(z, (n, n))], -1)
    elif prim.kind == "box":
        a, b = np.meshgrid(2 * u - 1, 2 * u - 1, indexing="ij")
        one = np.ones_like(a)
        faces = [np.stack([s * one, a, b], -1) for s in (-1, 1)] + \
                [np.stack([a, s * one, b], -1) for s in (-1, 1)] + \
                [np.stack([a, b, s * one], -1) for s in (-1, 1)]
        local = np.concatenate(faces)
    else:  # torus
        phi = theta[:, None]
        ring = 1.0 + p[0] * np.cos(phi)
        local = np.stack([ring * np.cos(theta), ring * np.sin(theta),
                          np.broadcast_to(p[0] * np.sin(phi), (n, n))], -1)
        local = local[local[..., 0] >= p[1]]
    local = local.reshape(-1, 3)
    return local @ prim.affine[:, :3].T + prim.affine[:, 3]


def _affine(matrix=None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(3) if matrix is None else np.asarray(matrix, dtype=np.float64)
    return np.concatenate([m, np.asarray(translation, dtype=np.float64)[:, None]], axis=1)


def _compose(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """affine outer o inner ([3, 4] each)."""
    return np.concatenate([outer[:, :3] @ inner[:, :3],
                           (outer[:, :3] @ inner[:, 3] + outer[:, 3])[:, None]], axis=1)


# ----------------------------------------------------------------------------------------------
# Primitive builders (each returns a list of Primitive in the object frame)

def revolved(profile: Sequence[tuple[float, float]], rotation=None, translation=(0, 0, 0)) -> list[Primitive]:
    """Surface of revolution about the local z axis of a polyline [(r, z), ...].

    Each segment becomes a frustum ('cone'), a cylinder (equal r) or an annulus (equal z). A
    closed profile (outer wall, rim, inner wall, floor) makes a hollow vessel. `rotation` [3, 3]
    and `translation` [3] place the revolution axis in the object frame (e.g. a lying flashlight).
    """
    outer = _affine(rotation, translation)
    prims = []
    pts = [(float(r), float(z)) for r, z in profile]
    for (ra, za), (rb, zb) in zip(pts[:-1], pts[1:]):
        if min(ra, rb) < 0:
            raise ValueError(f"revolved: negative radius in profile segment {(ra, za)} -> {(rb, zb)}")
        if abs(za - zb) < 1e-12:
            if abs(ra - rb) < 1e-12:
                continue
            prims.append(Primitive("disk", _compose(outer, _affine(None, (0, 0, za))),
                                   (min(ra, rb), max(ra, rb))))
            continue
        if za > zb:
            ra, za, rb, zb = rb, zb, ra, za
        inner = _affine(np.diag([1.0, 1.0, zb - za]), (0, 0, za))
        prims.append(Primitive("cone", _compose(outer, inner), (ra, rb)))
    return prims


def box(center, half_extents, rotation=None) -> list[Primitive]:
    """Closed box with the given centre [3], half extents [3] and rotation [3, 3]."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    return [Primitive("box", _affine(rot @ np.diag(half_extents), center))]


def ellipsoid(center, radii, rotation=None, z_range=(-1.0, 1.0)) -> list[Primitive]:
    """Ellipsoid surface (zone z_min <= z_local <= z_max of the unit sphere before scaling)."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    return [Primitive("sphere", _affine(rot @ np.diag(radii), center), tuple(map(float, z_range)))]


def torus(center, major, minor, rotation=None, x_min=-np.inf) -> list[Primitive]:
    """Torus with axis local z (after `rotation`), kept where the local x >= x_min (metres)."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    return [Primitive("torus", _affine(rot * major, center), (minor / major, x_min / major))]


def disk(center, radius, rotation=None, scale=(1.0, 1.0)) -> list[Primitive]:
    """Flat (elliptical when scale differs) disk in the local xy plane."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    return [Primitive("disk", _affine(rot @ np.diag([scale[0], scale[1], 1.0]), center), (0.0, radius))]


# Handle loops stand in the xz plane. side +1: local x -> object +x, local y -> object z;
# side -1: local x -> object -x. The torus axis is horizontal (object y).
_XZ_PLANE = {+1: np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
             -1: np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])}


def _handle(x_center, z_center, major, minor, x_keep, side=+1) -> list[Primitive]:
    """Handle loop on the +x (side=+1) or -x (side=-1) side of a body.

    The part of the loop inside the body (object x < x_keep for side +1, x > x_keep for -1) is cut.
    """
    return torus((x_center, 0.0, z_center), major, minor, _XZ_PLANE[side],
                 x_min=side * (x_keep - x_center))


# ----------------------------------------------------------------------------------------------
# The catalogue

@dataclass(frozen=True, eq=False)
class ObjectClass:
    """A class prototype model M_c."""
    name: str
    primitives: tuple
    yaw_period: float | None      # radians: 2 pi (no symmetry), pi (2-fold), None (symmetric)
    description: str = ""

    @property
    def symmetric(self) -> bool:
        """Rotationally symmetric about z: yaw is undefined for this class."""
        return self.yaw_period is None

    @functools.cached_property
    def bounds(self) -> np.ndarray:
        """Axis-aligned box [2, 3] (object frame) enclosing the model."""
        b = np.stack([p.object_bounds() for p in self.primitives])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])

    @property
    def height(self) -> float:
        return float(self.bounds[1, 2])

    @functools.cached_property
    def footprint_radius(self) -> float:
        """Radius of the vertical cylinder about the object origin that encloses the model.

        Taken as the largest horizontal distance of a dense sample of the surfaces (64 x 64 grid of
        each primitive's parameters), so it is exact up to the grid (< 0.2 % for a circle).
        """
        pts = np.concatenate([sample_surface(p, 64) for p in self.primitives])
        return float(np.hypot(pts[:, 0], pts[:, 1]).max())


def _ellipse_profile(a, c, z0, n=10, z_from=-1.0, z_to=1.0):
    """Polyline (r, z) of the half ellipse r = a sqrt(1 - s^2), z = z0 + c s for s in [from, to]."""
    s = np.linspace(z_from, z_to, n + 1)
    return [(a * np.sqrt(max(0.0, 1 - v * v)), z0 + c * v) for v in s]


def _build_catalogue() -> tuple[ObjectClass, ...]:
    full, half = 2.0 * np.pi, np.pi
    classes = []

    def add(name, prims, period, description):
        classes.append(ObjectClass(name, tuple(prims), period, description))

    # -- the four classes of the paper's experiment (mug, bottle, handlebottle are deliberately
    # confusable: similar radii and heights, the handle is the main cue)
    add("mug", revolved([(0, 0), (0.04, 0), (0.04, 0.095), (0.0355, 0.095), (0.0355, 0.006), (0, 0.006)])
        + _handle(0.053, 0.05, 0.027, 0.0065, x_keep=0.038),
        full, "ceramic mug, r 4 cm, h 9.5 cm, handle loop on +x")
    add("bottle", revolved([(0, 0), (0.033, 0), (0.033, 0.15), (0.03, 0.168), (0.014, 0.195),
                            (0.014, 0.21), (0.016, 0.21), (0.016, 0.235), (0, 0.235)]),
        None, "plastic bottle, r 3.3 cm, h 23.5 cm")
    add("handlebottle", revolved([(0, 0), (0.042, 0), (0.042, 0.16), (0.036, 0.185), (0.016, 0.21),
                                  (0.016, 0.222), (0.018, 0.222), (0.018, 0.245), (0, 0.245)])
        + _handle(0.05, 0.12, 0.04, 0.008, x_keep=0.04),
        full, "jug bottle with a side handle, r 4.2 cm, h 24.5 cm")
    add("glasses", revolved([(0, 0), (0.03, 0), (0.037, 0.12), (0.0345, 0.12), (0.0275, 0.008), (0, 0.008)]),
        None, "drinking glass (tumbler), tapered, open top, h 12 cm")
    # -- 19 more tabletop things
    add("pot", revolved([(0, 0), (0.09, 0), (0.09, 0.11), (0.093, 0.11), (0.093, 0.115), (0.03, 0.128),
                         (0.012, 0.128), (0.012, 0.142), (0, 0.142)])
        + box((0.106, 0, 0.095), (0.017, 0.025, 0.006)) + box((-0.106, 0, 0.095), (0.017, 0.025, 0.006)),
        half, "cooking pot with lid, knob and two side handles (2-fold symmetric)")
    add("brush", box((-0.035, 0, 0.01), (0.065, 0.012, 0.01))
        + box((0.07, 0, 0.009), (0.04, 0.03, 0.009))
        + box((0.07, 0, 0.028), (0.035, 0.025, 0.01)),
        full, "brush lying flat: handle along -x, bristle block on the head at +x")
    add("bowl", revolved([(0, 0), (0.035, 0), (0.035, 0.008), (0.06, 0.02), (0.075, 0.04), (0.08, 0.06),
                          (0.076, 0.06), (0.071, 0.042), (0.056, 0.025), (0.03, 0.014), (0, 0.014)]),
        None, "bowl on a foot ring, r 8 cm, h 6 cm")
    add("can", revolved([(0, 0), (0.029, 0), (0.033, 0.01), (0.033, 0.11), (0.028, 0.122), (0, 0.122)]),
        None, "soda can, r 3.3 cm, h 12.2 cm")
    add("paper_cup", revolved([(0, 0), (0.027, 0), (0.04, 0.11), (0.0425, 0.111), (0.0385, 0.11),
                               (0.026, 0.005), (0, 0.005)]),
        None, "paper cup, strongly tapered, rolled rim, h 11 cm")
    teapot_body = _ellipse_profile(0.075, 0.06, 0.06, n=10, z_from=-1.0, z_to=0.9)
    add("teapot", revolved(teapot_body + [(0, teapot_body[-1][1])])
        + revolved([(0.018, 0.0), (0.009, 0.075)], rotation=geometry.rot_y(np.deg2rad(50)),
                   translation=(0.05, 0, 0.05))
        + _handle(-0.088, 0.07, 0.03, 0.007, x_keep=-0.068, side=-1)
        + ellipsoid((0, 0, 0.12), (0.012, 0.012, 0.012)),
        full, "teapot: ellipsoidal body, spout on +x, handle on -x, lid knob")
    add("book", box((0, 0, 0.015), (0.075, 0.105, 0.015)), half, "book lying flat, 15 x 21 x 3 cm")
    add("cereal_box", box((0, 0, 0.135), (0.095, 0.035, 0.135)), half, "standing cereal box 19 x 7 x 27 cm")
    add("apple", ellipsoid((0, 0, 0.0376), (0.04, 0.04, 0.04), z_range=(-0.94, 1.0))
        + disk((0, 0, 0.0376 - 0.94 * 0.04), 0.04 * np.sqrt(1 - 0.94 ** 2))
        + revolved([(0.003, 0.07), (0.003, 0.09), (0, 0.09)]),
        None, "apple with a stem, r 4 cm")
    add("spray_bottle", revolved([(0, 0), (0.035, 0), (0.035, 0.17), (0.015, 0.195), (0.015, 0.205)])
        + box((0.01, 0, 0.225), (0.028, 0.016, 0.02))
        + revolved([(0.005, 0.0), (0.005, 0.02), (0, 0.02)], rotation=geometry.rot_y(np.pi / 2),
                   translation=(0.038, 0, 0.235))
        + box((0.03, 0, 0.195), (0.006, 0.008, 0.02)),
        full, "spray bottle: trigger head and nozzle pointing +x")
    add("pitcher", revolved([(0, 0), (0.055, 0), (0.05, 0.18), (0.046, 0.18), (0.05, 0.006), (0, 0.006)])
        + box((0.058, 0, 0.17), (0.014, 0.018, 0.01))
        + _handle(-0.062, 0.1, 0.045, 0.009, x_keep=-0.05, side=-1),
        full, "water pitcher: wide tapered jug, spout on +x, handle on -x")
    add("wine_glass", revolved([(0, 0), (0.035, 0), (0.035, 0.003), (0.005, 0.007), (0.004, 0.09),
                                (0.02, 0.1), (0.038, 0.13), (0.04, 0.18), (0.037, 0.18), (0.035, 0.133),
                                (0.018, 0.106), (0, 0.099)]),
        None, "wine glass: foot, stem, bowl, h 18 cm")
    add("plate", revolved([(0, 0), (0.06, 0), (0.06, 0.005), (0.11, 0.017), (0.12, 0.022), (0.115, 0.022),
                           (0.1, 0.016), (0.06, 0.009), (0, 0.009)]),
        None, "dinner plate, r 12 cm")
    add("vase", revolved([(0, 0), (0.04, 0), (0.056, 0.06), (0.05, 0.13), (0.024, 0.19), (0.03, 0.23),
                          (0.026, 0.23), (0.02, 0.192), (0, 0.192)]),
        None, "vase: bulbous body, narrow neck, flared lip, h 23 cm")
    lying = geometry.rot_y(np.pi / 2)  # revolution axis along +x
    add("flashlight", revolved([(0, -0.09), (0.015, -0.09), (0.015, 0.04), (0.025, 0.065),
                                (0.025, 0.09), (0, 0.09)], rotation=lying, translation=(0, 0, 0.025))
        + box((-0.02, 0, 0.006), (0.03, 0.006, 0.006)),
        full, "flashlight lying along x, head at +x, a clip underneath")
    add("stapler", box((0, 0, 0.008), (0.08, 0.02, 0.008))
        + box((0.005, 0, 0.03), (0.075, 0.017, 0.012), rotation=geometry.rot_y(np.deg2rad(-3)))
        + box((-0.07, 0, 0.022), (0.01, 0.018, 0.014)),
        full, "stapler: base, slightly tilted arm, hinge block at -x")
    add("tape_roll", revolved([(0.038, 0), (0.05, 0), (0.05, 0.05), (0.038, 0.05), (0.038, 0)]),
        None, "roll of tape lying flat, r 5 cm, hole r 3.8 cm")
    add("computer_mouse", ellipsoid((0, 0, 0), (0.06, 0.032, 0.038), z_range=(0.0, 1.0))
        + disk((0, 0, 0), 1.0, scale=(0.06, 0.032))
        + box((0.035, 0, 0.031), (0.008, 0.004, 0.006)),
        full, "computer mouse: half ellipsoid with a scroll wheel towards +x")
    add("hammer", box((-0.03, 0, 0.012), (0.1, 0.012, 0.012))
        + box((0.085, 0, 0.018), (0.015, 0.055, 0.018)),
        full, "hammer lying flat: handle along x, head at +x across y")
    return tuple(classes)


@functools.lru_cache(maxsize=1)
def catalogue() -> tuple[ObjectClass, ...]:
    """The 23 object classes, in a fixed order (class index = position)."""
    return _build_catalogue()


def class_names() -> tuple[str, ...]:
    return tuple(c.name for c in catalogue())


def num_classes() -> int:
    return len(catalogue())


def class_index(name_or_index) -> int:
    """Index of a class given its name or index; clear error for an unknown one."""
    names = class_names()
    if isinstance(name_or_index, (int, np.integer)):
        if not 0 <= int(name_or_index) < len(names):
            raise ValueError(f"class index {name_or_index} out of range [0, {len(names)})")
        return int(name_or_index)
    if name_or_index not in names:
        raise ValueError(f"unknown object class {name_or_index!r}; known: {', '.join(names)}")
    return names.index(name_or_index)


def get_class(name_or_index) -> ObjectClass:
    return catalogue()[class_index(name_or_index)]


# ----------------------------------------------------------------------------------------------
# Hypotheses H(c, r)

def num_hypotheses() -> int:
    return num_classes() * NUM_YAWS


def hypotheses() -> np.ndarray:
    """All hypotheses as [H, 2] int (class index, yaw index); h = class * 12 + yaw_index."""
    c, r = np.meshgrid(np.arange(num_classes()), np.arange(NUM_YAWS), indexing="ij")
    return np.stack([c.ravel(), r.ravel()], axis=1)


def hypothesis_index(class_idx, yaw_idx):
    """h = class * 12 + yaw_index (vectorised)."""
    return np.asarray(class_idx) * NUM_YAWS + np.asarray(yaw_idx)


def hypothesis_yaw(yaw_idx):
    """Yaw in radians of a yaw index 0..11."""
    return np.deg2rad(YAW_STEP_DEG) * np.asarray(yaw_idx)


def orientation_cost(class_idx: int, yaw_hat, yaw) -> np.ndarray:
    """K(r_hat, r) of eq. (3) for class `class_idx`, honouring its symmetry (0 if symmetric)."""
    return geometry.yaw_distance(yaw_hat, yaw, get_class(class_idx).yaw_period)


def hypothesis_cost_matrix(wrong_class_cost: float) -> np.ndarray:
    """J_H of eq. (2) for every (decided h_hat, true h): [H, H]; K* = wrong_class_cost."""
    hyps = hypotheses()
    H = len(hyps)
    cost = np.full((H, H), float(wrong_class_cost))
    for c in range(num_classes()):
        rows = np.arange(c * NUM_YAWS, (c + 1) * NUM_YAWS)
        cost[np.ix_(rows, rows)] = orientation_cost(c, YAWS[:, None], YAWS[None, :])
    return cost


# ----------------------------------------------------------------------------------------------
# Scenes

@dataclass(frozen=True)
class PlacedObject:
    """An object of class `class_idx` standing on the table at (x, y) with yaw (radians).

    radial_scale / height_scale (default 1) make an instance that differs from the class
    prototype M_c: the model is scaled by radial_scale in its horizontal axes and height_scale
    vertically, about its base centre (intra-class shape variation at test time).
    """
    class_idx: int
    x: float
    y: float
    yaw: float
    radial_scale: float = 1.0
    height_scale: float = 1.0

    def __post_init__(self):
        if not (self.radial_scale > 0 and self.height_scale > 0):
            raise ValueError(f"PlacedObject({self.name}): scales must be > 0, got "
                             f"{self.radial_scale}, {self.height_scale}")

    @property
    def pose(self) -> np.ndarray:
        """T_table_object [4, 4] (rigid part; the scale acts in the object frame)."""
        return geometry.pose_matrix(geometry.rot_z(self.yaw), (self.x, self.y, 0.0))

    @property
    def scale(self) -> np.ndarray:
        """[3] object-frame scale (radial, radial, height)."""
        return np.array([self.radial_scale, self.radial_scale, self.height_scale])

    @property
    def footprint_radius(self) -> float:
        return catalogue()[self.class_idx].footprint_radius * self.radial_scale

    @property
    def name(self) -> str:
        return catalogue()[self.class_idx].name


@dataclass(frozen=True)
class Scene:
    """Objects on a rectangular table top (plane z = 0, centred at the table-frame origin)."""
    objects: tuple = ()
    table_half_extents: tuple = (0.6, 0.4)   # metres, x and y


def make_scene(objects: Iterable = (), table_half_extents=(0.6, 0.4), check_overlap: bool = True) -> Scene:
    """Scene from [(class name or index, x, y, yaw_radians[, radial_scale, height_scale]), ...]
    or PlacedObject items.

    Raises ValueError naming the object when a class is unknown, an object leaves the table or
    (with check_overlap) two objects' footprint circles overlap.
    """
    placed = []
    hx, hy = map(float, table_half_extents)
    for i, item in enumerate(objects):
        if isinstance(item, PlacedObject):
            po = item
        else:
            try:
                cls, x, y, yaw, *scales = item
                if len(scales) not in (0, 2):
                    raise ValueError
            except (TypeError, ValueError):
                raise ValueError(f"make_scene: object {i} must be (class, x, y, yaw) or (class, x, y, "
                                 f"yaw, radial_scale, height_scale), got {item!r}") from None
            po = PlacedObject(class_index(cls), float(x), float(y), float(yaw), *map(float, scales))
        if not (abs(po.x) <= hx and abs(po.y) <= hy):
            raise ValueError(f"make_scene: object {i} ({po.name}) at ({po.x}, {po.y}) is off the table "
                             f"(half extents {hx}, {hy})")
        placed.append(po)
    if check_overlap:
        for i in range(len(placed)):
            for j in range(i + 1, len(placed)):
                a, b = placed[i], placed[j]
                gap = np.hypot(a.x - b.x, a.y - b.y)
                need = a.footprint_radius + b.footprint_radius
                if gap < need:
                    raise ValueError(f"make_scene: objects {i} ({a.name}) and {j} ({b.name}) overlap: centres "
                                     f"{gap:.3f} m apart, footprints need {need:.3f} m")
    return Scene(tuple(placed), (hx, hy))
