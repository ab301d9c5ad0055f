"""avr.sweep open to users: an experiment defined outside the package registers itself and runs
through `avr sweep` with a vmapped axis of its own (`model.transition_noise`); sweeps of more
than 8 runs (uneven chunks, two groups sharing one compiled program) whose every row of
results.csv is checked against a NumPy reference of its own parameters and against the
single-run function called alone with its seed, after a partial store is resumed, after a kill
between chunks + --resume, and over 4 forced host devices; the registry's errors; and no import
cycle among the avr/sweep modules (by AST)."""
import ast
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from avr.config import ConfigError
from test_sweep import _avr, _env, _rows      # the CLI helpers (tests/ is on sys.path)

REPO = Path(__file__).resolve().parents[1]

# A user's experiment module, written beside the spec (no install, no edit of avr/): Tiger with
# a transition noise T -> (1 - e) T + e / S (a new vmapped axis), an H-step value iteration of
# the fully observed MDP, the posterior after one listen, and random-policy returns from the seed.
USER_MODULE = '''
import functools
from typing import Tuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from avr.sweep.registry import ExperimentDef, register


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    transition_noise: float = Field(default=0.0, ge=0.0, le=1.0)
    discount: float = Field(default=0.95, gt=0.0, lt=1.0)


class TigerNoise(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Model = Model()
    listen_accuracy: float = Field(default=0.85, gt=0.5, le=1.0)   # a group's data, not a shape
    prior: float = Field(default=0.6, gt=0.0, lt=1.0)
    horizon: int = Field(default=10, ge=1)                          # a shape: splits groups
    episodes: int = Field(default=16, ge=1)


def tiger_arrays(listen_accuracy, prior):
    """T [A, S, S], O [A, S, O], R [A, S], b0 [S]; actions listen, open-left, open-right."""
    s_n = 2
    T = np.stack([np.eye(s_n), np.full((s_n, s_n), 0.5), np.full((s_n, s_n), 0.5)])
    p = listen_accuracy
    O = np.stack([np.array([[p, 1 - p], [1 - p, p]]), np.full((s_n, 2), 0.5),
                  np.full((s_n, 2), 0.5)])
    R = np.array([[-1.0, -1.0], [-100.0, 10.0], [10.0, -100.0]])
    return dict(T=T, O=O, R=R, b0=np.array([prior, 1 - prior]))


def _run(params, leaves, seed, *, horizon, episodes):
    import jax
    import jax.numpy as jnp
    e, gamma = leaves["model.transition_noise"], leaves["model.discount"]
    T = (1 - e) * params["T"] + e / params["T"].shape[-1]
    R = params["R"]

    def backup(v, _):
        return (R + gamma * T @ v).max(0), None
    v, _ = jax.lax.scan(backup, jnp.zeros(R.shape[1]), None, length=horizon)
    joint = (params["b0"] @ T[0]) * params["O"][0, :, 0]

    def episode(key):
        k_s, key = jax.random.split(key)
        s = jax.random.categorical(k_s, jnp.log(params["b0"]))

        def step(carry, t):
            s, key, total = carry
            key, k_a, k_s = jax.random.split(key, 3)
            a = jax.random.randint(k_a, (), 0, 3)
            total = total + gamma ** t * R[a, s]
            return (jax.random.categorical(k_s, jnp.log(T[a, s])), key, total), None
        (_, _, total), _ = jax.lax.scan(step, (s, key, 0.0), jnp.arange(horizon))
        return total
    returns = jax.vmap(episode)(jax.random.split(jax.random.key(seed), episodes))
    return dict(value=params["b0"] @ v, belief_left=joint[0] / joint.sum(),
                return_mean=returns.mean())


@functools.lru_cache(maxsize=None)
def run_for(horizon, episodes):
    """One function object per shape, so that groups of the same shapes share a program."""
    return functools.partial(_run, horizon=horizon, episodes=episodes)


class Prepared:
    def __init__(self, cfg):
        self.params = {k: np.asarray(v, np.float32)
                       for k, v in tiger_arrays(cfg.listen_accuracy, cfg.prior).items()}
        self.run = run_for(cfg.horizon, cfg.episodes)


def make(cfg, source="spec"):
    return Prepared(cfg)


DEF = register(ExperimentDef(
    name="tiger_noise", schema=TigerNoise,
    vmapped=("model.transition_noise", "model.discount"),
    metrics=("value", "belief_left", "return_mean"), make=make))
'''

# 3 noises x 2 discounts x 2 listen accuracies (two groups of one shape) x 2 seeds = 24 runs,
# chunks of 5: per group 5, 5, 2 (the last one padded).
USER_SPEC = dict(name="user", experiment="tiger_user:DEF", base=dict(horizon=10, episodes=16),
                 axes={"model.transition_noise": [0.0, 0.1, 0.3], "model.discount": [0.9, 0.95],
                       "listen_accuracy": [0.85, 0.7]},
                 seeds=[3, 11], chunk_size=5)
# float32 in the program against float64 in NumPy, values up to ~100 after 10 backups.
VALUE_RTOL, VALUE_ATOL = 1e-5, 1e-4
# A run batched in a chunk (any position, any device count) against the same run alone: the
# same float32 operations but vmapped; XLA may fuse them differently.
ALONE_RTOL = 1e-5


@pytest.fixture(scope="module")
def user_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("user_exp")
    (folder / "tiger_user.py").write_text(USER_MODULE)
    sys.path.insert(0, str(folder))         # the test's own references import it too
    yield folder
    sys.path.remove(str(folder))


def _spec(folder: Path, name="spec.yaml", **changes) -> Path:
    data = json.loads(json.dumps(USER_SPEC))
    data.update(changes)
    path = folder / name
    path.write_text(yaml.safe_dump(data))
    return path


def numpy_reference(noise, gamma, listen_accuracy, prior=0.6, horizon=10):
    """(value at b0, posterior of 'left' after listening and hearing 'left'), float64."""
    import tiger_user
    arr = tiger_user.tiger_arrays(listen_accuracy, prior)
    T = (1 - noise) * arr["T"] + noise / 2
    v = np.zeros(2)
    for _ in range(horizon):
        v = np.max([arr["R"][a] + gamma * T[a] @ v for a in range(3)], axis=0)
    joint = (arr["b0"] @ T[0]) * arr["O"][0, :, 0]
    return float(arr["b0"] @ v), float(joint[0] / joint.sum())


_ALONE = {}


def _alone(noise, gamma, listen_accuracy, seed):
    """The user's single-run function, jitted alone (no vmap) for one run."""
    import jax
    import tiger_user
    cfg = tiger_user.TigerNoise(listen_accuracy=listen_accuracy)
    prep = tiger_user.make(cfg)
    if prep.run not in _ALONE:
        _ALONE[prep.run] = jax.jit(prep.run)
    leaves = {"model.transition_noise": np.float32(noise), "model.discount": np.float32(gamma)}
    out = _ALONE[prep.run](prep.params, leaves, np.int32(seed))
    return {k: float(v) for k, v in out.items()}


def check_rows(rows, expect_runs=24):
    """Every row holds the metrics of its own parameters and seed, in run order."""
    assert [int(r["run_id"]) for r in rows] == list(range(expect_runs))
    seen = set()
    for r in rows:
        noise, gamma = float(r["model.transition_noise"]), float(r["model.discount"])
        acc, seed = float(r["listen_accuracy"]), int(r["seed"])
        seen.add((noise, gamma, acc, seed))
        value, belief = numpy_reference(noise, gamma, acc)
        where = f"run {r['run_id']} ({noise}, {gamma}, {acc}, seed {seed})"
        assert float(r["value"]) == pytest.approx(value, rel=VALUE_RTOL, abs=VALUE_ATOL), where
        assert float(r["belief_left"]) == pytest.approx(belief, rel=VALUE_RTOL), where
        alone = _alone(noise, gamma, acc, seed)
        assert float(r["return_mean"]) == pytest.approx(alone["return_mean"], rel=ALONE_RTOL,
                                                        abs=1e-4), where
    assert len(seen) == expect_runs                       # every parameter point exactly once


def test_user_experiment_more_than_8_runs_rows_match_their_parameters(user_dir):
    """In process: 24 runs in 6 chunks over 2 groups run in two threads; every row against the
    NumPy reference
    and the run alone; the two groups (same shapes) compiled ONE batched program; then a
    partially written store (a lost chunk, a torn chunk, a chunk without its manifest entry,
    no results.csv) resumes to the same rows."""
    from avr.sweep import core, load_results, load_spec, make_plan, run_sweep
    spec, src = load_spec(_spec(user_dir, parallel_groups=2))     # both groups in threads
    plan = make_plan(spec, src)
    assert plan.definition.name == "tiger_noise"
    assert len(plan.runs) == 24 and len(plan.groups) == 2 and len(plan.chunks) == 6
    assert plan.static_axes == ("listen_accuracy",)
    out = user_dir / "out_api"
    info = run_sweep(plan, out, progress=False)
    assert len(info["computed"]) == 6
    rows = _rows(out / "results.csv")
    assert rows == load_results(plan, out)
    check_rows(rows)
    import tiger_user
    programs = [p for k, p in core._PROGRAMS.items() if k[0] is tiger_user.run_for(10, 16)]
    assert len(programs) == 1 and programs[0]._cache_size() == 1   # 2 groups, one compile

    reference = (out / "results.csv").read_text()
    ids = [c.chunk_id for c in plan.chunks]
    (out / "chunks" / f"{ids[1]}.csv").unlink()                        # lost
    torn = out / "chunks" / f"{ids[3]}.csv"
    torn.write_text(torn.read_text()[:-9])                             # torn write
    man = json.loads((out / "manifest.json").read_text())
    del man["chunks"][ids[5]]                                          # killed before the entry
    (out / "manifest.json").write_text(json.dumps(man))
    (out / "results.csv").unlink()
    info = run_sweep(plan, out, resume=True, progress=False)
    assert info["computed"] == [ids[1], ids[3], ids[5]]
    assert info["skipped"] == sorted([ids[0], ids[2], ids[4]])
    assert (out / "results.csv").read_text() == reference
    check_rows(_rows(out / "results.csv"))


def test_user_experiment_through_the_cli_killed_resumed_and_sharded(user_dir):
    """`avr sweep` on a spec naming the user's module (`imports:` + its registered name) with
    4 forced host devices (chunks of 5 padded to 8): SIGKILL between chunks, then --resume;
    every row matches its parameters."""
    path = _spec(user_dir, "spec_imports.yaml", experiment="tiger_noise", imports=["tiger_user"])
    out = user_dir / "out_cli"
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.Popen([sys.executable, "-m", "avr.cli", "sweep", str(path), "--out",
                             str(out), "--no-progress"], env=dict(env, AVR_SWEEP_CHUNK_DELAY="3"),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    man = out / "manifest.json"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if man.is_file() and len(json.loads(man.read_text())["chunks"]) >= 2:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    before = json.loads(man.read_text())["chunks"]
    assert 2 <= len(before) < 6, proc.stderr.read().decode()[-2000:]
    res = _avr(path, "--out", out, "--resume", env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["devices"]["devices"] == 4
    assert summary["skipped"] == len(before) and summary["computed"] == 6 - len(before)
    check_rows(_rows(out / "results.csv"))
    # the same sweep named as module:ATTR, one device, gives the same rows
    one = _avr(_spec(user_dir, "spec_attr.yaml"), "--out", user_dir / "out_cli_one",
               timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    a, b = _rows(out / "results.csv"), _rows(user_dir / "out_cli_one" / "results.csv")
    for x, y in zip(a, b):
        for k in x:
            assert float(x[k]) == pytest.approx(float(y[k]), rel=ALONE_RTOL, abs=1e-4), k


def test_registry_errors_name_the_experiment_key_and_module(user_dir, tmp_path):
    from pydantic import BaseModel
    from avr.sweep import ExperimentDef, load_spec, register
    from avr.sweep.registry import unregister

    class Cfg(BaseModel):
        gain: float = 1.0
    make = lambda cfg, source="spec": None
    with pytest.raises(ValueError, match=r"'mine': vmapped key 'model.gian' is not a field of Cfg"):
        register(ExperimentDef("mine", Cfg, ("model.gian",), ("m",), make))
    with pytest.raises(ValueError, match=r"'mine': 'metrics' must be a non-empty"):
        register(ExperimentDef("mine", Cfg, ("gain",), (), make))
    register(ExperimentDef("mine", Cfg, ("gain",), ("m",), make))
    try:
        with pytest.raises(ValueError, match=r"'mine' is already registered"):
            register(ExperimentDef("mine", Cfg, ("gain",), ("other",), make))
    finally:
        unregister("mine")
    with pytest.raises(ConfigError, match=r"spec.yaml:\d+: 'experiment' = 'tiger_user:NOPE': "
                                          r"tiger_user has no ExperimentDef named 'NOPE'"):
        load_spec(_spec(user_dir, experiment="tiger_user:NOPE"))
    with pytest.raises(ConfigError, match=r"spec.yaml:\d+: 'experiment' = 'no_such_mod:DEF': "
                                          r"cannot import 'no_such_mod'"):
        load_spec(_spec(tmp_path, experiment="no_such_mod:DEF"))
    with pytest.raises(ConfigError, match=r"'imports': cannot import 'no_such_mod'"):
        load_spec(_spec(tmp_path, experiment="solver", imports=["no_such_mod"]))
    with pytest.raises(ConfigError, match=r"'experiment' = 'tigr': no such experiment "
                                          r"\(registered: aor, .*solver"):
        load_spec(_spec(tmp_path, experiment="tigr"))
    # a bad value of the user's own vmapped key names the run and the key
    from avr.sweep import make_plan
    with pytest.raises(ConfigError, match=r"run \(.*model.transition_noise=1.5.*\): "
                                          r"'model.transition_noise' = 1.5"):
        make_plan(*load_spec(_spec(user_dir, axes={"model.transition_noise": [1.5],
                                                   "model.discount": [0.9]})))


def _imports(path: Path, package: str, modules: set) -> set:
    """avr.sweep modules that `path` imports anywhere (module level or inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            if n in modules:
                found.add(n)
    return found


def import_graph(folder: Path, package: str) -> dict:
    files = {f"{package}.{p.stem}": p for p in folder.glob("*.py") if p.stem != "__init__"}
    modules = set(files)
    return {m: _imports(p, package, modules) - {m} for m, p in files.items()}


def find_cycle(graph: dict):
    """A cycle of the directed graph as a list of nodes, or None (depth-first search)."""
    state, stack = {}, []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == "open":
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        state[n] = "done"
        stack.pop()
        return None
    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_no_import_cycle_among_sweep_modules():
    graph = import_graph(REPO / "avr" / "sweep", "avr.sweep")
    assert {"avr.sweep.core", "avr.sweep.store", "avr.sweep.registry", "avr.sweep.report",
            "avr.sweep.solver_exp"} <= set(graph)
    assert find_cycle(graph) is None, find_cycle(graph)
    assert "avr.sweep.core" not in graph["avr.sweep.report"]
    assert not graph["avr.sweep.store"] and not graph["avr.sweep.registry"]
    for exp in ("solver_exp", "vpr_exp", "aor_exp", "vpr_table1_exp", "aor_table1_exp"):
        assert graph[f"avr.sweep.{exp}"] == {"avr.sweep.registry"}, exp
    # the checker itself finds a planted cycle (main's report <-> core, through a function)
    assert find_cycle({"a.core": {"a.report"}, "a.report": {"a.core"}}) == \
        ["a.core", "a.report", "a.core"]
