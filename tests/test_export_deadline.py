"""The export after an anytime solve keeps the time limit: the optional compaction stops at a
deadline (owners not reached keep all their vectors, same values), and the flat expansion of a
block MOMDP's vectors is one block at a time.

References: the uncompacted export (`compact_export=False`) and a per-vector NumPy loop of the
flat expansion (block entries from the owner's vector, R_min / (1 - gamma) elsewhere)."""
from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np
import pytest

from avr.pomdp import solver as S
from avr.pomdp.bounds import prepare
from avr.pomdp.io import load_model
from avr.pomdp.model import AlphaVectors
from avr.pomdp.solver.reduce import reduce_model, to_flat_vectors


@pytest.fixture(scope="module")
def rs44(benchmarks_dir):
    return load_model(benchmarks_dir / "RockSample_4_4.pomdp")


@pytest.fixture(scope="module")
def rs44_state(rs44):
    """RockSample(4,4) as its block MOMDP after 4 rounds (17 owners, several vectors each)."""
    model = rs44
    cfg = S.SolverConfig(trials=4)
    momdp, red = reduce_model(model, cfg)
    pm = prepare(momdp)
    cfg = S.resolve(cfg, float(np.asarray(pm.discount)), pm.shape[2])
    st = S.init(pm, cfg, capacity=(2048, 2048))
    step = jax.jit(S.step, static_argnames="config")
    key = jax.random.key(0)
    for _ in range(4):
        key, sub = jax.random.split(key)
        st, _ = step(pm, st, sub, config=cfg)
    return model, red, pm, cfg, st


def test_compaction_past_its_deadline_keeps_every_vector(rs44_state):
    _, _, pm, cfg, st = rs44_state
    on = dataclasses.replace(cfg, compact_export=True)
    full = S.prune.export(pm, st, dataclasses.replace(cfg, compact_export=False))
    late = S.prune.export(pm, st, on, until=time.perf_counter() - 1.0)     # already past
    small = S.prune.export(pm, st, on, until=None)
    assert full.num_vectors == int(st.num_lower)
    assert late.num_vectors == full.num_vectors                  # nothing dropped after the deadline
    np.testing.assert_array_equal(late.values, full.values)
    np.testing.assert_array_equal(late.x, full.x)
    assert small.num_vectors < full.num_vectors                  # in time, the compaction runs
    # the compacted set has the full set's value at every owner's initial belief
    init_y = np.asarray(pm.initial_y)
    for x in np.unique(full.x):
        v_full = (full.values[full.x == x] @ init_y[x]).max()
        v_small = (small.values[small.x == x] @ init_y[x]).max()
        assert np.isclose(v_small, v_full, atol=1e-5), x


def _flat_reference(alphas, red, reward, discount):
    block, index, s_n = red.flat_map
    floor = float(np.min(reward)) / (1.0 - discount)
    out = np.full((alphas.num_vectors, s_n), floor, np.float32)
    for i in range(alphas.num_vectors):
        for s in range(s_n):
            if block[s] == alphas.x[i]:
                out[i, s] = alphas.values[i, index[s]]
    return out


def test_flat_expansion_matches_a_per_vector_loop(rs44_state):
    model, red, pm, cfg, st = rs44_state
    assert red.flat_map is not None
    alphas = S.prune.export(pm, st, dataclasses.replace(cfg, compact_export=False))
    reward, gamma = np.asarray(pm.reward), float(np.asarray(pm.discount))
    ref = _flat_reference(alphas, red, reward, gamma)
    flat = to_flat_vectors(alphas, dataclasses.replace(red, root=None), reward, gamma)
    np.testing.assert_array_equal(flat.values, ref)
    assert flat.values.shape == (alphas.num_vectors, model.num_states)


def test_solve_gives_the_export_a_deadline_within_the_limit(monkeypatch, rs44):
    """`solve` hands the compaction a deadline no later than timeout + 5 % (or half a second
    after the loop, when the rounds already ran past it)."""
    seen = []
    real = S.anytime.export

    def spy(pm, st, config, until=None):
        seen.append((until, time.perf_counter()))
        return real(pm, st, config, until=until)

    monkeypatch.setattr(S.anytime, "export", spy)
    t0 = time.perf_counter()
    res = S.solve(rs44, timeout=20.0, precision=1e-9)
    (until, called), = seen
    assert until is not None
    assert until <= max(t0 + 1.05 * 20.0, called + 0.5) + 0.01, (until - t0, called - t0)
    assert res.lower <= res.upper
