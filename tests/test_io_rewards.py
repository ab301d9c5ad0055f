"""Reward semantics of Cassandra `R:` statements, and entry-by-entry overriding of T, O and R.

The reference is independent of the reader: each test writes its file from a small Python spec
(lists of statements), expands that spec by hand into dense T [A, S, S'], O [A, S', O] and
R [A, S, S', O] arrays with plain loops (later statements overwrite earlier ones entry by entry),
and computes R(s, a) = sum_{s'} T(s'|s,a) sum_o O(o|s',a) R(s,a,s',o) with NumPy.
"""
import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from avr.pomdp.io import load_model, read_pomdp, save_model
from avr.pomdp.model import dense_transition, to_flat

A, S, O = 2, 3, 2
# Rewards are stored as float32; sums of a few products of 3-decimal numbers.
REWARD_TOL = 1e-5
PROB_TOL = 2e-7

# Transition and observation matrices with zeros, so that successor lists have different
# lengths and observations differ between end states (what the first-slot bug ignored).
T_DENSE = np.array([[[0.5, 0.5, 0.0], [0.0, 0.2, 0.8], [0.3, 0.3, 0.4]],
                    [[0.0, 0.0, 1.0], [0.6, 0.0, 0.4], [0.1, 0.7, 0.2]]])
O_DENSE = np.array([[[0.9, 0.1], [0.25, 0.75], [0.0, 1.0]],
                    [[0.5, 0.5], [1.0, 0.0], [0.3, 0.7]]])


def fmt(x):
    return "*" if x is None else str(x)


def matrix_text(mat):
    return "\n".join(" ".join(repr(float(v)) for v in row) for row in np.atleast_2d(mat))


def header(values="reward"):
    out = ["discount: 0.9", f"values: {values}", f"states: {S}", f"actions: {A}",
           f"observations: {O}", ""]
    for a in range(A):
        out += [f"T: {a}", matrix_text(T_DENSE[a])]
    for a in range(A):
        out += [f"O: {a}", matrix_text(O_DENSE[a])]
    return out


def r_text(stmt):
    """One R statement from its spec: ("single", a, s, t, o, v), ("row", a, s, t, vec[O]),
    ("matrix", a, s, mat[S, O]); None is '*'."""
    form = stmt[0]
    if form == "single":
        _, a, s, t, o, v = stmt
        return f"R: {fmt(a)} : {fmt(s)} : {fmt(t)} : {fmt(o)} {v!r}"
    if form == "row":
        _, a, s, t, vec = stmt
        return f"R: {fmt(a)} : {fmt(s)} : {fmt(t)}\n{matrix_text(vec)}"
    _, a, s, mat = stmt
    return f"R: {fmt(a)} : {fmt(s)}\n{matrix_text(mat)}"


def dense_reward(stmts):
    """R [A, S, S', O] by plain loops over the spec, later statements overwriting."""
    r4 = np.zeros((A, S, S, O))

    def every(x, n):
        return range(n) if x is None else [x]
    for stmt in stmts:
        form = stmt[0]
        if form == "single":
            _, a, s, t, o, v = stmt
        elif form == "row":
            _, a, s, t, vec = stmt
            o = None
        else:
            _, a, s, mat = stmt
            t = o = None
        for ai in every(a, A):
            for si in every(s, S):
                for ti in every(t, S):
                    for oi in every(o, O):
                        r4[ai, si, ti, oi] = (v if form == "single" else
                                              vec[oi] if form == "row" else mat[ti, oi])
    return r4


def expected_reward(stmts):
    r4 = dense_reward(stmts)
    out = np.zeros((A, S))
    for a in range(A):
        for s in range(S):
            for t in range(S):
                for o in range(O):
                    out[a, s] += T_DENSE[a, s, t] * O_DENSE[a, t, o] * r4[a, s, t, o]
    return out


def write_model(tmp_path, stmts, name="r.pomdp", values="reward"):
    path = tmp_path / name
    path.write_text("\n".join(header(values) + [r_text(st) for st in stmts]) + "\n")
    return path


SINGLE_COMBOS = list(itertools.product([None, 1], [None, 2], [None, 0], [None, 1]))


@pytest.mark.parametrize("a, s, t, o", SINGLE_COMBOS,
                         ids=["".join("*" if x is None else "i" for x in c) for c in SINGLE_COMBOS])
def test_single_entry_reward_every_wildcard_combination(tmp_path, a, s, t, o):
    """Each of the 16 (a, s, s', o) wildcard/specific forms over a base reward."""
    stmts = [("single", None, None, None, None, 1.5), ("single", a, s, t, o, 7.25)]
    model = read_pomdp(write_model(tmp_path, stmts))
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), expected_reward(stmts),
                               atol=REWARD_TOL)


def test_all_sixteen_combinations_in_one_file_override_in_order(tmp_path):
    rng = np.random.default_rng(0)
    combos = [SINGLE_COMBOS[i] for i in rng.permutation(len(SINGLE_COMBOS))]
    stmts = [("single", *c, float(np.round(rng.normal() * 10, 3))) for c in combos]
    model = read_pomdp(write_model(tmp_path, stmts))
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), expected_reward(stmts),
                               atol=REWARD_TOL)
    cost = read_pomdp(write_model(tmp_path, stmts, "c.pomdp", values="cost"))
    np.testing.assert_allclose(np.asarray(cost.reward, np.float64), -expected_reward(stmts),
                               atol=REWARD_TOL)


ROW_COMBOS = list(itertools.product([None, 0], [None, 1], [None, 2]))
MATRIX_COMBOS = list(itertools.product([None, 1], [None, 0]))


@pytest.mark.parametrize("a, s, t", ROW_COMBOS,
                         ids=["".join("*" if x is None else "i" for x in c) for c in ROW_COMBOS])
def test_row_form_every_wildcard_combination(tmp_path, a, s, t):
    stmts = [("single", None, None, None, 1, 3.0), ("row", a, s, t, np.array([-2.5, 4.125]))]
    model = read_pomdp(write_model(tmp_path, stmts))
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), expected_reward(stmts),
                               atol=REWARD_TOL)


@pytest.mark.parametrize("a, s", MATRIX_COMBOS,
                         ids=["".join("*" if x is None else "i" for x in c) for c in MATRIX_COMBOS])
def test_matrix_form_every_wildcard_combination(tmp_path, a, s):
    mat = np.array([[1.0, -2.0], [0.5, 8.0], [-3.25, 0.0]])     # [S', O]
    stmts = [("single", None, None, 2, None, -1.0), ("matrix", a, s, mat),
             ("single", 0, 1, 1, 0, 11.0)]                        # a later entry overrides it
    model = read_pomdp(write_model(tmp_path, stmts))
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), expected_reward(stmts),
                               atol=REWARD_TOL)


def test_mixed_forms_and_fast_path_entries_override_in_file_order(tmp_path):
    """`R: a : s : * : * r` lines take the reader's column fast path; they must still lose to a
    later row/matrix statement and win over an earlier one."""
    rng = np.random.default_rng(3)
    stmts = [("single", 1, 2, None, None, 4.0),                 # fast path
             ("matrix", None, 2, np.round(rng.normal(size=(S, O)), 3)),
             ("single", 1, 2, None, None, -6.5),                # fast path, overrides the matrix
             ("row", 0, None, 1, np.array([9.0, -9.0])),
             ("single", 0, 0, None, None, 2.0),                 # fast path
             ("single", 0, 0, None, None, 3.0),                 # same key again: the later wins
             ("single", None, 1, 0, 1, 5.5)]
    model = read_pomdp(write_model(tmp_path, stmts))
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), expected_reward(stmts),
                               atol=REWARD_TOL)


def test_issue_example_reward_over_an_observation_with_wildcard_end_state(tmp_path):
    """T uniform, O identity, `R: * : * : * : 1 10`: each step pays 10 * P(o = 1) = 5, so the
    value is 5 / (1 - 0.9) = 50 (the first-slot bug gave 0)."""
    path = tmp_path / "q.pomdp"
    path.write_text("discount: 0.9\nvalues: reward\nstates: 2\nactions: 1\nobservations: 2\n"
                    "T: 0\nuniform\nO: 0\nidentity\nR: * : * : * : 1  10\n")
    model = read_pomdp(path)
    np.testing.assert_allclose(np.asarray(model.reward), [[5.0, 5.0]], atol=REWARD_TOL)


@pytest.mark.parametrize("target", [".pomdpx", ".pomdp"])
def test_round_trip_keeps_observation_dependent_rewards(tmp_path, target):
    rng = np.random.default_rng(7)
    stmts = [("single", *c, float(np.round(rng.normal() * 5, 3))) for c in SINGLE_COMBOS] + \
            [("row", None, 1, 2, np.array([1.0, -1.0]))]
    src = write_model(tmp_path, stmts)
    model = read_pomdp(src)
    out = tmp_path / f"out{target}"
    save_model(model, str(out))
    back = to_flat(load_model(str(out)))
    np.testing.assert_allclose(np.asarray(back.reward, np.float64), expected_reward(stmts),
                               atol=REWARD_TOL)
    np.testing.assert_allclose(dense_transition(back), T_DENSE, atol=PROB_TOL)
    np.testing.assert_allclose(np.asarray(back.observation), O_DENSE, atol=PROB_TOL)


# ---------------------------------------------------------------------------------------------
# Later single entries override earlier ones (T, O and R), in the fast column path and across it

def _base(extra_t=(), extra_o=()):
    lines = ["discount: 0.9", "values: reward", f"states: {S}", f"actions: {A}",
             f"observations: {O}", ""]
    for a in range(A):
        lines += [f"T: {a}", matrix_text(T_DENSE[a])]
    lines += list(extra_t)
    for a in range(A):
        lines += [f"O: {a}", matrix_text(O_DENSE[a])]
    lines += list(extra_o)
    return lines


def test_later_single_entry_o_overrides_earlier(tmp_path):
    # (1, 2) row: 0.3/0.7 -> first 0.9/0.1, then again 0.6/0.4 (single entries twice each),
    # then a row statement for (0, 0) overridden by single entries.
    extra = ["O: 1 : 2 : 0 0.9", "O: 1 : 2 : 1 0.1", "O: 1 : 2 : 0 0.6", "O: 1 : 2 : 1 0.4",
             "O: 0 : 0", "0.2 0.8", "O: 0 : 0 : 0 0.65", "O: 0 : 0 : 1 0.35"]
    path = tmp_path / "o.pomdp"
    path.write_text("\n".join(_base(extra_o=extra) + ["R: * : * : * : * 1"]) + "\n")
    want = O_DENSE.copy()
    want[1, 2] = [0.6, 0.4]
    want[0, 0] = [0.65, 0.35]
    np.testing.assert_allclose(np.asarray(read_pomdp(path).observation), want, atol=PROB_TOL)


def test_later_single_entry_t_overrides_earlier(tmp_path):
    extra = ["T: 0 : 1 : 1 0.9", "T: 0 : 1 : 2 0.1", "T: 0 : 1 : 1 0.5", "T: 0 : 1 : 2 0.5",
             "T: 1 : 0", "0.2 0.2 0.6", "T: 1 : 0 : 2 0.0", "T: 1 : 0 : 0 0.8"]
    path = tmp_path / "t.pomdp"
    path.write_text("\n".join(_base(extra_t=extra) + ["R: * : * : * : * 1"]) + "\n")
    want = T_DENSE.copy()
    want[0, 1] = [0.0, 0.5, 0.5]
    want[1, 0] = [0.8, 0.2, 0.0]
    np.testing.assert_allclose(dense_transition(read_pomdp(path)), want, atol=PROB_TOL)


def test_later_single_entry_r_overrides_earlier(tmp_path):
    stmts = [("single", 0, 1, None, None, 2.0), ("single", 0, 1, None, None, -4.0),
             ("single", 1, 0, 2, 1, 3.0), ("single", 1, 0, 2, 1, 8.0)]
    model = read_pomdp(write_model(tmp_path, stmts))
    want = expected_reward(stmts)
    assert want[0, 1] == pytest.approx(-4.0)
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), want, atol=REWARD_TOL)


# ---------------------------------------------------------------------------------------------
# Random statement lists (hypothesis): any mix of forms, wildcards and overrides

_index = {n: st.one_of(st.none(), st.integers(0, n - 1)) for n in (A, S, O)}
_value = st.integers(-400, 400).map(lambda v: v / 8)          # exact in binary and in text
_single = st.tuples(st.just("single"), _index[A], _index[S], _index[S], _index[O], _value)
_row = st.tuples(st.just("row"), _index[A], _index[S], _index[S],
                 st.lists(_value, min_size=O, max_size=O).map(np.array))
_matrix = st.tuples(st.just("matrix"), _index[A], _index[S],
                    st.lists(_value, min_size=S * O, max_size=S * O)
                    .map(lambda v: np.array(v).reshape(S, O)))


@settings(max_examples=60, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
@given(stmts=st.lists(st.one_of(_single, _single, _row, _matrix), min_size=1, max_size=8))
def test_random_reward_statement_lists_match_dense_reference(tmp_path_factory, stmts):
    path = write_model(tmp_path_factory.mktemp("r"), stmts)
    model = read_pomdp(path)
    np.testing.assert_allclose(np.asarray(model.reward, np.float64), expected_reward(stmts),
                               rtol=1e-6, atol=REWARD_TOL)
