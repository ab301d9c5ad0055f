# Measurement script of docs/bench/solver_upper_rows_2026-12-18.txt (run from the repo root; paths as used)
import sys, pickle, numpy as np; sys.path.insert(0, "/work/aorrun")
sys_path_fix = None
sys.argv = ["experiments.aor", "--config", "configs/aor.yaml", "--out", "/tmp/ub/aor_dump_out", "--no-progress", "--set", "solver.timeout=61"]
import avr.aor.planner as P
def dump(model, **kw):
    import jax
    m = jax.tree.map(np.asarray, model)
    pickle.dump(m, open("/tmp/ub/aor_model.pkl", "wb"))
    print("dumped", kw, flush=True)
    raise SystemExit(0)
P.solve_policy = dump
import runpy
runpy.run_module("experiments.aor", run_name="__main__")
