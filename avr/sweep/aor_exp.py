"""`experiment: aor`: paper 2's robot terms of the planning model as a pure function of
(payload mass, lambda1, lambda2) under `vmap`, for each base placement (a shape axis).

Per group (one base placement): the planning viewpoints of the AOR config (avr.aor.viewgrid ring
about the target position, table frame) go through the JAX damped-least-squares IK on MJX
kinematics (avr.robot.ingraph.viewpoint_terms; one compiled program for every base, the base is
an argument). Per run, in the batched graph: the payload mass is set in the mjx.Model
(`with_payload_mass`), J_M and J_E of every viewpoint are recomputed by MJX and weighted into
the view cost lambda1 J_M / mean J_M + lambda2 J_E / mean J_E (avr.aor.task.view_costs).

Metrics: `reachable` (viewpoints), `j_m_mean`, `j_e_mean` (over reachable viewpoints),
`view_cost_mean`, `view_cost_min`, `best_view` (argmin of the view cost) and `best_view_j_e`.
The POMDP solve and evaluation of paper 2 are not in this graph yet: they need a batched MOMDP
solver and a pure `run(config, key)` of experiments/aor.py (docs/sweeps.md, "What is next").
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Dict, NamedTuple

import numpy as np

from avr.config import AORConfig, AORSweepExperiment, ConfigError, read_yaml, validate

VMAPPED = ("payload_mass", "lambda_m", "lambda_e")
METRICS = ("reachable", "j_m_mean", "j_e_mean", "view_cost_mean", "view_cost_min", "best_view",
           "best_view_j_e")


class Prepared(NamedTuple):
    aor: AORConfig
    hand_mass: float
    run: object


def aor_config(cfg: AORSweepExperiment, source: str) -> AORConfig:
    from avr.sweep.core import _deep_merge
    path = Path(cfg.aor_config)
    data, lines = read_yaml(path)
    return validate(_deep_merge(data, dict(cfg.aor)), AORConfig, source=f"{source}: {path}",
                    lines=lines)


@functools.lru_cache(maxsize=None)
def _ik_program():
    import jax
    from avr.robot import ingraph
    return jax.jit(lambda am, poses, base, starts, iters: ingraph.viewpoint_terms(
        am, poses, base, starts, 0.0, 0.0, iters=iters), static_argnums=(4,))


def make(cfg: AORSweepExperiment, source: str = "spec") -> Prepared:
    import jax.numpy as jnp
    from avr.aor import viewgrid
    from avr.robot import ingraph, load_panda
    acfg = aor_config(cfg, source)
    v = acfg.viewpoints
    grid = viewgrid.ViewGrid.ring(v.azimuth_step_deg, v.elevations_deg, v.radius, v.look_height)
    poses = jnp.asarray(grid.poses(tuple(acfg.eval.target_position)), jnp.float32)   # [V, 4, 4]
    arm = load_panda(acfg.robot.payload)
    am = ingraph.arm_model(arm, "hand" if acfg.robot.payload != "none" else "link7")
    rng = np.random.default_rng(cfg.ik.seed)
    starts = rng.uniform(arm.q_min, arm.q_max, size=(cfg.ik.restarts, 7))
    starts[0] = 0.5 * (arm.q_min + arm.q_max)
    base = np.asarray(acfg.robot.base, np.float32) + np.array(
        [cfg.base_offset_x, cfg.base_offset_y, 0.0], np.float32)
    ik = _ik_program()(am, poses, jnp.asarray(base), jnp.asarray(starts, jnp.float32),
                       cfg.ik.iters)
    reachable = ik["reachable"]
    if not bool(np.asarray(reachable).any()):
        raise ConfigError(f"{source}: no planning viewpoint is reachable from base {base.tolist()}")
    qs = jnp.where(reachable[:, None], ik["q"], jnp.asarray(starts[0], jnp.float32))

    def run(leaves, seed):
        del seed                                # deterministic given the leaves
        out = ingraph.terms_at(ingraph.with_payload_mass(am, leaves["payload_mass"]), qs,
                               leaves["lambda_m"], leaves["lambda_e"])
        n = jnp.maximum(reachable.sum(), 1)
        mean = lambda a: jnp.where(reachable, a, 0.0).sum() / n
        cost = jnp.where(reachable, out["view_cost"], jnp.inf)
        best = jnp.argmin(cost)
        return dict(reachable=reachable.sum().astype(jnp.float32), j_m_mean=mean(out["j_m"]),
                    j_e_mean=mean(out["j_e"]), view_cost_mean=mean(out["view_cost"]),
                    view_cost_min=cost[best], best_view=best.astype(jnp.float32),
                    best_view_j_e=out["j_e"][best])
    return Prepared(aor=acfg, hand_mass=float(np.asarray(ingraph.payload_mass(am))), run=run)


def leaves_of(cfg: AORSweepExperiment, prepared: Prepared) -> Dict[str, float]:
    p = prepared.aor.proposed
    return {"payload_mass": prepared.hand_mass if cfg.payload_mass is None else cfg.payload_mass,
            "lambda_m": p.lambda_m if cfg.lambda_m is None else cfg.lambda_m,
            "lambda_e": p.lambda_e if cfg.lambda_e is None else cfg.lambda_e}
