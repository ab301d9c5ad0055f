# Measurement script of docs/bench/solver_upper_rows_2026-12-18.txt (run from the repo root; paths as used)
import sys, time, pickle, jax, numpy as np
sys.path.insert(0, '/work/main')
jax.config.update("jax_compilation_cache_dir", "/work/main/.cache/jax")
from avr.pomdp.solver import solve, SolverConfig, trial_depth
m = pickle.load(open('/tmp/ub/aor_model.pkl', 'rb'))
kw = dict(a.split('=') for a in sys.argv[2:])
kw = {k: int(v) for k, v in kw.items()}
cfg = SolverConfig(**kw)
print(cfg, trial_depth(cfg, float(m.discount), m.num_y), flush=True)
t0 = time.time()
def prog(h): print({k: h[k] for k in ('time_s','lower','upper','num_alpha','num_points')}, flush=True)
r = solve(m, cfg, timeout=float(sys.argv[1]), precision=1e-3, progress=prog, key=jax.random.key(0), compile_grace=600)
print("final", r.lower, r.upper, r.time_s, r.num_alpha)
