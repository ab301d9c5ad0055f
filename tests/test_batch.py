"""Batched PBVI (avr.pomdp.batch) against closed forms, SARSOP's Tiger value and a NumPy loop."""
import jax
import numpy as np
import pytest

from avr.pomdp import batch
from avr.pomdp.io import load_model
from avr.pomdp.model import ModelError

TIGER = "avr/data/Tiger.pomdp"
GAMMA = 0.95


def test_tiger_variant_equals_the_shipped_file():
    ref = batch.make_dense(load_model(TIGER))
    var = batch.tiger_variant()
    for name in ("transition", "observation", "reward", "initial"):
        np.testing.assert_allclose(getattr(var, name), getattr(ref, name), atol=1e-7, err_msg=name)
    assert float(var.discount) == pytest.approx(float(ref.discount))


def test_backup_matches_numpy_loop():
    m = batch.tiger_variant(accuracy=0.7)
    rng = np.random.default_rng(0)
    alphas = rng.normal(size=(5, 2)).astype(np.float32) * 10
    beliefs = rng.dirichlet(np.ones(2), size=4).astype(np.float32)
    T, O, R = (np.asarray(m.transition, np.float64), np.asarray(m.observation, np.float64),
               np.asarray(m.reward, np.float64))
    want = np.zeros_like(beliefs, dtype=np.float64)
    for bi, b in enumerate(beliefs):
        best_q, best_v = None, -np.inf
        for a in range(3):
            q = R[a].copy()
            for o in range(2):
                cands = [GAMMA * T[a] @ (O[a, :, o] * al) for al in alphas]
                q += max(cands, key=lambda g: b @ g)
            if b @ q > best_v:
                best_v, best_q = b @ q, q
        want[bi] = best_q
    got = batch.backup(m, jax.numpy.asarray(alphas), jax.numpy.asarray(beliefs))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-4)


def test_batch_equals_one_by_one_and_closed_forms():
    accs = [0.5, 0.85, 1.0, 0.7]
    models = batch.stack_models([batch.tiger_variant(accuracy=a) for a in accs])
    key = jax.random.key(3)
    values, alphas = batch.solve_batch(models, key, num_beliefs=48, iters=300)
    assert values.shape == (4,) and alphas.shape == (4, 48, 2)
    keys = jax.random.split(key, 4)
    for i, a in enumerate(accs):
        v1, _ = batch.solve_one(batch.tiger_variant(accuracy=a), keys[i], num_beliefs=48, iters=300)
        assert float(values[i]) == pytest.approx(float(v1), abs=1e-4)
    # accuracy 0.5: listening tells nothing; always listening (-1 per step) beats opening (-45).
    assert float(values[0]) == pytest.approx(-1.0 / (1 - GAMMA), abs=1e-2)
    # accuracy 1: listen once, open the right door, reset: V = (-1 + 10 g) / (1 - g^2).
    assert float(values[2]) == pytest.approx((-1 + 10 * GAMMA) / (1 - GAMMA ** 2), abs=1e-2)
    # the standard Tiger: SARSOP's converged value 19.3711 (../shared/benchmarks/README.md);
    # a lower bound, so at most SARSOP's upper bound 19.3721.
    assert 19.30 <= float(values[1]) <= 19.3721 + 1e-3
    # more accurate sensors are worth more
    assert float(values[0]) < float(values[3]) < float(values[1]) < float(values[2])


def test_stack_models_names_the_mismatch():
    small = batch.tiger_variant()
    other = batch.DenseModel(transition=np.ones((2, 3, 3)) / 3, observation=np.ones((2, 3, 2)) / 2,
                             reward=np.zeros((2, 3)), initial=np.ones(3) / 3, discount=0.9)
    with pytest.raises(ModelError, match="variant 1"):
        batch.stack_models([small, other])
    with pytest.raises(ModelError, match="accuracy"):
        batch.tiger_variant(accuracy=1.5)
