"""Per-viewpoint table: chosen q, J_M, J_E, reachability for a viewpoint set, cached on disk.

    arm = load_panda("hand+camera")
    views = hemisphere_viewpoints(40)
    table = viewpoint_table(arm, views)     # or viewpoint_table(arm, poses [V, 4, 4])
    table.j_e, table["j_m"], table.reachable

The cache key is a SHA-256 of everything the result depends on: the MJCF text, the target poses
(bytes), the IK options and the source of avr/robot/{arm,ik,table}.py. Files go to
`cache_dir/viewtable-<key>.npz` (default .cache/avr under the current directory, or $AVR_CACHE).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from avr.robot.arm import Arm
from avr.robot.ik import _as_poses, solve_ik

_FIELDS = ("q", "reachable", "j_m", "j_e", "manipulability", "gravity", "pos_err", "rot_err",
           "roll", "positions")


@dataclasses.dataclass(frozen=True)
class ViewpointTable:
    """One row per viewpoint (V); unreachable rows hold NaN in q and the cost terms."""
    q: np.ndarray               # [V, 7]
    reachable: np.ndarray       # [V] bool
    j_m: np.ndarray             # [V] 1 / man(q)
    j_e: np.ndarray             # [V] ||g(q)||^2 (N^2 m^2)
    manipulability: np.ndarray  # [V]
    gravity: np.ndarray         # [V, 7]
    pos_err: np.ndarray         # [V] m
    rot_err: np.ndarray         # [V] rad
    roll: np.ndarray            # [V] rad about the optical axis used by the IK solution
    positions: np.ndarray       # [V, 3] camera positions (base frame)
    key: str                    # cache key (hex)

    def __getitem__(self, name: str):
        """Dict-style access (table["j_e"]), for code written against a dict of arrays."""
        if name not in _FIELDS and name != "key":
            raise KeyError(f"ViewpointTable has no field {name!r}; fields: {_FIELDS}")
        return getattr(self, name)

    def keys(self):
        return _FIELDS

    def __len__(self) -> int:
        return len(self.q)


def default_cache_dir() -> Path:
    return Path(os.environ.get("AVR_CACHE", Path.cwd() / ".cache" / "avr"))


def table_key(arm: Arm, poses: np.ndarray, options: dict) -> str:
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    h.update(arm.mjcf.encode())
    h.update(np.ascontiguousarray(poses, np.float64).tobytes())
    h.update(json.dumps(options, sort_keys=True).encode())
    for name in ("arm.py", "ik.py", "table.py", "mjcf.py"):
        h.update((here / name).read_bytes())
    return h.hexdigest()[:24]


def viewpoint_table(arm: Arm, viewpoints, *, restarts: int = 16, roll_samples: int = 1,
                    lam: float = 0.0, seed: int = 0, base_keepout: float = 0.2,
                    cache_dir=None, use_cache: bool = True) -> ViewpointTable:
    """IK + cost terms of every viewpoint (a Viewpoints or poses [V, 4, 4], base frame).

    restarts / roll_samples / lam / seed: see avr.robot.ik.solve_ik. With use_cache, a result
    for the same inputs is loaded from cache_dir instead of recomputed.

    base_keepout (m): there is no collision model, so a camera closer than this to the base's
    vertical axis (where it would sit in the base column / shoulder) is marked unreachable.
    """
    poses = _as_poses(viewpoints)
    options = dict(restarts=int(restarts), roll_samples=int(roll_samples), lam=float(lam),
                   seed=int(seed), payload=arm.payload, base_keepout=float(base_keepout))
    key = table_key(arm, poses, options)
    path = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = path / f"viewtable-{key}.npz"
    if use_cache and path.is_file():
        with np.load(path) as z:
            return ViewpointTable(key=key, **{f: z[f] for f in _FIELDS})
    res = solve_ik(arm, poses, restarts=restarts, roll_samples=roll_samples, lam=lam, seed=seed)
    clear = np.linalg.norm(poses[:, :2, 3], axis=1) >= base_keepout                 # [V]
    res = dataclasses.replace(res, **{
        f.name: np.where(clear.reshape((-1,) + (1,) * (getattr(res, f.name).ndim - 1)),
                         getattr(res, f.name), np.nan)
        for f in dataclasses.fields(res) if f.name not in ("reachable", "candidates")})
    table = ViewpointTable(q=res.q, reachable=res.reachable & clear, j_m=res.j_m, j_e=res.j_e,
                           manipulability=res.manipulability, gravity=res.gravity,
                           pos_err=res.pos_err, rot_err=res.rot_err, roll=res.roll,
                           positions=poses[:, :3, 3].copy(), key=key)
    if use_cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **{f: getattr(table, f) for f in _FIELDS})
        os.replace(tmp, path)
    return table
