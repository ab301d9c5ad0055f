"""The initial bounds at long horizons: rows that an action keeps in place get their exact value
(blind: R / (1 - discount); QMDP / FIB: the solved self-loop), so a discount of 0.999 no longer
leaves the blind bound ~0.09 short at a terminal state after its iteration budget.

References: NumPy policy evaluation by a linear solve, (I - discount T_a) v_a = R_a, for every
blind policy; NumPy value iteration of the QMDP (MDP) Q-values to 1e-10; a brute-force scan of the
transition tensor for the absorbing rows."""
from __future__ import annotations

import numpy as np
import pytest

from avr.pomdp.bounds import absorbing_rows, blind_lower, fib_upper, prepare
from avr.pomdp.io import load_model
from avr.pomdp.model import dense_transition
from test_solver_api import corridor


def _dense(model):
    t = np.asarray(dense_transition(model), np.float64)   # [A, S, S']
    return t, np.asarray(model.reward, np.float64), float(np.asarray(model.discount))


def test_absorbing_rows_against_a_scan(benchmarks_dir):
    for model in (corridor(n=12), load_model(benchmarks_dir / "Tiger.pomdp")):
        pm = prepare(model)                             # flat: x = 0, y = s
        t, _, _ = _dense(model)
        want = np.isclose(np.einsum("ass->as", t), 1.0)  # T(s | s, a) = 1
        got = np.asarray(absorbing_rows(pm))[:, 0, :]
        np.testing.assert_array_equal(got, want)
        assert got.any()


@pytest.mark.parametrize("discount", [0.95, 0.999])
def test_blind_bound_is_each_blind_policys_value(discount):
    """Every blind policy's value by a linear solve: the bound equals it (it is a lower bound
    that is exact for blind policies), also at 0.999, where 5,000 plain iterations from
    R_min / (1 - discount) stop ~670 short at the absorbing door rows."""
    model = corridor(n=12, discount=discount)
    t, r, g = _dense(model)
    s_n = t.shape[1]
    exact = np.stack([np.linalg.solve(np.eye(s_n) - g * t[a], r[a]) for a in range(len(t))])
    got = np.asarray(blind_lower(prepare(model)), np.float64)[:, 0, :]
    np.testing.assert_allclose(got, exact, rtol=1e-4, atol=1e-3 * (1 + np.abs(exact).max()) * 1e-3)
    assert np.all(got <= exact + 1e-3)


def _qmdp_exact(t, r, g, iters=200000):
    q = np.zeros_like(r)
    for _ in range(iters):
        new = r + g * np.einsum("ast,t->as", t, q.max(0))
        if np.max(np.abs(new - q)) < 1e-10:
            return new
        q = new
    raise AssertionError("QMDP value iteration did not converge")


def test_fib_upper_bounds_the_value_and_is_exact_where_everything_stays():
    """Discount 0.999: FIB <= QMDP (its own definition) within rounding, >= the value of every
    blind policy, and exact (0) at the terminal state that every action keeps."""
    model = corridor(n=12, discount=0.999)
    t, r, g = _dense(model)
    q_exact = _qmdp_exact(t, r, g)
    pm = prepare(model)
    fib = np.asarray(fib_upper(pm), np.float64)[:, 0, :]
    scale = 1e-4 * (1 + np.abs(q_exact).max())
    assert np.all(fib <= q_exact + scale), np.max(fib - q_exact)
    blind = np.stack([np.linalg.solve(np.eye(t.shape[1]) - g * t[a], r[a]) for a in range(len(t))])
    assert np.all(fib.max(0) >= blind.max(0) - scale)
    done = t.shape[1] - 1
    assert np.all(np.isclose(np.einsum("ass->as", t)[:, done], 1.0))
    np.testing.assert_allclose(fib[:, done], 0.0, atol=1e-6)
