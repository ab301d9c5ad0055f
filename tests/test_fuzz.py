"""Fuzzing the readers through the `avr` command: every mutated .pomdp / .pomdpx / .policy ends
with exit 0, or exit 2 and one stderr line `avr: error: ...` naming the file; never an internal
error, a traceback or a second line. The cases and the checks are experiments/fuzz_io.py's (which
runs thousands); here a few hundred, derandomised so that every run draws the same cases.
"""
import random

import pytest
from hypothesis import HealthCheck, given, settings

from experiments import fuzz_io

# Seed files from ../shared/benchmarks above this size would make the default run slow.
TEST_SEED_BYTES = 60_000
FUZZ_CASES = 300


@pytest.fixture(scope="module")
def seeds_and_dir(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("fuzz")
    seeds = [s for s in fuzz_io.seed_files(workdir) if len(s.data) <= TEST_SEED_BYTES]
    return seeds, workdir


def test_seed_files_are_valid_and_need_nothing_outside_the_repo(tmp_path):
    """The generated seeds alone (no shared folder) cover the three formats and all load."""
    seeds = fuzz_io.seed_files(tmp_path, shared=tmp_path / "absent")
    kinds = {s.name.rsplit(".", 1)[1] for s in seeds}
    assert kinds == {"pomdp", "pomdpx", "policy"}
    for i, seed in enumerate(seeds):
        name, out = fuzz_io.run_case(seeds, tmp_path, i, [], i)
        assert out.code == 0 and not out.failure, (name, out)


def test_judge_rejects_what_the_contract_forbids(tmp_path):
    """The checker itself: each forbidden outcome is reported (so a pass means something)."""
    path = tmp_path / "m.pomdp"
    ok = fuzz_io.Outcome(2, f"avr: error: {path}:3: bad\n")
    assert fuzz_io.judge(ok, path) == ""
    assert "internal" in fuzz_io.judge(fuzz_io.Outcome(1, "avr: error: internal error (X)\n"), path)
    assert "2 stderr lines" in fuzz_io.judge(
        fuzz_io.Outcome(2, f"warn\navr: error: {path}:3: bad\n"), path)
    assert "name the file" in fuzz_io.judge(fuzz_io.Outcome(2, "avr: error: x:3: bad\n"), path)
    assert "no line" in fuzz_io.judge(fuzz_io.Outcome(2, f"avr: error: {path}: bad\n"), path)
    assert "exit 1" in fuzz_io.judge(fuzz_io.Outcome(1, "oops\n"), path)
    assert "exit 0 with stderr" in fuzz_io.judge(fuzz_io.Outcome(0, "RuntimeWarning\n"), path)


@settings(max_examples=FUZZ_CASES, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
@given(case=fuzz_io.case_strategy(64))
def test_fuzzed_files_end_in_exit_0_or_one_line_exit_2(seeds_and_dir, case):
    seeds, workdir = seeds_and_dir
    seed_index, mutations = case
    name, out = fuzz_io.run_case(seeds, workdir, seed_index % len(seeds), mutations, 0)
    assert not out.failure, (name, mutations, out.failure)
    assert out.code in (0, 2)


@pytest.mark.parametrize("rng_seed", [0, 1])
def test_fuzzed_tiger_solves_or_fails_in_one_line(seeds_and_dir, rng_seed):
    """A mutated Tiger through `avr solve --timeout 2` (the solver's own checks included)."""
    seeds, workdir = seeds_and_dir
    tiger = next(i for i, s in enumerate(seeds) if s.name == "Tiger.pomdp")
    muts = fuzz_io.loadable_mutation(seeds, workdir, tiger, random.Random(rng_seed))
    name, out = fuzz_io.run_case(seeds, workdir, tiger, muts, 100 + rng_seed, solve=True)
    assert not out.failure, (name, out.failure)
    assert out.code == 0, out.stderr      # it loads, so the solver must run to the end
