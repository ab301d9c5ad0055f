"""`experiment: aor_table1`: paper 2's whole evaluation (Tables I and II of `python -m
experiments.aor`) as ONE sweep run, computed by the runner's own protocol (avr.aor.pipeline).

The experiment config is the runner's config itself (avr.config.AORConfig, checked by
avr.aor.pipeline.check_config: a spec names `base_file: configs/aor_small.yaml`, and any of its
keys is an axis, e.g. `proposed.lambda_e`, `cost.move_per_m`, `eval.runs`). The sweep's seed
is the config's `seed` (the recogniser's and the observation model's seed, and the solves' key
`jax.random.key(seed)`, as in the runner; the scenes and episodes follow eval.seeds / tune.seeds,
config keys); a config whose own `seed` is not 0 is refused, so that no seed is silently
replaced. One run is the runner's

    pipeline.evaluate(cfg, jax.random.key(seed))   # lambda and NVP's cost tuned, every method

and its tables' rows: per target class (the entries whose object is the target, object 0),
pipeline.method_row(pipeline.pool(runs of the method)), and the same pooled over the targets
(summary.json's `objects` and `all_targets`).

Metrics (one column each): `<block>.<method>.<cell>` with block one of the paper's targets
(mug, bottle, handlebottle, glasses; NaN where eval.targets leaves it out) or `all` (pooled over
the targets), method one of avr.aor.pipeline.METHODS and cell belief (final belief of the true
class), steps (scans), torque (energy per run, N^2 m^2), accuracy, e_loc_cm, e_ori_deg (Tables
I and II) and torque_per_scan; and the protocol's choices `lambda_scale`, `nvp_wrong_cost`,
`matched_scan_cost` (summary.json's lambda_selection). NaN where the runner writes null.

No vmapped leaves: every config of a sweep is its own group, each run a whole host-side
pipeline (`run_chunk`); a chunk's runs are its group's seeds.
"""
from __future__ import annotations

from typing import Dict, NamedTuple

import numpy as np

from avr.aor import pipeline
from avr.aor.pipeline import METHODS, method_row, pool
from avr.config import AORConfig, ConfigError
from avr.sweep.registry import ExperimentDef, register

TARGETS = ("mug", "bottle", "handlebottle", "glasses")    # the paper's four target objects
BLOCKS = TARGETS + ("all",)
CELLS = ("belief", "steps", "torque", "accuracy", "e_loc_cm", "e_ori_deg", "torque_per_scan")
PROTOCOL = ("lambda_scale", "nvp_wrong_cost", "matched_scan_cost")
METRICS = tuple(f"{b}.{m}.{c}" for b in BLOCKS for m in METHODS for c in CELLS) + PROTOCOL
# Drawn in plots/ (summary.md has every column): the headline comparisons over all targets.
PLOTS = tuple(f"all.{m}.{c}" for m in ("proposed", "nvp", "nvp_matched", "scan_matched")
              for c in ("torque", "accuracy")) + ("lambda_scale",)


class Prepared(NamedTuple):
    config: AORConfig       # the group's config (its seed replaced by each run's)
    run_chunk: object       # (leaves {}, seeds [M], devices) -> {metric: [M]} float64


def rows_of(result) -> Dict[str, Dict[str, dict]]:
    """The runner's table rows of a pipeline.Evaluation: {target class: {method: method_row}}
    and "all": {method: method_row pooled over the targets} (experiments.aor.write_outputs'
    `objects` and `all_targets`)."""
    targets = [res for k, res in result.runs.items() if k[2] == 0]
    methods = list(result.main)
    per_object: Dict[str, Dict[str, list]] = {}
    for name in methods:
        for res in targets:
            per_object.setdefault(res["_truth"]["cls"], {}).setdefault(name, []).append(res[name])
    rows = {c: {m: method_row(pool(v)) for m, v in per.items()} for c, per in per_object.items()}
    rows["all"] = {m: method_row(pool([res[m] for res in targets])) for m in methods}
    return rows


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def metrics_of(rows: Dict[str, Dict[str, dict]], lam: dict) -> Dict[str, float]:
    """{metric: float} of `rows_of` and the lambda selection (NaN for what they do not hold)."""
    out = {f"{b}.{m}.{c}": _num(rows[b][m][c]) if b in rows and m in rows[b] else float("nan")
           for b in BLOCKS for m in METHODS for c in CELLS}
    out.update(lambda_scale=_num(lam["scale"]), nvp_wrong_cost=_num(lam["nvp"]["wrong_cost"]),
               matched_scan_cost=_num(lam["matched_scan_cost"]))
    return out


def table(cfg: AORConfig) -> Dict[str, float]:
    """One whole evaluation of `cfg` (the runner's key) -> its metrics."""
    import jax
    result = pipeline.evaluate(cfg, jax.random.key(cfg.seed))
    return metrics_of(rows_of(result), result.lam)


def check(cfg: AORConfig, source: str) -> AORConfig:
    """pipeline.check_config (class names) and the table's own limits; ConfigError naming the
    key otherwise."""
    try:
        cfg = pipeline.check_config(cfg)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None
    extra = [t for t in cfg.eval.targets if t not in TARGETS]
    if extra:
        raise ConfigError(f"{source}: 'eval.targets' = {list(cfg.eval.targets)}: aor_table1 has "
                          f"columns for the paper's targets {list(TARGETS)} only, not {extra}")
    if cfg.seed != 0:
        raise ConfigError(f"{source}: 'seed' = {cfg.seed}: an aor_table1 run's seed is the "
                          f"sweep's (`seeds: [{cfg.seed}]` runs the runner's seed {cfg.seed}); "
                          f"leave the config's seed at 0")
    return cfg


def make(cfg: AORConfig, source: str = "spec") -> Prepared:
    """Host side, once per group: the chunk function (one pipeline run per distinct seed)."""
    cfg = check(cfg, source)

    def run_chunk(leaves, seeds, devices):
        # Padding repeats the last seed (a multiple of the device count): computed once.
        done = {s: table(cfg.model_copy(update={"seed": s}))
                for s in dict.fromkeys(int(s) for s in seeds)}
        return {k: np.array([done[int(s)][k] for s in seeds], np.float64) for k in METRICS}
    return Prepared(config=cfg, run_chunk=run_chunk)


DEF = register(ExperimentDef(
    name="aor_table1", schema=AORConfig, vmapped=(), metrics=METRICS, make=make, plots=PLOTS,
    doc="paper 2's Tables I and II (experiments.aor's rows) per config point and seed"))
