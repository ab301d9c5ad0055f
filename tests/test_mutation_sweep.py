"""avr.sweep's host side against independent references, with an experiment that needs no compile.

The experiment (`np_affine`, written beside its spec and listed under `imports:`) is a host-level
chunk function in NumPy: y = scale * size * gain + offset, with `offset` defaulting through
`leaves_of` to the group's 10 * size, and `most` the largest size of any group (its `shared`
hook). So every row of results.csv has a closed form, every table of summary.md a NumPy groupby,
and a sweep costs well under a second. Written for the survivors of the mutation run of
avr/sweep/{core,store,registry,report}.py (docs/testing.md, issue 23)."""
import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from avr.config import ConfigError

REPO = Path(__file__).resolve().parents[1]

NP_MODULE = '''
from typing import Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from avr.sweep.registry import ExperimentDef, register


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    gain: float = 1.0
    offset: Optional[float] = None       # None: the group's default, 10 * size (leaves_of)
    scale: float = 1.0                   # not vmapped: a group's constant


class Affine(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Model = Model()
    size: int = Field(default=2, ge=1)   # not vmapped: splits groups
    label: str = "a"


class Prepared:
    def __init__(self, cfg, shared):
        self.factor = cfg.model.scale * cfg.size
        self.default_offset = 10.0 * cfg.size
        self.most = shared["most"]

    def run_chunk(self, leaves, seeds, devices):
        return dict(y=self.factor * np.asarray(leaves["model.gain"]) + leaves["model.offset"],
                    seed_out=np.asarray(seeds, np.float64),
                    most=np.full(len(seeds), float(self.most)))


def make(cfg, source="spec", shared=None):
    return Prepared(cfg, shared)


def leaves_of(cfg, prepared):
    offset = prepared.default_offset if cfg.model.offset is None else cfg.model.offset
    return {"model.gain": cfg.model.gain, "model.offset": offset}


def shared(groups):
    return {"most": max(g.size for g in groups)}


DEF = register(ExperimentDef(
    name="np_affine", schema=Affine, vmapped=("model.gain", "model.offset"),
    metrics=("y", "seed_out", "most"), make=make, leaves_of=leaves_of, shared=shared))
'''

# 2 gains x 2 sizes x 2 labels x 2 seeds = 16 runs; 4 groups (size x label) of 4 runs, chunks of
# 3: 8 chunks. Gains 2.5 and 10.0 and seeds 3 and 11 sort differently as strings and as numbers.
NP_SPEC = dict(name="np", experiment="np_affine", imports=["np_affine_mod"], base_file="base.yaml",
               axes={"model.gain": [2.5, 10.0], "size": [2, 3], "label": ["x", "y"]},
               seeds=[3, 11], chunk_size=3)
NP_BASE = {"model": {"scale": 3.0}}      # in base.yaml, beside the spec (not in the cwd)


@pytest.fixture
def np_folder(tmp_path, monkeypatch):
    folder = tmp_path / "specs"
    folder.mkdir()
    (folder / "np_affine_mod.py").write_text(NP_MODULE)
    (folder / "base.yaml").write_text(yaml.safe_dump(NP_BASE))
    (folder / "spec.yaml").write_text(yaml.safe_dump(NP_SPEC))
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)                # base.yaml is found beside the spec, not here
    yield folder
    from avr.sweep.registry import unregister
    unregister("np_affine")
    sys.modules.pop("np_affine_mod", None)


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(s: str):
    """A CSV cell as a number where it is one (the order a reader expects: 3 < 11, 2.5 < 10.0)."""
    try:
        return (0, float(s))
    except ValueError:
        return (1, s)


def test_numpy_sweep_rows_manifest_summary_and_plots(np_folder, capsys, monkeypatch):
    """Resume into an empty folder computes every chunk; each row is its closed form (the
    base file beside the spec, leaves_of's default offset, the shared hook's largest size);
    the manifest holds version 1 and process 0 for each checksummed chunk; summary.md has one
    table per (metric, axis) equal to a NumPy groupby in numeric order, tables apart; plan.json
    and one PNG per metric are written, a string axis ticked with its values; the progress bar
    reaches 16/16; the spec's folder leaves sys.path."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from avr.sweep import load_spec, make_plan, run_sweep
    from avr.sweep.store import sha256
    ticks = {}
    save = Figure.savefig

    def recording_savefig(fig, fname, *args, **kwargs):
        ticks[Path(fname).stem] = {ax.get_xlabel(): [t.get_text() for t in ax.get_xticklabels()]
                                   for ax in fig.axes}
        return save(fig, fname, *args, **kwargs)
    monkeypatch.setattr(Figure, "savefig", recording_savefig)

    spec, src = load_spec(np_folder / "spec.yaml")
    assert str(np_folder.resolve()) not in sys.path
    plan = make_plan(spec, src)
    assert str(np_folder.resolve()) not in sys.path
    assert len(plan.runs) == 16 and len(plan.groups) == 4 and len(plan.chunks) == 8
    out = np_folder / "out"
    info = run_sweep(plan, out, resume=True, progress=True)          # nothing there yet
    assert info["computed"] == [c.chunk_id for c in plan.chunks] and info["skipped"] == []
    assert "16/16" in capsys.readouterr().err

    rows = _csv(out / "results.csv")
    assert [int(r["run_id"]) for r in rows] == list(range(16))
    for r in rows:
        gain, size = float(r["model.gain"]), int(r["size"])
        assert float(r["y"]) == pytest.approx(3.0 * size * gain + 10.0 * size)
        assert float(r["seed_out"]) == int(r["seed"]) and float(r["most"]) == 3.0

    man = json.loads((out / "manifest.json").read_text())
    assert set(man) == {"version", "plan_hash", "experiment", "source", "runs", "chunks"}
    assert man["version"] == 1 and man["plan_hash"] == plan.plan_hash and man["runs"] == 16
    assert set(man["chunks"]) == {c.chunk_id for c in plan.chunks}
    for c in plan.chunks:
        e = man["chunks"][c.chunk_id]
        assert e["process"] == 0 and e["runs"] == list(c.run_ids)
        assert e["sha256"] == sha256((out / "chunks" / f"{c.chunk_id}.csv").read_bytes())

    # summary.md: blocks apart by blank lines; each (metric, axis) table against NumPy.
    blocks = [b.splitlines() for b in (out / "summary.md").read_text().split("\n\n") if b.strip()]
    tables = {}
    metric = None
    for b in blocks:
        if b[0].startswith("## "):
            metric = b[0][3:]
            continue
        if b[0].startswith("| "):
            axis = b[0].split("|")[1].strip()
            assert b[0] == f"| {axis} | mean {metric} | sem | runs |" and b[1] == "|---|---|---|---|"
            tables[(metric, axis)] = [[c.strip() for c in line.strip("|").split("|")]
                                      for line in b[2:]]
    axes = ["model.gain", "size", "label", "seed"]
    assert set(tables) == {(m, a) for m in ("y", "seed_out", "most") for a in axes}
    for (m, a), table in tables.items():
        values = sorted({r[a] for r in rows}, key=_num)
        assert [t[0] for t in table] == values, (m, a)
        for (v, mean, sem, n) in table:
            xs = np.array([float(r[m]) for r in rows if r[a] == v])
            assert int(n) == len(xs)
            assert float(mean) == pytest.approx(xs.mean(), rel=1e-5)
            assert float(sem) == pytest.approx(xs.std(ddof=1) / np.sqrt(len(xs)), rel=1e-2,
                                               abs=1e-12)

    assert json.loads((out / "plan.json").read_text()) == dict(
        plan_hash=plan.plan_hash, axes={"model.gain": [2.5, 10.0], "size": [2, 3],
                                        "label": ["x", "y"]}, seeds=[3, 11], groups=4)
    for m in ("y", "seed_out", "most"):
        assert (out / "plots" / f"{m}.png").stat().st_size > 1000
        assert ticks[m]["label"] == ["x", "y"]          # a string axis: ticks are its values
        assert set(ticks[m]) == set(axes)


def test_rows_of_a_sweep_of_an_in_memory_spec():
    """make_plan of a Spec built in code (no file, so no folder goes on sys.path) and its run."""
    import tempfile
    from pydantic import BaseModel
    from avr.sweep import ExperimentDef, make_plan, register, run_sweep
    from avr.sweep.core import Spec
    from avr.sweep.registry import unregister

    class Cfg(BaseModel):
        gain: float = 1.0

    class Prepared:
        def run_chunk(self, leaves, seeds, devices):
            return {"twice": 2.0 * np.asarray(leaves["gain"])}
    register(ExperimentDef("np_inline", Cfg, ("gain",), ("twice",), lambda cfg, source: Prepared()))
    try:
        plan = make_plan(Spec(experiment="np_inline", axes={"gain": [1.0, 4.0]}), "inline")
        with tempfile.TemporaryDirectory() as out:
            run_sweep(plan, out, progress=False, report=False)
            from avr.sweep import load_results
            got = [float(r["twice"]) for r in load_results(plan, out)]
        assert got == [2.0, 8.0]
    finally:
        unregister("np_inline")


def test_chunk_delay_is_read_from_the_environment():
    """AVR_SWEEP_CHUNK_DELAY (the tests' window for a kill between chunks) sets the delay, read
    at import (one fresh process, the module reloaded under each value)."""
    code = ("import importlib, os\n"
            "from avr.sweep import core\n"
            "for v in ('0.25', '', None):\n"
            "    os.environ.pop('AVR_SWEEP_CHUNK_DELAY', None)\n"
            "    if v is not None:\n"
            "        os.environ['AVR_SWEEP_CHUNK_DELAY'] = v\n"
            "    print(importlib.reload(core)._CHUNK_DELAY)\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    assert [float(v) for v in out] == [0.25, 0.0, 0.0]


# configs/sweeps/smoke.yaml as of 371ac10, and the plan hash that commit's avr.sweep gave it: a
# sweep folder written then must stay resumable (resume refuses another plan hash).
SMOKE_371AC10 = dict(name="smoke", experiment="solver",
                     base=dict(generator=dict(name="tiger"),
                               solver=dict(steps=24, trials=8),
                               eval=dict(episodes=32, horizon=30)),
                     axes={"model.observation_noise": [0.0, 0.1, 0.2, 0.3],
                           "model.discount": [0.9, 0.95], "solver.trials": [4, 8]},
                     seeds=3, chunk_size=8)
SMOKE_371AC10_HASH = "e0b5bcda011b3826"


def test_plan_hash_is_the_one_an_earlier_version_wrote(tmp_path):
    from avr.sweep import load_spec, make_plan
    path = tmp_path / "smoke.yaml"
    path.write_text(yaml.safe_dump(SMOKE_371AC10))
    assert make_plan(*load_spec(path)).plan_hash == SMOKE_371AC10_HASH


def test_registry_refuses_bad_names_repeated_metrics_and_uncallables():
    from pydantic import BaseModel
    from avr.sweep import ExperimentDef, register

    class Cfg(BaseModel):
        gain: float = 1.0
    make = lambda cfg, source="spec": None
    for name in ("", "mod:attr", 3):
        with pytest.raises(ValueError, match=r"'name' must be a non-empty string without ':'"):
            register(ExperimentDef(name, Cfg, ("gain",), ("m",), make))
    with pytest.raises(ValueError, match=r"'rep': 'metrics' repeats a name: \['m', 'm'\]"):
        register(ExperimentDef("rep", Cfg, ("gain",), ("m", "m"), make))
    for bad in (dict(make="make"), dict(make=make, leaves_of=1), dict(make=make, shared="s")):
        with pytest.raises(ValueError, match=r"'make' \(and 'leaves_of', 'shared' if given\)"):
            register(ExperimentDef("unc", Cfg, ("gain",), ("m",), **bad))
    defn = ExperimentDef("frozen", Cfg, ("gain",), ("m",), make)
    with pytest.raises(dataclasses.FrozenInstanceError):
        defn.name = "other"                        # a registered definition cannot be altered


def test_experiments_imports_the_builtins():
    """experiments() lists solver, vpr and aor even when none of their modules is imported."""
    from avr.sweep import registry
    saved_defs = {n: registry._REGISTRY.pop(n) for n in registry.BUILTIN if n in registry._REGISTRY}
    saved_mods = {m: sys.modules.pop(m) for m in registry.BUILTIN.values() if m in sys.modules}
    try:
        assert {"solver", "vpr", "aor"} <= set(registry.experiments())
    finally:
        sys.modules.update(saved_mods)
        registry._REGISTRY.update(saved_defs)


def test_module_attr_whose_name_is_taken_is_a_config_error(tmp_path):
    """`experiment: mod:DEF` whose definition clashes with a registered one: ConfigError naming
    the spec, the experiment and the clash (not a bare ValueError)."""
    import avr.sweep.solver_exp  # noqa: F401  (registers 'solver', the name the module clashes with)
    from avr.sweep import load_spec
    (tmp_path / "clash_mod.py").write_text(
        "from pydantic import BaseModel\n"
        "from avr.sweep.registry import ExperimentDef\n"
        "class C(BaseModel):\n    x: float = 0.0\n"
        "DEF = ExperimentDef('solver', C, ('x',), ('m',), lambda cfg, source='spec': None)\n")
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(dict(experiment="clash_mod:DEF")))
    try:
        with pytest.raises(ConfigError, match=r"spec.yaml:\d+: 'experiment' = 'clash_mod:DEF': "
                                              r"register: an experiment named 'solver' is "
                                              r"already registered"):
            load_spec(tmp_path / "spec.yaml")
    finally:
        sys.modules.pop("clash_mod", None)


def test_rounds_over_processes_split_the_chunks_and_meet_at_a_barrier(monkeypatch):
    """Process 1 of 2 (jax.process_* and the all-gather faked): round r's chunks go one per
    process, so it computes only todo[1]; every chunk's metrics come back from the gather, with
    the index of the process that computed it; before each gather the processes meet at the
    coordination service's barrier with the long deadline (the gloo collective's own is
    seconds)."""
    import types
    import jax
    from jax._src import distributed
    from jax.experimental import multihost_utils
    from avr.sweep import core
    procs, me, size = 2, 1, 3
    chunks = [core.Chunk("g000-c0000", 0, (0, 1, 2)), core.Chunk("g000-c0001", 0, (3, 4, 5)),
              core.Chunk("g001-c0000", 1, (6,))]
    value = lambda c: np.array([[r, 10.0 * r] for r in c.run_ids], np.float32)     # [m, K]
    computed, barriers, rounds = [], [], []

    def compute(c):
        computed.append(c.chunk_id)
        return value(c)

    def allgather(local):              # the other process contributes its chunk of the round
        start = procs * len(rounds)
        rounds.append(start)
        group = chunks[start:start + procs]
        # the sweep gathers float64 metrics as their bits (uint32 pairs): the others' likewise
        out = np.zeros((procs,) + local.shape, local.dtype)
        for p, c in enumerate(group):
            v = value(c).astype(np.float64)
            out[p, :len(c.run_ids)] = v.view(np.uint32) if local.dtype == np.uint32 else v
        out[me] = local
        return out

    class Client:
        def wait_at_barrier(self, name, timeout_ms):
            barriers.append((name, timeout_ms))
    monkeypatch.setattr(jax, "process_count", lambda: procs)
    monkeypatch.setattr(jax, "process_index", lambda: me)
    monkeypatch.setattr(multihost_utils, "process_allgather", allgather)
    monkeypatch.setattr(distributed.global_state, "client", Client())
    plan = types.SimpleNamespace(spec=types.SimpleNamespace(chunk_size=size), plan_hash="h")
    got = list(core._rounds_over_processes(plan, chunks, compute, 2))
    assert computed == ["g000-c0001"]                    # todo[r P + me] only; round 2 has none
    assert [(p, c.chunk_id) for p, c, _, _ in got] == [(0, "g000-c0000"), (1, "g000-c0001"),
                                                       (0, "g001-c0000")]
    for _, c, metrics, _ in got:
        np.testing.assert_array_equal(metrics, value(c))
    assert barriers == [("avr-sweep-h-0", core.BARRIER_TIMEOUT_MS),
                        ("avr-sweep-h-2", core.BARRIER_TIMEOUT_MS)]
    monkeypatch.setattr(distributed.global_state, "client", None)
    core._barrier("alone")                              # one process: no service, no wait


# ---------------------------------------------------------------------------------------------
# experiment: solver (avr/sweep/solver_exp.py), its host side: no solve, no compile.

def _solver_cfg(**data):
    from avr.config import SolverExperiment, validate
    return validate(data, SolverExperiment)


def test_solver_experiment_reads_its_problem_file(benchmarks_dir, tmp_path):
    """`problem:` Tiger.pomdp gives the generator's Tiger (same arrays, discount 0.95, the
    default leaf discount); a missing file is a ConfigError naming it."""
    from avr.problems.classic import tiger
    from avr.sweep import solver_exp
    cfg = _solver_cfg(problem=str(benchmarks_dir / "Tiger.pomdp"))
    prep = solver_exp.make(cfg, "spec.yaml")
    ref = tiger()

    def dense(m):                                   # [A, S, S'] from the successor slots
        t = np.zeros((m.num_actions, m.num_states, m.num_states))
        a, s, _ = np.indices(np.asarray(m.next_state).shape)
        np.add.at(t, (a, s, np.asarray(m.next_state)), np.asarray(m.next_prob))
        return t
    np.testing.assert_allclose(dense(prep.base), dense(ref), atol=1e-6)
    for f in ("observation", "reward", "initial_belief"):
        np.testing.assert_allclose(np.asarray(getattr(prep.base, f)), np.asarray(getattr(ref, f)),
                                   atol=1e-6, err_msg=f)
    assert prep.discount == pytest.approx(0.95)
    assert solver_exp.leaves_of(cfg, prep)["model.discount"] == pytest.approx(0.95)
    with pytest.raises(ConfigError, match=r"spec.yaml: 'problem' = '.*nope.pomdp': no such file"):
        solver_exp.make(_solver_cfg(problem=str(tmp_path / "nope.pomdp")), "spec.yaml")


def test_solver_experiment_transform_against_numpy():
    """R -> scale R + offset, O -> (1 - e) O + e / |O|, gamma -> the leaf; T untouched."""
    from avr.problems.classic import tiger
    from avr.sweep import solver_exp
    base = tiger()
    got = solver_exp.transform(base, {"model.reward_scale": 2.0, "model.reward_offset": -3.0,
                                      "model.discount": 0.8, "model.observation_noise": 0.3})
    R, O = np.asarray(base.reward, np.float64), np.asarray(base.observation, np.float64)
    np.testing.assert_allclose(np.asarray(got.reward), 2.0 * R - 3.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(got.observation), 0.7 * O + 0.3 / 2, rtol=1e-6)
    assert float(got.discount) == pytest.approx(0.8)
    np.testing.assert_array_equal(np.asarray(got.next_prob), np.asarray(base.next_prob))


def test_policy_padding_size_is_the_next_power_of_two():
    from avr.sweep.solver_exp import _pow2
    for n in range(0, 2100):
        want = 1
        while want < n:
            want *= 2
        assert _pow2(n) == want, n


def test_groups_share_the_most_trials_as_slots(monkeypatch):
    """shared() of groups with 4 and 8 trials gives 8 trial slots, which a trials-4 group's
    chunk passes to solve_batch (0, its own, without the hook's value)."""
    from avr.sweep import solver_exp
    seen = []
    monkeypatch.setattr(solver_exp, "solve_and_evaluate_chunk",
                        lambda models, seeds, solver, evaluation, devices, slots: seen.append(
                            (len(models), solver.trials, slots)) or {})
    four, eight = (_solver_cfg(generator=dict(name="tiger"), solver=dict(trials=t))
                   for t in (4, 8))
    assert solver_exp.shared([four, eight]) == {"trial_slots": 8}
    leaves = {k: np.array([v, v]) for k, v in solver_exp.leaves_of(
        four, solver_exp.make(four)).items()}
    solver_exp.make(four, shared=solver_exp.shared([four, eight])).run_chunk(
        leaves, np.array([0, 1]), ["cpu"])
    solver_exp.make(four).run_chunk(leaves, np.array([0, 1]), ["cpu"])
    assert seen == [(2, 4, 8), (2, 4, 0)]


def test_chunk_returns_of_a_policy_past_the_padding_bucket(monkeypatch):
    """solve_and_evaluate_chunk with solve_batch replaced by a fixed policy, "always open the
    left door" (one vector; variant 0 carries 1,499 dominated ones, past ALPHA_BUCKET = 1024):
    the policies pad to one size that holds the largest (2048), the bounds pass through, each
    episode's reward is -100 or +10 with equal odds, so the mean return is within 4 standard
    errors of -45 (1 - g^H) / (1 - g), and return_sem is the recorded returns' std / sqrt(E)."""
    import types
    import avr.pomdp
    from avr.pomdp.model import AlphaVectors
    from avr.problems.classic import tiger
    from avr.sweep import solver_exp

    def policy(n):                                  # vector 0 opens left; the rest never win
        values = np.full((n, 2), -1e3, np.float32)
        values[0] = 0.0
        action = np.zeros(n, np.int32)
        action[0] = 1
        return AlphaVectors(values=values, action=action, x=np.zeros(n, np.int32))
    fake = types.SimpleNamespace(alphas=[policy(1500), policy(3)], lower=np.array([1.0, 2.0]),
                                 upper=np.array([3.0, 4.0]))
    monkeypatch.setattr(avr.pomdp, "solve_batch", lambda *a, **k: fake)
    recorded = []
    evaluate = solver_exp._evaluate

    def record(episodes, horizon, stacked, alphas, keys):
        assert alphas.values.shape[-2] == 2048
        recorded.append(np.asarray(evaluate(episodes, horizon, stacked, alphas, keys), np.float64))
        return recorded[-1]
    monkeypatch.setattr(solver_exp, "_evaluate", record)
    cfg = _solver_cfg(generator=dict(name="tiger"), eval=dict(episodes=256, horizon=10))
    models = [tiger(discount=0.9), tiger(discount=0.95)]
    out = solver_exp.solve_and_evaluate_chunk(models, np.array([5, 6]), cfg.solver, cfg.eval,
                                              ["cpu"])
    np.testing.assert_array_equal(out["lower"], [1.0, 2.0])
    np.testing.assert_array_equal(out["upper"], [3.0, 4.0])
    ret = recorded[0]                                                  # [M, E]
    np.testing.assert_allclose(out["return_sem"], ret.std(1) / np.sqrt(256), rtol=1e-12)
    for i, g in enumerate((0.9, 0.95)):
        t = np.arange(10)
        exact = -45.0 * np.sum(g ** t)
        se = 55.0 * np.sqrt(np.sum(g ** (2 * t))) / np.sqrt(256)       # Var of -100 / +10 is 55^2
        assert abs(out["return_mean"][i] - exact) < 4 * se, (g, out["return_mean"][i], exact)
        assert out["return_mean"][i] == pytest.approx(ret[i].mean(), rel=1e-12)
