"""Exported programs kept across processes (avr/pomdp/solver/aot.py): a loaded program computes
exactly what the traced one does, a stale or corrupt entry is never used, and the cache stays off
where JAX's own is off.

Reference: the same function under plain `jax.jit` (bit-for-bit outputs)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from avr.pomdp.solver import aot


@struct.dataclass
class Box:
    values: jax.Array          # [N]
    count: jax.Array           # []
    scale: float = struct.field(pytree_node=False, default=1.0)


def noisy_update(box: Box, key, *, steps: int):
    """A pytree dataclass, a typed PRNG key, a while loop and a static argument: the kinds of
    argument the solver's round takes."""
    def body(c):
        i, v, k = c
        k, sub = jax.random.split(k)
        return i + 1, v * box.scale + jax.random.normal(sub, v.shape), k
    _, v, k = jax.lax.while_loop(lambda c: c[0] < steps, body, (0, box.values, key))
    return box.replace(values=v, count=box.count + steps), jax.random.key_data(k).sum()


@pytest.fixture
def cache(tmp_path):
    """The export cache on in tmp_path (JAX's persistent cache left without a folder, so no XLA
    executable is written: only the exported modules)."""
    jax.config.update("jax_enable_compilation_cache", True)
    aot.set_export_cache(tmp_path)
    aot.EVENTS.clear()
    yield tmp_path
    aot.set_export_cache(None)
    jax.config.update("jax_enable_compilation_cache", False)


def _args(n=5, seed=0):
    box = Box(values=jnp.arange(n, dtype=jnp.float32), count=jnp.int32(3), scale=0.5)
    return box, jax.random.key(seed)


def _same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_loaded_program_equals_the_traced_one(cache):
    args = _args()
    ref = jax.jit(noisy_update, static_argnames=("steps",))(*args, steps=4)
    first = aot.compile_program("toy", noisy_update, args, static=dict(steps=4))
    second = aot.compile_program("toy", noisy_update, args, static=dict(steps=4))
    assert [e for _, e in aot.EVENTS] == ["exported", "loaded"]
    assert len(list(cache.glob("toy-*.exported"))) == 1
    _same(first(*args), ref)
    _same(second(*args), ref)
    # the output keeps its static metadata (the tree structure is stored, not guessed)
    assert second(*args)[0].scale == 0.5


def test_other_shapes_statics_or_source_get_their_own_entry(cache, monkeypatch):
    args = _args()
    aot.compile_program("toy", noisy_update, args, static=dict(steps=4))
    aot.compile_program("toy", noisy_update, args, static=dict(steps=5))      # static
    aot.compile_program("toy", noisy_update, _args(n=6), static=dict(steps=4))  # shape
    monkeypatch.setattr(aot, "_SOURCE_DIGEST", "an edited avr/pomdp")
    out = aot.compile_program("toy", noisy_update, args, static=dict(steps=4))  # source
    assert [e for _, e in aot.EVENTS] == ["exported"] * 4
    assert len(list(cache.glob("toy-*.exported"))) == 4
    _same(out(*args), jax.jit(noisy_update, static_argnames=("steps",))(*args, steps=4))


def test_a_corrupt_entry_falls_back_to_jit(cache):
    args = _args()
    aot.compile_program("toy", noisy_update, args, static=dict(steps=3))
    (path,) = cache.glob("toy-*.exported")
    path.write_bytes(b"not a module")
    run = aot.compile_program("toy", noisy_update, args, static=dict(steps=3))
    assert aot.EVENTS[-1] == ("toy", "jit")
    _same(run(*args), jax.jit(noisy_update, static_argnames=("steps",))(*args, steps=3))


def test_off_without_a_folder_or_with_jax_cache_off(tmp_path):
    aot.EVENTS.clear()
    aot.set_export_cache(tmp_path)
    try:
        jax.config.update("jax_enable_compilation_cache", False)   # the suite's setting
        aot.compile_program("toy", noisy_update, _args(), static=dict(steps=2))
    finally:
        aot.set_export_cache(None)
    aot.compile_program("toy", noisy_update, _args(), static=dict(steps=2))
    assert [e for _, e in aot.EVENTS] == ["jit", "jit"]
    assert not list(tmp_path.iterdir())


def test_called_with_another_structure_is_refused(cache):
    run = aot.compile_program("toy", noisy_update, _args(), static=dict(steps=2))
    with pytest.raises(TypeError, match="toy: called with another argument structure"):
        run(_args()[0].values, _args()[1])


def test_solver_round_loaded_from_the_cache_gives_the_same_solve(cache):
    """`solve` on Tiger with the export cache: its round is exported on the first solve and
    loaded by the second (a fresh process would do the same: the in-process program cache is
    emptied); both give the bounds and vectors of a solve without it, bit for bit."""
    from avr.pomdp.solver import clear_compiled, solve
    from test_solver import tiger
    model = tiger(0.95)
    aot.set_export_cache(None)
    clear_compiled()
    ref = solve(model, timeout=120, precision=1e-2)
    aot.set_export_cache(cache)
    aot.EVENTS.clear()
    runs = []
    for _ in range(2):
        clear_compiled()
        runs.append(solve(model, timeout=120, precision=1e-2))
    events = [e for name, e in aot.EVENTS if name == "step"]
    assert events == ["exported", "loaded"], aot.EVENTS
    for res in runs:
        assert (res.lower, res.upper) == (ref.lower, ref.upper)
        np.testing.assert_array_equal(np.asarray(res.alphas.values), np.asarray(ref.alphas.values))
