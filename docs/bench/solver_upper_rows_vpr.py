# Measurement script of docs/bench/solver_upper_rows_2026-12-18.txt (run from the repo root; paths as used)
import sys, time, jax
sys.path.insert(0, '/work/main')
jax.config.update("jax_compilation_cache_dir", "/work/main/.cache/jax")
from experiments.bench_batch import vpr_variants
from avr.pomdp.solver import solve, SolverConfig
models, params = vpr_variants(256)
i = int(sys.argv[1]); T = float(sys.argv[2]); sr = int(sys.argv[3])
print(params[i], "saw_rows", sr)
cfg = SolverConfig(saw_rows=sr, tier_saw_rows=sr)
last=[0]
def prog(h):
    if time.time()-last[0] > 10:
        last[0]=time.time(); print(f"{h}", flush=True)
r = solve(models[i], cfg, timeout=T, compile_grace=600, precision=0.5, progress=prog, key=jax.random.key(0))
print("final", r.lower, r.upper, r.time_s, r.num_alpha, len(r.history))
