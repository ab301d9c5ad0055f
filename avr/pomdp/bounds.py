"""Value bounds for MOMDPs: blind-policy lower bound, fast informed (FIB) upper bound, the
sawtooth upper-bound interpolation, and alpha-vector lower-bound evaluation.

Axis glossary (docs/axes.md): A actions, X observed values, Y hidden values, K successor slots,
O observations, J distinct successor x' of one x (over all actions), L live successor pairs
(x', o) of one (x, a), G rows of one owner in a backup tier, N alpha vectors, U upper-bound
points, B belief points, M variants. A_s / A_o: the static-y actions / the others.

Everything works on a `Prepared` model: the MOMDP's arrays plus host-side index tables that the
point-based backup needs (which x' each successor slot goes to, as a position j in the list of
x' reachable from x). A flat POMDP is a MOMDP with X = 1 (`as_momdp`).

A Prepared is structure plus values. Structure (`INDEX_FIELDS` and the static fields: sizes,
successor ids, the sparsity pattern, live successor pairs, owner tiers, static-y actions) is
built once on the host in NumPy by `prepare` from the model's pattern. Values (rewards,
transition and observation probabilities, discount, initial belief, and the leaves derived from
them: `VALUE_FIELDS`) are float leaves; `with_values` recomputes them with jnp, so it is
jittable and vmappable and variants built inside jit share one structure (docs/solver.md,
"Traced model values").

Both bounds are computed by value iteration started from a bound that holds trivially
(R_min / (1 - discount) below, R_max / (1 - discount) above); the backup operators are monotone,
so every iterate is itself a valid bound and stopping early only loosens it.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from avr.pomdp.model import (MOMDP, POMDP, ROW_SUM_TOL, AlphaVectors, ModelError, as_momdp, put,
                             check_fields, is_concrete, unstack)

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
    """A MOMDP as device arrays plus the successor index tables used by the backups.

    Structure (`INDEX_FIELDS` and the static fields) is built by `prepare` on the host and
    shared by every variant; values (`VALUE_FIELDS`) are float leaves that `with_values`
    rebuilds in jnp (traceable). Change values through `with_values`, not `replace`: it keeps
    the derived leaves (prob_obs, prob_live, rows_p, pl_rows, dense_t, dense_o) consistent."""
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
    # Backup rows grouped by owner ("tiers", see `_owner_tiers`): per tier size G, the owners
    # (positions in succ[x] + [x]) and their row indices into the A * L rows + node + pad row.
    tier_owner: tuple   # of [X, n] int32
    tier_rows: tuple    # of [X, n, G] int32
    # Actions that leave y unchanged and move x independently of y ("static-y": every action of
    # both papers' tasks, RockSample's moves and checks) skip the scatter / gather over slots:
    # their successor rows are b * pl_rows and their expectations read whole rows of values.
    rows_x: Array       # [A_s, X, K] int32  x' of slot k (static actions)
    rows_p: Array       # [A_s, X, K, Y] f32  next_prob, slot-major
    pl_rows: Array      # [A_s, X, L, Y] f32  sum_k prob_live: p(x'_l, o_l | x, y, a)
    discount: Array     # [] f32, a leaf: variants of one structure may differ in it
    observation: Array  # [A, X, Y, O] f32  p(o | a, x', y'), kept so that `with_values` can
                        # rebuild prob_obs when only next_prob changes
    live_o: Array       # [X, A, L] int32  o of the l-th live successor pair (-1: padding)
    pattern_prob: Array  # [A, X, Y, K] bool  slots the index tables were built for
    pattern_obs: Array   # [A, X, Y, O] bool  observation entries the index tables allow
    static_a: tuple = struct.field(pytree_node=False)   # the A_s static-y actions
    other_a: tuple = struct.field(pytree_node=False)    # the others, A_o = A - A_s
    num_groups: int = struct.field(pytree_node=False)      # G: most distinct x' in one row
    singleton_groups: bool = struct.field(pytree_node=False)  # every live group has one slot
    dense: bool = struct.field(pytree_node=False)  # flat and small: backups use dense matmuls
    # The largest discount the caller will give this structure (`prepare(max_discount=...)`):
    # the trial depth, a static loop bound, is resolved from it (`trial_discount`), and
    # `with_values` refuses a concrete discount above it. None: not stated.
    max_discount: Optional[float] = struct.field(pytree_node=False, default=None)

    @property
    def live_n(self) -> int:
        """L: most (x', o) successor pairs that one (x, a) can reach (O for the dense path)."""
        return int(self.live_x.shape[-1])

    @property
    def shape(self):
        a, x, y, k = self.next_prob.shape
        return a, x, y, k, int(self.prob_obs.shape[-1]), int(self.succ.shape[1])


# Structure: built on the host from the pattern, shared by every variant (no variant axis).
INDEX_FIELDS = ("next_x", "next_y", "branch", "succ", "group", "live_x", "live_j", "tier_owner",
                 "tier_rows", "rows_x", "live_o", "pattern_prob", "pattern_obs")
# Values: the model's float arrays and what is derived from them (`with_values` rebuilds these).
VALUE_FIELDS = ("next_prob", "prob_obs", "reward", "initial_x", "initial_y", "dense_t", "dense_o",
                "prob_live", "rows_p", "pl_rows", "discount", "observation")


def batch_axes(pm: Prepared) -> Prepared:
    """`in_axes` for vmapping over a stacked Prepared (`prepare_batch`): float leaves carry the
    variant axis M (0), the shared index tables none (None)."""
    return pm.replace(**{f.name: jax.tree_util.tree_map(
        lambda _: None if f.name in INDEX_FIELDS else 0, getattr(pm, f.name))
        for f in dataclasses.fields(pm) if f.metadata.get("pytree_node", True)})


def _discount(model) -> float:
    return float(np.asarray(model.discount))


def trial_discount(pm: Prepared) -> float:
    """The discount to resolve the trial depth from (`fixed_config(..., discount=...)`,
    `solver.trial_depth`): the stated `max_discount`, else the model's own (concrete) discount.
    A depth resolved from it serves every discount up to it without a recompile. (A stacked
    Prepared without a stated maximum: its variants' largest discount.)"""
    if pm.max_discount is not None:
        return float(pm.max_discount)
    return float(np.max(np.asarray(pm.discount)))


def prepare(model, pattern=None, *, max_discount: Optional[float] = None) -> Prepared:
    """Host-side: validate the discount and build the index tables. POMDP or MOMDP, one variant
    (a `stack`ed model goes to `prepare_batch`).

    pattern: a model of the same shape and the same next_x / next_y whose positive entries
    (next_prob, observation) include the model's: the index tables (live successors, tiers,
    static actions) are built from it, the float leaves from `model`, so that variants with
    different sparsity share one structure (`prepare_batch`, `with_values`).
    max_discount: the largest discount that `with_values` will be given for this structure
    (in [discount, 1)); stored as static metadata (`trial_discount`)."""
    traced = [f"{label}{f.name}" for label, mo in (("", model), ("pattern.", pattern))
              if mo is not None for f in dataclasses.fields(mo)
              if f.metadata.get("pytree_node", True) and not is_concrete(getattr(mo, f.name))]
    if traced:
        raise ModelError(f"prepare: {', '.join(traced)} traced: prepare builds the structure on "
                         "the host from concrete arrays; prepare once outside jit / vmap and put "
                         "traced values on it with with_values(prepared, ...)", array=traced[0])
    m = as_momdp(model)
    if np.ndim(m.next_prob) != 4:
        raise ModelError(f"prepare: got a stacked model (next_prob {np.shape(m.next_prob)}, "
                         "a leading variant axis M): use prepare_batch(models) for one Prepared "
                         "with a variant axis, or prepare(select(models, 0)) and `with_values` "
                         "under vmap", array="next_prob")
    gamma = _discount(m)
    if not (0.0 < gamma < 1.0):
        raise ModelError(f"solver needs a discount in (0, 1) for bounded values, got {gamma!r}")
    if max_discount is not None:
        max_discount = float(max_discount)
        if not (gamma <= max_discount < 1.0):
            raise ModelError(f"prepare: max_discount must be in [discount = {gamma!r}, 1), got "
                             f"{max_discount!r}", array="discount", value=max_discount)
    pat = m if pattern is None else as_momdp(pattern)
    nx = np.asarray(pat.next_x, np.int64)
    ny = np.asarray(pat.next_y, np.int64)
    if pattern is not None and (nx.shape != np.shape(m.next_x) or
                                not np.array_equal(nx, np.asarray(m.next_x)) or
                                not np.array_equal(ny, np.asarray(m.next_y))):
        raise ModelError("prepare: the model's next_x / next_y differ from the pattern's "
                         "(variants must share their successor lists)")
    p = np.asarray(m.next_prob, np.float32)
    obs = np.asarray(m.observation, np.float32)
    p_pat = np.asarray(pat.next_prob, np.float32)
    obs_pat = np.asarray(pat.observation, np.float32)
    if pattern is not None and (np.any((p > 0) & ~(p_pat > 0)) or
                                np.any((obs > 0) & ~(obs_pat > 0))):
        raise ModelError("prepare: the model has positive entries where the pattern has none")
    a_n, x_n, y_n, k_n = p.shape
    live = p_pat > 0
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
    a_ix = np.arange(a_n)[:, None, None, None]
    prob_obs = p[..., None] * obs[a_ix, nx, ny]                               # [A,X,Y,K,O]
    prob_obs_pat = p_pat[..., None] * obs_pat[a_ix, nx, ny]
    dense = x_n == 1 and a_n * y_n * y_n <= DENSE_MAX
    if dense:
        dense_t = np.zeros((a_n, y_n, y_n), np.float32)
        ai = np.broadcast_to(np.arange(a_n)[:, None, None], (a_n, y_n, k_n))
        yi = np.broadcast_to(np.arange(y_n)[None, :, None], (a_n, y_n, k_n))
        np.add.at(dense_t, (ai, yi, ny[:, 0]), p[:, 0])
        dense_o = obs[:, 0]
    else:
        dense_t = dense_o = np.zeros((1, 1, 1), np.float32)
    live_x, live_j, live_o, prob_live = _live_successors(prob_obs_pat, branch, succ, dense,
                                                         prob_obs)
    static_a, rows_x = _static_actions(nx, ny, p_pat)
    other_a = tuple(a for a in range(a_n) if a not in static_a)
    sa = list(static_a)
    rows_p = np.ascontiguousarray(p[sa].transpose(0, 1, 3, 2))             # [S, X, K, Y]
    pl_rows = (np.zeros((len(sa), 1, 1, 1), np.float32) if dense else      # [S, X, L, Y]
               np.ascontiguousarray(prob_live[sa].sum(3).transpose(0, 1, 3, 2)))
    tier_owner, tier_rows = _owner_tiers(live_j, (prob_live > 0).any(axis=(2, 3)).transpose(1, 0, 2),
                                         succ) if not dense else ((), ())
    return Prepared(
        next_x=put(nx, jnp.int32), next_y=put(ny, jnp.int32),
        next_prob=put(p), prob_obs=put(prob_obs, jnp.float32),
        reward=put(m.reward, jnp.float32), branch=put(branch),
        succ=put(succ), group=put(group),
        initial_x=put(m.initial_x, jnp.float32),
        initial_y=put(m.initial_y, jnp.float32), dense_t=put(dense_t),
        dense_o=put(dense_o), live_x=put(live_x), live_j=put(live_j),
        prob_live=put(prob_live), discount=put(gamma, jnp.float32),
        num_groups=num_groups, singleton_groups=singleton, dense=dense,
        tier_owner=tuple(put(t) for t in tier_owner),
        tier_rows=tuple(put(t) for t in tier_rows), rows_x=put(rows_x),
        rows_p=put(rows_p), pl_rows=put(pl_rows), static_a=static_a,
        other_a=other_a, observation=put(obs), live_o=put(live_o),
        pattern_prob=put(p_pat > 0), pattern_obs=put(obs_pat > 0),
        max_discount=max_discount)


def with_values(pm: Prepared, *, next_prob=None, observation=None, reward=None, discount=None,
                initial_x=None, initial_y=None, initial_belief=None,
                tol: float = ROW_SUM_TOL) -> Prepared:
    """The Prepared `pm` with new model values on its structure: jnp only, so jittable and
    vmappable (values may be tracers built inside jit; `pm` is one variant, no [M] axis).

        pm = prepare(tiger(), max_discount=0.99)
        cfg = fixed_config(trials, None, trial_discount(pm), y_n)       # depth for any g <= 0.99
        solve = lambda acc: solve_fixed(with_values(pm, observation=tiger_obs(acc)), key, cfg, ...)
        jax.vmap(solve)(accs)

    Fields (None: keep pm's), in the MOMDP's shapes or, for a flat model (X = 1), the POMDP's:
    next_prob [A, X, Y, K] | [A, S, K], observation [A, X, Y, O] | [A, S, O], reward [A, X, Y] |
    [A, S], discount [], initial_x [X], initial_y [X, Y], initial_belief [S] (flat only).
    Successor ids (next_x / next_y) are structure and cannot change.

    The structure rule: positive next_prob / observation entries must lie inside the pattern the
    structure was built from (`prepare(model, pattern=...)`: its positive entries); an entry
    becoming zero is fine. Concrete values are checked here (ModelError naming the field and
    index): probabilities finite and >= 0, rows summing to 1 within `tol` (observation rows where
    a live slot ends), the pattern, the discount in (0, 1) and at most `pm.max_discount`. Traced
    values cannot be checked; every given probability row (and initial distribution) is
    renormalised in the graph, rows summing to 0 kept, so a positive parameterisation such as
    exp(logits) need not be normalised. The leaves derived from the values (prob_obs, prob_live,
    rows_p, pl_rows, dense_t, dense_o) are recomputed: `prepare`'s NumPy construction twinned in
    jnp."""
    if np.ndim(pm.next_prob) != 4:
        raise ModelError(f"with_values: pm is stacked (next_prob {np.shape(pm.next_prob)}): call "
                         "it on one variant, e.g. under jax.vmap(..., in_axes=batch_axes(pm))",
                         array="next_prob")
    a_n, x_n, y_n, k_n = pm.next_prob.shape
    o_n = int(pm.observation.shape[-1])
    flat = x_n == 1
    want = dict(next_prob=((a_n, x_n, y_n, k_n), (a_n, y_n, k_n)),
                observation=((a_n, x_n, y_n, o_n), (a_n, y_n, o_n)),
                reward=((a_n, x_n, y_n), (a_n, y_n)), discount=((), ()),
                initial_x=((x_n,), None), initial_y=((x_n, y_n), None),
                initial_belief=(None, (y_n,)))
    given = dict(next_prob=next_prob, observation=observation, reward=reward, discount=discount,
                 initial_x=initial_x, initial_y=initial_y, initial_belief=initial_belief)
    given = {k: v for k, v in given.items() if v is not None}
    if "initial_belief" in given:
        if not flat:
            raise ModelError(f"with_values: initial_belief is for flat models (X = 1); this one "
                             f"has X = {x_n}: give initial_x / initial_y", array="initial_belief")
        if "initial_y" in given:
            raise ModelError("with_values: give initial_belief or initial_y, not both",
                             array="initial_belief")
    # -> MOMDP-shaped values; flat forms (X = 1) gain the x axis after the action axis.
    vals = {}
    for name, v in given.items():
        shape = np.shape(v)
        full, flat_shape = want[name]
        if full is not None and shape == full:
            vals[name] = v
        elif flat and flat_shape is not None and shape == flat_shape:
            xp = np if is_concrete(v) else jnp
            vals[name] = xp.expand_dims(xp.asarray(v), 0 if name == "initial_belief" else 1)
        else:
            shapes = " or ".join(str(s_) for s_ in (full, flat_shape if flat else None)
                                 if s_ is not None)
            raise ModelError(f"with_values: {name} must have shape {shapes}, got {shape}",
                             array=name)
    if "initial_belief" in vals:
        vals["initial_y"] = vals.pop("initial_belief")
    _check_values(pm, vals, tol, flat)
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    new = {k: f32(v) for k, v in vals.items()}
    if "next_prob" in new:
        new["next_prob"] = _rows_normalised(new["next_prob"])
    if "observation" in new:
        new["observation"] = _rows_normalised(new["observation"])
    if "initial_x" in new:
        new["initial_x"] = _rows_normalised(new["initial_x"])
    if "initial_y" in new:
        new["initial_y"] = _rows_normalised(new["initial_y"])
    if "next_prob" in new or "observation" in new:
        new.update(_derived(pm, new.get("next_prob", pm.next_prob),
                            new.get("observation", pm.observation)))
    return pm.replace(**new)


def _rows_normalised(v: Array) -> Array:
    """v / v.sum(-1) per row; rows summing to 0 stay 0 (unreachable observation rows)."""
    total = jnp.sum(v, axis=-1, keepdims=True)
    return jnp.where(total > 0, v / jnp.where(total > 0, total, 1.0), v)


def _derived(pm: Prepared, p: Array, obs: Array) -> dict:
    """The leaves `prepare` derives from next_prob p [A, X, Y, K] and observation obs
    [A, X, Y, O] on pm's structure, in jnp (its NumPy construction, twinned)."""
    a_n, x_n, y_n, k_n = p.shape
    a_ix = jnp.arange(a_n)[:, None, None, None]
    prob_obs = p[..., None] * obs[a_ix, pm.next_x, pm.next_y]                 # [A, X, Y, K, O]
    out = dict(next_prob=p, observation=obs, prob_obs=prob_obs)
    if pm.dense:
        ai = jnp.broadcast_to(jnp.arange(a_n)[:, None, None], (a_n, y_n, k_n))
        yi = jnp.broadcast_to(jnp.arange(y_n)[None, :, None], (a_n, y_n, k_n))
        out["dense_t"] = jnp.zeros((a_n, y_n, y_n), p.dtype).at[ai, yi, pm.next_y[:, 0]].add(
            p[:, 0])                                                          # [A, Y, Y']
        out["dense_o"] = obs[:, 0]                                            # [A, Y', O]
    else:
        live_o = jnp.swapaxes(pm.live_o, 0, 1)                                # [A, X, L]
        live_j = jnp.swapaxes(pm.live_j, 0, 1)
        l_n = live_o.shape[-1]
        ok = live_o >= 0
        po = jnp.take_along_axis(prob_obs, jnp.broadcast_to(
            jnp.maximum(live_o, 0)[:, :, None, None, :], (a_n, x_n, y_n, k_n, l_n)), -1)
        hit = (pm.branch[..., None] == live_j[:, :, None, None, :]) & ok[:, :, None, None, :]
        prob_live = jnp.where(hit, po, 0.0)                                   # [A, X, Y, K, L]
        out["prob_live"] = prob_live
    sa = np.asarray(pm.static_a, np.int64)
    out["rows_p"] = jnp.transpose(p[sa], (0, 1, 3, 2))                        # [A_s, X, K, Y]
    if not pm.dense:
        out["pl_rows"] = jnp.transpose(out["prob_live"][sa].sum(3), (0, 1, 3, 2))  # [A_s,X,L,Y]
    return out


def _check_values(pm: Prepared, vals: dict, tol: float, flat: bool) -> None:
    """with_values' host-boundary checks of the concrete values in vals (MOMDP shapes)."""
    if "discount" in vals and is_concrete(vals["discount"]):
        g = float(np.asarray(vals["discount"]))
        top = pm.max_discount
        if not (0.0 < g < 1.0) or (top is not None and g > top):
            rule = f"(0, {top!r}] (max_discount)" if top is not None else "(0, 1)"
            raise ModelError(f"with_values: discount {g!r} is outside {rule}", array="discount",
                             value=g)
    probs = {k: vals[k] for k in ("next_prob", "observation") if k in vals}
    # The model these values make, for the constructors' rules (check_fields).
    cur = lambda k: vals.get(k, getattr(pm, k))
    view = MOMDP(next_x=pm.next_x, next_y=pm.next_y, next_prob=cur("next_prob"),
                 observation=cur("observation"), reward=cur("reward"),
                 initial_x=cur("initial_x"), initial_y=cur("initial_y"),
                 discount=cur("discount"))
    names = [k for k in vals if k != "discount"] + (["observation"] if "next_prob" in vals
                                                     else [])
    if flat:
        view = POMDP(next_state=view.next_y[:, 0], next_prob=view.next_prob[:, 0],
                     observation=view.observation[:, 0], reward=view.reward[:, 0],
                     initial_belief=view.initial_y[0], discount=view.discount)
        names = ["initial_belief" if k == "initial_y" else k for k in names if k != "initial_x"]
    check_fields(view, sorted(set(names)), tol=tol, what="with_values")
    for name, v in probs.items():
        pattern = pm.pattern_prob if name == "next_prob" else pm.pattern_obs
        if not (is_concrete(v) and is_concrete(pattern)):
            continue
        arr = np.asarray(v)
        outside = (arr > 0) & ~np.asarray(pattern)
        if outside.any():
            i = tuple(int(j) for j in np.argwhere(outside)[0])
            value = float(arr[i])
            axes = (("action", "x", "y", "slot") if name == "next_prob" else
                    ("action", "x'", "y'", "obs"))
            if flat:
                i, axes = i[:1] + i[2:], axes[:1] + (("state", "slot") if name == "next_prob"
                                                     else ("state'", "obs"))
            where = ", ".join(f"{n}={j}" for n, j in zip(axes, i))
            raise ModelError(f"with_values: {name} is positive at {where}, where the structure's "
                             "pattern is zero (a value may become zero, not appear): prepare the "
                             "structure with a pattern that has the entry, prepare(model, "
                             "pattern=...)", array=name, index=i, axes=axes, value=value)


def _static_actions(nx: np.ndarray, ny: np.ndarray, p: np.ndarray):
    """Actions whose live slots keep y (y' = y) and whose slot k has one x' for all y.
    nx, ny, p [A, X, Y, K] -> (static actions, x' per slot [S, X, K])."""
    a_n, x_n, y_n, k_n = p.shape
    live = p > 0
    keeps_y = np.all(~live | (ny == np.arange(y_n)[None, None, :, None]), axis=(1, 2, 3))
    first = np.argmax(live, axis=2)                                          # [A, X, K]
    x0 = np.take_along_axis(nx, first[:, :, None, :], 2)[:, :, 0]            # [A, X, K]
    x0 = np.where(live.any(2), x0, np.arange(x_n)[None, :, None])
    same_x = np.all(~live | (nx == x0[:, :, None, :]), axis=(1, 2, 3))
    static = tuple(int(a) for a in np.nonzero(keeps_y & same_x)[0])
    return static, x0[list(static)].astype(np.int32)


def merge_actions(pm: "Prepared", parts):
    """Reassemble per-action results in action order -> [A, ...]. parts: [static [S, ...],
    other [N, ...]], either left out when its action set is empty."""
    if len(parts) == 1:
        return parts[0]
    order = np.argsort(np.asarray(pm.static_a + pm.other_a))
    return jnp.concatenate(parts, axis=0)[order]


def _owner_tiers(live_j: np.ndarray, ok: np.ndarray, succ: np.ndarray):
    """Group the rows of a backup at x by their owner, for the bound products.

    A backup at x scores its A * L successor rows (row a * L + l, owned by succ[x, live_j]) plus
    the node's own row (index A * L, owned by x: its position in succ[x] + [x]) against the
    vectors / points of each row's owner. Scoring each owner's rows in one product reads every
    owner's vectors once (RockSample: 12 of the 16 actions stay at x, so one owner holds 23 of
    the 33 rows). Owners of x are ranked by their row count; tier t holds the t-th largest group
    of every x, padded to the largest such group (G_t) with the pad row A * L + 1. Tiers of one
    size are stacked. live_j, ok [X, A, L], succ [X, J] -> (owners [X, n], rows [X, n, G]) per
    distinct G.
    """
    x_n, a_n, l_n = live_j.shape
    j_n = succ.shape[1]
    node, pad = a_n * l_n, a_n * l_n + 1
    groups = []                                   # per x: [(owner, [rows])] by size, desc
    for x in range(x_n):
        here = np.nonzero(succ[x] == x)[0]
        rows_of = {int(here[0]) if len(here) else j_n: [node]}
        for r in np.nonzero(ok[x].reshape(-1))[0]:
            rows_of.setdefault(int(live_j[x].reshape(-1)[r]), []).append(int(r))
        groups.append(sorted(rows_of.items(), key=lambda kv: (-len(kv[1]), kv[0])))
    n_tiers = max(len(g) for g in groups)
    sizes = [max(len(g[t][1]) if t < len(g) else 0 for g in groups) for t in range(n_tiers)]
    owners, rows = [], []
    for g_size in sorted(set(sizes), reverse=True):
        ts = [t for t in range(n_tiers) if sizes[t] == g_size]
        own = np.full((x_n, len(ts)), j_n, np.int32)         # unused tiers: owner x, pad rows
        idx = np.full((x_n, len(ts), g_size), pad, np.int32)
        for x, g in enumerate(groups):
            for i, t in enumerate(ts):
                if t < len(g):
                    own[x, i] = g[t][0]
                    idx[x, i, :len(g[t][1])] = g[t][1]
        owners.append(own)
        rows.append(idx)
    return owners, rows


def prepare_batch(models) -> Prepared:
    """Stack M same-shape variants (differing in rewards, probabilities, discount, initial
    belief) into one Prepared whose float leaves lead with M and whose index tables, built once
    from the union of the variants' positive entries, are shared (`batch_axes`).

    models: a sequence of POMDPs / MOMDPs, or one `stack`ed model (leading axis M)."""
    if isinstance(models, (POMDP, MOMDP)):
        base = 3 if isinstance(models, POMDP) else 4
        if np.ndim(models.next_prob) != base + 1:
            raise ModelError(f"prepare_batch: a single model needs a leading variant axis M "
                             f"(`stack`), got next_prob of shape {np.shape(models.next_prob)}",
                             array="next_prob")
        models = unstack(models)
    models = [as_momdp(m) for m in models]
    if not models:
        raise ModelError("prepare_batch: no models given")
    first = models[0]
    for i, m in enumerate(models):
        for name in ("next_x", "next_y", "next_prob", "observation", "reward", "initial_y"):
            if np.shape(getattr(m, name)) != np.shape(getattr(first, name)):
                raise ModelError(f"prepare_batch: variant {i} has {name} of shape "
                                 f"{np.shape(getattr(m, name))}, variant 0 "
                                 f"{np.shape(getattr(first, name))}")
        if not (np.array_equal(np.asarray(m.next_x), np.asarray(first.next_x)) and
                np.array_equal(np.asarray(m.next_y), np.asarray(first.next_y))):
            raise ModelError(f"prepare_batch: variant {i}'s successor lists (next_x / next_y) "
                             "differ from variant 0's")
        gamma = _discount(m)
        if not (0.0 < gamma < 1.0):
            raise ModelError(f"prepare_batch: variant {i} has discount {gamma!r}; the solver "
                             "needs one in (0, 1) for bounded values", array="discount",
                             value=gamma)
    union = first.replace(
        next_prob=np.mean([np.asarray(m.next_prob, np.float64) for m in models], 0),
        observation=np.mean([np.asarray(m.observation, np.float64) for m in models], 0))
    # The structure once, from the union; every variant's values put on it under one vmap
    # (per-variant host preparation grew with the batch: 15 s of 34 s at 256 VPR variants).
    pm = prepare(first, pattern=union)
    # (stacked in NumPy: a jnp.stack of M operands compiles a program per M)
    values = {f: jnp.asarray(np.stack([np.asarray(getattr(m, f), np.float32) for m in models]))
              for f in ("next_prob", "observation", "reward", "initial_x", "initial_y",
                        "discount")}                                          # each [M, ...]
    return _put_values_batch(pm, values)


@jax.jit
def _put_values_batch(pm: Prepared, values: dict) -> Prepared:
    """`_put_values` vmapped over values [M, ...]; one program (op-by-op dispatch compiled ~60
    primitives per M: 6 s on the loaded 2-core VM)."""
    return jax.vmap(_put_values, in_axes=(None, 0), out_axes=batch_axes(pm))(pm, values)


def _put_values(pm: Prepared, values: dict) -> Prepared:
    """pm with `values` (MOMDP-shaped, already valid and inside pm's pattern) and the leaves
    derived from them; no checks, no renormalisation (prepare_batch's values are the models')."""
    new = dict(values)
    new.update(_derived(pm, values["next_prob"], values["observation"]))
    return pm.replace(**new)


def _live_successors(prob_obs: np.ndarray, branch: np.ndarray, succ: np.ndarray, dense: bool,
                     values: np.ndarray = None):
    """The successor pairs (x', o) that each (x, a) reaches with positive probability from some y.

    A backup at (x, b) only needs these L rows per action instead of all J x O pairs (Tag with
    the robot observed: L = 3 of J x O = 150; RockSample: 2 of 12). Returns live_x [X, A, L] (x' of
    each pair, x itself for padding), live_j [X, A, L] (its position in succ[x]), live_o
    [X, A, L] (its observation, -1 for padding) and prob_live [A, X, Y, K, L] (prob_obs of slot
    k towards pair l; zero for padding). The dense path (X = 1) keeps all O observations as its rows.
    The pairs come from the positive entries of prob_obs; prob_live holds `values` (default
    prob_obs), which must be zero wherever prob_obs is."""
    values = prob_obs if values is None else values
    a_n, x_n, y_n, k_n, o_n = prob_obs.shape
    j_n = succ.shape[1]
    if dense:
        z = np.zeros((1, a_n, o_n), np.int32)
        return z, z, np.full((1, 1, 1), -1, np.int32), np.zeros((1, 1, 1, 1, 1), np.float32)
    a_i, x_i, y_i, k_i, o_i = np.nonzero(prob_obs > 0)
    mask = np.zeros((a_n, x_n, j_n * o_n), bool)
    mask[a_i, x_i, branch[a_i, x_i, y_i, k_i] * o_n + o_i] = True
    l_n = max(int(mask.sum(-1).max(initial=1)), 1)
    order = np.argsort(~mask, axis=-1, kind="stable")[..., :l_n]           # [A, X, L] live first
    ok = np.take_along_axis(mask, order, -1)
    live_j, live_o = order // o_n, order % o_n
    live_x = np.where(ok, succ[np.arange(x_n)[None, :, None], live_j],
                      np.arange(x_n)[None, :, None]).transpose(1, 0, 2)      # [X, A, L]
    po = np.take_along_axis(values, np.broadcast_to(
        live_o[:, :, None, None, :], (a_n, x_n, y_n, k_n, l_n)), -1)        # [A, X, Y, K, L]
    hit = branch[..., None] == live_j[:, :, None, None, :]
    prob_live = np.where(hit & ok[:, :, None, None, :], po, 0.0).astype(np.float32)
    live_j = np.where(ok, live_j, 0).transpose(1, 0, 2)                       # [X, A, L]
    live_o = np.where(ok, live_o, -1).transpose(1, 0, 2)                      # [X, A, L]
    return live_x.astype(np.int32), live_j.astype(np.int32), live_o.astype(np.int32), prob_live


def _value_scale(pm: Prepared) -> Array:
    r = pm.reward
    return (jnp.max(r) - jnp.min(r) + 1e-6) / (1.0 - pm.discount)


def _expect_next(pm: Prepared, value: Array) -> Array:
    """sum_k p(x', y' | x, y, a) value[., x', y'] -> [A, X, Y], for a value per action
    [A, X, Y] or one value [X, Y] for all. Static-y actions read rows value[x'] (no gather
    over y: RockSample_11_11's bounds 5x faster); the others gather (a, x', y') entries."""
    a_n, x_n, y_n = pm.reward.shape
    per_action = value.ndim == 3
    parts = []
    if pm.static_a:
        sa = np.asarray(pm.static_a)
        rows = value[sa[:, None, None], pm.rows_x] if per_action else value[pm.rows_x]  # [S,X,K,Y]
        parts.append(jnp.sum(pm.rows_p * rows, axis=2))                      # [S, X, Y]
    if pm.other_a:
        oa = np.asarray(pm.other_a)
        nx, ny = pm.next_x[oa], pm.next_y[oa]                                # [N, X, Y, K]
        if per_action:    # one flat gather index: faster than a 3-index gather on CPU
            idx = (jnp.asarray(oa)[:, None, None, None] * x_n + nx) * y_n + ny
        else:
            idx = nx * y_n + ny
        parts.append(jnp.sum(pm.next_prob[oa] * value.reshape(-1)[idx], axis=-1))
    return merge_actions(pm, parts)


def max_over_actions(q: Array) -> Array:
    """max_a q[a] for q [A, ...] as A - 1 elementwise maxima: XLA's CPU reduction over a leading
    axis is ~15x slower (RockSample_11_11, [16, 122, 2048]: 27 ms against 1.9 ms)."""
    return jax.lax.fori_loop(1, q.shape[0], lambda a, m: jnp.maximum(m, q[a]), q[0])


def _iterate(step, init, scale, max_iters, discount, every: int = 8):
    """Iterate `step` from `init` until converged or `max_iters` (may be traced) steps.
    -> (q, converged [] bool)."""
    # A contraction's distance to its fixed point is at most delta / (1 - discount): stop when
    # that is below BOUND_ITER_RTOL * scale. delta is measured on every `every`-th step only
    # (the full reduction costs about as much as a RockSample_11_11 step).
    tol = BOUND_ITER_RTOL * scale * (1.0 - discount)

    def cond(c):
        i, _, delta = c
        return (i < max_iters) & (delta > tol)

    def body(c):
        i, q, _ = c
        q = jax.lax.fori_loop(0, every - 1, lambda _, v: step(v), q)
        q2 = step(q)
        return i + every, q2, jnp.max(jnp.abs(q2 - q))

    _, q, delta = jax.lax.while_loop(cond, body, (0, init, jnp.asarray(jnp.inf, init.dtype)))
    return q, delta <= tol


def absorbing_rows(pm: Prepared) -> Array:
    """[A, X, Y] bool: action a keeps (x, y) where it is with probability 1, read from the
    structure (every slot with mass leads back to (x, y)), not from a float sum. Corridor ends,
    terminal states, Tiger's listen, RockSample's checks and moves into a wall."""
    a_n, x_n, y_n = pm.reward.shape
    xs = jnp.arange(x_n)[None, :, None, None]
    ys = jnp.arange(y_n)[None, None, :, None]
    same = (pm.next_x == xs) & (pm.next_y == ys)                              # [A, X, Y, K]
    return jnp.all(same | (pm.next_prob <= 0), axis=-1) & jnp.any(same & (pm.next_prob > 0), -1)


def _blind_step(pm: Prepared):
    """alpha[a] <- R_a + discount T_a alpha[a], with the rows that a keeps in place set to their
    exact value R / (1 - discount) (the iteration alone needs ~log(eps) / log(discount) steps
    there: 14,000 at 0.999, where it stopped 0.09 short at a terminal state)."""
    stay = absorbing_rows(pm)
    exact = pm.reward / (1.0 - pm.discount)
    return lambda q: jnp.where(stay, exact, pm.reward + pm.discount * _expect_next(pm, q))


def _absorbing_upper(pm: Prepared, step):
    """An upper-bound step (QMDP or FIB) with the rows that an action keeps in place solved.

    At a state s, let M be the largest plain-step Q over the actions that leave s (each >= Q*,
    as the step is monotone from a valid bound) and r the largest reward of those that keep s.
    V(s) = max(M, r + discount V(s)) has the fixed point max(M, r / (1 - discount)), which is
    >= V*(s) = max(M*, r / (1 - discount)); the actions that keep s get R + discount V(s).
    (A plain step lowers those rows by a factor of discount per step only: at 0.999 the upper
    bound at a terminal state stayed 0.09 above 0 after the iteration budget.) The minimum with
    the plain step keeps every entry a valid upper bound."""
    stay = absorbing_rows(pm)
    r_stay = max_over_actions(jnp.where(stay, pm.reward, -jnp.inf))          # [X, Y]

    def solved(q):
        plain = step(q)
        leave = max_over_actions(jnp.where(stay, -jnp.inf, plain))           # [X, Y]
        v = jnp.maximum(leave, r_stay / (1.0 - pm.discount))
        return jnp.where(stay, jnp.minimum(plain, pm.reward + pm.discount * v[None]), plain)
    return solved


def _qmdp_step(pm: Prepared):
    return _absorbing_upper(pm, lambda q: pm.reward + pm.discount * _expect_next(pm, max_over_actions(q)))


def _fib_step(pm: Prepared):
    """The FIB operator on Q [A, X, Y] (QMDP's when every (x', o) group has one slot)."""
    a_n, x_n, y_n = pm.reward.shape
    if pm.singleton_groups:
        return _qmdp_step(pm)
    if not pm.dense:
        idx = pm.next_x * y_n + pm.next_y                                     # [A, X, Y, K]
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
        return _absorbing_upper(pm, step_live)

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
    return _absorbing_upper(pm, step)


_STEPS = {"blind": _blind_step, "qmdp": _qmdp_step, "fib": _fib_step}


def bound_start(pm: Prepared, kind: str) -> Array:
    """The trivially valid start of a bound iteration: R_min / (1 - discount) for the blind
    (lower) bound, R_max / (1 - discount) for QMDP and FIB (upper). -> [A, X, Y]"""
    r = jnp.min(pm.reward) if kind == "blind" else jnp.max(pm.reward)
    return jnp.full(pm.reward.shape, r / (1.0 - pm.discount))


@partial(jax.jit, static_argnames=("kind",))
def bound_iterations(pm: Prepared, q: Array, max_iters: Array, *, kind: str):
    """Continue a bound iteration ("blind", "qmdp" or "fib") from q [A, X, Y] for at most
    max_iters steps -> (q, converged). The operators are monotone and q starts from a valid
    bound (`bound_start`, or for FIB the QMDP bound, which FIB's operator only lowers), so every
    iterate is a valid bound: a caller short of time may stop after any call."""
    return _iterate(_STEPS[kind](pm), q, _value_scale(pm), max_iters, pm.discount)


def blind_lower(pm: Prepared, max_iters: int = BOUND_MAX_ITERS) -> Array:
    """Value of each blind policy "always a": alpha[a] = R_a + discount T_a alpha[a]. -> [A, X, Y].

    Iterated up from min(R) / (1 - discount), so each iterate is a lower bound of the policy value.
    """
    return bound_iterations(pm, bound_start(pm, "blind"), max_iters, kind="blind")[0]


def fib_upper(pm: Prepared, max_iters: int = BOUND_MAX_ITERS) -> Array:
    """Fast informed bound Q-values [A, X, Y] (Hauskrecht 2000), observation = (x', o).

    Q(a, s) = R(a, s) + discount sum_{x', o} max_a' sum_{slots to x'} p(s'|s,a) p(o|a,s') Q(a', s').
    When every (x', o) group of a row has a single slot the max moves inside and FIB equals QMDP,
    which is computed directly (RockSample: deterministic moves, K = 1).
    """
    return bound_iterations(pm, bound_start(pm, "fib"), max_iters, kind="fib")[0]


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
