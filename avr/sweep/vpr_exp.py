"""`experiment: vpr`: paper 1's MOMDP (avr.vpr.task.build_momdp) for each (C_b, C_l, C_r, C_f,
gamma), solved by the batched point-based solver and simulated, as one pure function under vmap.

The reward of the VPR task is linear in the four costs with no constant term (a move of i L/8
costs i C_l + C_b, answering gives +C_r or -C_f, a forbidden move -10 (C_r + C_f)), so each group
builds the model once per unit cost on the host and a run's reward is the cost-weighted sum of
those four bases, in the graph. `make` checks the reconstruction against build_momdp at the
config's own costs. The observation model is fixed per group: from `obs_model` (an .npz with
`image_obs`, as experiments/vpr.py writes) or from synthetic PDVs (`synthetic`).

Metrics (solver_exp.solve_and_evaluate_chunk: one solve_batch call per chunk): lower, upper (QMDP),
return_mean, return_sem. Paper 1's evaluation protocol (MHT over test starts, success rate)
runs in experiments/vpr.py; it is not in this graph yet.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, NamedTuple

import numpy as np

from avr.config import ConfigError, VPRConfig, VPRSweepExperiment, read_yaml, validate

VMAPPED = ("image_cost", "move_cost", "reward_correct", "penalty_wrong", "discount")
METRICS = ("lower", "upper", "return_mean", "return_sem")
COSTS = ("reward_correct", "penalty_wrong", "image_cost", "move_cost")
LINEAR_ATOL = 1e-3      # float32 model rewards (|R| <= 2000) rebuilt from the four bases


class Prepared(NamedTuple):
    vpr: VPRConfig
    base: object            # MOMDP with the config's costs
    reward_basis: object    # [4, A, X, Y] reward per unit of each of COSTS (float64, NumPy)
    variant: object         # leaves {k: float} -> MOMDP
    run_chunk: object


def vpr_config(cfg: VPRSweepExperiment, source: str) -> VPRConfig:
    from avr.sweep.core import _deep_merge
    path = Path(cfg.vpr_config)
    data, lines = read_yaml(path)
    return validate(_deep_merge(data, dict(cfg.vpr)), VPRConfig, source=f"{source}: {path}",
                    lines=lines)


def synthetic_pdv(num_routes: int, route_length: int, signal: float, noise: float, seed: int):
    """[C, L, C] softmax(signal onehot(c) + noise eps) (a stand-in for the CNN's PDVs)."""
    rng = np.random.default_rng(seed)
    logits = signal * np.eye(num_routes)[:, None, :] + noise * rng.standard_normal(
        (num_routes, route_length, num_routes))
    e = np.exp(logits - logits.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def image_observation(cfg: VPRSweepExperiment, vcfg: VPRConfig, source: str) -> np.ndarray:
    from avr.vpr.obsmodel import ObsConfig, estimate_observation_model
    cells = 8 * vcfg.task.refine
    if cfg.obs_model:
        path = Path(cfg.obs_model)
        if not path.is_file():
            raise ConfigError(f"{source}: 'obs_model' = {cfg.obs_model!r}: no such file")
        with np.load(path) as z:
            if "image_obs" not in z:
                raise ConfigError(f"{source}: 'obs_model' {path} has no array 'image_obs'")
            obs = np.asarray(z["image_obs"], np.float64)
        if obs.shape[0] != cells + 1 or obs.shape[1] != vcfg.scene.num_routes:
            raise ConfigError(f"{source}: 'obs_model' image_obs has shape {obs.shape}; the config "
                              f"needs [{cells + 1}, {vcfg.scene.num_routes}, O]")
        return obs
    s = cfg.synthetic
    pdv = synthetic_pdv(vcfg.scene.num_routes, vcfg.scene.route_length, s.signal, s.noise, s.seed)
    ocfg = ObsConfig(kind=vcfg.obs.kind, edges=tuple(vcfg.obs.edges),
                     prior_weight=vcfg.obs.prior_weight)
    return estimate_observation_model(ocfg, pdv, cells)


def _momdp(vcfg: VPRConfig, image_obs, costs: dict, discount: float):
    from avr.vpr.task import Costs, Grid, build_momdp
    grid = Grid(vcfg.scene.route_length, vcfg.task.refine)
    return build_momdp(grid, image_obs, Costs(**costs), discount, horizon=vcfg.task.horizon)


def make(cfg: VPRSweepExperiment, source: str = "spec") -> Prepared:
    import jax.numpy as jnp
    from avr.sweep.solver_exp import solve_and_evaluate_chunk
    vcfg = vpr_config(cfg, source)
    obs = image_observation(cfg, vcfg, source)
    own = {k: getattr(vcfg.costs, k) for k in COSTS}
    base = _momdp(vcfg, obs, own, vcfg.task.discount)
    basis = np.stack([np.asarray(_momdp(vcfg, obs, {k: float(k == j) for k in COSTS},
                                        vcfg.task.discount).reward, np.float64)
                      for j in COSTS])                                        # [4, A, X, Y]
    rebuilt = np.tensordot(np.array([own[k] for k in COSTS]), basis, 1)
    err = float(np.max(np.abs(rebuilt - np.asarray(base.reward, np.float64))))
    if err > LINEAR_ATOL:
        raise ConfigError(f"{source}: the VPR reward is not linear in the costs here (max error "
                          f"{err:.3g}); avr.vpr.task changed; the vpr sweep adapter needs updating")

    def variant(leaves: Dict[str, float]):
        w = np.array([leaves[k] for k in COSTS], np.float64)
        return base.replace(reward=jnp.asarray(np.tensordot(w, basis, 1), jnp.float32),
                            discount=jnp.asarray(leaves["discount"], jnp.float32))

    def run_chunk(leaves, seeds, devices):
        models = [variant({k: v[j] for k, v in leaves.items()}) for j in range(len(seeds))]
        return solve_and_evaluate_chunk(models, seeds, cfg.solver, cfg.eval, devices)
    return Prepared(vpr=vcfg, base=base, reward_basis=basis, variant=variant,
                    run_chunk=run_chunk)


def leaves_of(cfg: VPRSweepExperiment, prepared: Prepared) -> Dict[str, float]:
    c, t = prepared.vpr.costs, prepared.vpr.task
    pick = lambda mine, theirs: theirs if mine is None else mine
    return {"image_cost": pick(cfg.image_cost, c.image_cost),
            "move_cost": pick(cfg.move_cost, c.move_cost),
            "reward_correct": pick(cfg.reward_correct, c.reward_correct),
            "penalty_wrong": pick(cfg.penalty_wrong, c.penalty_wrong),
            "discount": pick(cfg.discount, t.discount)}
