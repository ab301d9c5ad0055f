"""Many problem variants in one vmapped call vs one after another (avr.pomdp.batch PBVI).

    python -m experiments.bench_batch --out DIR [--variants 64] [--beliefs 64] [--iters 200]

V Tiger variants (sensor accuracy 0.55..0.95, listening cost 0.5..2) are solved by the same
jitted PBVI, (a) as one `solve_batch` call vmapped over the variants, (b) by `solve_one` called
V times (compiled once). Compile time is measured separately; times are the best of --repeats.
Writes bench_batch.{csv,md,json} and value_vs_accuracy.png to DIR; prints jax.devices().
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from avr.pomdp import batch


def _log(msg: str) -> None:
    print(f"[bench_batch {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def variants(n: int):
    acc = np.linspace(0.55, 0.95, n)
    cost = np.tile([0.5, 1.0, 2.0, 1.5], (n + 3) // 4)[:n]
    return acc, cost, [batch.tiger_variant(accuracy=float(a), listen_cost=float(c))
                       for a, c in zip(acc, cost)]


def _best_time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--variants", type=int, default=64)
    ap.add_argument("--beliefs", type=int, default=64)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.variants < 1 or args.beliefs < 2 or args.iters < 1:
        ap.error("--variants >= 1, --beliefs >= 2 and --iters >= 1 are required")
    args.out.mkdir(parents=True, exist_ok=True)
    device = str(jax.devices()[0].device_kind) if jax.devices() else "unknown"
    _log(f"jax {jax.__version__} devices: {jax.devices()}")
    acc, cost, models = variants(args.variants)
    stacked = batch.stack_models(models)
    key = jax.random.key(0)
    keys = jax.random.split(key, args.variants)
    kw = dict(num_beliefs=args.beliefs, iters=args.iters)

    t0 = time.perf_counter()
    values, _ = jax.block_until_ready(batch.solve_batch(stacked, key, **kw))
    compile_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(batch.solve_one(models[0], keys[0], **kw))
    compile_one = time.perf_counter() - t0
    _log(f"compiled: batch {compile_batch:.1f} s, one {compile_one:.1f} s")

    t_batch = _best_time(lambda: batch.solve_batch(stacked, key, **kw), args.repeats)
    _log(f"vmapped: {t_batch:.3f} s for {args.variants} variants")
    seq_vals = []

    def sequential():
        seq_vals.clear()
        for m, k in zip(models, keys):
            seq_vals.append(batch.solve_one(m, k, **kw)[0])
        return seq_vals
    t_seq = _best_time(sequential, args.repeats)
    _log(f"one after another: {t_seq:.3f} s")
    agree = float(np.max(np.abs(np.asarray(values) - np.asarray(seq_vals))))

    row = dict(device=device, variants=args.variants, beliefs=args.beliefs, iters=args.iters,
               vmapped_s=round(t_batch, 4), sequential_s=round(t_seq, 4),
               speedup=round(t_seq / t_batch, 2), compile_vmapped_s=round(compile_batch, 2),
               compile_one_s=round(compile_one, 2), max_value_difference=agree)
    with open(args.out / "bench_batch.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        w.writeheader(); w.writerow(row)
    (args.out / "bench_batch.json").write_text(json.dumps(
        dict(row, accuracy=acc.tolist(), listen_cost=cost.tolist(),
             values=np.asarray(values).tolist()), indent=2))
    md = ["| device | variants | beliefs x iters | vmapped s | one after another s | speed-up | "
          "compile (vmapped / one) s | max value difference |", "|---|---|---|---|---|---|---|---|",
          f"| {device} | {args.variants} | {args.beliefs} x {args.iters} | {t_batch:.3f} | "
          f"{t_seq:.3f} | {t_seq / t_batch:.1f}x | {compile_batch:.1f} / {compile_one:.1f} | "
          f"{agree:.2e} |"]
    (args.out / "bench_batch.md").write_text("\n".join(md) + "\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for c in np.unique(cost):
            sel = cost == c
            ax.plot(acc[sel], np.asarray(values)[sel], "o-", ms=3, label=f"listen cost {c:g}")
        ax.set_xlabel("sensor accuracy"); ax.set_ylabel("value at b0 (PBVI lower bound)")
        ax.set_title(f"{args.variants} Tiger variants, one vmapped call"); ax.legend(fontsize=8)
        fig.tight_layout(); fig.savefig(args.out / "value_vs_accuracy.png", dpi=120)
    except ImportError:
        _log("matplotlib missing: no plot")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
