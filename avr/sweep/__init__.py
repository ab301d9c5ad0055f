"""Batched, sharded, checkpointed sweeps over an experiment (`avr sweep`; docs/sweeps.md).

    spec, source = load_spec("configs/sweeps/smoke.yaml", overrides=["chunk_size=4"])
    plan = make_plan(spec, source)
    run_sweep(plan, "out/smoke", resume=True)

Importing does no JAX work.
"""
from avr.sweep.core import (Batched, Chunk, ExperimentDef, Plan, Run, axis_values, experiment,
                            experiments, finished_chunks, load_results, load_spec, make_plan,
                            read_manifest, run_sweep)

__all__ = ["Batched", "Chunk", "ExperimentDef", "Plan", "Run", "axis_values", "experiment",
           "experiments", "finished_chunks", "load_results", "load_spec", "make_plan",
           "read_manifest", "run_sweep"]
