"""Paper 2's per-viewpoint robot terms inside a jitted graph: MJX kinematics and dynamics, a JAX
damped-least-squares IK for a movable base, and the lambda-weighted view cost.

Everything here is a pure function of an `ArmModel` (an mjx.Model plus the ids it needs; the
payload mass is a leaf, so a sweep can vmap over it), so that

    arm = load_panda("hand+camera"); am = arm_model(arm)
    terms = viewpoint_terms(with_payload_mass(am, 1.2), poses, base, q_init, lam_m, lam_e)

recomputes J_M, J_E and the view cost of every viewpoint for a new payload, lambda pair or base
placement in one compiled call (`jax.vmap` it over any of them). Shapes: V viewpoints, R IK
restarts, Q = 7 joints.

    J_M(v) = 1 / sqrt(det(J(q_v) J(q_v)^T))      (paper 2, eq. 6; J the camera-site Jacobian)
    J_E(v) = ||g(q_v)||^2                         (eq. 7; g the gravity torque, N^2 m^2)
    view_cost(v) = lam_m J_M(v) / mean J_M + lam_e J_E(v) / mean J_E   (means over reachable v,
                   as avr.aor.task.view_costs)

IK: q <- clip(q + clip(J^T (J J^T + damping I)^-1 e, +-MAX_STEP), limits) for `iters` steps from
each of R starts, e = (position error, world-frame rotation vector); the accepted start with the
lowest J_M + select_lam J_E is kept, as avr.robot.ik.solve_ik chooses among pytorch-kinematics
candidates. A viewpoint is reachable when some start ends within POS_TOL and ROT_TOL.

On CPU the per-(viewpoint, start) kernel runs under `lax.map` (XLA's CPU compile of a vmapped
MJX graph is several times slower, see avr/robot/arm.py); on an accelerator under `vmap`.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from flax import struct

from avr.robot.ik import POS_TOL, ROT_TOL

MAX_STEP = 0.3          # rad per IK step and joint (keeps DLS steps inside the linear regime)
MAN_FLOOR = 1e-9        # man(q) floor, as avr.robot.arm.cost_terms_from


@struct.dataclass
class ArmModel:
    """An mjx.Model of the Panda and what the kernels need; `mx.body_mass` is a leaf."""
    mx: object                  # mujoco.mjx.Model
    d0: object                  # mujoco.mjx.Data at qpos0
    q_min: object               # [Q]
    q_max: object               # [Q]
    site_id: int = struct.field(pytree_node=False)
    body_id: int = struct.field(pytree_node=False)       # body carrying the camera site
    payload_body: int = struct.field(pytree_node=False)  # body whose mass is the payload leaf


def arm_model(arm, payload_body: str = "hand") -> ArmModel:
    """ArmModel of an avr.robot.Arm. `payload_body` names the body whose mass the payload sweeps
    set (the hand for payload "hand" / "hand+camera"; link7 for "none")."""
    import jax.numpy as jnp
    import mujoco
    body = mujoco.mj_name2id(arm.mj_model, mujoco.mjtObj.mjOBJ_BODY, payload_body)
    if body < 0:
        names = [arm.mj_model.body(i).name for i in range(arm.mj_model.nbody)]
        raise ValueError(f"arm_model: no body {payload_body!r} in the {arm.payload!r} arm "
                         f"(bodies: {names})")
    return ArmModel(mx=arm.mjx_model, d0=arm.mjx_data0, q_min=jnp.asarray(arm.q_min, jnp.float32),
                    q_max=jnp.asarray(arm.q_max, jnp.float32), site_id=arm.site_id,
                    body_id=arm.body_id, payload_body=int(body))


def payload_mass(am: ArmModel):
    """The payload body's mass [] (kg)."""
    return am.mx.body_mass[am.payload_body]


def with_payload_mass(am: ArmModel, mass) -> ArmModel:
    """am with the payload body's mass set to `mass` (traceable; CoM and inertia unchanged, which
    is all that g(q) and J depend on besides the mass)."""
    return am.replace(mx=am.mx.replace(body_mass=am.mx.body_mass.at[am.payload_body].set(mass)))


class Terms(NamedTuple):
    gravity: object         # [Q]   g(q) (N m)
    jacobian: object        # [6, Q] camera site, world axes (linear; angular)
    site_pos: object        # [3]
    site_rot: object        # [3, 3]


def _forward(am: ArmModel, q, dynamics: bool) -> Terms:
    import jax.numpy as jnp
    from mujoco import mjx
    m = am.mx
    d = am.d0.replace(qpos=jnp.asarray(q, m.body_pos.dtype))
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    gravity = mjx.rne(m, d).qfrc_bias if dynamics else jnp.zeros_like(d.qpos)
    pos = d.site_xpos[am.site_id]
    jacp, jacr = mjx.jac(m, d, pos, am.body_id)                      # [Q, 3] each
    return Terms(gravity=gravity, jacobian=jnp.concatenate([jacp.T, jacr.T], axis=0),
                 site_pos=pos, site_rot=d.site_xmat[am.site_id].reshape(3, 3))


def terms(am: ArmModel, q) -> Terms:
    """g(q), J(q) and the camera pose of one configuration q [Q] (pure JAX)."""
    return _forward(am, q, dynamics=True)


def cost_terms(am: ArmModel, q):
    """(J_M [], J_E []) of one configuration q [Q]."""
    import jax.numpy as jnp
    t = terms(am, q)
    jjt = t.jacobian @ t.jacobian.T
    man = jnp.sqrt(jnp.clip(jnp.linalg.det(jjt), 0.0, None))
    return 1.0 / jnp.maximum(man, MAN_FLOOR), jnp.sum(t.gravity ** 2)


def rotation_vector(r):
    """Rotation vector [3] of a rotation matrix r [3, 3] (angle from atan2: exact near 0)."""
    import jax.numpy as jnp
    w = jnp.stack([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = jnp.linalg.norm(w)
    angle = jnp.arctan2(s / 2.0, (jnp.trace(r) - 1.0) / 2.0)
    return jnp.where(s > 1e-9, angle / jnp.maximum(s, 1e-9), 0.5) * w


def pose_error(am: ArmModel, q, target):
    """(e [6], position error [] m, rotation error [] rad) of q against target [4, 4]."""
    import jax.numpy as jnp
    t = _forward(am, q, dynamics=False)
    e_pos = target[:3, 3] - t.site_pos
    e_rot = rotation_vector(target[:3, :3] @ t.site_rot.T)           # world frame
    return jnp.concatenate([e_pos, e_rot]), jnp.linalg.norm(e_pos), jnp.linalg.norm(e_rot), t


def ik_dls(am: ArmModel, target, q0, *, iters: int = 100, damping: float = 1e-4):
    """Damped-least-squares IK of the camera site to target [4, 4] (base frame) from q0 [Q].
    -> (q [Q], position error [] m, rotation error [] rad)."""
    import jax
    import jax.numpy as jnp

    def step(_, q):
        e, _, _, t = pose_error(am, q, target)
        j = t.jacobian
        dq = j.T @ jnp.linalg.solve(j @ j.T + damping * jnp.eye(6, dtype=j.dtype), e)
        return jnp.clip(q + jnp.clip(dq, -MAX_STEP, MAX_STEP), am.q_min, am.q_max)

    q = jax.lax.fori_loop(0, iters, step, jnp.asarray(q0, am.q_min.dtype))
    _, pos_err, rot_err, _ = pose_error(am, q, target)
    return q, pos_err, rot_err


def _batch(fn, xs, use_map: bool):
    import jax
    return jax.lax.map(lambda a: fn(*a), xs) if use_map else jax.vmap(fn)(*xs)


def _use_map() -> bool:
    import jax
    return jax.default_backend() == "cpu"


def solve_ik(am: ArmModel, targets, starts, *, iters: int = 100, damping: float = 1e-4,
             select_lam: float = 0.0, pos_tol: float = POS_TOL, rot_tol: float = ROT_TOL):
    """IK of targets [V, 4, 4] from starts [V, R, Q] (per viewpoint) or [R, Q] (shared).

    -> dict q [V, Q], reachable [V], pos_err [V], rot_err [V], j_m [V], j_e [V] (NaN where
    unreachable), choosing among the accepted starts the lowest J_M + select_lam J_E."""
    import jax.numpy as jnp
    v = targets.shape[0]
    starts = jnp.asarray(starts, jnp.float32)
    if starts.ndim == 2:
        starts = jnp.broadcast_to(starts[None], (v,) + starts.shape)
    r = starts.shape[1]
    tgt = jnp.broadcast_to(jnp.asarray(targets, jnp.float32)[:, None], (v, r, 4, 4))

    def one(target, q0):
        q, pe, re = ik_dls(am, target, q0, iters=iters, damping=damping)
        j_m, j_e = cost_terms(am, q)
        return q, pe, re, j_m, j_e

    q, pe, re, j_m, j_e = _batch(one, (tgt.reshape(v * r, 4, 4), starts.reshape(v * r, -1)),
                                 _use_map())
    q, pe, re, j_m, j_e = (a.reshape((v, r) + a.shape[1:]) for a in (q, pe, re, j_m, j_e))
    ok = (pe <= pos_tol) & (re <= rot_tol)                                   # [V, R]
    score = jnp.where(ok, j_m + select_lam * j_e, jnp.inf)
    best = jnp.argmin(score, axis=1)                                         # [V]
    pick = lambda a: jnp.take_along_axis(a, best.reshape((v, 1) + (1,) * (a.ndim - 2)), 1)[:, 0]
    reachable = ok.any(axis=1)
    nan = lambda a: jnp.where(reachable.reshape((v,) + (1,) * (a.ndim - 1)), a, jnp.nan)
    return dict(q=nan(pick(q)), reachable=reachable, pos_err=pick(pe), rot_err=pick(re),
                j_m=nan(pick(j_m)), j_e=nan(pick(j_e)))


def poses_in_base(poses_table, base):
    """Camera poses [V, 4, 4] in the table frame -> the robot base frame, the base standing at
    `base` [3] (table frame, no rotation: as experiments/aor.py places it)."""
    import jax.numpy as jnp
    return poses_table.at[:, :3, 3].add(-jnp.asarray(base, poses_table.dtype))


def view_cost(j_m, j_e, reachable, lam_m, lam_e):
    """lam_m J_M / mean J_M + lam_e J_E / mean J_E per viewpoint [V] (means over reachable
    viewpoints, as avr.aor.task.view_costs with its reference values); NaN where unreachable."""
    import jax.numpy as jnp
    n = jnp.maximum(reachable.sum(), 1)
    ref_m = jnp.where(reachable, j_m, 0.0).sum() / n
    ref_e = jnp.where(reachable, j_e, 0.0).sum() / n
    return jnp.where(reachable, lam_m * j_m / ref_m + lam_e * j_e / ref_e, jnp.nan)


def viewpoint_terms(am: ArmModel, poses_table, base, starts, lam_m, lam_e, *, iters: int = 100,
                    select_lam: float = 0.0):
    """Everything the AOR planning model takes from the robot, in one traceable call.

    poses_table [V, 4, 4] camera poses (table frame), base [3] base position (table frame),
    starts [V, R, Q] or [R, Q] IK starts, lam_m / lam_e [] weights; the payload mass is the
    leaf `payload_mass(am)`. -> dict q, reachable, pos_err, rot_err, j_m, j_e, view_cost (all [V]
    or [V, Q])."""
    out = solve_ik(am, poses_in_base(poses_table, base), starts, iters=iters,
                   select_lam=select_lam)
    out["view_cost"] = view_cost(out["j_m"], out["j_e"], out["reachable"], lam_m, lam_e)
    return out


def terms_at(am: ArmModel, qs, lam_m=0.0, lam_e=0.0):
    """J_M, J_E and view cost of given configurations qs [V, Q] (no IK): -> dict of [V]."""
    import jax.numpy as jnp
    j_m, j_e = _batch(lambda q: cost_terms(am, q), (qs,), _use_map())
    reachable = jnp.all(jnp.isfinite(qs), axis=-1)
    return dict(j_m=j_m, j_e=j_e, view_cost=view_cost(j_m, j_e, reachable, lam_m, lam_e))
