"""The solver's functional API: config as a static argument, pure step under jit and vmap,
compact export, the time limit and long horizons.

References: a NumPy rollout of the exported vectors' greedy policy (same value before and after
compaction), exact value iteration (`test_solver.exact_vi`) for the long-horizon case."""
from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avr.pomdp import solver as S
from avr.pomdp.bounds import prepare
from avr.pomdp.model import make_pomdp
from test_solver import tiger


def _setup(model, config=S.SolverConfig()):
    pm = prepare(model)
    config = S.resolve(config, float(np.asarray(pm.discount)), pm.shape[2])
    return pm, config, S.init(pm, config, capacity=(1024, 1024))


def test_config_is_frozen_hashable_and_validated():
    cfg = S.SolverConfig()
    assert hash(cfg) == hash(S.SolverConfig())
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.explore = 0.0
    with pytest.raises(ValueError, match="kappa"):
        S.SolverConfig(kappa=-1.0)


@pytest.mark.slow
def test_jit_and_vmap_of_step_agree_with_single_steps():
    """vmap(step) over two keys gives, per key, what jit(step) gives for that key."""
    pm, cfg, st = _setup(tiger())
    keys = jax.random.split(jax.random.key(3), 2)
    step = jax.jit(S.step, static_argnames="config")
    singles = [step(pm, st, k, config=cfg) for k in keys]
    stacked = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), st)
    vm = jax.jit(jax.vmap(lambda s, k: S.step(pm, s, k, cfg)))(stacked, keys)
    for i, (s1, info1) in enumerate(singles):
        assert int(info1.num_lower) > int(st.num_lower)            # the round stored vectors
        assert int(vm[1].num_lower[i]) == int(info1.num_lower)
        np.testing.assert_allclose(np.asarray(vm[0].lower_values[i]), np.asarray(s1.lower_values),
                                   rtol=1e-5, atol=1e-5)
    lo, up = S.bounds_at_start(pm, singles[0][0], cfg)
    assert float(lo) <= float(up)
    assert float(lo) > float(S.bounds_at_start(pm, st, cfg)[0])   # one round improved it


def test_trial_depth_limit_starts_at_first_depth_and_doubles_without_overflow():
    """Round k's trials stop at first_depth * 2^k (capped by the static depth); the limit
    saturates instead of wrapping around int32 (a wrapped limit stops every trial at depth 1)."""
    model = corridor()
    cfg = S.SolverConfig(first_depth=4, depth=64, trials=2)
    pm, cfg, st = _setup(model, cfg)
    assert cfg.depth == 64 and int(st.depth_limit) == 4
    step = jax.jit(S.step, static_argnames="config")
    key = jax.random.key(0)
    depths = []
    for _ in range(3):
        key, sub = jax.random.split(key)
        st, info = step(pm, st, sub, config=cfg)
        depths.append(int(info.depth))
    # The corridor's doors are far: the first trials run to their limit of 4, 8, 16.
    assert depths == [4, 8, 16], depths
    assert int(st.depth_limit) == 32
    big = st.replace(depth_limit=jnp.asarray(1 << 30, jnp.int32))
    big, info = step(pm, big, key, config=cfg)
    assert int(big.depth_limit) == 1 << 30 and int(info.depth) > 16


@pytest.mark.slow
def test_changing_a_config_field_changes_the_round():
    """No silent ignore: trials and explore are read from the config argument, not module state."""
    pm, cfg, st = _setup(tiger())
    key = jax.random.key(0)
    step = jax.jit(S.step, static_argnames="config")
    base = step(pm, st, key, config=cfg)[1]
    fewer = step(pm, st, key, config=dataclasses.replace(cfg, trials=1))[1]
    assert int(fewer.num_lower) < int(base.num_lower)
    # explore 0: every trial retraces the upper-bound greedy path, so the batch stores fewer
    # distinct vectors than with exploration at 1.0
    greedy = step(pm, st, key, config=dataclasses.replace(cfg, explore=0.0))[1]
    wild = step(pm, st, key, config=dataclasses.replace(cfg, explore=1.0))[1]
    assert int(greedy.num_lower) != int(wild.num_lower)


def test_second_solve_with_the_same_config_compiles_nothing():
    model = tiger()
    S.solve(model, timeout=120, precision=10.0)           # warm (gap 10 after one round)
    before = S.anytime._COMPILED.stored
    S.solve(model, timeout=120, precision=10.0, seed=1)
    assert S.anytime._COMPILED.stored == before
    S.solve(model, S.SolverConfig(explore=0.0), timeout=120, precision=10.0)
    assert S.anytime._COMPILED.stored == before + 1                # a changed field: its own program


def _greedy_return(model, alphas, episodes=4000, horizon=120, seed=0):
    """NumPy rollouts of the greedy policy of flat vectors (mean discounted return)."""
    rng = np.random.default_rng(seed)
    t = np.zeros((model.num_actions, model.num_states, model.num_states))
    ns, p = np.asarray(model.next_state), np.asarray(model.next_prob, np.float64)
    for a in range(model.num_actions):
        for s in range(model.num_states):
            np.add.at(t[a, s], ns[a, s], p[a, s])
    z = np.asarray(model.observation, np.float64)
    r = np.asarray(model.reward, np.float64)
    vals, acts = np.asarray(alphas.values, np.float64), np.asarray(alphas.action)
    gamma = float(np.asarray(model.discount))
    b0 = np.asarray(model.initial_belief, np.float64)
    total = np.zeros(episodes)
    s = rng.choice(model.num_states, size=episodes, p=b0)
    b = np.tile(b0, (episodes, 1))
    for k in range(horizon):
        a = acts[np.argmax(b @ vals.T, 1)]
        total += gamma ** k * r[a, s]
        cum = np.cumsum(t[a, s], 1)
        s2 = np.minimum((rng.random(episodes)[:, None] > cum).sum(1), model.num_states - 1)
        cz = np.cumsum(z[a, s2], 1)
        o = np.minimum((rng.random(episodes)[:, None] > cz).sum(1), z.shape[-1] - 1)
        b = np.einsum("es,est->et", b, t[a]) * z[a, :, o]
        b /= b.sum(1, keepdims=True)
        s = s2
    return total.mean(), 1.96 * total.std() / np.sqrt(episodes)


def test_compact_export_keeps_the_policy_value():
    """Tiger: SARSOP writes 5 vectors. The compacted export (witness vectors closed under their
    children) is within 5x of that, keeps the bound at b0, and its greedy policy simulates to
    the value of the full set and to the lower bound (`simulate`, 20,000 episodes)."""
    from avr.pomdp.simulate import simulate
    model = tiger()
    full = S.solve(model, S.SolverConfig(compact_export=False), timeout=60, precision=1e-2)
    small = S.solve(model, S.SolverConfig(compact_export=True), timeout=60, precision=1e-2)
    assert small.num_alpha <= 25 < full.num_alpha
    b0 = np.asarray(model.initial_belief)
    assert np.isclose((np.asarray(small.alphas.values) @ b0).max(), small.lower, atol=1e-4)
    v_full, ci_full = _greedy_return(model, full.alphas)
    v_small, ci_small = _greedy_return(model, small.alphas)   # same seed: same random numbers
    assert abs(v_full - v_small) <= ci_full + ci_small
    assert abs(v_small - small.lower) <= 2 * ci_small + 0.05
    sim = simulate(model, small.alphas, jax.random.key(5), episodes=20_000, horizon=400)
    assert sim["ci_low"] - 0.05 <= small.lower, (sim, small.lower)   # not above the bound ...
    assert sim["ci_high"] >= small.lower - 0.05, (sim, small.lower)  # ... and earns it


def _random_dense(s_n=5, a_n=3, o_n=3, seed=4, discount=0.9):
    rng = np.random.default_rng(seed)
    t = rng.random((a_n, s_n, s_n)) ** 3
    t /= t.sum(-1, keepdims=True)
    z = rng.random((a_n, s_n, o_n)) ** 3
    z /= z.sum(-1, keepdims=True)
    r = rng.normal(size=(a_n, s_n))
    return make_pomdp(t, z, r, discount, np.full(s_n, 1.0 / s_n)), (t, z, r, discount)


def _check_closed_backup(vals, acts, kids, ref, rng):
    """NumPy oracle of the closure property: every child index is a kept vector, and at random
    beliefs b every kept vector satisfies alpha . b <= R_a . b + gamma sum_o max_G G . tau_o(b),
    tau_o(b)(s') = sum_s b(s) T(a, s, s') O(a, s', o) (so the greedy policy earns the bound)."""
    t, z, r, gamma = ref
    n = len(acts)
    assert kids.shape[0] == n and np.all((kids >= -1) & (kids < n))
    beliefs = rng.dirichlet(np.ones(t.shape[1]) * 0.5, size=200)              # [B, S]
    v = vals.astype(np.float64)
    for i in range(n):
        a = acts[i]
        tau = np.einsum("bs,st,to->bot", beliefs, t[a], z[a])               # [B, O, S']
        rhs = beliefs @ r[a] + gamma * np.max(tau @ v.T, -1).sum(-1)        # [B]
        scale = 1e-4 * (1 + np.abs(v).max())
        assert np.all(beliefs @ v[i] <= rhs + scale), (i, np.max(beliefs @ v[i] - rhs))


@pytest.mark.slow
def test_compaction_keeps_the_set_closed_under_children():
    """A small random model after a few rounds: in-graph `compact` and the host export prune
    vectors, but every kept vector's children are kept (their values unchanged under the new
    numbering) and the one-step backup inequality holds at random beliefs."""
    model, ref = _random_dense()
    pm, cfg, st = _setup(model, S.SolverConfig(trials=4))
    step = jax.jit(S.step, static_argnames="config")
    key = jax.random.key(0)
    for _ in range(6):
        key, sub = jax.random.split(key)
        st, _ = step(pm, st, sub, config=cfg)
    n = int(st.num_lower)
    vals0, kids0 = np.asarray(st.lower_values)[:n], np.asarray(st.lower_children)[:n]
    assert np.any(kids0 >= 0)                                  # the backups recorded children
    rng = np.random.default_rng(0)
    _check_closed_backup(vals0, np.asarray(st.lower_action)[:n], kids0, ref, rng)

    small = S.compact(st, cfg)
    m = int(small.num_lower)
    assert m < n                                                # something was pruned
    vals, kids = np.asarray(small.lower_values)[:m], np.asarray(small.lower_children)[:m]
    # each kept vector is an old one; its children are the old children, renumbered
    old = np.array([np.nonzero(np.all(vals0 == v, -1))[0][0] for v in vals])
    has = kids >= 0
    np.testing.assert_array_equal(has, kids0[old] >= 0)
    np.testing.assert_array_equal(vals[np.where(has, kids, 0)][has], vals0[kids0[old]][has])
    _check_closed_backup(vals, np.asarray(small.lower_action)[:m], kids, ref, rng)

    lv, _, la, lo, lc = S.prune.export_vectors(pm, st, dataclasses.replace(cfg, compact_export=True))
    assert len(la) < n
    _check_closed_backup(lv, la, lc, ref, rng)


def random_sparse(s_n, a_n=4, o_n=6, k=3, seed=0, discount=0.95):
    rng = np.random.default_rng(seed)
    ns = rng.integers(0, s_n, (a_n, s_n, k)).astype(np.int32)
    p = rng.random((a_n, s_n, k)) + 0.1
    p /= p.sum(-1, keepdims=True)
    z = rng.random((a_n, s_n, o_n)) ** 4
    z /= z.sum(-1, keepdims=True)
    r = rng.normal(size=(a_n, s_n))
    return make_pomdp(None, z, r, discount, np.full(s_n, 1.0 / s_n), next_state=ns, next_prob=p)


@pytest.mark.parametrize("timeout", [8.0])
def test_time_limit_holds_on_a_large_problem(timeout):
    """10,000 states: setup (blind, QMDP / FIB), compilation and the first round are bounded
    by the deadline; the bounds returned are valid (lower <= upper)."""
    model = random_sparse(10_000)
    t0 = time.perf_counter()
    res = S.solve(model, timeout=timeout, compile_grace=0.0)   # the strict limit
    wall = time.perf_counter() - t0
    # "timeout + 10% plus load": the host stages (block search, index tables, buffers) cannot
    # be interrupted and slow down in proportion to the machine's load (a shared 2-core VM)
    slack = 1.0 + 0.5 * os.getloadavg()[0]
    assert res.time_s <= 1.1 * timeout + slack, (res.time_s, slack)
    assert wall <= 1.1 * timeout + slack
    assert res.lower <= res.upper
    assert np.isfinite(res.lower) and np.isfinite(res.upper)


def test_compile_grace_runs_a_round_past_a_short_timeout():
    """A timeout shorter than the first compilation: with the default grace the solve still
    compiles and runs one round (its bounds are better than the setup's), then stops; with
    compile_grace=0 it returns at the deadline. Each model has a shape no other test compiles."""
    graced = S.solve(random_sparse(13, seed=3), timeout=0.05, compile_grace=120.0)
    assert len(graced.history) >= 2                    # the setup record, then one round
    assert graced.history[-1]["upper"] - graced.history[-1]["lower"] < \
        graced.history[0]["upper"] - graced.history[0]["lower"]
    assert graced.lower <= graced.upper
    strict = S.solve(random_sparse(14, seed=4), timeout=0.05, compile_grace=0.0)
    assert len(strict.history) == 1                    # no round: compiling overran
    assert strict.time_s <= 1.1 * 0.05 + 1.0 + 0.5 * os.getloadavg()[0]
    assert strict.lower <= strict.upper


def corridor(n=100, discount=0.999):
    """A long-horizon information problem: walk n cells (forward -0.01) to a pair of doors, one
    hidden bit says which door pays (+10, the other -100); `sense` (-0.1) reveals the bit;
    opening before the doors costs -1 and does nothing; after a door the episode sits in an
    absorbing state. States (cell, bit) and one absorbing state; observations none / bit 0 /
    bit 1. Reaching the doors takes n + 2 steps: more than the old fixed trial depth of 64."""
    s_n = 2 * (n + 1) + 1
    done = s_n - 1
    sid = lambda c, b: 2 * c + b
    t = np.zeros((4, s_n, s_n))
    z = np.zeros((4, s_n, 3))
    z[:, :, 0] = 1.0
    r = np.zeros((4, s_n))
    for c in range(n + 1):
        for b in range(2):
            s = sid(c, b)
            t[0, s, sid(min(c + 1, n), b)] = 1.0
            t[1, s, s] = 1.0
            r[0, s], r[1, s] = -0.01, -0.1
            for a, good in ((2, 0), (3, 1)):
                if c == n:
                    t[a, s, done] = 1.0
                    r[a, s] = 10.0 if b == good else -100.0
                else:
                    t[a, s, s] = 1.0
                    r[a, s] = -1.0
    t[:, done, done] = 1.0
    for c in range(n + 1):                           # sensing shows the bit of the end state
        for b in range(2):
            z[1, sid(c, b)] = 0.0
            z[1, sid(c, b), 1 + b] = 1.0
    b0 = np.zeros(s_n)
    b0[[sid(0, 0), sid(0, 1)]] = 0.5
    return make_pomdp(t, z, r, discount, b0)


def corridor_value(n=100, discount=0.999, iters=40000):
    """V*(b0) by value iteration on the corridor's belief MDP (NumPy): beliefs are (cell,
    knowledge in {unknown, bit 0, bit 1}) plus the absorbing state, and the cell is known."""
    v = np.zeros((n + 1, 3))
    for _ in range(iters):
        fwd = -0.01 + discount * v[np.minimum(np.arange(n + 1) + 1, n)]
        sense = -0.1 + discount * np.stack([0.5 * (v[:, 1] + v[:, 2]), v[:, 1], v[:, 2]], 1)
        doors = np.full((n + 1, 3, 2), -1.0) + discount * v[:, :, None]
        doors[n] = [[-45.0, -45.0], [10.0, -100.0], [-100.0, 10.0]]   # then 0 forever
        new = np.maximum(np.maximum(fwd, sense), doors.max(-1))
        if np.max(np.abs(new - v)) < 1e-9:
            break
        v = new
    return float(v[0, 0])


LONG_TOL = 1e-4


def test_long_horizon_lower_bound_reaches_exact_value():
    """Discount 0.999: with the trial depth taken from the discount (SARSOP's gap criterion
    stops each trial), the lower bound reaches V*(b0) of the belief-MDP value iteration, and so
    does the upper bound (the gap closes below the precision)."""
    model = corridor()
    exact = corridor_value()
    assert 6.0 < exact < 8.0
    assert S.trial_depth(S.SolverConfig(), 0.999) > 1000
    res = S.solve(model, timeout=60, precision=0.05)
    # Until 25 Dec the lower bound stopped 1.06% short (7.911 of 7.996) and the upper 1.2% above:
    # the blind and FIB bounds of the absorbing state after the doors had not converged in their
    # iteration budget (-0.094 and +0.096 instead of 0, one step away from every final reward).
    # Rows that an action keeps in place are now solved exactly (tests/test_bounds_absorbing.py).
    tol = LONG_TOL * abs(exact)
    assert res.lower <= exact + 1e-3 and res.upper >= exact - 1e-3
    assert res.lower >= exact - tol, (res.lower, exact)
    assert res.upper - res.lower <= 0.05


class _VirtualClock:
    """time.perf_counter plus a virtual offset: each executed round adds `per_depth` seconds per
    unit of its depth limit, so that rounds whose limit doubles take twice as long (as on a GPU,
    where a deep round of a large model takes tens of seconds) without the test waiting for them."""

    def __init__(self, per_depth: float):
        self.per_depth, self.offset, self.limits = per_depth, 0.0, []

    def perf_counter(self) -> float:
        return time.perf_counter() + self.offset

    def wrap(self, exe):
        def run(pm, st, key):
            limit = int(st.depth_limit)            # read first: the round donates its state
            out = exe(pm, st, key)
            jax.block_until_ready(out)
            self.limits.append(limit)
            self.offset += self.per_depth * limit
            return out
        return run


class _WrappingCache(dict):
    def __init__(self, clock):
        super().__init__()
        self.clock = clock

    def __getitem__(self, sig):
        return self.clock.wrap(dict.__getitem__(self, sig))


def test_time_guard_allows_for_the_doubled_depth_limit(monkeypatch):
    """Rounds whose depth limit doubles take twice as long as the last one: the guard must skip a
    round that would end past the timeout by that estimate. Round times 100 s, then 200 s
    (virtual) and a 250-s timeout: the second round, from ~100 s, would end at ~300 s; a guard
    that estimates it by the first round's 100 s runs it. (Virtual rounds this long leave room
    for up to ~50 s of real setup and compilation on a loaded machine: with 10-s rounds and a
    25-s timeout, 15 s of compilation alone pushed round 1 past the timeout and the test could
    not see the bug.) (Regression: the first round's deadline once overwrote
    the depth limit, so the doubling after round 1 was never predicted)."""
    clock = _VirtualClock(per_depth=100.0 / 32)     # first_depth 32 -> 100 s
    fake_time = type("T", (), {"perf_counter": staticmethod(clock.perf_counter)})
    monkeypatch.setattr(S.anytime, "time", fake_time)
    monkeypatch.setattr(S.anytime, "_COMPILED", _WrappingCache(clock))
    model = tiger()
    model = model.replace(discount=np.float32(0.999))   # depth ~3000: the limit keeps doubling
    cfg = S.SolverConfig(first_depth=32)
    res = S.solve(model, cfg, timeout=250.0, precision=1e-9, compile_grace=0.0)
    assert clock.limits[:1] == [32], clock.limits
    assert res.history[-1]["upper"] - res.history[-1]["lower"] > 1e-9   # still open: not the stop
    assert res.time_s <= 1.1 * 250.0, (res.time_s, clock.limits)
    assert clock.limits == [32], clock.limits                # the 200-s round was skipped
    # with room for it, the next round runs at twice the limit (the guard is not simply shut)
    clock2 = _VirtualClock(per_depth=100.0 / 32)
    monkeypatch.setattr(S.anytime, "time", type("T", (), {"perf_counter": staticmethod(clock2.perf_counter)}))
    monkeypatch.setattr(S.anytime, "_COMPILED", _WrappingCache(clock2))
    res2 = S.solve(model, cfg, timeout=350.0, precision=1e-9, compile_grace=0.0)
    assert clock2.limits == [32, 64], clock2.limits
    assert res2.time_s <= 1.1 * 350.0, (res2.time_s, clock2.limits)


def _dots_without_highest(hlo: str) -> list:
    """The dot instructions of an HLO text that do not ask for full f32 products."""
    return [line.strip()[:120] for line in hlo.splitlines()
            if " dot(" in line and "operand_precision={highest,highest}" not in line]


def test_rounds_compiled_in_worker_threads_keep_full_f32_products(monkeypatch):
    """`solve` compiles its round in a worker thread (to keep the deadline); JAX's config
    contexts are thread-local, so the round once compiled without `default_matmul_precision
    ("highest")` and ran in TF32 on a GPU (Tiger's lower bound stalled at 19.286 against the
    optimum 19.371 on an H100/H200, where one trial per round converged). Every dot of the
    compiled round and of solve_fixed's graph must ask for highest precision."""
    from avr.pomdp.solver.setup import before_deadline
    with jax.default_matmul_precision("highest"):
        seen = before_deadline(time.perf_counter() + 60, lambda: jax.config.jax_default_matmul_precision)
    assert seen == "highest"
    cache = {}
    monkeypatch.setattr(S.anytime, "_COMPILED", cache)
    S.solve(tiger(), timeout=30.0, precision=1e-3)
    assert cache, "no round was compiled"
    for exe in cache.values():
        hlo = exe.as_text()
        assert " dot(" in hlo
        assert _dots_without_highest(hlo) == []
    pm = prepare(tiger())
    cfg = S.fixed_config(trials=2, depth=None, discount=0.95, y_n=pm.shape[2])
    run = jax.jit(lambda p, k: S.solve_fixed(p, k, cfg, steps=2,
                                             capacity=S.fixed_capacity(cfg, pm.shape[0], pm.shape[1]),
                                             bound_iters=8)[1])
    hlo = run.lower(pm, jax.random.key(0)).compile().as_text()
    assert " dot(" in hlo
    assert _dots_without_highest(hlo) == []


def test_program_cache_drops_the_least_recently_used_past_its_size():
    """The drivers' compiled-program caches are bounded (an unbounded one held every program of
    the test run until the process passed vm.max_map_count and a compile aborted it)."""
    from avr.pomdp.solver.setup import ProgramCache
    cache = ProgramCache(maxsize=3)
    for sig in "abc":
        cache[sig] = sig.upper()
    assert cache["a"] == "A"                  # 'a' used last: 'b' is now the oldest
    cache["d"] = "D"
    assert list(cache) == ["c", "a", "d"] and "b" not in cache and cache.get("b") is None
    assert cache.get("c") == "C" and list(cache) == ["a", "d", "c"]
    assert cache.stored == 4 and len(cache) == 3
    assert isinstance(S.anytime._COMPILED, ProgramCache)
    assert isinstance(S.batch._COMPILED, ProgramCache)
    S.anytime._COMPILED["x"] = 1
    S.clear_compiled()
    assert len(S.anytime._COMPILED) == 0
