"""solve_batch (avr.pomdp.batch): vmap(step) over stacked variants inside one jitted loop.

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

from avr.pomdp.batch import solve_batch
from avr.pomdp.model import ModelError, make_momdp, make_pomdp
from avr.pomdp.solver import SolverConfig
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
from avr.pomdp.batch import solve_batch
assert len(jax.devices()) == 4
models = pomdp_variants() + pomdp_variants()[:1]
out = {}
for shard in (False, True):
    r = solve_batch(models, CFG, jax.random.key(0), steps=8, capacity=CAP, shard=shard)
    out[str(shard)] = [r.lower.tolist(), r.upper.tolist(), [a.num_vectors for a in r.alphas]]
print(json.dumps(out))
"""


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
