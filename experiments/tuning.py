"""Tuning two cost weights by gradient against a grid, timed in the same run: the shared driver
of experiments/diff_tuning.py (paper 1's (C_b, C_l)) and experiments/diff_tuning_aor.py (paper
2's (lambda1, lambda2)).

    result = multistart_adam(objective, starts, steps=..., rate=..., final_rate=..., lower=0)
    grid = grid_search(objective, axis_0, axis_1)

`objective` maps a point [2] to a scalar to MAXIMISE (pass minus a cost). Both searches jit
their programs once and time a second call of the same program (compile reported apart).
"""
from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class AdamResult(NamedTuple):
    best_point: np.ndarray      # [2]  the best point seen over all starts and steps
    best_value: float
    trace: np.ndarray           # [T + 1, K, 3]  per step and start: point (2), value
    seconds: float              # the run (compiled program, second call)
    compile_seconds: float      # first call minus second call


class GridResult(NamedTuple):
    best_point: np.ndarray      # [2]
    best_value: float
    values: np.ndarray          # [N0, N1]
    seconds: float
    compile_seconds: float


def step_sizes(rate, final_rate, steps: int) -> np.ndarray:
    """Geometric decay from `rate` (step 0) to `final_rate` (the last step), per coordinate
    (scalars or [2]). -> [T, 2]"""
    rate = np.broadcast_to(np.asarray(rate, np.float64), (2,))
    final_rate = np.broadcast_to(np.asarray(final_rate, np.float64), (2,))
    frac = (np.arange(steps) / max(steps - 1, 1))[:, None]
    return rate * (final_rate / rate) ** frac


def multistart_adam(objective, starts, *, steps: int, rate, final_rate,
                    lower=None, upper=None, vmap_starts: bool = False) -> AdamResult:
    """Adam ascent (beta 0.9, 0.999) from each of K starts [K, 2], the step size (per coordinate:
    scalars or [2]) decaying geometrically from rate to final_rate, each point projected on
    [lower, upper]; the best value seen (including after the last step). One compiled program runs all T steps (lax.scan) of all
    starts: one after another (lax.map; on this 2-core CPU a vmapped batch of 5 costs more than 5
    single runs) or together (vmap_starts)."""
    starts = jnp.asarray(starts)
    sizes = jnp.asarray(step_sizes(rate, final_rate, steps), starts.dtype)
    value_and_grad = jax.value_and_grad(objective)
    lo = -jnp.inf if lower is None else jnp.asarray(lower, starts.dtype)
    hi = jnp.inf if upper is None else jnp.asarray(upper, starts.dtype)

    def one(point):
        """point [2] -> trace [T + 1, 3] (point, value before each step; then the last)."""
        def step(carry, xs):
            p, m, v = carry
            size, i = xs
            value, g = value_and_grad(p)
            m = 0.9 * m + 0.1 * g
            v = 0.999 * v + 0.001 * g * g
            m_hat, v_hat = m / (1 - 0.9 ** i), v / (1 - 0.999 ** i)
            p_next = jnp.clip(p + size * m_hat / (jnp.sqrt(v_hat) + 1e-8), lo, hi)
            return (p_next, m, v), jnp.concatenate([p, value[None]])
        zeros = jnp.zeros_like(point)
        (last, _, _), trace = jax.lax.scan(
            step, (point, zeros, zeros), (sizes, jnp.arange(1, steps + 1, dtype=point.dtype)))
        final = jnp.concatenate([last, objective(last)[None]])
        return jnp.concatenate([trace, final[None]], axis=0)

    run = jax.vmap(one) if vmap_starts else (lambda pts: jax.lax.map(one, pts))
    fn = jax.jit(lambda pts: jnp.swapaxes(run(pts), 0, 1))                        # [T + 1, K, 3]
    t0 = time.perf_counter()
    jax.block_until_ready(fn(starts))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    trace = np.asarray(fn(starts))
    seconds = time.perf_counter() - t0
    flat = trace.reshape(-1, 3)
    k = int(np.nanargmax(flat[:, 2]))
    return AdamResult(best_point=flat[k, :2], best_value=float(flat[k, 2]), trace=trace,
                      seconds=seconds, compile_seconds=first - seconds)


def grid_search(objective, axis_0, axis_1, batch_size=None) -> GridResult:
    """objective over the grid axis_0 x axis_1 (lax.map in batches of len(axis_1)); the max."""
    a, b = np.meshgrid(np.asarray(axis_0), np.asarray(axis_1), indexing="ij")
    points = jnp.asarray(np.stack([a.ravel(), b.ravel()], 1))
    fn = jax.jit(lambda pts: jax.lax.map(objective, pts,
                                         batch_size=batch_size or len(axis_1)))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(points))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    values = np.asarray(fn(points))
    seconds = time.perf_counter() - t0
    k = int(np.argmax(values))
    return GridResult(best_point=np.asarray(points[k]), best_value=float(values[k]),
                      values=values.reshape(a.shape), seconds=seconds,
                      compile_seconds=first - seconds)


def quadrant_centres(box_0, box_1) -> np.ndarray:
    """The centres of the four quadrants of the box [lo_0, hi_0] x [lo_1, hi_1]. [4, 2]"""
    c0 = box_0[0] + (box_0[1] - box_0[0]) * np.array([0.25, 0.75])
    c1 = box_1[0] + (box_1[1] - box_1[0]) * np.array([0.25, 0.75])
    return np.array([[u, v] for u in c0 for v in c1])


def criterion(adam: AdamResult, grid: GridResult, spacing) -> dict:
    """The issue's test: does the gradient reach the grid's best objective (value >= the grid's
    best) or land within one grid spacing of the grid's best point (each coordinate), in less
    time? Also how far it is, in grid steps and in objective."""
    steps = np.abs(adam.best_point - grid.best_point) / np.asarray(spacing, np.float64)
    return dict(value_gap=grid.best_value - adam.best_value,
                grid_steps=steps.tolist(),
                reaches=bool(adam.best_value >= grid.best_value or np.all(steps <= 1.0)),
                faster=bool(adam.seconds < grid.seconds),
                time_ratio=grid.seconds / adam.seconds)
