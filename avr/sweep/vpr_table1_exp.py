"""`experiment: vpr_table1`: paper 1's whole evaluation (Table I of `python -m experiments.vpr`)
as ONE sweep run, computed by the runner's own stages (avr.vpr.pipeline).

The experiment config is the runner's config itself (avr.config.VPRConfig: a spec names
`base_file: configs/vpr_small.yaml`, and any of its keys is an axis, e.g. `costs.image_cost`,
`scene.difficulty_by_workspace`, `eval.seeds`). The sweep's seed is the config's `seed` (the
runner's `seed: 0` is the sweep's seed 0); a config whose own `seed` is not 0 is refused, so
that no seed is silently replaced. One run does what the runner does before its ablations:

    units = (workspace, training) for each configured workspace and classifier.trainings
    perception(cfg, ws, training=t) -> prepare(cfg, pdv)             per unit (disk cache)
    plan(cfg, [arrays of every unit], stage_keys(cfg, workspaces[0])[0])   one solve_batch
    evaluate(cfg, arrays, planner, eval_key(cfg, ws, t))             per unit, every method
    join_trainings(...) per workspace -> summarise(results[method])

Metrics (one column each, `<block>.<method>.<cell>`): block WS1, WS2, WS3 (config workspace
0, 1, 2; NaN where the config has no such workspace) and `pooled` (every configured workspace's
episodes together, summary.json's `pooled.methods`); method one of avr.vpr.pipeline.METHODS;
cell the table's three: success_rate [%], mean_observations (images), mean_travel [frames].
The values are the runner's summary.json `workspaces.WSk.methods` / `pooled.methods` floats
(table.csv prints them rounded). Beside them `WSk.solver.<lower|upper|rounds>`: the bounds at
b0 and rounds of the workspace's training-0 solve (summary.json's `workspaces.WSk.solver`), which
show the solve (and its key) where the table's discrete outcomes do not.

No vmapped leaves: every config of a sweep is its own group, each run a whole host-side
pipeline (`run_chunk`); a chunk's runs are its group's seeds. Ablations are not run (the table
does not depend on them).
"""
from __future__ import annotations

from typing import Dict, NamedTuple

import numpy as np

from avr.config import ConfigError, VPRConfig
from avr.sweep.registry import ExperimentDef, register
from avr.vpr import pipeline as P
from avr.vpr.evaluate import summarise
from avr.vpr.pipeline import METHODS

WORKSPACES = ("WS1", "WS2", "WS3")        # the paper's workspaces: config workspaces 0, 1, 2
BLOCKS = WORKSPACES + ("pooled",)
CELLS = ("success_rate", "mean_observations", "mean_travel")   # Table I (a), (b), (c)
SOLVE = ("lower", "upper", "rounds")      # training 0's solve of a workspace (summary.json's)
METRICS = (tuple(f"{b}.{m}.{c}" for b in BLOCKS for m in METHODS for c in CELLS)
           + tuple(f"{w}.solver.{k}" for w in WORKSPACES for k in SOLVE))
# Drawn in plots/ (summary.md has every column): pooled success of each method, proposed's cost.
PLOTS = tuple(f"pooled.{m}.success_rate" for m in METHODS) + (
    "pooled.proposed.mean_observations", "pooled.proposed.mean_travel")


class Prepared(NamedTuple):
    config: VPRConfig       # the group's config (its seed replaced by each run's)
    run_chunk: object       # (leaves {}, seeds [M], devices) -> {metric: [M]} float64


def workspace_name(workspace: int) -> str:
    """The runner's name of a config workspace (experiments.vpr: WS<k + 1>)."""
    return f"WS{workspace + 1}"


def table(cfg: VPRConfig) -> Dict[str, Dict[str, dict]]:
    """The runner's main table: {WSk or "pooled": {method: avr.vpr.evaluate.summarise(...)}},
    each WSk also with "solver": pipeline.solve_record of its training-0 solve; by the runner's
    stages and keys (experiments.vpr.main, up to the ablations)."""
    wss, trainings = list(cfg.workspaces), range(cfg.classifier.trainings)
    units = [(ws, t) for ws in wss for t in trainings]
    arrays = {(ws, t): P.prepare(cfg, P.perception(cfg, ws, training=t).pdv) for ws, t in units}
    k_solve = P.stage_keys(cfg, wss[0])[0]          # the batch's key: the first workspace's
    solved = dict(zip(units, P.plan(cfg, [arrays[u] for u in units], k_solve)))
    out, results = {}, {}
    for ws in wss:
        ev = P.join_trainings([P.evaluate(cfg, arrays[ws, t], solved[ws, t].planner,
                                          P.eval_key(cfg, ws, t)) for t in trainings])
        results[ws] = ev.results
        out[workspace_name(ws)] = dict({m: summarise(ev.results[m]) for m in METHODS},
                                       solver=P.solve_record(solved[ws, 0]))
    out["pooled"] = {m: summarise({k: np.concatenate([results[w][m][k] for w in wss])
                                   for k in ("correct", "n_obs", "travel")}) for m in METHODS}
    return out


def metrics_of(rows: Dict[str, Dict[str, dict]]) -> Dict[str, float]:
    """{metric: float} of a `table` (NaN for a block it does not hold)."""
    nan = float("nan")
    out = {f"{b}.{m}.{c}": float(rows[b][m][c]) if b in rows else nan
           for b in BLOCKS for m in METHODS for c in CELLS}
    out.update({f"{w}.solver.{k}": float(rows[w]["solver"][k]) if w in rows else nan
                for w in WORKSPACES for k in SOLVE})
    return out


def check(cfg: VPRConfig, source: str) -> None:
    """ConfigError naming the key unless the table's columns can hold this config's run."""
    extra = [w for w in cfg.workspaces if not 0 <= w < len(WORKSPACES)]
    if extra:
        raise ConfigError(f"{source}: 'workspaces' = {list(cfg.workspaces)}: vpr_table1 has "
                          f"columns for workspaces 0..{len(WORKSPACES) - 1} (WS1..WS3) only")
    if not cfg.workspaces:
        raise ConfigError(f"{source}: 'workspaces' is empty")
    if cfg.seed != 0:
        raise ConfigError(f"{source}: 'seed' = {cfg.seed}: a vpr_table1 run's seed is the "
                          f"sweep's (`seeds: [{cfg.seed}]` runs the runner's seed {cfg.seed}); "
                          f"leave the config's seed at 0")


def make(cfg: VPRConfig, source: str = "spec") -> Prepared:
    """Host side, once per group: the chunk function (one pipeline run per distinct seed)."""
    check(cfg, source)

    def run_chunk(leaves, seeds, devices):
        # Padding repeats the last seed (a multiple of the device count): computed once.
        done = {int(s): metrics_of(table(cfg.model_copy(update={"seed": int(s)})))
                for s in dict.fromkeys(int(s) for s in seeds)}
        return {k: np.array([done[int(s)][k] for s in seeds], np.float64) for k in METRICS}
    return Prepared(config=cfg, run_chunk=run_chunk)


DEF = register(ExperimentDef(
    name="vpr_table1", schema=VPRConfig, vmapped=(), metrics=METRICS, make=make, plots=PLOTS,
    doc="paper 1's Table I (experiments.vpr's main table) per config point and seed"))
