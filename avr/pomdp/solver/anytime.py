"""The anytime host driver `solve`: one model, a wall-clock budget, rounds until the gap at b0
is within the precision or the time is up; buffer growth and pruning between rounds (on the
host), an ahead-of-time compile cache, a guard that skips a round predicted to overrun, export.

    result = solve(model, SolverConfig(), timeout=60, precision=1e-3)
    result.alphas, result.lower, result.upper
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from avr.pomdp.bounds import Prepared, prepare
from avr.pomdp.model import AlphaVectors, MOMDP
from avr.pomdp.solver.aot import compile_program
from avr.pomdp.solver.config import SolverConfig, resolve, signature
from avr.pomdp.solver.prune import export, newest_points, prune_points, prune_vectors
from avr.pomdp.solver.reduce import reduce_model, root_starts, to_flat_vectors
from avr.pomdp.solver.round import bounds_at_start, step
from avr.pomdp.solver.setup import before_deadline, program_cache, setup_bounds
from avr.pomdp.solver.state import SolverState, capacities, host_contents, host_init, with_contents

Array = jax.Array

_step_jit = jax.jit(step, static_argnames=("config",), donate_argnames=("state",))
_bounds_jit = jax.jit(bounds_at_start, static_argnames=("config",))


@dataclass(frozen=True)
class SolveResult:
    alphas: AlphaVectors
    lower: float
    upper: float
    time_s: float
    num_alpha: int
    history: list = field(default_factory=list)


def solve(model, config: Optional[SolverConfig] = None, *, key=None, timeout: float = 60.0,
          precision: float = 1e-3, progress: Optional[Callable[[dict], None]] = None,
          seed: Optional[int] = None, trials: Optional[int] = None,
          depth: Optional[int] = None, compile_grace: Optional[float] = None) -> SolveResult:
    """Anytime point-based solve. Stops when upper - lower at b0 <= precision or after timeout s.

    compile_grace: the first compilations of a problem's shape (setup bounds, bounds at b0, the
    round) and the first round may run past the timeout by up to this many seconds (JIT
    compilation on a loaded CPU can take longer than a short timeout; without it such a solve
    returns the trivial bounds). Default: the timeout, clipped to [10, 60] s. 0: strict timeout.

    model: POMDP or MOMDP. config: SolverConfig (every knob). key: a jax PRNG key; seed=n is
    kept as an alias for key=jax.random.key(n), and trials= / depth= for the config fields.
    Returns alpha vectors (lower bound / policy; flat vectors with x = 0 for a POMDP) and the
    bounds at b0 (for a MOMDP: sum_x p(x) V(x, b_y0(x))). progress(record) is called after
    every round with the history record (time_s, lower, upper, num_alpha, num_points, capacity).
    """
    config = SolverConfig() if config is None else config
    if trials is not None:
        config = dataclasses.replace(config, trials=int(trials))
    if depth is not None:
        config = dataclasses.replace(config, depth=int(depth))
    if key is None:
        key = jax.random.key(0 if seed is None else int(seed))
    # Full f32 matrix products: GPUs default to TF32 (10-bit mantissa), which is far too coarse
    # for bound comparisons at 1e-8 of the value scale.
    with jax.default_matmul_precision("highest"):
        grace = min(60.0, max(10.0, float(timeout))) if compile_grace is None else compile_grace
        return _solve(model, config, key, float(timeout), float(precision), progress,
                      float(grace))


def _solve(model, config: SolverConfig, key, timeout, precision, progress,
           compile_grace) -> SolveResult:
    start = time.perf_counter()
    deadline = start + timeout
    # The first compilation of a new shape (bounds at b0, the round) and the first round may run
    # past the timeout by up to compile_grace s, so that a short solve on a loaded machine
    # returns a solved round rather than the trivial bounds; compile_grace=0 is strict.
    grace_until = deadline + compile_grace
    momdp, red = reduce_model(model, config)
    if time.perf_counter() >= grace_until:
        return _trivial_result(model, start)
    pm = prepare(momdp)
    a_n, x_n, y_n, k_n, o_n, j_n = pm.shape
    config = resolve(config, float(np.asarray(pm.discount)), y_n)
    if time.perf_counter() >= grace_until:
        return _trivial_result(model, start)
    blind, corner = setup_bounds(pm, start + config.setup_share * timeout)
    starts = root_starts(pm, red)
    capacity = capacities(config, pm)
    if time.perf_counter() >= grace_until:
        return _trivial_result(model, start)
    st = host_init(pm, config, np.asarray(blind), np.asarray(corner), starts, capacity, precision)
    per_round = config.trials * config.depth
    history = []
    # The bounds at b0 need one more compilation: past the deadline, the trivial bounds.
    first = before_deadline(grace_until, lambda: jax.device_get(_bounds_of(pm, st, config)))
    if first is None:
        r = np.asarray(pm.reward)
        gamma = float(np.asarray(pm.discount))
        first = (float(np.min(r)) / (1 - gamma), float(np.max(r)) / (1 - gamma))
    lower, upper = (float(v) for v in first)
    pruned_at = pruned_pts = config.prune_min
    round_times, compile_times, compiled = [], [], {}
    round_growth = 1.0
    while True:
        now = time.perf_counter() - start
        rec = dict(time_s=now, lower=lower, upper=upper, num_alpha=int(st.num_lower),
                   num_points=int(st.num_upper),
                   capacity=(int(st.lower_values.shape[0]), int(st.upper_beliefs.shape[0])))
        history.append(rec)
        if progress is not None:
            progress(rec)
        if upper - lower <= precision:
            break
        if now >= timeout and (round_times or time.perf_counter() >= grace_until):
            break
        prune = int(st.num_lower) > config.prune_growth * pruned_at or \
            int(st.num_upper) > config.prune_growth * pruned_pts
        st = _ensure_room(pm, st, config, per_round, prune=prune)
        if prune:
            pruned_at = max(int(st.num_lower), config.prune_min)
            pruned_pts = max(int(st.num_upper), config.prune_min)
        now = time.perf_counter() - start    # pruning / growing is host work: count it
        # A round cannot be interrupted: skip it if it would end past the timeout (estimated by
        # the last round's run time, plus the last compilation when the buffers grew).
        shapes = (st.lower_values.shape, st.upper_beliefs.shape, st.lower_index.shape,
                  st.upper_index.shape)
        # A round that stopped at its depth limit is followed by one with twice the limit.
        if round_times and now + round_growth * round_times[-1] + \
                (compile_times[-1] if shapes not in compiled else 0.0) > timeout:
            break
        key, sub = jax.random.split(key)
        if shapes not in compiled:     # compiled ahead of time, so that its time is known apart
            t_compile = time.perf_counter()
            sig = signature(pm, st, sub, config)
            if sig not in _COMPILED:
                def compile_round(sig=sig, st=st, sub=sub):
                    # Stored when it finishes, even past the deadline (in the background), so
                    # that the next solve of this shape and config does not compile again.
                    exe = compile_program("step", step, (pm, st, sub), static=dict(config=config),
                                          donate=(1,))
                    _COMPILED[sig] = exe
                    return exe
                if before_deadline(grace_until if not round_times else deadline, compile_round) is None:
                    break              # compiling would overrun the timeout: stop here
            compiled[shapes] = _COMPILED[sig]
            compile_times.append(time.perf_counter() - t_compile)
            now = time.perf_counter() - start
            if round_times and now + round_growth * round_times[-1] > timeout:
                break          # compiled (and kept for the next solve), but the round won't fit
        t_round = time.perf_counter()
        limit = int(st.depth_limit)
        if not round_times:   # the first round's cost is unknown: run it on a copy, with a deadline
            fresh = _copy_jit(st)
            until = deadline + 0.05 * timeout if time.perf_counter() < deadline else grace_until
            out = before_deadline(until, lambda: jax.block_until_ready(compiled[shapes](pm, fresh, sub)))
            if out is None:
                break
            st, info = out
        else:
            st, info = compiled[shapes](pm, st, sub)
        lower, upper = (float(v) for v in _bounds_of(pm, st, config))
        round_times.append(time.perf_counter() - t_round)
        round_growth = 2.0 if int(info.depth) >= limit and limit < config.depth else 1.0

    t_export = time.perf_counter()
    # The compaction of the exported set is optional (any superset of the vectors has the same
    # values): it stops at the time limit less a margin for the flat expansion, so that time_s
    # stays within timeout + 10 % (14,500 vectors over Y = 2,048 took ~25 s on a GPU host).
    alphas = export(pm, st, config, until=max(deadline + 0.05 * timeout, t_export + 0.5))
    t_flat = time.perf_counter()
    alphas = to_flat_vectors(alphas, red, np.asarray(pm.reward), float(np.asarray(pm.discount)))
    if os.environ.get("AVR_SOLVER_DEBUG"):
        print(f"solver: compile {[round(t, 2) for t in compile_times]} s, rounds "
              f"{[round(t, 2) for t in round_times]} s, export {t_flat - t_export:.2f} s, "
              f"flat {time.perf_counter() - t_flat:.2f} s, stored {int(st.num_lower)} vectors, "
              f"exported {alphas.num_vectors}", file=sys.stderr)
    if red.root is not None:
        lower = float(alphas.values[-1] @ np.asarray(red.flat.initial_belief, np.float64))
    return SolveResult(alphas=alphas, lower=lower, upper=upper,
                       time_s=time.perf_counter() - start, num_alpha=alphas.num_vectors,
                       history=history)


def _trivial_result(model, start: float) -> SolveResult:
    """What holds without any computation (the setup overran the timeout): the constant vector
    R_min / (1 - discount) below and R_max / (1 - discount) above."""
    r = np.asarray(model.reward)
    gamma = float(np.asarray(model.discount))
    lower, upper = float(np.min(r)) / (1 - gamma), float(np.max(r)) / (1 - gamma)
    y_n = r.shape[-1]
    alphas = AlphaVectors(values=np.full((1, y_n), lower, np.float32), action=np.zeros(1, np.int32),
                          x=np.zeros(1, np.int32))
    if isinstance(model, MOMDP):   # one constant vector per observed value
        x_n = r.shape[1]
        alphas = AlphaVectors(values=np.full((x_n, y_n), lower, np.float32),
                              action=np.zeros(x_n, np.int32), x=np.arange(x_n, dtype=np.int32))
    now = time.perf_counter() - start
    rec = dict(time_s=now, lower=lower, upper=upper, num_alpha=alphas.num_vectors, num_points=0,
               capacity=(0, 0))
    return SolveResult(alphas=alphas, lower=lower, upper=upper, time_s=now,
                       num_alpha=alphas.num_vectors, history=[rec])


def _bounds_of(pm: Prepared, st: SolverState, config: SolverConfig):
    """bounds_at_start(pm, st, config=config), compiled once per shape (`compile_program`: an
    exported program where the CLI keeps one)."""
    sig = signature(pm, st, config)
    if sig not in _BOUNDS:
        _BOUNDS[sig] = compile_program("bounds_at_start", bounds_at_start, (pm, st),
                                       static=dict(config=config))
    return _BOUNDS[sig](pm, st)


# One program copies the whole state (tree_map(jnp.copy) compiled one per leaf shape).
_copy_jit = jax.jit(lambda tree: jax.tree_util.tree_map(jnp.copy, tree))


# Rounds compiled ahead of time, by (config, structure and shapes of the arguments): a second
# solve of a same-shape model with the same config compiles nothing.
_COMPILED = program_cache()
_BOUNDS = program_cache()     # bounds_at_start by signature (`_bounds_of`)


def _ensure_room(pm: Prepared, st: SolverState, config: SolverConfig, per_round: int,
                 prune: bool = False) -> SolverState:
    """Prune and/or grow the buffers so that a round has room (recompiles only on growth).

    prune: cap the points per owner now even if there is room (keeps the per-backup cost
    down), and with config.prune_vectors prune the vectors too; otherwise vectors are pruned
    only when their buffer is full or an insertion overflowed.
    Per-owner index tables are as long as the total buffers, so only the totals ever grow."""
    n_cap, m_cap = st.lower_values.shape[0], st.upper_beliefs.shape[0]
    ln, pn = int(st.num_lower), int(st.num_upper)
    overflow = bool(st.overflow)
    need_l = ln + per_round > n_cap
    need_p = pn + per_round > m_cap
    if not (need_l or need_p or overflow or prune):
        return st
    vec, pts = host_contents(st)
    corner = np.asarray(st.corner)
    starts = (np.asarray(st.start_x), np.asarray(st.start_beliefs))
    if need_p:   # O(points^2): only to avoid growing the buffer (and recompiling)
        pts = prune_points(pts, corner)
    if (need_p or prune) and config.owner_points:
        pts = newest_points(pts, config.owner_point_cap(corner.shape[1]), starts, corner)
    if need_l or overflow or (prune and config.prune_vectors):
        # Vectors are pruned when their buffer is full and, with prune_vectors, at every growth
        # trigger. The kept set is closed under children, so the greedy policy still earns its
        # bound (pruning every 1.5x growth without the closure made TagAvoid.pomdp's policy
        # simulate to -15 against a lower bound of -6).
        vec = prune_vectors(vec, pts, starts, np.asarray(pm.initial_y))
    while len(vec[2]) + per_round > config.fill_ratio * n_cap:
        n_cap *= 2
    while len(pts[1]) + per_round > config.fill_ratio * m_cap:
        m_cap *= 2
    return with_contents(st, vec, pts, (n_cap, m_cap))
