"""File formats: Cassandra .pomdp, POMDPX, SARSOP .policy (avr.pomdp.io).

References are independent of the readers: hand-computed arrays for tiny hand-written files,
the other format of the same benchmark problem, and NumPy brute force (dense T and O) for the
expected reward sum_{s', o} T(s'|s,a) O(o|s',a) R(s,a,s',o).
"""
import time

import numpy as np
import pytest

from avr.pomdp.io import (ParseError, convert, load_model, read_policy, read_pomdp, read_pomdpx,
                          save_model, write_policy, write_pomdp, write_pomdpx)
from avr.pomdp.model import MOMDP, POMDP, AlphaVectors, dense_transition, make_momdp, to_flat

# Float32 storage: probabilities written with the shortest float32 repr read back exactly, but
# rows are renormalised in float64 on read, which may move the last bit.
F32 = 2e-7


# ---------------------------------------------------------------------------------------------
# helpers

def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def transition_coo(flat):
    """Sparse transition of a flat model as sorted keys (a, s, s') and summed probabilities
    (no dense [A, S, S]: RockSample_7_8 would need 17 GB)."""
    p = np.asarray(flat.next_prob, np.float64)
    a, s, k = p.shape
    ai = np.broadcast_to(np.arange(a)[:, None, None], p.shape)
    si = np.broadcast_to(np.arange(s)[None, :, None], p.shape)
    key = (ai * s + si) * s + np.asarray(flat.next_state)
    live = p > 0
    uk, inv = np.unique(key[live], return_inverse=True)
    return uk, np.bincount(inv, weights=p[live])


def assert_same_flat(a, b, tol=F32):
    """Two models equal as flat POMDPs (dense transition, observation, reward, b0, discount)."""
    fa, fb = to_flat(a), to_flat(b)
    assert fa.num_states == fb.num_states
    assert fa.num_actions == fb.num_actions
    assert fa.num_observations == fb.num_observations
    ka, pa = transition_coo(fa)
    kb, pb = transition_coo(fb)
    np.testing.assert_array_equal(ka, kb)
    np.testing.assert_allclose(pa, pb, atol=tol, rtol=0)
    np.testing.assert_allclose(fa.observation, fb.observation, atol=tol, rtol=0)
    np.testing.assert_allclose(fa.reward, fb.reward, atol=1e-5, rtol=1e-6)
    np.testing.assert_allclose(fa.initial_belief, fb.initial_belief, atol=tol, rtol=0)
    assert float(fa.discount) == pytest.approx(float(fb.discount), abs=1e-7)


def assert_same_momdp(a, b, tol=F32):
    assert isinstance(a, MOMDP) and isinstance(b, MOMDP)
    assert (a.num_x, a.num_y) == (b.num_x, b.num_y)
    np.testing.assert_allclose(a.initial_x, b.initial_x, atol=tol, rtol=0)
    np.testing.assert_allclose(a.initial_y[a.initial_x > 0], b.initial_y[b.initial_x > 0],
                               atol=tol, rtol=0)
    assert_same_flat(a, b, tol)


def line_of(text, needle):
    """1-based line of the first occurrence of needle in text."""
    return text[:text.index(needle)].count("\n") + 1


def expect_error(path, line, fragment, reader=load_model):
    with pytest.raises(ParseError) as info:
        reader(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}:{line}: "), msg
    assert fragment in msg, msg
    assert info.value.line == line
    return msg


# ---------------------------------------------------------------------------------------------
# Cassandra: hand-written files, each syntax form against hand-computed arrays

TIGER = """\
# the classic
discount: 0.95
values: reward
states: tiger-left tiger-right
actions: listen open-left open-right
observations: obs-left obs-right

T:listen
identity

T:open-left
uniform

T: open-right
uniform

O:listen
0.85 0.15
0.15 0.85

O:open-left
uniform
O:open-right uniform

R:listen : * : * : * -1
R:open-left : tiger-left : * : * -100
R:open-left : tiger-right : * : * 10
R:open-right : tiger-left : * : * 10
R:open-right : tiger-right : * : * -100
"""


def test_tiger_names_matrix_identity_uniform(tmp_path):
    m = read_pomdp(write(tmp_path, "tiger.pomdp", TIGER))
    assert isinstance(m, POMDP)
    assert m.state_names == ("tiger-left", "tiger-right")
    assert m.action_names == ("listen", "open-left", "open-right")
    assert m.observation_names == ("obs-left", "obs-right")
    t = dense_transition(m)
    np.testing.assert_allclose(t[0], np.eye(2))
    np.testing.assert_allclose(t[1:], 0.5)
    np.testing.assert_allclose(m.observation[0], [[0.85, 0.15], [0.15, 0.85]], atol=1e-7)
    np.testing.assert_allclose(m.observation[1:], 0.5)
    np.testing.assert_allclose(m.reward, [[-1, -1], [-100, 10], [10, -100]])
    np.testing.assert_allclose(m.initial_belief, [0.5, 0.5])   # no start: -> uniform
    assert m.discount == pytest.approx(0.95)


def test_vectorised_number_and_name_decoding_matches_python():
    """The column decoders (exact mantissa / 10^k floats, hashed names) against float() and a
    dict, on awkward tokens."""
    from avr.pomdp.io.cassandra import _Lookup, _parse_numbers, _Tokens
    rng = np.random.default_rng(2)
    floats = ["0", "1", "1.", ".5", "-.5", "+0.25", "0.1", "0.3", "12345678901234.5",
              "0.000001", "1e-3", "2.5E+2", "-0", "007.50", "0.12345678901234567",
              "999999999999999", "3.141592653589793"]
    floats += [repr(float(v)) for v in rng.normal(size=50) * 10.0 ** rng.integers(-8, 8, 50)]
    floats += [f"{v:.6f}" for v in rng.random(50)]
    bad = ["x", "1.2.3", "--1", "+", ".", "1-2", "0x10", "1e", "e5"]
    toks = floats + bad
    tok = _Tokens((" ".join(toks) + "\n").encode())
    vals, isbad = _parse_numbers(tok, np.arange(len(toks)))
    for t, v, b in zip(toks, vals, isbad):
        if t in bad:
            assert b, t
        else:
            assert not b and v == float(t), (t, v, float(t))
    names = tuple(f"n{k}x" for k in range(300)) + ("a", "ab", "abc", "b-c_d")
    look = _Lookup(names, len(names))
    queries = ["n0x", "n299x", "ab", "abc", "a", "b-c_d", "n300x", "n0", "abcd", "*", "5",
               "303", "304", "0005"]
    tok = _Tokens((" ".join(queries)).encode())
    got = look(tok, np.arange(len(queries))).tolist()
    ref = {n: k for k, n in enumerate(names)}
    want = [ref.get(q, -1 if q == "*" else (int(q) if q.isdigit() and int(q) < len(names)
                                            else -2)) for q in queries]
    assert got == want


def test_float_text_reads_back_the_same_float32():
    from avr.pomdp.io.errors import float_formatter
    rng = np.random.default_rng(4)
    few = np.round(rng.random(1000), 4).astype(np.float32)          # shortest-text path
    many = (rng.normal(size=60_000) * 10.0 ** rng.integers(-9, 9, 60_000)).astype(np.float32)
    many[:4] = [1e10, -1e-7, 3.0, 0.0]                              # '%.9g' path
    for v in (few, many):
        text = float_formatter(v)
        assert all("." in t for t in text)
        np.testing.assert_array_equal(np.array(text, np.float64).astype(np.float32), v)


def test_crlf_tabs_and_trailing_comments(tmp_path):
    plain = read_pomdp(write(tmp_path, "a.pomdp", TIGER))
    text = TIGER.replace("\n", "  # note: T: O: R: in a comment\n").replace(" : ", "\t:\t")
    (tmp_path / "b.pomdp").write_bytes(text.replace("\n", "\r\n").encode())
    other = read_pomdp(tmp_path / "b.pomdp")
    assert_same_flat(plain, other, tol=0)
    assert other.state_names == plain.state_names


def test_empty_and_header_only_files(tmp_path):
    expect_error(write(tmp_path, "e.pomdp", ""), 1, "no statements")
    expect_error(write(tmp_path, "h.pomdp", "hello\ndiscount: 0.9\n"), 1, "unexpected text 'hello'")


COUNTS_WILDCARDS_COST = """\
discount: 0.9
values: cost
states: 3
actions: 2
observations: 2
start exclude: 1

T: *
identity
T: 1 : 0
0.2 0.3 0.5
T: 1 : 2 : 0 0.4
T: 1 : 2 : 2 0.6
O: * : * : 0 0.5
O: * : * : 1 0.5
O: 0 : 2
0.1 0.9
R: * : * : * : * 1.0
R: 1 : 0 : * : * 2.0
R: 1 : 2 : 0 : * 10.0
"""


def test_counts_wildcards_overrides_cost(tmp_path):
    m = read_pomdp(write(tmp_path, "c.pomdp", COUNTS_WILDCARDS_COST))
    t = dense_transition(m)
    np.testing.assert_allclose(t[0], np.eye(3))
    # T: 1 : 2 : 0 0.4 and T: 1 : 2 : 2 0.6 override the identity row 2 -> 2 of action 1
    np.testing.assert_allclose(t[1], [[0.2, 0.3, 0.5], [0, 1, 0], [0.4, 0, 0.6]], atol=1e-7)
    np.testing.assert_allclose(m.observation[0], [[0.5, 0.5], [0.5, 0.5], [0.1, 0.9]], atol=1e-7)
    np.testing.assert_allclose(m.observation[1], 0.5)
    # costs negated; R(1, 2) = 0.4 * 10 (to s'=0) + 0.6 * 1 (else, from the '*' line)
    np.testing.assert_allclose(m.reward, [[-1, -1, -1], [-2, -1, -4.6]], atol=1e-6)
    np.testing.assert_allclose(m.initial_belief, [0.5, 0, 0.5])
    assert m.state_names == () and m.discount == pytest.approx(0.9)


NAMES_ROWS_MATRICES = """\
discount: 0.95
states: left mid right
actions: go stay
observations: see none
start: mid
T: go
0.0 1.0 0.0
0.0 0.0 1.0
1.0 0.0 0.0
T: stay
uniform
O: go
1 0
0 1
0.5 0.5
O: stay
uniform
R: go : left : mid
3.0 5.0
R: stay : right
0 0
1 2
4 8
"""


def test_names_rows_matrices_and_reward_expectation(tmp_path):
    m = read_pomdp(write(tmp_path, "n.pomdp", NAMES_ROWS_MATRICES))
    t = dense_transition(m)
    np.testing.assert_allclose(t[0], [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    np.testing.assert_allclose(t[1], 1 / 3, atol=1e-7)
    np.testing.assert_allclose(m.observation[0], [[1, 0], [0, 1], [0.5, 0.5]])
    np.testing.assert_allclose(m.observation[1], 0.5)
    # R(go, left) = T(mid|left) * (O(see|mid) 3 + O(none|mid) 5) = 5
    # R(stay, right) = sum_s' 1/3 * 0.5 * (M[s', see] + M[s', none]) = (0 + 3 + 12) / 6 = 2.5
    np.testing.assert_allclose(m.reward, [[5, 0, 0], [0, 0, 2.5]], atol=1e-6)
    np.testing.assert_allclose(m.initial_belief, [0, 1, 0])


@pytest.mark.parametrize("start, b0", [
    ("start: uniform", [0.25] * 4),
    ("start: 0.1 0.2 0.3 0.4", [0.1, 0.2, 0.3, 0.4]),
    ("start: c", [0, 0, 1, 0]),
    ("start: 2", [0, 0, 1, 0]),
    ("start include: a d", [0.5, 0, 0, 0.5]),
    ("start include: b", [0, 1, 0, 0]),
    ("start exclude: a b", [0, 0, 0.5, 0.5]),
    ("start\ninclude: 0 3 c", [1 / 3, 0, 1 / 3, 1 / 3]),
])
def test_start_forms(tmp_path, start, b0):
    text = (f"discount: 0.5\nstates: a b c d\nactions: 1\nobservations: 1\n{start}\n"
            "T: * identity\nO: * : * : 0 1.0\n")
    m = read_pomdp(write(tmp_path, "s.pomdp", text))
    np.testing.assert_allclose(m.initial_belief, b0, atol=1e-7)


def test_full_reward_tensor_matches_bruteforce(tmp_path):
    """R(s, a, s', o) given entry by entry -> R[a, s] = sum T O R, checked by a NumPy loop."""
    rng = np.random.default_rng(0)
    A, S, O = 2, 4, 3
    T = rng.dirichlet(np.ones(S), size=(A, S))
    T[T < 0.15] = 0
    T /= T.sum(-1, keepdims=True)
    Ob = rng.dirichlet(np.ones(O), size=(A, S))
    R = rng.normal(size=(A, S, S, O)).round(3)
    lines = [f"discount: 0.9\nstates: {S}\nactions: {A}\nobservations: {O}"]
    lines += [f"T: {a} : {s} : {t} {float(T[a, s, t])!r}" for a in range(A) for s in range(S)
              for t in range(S)]
    lines += [f"O: {a} : {t} : {o} {float(Ob[a, t, o])!r}" for a in range(A) for t in range(S)
              for o in range(O)]
    lines += [f"R: {a} : {s} : {t} : {o} {float(R[a, s, t, o])!r}" for a in range(A)
              for s in range(S) for t in range(S) for o in range(O)]
    m = read_pomdp(write(tmp_path, "r.pomdp", "\n".join(lines) + "\n"))
    want = np.zeros((A, S))
    for a in range(A):
        for s in range(S):
            for t in range(S):
                for o in range(O):
                    want[a, s] += T[a, s, t] * Ob[a, t, o] * R[a, s, t, o]
    np.testing.assert_allclose(m.reward, want, atol=1e-5)
    np.testing.assert_allclose(dense_transition(m), T, atol=1e-7)
    assert m.num_successors == int((T > 0).sum(-1).max())


def test_later_lines_override_wildcards_and_blocks(tmp_path):
    text = """\
discount: 0.9
states: 2
actions: 2
observations: 2
T: * : * : * 0.5
T: 1 : 1
0.0 1.0
T: 1 : * : 0 0.25
T: 1 : * : 1 0.75
O: * uniform
O: 0 : 1 : 0 1.0
O: 0 : 1 : 1 0.0
O: 0 : * : 0 0.3
O: 0 : 0 : 1 0.7
O: 1
identity
R: * : * : * : * 5
R: 0 : * : * : * 1
"""
    # O: 0 : * : 0 0.3 overrides (0, s'=1, o=0) = 1.0 with 0.3 but leaves (0, 1, 1) = 0.0, so
    # that row sums to 0.3: the error names the row's last writer, line 13.
    path = write(tmp_path, "o.pomdp", text)
    expect_error(path, 13, "sums to 0.3", read_pomdp)
    fixed = text.replace("O: 0 : 0 : 1 0.7\n", "O: 0 : 0 : 1 0.7\nO: 0 : 1 : 1 0.7\n")
    m = read_pomdp(write(tmp_path, "o2.pomdp", fixed))
    t = dense_transition(m)
    np.testing.assert_allclose(t[0], 0.5)
    np.testing.assert_allclose(t[1], [[0.25, 0.75], [0.25, 0.75]])
    np.testing.assert_allclose(m.observation[0], [[0.3, 0.7], [0.3, 0.7]], atol=1e-7)
    np.testing.assert_allclose(m.observation[1], np.eye(2))
    np.testing.assert_allclose(m.reward, [[1, 1], [5, 5]])


def test_no_dense_transition_for_big_files(benchmarks_dir):
    m = read_pomdp(benchmarks_dir / "RockSample_5_7.pomdp")
    assert m.next_state.shape == (12, 3201, 1)       # [A, S, K], K = 1: RockSample is determ.
    assert m.observation.shape == (12, 3201, 2)


# ---------------------------------------------------------------------------------------------
# POMDPX: hand-written factored file against hand-computed arrays

FACTORED = """\
<?xml version="1.0" encoding="ISO-8859-1"?>
<pomdpx version="1.0" id="tiny">
<Description>two state variables, one fully observed</Description>
<Discount>0.9</Discount>
<Variable>
<StateVar vnamePrev="p0" vnameCurr="p1" fullyObs="true"><NumValues>2</NumValues></StateVar>
<StateVar vnamePrev="h0" vnameCurr="h1"><ValueEnum>a b c</ValueEnum></StateVar>
<ObsVar vname="o"><ValueEnum>lo hi</ValueEnum></ObsVar>
<ActionVar vname="act"><ValueEnum>stay move</ValueEnum></ActionVar>
<RewardVar vname="r1"/>
<RewardVar vname="r2"/>
</Variable>
<InitialStateBelief>
<CondProb><Var>p0</Var><Parent>null</Parent><Parameter type="TBL">
<Entry><Instance>-</Instance><ProbTable>1 0</ProbTable></Entry></Parameter></CondProb>
<CondProb><Var>h0</Var><Parent>null</Parent><Parameter type="TBL">
<Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter></CondProb>
</InitialStateBelief>
<StateTransitionFunction>
<CondProb><Var>p1</Var><Parent>act p0</Parent><Parameter type="TBL">
<Entry><Instance>stay - -</Instance><ProbTable>identity</ProbTable></Entry>
<Entry><Instance>move - -</Instance><ProbTable>0.2 0.8 0.7 0.3</ProbTable></Entry>
</Parameter></CondProb>
<CondProb><Var>h1</Var><Parent>act h0</Parent><Parameter type="TBL">
<Entry><Instance>* - -</Instance><ProbTable>identity</ProbTable></Entry>
<Entry><Instance>move c -</Instance><ProbTable>0.5 0.5 0.0</ProbTable></Entry>
</Parameter></CondProb>
</StateTransitionFunction>
<ObsFunction>
<CondProb><Var>o</Var><Parent>act p1 h1</Parent><Parameter type="TBL">
<Entry><Instance>* * * -</Instance><ProbTable>0.5 0.5</ProbTable></Entry>
<Entry><Instance>stay s1 - -</Instance><ProbTable>0.9 0.1 0.6 0.4 0.1 0.9</ProbTable></Entry>
</Parameter></CondProb>
</ObsFunction>
<RewardFunction>
<Func><Var>r1</Var><Parent>act</Parent><Parameter type="TBL">
<Entry><Instance>-</Instance><ValueTable>-1 -2</ValueTable></Entry></Parameter></Func>
<Func><Var>r2</Var><Parent>p0 h0</Parent><Parameter type="TBL">
<Entry><Instance>s1 *</Instance><ValueTable>10</ValueTable></Entry>
<Entry><Instance>s1 b</Instance><ValueTable>20</ValueTable></Entry>
</Parameter></Func>
</RewardFunction>
</pomdpx>
"""


def factored_reference():
    """Joint dense T [A, X*Y, X*Y], O [A, X*Y, O], R [A, X*Y] of FACTORED, by hand."""
    px = np.array([np.eye(2), [[0.2, 0.8], [0.7, 0.3]]])                # [a, x, x']
    py = np.array([np.eye(3), np.eye(3)])
    py[1, 2] = [0.5, 0.5, 0.0]                                           # [a, y, y']
    T = np.einsum("aij,akl->aikjl", px, py).reshape(2, 6, 6)
    O = np.full((2, 2, 3, 2), 0.5)
    O[0, 1] = [[0.9, 0.1], [0.6, 0.4], [0.1, 0.9]]
    R = np.zeros((2, 2, 3))
    R += np.array([-1.0, -2.0])[:, None, None]
    R[:, 1, :] += [10, 20, 10]
    return T, O.reshape(2, 6, 2), R.reshape(2, 6)


def test_factored_pomdpx_momdp(tmp_path):
    m = read_pomdpx(write(tmp_path, "f.pomdpx", FACTORED))
    assert isinstance(m, MOMDP)
    assert (m.num_x, m.num_y, m.num_actions, m.num_observations) == (2, 3, 2, 2)
    assert m.x_names == ("s0", "s1") and m.y_names == ("a", "b", "c")
    assert m.action_names == ("stay", "move") and m.observation_names == ("lo", "hi")
    T, O, R = factored_reference()
    f = to_flat(m)
    np.testing.assert_allclose(dense_transition(f), T, atol=1e-7)
    np.testing.assert_allclose(f.observation, O, atol=1e-7)
    np.testing.assert_allclose(f.reward, R, atol=1e-6)
    np.testing.assert_allclose(m.initial_x, [1, 0])
    np.testing.assert_allclose(m.initial_y[0], [1 / 3] * 3, atol=1e-7)
    assert m.num_successors == 4          # (move, x, c): 2 x' values times 2 y' values
    assert m.discount == pytest.approx(0.9)


def test_factored_pomdpx_without_observed_variable_is_flat(tmp_path):
    text = FACTORED.replace('fullyObs="true"', 'fullyObs="false"')
    m = read_pomdpx(write(tmp_path, "g.pomdpx", text))
    assert isinstance(m, POMDP) and m.num_states == 6
    T, O, R = factored_reference()
    np.testing.assert_allclose(dense_transition(m), T, atol=1e-7)
    np.testing.assert_allclose(m.observation, O, atol=1e-7)
    np.testing.assert_allclose(m.reward, R, atol=1e-6)
    np.testing.assert_allclose(m.initial_belief, [1 / 3] * 3 + [0] * 3, atol=1e-7)


def test_pomdpx_hidden_variable_conditioned_on_current_observed(tmp_path):
    """y' may depend on the new x' (SARSOP's MIXED_REPARAM case); reward on s' is expected."""
    text = FACTORED.replace(
        "<CondProb><Var>h1</Var><Parent>act h0</Parent><Parameter type=\"TBL\">\n"
        "<Entry><Instance>* - -</Instance><ProbTable>identity</ProbTable></Entry>\n"
        "<Entry><Instance>move c -</Instance><ProbTable>0.5 0.5 0.0</ProbTable></Entry>",
        "<CondProb><Var>h1</Var><Parent>h0 p1</Parent><Parameter type=\"TBL\">\n"
        "<Entry><Instance>- * -</Instance><ProbTable>identity</ProbTable></Entry>\n"
        "<Entry><Instance>a s1 -</Instance><ProbTable>0.0 1.0 0.0</ProbTable></Entry>")
    text = text.replace("<Func><Var>r2</Var><Parent>p0 h0</Parent>",
                        "<Func><Var>r2</Var><Parent>p1 h0</Parent>")
    m = read_pomdpx(write(tmp_path, "h.pomdpx", text))
    px = np.array([np.eye(2), [[0.2, 0.8], [0.7, 0.3]]])
    T = np.zeros((2, 2, 3, 2, 3))
    for a in range(2):
        for x in range(2):
            for y in range(3):
                for x1 in range(2):
                    y1 = 1 if (y == 0 and x1 == 1) else y
                    T[a, x, y, x1, y1] += px[a, x, x1]
    np.testing.assert_allclose(dense_transition(m), T.reshape(2, 6, 6), atol=1e-7)
    # r2 now on (x', y): 10/20/10 when x' = s1, weighted by p(x' = s1 | a, x)
    R = np.zeros((2, 2, 3)) + np.array([-1.0, -2.0])[:, None, None]
    for a in range(2):
        for x in range(2):
            R[a, x] += px[a, x, 1] * np.array([10, 20, 10])
    np.testing.assert_allclose(to_flat(m).reward, R.reshape(2, 6), atol=1e-5)


# ---------------------------------------------------------------------------------------------
# The shipped benchmarks: sizes, the two formats of one problem, round trips

SIZES = {  # ../shared/benchmarks/README.md: states / actions / observations
    "Tiger.pomdp": (2, 3, 2), "Tiger.pomdpx": (2, 3, 2),
    "Hallway.pomdp": (60, 5, 21), "Hallway.pomdpx": (60, 5, 21),
    "Hallway2.pomdp": (92, 5, 17), "Hallway2.pomdpx": (92, 5, 17),
    "TagAvoid.pomdp": (870, 5, 30), "TagAvoid.pomdpx": (870, 5, 30),
    "RockSample_4_4.pomdp": (257, 9, 2), "RockSample_5_5.pomdp": (801, 10, 2),
    "RockSample_7_8.pomdpx": (12800, 13, 2),
}
MOMDP_X = {"TagAvoid.pomdpx": 29, "RockSample_7_8.pomdpx": 50}


@pytest.mark.parametrize("name", sorted(SIZES))
def test_benchmark_sizes(benchmarks_dir, name):
    m = load_model(benchmarks_dir / name)
    assert (m.num_states, m.num_actions, m.num_observations) == SIZES[name]
    if name in MOMDP_X:
        assert isinstance(m, MOMDP) and m.num_x == MOMDP_X[name]
    else:
        assert isinstance(m, POMDP)
    assert m.discount == pytest.approx(0.95)


@pytest.mark.parametrize("problem", ["Tiger", "Hallway", "Hallway2"])
def test_pomdp_and_pomdpx_give_the_same_model(benchmarks_dir, problem):
    a = load_model(benchmarks_dir / f"{problem}.pomdp")
    b = load_model(benchmarks_dir / f"{problem}.pomdpx")
    assert_same_flat(a, b, tol=1e-6)
    assert a.action_names == b.action_names or not a.action_names


@pytest.mark.parametrize("name", ["Tiger.pomdp", "Hallway.pomdp", "TagAvoid.pomdp",
                                  "RockSample_4_4.pomdp", "Tiger.pomdpx", "Hallway.pomdpx",
                                  "TagAvoid.pomdpx", "RockSample_7_8.pomdpx"])
def test_round_trip_same_format(benchmarks_dir, tmp_path, name):
    a = load_model(benchmarks_dir / name)
    out = tmp_path / name
    save_model(a, out)
    b = load_model(out)
    assert type(a) is type(b)
    if isinstance(a, MOMDP):
        assert_same_momdp(a, b)
        assert a.x_names == b.x_names and a.y_names == b.y_names
    else:
        assert_same_flat(a, b)
        assert a.state_names == b.state_names
    assert a.action_names == b.action_names
    assert a.observation_names == b.observation_names
    # and the written file is a fixed point: writing it again gives the same text
    out2 = tmp_path / ("again_" + name)
    save_model(b, out2)
    assert out.read_text() == out2.read_text()


@pytest.mark.parametrize("name, target", [("Hallway.pomdp", ".pomdpx"),
                                          ("TagAvoid.pomdp", ".pomdpx"),
                                          ("Tiger.pomdpx", ".pomdp"),
                                          ("TagAvoid.pomdpx", ".pomdp")])
def test_convert_between_formats(benchmarks_dir, tmp_path, name, target):
    out = tmp_path / (name.split(".")[0] + "_conv" + target)
    a = convert(benchmarks_dir / name, out)
    b = load_model(out)
    assert_same_flat(a, b)
    if target == ".pomdpx" and isinstance(a, MOMDP):
        assert isinstance(b, MOMDP)


def test_tiny_factored_round_trip(tmp_path):
    a = read_pomdpx(write(tmp_path, "f.pomdpx", FACTORED))
    write_pomdpx(a, tmp_path / "f2.pomdpx")
    b = read_pomdpx(tmp_path / "f2.pomdpx")
    assert_same_momdp(a, b)
    write_pomdp(a, tmp_path / "f2.pomdp")
    assert_same_flat(a, read_pomdp(tmp_path / "f2.pomdp"))


def test_writer_from_constructed_momdp_with_stochastic_x_and_y_given_x(tmp_path):
    """A MOMDP whose y' depends on x' (not expressible as independent factors) round-trips."""
    rng = np.random.default_rng(3)
    A, X, Y, O = 2, 3, 2, 2
    joint = rng.dirichlet(np.ones(X * Y), size=(A, X, Y)).reshape(A, X, Y, X * Y)
    joint[joint < 0.1] = 0
    joint /= joint.sum(-1, keepdims=True)
    k = int((joint > 0).sum(-1).max())
    order = np.argsort(-joint, -1)[..., :k]
    prob = np.take_along_axis(joint, order, -1)
    m = make_momdp(order // Y, order % Y, prob, rng.dirichlet(np.ones(O), size=(A, X, Y)),
                   rng.normal(size=(A, X, Y)), np.array([0.5, 0.5, 0.0]),
                   rng.dirichlet(np.ones(Y), size=X), 0.9)
    write_pomdpx(m, tmp_path / "m.pomdpx")
    b = read_pomdpx(tmp_path / "m.pomdpx")
    assert_same_momdp(m, b, tol=1e-6)


@pytest.mark.parametrize("expand", [1, 1 << 20])
def test_pomdpx_sparse_cpt_path_matches_dense(benchmarks_dir, tmp_path, monkeypatch, expand):
    """A CPT too big for a dense table is read sparsely (as for a flat RockSample_7_8 written
    as POMDPX): force that path on small files and compare with the dense reading. expand=1
    stores every '*' block as a clear plus its non-zeros; 2^20 expands them with their zeros."""
    import avr.pomdp.io.pomdpx as px
    cases = [write(tmp_path, "f.pomdpx", FACTORED), benchmarks_dir / "Hallway.pomdpx",
             benchmarks_dir / "TagAvoid.pomdpx"]
    hallway = load_model(benchmarks_dir / "Hallway.pomdp")
    save_model(hallway, tmp_path / "hallway_flat.pomdpx")      # one y_1 | action y_0 CPT
    cases.append(tmp_path / "hallway_flat.pomdpx")
    dense = [load_model(c) for c in cases]
    monkeypatch.setattr(px, "_SPARSE_CPT", 8)
    monkeypatch.setattr(px, "_EXPAND", expand)
    for c, d in zip(cases, dense):
        sp = load_model(c)
        assert type(sp) is type(d)
        assert_same_flat(d, sp, tol=0)
    # and its row-sum errors still name the Entry's line
    bad = FACTORED.replace("0.2 0.8 0.7 0.3", "0.2 0.8 0.7 0.2")
    expect_error(write(tmp_path, "s.pomdpx", bad), line_of(bad, "0.2 0.8 0.7 0.2"), "sum to 0.9")


@pytest.mark.slow
def test_rocksample_7_8_converts_both_ways(benchmarks_dir, tmp_path):
    a = load_model(benchmarks_dir / "RockSample_7_8.pomdp")
    for ext in (".pomdp", ".pomdpx"):
        save_model(a, tmp_path / f"rs{ext}")
        t0 = time.process_time()
        b = load_model(tmp_path / f"rs{ext}")
        print(f"RockSample_7_8 re-read from {ext}: {time.process_time() - t0:.2f} s CPU")
        for k in ("next_state", "next_prob", "observation", "reward", "initial_belief"):
            np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)))


def sarsop_accepts(path):
    """Re-check a written .pomdpx against the rules of SARSOP's parser (APPL FactoredPomdp.cpp,
    Function.cpp, SparseTable.cpp), independently of our reader: every Entry expanded over its
    '*'/'-' tokens the way Function::fillTables does, duplicates resolved as convertForUse does
    (stable sort by value, the later of equal entries kept, zeros dropped), then
    checkNoMissingEntries (every parent configuration has an entry), the belief rows summing to
    1 (SARSOP exits otherwise), 'identity' only with one '-' among the parents and the last
    token '-', no 'uniform' outside the initial belief, and validateModel's DBN rules."""
    import itertools
    from lxml import etree
    root = etree.parse(str(path)).getroot()
    values, observed, curr, prev = {}, {}, set(), set()
    for v in root.find("Variable"):
        names = (v.findtext("ValueEnum") or "").split()
        if v.tag == "StateVar":
            for key in ("vnamePrev", "vnameCurr"):
                values[v.get(key)] = names
                observed[v.get(key)] = v.get("fullyObs", "false") == "true"
            curr.add(v.get("vnameCurr"))
            prev.add(v.get("vnamePrev"))
        elif v.tag in ("ObsVar", "ActionVar"):
            values[v.get("vname")] = names
        else:
            values[v.get("vname")] = ["rew"]
    for section in ("InitialStateBelief", "StateTransitionFunction", "ObsFunction"):
        for cp in root.find(section):
            var = cp.findtext("Var").strip()
            parents = cp.findtext("Parent").split()
            parents = [] if parents == ["null"] else parents
            axes = parents + [var]
            table = {}
            for k, entry in enumerate(cp.iter("Entry")):
                inst = entry.findtext("Instance").split()
                assert len(inst) == len(axes)
                raw = entry.findtext("ProbTable").strip().lower()
                assert raw != "uniform" or section == "InitialStateBelief"
                if raw == "identity":
                    assert inst[:-1].count("-") == 1 and inst[-1] == "-", inst
                    d = inst.index("-")
                    n = len(values[var])
                    assert len(values[axes[d]]) == n
                    probs = np.eye(n).ravel()          # over the two '-': (parent d, var)
                else:
                    probs = np.array(raw.split(), float)
                dash = [i for i, t in enumerate(inst) if t == "-"]
                assert probs.size == int(np.prod([len(values[axes[i]]) for i in dash]))
                probs = probs.reshape([len(values[axes[i]]) for i in dash])
                ranges = [range(len(values[a])) if t in ("*", "-") else [values[a].index(t)]
                          for a, t in zip(axes, inst)]
                for cell in itertools.product(*ranges):
                    table.setdefault(cell[:-1], {})[cell[-1]] = (k, probs[tuple(cell[i]
                                                                               for i in dash)])
            for combo in itertools.product(*[range(len(values[a])) for a in parents]):
                assert combo in table, f"{var}: no entry for {combo} (checkNoMissingEntries)"
                total = sum(p for _, p in table[combo].values())
                if section == "InitialStateBelief":
                    assert abs(total - 1) <= 1e-6, (var, combo, total)
                else:
                    assert abs(total - 1) <= 1e-5, (var, combo, total)
            if section == "StateTransitionFunction":
                for p in parents:
                    if p in curr:
                        assert not observed[var], f"observed {var} has current parent {p}"
                        assert observed[p], f"hidden {var} has hidden current parent {p}"
            if section == "ObsFunction":
                assert not any(p in prev for p in parents)
    return True


def test_written_pomdpx_follows_sarsop_parser_rules(benchmarks_dir, tmp_path):
    rng = np.random.default_rng(5)
    A, X, Y = 2, 3, 2
    joint = rng.dirichlet(np.ones(X * Y), size=(A, X, Y)).reshape(A, X, Y, X * Y)
    order = np.argsort(-joint, -1)
    y_on_x = make_momdp(order // Y, order % Y, np.take_along_axis(joint, order, -1),
                        rng.dirichlet(np.ones(2), size=(A, X, Y)), rng.normal(size=(A, X, Y)),
                        np.array([0.2, 0.8, 0.0]), rng.dirichlet(np.ones(Y), size=X), 0.9)
    models = [load_model(benchmarks_dir / "Tiger.pomdp"),
              load_model(benchmarks_dir / "Hallway.pomdp"),
              read_pomdpx(write(tmp_path, "f.pomdpx", FACTORED)), y_on_x]
    for k, m in enumerate(models):
        path = tmp_path / f"w{k}.pomdpx"
        write_pomdpx(m, path)
        assert sarsop_accepts(path)
        assert_same_flat(m, read_pomdpx(path), tol=1e-6)
    # the checker itself rejects what SARSOP rejects: a CPT row with no entry ...
    text = (tmp_path / "w2.pomdpx").read_text()
    first = text.index("<Entry><Instance>stay s0 * s0</Instance>")
    end = text.index("</Entry>", first) + len("</Entry>")
    (tmp_path / "bad.pomdpx").write_text(text[:first] + text[end:])
    with pytest.raises(AssertionError, match="checkNoMissingEntries"):
        sarsop_accepts(tmp_path / "bad.pomdpx")
    # ... and 'uniform' in a transition
    (tmp_path / "bad2.pomdpx").write_text(FACTORED.replace("<ProbTable>0.2 0.8 0.7 0.3",
                                                           "<ProbTable>uniform"))
    assert read_pomdpx(tmp_path / "bad2.pomdpx").num_x == 2     # we accept it, SARSOP doesn't
    with pytest.raises(AssertionError):
        sarsop_accepts(tmp_path / "bad2.pomdpx")


# ---------------------------------------------------------------------------------------------
# Malformed input: one line "FILE:LINE: message"

def test_error_bad_number(tmp_path):
    path = write(tmp_path, "bad.pomdp", TIGER.replace("0.85 0.15\n0.15 0.85",
                                                      "0.85 0.15\n0.15 0.8x5"))
    expect_error(path, line_of(TIGER, "0.15 0.85"), "'0.8x5' is not a number")
    lines = COUNTS_WILDCARDS_COST.replace("T: 1 : 2 : 0 0.4", "T: 1 : 2 : 0 0,4")
    expect_error(write(tmp_path, "bad2.pomdp", lines), 12, "'0,4' is not a number")


def test_error_unknown_names_and_out_of_range(tmp_path):
    path = write(tmp_path, "u.pomdp", TIGER.replace("R:open-left : tiger-right",
                                                    "R:open-left : tiger-middle"))
    expect_error(path, line_of(TIGER, "R:open-left : tiger-right"), "unknown state 'tiger-middle'")
    path = write(tmp_path, "u2.pomdp", TIGER.replace("T: open-right", "T: open-up"))
    expect_error(path, line_of(TIGER, "T: open-right"), "unknown action 'open-up'")
    path = write(tmp_path, "u3.pomdp", COUNTS_WILDCARDS_COST.replace("T: 1 : 2 : 2 0.6",
                                                                     "T: 1 : 3 : 2 0.6"))
    expect_error(path, 13, "state number 3 out of range [0, 3)")


def test_error_rows_not_summing_to_one(tmp_path):
    path = write(tmp_path, "r.pomdp", COUNTS_WILDCARDS_COST.replace("T: 1 : 2 : 2 0.6",
                                                                    "T: 1 : 2 : 2 0.5"))
    expect_error(path, 13, "sums to 0.9")
    path = write(tmp_path, "r2.pomdp", TIGER.replace("0.15 0.85\n", "0.15 0.95\n"))
    expect_error(path, line_of(TIGER, "O:listen"), "sums to 1.1")   # the statement's line
    path = write(tmp_path, "r3.pomdp", TIGER.replace("T:listen\nidentity", "T:listen\n"
                                                     "0.5 0.4\n0.0 1.0"))
    expect_error(path, line_of(TIGER, "T:listen"), "sums to 0.9")


def test_error_truncated_files(tmp_path):
    # cut inside the O: listen matrix
    text = TIGER[:TIGER.index("0.15 0.85")]
    expect_error(write(tmp_path, "t.pomdp", text), line_of(TIGER, "O:listen"),
                 "expected 4 numbers, got 2")
    # cut after the transitions: no O: rows for states that transitions reach
    text = TIGER[:TIGER.index("O:listen")]
    n_lines = text.count("\n")
    expect_error(write(tmp_path, "t2.pomdp", text), n_lines, "no O: entries")
    # cut inside the header
    text = TIGER[:TIGER.index("observations:")]
    expect_error(write(tmp_path, "t3.pomdp", text), text.count("\n"), "missing 'observations:'")


def test_error_pomdpx_broken_xml(tmp_path):
    text = FACTORED.replace("</CondProb>\n</StateTransitionFunction>",
                            "\n</StateTransitionFunction>")
    line = text[:text.index("</StateTransitionFunction>")].count("\n") + 1
    expect_error(write(tmp_path, "b.pomdpx", text), line, "broken XML")
    cut = FACTORED[:FACTORED.index("<ObsFunction>")]
    expect_error(write(tmp_path, "c.pomdpx", cut), cut.count("\n") + 1, "broken XML")


def test_error_pomdpx_content(tmp_path):
    bad = FACTORED.replace("<Instance>move c -</Instance>", "<Instance>move d -</Instance>")
    expect_error(write(tmp_path, "u.pomdpx", bad), line_of(bad, "move d -"),
                 "'d' is not a value of h0")
    bad = FACTORED.replace("0.2 0.8 0.7 0.3", "0.2 0.8 0.7 0.2")
    expect_error(write(tmp_path, "s.pomdpx", bad), line_of(bad, "0.2 0.8 0.7 0.2"),
                 "sum to 0.9")
    bad = FACTORED.replace("0.9 0.1 0.6 0.4", "0.9 0.1 0.6 x.4")
    expect_error(write(tmp_path, "n.pomdpx", bad), line_of(bad, "x.4"), "'x.4' is not a number")
    bad = FACTORED.replace("<Parent>act p1 h1</Parent>", "<Parent>act p1 h9</Parent>")
    expect_error(write(tmp_path, "p.pomdpx", bad), line_of(bad, "h9"), "unknown parent 'h9'")


def test_error_missing_file_names_it(tmp_path):
    path = str(tmp_path / "nope.pomdp")
    with pytest.raises(ParseError) as info:
        load_model(path)
    assert str(info.value).startswith(f"{path}:0: cannot read")


# ---------------------------------------------------------------------------------------------
# SARSOP .policy

SARSOP_POLICY = """\
<?xml version="1.0" encoding="ISO-8859-1"?>
<Policy version="0.1" type="value" model="Tiger.pomdp" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="policyx.xsd">
<AlphaVector vectorLength="2" numObsValue="1" numVectors="3">
<Vector action="0" obsValue="0">19.3711 19.3711 </Vector>
<Vector action="1" obsValue="0">-81.5975 28.4025 </Vector>
<SparseVector action="2" obsValue="0"><Entry>0 28.4025</Entry></SparseVector>
</AlphaVector> </Policy>
"""


def test_read_sarsop_policy(tmp_path):
    al = read_policy(write(tmp_path, "t.policy", SARSOP_POLICY))
    np.testing.assert_allclose(al.values, [[19.3711, 19.3711], [-81.5975, 28.4025],
                                           [28.4025, 0.0]], rtol=1e-6)
    np.testing.assert_array_equal(al.action, [0, 1, 2])
    np.testing.assert_array_equal(al.x, [0, 0, 0])


def test_policy_round_trip_and_sarsop_layout(tmp_path):
    rng = np.random.default_rng(1)
    al = AlphaVectors(values=rng.normal(size=(5, 4)).astype(np.float32) * 100,
                      action=np.array([0, 2, 1, 1, 0], np.int32),
                      x=np.array([1, 0, 2, 0, 1], np.int32))
    path = tmp_path / "p.policy"
    write_policy(al, path, model_name="m.pomdpx")
    lines = path.read_text().splitlines()
    assert lines[0] == '<?xml version="1.0" encoding="ISO-8859-1"?>'
    assert lines[1].startswith('<Policy version="0.1" type="value" model="m.pomdpx" ')
    assert lines[2] == '<AlphaVector vectorLength="4" numObsValue="3" numVectors="5">'
    # SARSOP's writer: grouped by obsValue, 'v ' per value then '</Vector>' (its reader scans
    # the numbers with fscanf and relies on the space before the closing tag)
    assert lines[3].startswith('<Vector action="2" obsValue="0">')
    assert all(ln.endswith(" </Vector>") for ln in lines[3:8])
    assert lines[8] == "</AlphaVector> </Policy>"
    back = read_policy(path)
    order = np.argsort(al.x, kind="stable")
    np.testing.assert_array_equal(back.values, al.values[order])
    np.testing.assert_array_equal(back.action, al.action[order])
    np.testing.assert_array_equal(back.x, al.x[order])


def test_policy_writer_checks_model(benchmarks_dir, tmp_path):
    m = load_model(benchmarks_dir / "TagAvoid.pomdpx")          # X = 29, Y = 30
    al = AlphaVectors(values=np.zeros((2, 30), np.float32), action=np.array([0, 4], np.int32),
                      x=np.array([0, 28], np.int32))
    write_policy(al, tmp_path / "ok.policy", m)
    assert 'numObsValue="29"' in (tmp_path / "ok.policy").read_text()
    with pytest.raises(ValueError, match="Y=30"):
        write_policy(AlphaVectors(values=np.zeros((1, 870), np.float32),
                                  action=np.zeros(1, np.int32), x=np.zeros(1, np.int32)),
                     tmp_path / "bad.policy", m)


def test_policy_errors(tmp_path):
    bad = SARSOP_POLICY.replace("-81.5975", "-81.5q75")
    expect_error(write(tmp_path, "a.policy", bad), 5, "'-81.5q75' is not a number", read_policy)
    bad = SARSOP_POLICY.replace("19.3711 19.3711 </Vector>", "19.3711 </Vector>")
    expect_error(write(tmp_path, "b.policy", bad), 4, "vector has 1 values, vectorLength is 2",
                 read_policy)
    cut = SARSOP_POLICY[:SARSOP_POLICY.index("<Vector action=\"1\"")]
    expect_error(write(tmp_path, "c.policy", cut), cut.count("\n") + 1, "broken XML", read_policy)
    bad = SARSOP_POLICY.replace('numVectors="3"', 'numVectors="4"')
    expect_error(write(tmp_path, "d.policy", bad), 3, "numVectors=4", read_policy)


# ---------------------------------------------------------------------------------------------
# Load times (docs/formats.md quotes them)

def _timed(path):
    t0, c0 = time.perf_counter(), time.process_time()
    m = load_model(path)
    return m, time.perf_counter() - t0, time.process_time() - c0


def test_rocksample_5_7_loads_fast(benchmarks_dir):
    m, wall, cpu = _timed(benchmarks_dir / "RockSample_5_7.pomdp")       # 4.4 MB
    assert m.num_states == 3201
    # ~0.3 s CPU on an idle core; generous for a loaded 2-core CI machine
    assert cpu < 5.0, f"RockSample_5_7.pomdp took {cpu:.2f} s CPU ({wall:.2f} s wall)"


@pytest.mark.slow
def test_rocksample_7_8_pomdp_loads_in_seconds(benchmarks_dir):
    m, wall, cpu = _timed(benchmarks_dir / "RockSample_7_8.pomdp")       # 18.9 MB
    print(f"RockSample_7_8.pomdp: {wall:.2f} s wall, {cpu:.2f} s CPU")
    assert (m.num_states, m.num_actions, m.num_observations) == (12545, 13, 2)
    assert m.next_state.shape == (13, 12545, 1)
    np.testing.assert_allclose(m.next_prob.sum(-1), 1, atol=1e-6)
    assert cpu < 10.0, f"{cpu:.2f} s CPU"       # SARSOP: ~85 s


@pytest.mark.slow
@pytest.mark.parametrize("name", ["Tiger.pomdpx", "Hallway.pomdpx", "Hallway2.pomdpx",
                                  "TagAvoid.pomdpx", "RockSample_7_8.pomdpx",
                                  "RockSample_11_11.pomdpx"])
def test_every_pomdpx_loads(benchmarks_dir, name):
    m, wall, cpu = _timed(benchmarks_dir / name)
    print(f"{name}: {wall:.2f} s wall, {cpu:.2f} s CPU")
    if name == "RockSample_11_11.pomdpx":
        # 11 x 11 robot cells plus the exit cell are observed, 2^11 rock qualities hidden
        assert isinstance(m, MOMDP) and (m.num_x, m.num_y, m.num_actions) == (122, 2048, 16)
    assert cpu < 20.0, f"{cpu:.2f} s CPU"       # SARSOP: ~37 s for RockSample_11_11


# ---------------------------------------------------------------------------------------------
# Names with spaces, format by content, rewards over observations, structured model errors

def test_pomdpx_names_with_spaces_are_taken_whole(tmp_path):
    """The POMDPX spec's RockSample example declares `<RewardVar vname="reward rover"/>`; SARSOP
    takes the name whole. Spaced names (also in Parent lists) give the same model."""
    spaced = (FACTORED.replace('vname="r1"', 'vname="reward rover"')
              .replace("<Var>r1</Var>", "<Var>reward rover</Var>")
              .replace('vnamePrev="p0"', 'vnamePrev="rover  pos 0"')
              .replace("<Var>p0</Var>", "<Var>rover pos 0</Var>")
              .replace("<Parent>act p0</Parent>", "<Parent>act rover pos 0</Parent>")
              .replace("<Parent>p0 h0</Parent>", "<Parent>rover pos 0 h0</Parent>"))
    assert spaced.count("rover") == 6
    m = read_pomdpx(write(tmp_path, "spaced.pomdpx", spaced))
    T, O, R = factored_reference()
    f = to_flat(m)
    np.testing.assert_allclose(dense_transition(f), T, atol=1e-7)
    np.testing.assert_allclose(f.observation, O, atol=1e-7)
    np.testing.assert_allclose(f.reward, R, atol=1e-6)
    bad = spaced.replace("<Var>reward rover</Var>", "<Var>reward rover2</Var>")
    expect_error(write(tmp_path, "bad.pomdpx", bad), line_of(bad, "<Var>reward rover2"),
                 "must name one variable")


def test_pomdpx_reward_over_observation_is_expected_over_every_successor(tmp_path):
    """A reward Func over (action, observation) only: R(a, s) = sum_s' T sum_o O R(a, o), over
    every successor (the Cassandra reader once used the first successor only)."""
    text = FACTORED.replace(
        "<Func><Var>r2</Var><Parent>p0 h0</Parent>",
        "<Func><Var>r2</Var><Parent>act o</Parent>").replace(
        "<Entry><Instance>s1 *</Instance><ValueTable>10</ValueTable></Entry>\n"
        "<Entry><Instance>s1 b</Instance><ValueTable>20</ValueTable></Entry>",
        "<Entry><Instance>* hi</Instance><ValueTable>10</ValueTable></Entry>\n"
        "<Entry><Instance>move lo</Instance><ValueTable>-4</ValueTable></Entry>")
    m = to_flat(read_pomdpx(write(tmp_path, "ro.pomdpx", text)))
    T, O, _ = factored_reference()
    r_ao = np.array([[0.0, 10.0], [-4.0, 10.0]])                       # [a, o]
    want = np.array([-1.0, -2.0])[:, None] + np.einsum("ast,ato,ao->as", T, O, r_ao)
    np.testing.assert_allclose(m.reward, want, atol=1e-5)


def test_format_told_by_content(tmp_path):
    from avr.pomdp.io import model_format
    xml_named_pomdp = write(tmp_path, "f.pomdp", FACTORED)
    cassandra_named_pomdpx = write(tmp_path, "t.pomdpx", TIGER)
    bom = tmp_path / "bom.txt"
    bom.write_bytes(b"\xef\xbb\xbf" + TIGER.encode())
    assert model_format(xml_named_pomdp) == ".pomdpx"
    assert model_format(cassandra_named_pomdpx) == ".pomdp"
    assert isinstance(load_model(xml_named_pomdp), MOMDP)
    assert_same_flat(load_model(cassandra_named_pomdpx), read_pomdp(write(tmp_path, "t.pomdp",
                                                                          TIGER)), tol=0)
    assert model_format(bom) == ".pomdp"
    long_header = write(tmp_path, "long.dat", "#" * 70_000 + "\n" + TIGER)
    assert model_format(long_header) == ".pomdp"
    junk = write(tmp_path, "junk.pomdp", "\n\nthis is no model\n")
    expect_error(junk, 3, "unknown model format")
    expect_error(write(tmp_path, "c.pomdpx", "# only\n#  comments\n"), 1, "only comments")
    expect_error(write(tmp_path, "oneline.pomdp", "#" * 30), 1, "only comments")


def test_single_line_file_with_trailing_comment(tmp_path):
    """No newline at all and a '#': the comment runs to the end of the data."""
    expect_error(write(tmp_path, "d.pomdp", "discount: 0.9 # and nothing else"), 1,
                 "missing 'states:'")


def test_model_error_fields_name_array_index_and_value():
    from avr.pomdp.model import ModelError, make_pomdp
    t = np.full((2, 3, 3), 1 / 3)
    o = np.full((2, 3, 2), 0.5)
    o[1, 2] = [0.5, 0.7]
    with pytest.raises(ModelError) as info:
        make_pomdp(transition=t, observation=o, reward=np.zeros((2, 3)), source="m.pomdp")
    err = info.value
    assert (err.array, err.index, err.value) == ("observation", (1, 0, 2), pytest.approx(1.2))
    assert err.axes[0] == "action" and err.axes[2] == "state'"
    assert str(err).startswith("m.pomdp: ") and err.detail in str(err)
    t[0, 1] = [0.2, 0.2, 0.2]
    with pytest.raises(ModelError) as info:
        make_pomdp(transition=t, observation=np.full((2, 3, 2), 0.5), reward=np.zeros((2, 3)))
    assert (info.value.array, info.value.index) == ("transition", (0, 0, 1))
    r = np.zeros((2, 3))
    r[1, 1] = np.nan
    with pytest.raises(ModelError) as info:
        make_pomdp(transition=np.full((2, 3, 3), 1 / 3), observation=np.full((2, 3, 2), 0.5),
                   reward=r)
    assert (info.value.array, info.value.index) == ("reward", (1, 0, 1))


def test_model_error_line_lookup():
    from avr.pomdp.io.common import model_error_line
    from avr.pomdp.model import ModelError
    lines = {"reward": np.array([[[4, 5, 0]], [[6, 7, 8]]]), "discount": 2}
    err = ModelError("x", array="reward", index=(1, 0, 2))
    assert model_error_line(err, lines, 99) == 8
    assert model_error_line(ModelError("x", array="reward", index=(0, 0, 2)), lines, 99) == 99
    assert model_error_line(ModelError("x", array="discount"), lines, 99) == 2
    assert model_error_line(ModelError("x", array="observation", index=(0,)), lines, 99) == 99


def test_reward_beyond_float32_names_the_line_that_set_it(tmp_path):
    text = TIGER + "R: open-left : tiger-right : * : * 1e39\nR: listen : * : * : * -2\n"
    path = write(tmp_path, "big.pomdp", text)
    expect_error(path, line_of(text, "1e39"), "does not fit float32")
    # POMDPX: two Funcs that each fit but sum beyond float32 -> the RewardFunction's line.
    big = FACTORED.replace("<ValueTable>-1 -2</ValueTable>", "<ValueTable>3e38 3e38</ValueTable>")
    big = big.replace("<ValueTable>10</ValueTable>", "<ValueTable>3e38</ValueTable>")
    expect_error(write(tmp_path, "big.pomdpx", big), line_of(big, "<RewardFunction>"),
                 "does not fit float32")
