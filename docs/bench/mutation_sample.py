"""Sampled mutation testing with mutmut's mutation operators (mutmut 2.5), run in a copy.

    python docs/bench/mutation_sample.py --tree /tmp/mut --module avr/vpr/mht.py --sample 12 \
        --seed 0 --out docs/bench/mutation_mht.txt -- tests/test_vpr_mht.py

Lists every mutant mutmut generates for --module, draws --sample of them with --seed, and for
each writes the mutant into --tree (a copy of avr/, tests/ and pyproject.toml, made if absent:
the shared checkout is never touched), runs `pytest -x -q` on the given tests there (PYTHONPATH
= tree), and restores the file. rc 0 = survived, any failure or the timeout = killed. A baseline
run of the unmutated tree must pass first. One line per mutant (line, before -> after, outcome)
and a summary go to --out.
"""
from __future__ import annotations

import argparse
import difflib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mutmut import ALL, Context, list_mutations, mutate

REPO = Path(__file__).resolve().parents[2]


def _copy_tree(tree: Path) -> None:
    if (tree / "avr").is_dir():
        return
    tree.mkdir(parents=True, exist_ok=True)
    for part in ("avr", "tests"):
        shutil.copytree(REPO / part, tree / part, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tree / "pyproject.toml")
    (tree / ".cache").mkdir(exist_ok=True)
    if not (tree / ".cache" / "jax").exists():
        os.symlink(REPO / ".cache" / "jax", tree / ".cache" / "jax")


def _run(tree: Path, tests, timeout: float) -> tuple[int, float]:
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_PLATFORMS="cpu")
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                            *tests], cwd=tree, env=env, capture_output=True, timeout=timeout)
        rc = r.returncode
    except subprocess.TimeoutExpired:
        rc = 124
    return rc, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tree", required=True, type=Path)
    ap.add_argument("--module", required=True)
    ap.add_argument("--sample", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("tests", nargs="+")
    args = ap.parse_args(argv)
    _copy_tree(args.tree)
    path = args.tree / args.module
    original = path.read_text()
    ids = list_mutations(Context(source=original, filename=str(path), mutation_id=ALL))
    rng = np.random.default_rng(args.seed)
    pick = sorted(rng.choice(len(ids), size=min(args.sample, len(ids)), replace=False))
    lines = [f"# {args.module}: {len(ids)} mutants, {len(pick)} sampled (seed {args.seed}); "
             f"tests: {' '.join(args.tests)}"]
    rc, secs = _run(args.tree, args.tests, args.timeout)
    lines.append(f"baseline: rc {rc} in {secs:.1f} s")
    print(lines[-1], flush=True)
    if rc != 0:
        args.out.write_text("\n".join(lines) + "\nbaseline fails: no mutants run\n")
        return 1
    killed = survived = 0
    try:
        for i in pick:
            mid = ids[i]
            ctx = Context(source=original, filename=str(path), mutation_id=mid)
            mutated, n = mutate(ctx)
            if n == 0:
                continue
            path.write_text(mutated)
            rc, secs = _run(args.tree, args.tests, args.timeout)
            path.write_text(original)
            diff = [d for d in difflib.unified_diff(original.splitlines(), mutated.splitlines(),
                                                    lineterm="", n=0) if d[:1] in "+-"
                    and not d.startswith(("+++", "---"))]
            outcome = "survived" if rc == 0 else ("killed (timeout)" if rc == 124 else "killed")
            killed += outcome != "survived"
            survived += outcome == "survived"
            lines.append(f"line {mid.line_number + 1}: {outcome} ({secs:.0f} s)")
            lines.extend("    " + d.strip()[:150] for d in diff)
            print(lines[-1 - len(diff)], flush=True)
            args.out.write_text("\n".join(lines) + "\n")
    finally:
        path.write_text(original)
    total = killed + survived
    lines.append(f"summary: {total} tried, {killed} killed, {survived} survived, "
                 f"survival rate {survived / max(total, 1):.1%}")
    args.out.write_text("\n".join(lines) + "\n")
    print(lines[-1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
