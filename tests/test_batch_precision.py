"""solve_batch meets its precision with default arguments, and a variant's bounds do not depend
on where it sits in the batch.

Reference: Tiger's value V*(b0) bracketed by `test_solver.grid_bracket` (a 2001-point belief
grid: interpolated value iteration from R_max / (1 - gamma) above, point-based backups of valid
vectors below; width < 0.05, 0.26% of V*). LP-pruned exact value iteration (`exact_vi`) needs
horizon ~200 for a 1% error bound at discount 0.95 (gamma^H max|R| / (1 - gamma)) and did not
finish in 30 min on this machine. Scaling every reward by c scales V* by c, so one bracket serves
all scaled variants."""
from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from avr.pomdp import solve_batch
from test_solver import grid_bracket, tiger

SCALES = np.linspace(0.5, 2.0, 16)
# The acceptance: every variant's upper and lower bound within 1% of the exact value.
REL_TOL = 0.01


def scaled_tigers():
    base = tiger()
    return [base.replace(reward=np.asarray(base.reward) * np.float32(c)) for c in SCALES]


@functools.lru_cache(maxsize=1)
def tiger_bracket():
    """(lower, upper) on Tiger's V*(b0), both > 0."""
    lo, up = grid_bracket(tiger())
    assert 0 < lo <= up < lo + 0.05
    return lo, up


def within(bound, scales, rel):
    """|bound - c V| <= rel c V for every V in the bracket (V > 0, c > 0)."""
    lo, up = tiger_bracket()
    return (bound >= scales * up - rel * scales * lo) & (bound <= scales * lo * (1 + rel))


def test_sixteen_scaled_tigers_meet_precision_with_defaults():
    """Default arguments (no caps): every variant's lower AND upper bound within 1% of c V*
    (the in-graph caps of 32 points / 64 vectors per owner once left the upper bound up to 35%
    above it after 64 rounds)."""
    res = solve_batch(scaled_tigers())
    lo, up = tiger_bracket()
    assert np.all(res.lower <= SCALES * up + 1e-4), (res.lower, SCALES * up)     # valid bounds
    assert np.all(res.upper >= SCALES * lo - 1e-4), (res.upper, SCALES * lo)
    assert np.all(within(res.lower, SCALES, REL_TOL)), (res.lower, SCALES * lo)
    assert np.all(within(res.upper, SCALES, REL_TOL)), (res.upper, SCALES * up)
    assert np.all(res.upper - res.lower <= 1e-3 + 1e-6), res.upper - res.lower   # its precision


@pytest.mark.slow
def test_a_stalling_point_cap_leaves_the_upper_bound_above_the_value():
    """The planted bug: a point cap of 16 per owner (the smallest allowed at 8 trials) keeps the
    upper bound from closing on at least one variant, so the default-argument test above can
    fail. 64 rounds, as the issue measured."""
    res = solve_batch(scaled_tigers(), point_cap=16, vector_cap=16, steps=64)
    lo, up = tiger_bracket()
    assert np.all(res.upper >= SCALES * lo - 1e-4)                      # still a valid bound
    assert np.any(res.upper > SCALES * up * (1 + REL_TOL)), (res.upper, SCALES * up)


@pytest.mark.slow
def test_bounds_do_not_depend_on_batch_position_or_key():
    """The same model at index 0 and at index 5 of a batch (the other variants the same set)
    gets the same bounds: every variant draws its trials from the same key, not from a key
    split by position. Two different keys give bounds that agree within the stated gap."""
    models = scaled_tigers()[:6]
    target = tiger()
    first = solve_batch([target] + models[1:6], key=jax.random.key(0))
    fifth = solve_batch(models[1:6] + [target], key=jax.random.key(0))
    np.testing.assert_allclose(first.lower[0], fifth.lower[5], rtol=0, atol=1e-6)
    np.testing.assert_allclose(first.upper[0], fifth.upper[5], rtol=0, atol=1e-6)
    other = solve_batch([target] + models[1:6], key=jax.random.key(7))
    gap = 1e-3                                                            # solve_batch's precision
    assert abs(other.lower[0] - first.lower[0]) <= gap + 1e-6
    assert abs(other.upper[0] - first.upper[0]) <= gap + 1e-6


# bench_batch's VPR variants 0, 109 and 255 (image cost 1 / 3.57 / 10, move cost 5 / 22.9 / 30,
# discount 0.9 / 0.93 / 0.97) and the rounds of 8 trials `solve` needs to reach gap 0.5 on each
# with its defaults (measured 26 Dec on this CPU: 173, 164 and 74 rounds, 592-1384 trials).
VPR_VARIANTS = (0, 109, 255)
VPR_GAP = 0.5
# 64 rounds of solve_batch's 32 trials are 2,048 trials, more than `solve` needs on any of the
# three: the batch has to be no less effective per trial, not more. (At 64 rounds the old
# defaults, 8 trials and buffers for four rounds, ended at gaps up to ~2.)
VPR_ROUNDS = 64


@pytest.mark.slow
def test_vpr_variants_reach_gap_half_within_the_rounds_solve_needs():
    """Default arguments (config, capacity): every one of three VPR variants of bench_batch
    reaches gap 0.5 at b0 within VPR_ROUNDS rounds, with valid bounds (lower <= upper, and
    the lower bound is the exported vectors' value at b0). Before issue 18's fix the batch's
    buffers for a long budget held four rounds of insertions, compaction cut every owner to a
    few dozen points, and the upper bound stalled (gap 3.66 after 512 rounds on 256 variants)."""
    from experiments.bench_batch import vpr_variants
    models, _ = vpr_variants(256)
    chosen = [models[i] for i in VPR_VARIANTS]
    res = solve_batch(chosen, steps=VPR_ROUNDS, precision=VPR_GAP)
    gap = res.upper - res.lower
    assert np.all(gap >= -1e-4), gap
    assert np.all(gap <= VPR_GAP * (1 + 1e-6)), (gap, res.rounds)
    assert np.all(res.rounds <= VPR_ROUNDS), res.rounds
    for m, lo, al in zip(chosen, res.lower, res.alphas):
        per_x = np.full(len(np.asarray(m.initial_x)), -np.inf)
        for v, x in zip(np.asarray(al.values), np.asarray(al.x)):
            per_x[x] = max(per_x[x], float(v @ np.asarray(m.initial_y)[x]))
        value = float(np.sum(np.asarray(m.initial_x) * np.where(np.isfinite(per_x), per_x, 0.0)))
        assert value == pytest.approx(lo, abs=1e-3 * max(1.0, abs(lo)))
