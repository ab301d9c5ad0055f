"""Seeded fuzzer of the file readers through the `avr` command (docs/formats.md, "Fuzzing").

Starts from valid files (the shipped Tiger.pomdp, small generated .pomdp / .pomdpx / .policy
files, and the small files of ../shared/benchmarks when present), applies 1 to 3 mutations drawn
by hypothesis (byte flips, truncations, dropped / repeated / swapped lines, perturbed numbers and
names, broken XML), and runs the command in-process:

    model file:   `avr convert CASE OUT` (load + validate + write), then OUT must load again
    policy file:  load the model, read the policy and check it against the model (what
                  `avr simulate` does before it compiles anything)
    a few models: `avr solve CASE --timeout 2 --json`

Every case must end with exit 0, or exit 2 and exactly one stderr line
`avr: error: FILE:LINE: message` naming the case's file and a line of it; never `internal error`,
never a traceback, never a second line (a NumPy warning counts as one), never a NumPy repr.

    python -m experiments.fuzz_io --cases 3000 --seed 0 --solves 6 --out docs/bench/fuzz_io.json

tests/test_fuzz.py runs the same cases, a few hundred of them.
"""
from __future__ import annotations

import argparse
import contextlib
import io as _io
import json
import os
import random
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVR_BENCHMARKS") or REPO.parent / "shared" / "benchmarks")
# Benchmark files small enough for thousands of cases (bytes).
MAX_SEED_BYTES = 200_000

MUTATIONS = ("byte_flip", "truncate", "drop_line", "repeat_line", "swap_lines", "number",
             "name", "xml", "insert_junk")

# Replacement numbers: edge values of every kind the readers must refuse or accept cleanly.
NUMBERS = ("0", "1", "2", "-1", "0.5", "1.5", "-0", "1e39", "-1e39", "1e-320", "nan", "inf",
           "-inf", "1e", ".", "0x10", "3", "100000", "7.25", "1.0001", "0.9999", "",
           "100000000", "99999999999999999999", "\u00b2", "\u0663", "1_0", "+1", "1e-5")
# A case slower than this is a failure too (a reader that allocates by a count it was given).
SLOW_CASE_S = 20.0
NAMES = ("*", "-", ":", "tiger-middle", "s0", "99", "", "a b", "<", "&amp;", "null", "action",
         "reward", "x_0", "y_1", "obs", "uniform", "identity", "\u00e9")


# ---------------------------------------------------------------------------------------------
# Seed files

TINY_REWARDS = """\
discount: 0.9
values: cost
states: a b c
actions: go stay
observations: lo hi
start include: a c

T: * : * : * 0.0
T: go
0.5 0.5 0.0
0.0 0.2 0.8
0.3 0.3 0.4
T: stay identity
O: *
0.9 0.1
0.25 0.75
0.0 1.0
O: stay : b : lo 0.4
O: stay : b : hi 0.6
R: * : * : * : hi 10
R: go : a : b
1.0 -2.0
R: stay : c
1 2
3 4
5 6
R: go : * : * : * -1
"""


@dataclass(frozen=True)
class Seed:
    name: str        # file name (extension as a file in the wild would have it)
    data: bytes
    kind: str        # "model" or "policy"
    model: str = ""  # for a policy: the name of the seed model it belongs to


def _generated_seeds(workdir: Path):
    """Tiger, a file with every R form, their POMDPX versions, a MOMDP POMDPX and policies."""
    from avr.pomdp.io import read_pomdp, save_model, write_policy
    from avr.pomdp.model import AlphaVectors, make_momdp
    out = []
    tiger = (REPO / "avr" / "data" / "Tiger.pomdp").read_bytes()
    out.append(Seed("Tiger.pomdp", tiger, "model"))
    out.append(Seed("rewards.pomdp", TINY_REWARDS.encode(), "model"))
    for name, text in (("Tiger", tiger), ("rewards", TINY_REWARDS.encode())):
        src = workdir / f"{name}.src.pomdp"
        src.write_bytes(text)
        dst = workdir / f"{name}.pomdpx"
        save_model(read_pomdp(src), str(dst))
        out.append(Seed(f"{name}.pomdpx", dst.read_bytes(), "model"))
    rng = np.random.default_rng(0)
    a, x, y, o, k = 2, 3, 2, 2, 2
    prob = rng.random((a, x, y, k)) + 0.2
    obs = rng.random((a, x, y, o)) + 0.1
    momdp = make_momdp(rng.integers(0, x, (a, x, y, k)), rng.integers(0, y, (a, x, y, k)),
                       prob / prob.sum(-1, keepdims=True), obs / obs.sum(-1, keepdims=True),
                       np.round(rng.normal(size=(a, x, y)) * 3, 3), np.array([0.5, 0.5, 0.0]),
                       np.full((x, y), 0.5), 0.9)
    dst = workdir / "momdp.pomdpx"
    save_model(momdp, str(dst))
    out.append(Seed("momdp.pomdpx", dst.read_bytes(), "model"))
    for model_name, ny, nx, na in (("Tiger.pomdp", 2, 1, 3), ("momdp.pomdpx", y, x, a)):
        alphas = AlphaVectors(values=np.round(rng.normal(size=(5, ny)) * 4, 3).astype(np.float32),
                              action=rng.integers(0, na, 5).astype(np.int32),
                              x=np.sort(rng.integers(0, nx, 5)).astype(np.int32))
        dst = workdir / f"{model_name}.policy"
        write_policy(alphas, str(dst), model_name=model_name)
        out.append(Seed(f"{Path(model_name).stem}.policy", dst.read_bytes(), "policy",
                        model_name))
    return out


def seed_files(workdir: Path, shared: Path = SHARED, max_bytes: int = MAX_SEED_BYTES):
    """Seeds: generated ones, plus the small benchmark files when the shared folder exists."""
    seeds = _generated_seeds(workdir)
    if shared.is_dir():
        for path in sorted(shared.iterdir()):
            if path.suffix in (".pomdp", ".pomdpx") and path.stat().st_size <= max_bytes:
                seeds.append(Seed(path.name, path.read_bytes(), "model"))
    return seeds


# ---------------------------------------------------------------------------------------------
# Mutations (each: bytes, random.Random -> bytes)

_NUMBER = re.compile(rb"-?\d+(\.\d*)?([eE][-+]?\d+)?")
_WORD = re.compile(rb"[A-Za-z][A-Za-z0-9_\-]*")
_TAG = re.compile(rb"</?[A-Za-z][^>]*>")


def _lines(data: bytes):
    return data.split(b"\n")


def mutate(data: bytes, kind: str, rnd: random.Random) -> bytes:
    if not data:
        return data
    if kind == "byte_flip":
        buf = bytearray(data)
        for _ in range(rnd.randint(1, 4)):
            i = rnd.randrange(len(buf))
            buf[i] = rnd.choice((rnd.randrange(256), buf[i] ^ (1 << rnd.randrange(8))))
        return bytes(buf)
    if kind == "truncate":
        # a third of the cuts fall in the first 128 bytes (headers, comments, XML prologs)
        return data[:rnd.randrange(min(len(data), 128) if rnd.random() < 1 / 3 else len(data))]
    if kind in ("drop_line", "repeat_line", "swap_lines"):
        lines = _lines(data)
        i = rnd.randrange(len(lines))
        if kind == "drop_line":
            del lines[i]
        elif kind == "repeat_line":
            lines.insert(rnd.randrange(len(lines) + 1), lines[i])
        else:
            j = rnd.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines)
    if kind == "number":
        spots = list(_NUMBER.finditer(data))
        if not spots:
            return data
        m = rnd.choice(spots)
        new = rnd.choice(NUMBERS).encode("utf-8")
        return data[:m.start()] + new + data[m.end():]
    if kind == "name":
        spots = list(_WORD.finditer(data))
        if not spots:
            return data
        m = rnd.choice(spots)
        word = m.group()
        choice = rnd.randrange(3)
        if choice == 0:
            new = rnd.choice(NAMES).encode("utf-8")
        elif choice == 1:                                      # drop or double a character
            i = rnd.randrange(len(word))
            new = (word[:i] + word[i + 1:] if rnd.random() < 0.5
                   else word[:i] + word[i:i + 1] + word[i:])
        else:                                                  # another word of the file
            new = rnd.choice(spots).group()
        return data[:m.start()] + new + data[m.end():]
    if kind == "xml":
        tags = list(_TAG.finditer(data))
        if not tags:
            return mutate(data, "insert_junk", rnd)
        m = rnd.choice(tags)
        choice = rnd.randrange(5)
        if choice == 0:                                        # drop a tag
            return data[:m.start()] + data[m.end():]
        if choice == 1:                                        # duplicate a tag
            return data[:m.end()] + m.group() + data[m.end():]
        if choice == 2:                                        # rename a tag
            other = rnd.choice(tags).group()
            return data[:m.start()] + other + data[m.end():]
        if choice == 3:                                        # drop an attribute's value
            return data[:m.start()] + re.sub(rb'"[^"]*"', b'""', m.group(), count=1) + \
                data[m.end():]
        return data[:m.start()] + b"<" + data[m.start():]      # a stray '<'
    if kind == "insert_junk":
        i = rnd.randrange(len(data) + 1)
        junk = rnd.choice((b"\x00", b"#", b":", b"\n", b"<!--", b"]]>", b"\xff\xfe", b"T:",
                           b"R: * : * : * : * ", b"&bogus;", b"\r"))
        return data[:i] + junk + data[i:]
    raise ValueError(f"unknown mutation {kind!r}")


# ---------------------------------------------------------------------------------------------
# Running one case through the command

@dataclass
class Outcome:
    code: int
    stderr: str
    failure: str = ""       # empty when the case passed


def _call(fn, limit: float = SLOW_CASE_S):
    """fn() -> exit status, with stdout/stderr captured; NumPy warnings are shown (as stderr
    lines) so that the one-line check sees them."""
    import warnings
    err, out = _io.StringIO(), _io.StringIO()
    started = time.monotonic()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), \
            warnings.catch_warnings():
        warnings.simplefilter("always")
        try:
            code = fn()
        except BaseException as exc:   # noqa: BLE001 - anything escaping the boundary fails
            return Outcome(-1, err.getvalue(), f"escaped {type(exc).__name__}: {exc}")
    elapsed = time.monotonic() - started
    slow = f"slow case: {elapsed:.1f} s" if elapsed > limit else ""
    return Outcome(int(code), err.getvalue(), slow)


def judge(outcome: Outcome, path: Path, allow_ok_lines=("avr: wrote ", "avr: warning: ",
                                                         "avr: solving ", "avr: solve ")) -> str:
    """The failure text of a case ('' when it passed)."""
    if outcome.failure:
        return outcome.failure
    text = outcome.stderr
    if "Traceback" in text or "internal error" in text:
        return f"internal error: {text.strip()[:300]}"
    if outcome.code == 0:
        odd = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith(allow_ok_lines)]
        return f"exit 0 with stderr {odd[:2]}" if odd else ""
    if outcome.code != 2:
        return f"exit {outcome.code}: {text.strip()[:300]}"
    lines = [ln for ln in text.splitlines() if ln.strip()
             and not ln.startswith(("avr: solving ", "avr: solve "))]
    if len(lines) != 1:
        return f"exit 2 with {len(lines)} stderr lines: {lines[:3]}"
    if not lines[0].startswith("avr: error: "):
        return f"exit 2 without 'avr: error:': {lines[0][:200]}"
    if str(path) not in lines[0]:
        return f"error does not name the file: {lines[0][:200]}"
    if not re.match(rf"avr: error: {re.escape(str(path))}:\d+: ", lines[0]):
        return f"error names no line of the file: {lines[0][:200]}"
    if "np.float" in lines[0] or "np.int" in lines[0]:
        return f"error shows a NumPy repr: {lines[0][:200]}"
    return ""


def loadable_mutation(seeds, workdir: Path, seed_index: int, rnd: random.Random, tries=50):
    """A one-number mutation of a seed model that still converts (exit 0), for solve cases;
    the last one tried when none does."""
    muts = []
    for k in range(tries):
        muts = [("number", rnd.randrange(2 ** 31))]
        _, out = run_case(seeds, workdir, seed_index, muts, 20_000 + k)
        if out.code == 0 and not out.failure:
            break
    return muts


def run_model_case(path: Path, workdir: Path, index: int) -> Outcome:
    """`avr convert` to the other format, then the written file must load (exit 0)."""
    from avr.cli import main
    target = workdir / f"out{index % 2}{'.pomdp' if index % 2 else '.pomdpx'}"
    first = _call(lambda: main(["convert", str(path), str(target)]))
    first.failure = judge(first, path)
    if first.failure or first.code != 0:
        return first
    again = _call(lambda: main(["convert", str(target), str(workdir / "again.pomdpx")]))
    if again.code != 0 or again.failure:
        again.failure = (again.failure or
                         f"written file does not load again: {again.stderr.strip()[:300]}")
        return again
    return first


def run_policy_case(path: Path, model_path: Path) -> Outcome:
    from avr.cli import guarded, simulate_inputs
    out = _call(lambda: guarded(lambda: simulate_inputs(model_path, path) and 0))
    out.failure = judge(out, path)
    return out


def run_solve_case(path: Path) -> Outcome:
    from avr.cli import main
    # compilation counts in the solver's clock but a first compile may take long on a busy CPU
    out = _call(lambda: main(["solve", str(path), "--timeout", "2", "--json"]), limit=300.0)
    out.failure = judge(out, path)
    return out


def run_case(seeds, workdir: Path, seed_index: int, mutations, index: int,
             solve: bool = False):
    """Mutate seed `seed_index` by `mutations` [(kind, rng seed)], run it; (name, Outcome)."""
    seed = seeds[seed_index % len(seeds)]
    data = seed.data
    for kind, rs in mutations:
        data = mutate(data, kind, random.Random(rs))
    path = workdir / f"case{index % 4}_{seed.name}"
    path.write_bytes(data)
    if seed.kind == "policy":
        model = workdir / seed.model
        if not model.exists():
            model.write_bytes(next(s.data for s in seeds if s.name == seed.model))
        return seed.name, run_policy_case(path, model)
    if solve:
        return seed.name, run_solve_case(path)
    return seed.name, run_model_case(path, workdir, index)


def case_strategy(num_seeds: int):
    from hypothesis import strategies as st
    mutation = st.tuples(st.sampled_from(MUTATIONS), st.integers(0, 2 ** 31 - 1))
    return st.tuples(st.integers(0, num_seeds - 1), st.lists(mutation, min_size=1, max_size=3))


# ---------------------------------------------------------------------------------------------
# The benchmark

def fuzz(cases: int, seed: int, solves: int, shared: Path = SHARED,
         max_bytes: int = MAX_SEED_BYTES):
    """Run `cases` hypothesis-drawn cases (and `solves` solve cases); returns the summary dict."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hyp_seed
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        seeds = seed_files(workdir, shared, max_bytes)
        counts = {"cases": 0, "exit_0": 0, "exit_2": 0, "failures": 0}
        by_seed, by_mutation, failures = {}, {}, []
        started = time.monotonic()

        def record(name, muts, out, solve=False):
            counts["cases"] += 1
            key = "exit_0" if out.code == 0 else "exit_2" if out.code == 2 else None
            if out.failure:
                counts["failures"] += 1
                failures.append({"seed": name, "mutations": muts, "solve": solve,
                                 "failure": out.failure})
            elif key:
                counts[key] += 1
            by_seed.setdefault(name, {"cases": 0, "exit_0": 0, "exit_2": 0})
            by_seed[name]["cases"] += 1
            if key:
                by_seed[name][key] += 1
            for kind, _ in muts:
                by_mutation[kind] = by_mutation.get(kind, 0) + 1

        @hyp_seed(seed)
        @settings(max_examples=cases, deadline=None, database=None, derandomize=False,
                  suppress_health_check=list(HealthCheck), phases=["generate"])
        @given(case_strategy(len(seeds)))
        def one(case):
            seed_index, muts = case
            name, out = run_case(seeds, workdir, seed_index, muts, counts["cases"])
            record(name, [list(m) for m in muts], out)

        one()
        # A few full solves (short timeout) of mutated Tiger files that still load.
        rnd = random.Random(seed)
        tiger = [i for i, s in enumerate(seeds) if s.name == "Tiger.pomdp"][0]
        for j in range(solves):
            # half of them mutated so that they still load (the solver runs), half at random
            muts = (loadable_mutation(seeds, workdir, tiger, rnd) if j % 2 == 0
                    else [("number", rnd.randrange(2 ** 31))])
            name, out = run_case(seeds, workdir, tiger, muts, 10_000 + j, solve=True)
            record(name, [list(m) for m in muts], out, solve=True)
        counts["solves"] = solves
        return {**counts, "seed": seed, "seconds": round(time.monotonic() - started, 1),
                "seed_files": [s.name for s in seeds], "by_seed": by_seed,
                "by_mutation": by_mutation, "failure_list": failures[:200],
                "shared_benchmarks": shared.is_dir()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solves", type=int, default=6)
    parser.add_argument("--out", default="docs/bench/fuzz_io.json")
    parser.add_argument("--max-seed-bytes", type=int, default=MAX_SEED_BYTES,
                        help="largest ../shared/benchmarks file used as a seed")
    args = parser.parse_args(argv)
    result = fuzz(args.cases, args.seed, args.solves, max_bytes=args.max_seed_bytes)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    summary = {k: result[k] for k in ("cases", "exit_0", "exit_2", "failures", "solves",
                                      "seconds")}
    print(json.dumps(summary))
    for f in result["failure_list"][:20]:
        print(f, file=sys.stderr)
    return 0 if result["failures"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
