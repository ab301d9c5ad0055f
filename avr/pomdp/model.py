"""POMDP and MOMDP models as frozen pytrees, with sparse (padded) successor lists.

Axis glossary (see docs/axes.md): A actions, S flat states, O observations, X observed state
values, Y hidden state values, K successor slots per (a, s) row, N alpha vectors, B belief points.

One representation serves both model kinds. A `MOMDP` has an observed component x and a hidden
component y; a flat POMDP is the special case X = 1, Y = S (`as_momdp`). Successors of (a, x, y)
are a padded list of (x', y', p) triples — padding slots have p = 0 and point at (x, y) itself —
so RockSample_7_8 (12,545 states, K = 1) needs a few hundred KB instead of the 8 GB of a dense
[A, S, S] tensor.

Construction goes through `make_pomdp` / `make_momdp` (NumPy, float64, host side), which validate
every row and raise `ModelError` naming the action and state, before anything reaches jit.

Leaves are `jax.Array`s: probabilities, rewards, initial beliefs and the discount (a 0-d leaf, so a
sweep can vmap or differentiate over it) are float32; successor ids are int32. Names are static
metadata. So a model is vmappable and differentiable as it stands, and `stack(models)` puts
same-shape variants on a leading axis M (every leaf gains it; `select` / `unstack` undo it). Host
code that needs NumPy copies takes `np.asarray(model.reward, np.float64)`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array

# Rows of a stochastic matrix must sum to 1 within this. Files in the wild print 3-6 decimals
# (Hallway's rows sum to 1 +- 1e-4), so a tighter tolerance rejects real problems.
ROW_SUM_TOL = 1e-3


def put(value, dtype=None) -> jax.Array:
    """`jnp.asarray(value, dtype)` without a compile for host values: NumPy arrays and Python
    scalars go to the device by `jax.device_put` (in this JAX `jnp.asarray` of a host array
    compiles a small `stage` program for every new shape, 10-50 ms each: 70-odd of them were
    a third of a warm `avr solve` of paper 1's task). Device arrays and tracers go through
    `jnp.asarray` as before (inside jit nothing is compiled apart)."""
    if isinstance(value, jax.Array):
        return jnp.asarray(value, dtype)
    host = np.asarray(value, dtype)
    return jax.device_put(host.astype(jax.dtypes.canonicalize_dtype(host.dtype), copy=False))


class ModelError(ValueError):
    """A model is malformed: the message names the array, action and state.

    Structured fields let a file reader map the error to the line that set the entry without
    parsing the message: `array` ("transition", "observation", "reward", "initial_x",
    "initial_y", "initial_belief", "discount", "next_x", "next_y", "next_state" or a shape
    name), `index` (tuple of ints into that array, or None for the whole array), `axes` (the
    axis name of each index position, None where an axis is not shown) and `value` (the bad
    entry or row sum, when there is one). `source` is the prefix of the message (a file name)."""

    def __init__(self, message: str, *, array: Optional[str] = None, index=None, axes=(),
                 value=None, source: Optional[str] = None):
        self.detail = str(message)
        self.array = array
        self.index = None if index is None else tuple(int(i) for i in index)
        self.axes = tuple(axes)
        self.value = value
        self.source = source
        super().__init__(f"{source}: {message}" if source else str(message))

    def with_source(self, source: str) -> "ModelError":
        """The same error, its message prefixed by `source`."""
        return ModelError(self.detail, array=self.array, index=self.index, axes=self.axes,
                          value=self.value, source=source)


@struct.dataclass
class MOMDP:
    """Mixed-observability POMDP: x observed, y hidden.

    Successor lists are padded to K slots; a slot with next_prob 0 is padding. A stacked batch of
    variants (`stack`) has a leading [M] axis on every leaf; the size properties ignore it.
    """
    next_x: Array             # [A, X, Y, K] int32   x' of each successor slot
    next_y: Array             # [A, X, Y, K] int32   y' of each successor slot
    next_prob: Array          # [A, X, Y, K] float32 p(x', y' | x, y, a)
    observation: Array        # [A, X, Y, O] float32 p(o | a, x', y')  (end-state conditioned)
    reward: Array             # [A, X, Y]    float32 expected immediate reward R(x, y, a)
    initial_x: Array          # [X] float32  distribution of the initial observed value
    initial_y: Array          # [X, Y] float32  initial belief over y given each x
    discount: Array           # [] float32  a leaf, so that a sweep can vmap over it
    # Names are metadata for I/O and printing; tuples so that the pytree stays hashable-static.
    action_names: tuple = struct.field(pytree_node=False, default=())
    observation_names: tuple = struct.field(pytree_node=False, default=())
    x_names: tuple = struct.field(pytree_node=False, default=())
    y_names: tuple = struct.field(pytree_node=False, default=())

    @property
    def num_actions(self) -> int:
        return int(self.next_prob.shape[-4])

    @property
    def num_x(self) -> int:
        return int(self.next_prob.shape[-3])

    @property
    def num_y(self) -> int:
        return int(self.next_prob.shape[-2])

    @property
    def num_successors(self) -> int:
        return int(self.next_prob.shape[-1])

    @property
    def num_observations(self) -> int:
        return int(self.observation.shape[-1])

    @property
    def num_states(self) -> int:
        return self.num_x * self.num_y


@struct.dataclass
class POMDP:
    """Flat POMDP with padded successor lists (padding slots have next_prob 0).

    A stacked batch (`stack`) has a leading [M] axis on every leaf; the size properties ignore it.
    """
    next_state: Array         # [A, S, K] int32   s' of each successor slot
    next_prob: Array          # [A, S, K] float32 p(s' | s, a)
    observation: Array        # [A, S, O] float32 p(o | s', a)
    reward: Array             # [A, S]    float32 expected R(s, a) (over s', o when given R(s,a,s',o))
    initial_belief: Array     # [S] float32
    discount: Array           # [] float32  a leaf, so that a sweep can vmap over it
    action_names: tuple = struct.field(pytree_node=False, default=())
    observation_names: tuple = struct.field(pytree_node=False, default=())
    state_names: tuple = struct.field(pytree_node=False, default=())

    @property
    def num_actions(self) -> int:
        return int(self.next_prob.shape[-3])

    @property
    def num_states(self) -> int:
        return int(self.next_prob.shape[-2])

    @property
    def num_successors(self) -> int:
        return int(self.next_prob.shape[-1])

    @property
    def num_observations(self) -> int:
        return int(self.observation.shape[-1])


@struct.dataclass
class AlphaVectors:
    """A value function / policy as alpha vectors, each owned by one observed value x.

    For a flat POMDP all vectors have x = 0 and Y = S. This is what SARSOP's .policy file holds.
    Leaves may be NumPy or jax arrays (kernels take either). Rows with x = -1 are padding, owned by
    no observed value and so never chosen: `pad_alphas` makes sets of one size N so that policies
    of several variants `stack`; `drop_padding` removes them again (host side, before export).
    """
    values: Array        # [N, Y] float32
    action: Array        # [N] int32
    x: Array             # [N] int32  observed value the vector belongs to (SARSOP's obsValue; -1 padding)

    @property
    def num_vectors(self) -> int:
        """N, padding rows included."""
        return int(self.values.shape[-2])

    @property
    def valid(self) -> Array:
        """[N] bool: rows that are real vectors (x >= 0), not padding."""
        return self.x >= 0


# ----------------------------------------------------------------------------------------------
# Construction and validation (host side, NumPy).

def _where(index_names: Sequence[Optional[str]], idx) -> str:
    """"action=1, y=2" from axis names and an index; axes named None are left out."""
    return ", ".join(f"{n}={i}" for n, i in zip(index_names, idx) if n is not None)


def _check_finite_nonneg(name: str, arr: np.ndarray, index_names: Sequence[str]) -> None:
    bad = ~np.isfinite(arr) | (arr < 0)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = _where(index_names, idx)
        raise ModelError(f"{name}: entry at {where} is {float(arr[idx])!r} (must be finite and >= 0)",
                         array=name, index=idx, axes=index_names, value=float(arr[idx]))


def _check_rows(name: str, sums: np.ndarray, index_names: Sequence[str], tol: float) -> None:
    bad = np.abs(sums - 1.0) > tol
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = _where(index_names, idx)
        at = f" row at {where}" if where else ""
        raise ModelError(f"{name}:{at} sums to {sums[idx]:.6g}, not 1 (tolerance {tol:g})",
                         array=name, index=idx, axes=index_names, value=float(sums[idx]))


def _renormalise(arr: np.ndarray, axis) -> np.ndarray:
    s = arr.sum(axis=axis, keepdims=True)
    return arr / np.where(s > 0, s, 1.0)


def dense_to_successors(transition: np.ndarray):
    """Dense [..., S'] rows -> padded successor lists (next [..., K] int32, prob [..., K]).

    K is the largest number of non-zeros in any row (at least 1). Padding points at index 0.
    """
    transition = np.asarray(transition, dtype=np.float64)
    nnz = (transition > 0).sum(axis=-1)
    k = max(int(nnz.max(initial=1)), 1)
    # argsort of -p puts the non-zeros first; stable sort keeps ascending ids among them.
    order = np.argsort(-transition, axis=-1, kind="stable")[..., :k]
    prob = np.take_along_axis(transition, order, axis=-1)
    order = np.where(prob > 0, order, 0)
    return order.astype(np.int32), prob.astype(np.float32)


def make_momdp(next_x, next_y, next_prob, observation, reward, initial_x, initial_y, discount,
               *, action_names=(), observation_names=(), x_names=(), y_names=(),
               tol: float = ROW_SUM_TOL, source: str = "model", _flat: bool = False) -> MOMDP:
    """Validate arrays and build a MOMDP. Rows within `tol` of 1 are renormalised exactly.

    `source` (e.g. a file name) prefixes every error message. `_flat` (used by make_pomdp, X = 1)
    names the hidden index "state" in messages and leaves x out.
    """
    next_x = np.asarray(next_x, dtype=np.int64)
    next_y = np.asarray(next_y, dtype=np.int64)
    next_prob = np.asarray(next_prob, dtype=np.float64)
    observation = np.asarray(observation, dtype=np.float64)
    reward = np.asarray(reward, dtype=np.float64)
    initial_x = np.asarray(initial_x, dtype=np.float64)
    initial_y = np.asarray(initial_y, dtype=np.float64)
    try:
        if next_prob.ndim != 4:
            raise ModelError(f"next_prob must be [A, X, Y, K], got shape {next_prob.shape}",
                             array="next_prob")
        a, x, y, _ = next_prob.shape
        if next_x.shape != next_prob.shape or next_y.shape != next_prob.shape:
            raise ModelError(f"next_x {next_x.shape}, next_y {next_y.shape} and next_prob "
                             f"{next_prob.shape} must have one shape [A, X, Y, K]",
                             array="next_x")
        if observation.ndim != 4 or observation.shape[:3] != (a, x, y):
            raise ModelError(f"observation must be [A={a}, X={x}, Y={y}, O], got {observation.shape}",
                             array="observation")
        if reward.shape != (a, x, y):
            raise ModelError(f"reward must be [A={a}, X={x}, Y={y}], got {reward.shape}",
                             array="reward")
        if initial_x.shape != (x,):
            raise ModelError(f"initial_x must be [X={x}], got {initial_x.shape}", array="initial_x")
        if initial_y.shape == (y,):
            initial_y = np.broadcast_to(initial_y, (x, y)).copy()
        if initial_y.shape != (x, y):
            raise ModelError(f"initial_y must be [Y={y}] or [X={x}, Y={y}], got {initial_y.shape}",
                             array="initial_y")
        if not (0.0 < float(discount) <= 1.0):
            raise ModelError(f"discount must be in (0, 1], got {discount!r}", array="discount",
                             value=discount)
        for nm, ids, hi in (("next_x", next_x, x), ("next_y", next_y, y)):
            bad = (ids < 0) | (ids >= hi)
            if bad.any():
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                at = f"state={i[2]}" if _flat else f"x={i[1]}, y={i[2]}"
                raise ModelError(f"{'next_state' if _flat else nm}: successor id {ids[i]} out of "
                                 f"range [0, {hi}) at action={i[0]}, {at}",
                                 array="next_state" if _flat else nm, index=i,
                                 axes=("action", None, "state", "slot") if _flat
                                 else ("action", "x", "y", "slot"), value=int(ids[i]))
        axes = ("action", None, "state") if _flat else ("action", "x", "y")
        end_axes = ("action", None, "state'") if _flat else ("action", "x'", "y'")
        _check_finite_nonneg("transition", next_prob, axes + ("slot",))
        _check_rows("transition", next_prob.sum(-1), axes, tol)
        _check_finite_nonneg("observation", observation, end_axes + ("obs",))
        # Observation rows only matter where some transition can end; rows of unreachable
        # (a, x', y') may be all-zero in hand-written files, so only reachable rows are checked.
        reach = np.zeros((a, x, y), dtype=bool)
        ai = np.broadcast_to(np.arange(a)[:, None, None, None], next_prob.shape)
        live = next_prob > 0
        reach[ai[live], next_x[live], next_y[live]] = True
        obs_sum = observation.sum(-1)
        _check_rows("observation", np.where(reach, obs_sum, 1.0), end_axes, tol)
        if not np.isfinite(reward).all():
            i = tuple(int(v) for v in np.argwhere(~np.isfinite(reward))[0])
            raise ModelError(f"reward: entry at {_where(axes, i)} is {float(reward[i])!r}",
                             array="reward", index=i, axes=axes, value=float(reward[i]))
        _check_finite_nonneg("initial_x", initial_x, ("x",))
        _check_rows("initial_x", np.array(initial_x.sum()), (), tol)
        init_name, init_axes = ("initial_belief", (None, "state")) if _flat else ("initial_y", ("x", "y"))
        _check_finite_nonneg(init_name, initial_y, init_axes)
        # Only the rows of x values that can start need to be distributions.
        _check_rows(init_name, np.where(initial_x > 0, initial_y.sum(-1), 1.0), init_axes[:1], tol)
    except ModelError as err:
        raise err.with_source(source) from None
    next_prob = _renormalise(next_prob, -1)
    observation = np.where(obs_sum[..., None] > 0, _renormalise(observation, -1), observation)
    # Validated in float64 above; the model itself holds float32 / int32 device arrays.
    return MOMDP(
        next_x=put(next_x, jnp.int32), next_y=put(next_y, jnp.int32),
        next_prob=put(next_prob, jnp.float32),
        observation=put(observation, jnp.float32),
        reward=put(reward, jnp.float32),
        initial_x=put(initial_x / initial_x.sum(), jnp.float32),
        initial_y=put(_renormalise(initial_y, -1), jnp.float32),
        discount=put(float(discount), jnp.float32),
        action_names=tuple(action_names), observation_names=tuple(observation_names),
        x_names=tuple(x_names), y_names=tuple(y_names))


def make_pomdp(transition=None, observation=None, reward=None, discount=0.95, initial_belief=None,
               *, next_state=None, next_prob=None, action_names=(), observation_names=(),
               state_names=(), tol: float = ROW_SUM_TOL, source: str = "model") -> POMDP:
    """Validate and build a flat POMDP.

    Give either a dense `transition` [A, S, S'] or padded lists `next_state`/`next_prob` [A, S, K].
    observation [A, S', O], reward [A, S], initial_belief [S] (uniform when None).
    """
    if transition is not None:
        transition = np.asarray(transition, dtype=np.float64)
        if transition.ndim != 3 or transition.shape[1] != transition.shape[2]:
            raise ModelError(f"transition must be [A, S, S], got {transition.shape}",
                             array="transition", source=source)
        next_state, next_prob = dense_to_successors(transition)
    if next_state is None or next_prob is None:
        raise ModelError("give a transition tensor or next_state/next_prob lists",
                         array="transition", source=source)
    next_state = np.asarray(next_state)
    next_prob = np.asarray(next_prob)
    observation = np.asarray(observation)
    reward = np.asarray(reward)
    s = next_prob.shape[1] if next_prob.ndim == 3 else -1
    if initial_belief is None:
        initial_belief = np.full((max(s, 1),), 1.0 / max(s, 1))
    if next_prob.ndim != 3:
        raise ModelError(f"next_prob must be [A, S, K], got {next_prob.shape}", array="next_prob",
                         source=source)
    if observation.ndim != 3:
        raise ModelError(f"observation must be [A, S, O], got {observation.shape}",
                         array="observation", source=source)
    if reward.ndim != 2:
        raise ModelError(f"reward must be [A, S], got {reward.shape}", array="reward",
                         source=source)
    a = next_prob.shape[0]
    initial_belief = np.asarray(initial_belief)
    for nm, arr, want in (("next_state", next_state.shape, next_prob.shape),
                          ("observation", observation.shape[:2], (a, s)),
                          ("reward", reward.shape, (a, s)),
                          ("initial_belief", initial_belief.shape, (s,))):
        if tuple(arr) != tuple(want):
            dims = {"next_state": f"[A={a}, S={s}, K={next_prob.shape[2]}]",
                    "observation": f"[A={a}, S={s}, O]", "reward": f"[A={a}, S={s}]",
                    "initial_belief": f"[S={s}]"}[nm]
            full = observation.shape if nm == "observation" else arr
            raise ModelError(f"{nm} must be {dims}, got {tuple(full)}", array=nm, source=source)
    m = make_momdp(
        np.zeros_like(next_state)[:, None], next_state[:, None], next_prob[:, None],
        observation[:, None], reward[:, None], np.ones(1), np.asarray(initial_belief)[None],
        discount, action_names=action_names, observation_names=observation_names,
        y_names=state_names, tol=tol, source=source, _flat=True)
    return POMDP(next_state=m.next_y[:, 0], next_prob=m.next_prob[:, 0],
                 observation=m.observation[:, 0], reward=m.reward[:, 0],
                 initial_belief=m.initial_y[0], discount=m.discount,
                 action_names=m.action_names, observation_names=m.observation_names,
                 state_names=m.y_names)


def as_momdp(model) -> MOMDP:
    """A flat POMDP as a MOMDP with one observed value (X = 1, Y = S); a MOMDP unchanged.

    The one POMDP -> MOMDP conversion: jnp ops only, so it also runs on traced leaves (inside jit
    or vmap) and on stacked models (any leading [M] axes are kept).
    """
    if isinstance(model, MOMDP):
        return model
    next_state = jnp.asarray(model.next_state)                               # [..., A, S, K]
    initial_belief = jnp.asarray(model.initial_belief)                       # [..., S]
    return MOMDP(
        next_x=jnp.expand_dims(jnp.zeros_like(next_state), -3),
        next_y=jnp.expand_dims(next_state, -3),
        next_prob=jnp.expand_dims(jnp.asarray(model.next_prob), -3),
        observation=jnp.expand_dims(jnp.asarray(model.observation), -3),
        reward=jnp.expand_dims(jnp.asarray(model.reward), -2),
        initial_x=jnp.ones(initial_belief.shape[:-1] + (1,), initial_belief.dtype),
        initial_y=jnp.expand_dims(initial_belief, -2),
        discount=jnp.asarray(model.discount, jnp.float32), action_names=model.action_names,
        observation_names=model.observation_names, x_names=(), y_names=model.state_names)


def to_flat(model) -> POMDP:
    """A MOMDP as a flat POMDP over s = x * Y + y (x-major). A POMDP unchanged.

    jnp ops only (traceable; leading [M] axes of a stacked model are kept).
    """
    if isinstance(model, POMDP):
        return model
    lead = tuple(model.next_prob.shape[:-4])
    a, x, y, k = model.next_prob.shape[-4:]
    nx, ny = jnp.asarray(model.next_x), jnp.asarray(model.next_y)
    initial_x, initial_y = jnp.asarray(model.initial_x), jnp.asarray(model.initial_y)
    names = ()
    if model.x_names and model.y_names:
        names = tuple(f"{xn}_{yn}" for xn in model.x_names for yn in model.y_names)
    return POMDP(
        next_state=(nx * y + ny).reshape(lead + (a, x * y, k)).astype(jnp.int32),
        next_prob=jnp.asarray(model.next_prob).reshape(lead + (a, x * y, k)),
        observation=jnp.asarray(model.observation).reshape(lead + (a, x * y, -1)),
        reward=jnp.asarray(model.reward).reshape(lead + (a, x * y)),
        initial_belief=(initial_x[..., :, None] * initial_y).reshape(lead + (x * y,)),
        discount=jnp.asarray(model.discount, jnp.float32), action_names=model.action_names,
        observation_names=model.observation_names, state_names=names)


def dense_transition(model) -> np.ndarray:
    """Dense [A, S, S'] transition of a flat POMDP (tests and small problems only)."""
    m = to_flat(model)
    a, s, k = m.next_prob.shape
    t = np.zeros((a, s, s), dtype=np.float64)
    ai = np.broadcast_to(np.arange(a)[:, None, None], (a, s, k))
    si = np.broadcast_to(np.arange(s)[None, :, None], (a, s, k))
    np.add.at(t, (ai, si, np.asarray(m.next_state)), np.asarray(m.next_prob, dtype=np.float64))
    return t


def num_parameters(model) -> int:
    """Number of stored floats (for the docs' size comparisons)."""
    return int(sum(np.asarray(v).size for v in (model.next_prob, model.observation, model.reward)))


# ----------------------------------------------------------------------------------------------
# Validation of replaced values (`model.replace`, `bounds.with_values`).

# Per field: the axis names of one (unstacked) model's array; a stacked model's leading [M] axes
# are named "variant" in messages.
FIELD_AXES = {
    POMDP: dict(next_state=("action", "state", "slot"), next_prob=("action", "state", "slot"),
                observation=("action", "state'", "obs"), reward=("action", "state"),
                initial_belief=("state",), discount=()),
    MOMDP: dict(next_x=("action", "x", "y", "slot"), next_y=("action", "x", "y", "slot"),
                next_prob=("action", "x", "y", "slot"), observation=("action", "x'", "y'", "obs"),
                reward=("action", "x", "y"), initial_x=("x",), initial_y=("x", "y"),
                discount=()),
}


def is_concrete(value) -> bool:
    """True unless `value` is a jax tracer (inside jit / vmap / grad nothing can be checked)."""
    return not isinstance(value, jax.core.Tracer)


def _host(value, dtype=np.float64) -> np.ndarray:
    return np.asarray(value, dtype=dtype)


def check_fields(model, names, *, tol: float = ROW_SUM_TOL, what: str = "replace") -> None:
    """Validate the named array fields of a POMDP / MOMDP (stacked or not) where they are concrete.

    Rules (the constructors' own): probabilities finite and >= 0; every next_prob row and every
    reachable observation row (some live slot ends at its (a, x', y')) sums to 1 within `tol`;
    rewards finite; initial distributions sum to 1 (initial_y rows where initial_x > 0);
    discount in (0, 1]; successor ids inside [0, S) (X, Y). Traced fields are skipped (values
    inside jit cannot be checked). Raises ModelError naming the field and the first bad index,
    its message prefixed by `what`."""
    axes_of = FIELD_AXES[type(model)]
    base_rank = len(axes_of["next_prob"])
    lead = np.ndim(model.next_prob) - base_rank           # stacked variants: leading [M] axes
    if lead < 0:
        raise ModelError(f"{what}: next_prob has shape {np.shape(model.next_prob)}, "
                         f"needs rank {base_rank}", array="next_prob")
    names = [n for n in names if n in axes_of and is_concrete(getattr(model, n))]
    try:
        for name in names:
            axes = ("variant",) * lead + axes_of[name]
            value = getattr(model, name)
            if name in ("next_state", "next_x", "next_y"):
                ids = np.asarray(value)
                hi = (model.num_states if name == "next_state" else
                      model.num_x if name == "next_x" else model.num_y)
                bad = (ids != np.round(ids)) | (ids < 0) | (ids >= hi)
                if bad.any():
                    i = tuple(int(v) for v in np.argwhere(bad)[0])
                    raise ModelError(f"{name}: successor id {ids[i]} at {_where(axes, i)} is not "
                                     f"an integer in [0, {hi})", array=name, index=i, axes=axes,
                                     value=float(ids[i]))
                continue
            arr = _host(value)
            if name == "discount":
                if not np.all((arr > 0.0) & (arr <= 1.0)):
                    i = tuple(int(v) for v in np.argwhere(~((arr > 0.0) & (arr <= 1.0)))[0])
                    raise ModelError(f"discount{' at ' + _where(axes, i) if i else ''} is "
                                     f"{float(arr[i])!r}, must be in (0, 1]", array="discount",
                                     index=i or None, axes=axes, value=float(arr[i]))
                continue
            if name == "reward":
                if not np.isfinite(arr).all():
                    i = tuple(int(v) for v in np.argwhere(~np.isfinite(arr))[0])
                    raise ModelError(f"reward: entry at {_where(axes, i)} is {float(arr[i])!r} "
                                     "(must be finite)", array="reward", index=i, axes=axes,
                                     value=float(arr[i]))
                continue
            _check_finite_nonneg(name, arr, axes)
            if name == "next_prob":
                _check_rows(name, arr.sum(-1), axes[:-1], tol)
            elif name == "observation":
                reach = _reachable(model, lead)
                sums = arr.sum(-1)
                # Unreachable rows may be all-zero; with traced successors, only rows that
                # hold some mass are known to matter.
                _check_rows(name, np.where(sums > 0 if reach is None else reach, sums, 1.0),
                            axes[:-1], tol)
            elif name in ("initial_belief", "initial_x"):
                _check_rows(name, arr.sum(-1), axes[:-1], tol)
            elif name == "initial_y":
                start = (_host(model.initial_x) > 0 if is_concrete(model.initial_x)
                         else np.ones(arr.shape[:-1], bool))
                _check_rows(name, np.where(start, arr.sum(-1), 1.0), axes[:-1], tol)
    except ModelError as err:
        raise err.with_source(what) from None


def _reachable(model, lead: int):
    """[..., A, X, Y] (flat: [..., A, S]) bool: some live slot of action a ends at (x', y'); None
    when the successor arrays are traced."""
    m = as_momdp(model) if isinstance(model, POMDP) else model
    if not all(is_concrete(v) for v in (model.next_prob, m.next_x, m.next_y)):
        return None
    p = _host(m.next_prob)
    nx, ny = np.asarray(m.next_x, np.int64), np.asarray(m.next_y, np.int64)
    a, x, y, _ = p.shape[-4:]
    p, nx, ny = (v.reshape((-1,) + v.shape[-4:]) for v in (p, nx, ny))
    reach = np.zeros((p.shape[0], a, x, y), bool)
    live = p > 0
    mi, ai = np.broadcast_to(np.arange(p.shape[0])[:, None, None, None, None], p.shape), \
        np.broadcast_to(np.arange(a)[None, :, None, None, None], p.shape)
    reach[mi[live], ai[live], nx[live], ny[live]] = True
    shape = tuple(np.shape(model.next_prob)[:lead])
    return reach.reshape(shape + ((a, y) if isinstance(model, POMDP) else (a, x, y)))


def replace_checked(model, **updates):
    """`model.replace(**updates)` that validates what it replaces (`POMDP.replace` and
    `MOMDP.replace` are this function).

    Each replaced array keeps its field's shape (a stacked model's [M] axis included; static
    metadata such as names may change freely), and its concrete values obey `check_fields`; a
    replaced next_prob / next_x / next_y / next_state also re-checks the observation rows it makes
    reachable. Values are stored as given (no renormalisation, no dtype change). Inside jit the
    values are tracers and only their shapes are checked. Raises ModelError naming the field
    and the first offending index."""
    cls = type(model)
    axes_of = FIELD_AXES[cls]
    for name, value in updates.items():
        if name not in axes_of:
            continue
        old, new = np.shape(getattr(model, name)), np.shape(value)
        if old != new:
            raise ModelError(f"replace: {name} must keep its shape {old} "
                             f"({', '.join(axes_of[name]) or 'scalar'}), got {new}", array=name)
    new_model = dataclasses.replace(model, **updates)
    names = set(updates)
    if names & {"next_prob", "next_x", "next_y", "next_state"}:
        names.add("observation")
    if "initial_x" in names:
        names.add("initial_y")
    check_fields(new_model, [n for n in axes_of if n in names], what="replace")
    return new_model


# flax's struct.dataclass installs a plain `dataclasses.replace` as `replace` after the class
# body runs, so the checked version is installed here, after it.
POMDP.replace = replace_checked
MOMDP.replace = replace_checked


# ----------------------------------------------------------------------------------------------
# Batches of same-shape variants (a leading axis M on every leaf) and padded policies.

def stack(models: Sequence):
    """Same-shape variants -> one model whose every leaf has a leading axis [M].

    Works for POMDP, MOMDP and AlphaVectors (pad policies to one N with `pad_alphas` first).
    Static metadata (names) must match, since a stacked model carries one copy of it: drop names
    with `.replace(action_names=(), ...)` where they differ. Raises ModelError naming the first
    variant and field that differ.
    """
    models = list(models)
    if not models:
        raise ModelError("stack: got no models")
    first = models[0]
    if not dataclasses.is_dataclass(first) or not isinstance(first, (POMDP, MOMDP, AlphaVectors)):
        raise ModelError(f"stack: expected POMDP, MOMDP or AlphaVectors, got {type(first).__name__}")
    for i, other in enumerate(models[1:], 1):
        if type(other) is not type(first):
            raise ModelError(f"stack: variant {i} is a {type(other).__name__}, variant 0 a "
                             f"{type(first).__name__}")
        for field in dataclasses.fields(first):
            a, b = getattr(first, field.name), getattr(other, field.name)
            if not field.metadata.get("pytree_node", True):
                if a != b:
                    raise ModelError(f"stack: variant {i} has other {field.name} than variant 0 "
                                     f"(static metadata must match; drop the names to stack)",
                                     array=field.name)
            elif np.shape(a) != np.shape(b):
                hint = (": pad the sets to one size with pad_alphas"
                        if isinstance(first, AlphaVectors) else "")
                raise ModelError(f"stack: variant {i} has {field.name} of shape {np.shape(b)}, "
                                 f"variant 0 {np.shape(a)} (variants must have one shape{hint})",
                                 array=field.name)
    return jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(v) for v in leaves]), *models)


def num_variants(stacked) -> int:
    """M, the length of the leading variant axis of a `stack`ed model or policy."""
    leaves = jax.tree_util.tree_leaves(stacked)
    if not leaves or np.ndim(leaves[0]) == 0:
        raise ModelError("num_variants: not a stacked model (no leading variant axis)")
    return int(np.shape(leaves[0])[0])


def select(stacked, index):
    """Variant `index` of a `stack`ed model or policy (every leaf indexed on its leading axis)."""
    return jax.tree.map(lambda v: v[index], stacked)


def unstack(stacked) -> list:
    """The inverse of `stack`: a list of M single variants."""
    return [select(stacked, i) for i in range(num_variants(stacked))]


def pad_alphas(alphas: AlphaVectors, num_vectors: int) -> AlphaVectors:
    """Pad a set to `num_vectors` rows with padding rows (x = -1, values 0, action 0). NumPy."""
    values = np.asarray(alphas.values, np.float32)
    extra = int(num_vectors) - values.shape[-2]
    if extra < 0:
        raise ModelError(f"pad_alphas: the set has {values.shape[-2]} vectors, more than "
                         f"num_vectors={num_vectors}")
    return AlphaVectors(
        values=np.concatenate([values, np.zeros((extra, values.shape[-1]), np.float32)]),
        action=np.concatenate([np.asarray(alphas.action, np.int32), np.zeros(extra, np.int32)]),
        x=np.concatenate([np.asarray(alphas.x, np.int32), np.full(extra, -1, np.int32)]))


def drop_padding(alphas: AlphaVectors) -> AlphaVectors:
    """The real vectors of one set (rows with x >= 0), as NumPy arrays, order kept."""
    keep = np.asarray(alphas.x) >= 0
    return AlphaVectors(values=np.asarray(alphas.values, np.float32)[keep],
                        action=np.asarray(alphas.action, np.int32)[keep],
                        x=np.asarray(alphas.x, np.int32)[keep])
