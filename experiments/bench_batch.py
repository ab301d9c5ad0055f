"""solve_batch on many variants of one task against `solve` run on them one after another.

    python -m experiments.bench_batch --out DIR [--task vpr|rocksample|both] [--variants 256]
        [--grid-stride 1] [--steps 16] [--sequential 8] [--seq-timeout 30] [--cache-dir DIR]
        [--trials B] [--depth T] [--point-cap P] [--vector-cap V]

Tasks:
  vpr         paper 1's task (avr.vpr.task.build_momdp, refine 2: X = 18, Y = 4 route classes,
              A = 10), with a fixed synthetic image-observation model (12 PDV bins; the real one
              needs the CNN) and variants image cost C_b x move cost C_l x discount;
  rocksample  ../shared/benchmarks/RockSample_4_4.pomdp with variants reward scale x discount x
              sensor sharpness (observation probabilities raised to a power and renormalised).
For each task: one `solve_batch` call on all variants (setup and compilation included; both
reported apart), then `solve(variant, timeout=--seq-timeout)` with the same precision target on
`--sequential` variants evenly spaced over the list (all of them when it is >= --variants) one
after another in the same process. Reports, per task, the batch time, the measured sequential
time per variant and the sequential total for all variants (when fewer were measured: the
measured total plus, for each variant not measured, the mean of the measured solves that
compiled nothing, labelled "extrapolated"), the ratio, whether every variant met the precision
on each side (the ratio is like for like only then), and for the variants solved both ways the
relative lower-bound difference (batch - solve) / |solve| (worst shortfall, worst excess, count
within 1%). Writes DIR/bench_batch.{json,md}. --cache-dir: JAX's persistent compilation cache
(default .cache/jax; give a fresh directory for a cold run in which both sides compile).
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

REPO = Path(__file__).resolve().parents[1]
BENCHMARKS = REPO.parent / "shared" / "benchmarks"


def _log(msg: str) -> None:
    print(f"[bench_batch {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def vpr_variants(n: int, seed: int = 0, stride: int = 1):
    """The first n variants of the grid image cost C_b (8) x move cost C_l (8) x discount (4),
    with every `stride`-th C_b and C_l (stride 2: 4 x 4 x 4 = 64 variants spread over the
    whole grid, not the 64 with the two cheapest images)."""
    from avr.vpr.task import Costs, Grid, build_momdp
    grid = Grid(route_length=225, refine=2)
    rng = np.random.default_rng(seed)
    k, o_img = 4, 12
    # a classifier-like PDV model: the true class's bins are likelier, sharper at some viewpoints
    sharp = rng.uniform(0.5, 3.0, grid.num_points)
    obs = np.empty((grid.num_points, k, o_img))
    for g in range(grid.num_points):
        for c in range(k):
            w = rng.dirichlet(np.ones(o_img))
            w[3 * c:3 * c + 3] += sharp[g] * np.array([0.2, 0.5, 1.0])
            obs[g, c] = w / w.sum()
    grid_c = np.linspace(1.0, 10.0, 8)
    grid_l = np.linspace(5.0, 30.0, 8)
    grid_g = [0.9, 0.93, 0.95, 0.97]
    combos = list(itertools.product(grid_c[::stride], grid_l[::stride], grid_g))[:n]
    models = [build_momdp(grid, obs, Costs(image_cost=float(cb), move_cost=float(cl)), float(gm))
              for cb, cl, gm in combos]
    return models, [dict(image_cost=float(cb), move_cost=float(cl), discount=gm)
                    for cb, cl, gm in combos]


def rocksample_variants(n: int):
    from avr.pomdp.io import load_model
    from avr.pomdp.model import make_pomdp
    base = load_model(BENCHMARKS / "RockSample_4_4.pomdp")
    combos = list(itertools.product([0.5, 1.0, 1.5, 2.0], [0.9, 0.93, 0.95, 0.97],
                                    [0.5, 1.0, 1.5, 2.0]))[:n]
    models = []
    for scale, gamma, power in combos:
        z = np.asarray(base.observation, np.float64) ** power
        z = z / z.sum(-1, keepdims=True)
        models.append(make_pomdp(None, z, scale * np.asarray(base.reward, np.float64), gamma,
                                 np.asarray(base.initial_belief), next_state=base.next_state,
                                 next_prob=base.next_prob))
    return models, [dict(reward_scale=s, discount=g, sensor_power=p) for s, g, p in combos]


def run_task(name, models, params, args):
    from avr.pomdp import solve_batch
    from avr.pomdp.solver import SolverConfig, solve
    from avr.pomdp.solver.batch import BATCH_CONFIG
    from avr.pomdp.solver.config import trial_depth
    # --trials / --depth left out: solve_batch's own default config (config=None)
    given = {k: v for k, v in (("trials", args.trials), ("depth", args.depth)) if v is not None}
    cfg = dataclasses.replace(BATCH_CONFIG, **given) if given else None
    shown = cfg or BATCH_CONFIG
    cap = None if not args.vectors else (args.vectors, 2 * args.vectors)
    _log(f"{name}: solve_batch on {len(models)} variants, at most {args.steps} rounds of "
         f"{shown.trials} trials of depth {shown.depth or 'from the discount'}"
         f"{'' if given else ' (solve_batch defaults)'}, capacity {cap or 'default'}, precision "
         f"{args.precision}, point cap {args.point_cap}, vector cap {args.vector_cap} (None: "
         f"solve_batch's defaults)")
    t0 = time.perf_counter()
    res = solve_batch(models, cfg, jax.random.key(args.seed), steps=args.steps,
                      precision=args.precision, capacity=cap, point_cap=args.point_cap,
                      vector_cap=args.vector_cap)
    t_batch = time.perf_counter() - t0
    gap = res.upper - res.lower
    # f32 bounds: a gap within precision (1 + 1e-6) counts as met
    met = gap <= args.precision * (1 + 1e-6)
    _log(f"{name}: batch {t_batch:.1f} s (setup {res.setup_s:.1f}, compile {res.compile_s:.1f}, "
         f"{int(np.max(res.rounds))} rounds, median {int(np.median(res.rounds))}); gap mean "
         f"{np.mean(gap):.4g}, max {np.max(gap):.4g}; {int(met.sum())} of {len(met)} variants "
         f"at gap <= {args.precision}")
    n = len(models)
    k = min(args.sequential, n)
    order = sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist())) if k else []
    seq = []
    t_seq = 0.0
    compiled = set()     # solve compiles one round program per resolved trial depth
    for i in order:
        depth = trial_depth(SolverConfig(), float(np.asarray(models[i].discount)))
        r = solve(models[i], timeout=args.seq_timeout, precision=args.precision)
        t_seq += r.time_s
        # When solve's own lower bound first came within 1% of its final value, and when it
        # first reached the batch's lower bound (None: never): what a sequential driver that
        # knew when to stop would have spent (its compilation included).
        first = lambda ok: next((h["time_s"] for h in r.history if ok(h["lower"])), None)
        seq.append(dict(i=i, lower=r.lower, upper=r.upper, time_s=r.time_s,
                        rounds=len(r.history) - 1,
                        met=bool(r.upper - r.lower <= args.precision * (1 + 1e-6)),
                        compiled=depth not in compiled,
                        t_within_1pct_of_own=first(lambda v: v >= r.lower - 0.01 * abs(r.lower)),
                        t_to_batch_lower=first(lambda v: v >= res.lower[i] - 1e-6 * abs(res.lower[i]))))
        _log(f"{name}: solve #{i} {r.time_s:.1f} s, {len(r.history) - 1} rounds  "
             f"{r.lower:.4f} / {r.upper:.4f}   batch {res.lower[i]:.4f} / {res.upper[i]:.4f}, "
             f"{int(res.rounds[i])} rounds")
        compiled.add(depth)
    n_seq = len(seq)
    per = t_seq / max(n_seq, 1)
    # The variants not measured are extrapolated from the measured solves that compiled nothing
    # (the first solve at each trial depth compiles its round; one after another, all variants
    # would compile each program once, not once per variant).
    warm = [s["time_s"] for s in seq if not s["compiled"]] or [s["time_s"] for s in seq]
    total = t_seq + (float(np.mean(warm)) if warm else 0.0) * (n - n_seq)
    rel = [float((res.lower[s["i"]] - s["lower"]) / max(abs(s["lower"]), 1e-9)) for s in seq]
    own = [s["t_within_1pct_of_own"] for s in seq]
    own_mean = float(np.mean(own)) if own and None not in own else None
    seq_met = all(s["met"] for s in seq)
    return dict(task=name, variants=n, steps=args.steps, rounds=int(np.max(res.rounds)),
                rounds_per_variant=res.rounds.tolist(),
                trials=shown.trials, depth=shown.depth, batch_defaults=not given,
                precision=args.precision,
                batch_met=int(met.sum()), batch_all_met=bool(met.all()),
                sequential_all_met=seq_met,
                # like for like: both sides stopped at the precision (none at its budget)
                like_for_like=bool(met.all()) and seq_met,
                point_cap=args.point_cap, vector_cap=args.vector_cap,
                batch_s=round(t_batch, 2), batch_setup_s=round(res.setup_s, 2),
                batch_compile_s=round(res.compile_s, 2), batch_export_s=round(res.export_s, 2),
                sequential_measured=n_seq, sequential_indices=order,
                sequential_s_measured=round(t_seq, 2), sequential_s_per_variant=round(per, 2),
                sequential_s_all=round(total, 1), extrapolated=n_seq < n,
                ratio=round(total / t_batch, 2),
                sequential_s_per_variant_to_1pct_of_own=(round(own_mean, 2) if own_mean is not None
                                                         else None),
                ratio_at_1pct_of_own=(round(own_mean * n / t_batch, 2) if own_mean is not None
                                      else None),
                worst_rel_lower_shortfall=round(max(0.0, -min(rel)), 6) if rel else None,
                worst_rel_lower_excess=round(max(max(rel), 0.0), 6) if rel else None,
                within_1pct_or_above=int(sum(r >= -0.01 for r in rel)),
                within_1pct=int(sum(abs(r) <= 0.01 for r in rel)),
                rel_lower_diff=[round(r, 6) for r in rel],
                upper_ge_lower=bool(np.all(res.upper >= res.lower - 1e-4)),
                gap_mean=float(np.mean(res.upper - res.lower)),
                gap_max=float(np.max(res.upper - res.lower)),
                lower=res.lower.tolist(), upper=res.upper.tolist(), params=params, sequential=seq,
                num_vectors=[a.num_vectors for a in res.alphas])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--task", choices=["vpr", "rocksample", "both"], default="both")
    ap.add_argument("--variants", type=int, default=0, help="0: 256 for vpr, 64 for rocksample")
    ap.add_argument("--grid-stride", type=int, default=1,
                    help="vpr: every k-th image and move cost of the 8 x 8 grid (2: 64 variants)")
    ap.add_argument("--steps", type=int, default=16, help="most rounds of the batch")
    ap.add_argument("--sequential", type=int, default=8)
    ap.add_argument("--trials", type=int, default=None,
                    help="trials per round and variant (default: solve_batch's)")
    ap.add_argument("--depth", type=int, default=None,
                    help="trial depth (default: solve_batch's, from the discount)")
    ap.add_argument("--vectors", type=int, default=0,
                    help="vector capacity (points: 2x); 0: solve_batch's default")
    ap.add_argument("--point-cap", type=int, default=None,
                    help="upper-bound points kept per owner in-graph (0: none; default: "
                         "solve_batch's)")
    ap.add_argument("--vector-cap", type=int, default=None,
                    help="vectors a backup scans per owner before narrowing (0: none; default: "
                         "solve_batch's)")
    ap.add_argument("--seq-timeout", type=float, default=30.0)
    ap.add_argument("--precision", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir", type=Path, default=None,
                    help="persistent compilation cache (default .cache/jax)")
    args = ap.parse_args(argv)
    if args.cache_dir is not None or not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(args.cache_dir or REPO / ".cache" / "jax"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    args.out.mkdir(parents=True, exist_ok=True)
    device = f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind} x{len(jax.devices())}"
    import os
    rows = []
    tasks = ["vpr", "rocksample"] if args.task == "both" else [args.task]
    for t in tasks:
        n = args.variants or (256 if t == "vpr" else 64)
        models, params = (vpr_variants(n, stride=args.grid_stride) if t == "vpr"
                          else rocksample_variants(n))
        rows.append(run_task(t, models, params, args))
    meta = dict(device=device, load=os.getloadavg(), cpus=sorted(os.sched_getaffinity(0)),
                date=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                cache_dir=str(jax.config.jax_compilation_cache_dir),
                command="python -m experiments.bench_batch " +
                " ".join(argv if argv is not None else sys.argv[1:]))
    (args.out / "bench_batch.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1, default=float))
    md = [f"device: {device}; cpus {meta['cpus']}; load average at the end {meta['load'][0]:.1f}; "
          f"{meta['date']}", "",
          "| task | variants | trials x depth | rounds (max, median) | solve_batch s (setup, "
          "compile) | batch variants at the precision | solve() measured (n, s; all at the "
          "precision) | solve() s per variant | one after another, all variants s | ratio | "
          "like for like | lower within 1% (or above) | worst rel. shortfall / excess | upper >= "
          "lower | gap mean / max | solve() s to 1% of its final lower (mean) | ratio at that "
          "point |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ext = " (extrapolated)" if r["extrapolated"] else ""
        depth = r["depth"] or "discount"
        md.append(f"| {r['task']} | {r['variants']} | {r['trials']} x {depth}"
                  f"{' (defaults)' if r['batch_defaults'] else ''} | {r['rounds']}, "
                  f"{int(np.median(r['rounds_per_variant']))} | {r['batch_s']} "
                  f"({r['batch_setup_s']}, {r['batch_compile_s']}) | "
                  f"{r['batch_met']} of {r['variants']} | "
                  f"{r['sequential_measured']}, {r['sequential_s_measured']}; "
                  f"{r['sequential_all_met']} | "
                  f"{r['sequential_s_per_variant']} | {r['sequential_s_all']}{ext} | "
                  f"{r['ratio']}x | {r['like_for_like']} | "
                  f"{r['within_1pct_or_above']} of {r['sequential_measured']} | "
                  f"{r['worst_rel_lower_shortfall']} / {r['worst_rel_lower_excess']} | "
                  f"{r['upper_ge_lower']} | {r['gap_mean']:.3g} / {r['gap_max']:.3g} | "
                  f"{r['sequential_s_per_variant_to_1pct_of_own']} | {r['ratio_at_1pct_of_own']}x |")
    (args.out / "bench_batch.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
