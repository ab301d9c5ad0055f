"""Paper 1 as a pipeline of stages, each a function of (config, key) and its inputs.

    cfg = load_config("configs/vpr_small.yaml")                  # frozen VPRConfig (avr.config)
    per = perception(cfg, ws)                                    # images -> CNN -> PDVs (disk cache)
    arrays = prepare(cfg, per.pdv)                               # O(o | x, c), test obs, test set
    solved = plan(cfg, [arrays], key)                            # solve_batch, stopped at a gap
    ev = evaluate(cfg, arrays, solved[0].planner, key)           # every method on every test

Stages: `perception` (avr.vpr.perception: renders / NCLT images, the classifier, its PDVs; cached
on disk by its inputs), `prepare` (the observation model estimated from the planner-domain PDVs,
the discretised test-domain observations and the test set; cached in memory by its inputs),
`plan` (the VPR MOMDP of each workspace, solved together by avr.pomdp.solve_batch: each
solve stops when its gap at b0 is at most `solver.precision` or after `solver.steps` rounds,
never at a wall-clock budget, so a result does not depend on the machine's speed) and
`evaluate` (single / random / random_legal / random_matched / proposed on the paper's protocol,
`eval.seeds` repetitions, avr.vpr.evaluate). The in-graph variant of plan + evaluate (one jitted
function of the cost leaves, vmapped by `avr sweep`) is avr.vpr.program.

Repeats: `classifier.trainings` independent CNN trainings per workspace (perception(...,
training=t)), each with its own PDVs, observation model and solve; `eval.seeds` evaluation
repetitions of each (only what is random at run time: the hypothesised starts and the random
methods' actions). `join_trainings` concatenates a workspace's evaluations ([T R E]).

Keys: `stage_keys(config, workspace)` -> (solve, evaluate); training t evaluates with
`eval_key(config, workspace, t)` (the evaluate key for t = 0, folded with t otherwise), and
repetition r of that evaluation uses split(fold_in(its key, r)) = (hypotheses, episodes). Every ablation evaluates with its
workspace's key, so its tests and hypotheses are the main run's (paired comparisons).

Axis letters (docs/axes.md): G grid cells, C routes, L frames, O observations, E tests,
H hypotheses, R repetitions, T decision steps (T also CNN trainings in [T R E]), M (workspace,
training) models solved together.
"""
from __future__ import annotations

import json
import time
from typing import Dict, List, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.config import ConfigError, VPRConfig, load, validate
from avr.cache import array_digest, canonical
from avr.vpr.perception import ROLES, Perception, images, perception

__all__ = ["ABLATION_SECTIONS", "METHODS", "Evaluation", "Perception", "ROLES", "Solved",
           "VPRArrays", "build_momdp", "eval_key", "evaluate", "images", "join_trainings",
           "load_config", "perception", "plan", "prepare", "stage_keys", "synthetic_pdv",
           "with_overrides"]

Array = jax.Array
METHODS = ("single", "random", "random_legal", "random_matched", "proposed")
# Sections an ablation may override: they change the planner, not the images or the CNN.
ABLATION_SECTIONS = ("obs", "task", "costs", "solver", "mht")
PDV_FLOOR = 1e-12       # log PDV of a zero entry (a CNN softmax is never exactly 0 in float64)


# ---------------------------------------------------------------------------------------------
# Config: the frozen schema (avr.config.VPRConfig), with the ablations' overrides checked.

def load_config(path, overrides=()) -> VPRConfig:
    """configs/vpr*.yaml as a VPRConfig (avr.config.load: unknown keys, types and ranges checked,
    errors naming file, line, key and value), every ablation's overrides checked too."""
    cfg = load(path, VPRConfig, overrides)
    for name, sets in cfg.ablations.items():
        with_overrides(cfg, sets, f"{path}: ablations.{name}")
    return cfg


def with_overrides(config: VPRConfig, sets, where: str) -> VPRConfig:
    """config with dotted overrides {"section.key": value} (sections: ABLATION_SECTIONS),
    re-validated by the schema; ConfigError naming `where` and the key otherwise."""
    if not isinstance(sets, dict):
        raise ConfigError(f"{where}: expected a mapping of section.key: value, got {sets!r}")
    data = config.model_dump(mode="json")
    for key, value in sets.items():
        parts = str(key).split(".")
        if len(parts) != 2 or parts[0] not in ABLATION_SECTIONS:
            raise ConfigError(f"{where}.{key}: expected section.key with section in "
                              f"{ABLATION_SECTIONS}")
        if parts[1] not in data[parts[0]]:
            raise ConfigError(f"{where}.{key}: unknown key (known: {sorted(data[parts[0]])})")
        data[parts[0]][parts[1]] = value
    return validate(data, VPRConfig, source=where)


def stage_keys(config: VPRConfig, workspace: int):
    """(solve key, evaluation key) of one workspace: split(fold_in(key(seed), workspace))."""
    k_solve, k_eval = jax.random.split(jax.random.fold_in(jax.random.key(config.seed), workspace))
    return k_solve, k_eval


def eval_key(config: VPRConfig, workspace: int, training: int) -> Array:
    """The evaluation key of one training's planner: stage_keys' second for training 0 (the key of
    runs before classifier.trainings), fold_in(it, t) for training t >= 1 (fresh hypotheses)."""
    k = stage_keys(config, workspace)[1]
    return k if training == 0 else jax.random.fold_in(k, training)


# ---------------------------------------------------------------------------------------------
# Prepare: observation model, test-domain observations, test set.

@struct.dataclass
class VPRArrays:
    """What planning and evaluation read about one workspace."""
    image_obs: Array     # [G + 1, C, O_img] O(o | x, c) of one new image (planner domain)
    test_obs: Array      # [C, L] int32 discretised test-domain PDV of each frame
    test_log_pdv: Array  # [C, L, C] float32 log PDV of each test frame
    routes: Array        # [E] int32 the test set: route of each test ...
    starts: Array        # [E] float32 ... and its start frame


_PREPARED: Dict[str, VPRArrays] = {}


def prepare(config: VPRConfig, pdv: Dict[str, np.ndarray]) -> VPRArrays:
    """The planning stage's arrays from the planner / test PDVs [C, L, C] (cached in memory by
    the PDVs' contents and the obs / task / eval / scene sections)."""
    from avr.vpr.evaluate import test_set
    from avr.vpr.obsmodel import discretise, estimate_observation_model
    planner, test = (np.asarray(pdv[r], np.float64) for r in ("planner", "test"))
    sc = config.scene
    want = (sc.num_routes, sc.route_length, sc.num_routes)
    for role, p in (("planner", planner), ("test", test)):
        if p.shape != want:
            raise ValueError(f"prepare: pdv[{role!r}] has shape {p.shape}; scene needs {want}")
    key = array_digest(planner, test) + canonical(config, ("obs", "task", "eval", "scene"))
    if key not in _PREPARED:
        routes, starts = test_set(sc.route_length, sc.num_routes, config.eval.starts,
                                  config.eval.spacing)
        _PREPARED[key] = VPRArrays(
            image_obs=jnp.asarray(estimate_observation_model(config.obs, planner,
                                                             8 * config.task.refine), jnp.float32),
            test_obs=jnp.asarray(np.asarray(discretise(config.obs, test)), jnp.int32),
            test_log_pdv=jnp.asarray(np.log(np.maximum(test, PDV_FLOOR)), jnp.float32),
            routes=jnp.asarray(routes), starts=jnp.asarray(starts))
    return _PREPARED[key]


def synthetic_pdv(num_routes: int, route_length: int, signal: float, noise: float, seed: int):
    """[C, L, C] softmax(signal onehot(c) + noise eps): a stand-in for the CNN's PDVs."""
    rng = np.random.default_rng(seed)
    logits = signal * np.eye(num_routes)[:, None, :] + noise * rng.standard_normal(
        (num_routes, route_length, num_routes))
    e = np.exp(logits - logits.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# Plan: the MOMDP of each workspace, solved together, stopped at the stated gap.

def build_momdp(config: VPRConfig, image_obs, costs: Optional[dict] = None, discount=None):
    """The VPR MOMDP (avr.vpr.task) of a config; costs {C_r, C_f, C_b, C_l names}: the config's
    when None; discount: task.discount when None."""
    from avr.vpr.task import Costs, Grid, build_momdp as build
    c = config.costs.model_dump() if costs is None else costs
    gamma = config.task.discount if discount is None else discount
    return build(Grid(config.scene.route_length, config.task.refine),
                 np.asarray(image_obs, np.float64), Costs(**c), float(gamma),
                 horizon=config.task.horizon)


class Solved(NamedTuple):
    """One workspace's solve (host values)."""
    planner: object          # avr.vpr.evaluate.Planner (model, alpha vectors, costs)
    lower: float             # bounds at b0
    upper: float
    rounds: int              # rounds run (< solver.steps when the gap closed)
    converged: bool          # upper - lower <= solver.precision
    solve_s: float           # wall time of the batch call (shared by its workspaces) ...
    compile_s: float         # ... of which compiling
    num_alpha: int
    num_x: int
    num_observations: int


def plan(config: VPRConfig, arrays: Sequence[VPRArrays], key: Array) -> List[Solved]:
    """Solve the MOMDPs of M workspaces (same config, each its own observation model) in one
    solve_batch call: `solver.steps` rounds at most, each stopping once upper - lower <=
    `solver.precision` at b0. key: the solve key of the first workspace (stage_keys)."""
    from avr.pomdp import solve_batch
    from avr.pomdp.solver import SolverConfig
    from avr.vpr import mht
    from avr.vpr.evaluate import Planner
    models = [build_momdp(config, a.image_obs) for a in arrays]
    s = config.solver
    res = solve_batch(models, SolverConfig(depth=s.depth), key, steps=s.steps,
                      precision=s.precision)
    costs = np.asarray(mht.paper_action_costs(config.costs.image_cost, config.costs.move_cost))
    out = []
    for i, (model, a) in enumerate(zip(models, arrays)):
        alphas = jax.tree.map(np.asarray, res.alphas[i])
        planner = Planner(model=model, alphas=alphas, image_obs=np.asarray(a.image_obs),
                          costs=costs, horizon=config.task.horizon)
        lo, up = float(res.lower[i]), float(res.upper[i])
        out.append(Solved(planner=planner, lower=lo, upper=up, rounds=int(res.rounds[i]),
                          converged=bool(up - lo <= s.precision), solve_s=float(res.time_s),
                          compile_s=float(res.compile_s),
                          num_alpha=int(np.sum(np.asarray(alphas.x) >= 0)),
                          num_x=int(model.num_x), num_observations=int(model.num_observations)))
    return out


# ---------------------------------------------------------------------------------------------
# Evaluate: every method on the paper's test protocol.

class Evaluation(NamedTuple):
    """Per-test outcomes of each method, R repetitions of the E tests concatenated ([R E])."""
    results: Dict[str, Dict[str, np.ndarray]]   # method -> correct, correct_belief, answer,
    #                                             n_obs, travel, clamped, illegal_end: [R E]
    traces: Dict[str, Dict[str, np.ndarray]]    # method -> action, position [R E, T]; belief
    #                                             [R E, T, C] (mean over hypotheses)
    routes: np.ndarray                          # [R E] int32
    starts: np.ndarray                          # [R E] float32
    repetition: np.ndarray                      # [R E] int32
    hyp_starts: np.ndarray                      # [R E, H] float32
    training: Optional[np.ndarray] = None       # [R E] int32 CNN training (join_trainings)


def eval_keys(key: Array, reps: int):
    """The keys of repetition r: (hypotheses key, episodes key) = split(fold_in(key, r))."""
    return [tuple(jax.random.split(jax.random.fold_in(key, r))) for r in range(reps)]


def evaluate(config: VPRConfig, arrays: VPRArrays, planner, key: Array,
             methods: Sequence[str] = METHODS) -> Evaluation:
    """Run `methods` on the E tests for `eval.seeds` repetitions (key: stage_keys' second)."""
    from avr.vpr.evaluate import EpisodeDomain, hypothesis_starts, run_tests
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"evaluate: unknown methods {unknown} (known: {METHODS})")
    if "random_matched" in methods and "proposed" not in methods:
        raise ValueError("evaluate: random_matched needs proposed's image counts: evaluate "
                         "proposed too")
    sc, ev = config.scene, config.eval
    domain = EpisodeDomain(obs=arrays.test_obs, log_pdv=arrays.test_log_pdv)
    routes, starts = np.asarray(arrays.routes), np.asarray(arrays.starts)
    order = sorted(methods, key=lambda m: (m != "proposed", methods.index(m)))   # proposed first
    res: Dict[str, list] = {m: [] for m in methods}
    tr: Dict[str, list] = {m: [] for m in methods}
    hyps = []
    for k_h, k_e in eval_keys(key, ev.seeds):
        hyp = hypothesis_starts(k_h, starts, config.mht.hypotheses, config.mht.spread,
                                sc.route_length)
        hyps.append(hyp)
        keys = jax.random.split(k_e, len(starts))
        for m in order:
            matched = m == "random_matched"
            targets = res["proposed"][-1]["n_obs"] if matched else None
            travel = res["proposed"][-1]["travel"] if matched else None
            r, t = run_tests(planner, domain, routes, starts, hyp, keys, targets, travel, method=m,
                             route_length=sc.route_length, cells=8 * config.task.refine,
                             max_steps=ev.max_steps)
            res[m].append(jax.tree.map(np.asarray, r))
            tr[m].append(jax.tree.map(np.asarray, t))
    cat = lambda rs: {k: np.concatenate([r[k] for r in rs]) for k in rs[0]}
    reps = ev.seeds
    return Evaluation(results={m: cat(v) for m, v in res.items()},
                      traces={m: cat(v) for m, v in tr.items()},
                      routes=np.tile(routes, reps), starts=np.tile(starts, reps),
                      repetition=np.repeat(np.arange(reps, dtype=np.int32), len(starts)),
                      hyp_starts=np.concatenate(hyps),
                      training=np.zeros(reps * len(starts), np.int32))


def join_trainings(evs: Sequence[Evaluation]) -> Evaluation:
    """One workspace's evaluations of its T trainings (evs[t] of training t, each [R E]) as one
    Evaluation [T R E]: every array concatenated in training order, `training` set to t."""
    if not evs:
        raise ValueError("join_trainings: no evaluations")
    cat = lambda xs: np.concatenate(list(xs))
    nest = lambda get: {m: {k: cat(get(e)[m][k] for e in evs) for k in get(evs[0])[m]}
                        for m in get(evs[0])}
    return Evaluation(results=nest(lambda e: e.results), traces=nest(lambda e: e.traces),
                      routes=cat(e.routes for e in evs), starts=cat(e.starts for e in evs),
                      repetition=cat(e.repetition for e in evs),
                      hyp_starts=cat(e.hyp_starts for e in evs),
                      training=cat(np.full(len(e.routes), t, np.int32) for t, e in enumerate(evs)))


def per_test_arrays(ev: Evaluation, prefix: str, workspace: int, seed: int) -> Dict[str, np.ndarray]:
    """Flat {prefix/method/field: array} of every episode of an Evaluation, for an .npz: the
    test (workspace, route, start, repetition, training, seed, hypothesised starts), its outcome (answer,
    correct, correct_belief, n_obs = images, travel [frames], illegal_end, clamped) and its
    path (action and position per decision step; action -1 after the episode ended)."""
    out = {f"{prefix}/workspace": np.full(ev.routes.shape, workspace, np.int32),
           f"{prefix}/route": ev.routes, f"{prefix}/start": ev.starts,
           f"{prefix}/repetition": ev.repetition,
           f"{prefix}/seed": np.full(ev.routes.shape, seed, np.int32),
           f"{prefix}/hyp_starts": ev.hyp_starts,
           f"{prefix}/training": (np.zeros(ev.routes.shape, np.int32) if ev.training is None
                                  else ev.training)}
    for m, r in ev.results.items():
        for k, v in r.items():
            out[f"{prefix}/{m}/{k}"] = v
        out[f"{prefix}/{m}/action"] = ev.traces[m]["action"].astype(np.int8)
        out[f"{prefix}/{m}/position"] = ev.traces[m]["position"].astype(np.float32)
    return out


def solve_record(s: Solved) -> dict:
    """The JSON record of a Solved (bounds, rounds, time)."""
    return dict(lower=s.lower, upper=s.upper, gap=s.upper - s.lower, rounds=s.rounds,
                converged=s.converged, solve_s=s.solve_s, compile_s=s.compile_s,
                num_alpha=s.num_alpha, num_x=s.num_x, num_observations=s.num_observations)


def describe(config: VPRConfig) -> str:
    """The canonical JSON of a whole config (for records and cache keys)."""
    return json.dumps(config.model_dump(mode="json"), sort_keys=True)


def timed(fn, *args, **kwargs):
    """(fn(*args, **kwargs), seconds)."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0
