"""`avr solve FILE --precision P` in fresh processes against SARSOP's `pomdpsol` on the same files.

    python -m experiments.bench_cli_gap --out DIR [--files F ...] [--precision 0.5] [--repeats 3]
        [--sarsop PATH/TO/pomdpsol] [--jax-cache DIR]

Default files: paper 1's three workspace MOMDPs as `experiments.vpr` exported them
(docs/bench/vpr_pomdpx_s7/). Each avr run is a new `python -m avr.cli solve FILE --precision P
--json` process sharing one JAX cache folder (AVR_JAX_CACHE, default a fresh folder under DIR's
parent /tmp): the first run of a file is cold (it compiles and exports the round), the later ones
warm. Reported per run: `time_s` of avr's JSON (what the solve itself took, setup and loading
of the compiled programs included, Python start-up and imports not), the process wall time,
and the bounds. SARSOP (built outside this repository; not shipped) is run with `--precision P`
and its own reported time (the last row of its table) and the process wall time are parsed.
Writes DIR/bench_cli_gap.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_FILES = sorted((REPO / "docs" / "bench" / "vpr_pomdpx_s7").glob("vpr_ws*.pomdpx"))


def run_avr(path: Path, precision: float, env: dict) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "avr.cli", "solve", str(path), "--precision",
                          str(precision), "--json"], capture_output=True, text=True, env=env,
                         cwd=REPO)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"avr solve {path}: exit {out.returncode}: {out.stderr[-2000:]}")
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    return dict(time_s=rec["time_s"], wall_s=wall, lower=rec["lower"], upper=rec["upper"])


def run_sarsop(binary: Path, path: Path, precision: float, policy: Path) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([str(binary), str(path), "--precision", str(precision), "-o",
                          str(policy)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    rows = [l.split() for l in out.stdout.splitlines()
            if re.match(r"^\s*[0-9.]+\s+\d+\s+\d+\s+-?[0-9.]", l)]
    if out.returncode != 0 or not rows:
        raise RuntimeError(f"pomdpsol {path}: exit {out.returncode}: {out.stdout[-2000:]}")
    last = rows[-1]
    return dict(time_s=float(last[0]), wall_s=wall, lower=float(last[3]), upper=float(last[4]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_cli_gap", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--files", type=Path, nargs="*", default=DEFAULT_FILES)
    ap.add_argument("--precision", type=float, default=0.5)
    ap.add_argument("--repeats", type=int, default=3, help="avr runs per file (the first cold)")
    ap.add_argument("--sarsop", type=Path, default=None, help="path to SARSOP's pomdpsol")
    ap.add_argument("--jax-cache", type=Path, default=None,
                    help="AVR_JAX_CACHE for the avr runs (default: a fresh folder)")
    args = ap.parse_args(argv)
    from avr.provenance import provenance
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.jax_cache or Path(tempfile.mkdtemp(prefix="avr-jax-"))
    env = dict(os.environ, AVR_JAX_CACHE=str(cache), JAX_PLATFORMS=os.environ.get(
        "JAX_PLATFORMS", "cpu"))
    rows = []
    for path in args.files:
        for rep in range(args.repeats):
            r = run_avr(path, args.precision, env)
            rows.append(dict(file=path.name, solver="avr", run=rep, warm=rep > 0, **r))
            print(f"[bench_cli_gap] avr {path.name} run {rep}: time_s {r['time_s']:.2f} "
                  f"wall {r['wall_s']:.2f} bounds {r['lower']:.4f} / {r['upper']:.4f}",
                  file=sys.stderr, flush=True)
        if args.sarsop:
            for rep in range(args.repeats):
                r = run_sarsop(args.sarsop, path, args.precision,
                               args.out / f"sarsop_{path.stem}.policy")
                rows.append(dict(file=path.name, solver="sarsop", run=rep, warm=True, **r))
            (args.out / f"sarsop_{path.stem}.policy").unlink(missing_ok=True)
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    meta = provenance(command=" ".join(["python -m experiments.bench_cli_gap"] +
                                       (argv if argv is not None else sys.argv[1:])))
    (args.out / "bench_cli_gap.json").write_text(json.dumps(
        dict(meta=meta, precision=args.precision, load_after=load, rows=rows), indent=1))
    lines = [f"# `avr solve --precision {args.precision}` vs SARSOP, fresh processes",
             "", f"commit {meta.get('commit')} (dirty {meta.get('dirty')}), {meta.get('device')}; "
             f"load average after {load}", "",
             "| file | solver | run | warm | time_s | process wall s | lower | upper | gap |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['file']} | {r['solver']} | {r['run']} | {r['warm']} | "
                     f"{r['time_s']:.2f} | {r['wall_s']:.2f} | {r['lower']:.4f} | "
                     f"{r['upper']:.4f} | {r['upper'] - r['lower']:.3f} |")
    (args.out / "bench_cli_gap.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
