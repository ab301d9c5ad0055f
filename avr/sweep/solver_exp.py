"""`experiment: solver`: variants of one POMDP solved and evaluated as one pure function of
(leaves, seed), vmapped over the variants M of a chunk.

The base model comes from a file (`problem:`, a small flat .pomdp/.pomdpx, kept dense) or a
generator (`generator: {name: tiger | rocksample, params: {...}}`). The vmapped leaves change it
per run:

    reward      R -> reward_scale R + reward_offset
    discount    gamma (default: the model's)
    observation O -> (1 - e) O + e / |O|      e = observation_noise

and each run returns: `lower` (the fixed-budget point-based value at b0, a valid lower bound),
`upper` (the QMDP value at b0, an upper bound), `return_mean` / `return_sem` (discounted return of
the greedy one-step-lookahead policy over `eval.episodes` simulated episodes of `eval.horizon`
steps). Shape-setting keys (problem, generator, solver, eval) split a sweep into groups.

Solver backend: avr.pomdp.batch's fixed-budget PBVI on dense models (`solve_one`, vmapped here).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, NamedTuple

import numpy as np

from avr.config import SolverExperiment

# Dotted keys whose values are leaves of the batched call (all other keys set shapes).
VMAPPED = ("model.reward_scale", "model.reward_offset", "model.discount",
           "model.observation_noise")
METRICS = ("lower", "upper", "return_mean", "return_sem")
# Dense arrays [A, S, S] above this many states would not fit a batched call on a CPU.
MAX_DENSE_STATES = 2048
QMDP_ITERS = 2000          # fixed VI sweeps for the QMDP upper bound (gamma <= 0.99: error < 1e-8 R)


class Prepared(NamedTuple):
    base: object                      # avr.pomdp.batch.DenseModel (unbatched)
    discount: float                   # the base model's discount
    run: object                       # (leaves: dict of [] arrays, seed: [] int) -> dict of []


def _base_model(cfg: SolverExperiment, source: str):
    from avr.config import ConfigError
    from avr.pomdp import batch
    from avr.pomdp.model import POMDP, to_flat
    if cfg.generator is not None:
        name, params = cfg.generator.name, dict(cfg.generator.params)
        try:
            if name == "tiger":
                return batch.tiger_variant(**params)
            from avr.problems.rocksample import rocksample
            model = rocksample(**{k: int(v) if float(v).is_integer() else v
                                  for k, v in params.items()})
        except TypeError as err:
            raise ConfigError(f"{source}: 'generator.params' {params}: {err}") from None
    else:
        from avr.pomdp.io import load_model
        path = Path(cfg.problem)
        if not path.is_file():
            raise ConfigError(f"{source}: 'problem' = {cfg.problem!r}: no such file")
        model = load_model(path)
    model = to_flat(model) if not isinstance(model, POMDP) else model
    if model.num_states > MAX_DENSE_STATES:
        raise ConfigError(f"{source}: the problem has {model.num_states} states; the batched "
                          f"dense solver takes at most {MAX_DENSE_STATES}")
    return batch.make_dense(model)


def transform(base, leaves: Dict[str, object]):
    """The base DenseModel changed by one run's leaves (all [] arrays)."""
    import jax.numpy as jnp
    noise = leaves["model.observation_noise"]
    n_obs = base.observation.shape[-1]
    return base.replace(
        reward=leaves["model.reward_scale"] * base.reward + leaves["model.reward_offset"],
        discount=jnp.asarray(leaves["model.discount"], jnp.float32),
        observation=(1.0 - noise) * base.observation + noise / n_obs)


def qmdp_value(m) -> object:
    """QMDP upper bound at b0: max_a sum_s b0(s) Q_MDP(s, a), Q_MDP by fixed-count VI. -> []."""
    import jax
    import jax.numpy as jnp

    def sweep(_, v):
        q = m.reward + m.discount * jnp.einsum("ast,t->as", m.transition, v)
        return q.max(0)
    v = jax.lax.fori_loop(0, QMDP_ITERS, sweep, jnp.zeros(m.reward.shape[1]))
    q = m.reward + m.discount * jnp.einsum("ast,t->as", m.transition, v)      # [A, S]
    return jnp.max(q @ m.initial)


def greedy_returns(m, alphas, key, episodes: int, horizon: int):
    """Discounted returns [E] of the one-step-lookahead policy on alphas [N, S]."""
    import jax
    import jax.numpy as jnp
    # g[a, o, n, s] = gamma sum_s' T[a, s, s'] O[a, s', o] alpha_n(s'), computed once.
    g = m.discount * jnp.einsum("ast,ato,nt->aons", m.transition, m.observation, alphas)

    def act(b):
        scores = jnp.einsum("aons,s->aon", g, b)                                # [A, O, N]
        return jnp.argmax(m.reward @ b + scores.max(-1).sum(-1))

    def episode(k):
        k0, k1 = jax.random.split(k)
        s0 = jax.random.categorical(k0, jnp.log(jnp.maximum(m.initial, 1e-30)))

        def step(carry, kt):
            s, b, disc, total = carry
            ks, ko = jax.random.split(kt)
            a = act(b)
            total = total + disc * m.reward[a, s]
            s2 = jax.random.categorical(ks, jnp.log(jnp.maximum(m.transition[a, s], 1e-30)))
            o = jax.random.categorical(ko, jnp.log(jnp.maximum(m.observation[a, s2], 1e-30)))
            post = (b @ m.transition[a]) * m.observation[a, :, o]
            b = post / jnp.maximum(post.sum(), 1e-30)
            return (s2, b, disc * m.discount, total), None

        init = (s0, m.initial, jnp.asarray(1.0, jnp.float32), jnp.asarray(0.0, jnp.float32))
        (_, _, _, total), _ = jax.lax.scan(step, init, jax.random.split(k1, horizon))
        return total
    return jax.vmap(episode)(jax.random.split(key, episodes))


def make(cfg: SolverExperiment, source: str = "spec") -> Prepared:
    """Host side, once per group: the base model and the single-run pure function."""
    from avr.pomdp import batch
    base = _base_model(cfg, source)
    sv, ev = cfg.solver, cfg.eval

    def run(leaves, seed):
        import jax
        import jax.numpy as jnp
        m = transform(base, leaves)
        k_solve, k_sim = jax.random.split(jax.random.key(seed))
        lower, alphas = batch.solve_one(m, k_solve, num_beliefs=sv.beliefs, iters=sv.iters,
                                        expansions=sv.expansions)
        ret = greedy_returns(m, alphas, k_sim, ev.episodes, ev.horizon)
        return dict(lower=lower, upper=qmdp_value(m), return_mean=ret.mean(),
                    return_sem=ret.std() / jnp.sqrt(ev.episodes))
    return Prepared(base=base, discount=float(np.asarray(base.discount)), run=run)


def leaves_of(cfg: SolverExperiment, prepared: Prepared) -> Dict[str, float]:
    """One run's leaf values (the discount defaults to the model's)."""
    m = cfg.model
    return {"model.reward_scale": m.reward_scale, "model.reward_offset": m.reward_offset,
            "model.discount": prepared.discount if m.discount is None else m.discount,
            "model.observation_noise": m.observation_noise}
