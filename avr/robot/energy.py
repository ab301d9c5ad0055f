"""Paper 2, eq. 9: the trajectory term  W = integral of qdot(t)^T tau(t) dt  of a move q0 -> q1.

The path is the straight joint-space line with a quintic (minimum-jerk) time law, at rest at both
ends; tau(t) = M(q) qddot + C(q, qdot) qdot + g(q) is full inverse dynamics (C MuJoCo mj_rne with
accelerations; no friction), sampled at `steps` points and integrated with the trapezoid rule.
Rest to rest and without friction, the signed W equals U(q1) - U(q0) (work-energy theorem), which
the tests check; mode="positive" integrates only the positive joint power,
sum_i max(qdot_i tau_i, 0), i.e. what motors without regeneration spend. C MuJoCo rather than
MJX: it is an option evaluated per pair of viewpoints outside the planner's graph, and it costs
no compile.
"""
from __future__ import annotations

import numpy as np

from avr.robot.arm import Arm, validate_q


def quintic_profile(t: np.ndarray):
    """s(t), s'(t), s''(t) of the minimum-jerk law on t in [0, 1] (s(0)=0, s(1)=1, rest ends)."""
    s = 10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5
    ds = 30 * t ** 2 - 60 * t ** 3 + 30 * t ** 4
    dds = 60 * t - 180 * t ** 2 + 120 * t ** 3
    return s, ds, dds


def trajectory_torques(arm: Arm, q0, q1, *, duration: float = 2.0, steps: int = 201):
    """Samples of the move: (t [T], q [T, 7], qdot [T, 7], tau [T, 7]) with tau from mj_rne."""
    import mujoco
    q0 = validate_q(arm, q0, "trajectory: q0")[0]
    q1 = validate_q(arm, q1, "trajectory: q1")[0]
    if not duration > 0 or steps < 3:
        raise ValueError(f"trajectory: duration={duration} s, steps={steps}: need > 0 and >= 3")
    t = np.linspace(0.0, duration, steps)
    s, ds, dds = quintic_profile(t / duration)
    dq = q1 - q0
    q = q0 + s[:, None] * dq
    qd = (ds / duration)[:, None] * dq
    qdd = (dds / duration ** 2)[:, None] * dq
    model = arm.mj_model
    data = mujoco.MjData(model)
    tau = np.zeros_like(q)
    res = np.zeros(model.nv)
    for k in range(steps):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[k], qd[k], qdd[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        mujoco.mj_rne(model, data, 1, res)
        tau[k] = res
    return t, q, qd, tau


def trajectory_energy(arm: Arm, q0, q1, *, duration: float = 2.0, steps: int = 201,
                      mode: str = "signed") -> float:
    """W = int qdot^T tau dt (J) of the move q0 -> q1; mode "signed" or "positive"."""
    if mode not in ("signed", "positive"):
        raise ValueError(f"trajectory_energy: mode={mode!r}, expected 'signed' or 'positive'")
    t, _, qd, tau = trajectory_torques(arm, q0, q1, duration=duration, steps=steps)
    power = qd * tau                                                     # [T, 7]
    if mode == "positive":
        power = np.maximum(power, 0.0)
    return float(np.trapezoid(power.sum(axis=1), t))


def energy_cost(arm: Arm, q_from, q_to, *, duration: float = 2.0, steps: int = 201,
                mode: str = "signed") -> float:
    """Eq. 9: J_E = ||g(q_to)||^2 + W(q_from -> q_to)."""
    from avr.robot.arm import gravity_torque
    g = gravity_torque(arm, q_to)
    return float(np.sum(np.asarray(g, np.float64) ** 2)) + trajectory_energy(
        arm, q_from, q_to, duration=duration, steps=steps, mode=mode)


def pairwise_trajectory_energy(arm: Arm, qs, *, duration: float = 2.0, steps: int = 101,
                               mode: str = "signed") -> np.ndarray:
    """W[i, j] of the move qs[i] -> qs[j] for qs [V, 7] -> [V, V] (J); NaN rows/columns where q
    is NaN (unreachable viewpoints in a ViewpointTable), 0 on the diagonal."""
    qs = np.asarray(qs, np.float64)
    if qs.ndim != 2 or qs.shape[1] != 7:
        raise ValueError(f"pairwise_trajectory_energy: qs has shape {qs.shape}, expected [V, 7]")
    ok = np.all(np.isfinite(qs), axis=1)
    out = np.full((len(qs), len(qs)), np.nan)
    for i in np.flatnonzero(ok):
        for j in np.flatnonzero(ok):
            out[i, j] = 0.0 if i == j else trajectory_energy(
                arm, qs[i], qs[j], duration=duration, steps=steps, mode=mode)
    return out
