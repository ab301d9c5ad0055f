"""solve_batch (avr.pomdp.solver.batch): vmap(step) over stacked variants inside one jitted loop.

References: exact value iteration with incremental pruning (`test_solver.exact_vi`, LP-pruned
alpha vectors, |V* - V_H| <= gamma^H max|R| / (1 - gamma)) on every variant; the unsharded run
for the sharded one."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from avr.pomdp.solver import batch
from avr.pomdp.solver.batch import solve_batch
from avr.pomdp.model import ModelError, make_momdp, make_pomdp
from avr.pomdp.solver import SolverConfig, bounds_at_start, init, step
from test_solver import exact_vi, momdp_as_pomdp, random_momdp, random_pomdp, vi_error

REPO = Path(__file__).resolve().parents[1]
# Small capacities and few trials keep the compiled program small (the test runs on 2 cores).
CFG = SolverConfig(trials=4, depth=16)
CAP = (256, 512)


def pomdp_variants():
    """One random structure; variants differ in rewards (sign and offset), observation
    accuracy and discount."""
    base = random_pomdp(7, s=3, a=2, o=2, discount=0.7, sparsity=0.0)
    t = np.zeros((2, 3, 3))
    for a in range(2):
        for s in range(3):
            np.add.at(t[a, s], np.asarray(base.next_state)[a, s], np.asarray(base.next_prob)[a, s])
    out = []
    for scale, offset, sharp, gamma in [(1.0, 0.0, 1.0, 0.7), (-1.0, 3.0, 2.0, 0.6),
                                        (2.0, -10.0, 0.5, 0.75)]:
        z = np.asarray(base.observation, np.float64) ** sharp
        z /= z.sum(-1, keepdims=True)
        r = scale * np.asarray(base.reward, np.float64) + offset
        out.append(make_pomdp(t, z, r, gamma, np.asarray(base.initial_belief)))
    return out


def test_batched_bounds_bracket_exact_value_iteration():
    models = pomdp_variants()
    res = solve_batch(models, CFG, jax.random.key(0), steps=40, capacity=CAP)
    assert len(res.alphas) == 3
    for m, lo, up, al in zip(models, res.lower, res.upper, res.alphas):
        h = 40
        exact = float(np.max(exact_vi(m, h) @ np.asarray(m.initial_belief)))
        err = vi_error(m, h) + 1e-4
        assert lo <= exact + err and up >= exact - err, (lo, exact, up)
        assert up - lo < 0.05 * max(1.0, abs(exact))          # and they have converged
        # the exported vectors carry actions and are the lower bound at b0
        assert al.values.shape[1] == m.num_states and al.action.shape == (al.num_vectors,)
        assert np.isclose((np.asarray(al.values) @ np.asarray(m.initial_belief)).max(), lo,
                          atol=1e-3 * max(1.0, abs(lo)))


@pytest.mark.slow
def test_batched_momdp_variants_bracket_exact_value():
    """MOMDP variants (rewards and discount differ) against exact VI of the flat equivalent."""
    base = random_momdp(5)
    models = [base.replace(reward=np.asarray(base.reward) * s + o, discount=g)
              for s, o, g in [(1.0, 0.0, 0.7), (0.5, -2.0, 0.65)]]
    models = [make_momdp(m.next_x, m.next_y, m.next_prob, m.observation, m.reward, m.initial_x,
                         m.initial_y, float(np.asarray(m.discount))) for m in models]
    res = solve_batch(models, CFG, jax.random.key(1), steps=40, capacity=CAP)
    for m, lo, up, al in zip(models, res.lower, res.upper, res.alphas):
        flat = momdp_as_pomdp(m)
        h = 40
        exact = float(np.max(exact_vi(flat, h) @ np.asarray(flat.initial_belief)))
        err = vi_error(flat, h) + 1e-4
        assert lo <= exact + err and up >= exact - err, (lo, exact, up)
        assert up - lo < 0.05 * max(1.0, abs(exact))
        assert set(np.asarray(al.x).tolist()) <= {0, 1}


def _variant(tree, axes, i):
    """Variant i of a stacked tree (axes: `batch_axes`, or None: every leaf is stacked)."""
    if axes is None:
        return jax.tree_util.tree_map(lambda a: a[i], tree)
    return jax.tree_util.tree_map(lambda a, ax: a if ax is None else a[i], tree, axes)


@pytest.mark.parametrize("kind", [pytest.param("pomdp", marks=pytest.mark.slow), "momdp"])
def test_drive_is_solver_step_per_variant(kind):
    """`drive` (the trial loop outside the vmap, each variant starting its next round when its
    last one ends, finished variants masked) gives each variant exactly what `solver.step`
    gives it alone, round after round. Reference: `step` on the variant alone (its own
    while_loop), with round r's key fold_in(base[i], r); buffers large enough not to fill."""
    if kind == "pomdp":
        models = pomdp_variants()
    else:
        base = random_momdp(5)
        models = [make_momdp(base.next_x, base.next_y, base.next_prob, base.observation,
                             np.asarray(base.reward) * sc + of, base.initial_x, base.initial_y, g)
                  for sc, of, g in [(1.0, 0.0, 0.7), (0.5, -2.0, 0.65), (2.0, 1.0, 0.8)]]
    momdps, _ = batch.reduce_batch(models, CFG)
    pm = batch.prepare_batch(momdps)
    axes = batch.batch_axes(pm)
    blind, corner = batch.batched_bounds(pm, axes)
    m_n, rounds, cap = len(models), 4, (1024, 2048)
    states = jax.vmap(lambda p, b, c: init(p, CFG, blind=b, corner=c, capacity=cap),
                      in_axes=(axes, 0, 0))(pm, blind, corner)
    base_keys = jax.random.split(jax.random.key(3), m_n)
    got, lower, upper, done = jax.jit(batch.drive, static_argnames=("config", "capacity"))(
        pm, states, base_keys, rounds, np.float32(-1.0), config=CFG, capacity=cap)
    assert done.tolist() == [rounds] * m_n
    step_jit = jax.jit(step, static_argnames="config")
    bounds_jit = jax.jit(bounds_at_start, static_argnames="config")
    for i in range(m_n):
        pm_i, ref = _variant(pm, axes, i), _variant(states, None, i)
        for r in range(rounds):
            ref, _ = step_jit(pm_i, ref, jax.random.fold_in(base_keys[i], r), config=CFG)
        g = _variant(got, None, i)
        n, u = int(g.num_lower), int(g.num_upper)
        assert n == int(ref.num_lower) > 0
        assert u == int(ref.num_upper)
        np.testing.assert_allclose(g.lower_values[:n], ref.lower_values[:n], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(g.lower_action[:n], ref.lower_action[:n])
        np.testing.assert_array_equal(g.lower_children[:n], ref.lower_children[:n])
        np.testing.assert_allclose(g.upper_values[:u], ref.upper_values[:u], rtol=1e-5, atol=1e-5)
        for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(ref)):
            assert np.shape(a) == np.shape(b)
        if hasattr(ref, "depth_limit"):
            assert int(g.depth_limit) == int(ref.depth_limit)
        lo, up = bounds_jit(pm_i, ref, config=CFG)
        np.testing.assert_allclose([lower[i], upper[i]], [lo, up], rtol=1e-5, atol=1e-5)


def test_stops_early_when_every_gap_closes():
    """With a loose precision the loop ends before `steps` (rounds < steps) and every gap is
    within it; with precision 0 (no open gap is within it; a negative precision is refused) a
    variant runs every round unless its bounds meet exactly (two of these do, in 4 and 5 rounds)."""
    models = pomdp_variants()
    loose = solve_batch(models, CFG, jax.random.key(0), steps=200, capacity=CAP, precision=0.05)
    assert np.all(loose.rounds < 200)
    assert np.all(loose.upper - loose.lower <= 0.05 + 1e-6)
    tight = solve_batch(models, CFG, jax.random.key(0), steps=6, capacity=CAP, precision=0.0)
    gap = tight.upper - tight.lower
    assert np.all((tight.rounds == 6) | ((tight.rounds < 6) & (gap <= 0))), (tight.rounds, gap)
    assert np.any(tight.rounds == 6), tight.rounds


def test_rejects_variants_of_different_structure():
    a = random_pomdp(1)
    b = random_pomdp(2, s=4)
    with pytest.raises(ModelError, match="differ"):
        solve_batch([a, b], CFG, steps=1, capacity=CAP)


SHARD_SCRIPT = """
import json, sys, jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
sys.path.insert(0, sys.argv[2])
from test_batch import pomdp_variants, CFG, CAP
from avr.pomdp.solver.batch import solve_batch
assert len(jax.devices()) == 4
models = pomdp_variants() + pomdp_variants()[:1]
out = {}
for shard in (False, True):
    r = solve_batch(models, CFG, jax.random.key(0), steps=8, capacity=CAP, shard=shard)
    out[str(shard)] = [r.lower.tolist(), r.upper.tolist(), [a.num_vectors for a in r.alphas]]
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_over_four_host_devices_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SHARD_SCRIPT, str(REPO / ".cache" / "jax"),
                           str(REPO / "tests")], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    plain, sharded = out["False"], out["True"]
    np.testing.assert_allclose(sharded[0], plain[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(sharded[1], plain[1], rtol=1e-5, atol=1e-5)
    assert sharded[2] == plain[2]


def test_depth_limit_doubles_and_saturates():
    """The batched rounds double the trial depth limit after each round as solver.step does,
    saturating: a plain 2 * limit wrapped int32 to 0 after ~26 rounds (every trial then stopped
    at the root and the lower bound stalled)."""
    import jax.numpy as jnp
    limit = jnp.int32(32)
    seen = []
    for _ in range(40):
        limit = batch.doubled_limit(limit)
        seen.append(int(limit))
    assert seen[:3] == [64, 128, 256] and min(seen) > 0 and seen[-1] == 1 << 30


@pytest.mark.slow
def test_budget_that_cannot_fill_needs_no_compaction():
    """With the default capacity sized from the round budget, nothing can fill, so the program
    leaves the in-graph compaction out; it gives exactly what the program with compaction gives
    (which never fires there). Also: the default capacity does fit the budget."""
    import jax.numpy as jnp
    models = pomdp_variants()
    momdps, _ = batch.reduce_batch(models, CFG)
    pm = batch.prepare_batch(momdps)
    a_n, x_n, y_n = pm.reward.shape[-3:]
    steps = 5
    cap = batch.default_capacity(CFG, y_n, a_n, x_n, steps)
    assert batch._fits(cap, CFG, a_n, x_n, steps)
    assert not batch._fits(CAP, CFG, a_n, x_n, 40)
    blind, corner = batch.batched_bounds(pm, batch.batch_axes(pm))
    m_n = len(models)       # _run takes each variant's budget: precision [M], steps [M]
    args = (pm, blind, corner, jax.random.key(2), jnp.full(m_n, -1.0, jnp.float32),
            jnp.full(m_n, steps, jnp.int32))
    with_c = batch._run(*args, config=CFG, capacity=cap, compaction=True)
    without = batch._run(*args, config=CFG, capacity=cap, compaction=False)
    assert without[3].tolist() == with_c[3].tolist() == [steps] * len(models)
    for a, b in zip(jax.tree_util.tree_leaves(with_c), jax.tree_util.tree_leaves(without)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_budget_too_long_to_fit_gets_the_buffers_solve_starts_with():
    """A budget whose every possible insertion cannot fit max_vectors / max_points gets, per
    variant, the buffers `solve` starts with (`state.capacities` -> `buffer_capacity`), not
    room for four rounds:
    256 VPR variants at 512 rounds of 4 trials of depth 32 (docs/performance.md, 23 Dec) got
    (1024, 2048), compaction then cut every owner to its newest 56 points, and the upper bound
    stalled at gap 3.66 where `solve` reached 0.5. Shapes of that task: A = 10, X = 18, Y = 4."""
    from avr.pomdp.solver.state import buffer_capacity
    cfg = SolverConfig(trials=4, depth=32)
    a_n, x_n, y_n = 10, 18, 4
    cap = batch.default_capacity(cfg, y_n, a_n, x_n, steps=512)
    assert not batch._fits(cap, cfg, a_n, x_n, 512)          # compaction stays in the program
    assert cap == buffer_capacity(cfg, a_n, x_n, y_n, cfg.trials * cfg.depth) == (
        cfg.max_vectors, cfg.max_points)
    # a budget that fits keeps its exact room (no compaction needed)
    small = batch.default_capacity(cfg, y_n, a_n, x_n, steps=8)
    assert batch._fits(small, cfg, a_n, x_n, 8) and small[0] < cap[0]


def test_trial_slots_equal_the_unpadded_solve_and_share_one_program():
    """trials = 2 run in a program of 4 trial slots (2 masked off) give the same bounds, rounds
    and policies as the 2-slot program; a trials = 4 call then reuses that program."""
    models = pomdp_variants()
    cfg2 = SolverConfig(trials=2, depth=16)
    plain = solve_batch(models, cfg2, jax.random.key(3), steps=12, capacity=CAP)
    padded = solve_batch(models, cfg2, jax.random.key(3), steps=12, capacity=CAP, trial_slots=4)
    np.testing.assert_array_equal(plain.lower, padded.lower)
    np.testing.assert_array_equal(plain.upper, padded.upper)
    np.testing.assert_array_equal(plain.rounds, padded.rounds)
    for a, b in zip(plain.alphas, padded.alphas):
        np.testing.assert_array_equal(np.asarray(a.values), np.asarray(b.values))
        np.testing.assert_array_equal(np.asarray(a.action), np.asarray(b.action))
    stored = batch._COMPILED.stored
    full = solve_batch(models, SolverConfig(trials=4, depth=16), jax.random.key(3), steps=12,
                       capacity=CAP, trial_slots=4)
    assert batch._COMPILED.stored == stored and full.compile_s < 0.5   # no new program
    assert np.all(full.lower <= full.upper + 1e-5)
