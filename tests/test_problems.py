"""The problem zoo (avr.problems) against the shared benchmark files and independent checks.

The file comparisons read ../shared/benchmarks (or $AVR_BENCHMARKS) where present, else the
files' arrays recorded in tests/data/benchmark_arrays/ (record.py there; same tolerances, same
pinned quirks), so they run anywhere. `test_recorded_arrays_match_the_files` keeps the record
honest: against the files' bytes and parse where present, else against its manifest. The
RockSample(4, 4) published-value check is in the default run.
"""
from __future__ import annotations

import numpy as np
import pytest

from avr.pomdp.model import MOMDP, POMDP, dense_transition, to_flat
from avr.problems import (BENCHMARK_FILES, benchmark, cost_ring, hallway, rocksample,
                          rocksample_momdp, route_classification, tag, tag_momdp, tiger,
                          write_benchmark)
from avr.problems.rocksample import PUBLISHED

from conftest import BENCHMARKS, REPO

# Files print probabilities with 6 decimals; the model stores float32.
PROB_TOL = 1e-6
RECORDED = REPO / "tests" / "data" / "benchmark_arrays"


def _record_module():
    import importlib.util
    spec = importlib.util.spec_from_file_location("benchmark_arrays_record", RECORDED / "record.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _recorded(name):
    """The model `load_model(name)` returned when record.py ran, rebuilt from NAME.npz."""
    import dataclasses

    import jax.numpy as jnp
    with np.load(RECORDED / f"{name}.npz") as d:
        cls = {"POMDP": POMDP, "MOMDP": MOMDP}[str(d["kind"])]
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name.endswith("_names"):
                kw[f.name] = tuple(str(v) for v in d[f.name])
            else:
                kw[f.name] = jnp.asarray(d[f.name])
    return cls(**kw)


def _load(name):
    """The shared file's model where the file is present, else its recorded arrays."""
    if (BENCHMARKS / name).is_file():
        from avr.pomdp.io import load_model
        return load_model(BENCHMARKS / name)
    return _recorded(name)


@pytest.mark.parametrize("name", _record_module().FILES)
def test_recorded_arrays_match_the_files(name):
    """The recorded arrays are the file's: with the file present, its bytes hash to the recorded
    digest and its parse equals the record leaf for leaf; without it, the record hashes to the
    digests in manifest.json (written by record.py from the file)."""
    import json
    rec = _record_module()
    with np.load(RECORDED / f"{name}.npz") as d:
        arrays = dict(d)
    entry = json.loads((RECORDED / "manifest.json").read_text())[name]
    assert str(arrays["file_sha256"]) == entry["file_sha256"]
    assert rec.arrays_digest(arrays) == entry["arrays_sha256"], f"{name}.npz changed: rerun record.py"
    if not (BENCHMARKS / name).is_file():
        return
    from avr.pomdp.io import load_model
    assert rec.file_sha256(BENCHMARKS / name) == entry["file_sha256"], f"{name} changed: rerun record.py"
    fresh = rec.model_arrays(load_model(BENCHMARKS / name))
    assert sorted(fresh) == sorted(k for k in arrays if k != "file_sha256")
    for key, value in fresh.items():
        assert value.dtype == arrays[key].dtype, key
        np.testing.assert_array_equal(value, arrays[key], err_msg=f"{name}: {key}")


def assert_same_model(file_model, zoo, tol=PROB_TOL, skip_obs_actions=()):
    """Same arrays: dense transition, observation, reward, b0, discount (flat form)."""
    f, g = to_flat(file_model), to_flat(zoo)
    assert (f.num_actions, f.num_states, f.num_observations) == (g.num_actions, g.num_states,
                                                                  g.num_observations)
    np.testing.assert_allclose(dense_transition(f), dense_transition(g), atol=tol)
    keep = [a for a in range(f.num_actions) if a not in skip_obs_actions]
    np.testing.assert_allclose(np.asarray(f.observation)[keep], np.asarray(g.observation)[keep],
                               atol=tol)
    np.testing.assert_allclose(np.asarray(f.reward), np.asarray(g.reward), atol=1e-6)
    np.testing.assert_allclose(np.asarray(f.initial_belief), np.asarray(g.initial_belief), atol=tol)
    assert float(f.discount) == pytest.approx(float(g.discount))
    if file_model.action_names:
        assert file_model.action_names == zoo.action_names


def test_tiger_matches_files():
    for name in ("Tiger.pomdp", "Tiger.pomdpx"):
        f = _load(name)
        assert_same_model(f, tiger())
        assert f.state_names == tiger().state_names
        assert f.observation_names == tiger().observation_names


@pytest.mark.parametrize("n, k", [(4, 4), (5, 5), (5, 7)])
def test_rocksample_matches_pomdp_files(n, k):
    """zmdp's .pomdp files: same arrays in the same state order (s<x><y><rocks>, then st)."""
    f = _load(f"RockSample_{n}_{k}.pomdp")
    g = rocksample(n, k)
    assert isinstance(f, POMDP)
    for key in ("next_state", "next_prob", "reward", "initial_belief"):
        np.testing.assert_array_equal(np.asarray(getattr(f, key)), np.asarray(getattr(g, key)))
    np.testing.assert_allclose(np.asarray(f.observation), np.asarray(g.observation), atol=PROB_TOL)
    if f.state_names:
        assert f.state_names == g.state_names


def test_rocksample_7_8_pomdpx_matches():
    f = _load("RockSample_7_8.pomdpx")
    g = rocksample_momdp(7, 8)
    assert isinstance(f, MOMDP) and (f.x_names, f.y_names) == (g.x_names, g.y_names)
    for key in ("next_x", "next_y", "next_prob", "reward", "initial_x", "initial_y"):
        np.testing.assert_array_equal(np.asarray(getattr(f, key)), np.asarray(getattr(g, key)))
    np.testing.assert_allclose(np.asarray(f.observation), np.asarray(g.observation), atol=PROB_TOL)


def _sparse_transition(model, a):
    """Action a's [S, S'] transition of a flat POMDP as a CSR matrix (duplicate slots summed)."""
    from scipy.sparse import csr_matrix
    nxt, prob = np.asarray(model.next_state[a]), np.asarray(model.next_prob[a], np.float64)
    s, k = prob.shape
    rows = np.repeat(np.arange(s), k)
    return csr_matrix((prob.ravel(), (rows, nxt.ravel())), shape=(s, s))


@pytest.mark.slow
def test_rocksample_7_8_pomdp_matches():
    """assert_same_model's checks without its dense [A, S, S'] (13 x 12,545^2 floats, 16 GB):
    the transition compared one action at a time as sparse matrices (same atol on every cell)."""
    f, g = to_flat(_load("RockSample_7_8.pomdp")), to_flat(rocksample(7, 8))
    assert (f.num_actions, f.num_states, f.num_observations) == (g.num_actions, g.num_states,
                                                                  g.num_observations)
    for a in range(f.num_actions):
        d = abs(_sparse_transition(f, a) - _sparse_transition(g, a))
        assert d.nnz == 0 or d.max() <= PROB_TOL, f"action {a}: |T_file - T_zoo| = {d.max()}"
    np.testing.assert_allclose(np.asarray(f.observation), np.asarray(g.observation), atol=PROB_TOL)
    np.testing.assert_allclose(np.asarray(f.reward), np.asarray(g.reward), atol=1e-6)
    np.testing.assert_allclose(np.asarray(f.initial_belief), np.asarray(g.initial_belief),
                               atol=PROB_TOL)
    assert float(f.discount) == pytest.approx(float(g.discount))
    if f.action_names:
        assert f.action_names == g.action_names


@pytest.mark.slow
def test_rocksample_11_11_pomdpx_matches_but_for_a_sensor_quirk():
    """The file's check sensor for rock 10 uses rock 1's distances (a quirk of its generator);
    everything else is the generator's model."""
    f, g = _load("RockSample_11_11.pomdpx"), rocksample_momdp(11, 11)
    ac1, ac10 = 4 + 1, 4 + 10
    for key in ("next_x", "next_y", "next_prob", "reward", "initial_x", "initial_y"):
        np.testing.assert_array_equal(np.asarray(getattr(f, key)), np.asarray(getattr(g, key)))
    keep = [a for a in range(f.num_actions) if a != ac10]
    np.testing.assert_allclose(np.asarray(f.observation)[keep], np.asarray(g.observation)[keep],
                               atol=PROB_TOL)
    acc_file = np.asarray(f.observation)[ac10].max(-1)                # p(correct) [X, Y]
    acc_rock1 = np.asarray(g.observation)[ac1].max(-1)
    np.testing.assert_allclose(acc_file[:-1], acc_rock1[:-1], atol=PROB_TOL)


def test_tag_matches_tagavoid_pomdpx():
    f, g = _load("TagAvoid.pomdpx"), tag_momdp()
    assert (f.x_names, f.y_names, f.observation_names) == (g.x_names, g.y_names,
                                                          g.observation_names)
    assert_same_model(f, g, tol=1e-7)


def test_tag_matches_tagavoid_pomdp_but_for_four_target_moves():
    """The flat TagAvoid.pomdp is the same model except the target's move in 4 (robot, target)
    pairs per move action (16 of 3,480 rows): quirks of that file's generator, e.g. a target at
    v1h5 jumping to v1h7. Every other array is the same, state s = robot * 30 + target."""
    f, g = _load("TagAvoid.pomdp"), tag()
    tf, tg = dense_transition(f), dense_transition(g)
    bad = np.argwhere(np.abs(tf - tg).max(-1) > 1e-6)                  # [rows, (a, s)]
    cells = [(v, h) for v, hs in ((4, range(10)), (3, range(10)), (2, range(5, 8)),
                                  (1, range(5, 8)), (0, range(5, 8))) for h in hs]
    pairs = {(cells[s // 30], cells[s % 30]) for _, s in bad}
    assert pairs == {((3, 9), (3, 9)), ((1, 7), (1, 5)), ((0, 6), (1, 6)), ((0, 6), (0, 6))}
    assert sorted(set(bad[:, 0])) == [0, 1, 2, 3] and len(bad) == 16
    np.testing.assert_allclose(np.asarray(f.observation), np.asarray(g.observation), atol=1e-7)
    np.testing.assert_allclose(np.asarray(f.reward), np.asarray(g.reward))
    np.testing.assert_allclose(np.asarray(f.initial_belief), np.asarray(g.initial_belief),
                               atol=1e-7)


# ----------------------------------------------------------------------------------------------
# Independent checks (no files)

def test_rocksample_by_hand():
    """RockSample(2, 1), rock at (1, 0), start (0, 0), eff = exp(-d): a few entries by hand."""
    m = rocksample(2, 1, rocks=[(1, 0)], start=(0, 0), half_efficiency=None)
    names = m.state_names
    s = {n: i for i, n in enumerate(names)}
    amn, ame, ams, amw, ac0, samp = range(6)
    t = dense_transition(m)
    assert names == ("s000", "s001", "s010", "s011", "s100", "s101", "s110", "s111", "st")
    assert t[ame, s["s001"], s["s101"]] == 1 and t[amn, s["s000"], s["s010"]] == 1
    assert t[ame, s["s100"], s["st"]] == 1 and m.reward[ame, s["s100"]] == 10
    assert t[amw, s["s000"], s["st"]] == 1 and m.reward[amw, s["s000"]] == -100
    assert t[samp, s["s101"], s["s100"]] == 1 and m.reward[samp, s["s101"]] == 10
    assert m.reward[samp, s["s100"]] == -10 and m.reward[samp, s["s010"]] == -100
    p = round(0.5 * (1 + np.exp(-1.0)), 6)                           # d = 1 from (0, 0)
    np.testing.assert_allclose(m.observation[ac0, s["s001"]], [p, 1 - p], atol=1e-7)
    np.testing.assert_allclose(m.observation[ac0, s["s000"]], [1 - p, p], atol=1e-7)
    np.testing.assert_allclose(np.asarray(m.initial_belief)[[s["s000"], s["s001"]]], [0.5, 0.5])


def test_rocksample_momdp_is_the_flat_model_with_x_observed():
    f, g = rocksample(3, 2, rocks=[(0, 1), (2, 2)], seed=1), rocksample_momdp(
        3, 2, rocks=[(0, 1), (2, 2)], seed=1)
    ft, gt = dense_transition(f), dense_transition(to_flat(g))
    # flat: cells * 4 rocks + st; MOMDP: (cells + st) * 4 rocks; st has 4 copies in the MOMDP
    cells = 9 * 4
    np.testing.assert_array_equal(ft[:, :cells, :cells], gt[:, :cells, :cells])
    np.testing.assert_array_equal(ft[:, :cells, -1], gt[:, :cells, cells:].sum(-1))
    np.testing.assert_allclose(np.asarray(f.reward)[:, :cells], np.asarray(to_flat(g).reward)[:, :cells])


def test_random_rocks_are_seeded_and_distinct():
    a, b = rocksample(6, 5, seed=3), rocksample(6, 5, seed=3)
    np.testing.assert_array_equal(np.asarray(a.observation), np.asarray(b.observation))
    assert not np.array_equal(np.asarray(a.observation), np.asarray(rocksample(6, 5, seed=4).observation))
    with pytest.raises(ValueError, match="distinct"):
        rocksample(3, 2, rocks=[(0, 0), (0, 0)])


def test_tag_by_hand():
    m = tag_momdp()
    x_names, y_names = m.x_names, m.y_names
    x, y = x_names.index("Srv3rh5"), y_names.index("Ttv3th5")
    north, catch = 0, 4
    succ = {(x_names[i], y_names[j]): round(float(p), 6) for i, j, p in zip(
        np.asarray(m.next_x[north, x, y]), np.asarray(m.next_y[north, x, y]),
        np.asarray(m.next_prob[north, x, y])) if p > 0}
    # same cell: all four away-moves open (0.2 each) plus staying 0.2
    assert succ == {("Srv2rh5", n): 0.2 for n in ("Ttv4th5", "Ttv3th4", "Ttv3th5", "Ttv3th6",
                                                 "Ttv2th5")}
    assert float(m.reward[catch, x, y]) == 10 and int(m.next_y[catch, x, y, 0]) == 29
    assert float(m.reward[catch, x, y_names.index("Ttv4th5")]) == -10
    assert float(m.reward[north, x, y]) == -1
    assert int(np.asarray(m.observation[north, x, y]).argmax()) == 29      # "yes"


def test_hallway_sizes_and_reset():
    for which, size in ((1, (60, 5, 21)), (2, (92, 5, 17))):
        m = hallway(which)
        assert (m.num_states, m.num_actions, m.num_observations) == size
        t = dense_transition(m)
        goal = np.asarray(m.reward).max(0) == 0                          # can't enter from goal
        b0 = np.asarray(m.initial_belief)
        np.testing.assert_allclose(t[:, -4:], np.broadcast_to(b0, (5, 4, len(b0))), atol=1e-7)
        assert b0[-4:].sum() == 0 and goal[-4:].all()
        np.testing.assert_allclose(np.asarray(m.reward), t[:, :, -4:].sum(-1), atol=1e-6)


def test_route_classification_follows_the_task_conventions():
    from avr.vpr.task import Costs, forbidden_reward
    costs = Costs()
    m = route_classification(num_routes=3, refine=1, num_images=4, costs=costs)
    assert (m.num_x, m.num_y, m.num_actions, m.num_observations) == (10, 3, 9, 5)
    r = np.asarray(m.reward)
    # a1 (+L/2) from x0: -(4 C_l + C_b); a6 (-L/8) from x0 is forbidden
    assert r[0, 0, 0] == -(4 * costs.move_cost + costs.image_cost)
    assert r[5, 0, 0] == forbidden_reward(costs)
    # answers: +C_r for the true route, -C_f otherwise, then terminal
    np.testing.assert_array_equal(r[6, 3], [costs.reward_correct, -costs.penalty_wrong,
                                            -costs.penalty_wrong])
    assert (np.asarray(m.next_x)[6:, :9] == 9).all()
    z = np.asarray(m.observation)
    np.testing.assert_allclose(z.sum(-1)[:6, 1:9], 1, atol=1e-6)
    assert not np.allclose(z[0, 4, 0], z[0, 4, 1])                     # routes differ somewhere


def test_benchmark_stand_ins_cover_the_shared_files(tmp_path):
    """Every file the tests read from ../shared/benchmarks has a zoo stand-in, same sizes as the
    README's table; written ones re-read to the same model."""
    sizes = {"Tiger": (2, 3, 2), "Hallway": (60, 5, 21), "Hallway2": (92, 5, 17),
             "TagAvoid": (870, 5, 30), "RockSample_4_4": (257, 9, 2),
             "RockSample_5_5": (801, 10, 2), "RockSample_5_7": (3201, 12, 2),
             "RockSample_7_8": (12545, 13, 2)}
    from avr.pomdp.io import load_model
    for name in BENCHMARK_FILES:
        stem = name.split(".")[0]
        if stem == "RockSample_11_11":
            continue                        # 63 MB when written: covered by the slow tests
        m = benchmark(name)
        want = sizes[stem]
        if name == "RockSample_7_8.pomdpx":
            want = (12800, 13, 2)
        assert (m.num_states, m.num_actions, m.num_observations) == want, name
        if name in ("Tiger.pomdpx", "TagAvoid.pomdpx", "RockSample_4_4.pomdp"):
            back = load_model(write_benchmark(name, tmp_path))
            assert_same_model(back, m, tol=1e-7)
    with pytest.raises(KeyError, match="no stand-in"):
        benchmark("Nope.pomdp")


# ----------------------------------------------------------------------------------------------
# A published value in the default run

RS44_SARSOP = 17.9245          # ../shared/benchmarks/README.md, converged in 0.3 s
RS44_TOL = 0.05                # 0.3% of the value: the solve is stopped early, not converged
RS44_BUDGET = 40.0             # seconds of solver rounds (compilation not counted)


def test_rocksample_4_4_reaches_sarsop_value():
    """The zoo's RockSample(4, 4) (the file's arrays) against SARSOP's converged value."""
    from test_bounds_property import solve_rounds
    res = solve_rounds(rocksample(4, 4), rounds=10_000, budget=RS44_BUDGET, precision=1e-2)
    assert res.lower <= res.upper + 1e-3
    assert res.lower <= RS44_SARSOP + 1e-3          # a lower bound may not pass the optimum
    assert res.upper >= RS44_SARSOP - 1e-3
    assert res.lower >= RS44_SARSOP - RS44_TOL, res.history[-3:]
