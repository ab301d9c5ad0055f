"""Configurations per second for the arm terms (g(q), camera Jacobian, man(q)) of the Panda.

    python -m experiments.bench_arm --out DIR [--payload hand+camera] [--mjx-batches 8,64]
        [--mjx-modes vmap,map] [--pk-batches 64,1024] [--c-configs 2000] [--min-time 1.0]

Methods, in one run on the same random configurations:
  mjx        jit(vmap(arm_terms_single)) over a batch, on JAX's default device (CPU or GPU; the
             device name is printed and recorded) -- all three terms per configuration;
  mjx-map    jit(lax.map(arm_terms_single)) over a batch (what avr.robot uses on CPU);
  mujoco-c   C MuJoCo in a Python loop: mj_kinematics, mj_comPos, mj_rne (g), mj_jacSite, det;
  pk         pytorch-kinematics batched on torch's CPU: Jacobian + man only (pk has no dynamics).
Compile time is reported apart from the steady-state rate (median over repeats of at least
--min-time seconds). Writes DIR/bench_arm.{csv,md,json}. Defaults depend on the device: map over
batches 8 and 64 on CPU (compiles are slow there), vmap over batches up to 65536 on a GPU.
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def log(msg: str) -> None:
    print(f"[bench_arm] {msg}", file=sys.stderr, flush=True)


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()] if text else []


def _repeat(fn, min_time: float, max_reps: int = 1000) -> tuple[float, int]:
    """Median seconds per call of fn() over repeats totalling >= min_time (at least 3)."""
    times = []
    total = 0.0
    while (total < min_time or len(times) < 3) and len(times) < max_reps:
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        times.append(dt)
        total += dt
    return float(np.median(times)), len(times)


def bench_mjx(arm, qs_all, batches, modes, min_time):
    import jax
    import jax.numpy as jnp
    from avr.robot.arm import arm_terms_single
    rows = []
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}".rstrip(":")
    single = lambda q: arm_terms_single(arm, q)  # noqa: E731
    for mode in modes:
        for b in batches:
            qs = jnp.asarray(np.resize(qs_all, (b, 7)), jnp.float32)
            fn = jax.jit(jax.vmap(single) if mode == "vmap" else (lambda x: jax.lax.map(single, x)))
            log(f"mjx {mode} batch {b}: compiling on {device} ...")
            t = time.perf_counter()
            jax.block_until_ready(fn(qs))
            compile_s = time.perf_counter() - t
            per, reps = _repeat(lambda: jax.block_until_ready(fn(qs)), min_time)
            rows.append(dict(method="mjx" if mode == "vmap" else "mjx-map", terms="g,J,man",
                             device=device, batch=b, configs_per_s=b / per, seconds_per_batch=per,
                             compile_s=compile_s, reps=reps))
            log(f"  {b / per:,.0f} configs/s (compile {compile_s:.1f} s)")
    return rows


def bench_c_mujoco(arm, qs_all, n, min_time):
    import mujoco
    m = arm.mj_model
    d = mujoco.MjData(m)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    res = np.zeros(m.nv)
    qs = np.resize(qs_all, (n, 7))

    def run():
        for q in qs:
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_rne(m, d, 0, res)          # qvel = 0: gravity only
            mujoco.mj_jacSite(m, d, jp, jr, arm.site_id)
            jac = np.vstack([jp, jr])
            np.sqrt(max(np.linalg.det(jac @ jac.T), 0.0))

    per, reps = _repeat(run, min_time)
    log(f"mujoco-c loop: {n / per:,.0f} configs/s")
    return [dict(method="mujoco-c", terms="g,J,man", device=f"cpu:{platform.processor() or 'cpu'}",
                 batch=n, configs_per_s=n / per, seconds_per_batch=per, compile_s=0.0, reps=reps)]


def bench_pk(qs_all, batches, min_time):
    import torch
    from avr.robot.ik import pk_chain
    chain = pk_chain(dtype=torch.float32)
    rows = []
    for b in batches:
        th = torch.tensor(np.resize(qs_all, (b, 7)), dtype=torch.float32)

        def run():
            with torch.no_grad():
                jac = chain.jacobian(th)                                  # [B, 6, 7]
                torch.sqrt(torch.clamp(torch.linalg.det(jac @ jac.transpose(1, 2)), min=0))

        t = time.perf_counter()
        run()
        first = time.perf_counter() - t
        per, reps = _repeat(run, min_time)
        rows.append(dict(method="pk", terms="J,man", device=f"torch-cpu:{torch.get_num_threads()}"
                         f" threads", batch=b, configs_per_s=b / per, seconds_per_batch=per,
                         compile_s=first, reps=reps))
        log(f"pk batch {b}: {b / per:,.0f} configs/s")
    return rows


def write(rows, meta, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    keys = ["method", "terms", "device", "batch", "configs_per_s", "seconds_per_batch",
            "compile_s", "reps"]
    with open(out / "bench_arm.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    lines = [f"# Arm terms: configurations per second ({meta['jax_device']})", "",
             f"payload {meta['payload']}; jax {meta['jax']}, mujoco {meta['mujoco']}, "
             f"torch {meta['torch']}; host {meta['host']}", "",
             "| method | terms | device | batch | configs/s | s/batch | compile s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['terms']} | {r['device']} | {r['batch']} | "
                     f"{r['configs_per_s']:,.0f} | {r['seconds_per_batch']:.3g} | "
                     f"{r['compile_s']:.1f} |")
    (out / "bench_arm.md").write_text("\n".join(lines) + "\n")
    (out / "bench_arm.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--payload", default="hand+camera")
    p.add_argument("--mjx-batches", default=None, help="comma list (default: CPU 8,64; GPU "
                   "64,1024,8192,65536)")
    p.add_argument("--mjx-modes", default=None, help="vmap,map (default: CPU map -- vmap of MJX "
                   "on XLA:CPU compiles for minutes and runs slower; GPU vmap)")
    p.add_argument("--pk-batches", default="64,1024")
    p.add_argument("--c-configs", type=int, default=2000)
    p.add_argument("--min-time", type=float, default=1.0, help="seconds of repeats per case")
    p.add_argument("--skip", default="", help="comma list of mjx,mujoco-c,pk to skip")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import jax
    jax.config.update("jax_compilation_cache_dir", str(REPO / ".cache" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    import mujoco
    from avr.robot import load_panda
    from avr.robot.mjcf import Q_MAX, Q_MIN

    dev = jax.devices()[0]
    on_cpu = dev.platform == "cpu"
    device_name = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    log(f"JAX device: {device_name} ({len(jax.devices())} visible)")
    batches = _ints(args.mjx_batches) if args.mjx_batches else ([8, 64] if on_cpu
                                                                 else [64, 1024, 8192, 65536])
    modes = (args.mjx_modes.split(",") if args.mjx_modes else (["map"] if on_cpu
                                                              else ["vmap"]))
    skip = set(filter(None, args.skip.split(",")))
    arm = load_panda(args.payload)
    qs = np.random.default_rng(args.seed).uniform(Q_MIN, Q_MAX, size=(max(batches + [1]), 7))

    rows = []
    if "mjx" not in skip:
        rows += bench_mjx(arm, qs, batches, modes, args.min_time)
    if "mujoco-c" not in skip:
        rows += bench_c_mujoco(arm, qs, args.c_configs, args.min_time)
    if "pk" not in skip:
        try:
            import torch
            torch_version = torch.__version__
            rows += bench_pk(qs, _ints(args.pk_batches), args.min_time)
        except ImportError as exc:                     # pk is optional on a bare device machine
            log(f"pk skipped: {exc}")
            torch_version = "absent"
    else:
        torch_version = "skipped"
    meta = dict(jax_device=device_name, jax=jax.__version__, mujoco=mujoco.__version__,
                torch=torch_version if "pk" not in skip else "skipped", payload=args.payload,
                host=platform.node(), python=platform.python_version(),
                time_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    write(rows, meta, args.out)
    print((args.out / "bench_arm.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
