"""Usage: taskset -c 1 python experiments/bench_batch_seq_check.py (from the repository root).

solve(variant, timeout=30) at HEAD on VPR variants that the session-8 batch run measured
(docs/bench/solver_batch_vpr_2026-12-18s8.json; its sequential side ran at 11f6835's solver):
time per variant and the batch lower bound's shortfall against HEAD's solve."""
import json, sys, time, subprocess
import numpy as np, jax
sys.path.insert(0, ".")
from experiments.bench_batch import vpr_variants
from avr.pomdp.solver import solve
ref = json.load(open("docs/bench/solver_batch_vpr_2026-12-18s8.json"))
task = ref["rows"][0]
models, _ = vpr_variants(256)
idx = task["sequential_indices"][::3]
old = {s["i"]: s for s in task["sequential"]}
print("commit", subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(), flush=True)
tot = 0.0
for i in idx:
    r = solve(models[i], timeout=30, precision=1e-3)
    tot += r.time_s
    bl = task["lower"][i]
    print(f"#{i}: HEAD solve {r.time_s:.1f} s {r.lower:.4f} / {r.upper:.4f} ({len(r.history)-1} rounds); "
          f"11f6835 solve {old[i]['time_s']:.1f} s {old[i]['lower']:.4f} / {old[i]['upper']:.4f}; "
          f"batch lower {bl:.4f} ({(bl - r.lower) / abs(r.lower) * 100:+.2f}% vs HEAD)", flush=True)
per = tot / len(idx)
print(f"mean {per:.2f} s per variant -> {per * 256:.0f} s for 256; batch {task['batch_s']} s -> ratio {per * 256 / task['batch_s']:.1f}x")
