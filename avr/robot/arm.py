"""The Panda's arm terms in MJX: gravity torque g(q), camera-site Jacobian J(q), man(q), J_M, J_E.

One single-configuration kernel (`arm_terms_single`, pure JAX over the MJX model) computes all
terms at once; the public functions validate q at the boundary, run it through one compiled
program per arm (fixed chunk of configurations, padded), and slice what they need.

    arm = load_panda("hand+camera")
    g = gravity_torque(arm, q)            # q [7] or [Q, 7] -> [7] or [Q, 7]   (N m)
    J = jacobian(arm, q)                  # -> [..., 6, 7]  rows linear (3), angular (3); world
    w = manipulability(arm, q)            # -> [...]        sqrt(det(J J^T))
    j_m, j_e = cost_terms(arm, q)         # -> 1/man(q), ||g(q)||^2   (paper 2, eqs. 6-7)

Batching on CPU uses `lax.map` over a chunk (compile time of one configuration, ~linear run time:
XLA's CPU compile of a vmapped MJX graph is several times slower and gains little); on an
accelerator it uses `vmap` over a large chunk. Inside a caller's own `jit`/`vmap`, call
`arm_terms_single` (or the public functions with a traced q: they then flag bad rows with NaN
instead of raising).
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import numpy as np

from avr.robot import mjcf

NQ = 7
# A q this far outside [Q_MIN, Q_MAX] is rejected (rad): room for float32 round-off of limits.
LIMIT_SLACK = 1e-6


class JointError(ValueError):
    """q of the wrong shape, not finite, or outside the joint limits."""


class ArmTerms(NamedTuple):
    """Everything one kernel call computes, batched like q ([...] = q.shape[:-1])."""
    gravity: object         # [..., 7]     g(q) = qfrc_bias at rest (N m)
    jacobian: object        # [..., 6, 7]  camera-site Jacobian, world axes (linear; angular)
    manipulability: object  # [...]        sqrt(det(J J^T))
    site_pos: object        # [..., 3]     camera optical-frame origin in the base frame (m)
    site_rot: object        # [..., 3, 3]  its axes as columns (z = optical axis)


@dataclasses.dataclass(frozen=True, eq=False)
class Arm:
    """The Panda with one payload: C MuJoCo model, MJX model, limits and the compiled kernel.

    Hashable by identity (load_panda caches one per (payload, chunk, batch_mode)), so it can be
    a static argument. Fields are read-only.
    """
    payload: str
    mj_model: object        # mujoco.MjModel
    mjx_model: object       # mujoco.mjx.Model
    mjx_data0: object       # mujoco.mjx.Data at qpos0, zero velocity
    site_id: int            # the `camera` site
    body_id: int            # body carrying the camera site (link7)
    q_min: np.ndarray       # [7] rad
    q_max: np.ndarray       # [7] rad
    chunk: int              # configurations per compiled call
    batch_mode: str         # "map" (lax.map) or "vmap"

    @property
    def mjcf(self) -> str:
        return mjcf.panda_mjcf(self.payload)


def _enable_compile_cache() -> None:
    """Turn on JAX's persistent compilation cache (.cache/jax under the working directory, or
    $AVR_JAX_CACHE) unless the caller already chose one: an MJX compile of the arm takes tens of
    seconds on CPU, a cache hit a second or two."""
    import jax
    if jax.config.jax_compilation_cache_dir:
        return
    path = os.environ.get("AVR_JAX_CACHE", os.path.join(os.getcwd(), ".cache", "jax"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _default_batching() -> tuple[int, str]:
    import jax
    if jax.default_backend() == "cpu":
        return 8, "map"
    return 4096, "vmap"


@functools.lru_cache(maxsize=None)
def load_panda(payload: str = "hand+camera", *, chunk: int | None = None,
               batch_mode: str | None = None) -> Arm:
    """The arm with payload "none" | "hand" | "hand+camera" (see avr.robot.mjcf).

    chunk / batch_mode: configurations per compiled call and "map" | "vmap" (defaults: 8 and map
    on CPU, 4096 and vmap on an accelerator). Enables JAX's persistent compilation cache if the
    caller has not configured one (see _enable_compile_cache).
    """
    import mujoco
    from mujoco import mjx
    if payload not in mjcf.PAYLOADS:
        raise ValueError(f"load_panda: payload={payload!r}, expected one of {mjcf.PAYLOADS}")
    _enable_compile_cache()
    d_chunk, d_mode = _default_batching()
    chunk = d_chunk if chunk is None else int(chunk)
    batch_mode = d_mode if batch_mode is None else batch_mode
    if batch_mode not in ("map", "vmap") or chunk < 1:
        raise ValueError(f"load_panda: chunk={chunk}, batch_mode={batch_mode!r}: need chunk >= 1 "
                         f"and batch_mode 'map' or 'vmap'")
    model = mujoco.MjModel.from_xml_string(mjcf.panda_mjcf(payload))
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "camera")
    mx = mjx.put_model(model, impl="jax")
    return Arm(payload=payload, mj_model=model, mjx_model=mx,
               mjx_data0=mjx.make_data(mx, impl="jax"), site_id=int(site),
               body_id=int(model.site_bodyid[site]), q_min=mjcf.Q_MIN.copy(),
               q_max=mjcf.Q_MAX.copy(), chunk=chunk, batch_mode=batch_mode)


def manipulability_from_jacobian(jac):
    """sqrt(det(J J^T)) of J [..., 6, 7] -> [...] (clipped at 0 against round-off)."""
    import jax.numpy as jnp
    jjt = jac @ jnp.swapaxes(jac, -1, -2)                 # [..., 6, 6]
    return jnp.sqrt(jnp.clip(jnp.linalg.det(jjt), 0.0, None))


def arm_terms_single(arm: Arm, q) -> ArmTerms:
    """All arm terms of one configuration q [7] (pure JAX; jit/vmap it freely).

    g(q) is MJX's recursive Newton-Euler bias force at zero velocity (qfrc_bias = gravity only);
    J(q) is mjx.jac at the camera site's origin, the same as C MuJoCo's mj_jacSite.
    """
    import jax.numpy as jnp
    from mujoco import mjx
    m = arm.mjx_model
    d = arm.mjx_data0.replace(qpos=jnp.asarray(q, m.body_pos.dtype))
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.rne(m, d)                                     # qvel = 0: cvel, cdof_dot are zero
    pos = d.site_xpos[arm.site_id]
    jacp, jacr = mjx.jac(m, d, pos, arm.body_id)          # [7, 3] each
    jac = jnp.concatenate([jacp.T, jacr.T], axis=0)       # [6, 7]
    return ArmTerms(gravity=d.qfrc_bias, jacobian=jac,
                    manipulability=manipulability_from_jacobian(jac),
                    site_pos=pos, site_rot=d.site_xmat[arm.site_id].reshape(3, 3))


@functools.lru_cache(maxsize=None)
def _compiled(arm: Arm):
    """One jitted program per arm: q [chunk, 7] -> ArmTerms batched over chunk."""
    import jax
    single = functools.partial(arm_terms_single, arm)
    if arm.batch_mode == "vmap":
        return jax.jit(jax.vmap(single))
    return jax.jit(lambda qs: jax.lax.map(single, qs))


def _is_traced(q) -> bool:
    import jax
    return isinstance(q, jax.core.Tracer)


def _check_shape(q, where: str):
    shape = tuple(np.shape(q))
    if len(shape) not in (1, 2) or shape[-1] != NQ:
        raise JointError(f"{where}: q has shape {shape}, expected (7,) or (Q, 7)")
    return shape


def validate_q(arm: Arm, q, where: str = "q") -> np.ndarray:
    """Concrete q [7] or [Q, 7] -> float64 [Q, 7]; raises JointError naming the first bad entry."""
    _check_shape(q, where)
    qs = np.atleast_2d(np.asarray(q, np.float64))
    bad = ~np.isfinite(qs)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise JointError(f"{where}[{i}, {j}] = {qs[i, j]} is not finite (joint{j + 1})")
    low = qs < arm.q_min - LIMIT_SLACK
    high = qs > arm.q_max + LIMIT_SLACK
    if (low | high).any():
        i, j = np.argwhere(low | high)[0]
        raise JointError(f"{where}[{i}, {j}] = {qs[i, j]:.6g} rad is outside joint{j + 1}'s range "
                         f"[{arm.q_min[j]:.6g}, {arm.q_max[j]:.6g}]")
    return qs


def in_limits(arm: Arm, q):
    """[..., 7] -> [...] bool: finite and within the joint limits (works on tracers)."""
    import jax.numpy as jnp
    q = jnp.asarray(q)
    ok = jnp.isfinite(q) & (q >= arm.q_min - LIMIT_SLACK) & (q <= arm.q_max + LIMIT_SLACK)
    return jnp.all(ok, axis=-1)


def arm_terms(arm: Arm, q, *, check: str = "raise") -> ArmTerms:
    """All terms for q [7] or [Q, 7] (leading shape kept; outputs are NumPy for concrete q).

    check: "raise" (default) raises JointError on a NaN / out-of-limit / badly shaped q;
    "flag" returns NaN for those rows instead. A traced q (inside the caller's jit) is always
    flagged, never raised on.
    """
    import jax
    import jax.numpy as jnp
    if check not in ("raise", "flag"):
        raise ValueError(f"arm_terms: check={check!r}, expected 'raise' or 'flag'")
    shape = _check_shape(q, "arm_terms")
    if _is_traced(q):
        q2 = jnp.reshape(q, (-1, NQ))
        ok = in_limits(arm, q2)
        out = jax.vmap(functools.partial(arm_terms_single, arm))(
            jnp.where(ok[:, None], q2, jnp.asarray(arm.mjx_model.qpos0)))
        out = jax.tree.map(lambda x: jnp.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x,
                                               jnp.nan), out)
    else:
        if check == "raise":
            q2 = validate_q(arm, q, "arm_terms: q")
            ok = np.ones(len(q2), bool)
        else:
            q2 = np.atleast_2d(np.asarray(q, np.float64))
            ok = np.asarray(in_limits(arm, q2))
        out = _run_chunked(arm, np.where(ok[:, None], q2, arm.mj_model.qpos0))
        out = ArmTerms(*(np.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x, np.nan)
                         for x in out))
    if len(shape) == 1:
        out = ArmTerms(*(x[0] for x in out))
    return out


def _run_chunked(arm: Arm, qs: np.ndarray) -> ArmTerms:
    """qs [Q, 7] float -> ArmTerms of NumPy arrays [Q, ...], in padded chunks of arm.chunk."""
    fn = _compiled(arm)
    n = len(qs)
    parts = []
    for start in range(0, n, arm.chunk):
        block = qs[start:start + arm.chunk]
        pad = arm.chunk - len(block)
        if pad:
            block = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)])
        res = fn(np.asarray(block, np.float32))
        parts.append([np.asarray(x)[:arm.chunk - pad] for x in res])
    if not parts:
        empty = _compiled_shapes(arm)
        return ArmTerms(*(np.zeros((0,) + s) for s in empty))
    return ArmTerms(*(np.concatenate(cols) for cols in zip(*parts)))


def _compiled_shapes(arm: Arm):
    return [(NQ,), (6, NQ), (), (3,), (3, 3)]


def gravity_torque(arm: Arm, q, *, check: str = "raise"):
    """g(q): joint torques holding the arm still against gravity. q [..., 7] -> [..., 7] (N m)."""
    return arm_terms(arm, q, check=check).gravity


def jacobian(arm: Arm, q, *, check: str = "raise"):
    """Camera-site Jacobian in world (base) axes. q [..., 7] -> [..., 6, 7] (linear; angular)."""
    return arm_terms(arm, q, check=check).jacobian


def manipulability(arm: Arm, q, *, check: str = "raise"):
    """Yoshikawa manipulability man(q) = sqrt(det(J J^T)) (paper 2, eq. 5). q [..., 7] -> [...]."""
    return arm_terms(arm, q, check=check).manipulability


def camera_pose(arm: Arm, q, *, check: str = "raise"):
    """Camera optical frame: q [..., 7] -> (pos [..., 3], rot [..., 3, 3]) in the base frame."""
    t = arm_terms(arm, q, check=check)
    return t.site_pos, t.site_rot


def cost_terms_from(terms: ArmTerms, *, man_floor: float = 1e-9):
    """(J_M, J_E) = (1 / man(q), ||g(q)||^2) from computed ArmTerms (paper 2, eqs. 6-7)."""
    import jax.numpy as jnp
    xp = np if isinstance(terms.manipulability, np.ndarray) else jnp
    j_m = 1.0 / xp.maximum(terms.manipulability, man_floor)
    j_e = xp.sum(terms.gravity ** 2, axis=-1)
    return j_m, j_e


def cost_terms(arm: Arm, q, *, check: str = "raise", man_floor: float = 1e-9):
    """(J_M [...], J_E [...]) = (1 / man(q), ||g(q)||^2) for q [..., 7] (paper 2, eqs. 6-7).

    man(q) is floored at man_floor so that J_M stays finite at an exact singularity.
    """
    return cost_terms_from(arm_terms(arm, q, check=check), man_floor=man_floor)
