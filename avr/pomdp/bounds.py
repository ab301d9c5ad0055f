"""Value bounds for MOMDPs: blind-policy lower bound, fast informed (FIB) upper bound, the
sawtooth upper-bound interpolation, and alpha-vector lower-bound evaluation.

Axis glossary: A actions, X observed values, Y hidden values, K successor slots, O observations,
J distinct successor x' of one x (over all actions), N alpha vectors, C vectors (or points) of one
owner x, B belief points.

Everything works on a `Prepared` model: the MOMDP's arrays plus host-side index tables that the
point-based backup needs (which x' each successor slot goes to, as a position j in the list of
x' reachable from x). A flat POMDP is a MOMDP with X = 1 (`as_momdp`).

Both bounds are computed by value iteration started from a bound that holds trivially
(R_min / (1 - discount) below, R_max / (1 - discount) above); the backup operators are monotone,
so every iterate is itself a valid bound and stopping early only loosens it.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.model import AlphaVectors, MOMDP, ModelError, as_momdp

Array = jax.Array

# Value iteration for the initial bounds stops when the distance to the fixed point is below this
# times the value scale (R_max - R_min) / (1 - discount) (f32 carries ~7 digits).
BOUND_ITER_RTOL = 1e-6
# Safety cap on those iterations (discount 0.95 needs ~300 to reach BOUND_ITER_RTOL).
BOUND_MAX_ITERS = 5000
# Flat problems (X = 1) with A * Y * Y at most this also keep a dense transition tensor: a backup
# is then two [A, Y, Y] contractions instead of a scatter over the padded successor slots
# (Hallway pads its rows to K = 56 slots because of one reset row; dense is ~20x cheaper there).
DENSE_MAX = 1 << 22


@struct.dataclass
class Prepared:
    """A MOMDP as device arrays plus the successor index tables used by the backups."""
    next_x: Array       # [A, X, Y, K] int32
    next_y: Array       # [A, X, Y, K] int32
    next_prob: Array    # [A, X, Y, K] f32
    prob_obs: Array     # [A, X, Y, K, O] f32  p(x', y' | x, y, a) * p(o | a, x', y') per slot
    reward: Array       # [A, X, Y] f32
    branch: Array       # [A, X, Y, K] int32  j with succ[x, j] == next_x (0 for padding slots)
    succ: Array         # [X, J] int32  x' reachable from x (padded with x itself)
    group: Array        # [A, X, Y, K] int32  slot's group (same x') within its row, for FIB
    initial_x: Array    # [X] f32
    initial_y: Array    # [X, Y] f32
    dense_t: Array      # [A, Y, Y'] f32 dense transition when `dense` (X = 1), else [1, 1, 1]
    dense_o: Array      # [A, Y', O] f32 observation p(o | a, y') when `dense`, else [1, 1, 1]
    live_x: Array       # [X, A, L] int32  x' of the l-th live successor (x', o) of (x, a)
    live_j: Array       # [X, A, L] int32  its position j in succ[x]
    prob_live: Array    # [A, X, Y, K, L] f32  prob_obs of slot k towards live successor l
    discount: float = struct.field(pytree_node=False)
    num_groups: int = struct.field(pytree_node=False)      # G: most distinct x' in one row
    single_succ: bool = struct.field(pytree_node=False)  # every (x, a) leads to one x' only
    singleton_groups: bool = struct.field(pytree_node=False)  # every live group has one slot
    dense: bool = struct.field(pytree_node=False)  # flat and small: backups use dense matmuls

    @property
    def live_n(self) -> int:
        """L: most (x', o) successor pairs that one (x, a) can reach (O for the dense path)."""
        return int(self.live_x.shape[-1])

    @property
    def shape(self):
        a, x, y, k = self.next_prob.shape
        return a, x, y, k, int(self.prob_obs.shape[-1]), int(self.succ.shape[1])


def prepare(model) -> Prepared:
    """Host-side: validate the discount and build the index tables. POMDP or MOMDP."""
    m = as_momdp(model)
    if not (0.0 < m.discount < 1.0):
        raise ModelError(f"solver needs a discount in (0, 1) for bounded values, got {m.discount!r}")
    nx = np.asarray(m.next_x, np.int64)
    ny = np.asarray(m.next_y, np.int64)
    p = np.asarray(m.next_prob, np.float32)
    obs = np.asarray(m.observation, np.float32)
    a_n, x_n, y_n, k_n = p.shape
    live = p > 0
    # reach[x, x']: some action moves x to x' with positive probability.
    reach = np.zeros((x_n, x_n), dtype=bool)
    xi = np.broadcast_to(np.arange(x_n)[None, :, None, None], p.shape)
    reach[xi[live], nx[live]] = True
    reach[np.arange(x_n), np.arange(x_n)] |= ~reach.any(1)   # keep every row non-empty
    j_n = int(reach.sum(1).max())
    succ = np.empty((x_n, j_n), np.int32)
    for x in range(x_n):
        r = np.nonzero(reach[x])[0]
        succ[x] = np.concatenate([r, np.full(j_n - len(r), x)])
    inv = np.where(reach, np.cumsum(reach, 1) - 1, 0)        # [X, X'] position of x' in succ[x]
    branch = np.where(live, inv[xi, nx], 0).astype(np.int32)
    # Groups of slots with the same x' inside one (a, x, y) row (FIB maximises per (x', o)).
    same = (nx[..., :, None] == nx[..., None, :]) & live[..., :, None] & live[..., None, :]
    earlier = np.tril(np.ones((k_n, k_n), bool), -1)
    first = live & ~(same & earlier).any(-1)                 # first live slot of its x'
    first_rank = np.cumsum(first, -1) - 1
    # a slot's group = rank of the first slot sharing its x'
    first_idx = np.argmax(same, -1)                          # first k' with same x' (k' <= k)
    group = np.where(live, np.take_along_axis(first_rank, first_idx, -1), 0).astype(np.int32)
    num_groups = max(int(first.sum(-1).max(initial=1)), 1)
    singleton = bool((same.sum(-1) <= 1).all())
    prob_obs = p[..., None] * obs[np.arange(a_n)[:, None, None, None], nx, ny]  # [A,X,Y,K,O]
    dense = x_n == 1 and a_n * y_n * y_n <= DENSE_MAX
    if dense:
        dense_t = np.zeros((a_n, y_n, y_n), np.float32)
        ai = np.broadcast_to(np.arange(a_n)[:, None, None], (a_n, y_n, k_n))
        yi = np.broadcast_to(np.arange(y_n)[None, :, None], (a_n, y_n, k_n))
        np.add.at(dense_t, (ai, yi, ny[:, 0]), p[:, 0])
        dense_o = obs[:, 0]
    else:
        dense_t = dense_o = np.zeros((1, 1, 1), np.float32)
    live_x, live_j, prob_live = _live_successors(prob_obs, branch, succ, dense)
    # Every live successor pair of an (x, a) has the same x' (deterministic x-moves).
    single_succ = (not dense) and _one_successor(live_x, prob_live)
    return Prepared(
        next_x=jnp.asarray(nx, jnp.int32), next_y=jnp.asarray(ny, jnp.int32),
        next_prob=jnp.asarray(p), prob_obs=jnp.asarray(prob_obs, jnp.float32),
        reward=jnp.asarray(m.reward, jnp.float32), branch=jnp.asarray(branch),
        succ=jnp.asarray(succ), group=jnp.asarray(group),
        initial_x=jnp.asarray(m.initial_x, jnp.float32),
        initial_y=jnp.asarray(m.initial_y, jnp.float32), dense_t=jnp.asarray(dense_t),
        dense_o=jnp.asarray(dense_o), live_x=jnp.asarray(live_x), live_j=jnp.asarray(live_j),
        prob_live=jnp.asarray(prob_live), discount=float(m.discount),
        num_groups=num_groups, singleton_groups=singleton, dense=dense,
        single_succ=single_succ)


def _one_successor(live_x: np.ndarray, prob_live: np.ndarray) -> bool:
    """True if, for every (x, a), all live pairs l (some positive prob_live) share one x'."""
    ok = (prob_live > 0).any(axis=(2, 3)).transpose(1, 0, 2)                 # [X, A, L]
    first = live_x[..., :1]                                                  # live pairs come first
    return bool(np.all(~ok | (live_x == first)))


def _live_successors(prob_obs: np.ndarray, branch: np.ndarray, succ: np.ndarray, dense: bool):
    """The successor pairs (x', o) that each (x, a) reaches with positive probability from some y.

    A backup at (x, b) only needs these L rows per action instead of all J x O pairs (Tag with
    the robot observed: L = 3 of J x O = 150; RockSample: 2 of 12). Returns live_x [X, A, L] (x' of
    each pair, x itself for padding), live_j [X, A, L] (its position in succ[x]) and prob_live [A, X, Y, K, L] (prob_obs of slot k towards
    pair l; zero for padding). The dense path (X = 1) keeps all O observations as its rows."""
    a_n, x_n, y_n, k_n, o_n = prob_obs.shape
    j_n = succ.shape[1]
    if dense:
        z = np.zeros((1, a_n, o_n), np.int32)
        return z, z, np.zeros((1, 1, 1, 1, 1), np.float32)
    a_i, x_i, y_i, k_i, o_i = np.nonzero(prob_obs > 0)
    mask = np.zeros((a_n, x_n, j_n * o_n), bool)
    mask[a_i, x_i, branch[a_i, x_i, y_i, k_i] * o_n + o_i] = True
    l_n = max(int(mask.sum(-1).max(initial=1)), 1)
    order = np.argsort(~mask, axis=-1, kind="stable")[..., :l_n]           # [A, X, L] live first
    ok = np.take_along_axis(mask, order, -1)
    live_j, live_o = order // o_n, order % o_n
    live_x = np.where(ok, succ[np.arange(x_n)[None, :, None], live_j],
                      np.arange(x_n)[None, :, None]).transpose(1, 0, 2)      # [X, A, L]
    po = np.take_along_axis(prob_obs, np.broadcast_to(
        live_o[:, :, None, None, :], (a_n, x_n, y_n, k_n, l_n)), -1)        # [A, X, Y, K, L]
    hit = branch[..., None] == live_j[:, :, None, None, :]
    prob_live = np.where(hit & ok[:, :, None, None, :], po, 0.0).astype(np.float32)
    live_j = np.where(ok, live_j, 0).transpose(1, 0, 2)                       # [X, A, L]
    return live_x.astype(np.int32), live_j.astype(np.int32), prob_live


def _value_scale(pm: Prepared) -> Array:
    r = pm.reward
    return (jnp.max(r) - jnp.min(r) + 1e-6) / (1.0 - pm.discount)


def _expect_next(pm: Prepared, value: Array) -> Array:
    """sum_k p(x', y' | x, y, a) value[a, x', y'] for a value per action. [A, X, Y] -> [A, X, Y]."""
    a_idx = jnp.arange(value.shape[0])[:, None, None, None]
    return jnp.sum(pm.next_prob * value[a_idx, pm.next_x, pm.next_y], axis=-1)


def _iterate(step, init, scale, max_iters, discount):
    # A contraction's distance to its fixed point is at most delta / (1 - discount): stop when
    # that is below BOUND_ITER_RTOL * scale.
    def cond(c):
        i, _, delta = c
        return (i < max_iters) & (delta > BOUND_ITER_RTOL * scale * (1.0 - discount))

    def body(c):
        i, q, _ = c
        q2 = step(q)
        return i + 1, q2, jnp.max(jnp.abs(q2 - q))

    _, q, _ = jax.lax.while_loop(cond, body, (0, init, jnp.asarray(jnp.inf, init.dtype)))
    return q


@partial(jax.jit, static_argnames=("max_iters",))
def blind_lower(pm: Prepared, max_iters: int = BOUND_MAX_ITERS) -> Array:
    """Value of each blind policy "always a": alpha[a] = R_a + discount T_a alpha[a]. -> [A, X, Y].

    Iterated up from min(R) / (1 - discount), so each iterate is a lower bound of the policy value.
    """
    init = jnp.full(pm.reward.shape, jnp.min(pm.reward) / (1.0 - pm.discount))
    a_n, x_n, y_n = pm.reward.shape
    # One flat gather index (a, x', y') -> faster than a 3-index gather on CPU (RS 11x11: 1.4x).
    idx = (jnp.arange(a_n)[:, None, None, None] * x_n + pm.next_x) * y_n + pm.next_y

    def step(q):
        return pm.reward + pm.discount * jnp.sum(pm.next_prob * q.reshape(-1)[idx], -1)

    return _iterate(step, init, _value_scale(pm), max_iters, pm.discount)


@partial(jax.jit, static_argnames=("max_iters",))
def fib_upper(pm: Prepared, max_iters: int = BOUND_MAX_ITERS) -> Array:
    """Fast informed bound Q-values [A, X, Y] (Hauskrecht 2000), observation = (x', o).

    Q(a, s) = R(a, s) + discount sum_{x', o} max_a' sum_{slots to x'} p(s'|s,a) p(o|a,s') Q(a', s').
    When every (x', o) group of a row has a single slot the max moves inside and FIB equals QMDP,
    which is computed directly (RockSample: deterministic moves, K = 1).
    """
    a_n, x_n, y_n = pm.reward.shape
    init = jnp.full(pm.reward.shape, jnp.max(pm.reward) / (1.0 - pm.discount))
    scale = _value_scale(pm)
    idx = pm.next_x * y_n + pm.next_y                                         # [A, X, Y, K]
    if pm.singleton_groups:
        def step(q):
            v = jnp.max(q, axis=0).reshape(-1)                                # [X * Y]
            return pm.reward + pm.discount * jnp.sum(pm.next_prob * v[idx], -1)
        return _iterate(step, init, scale, max_iters, pm.discount)

    if not pm.dense:
        # The live (x', o) pairs of each (x, a) are FIB's groups: L of them instead of G x O
        # (TagAvoid as blocks: 18 s -> under a second).
        def step_live(q):
            def per_next_action(a2, best):
                qn = q[a2].reshape(-1)[idx]                                   # [A, X, Y, K]
                return jnp.maximum(best, jnp.einsum("axykl,axyk->axyl", pm.prob_live, qn))
            best = jax.lax.fori_loop(0, a_n, per_next_action,
                                     jnp.full(pm.prob_live.shape[:3] + pm.prob_live.shape[-1:],
                                              -jnp.inf))
            return pm.reward + pm.discount * jnp.sum(best, axis=-1)
        return _iterate(step_live, init, scale, max_iters, pm.discount)

    onehot = jax.nn.one_hot(pm.group, pm.num_groups, dtype=pm.prob_obs.dtype)  # [A,X,Y,K,G]

    def step(q):
        def per_next_action(a2, best):
            qn = q[a2][pm.next_x, pm.next_y]                                  # [A, X, Y, K]
            grouped = jnp.einsum("axyko,axykg->axygo", pm.prob_obs * qn[..., None], onehot)
            return jnp.maximum(best, grouped)
        best = jax.lax.fori_loop(0, a_n, per_next_action,
                                 jnp.full(pm.prob_obs.shape[:3] + (pm.num_groups,
                                                                    pm.prob_obs.shape[-1]), -jnp.inf))
        # Groups/observations that never occur have all-zero weights, hence best 0: harmless.
        return pm.reward + pm.discount * jnp.sum(best, axis=(-2, -1))

    return _iterate(step, init, scale, max_iters, pm.discount)


# ----------------------------------------------------------------------------------------------
# Bound evaluation at a belief.

def lower_value(values: Array, mask: Array, belief: Array) -> Array:
    """max over valid vectors of belief . alpha. values [C, Y], mask [C], belief [Y] -> []."""
    return jnp.max(jnp.where(mask, values @ belief, -jnp.inf))


def sawtooth_value(corner: Array, points: Array, point_value: Array, point_corner: Array,
                   mask: Array, belief: Array) -> Array:
    """Sawtooth upper bound (Hauskrecht 2000) at an unnormalised belief [Y].

    corner [Y] upper bounds at the corner beliefs; points [C, Y] normalised beliefs with upper
    bounds point_value [C] and point_corner [C] = points . corner. Homogeneous of degree 1, so
    an unnormalised belief p * b gives p * UB(b).
    UB(b) = b . corner + min(0, min_i phi_i (v_i - points_i . corner)),
    phi_i = min_{y: points_i(y) > 0} b(y) / points_i(y).
    """
    base = belief @ corner
    ratio = jnp.min(jnp.where(points > 0, belief[None, :] / jnp.where(points > 0, points, 1.0),
                              jnp.inf), axis=-1)                              # [C]
    gain = jnp.where(mask, ratio * (point_value - point_corner), 0.0)
    return base + jnp.minimum(0.0, jnp.min(gain, initial=0.0))


def value_lower(alphas: AlphaVectors, x, belief_y) -> float:
    """Lower bound max_{alpha owned by x} belief_y . alpha (NumPy; -inf if x owns no vector)."""
    values = np.asarray(alphas.values)
    own = np.asarray(alphas.x) == int(x)
    if not own.any():
        return float("-inf")
    return float(np.max(values[own] @ np.asarray(belief_y, values.dtype)))
