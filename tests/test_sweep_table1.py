"""`avr sweep` specs of either paper's whole evaluation (configs/sweeps/vpr_table1.yaml,
aor_table1.yaml) against the runners: on a tiny config (the small config reduced by `--set`
overrides) and a 2-point grid, the results.csv row of the base point holds exactly the floats
of the runner's table (experiments.vpr's summary.json `workspaces.WSk.methods` and
`pooled.methods`; experiments.aor's `objects` and `all_targets`), and the other point is a
full row of its own.

Default run: paper 1 in one process, the CNN stage replaced by synthetic PDVs for both the
runner and the sweep (the solve, the keys, every method and the CSV are real). --runslow: paper
1 end to end through both command lines (CNN included), and paper 2 (the whole protocol,
~2 min per evaluation on this CPU).
"""
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from avr.config import ConfigError

REPO = Path(__file__).resolve().parents[1]
VPR_SPEC = REPO / "configs" / "sweeps" / "vpr_table1.yaml"
AOR_SPEC = REPO / "configs" / "sweeps" / "aor_table1.yaml"

# configs/vpr_small.yaml reduced to seconds of work per stage; every method still runs.
VPR_TINY = ["scene.route_length=16", "scene.num_routes=2", "scene.image_size=16",
            "classifier.num_classes=2", "classifier.epochs=1", "classifier.input_size=16",
            "classifier.width=4", "classifier.dense=8", "classifier.trainings=1",
            "eval.starts=3", "eval.spacing=5", "eval.seeds=2", "solver.steps=4",
            "mht.hypotheses=2", "mht.spread=2.0", "plot_episodes=0"]
# configs/aor_small.yaml reduced as tests/test_aor_pipeline.py's TINY (two targets).
AOR_TINY = ["classes=[mug,bottle]", "perception.width=128", "perception.height=96",
            "perception.tree_branching=4", "perception.tree_levels=2",
            "perception.train_azimuth_step_deg=90.0", "perception.train_elevations_deg=[45.0]",
            "viewpoints.azimuth_step_deg=90.0", "viewpoints.elevations_deg=[30.0,60.0]",
            "training.scans=1", "obs.yaw_bins=2", "obs.laplace=0.5", "pure_solver.steps=3",
            "pure_solver.trials=2", "pure_solver.depth=4", "tune.seeds=[101]", "tune.runs=2",
            "tune.lambda_scales=[1.0,2.0]", "pareto.scan_costs=[0.2]",
            "eval.targets=[mug,bottle]", "eval.runs=3", "eval.seeds=[1]", "eval.test_scans=1",
            "eval.horizon=3"]


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _sets(sets):
    return [a for s in sets for a in ("--set", s)]


def _env():
    import os
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))


def _one_row(rows, axis, value):
    """The row of the sweep point axis = value with seed 0."""
    hit = [r for r in rows if float(r[axis]) == value and r["seed"] == "0"]
    assert len(hit) == 1, (axis, value, [r[axis] for r in rows])
    return hit[0]


def assert_vpr_row_is_table(row, summary, workspaces):
    """Every cell of the runner's main table (and pooled row) and each workspace's solve
    (bounds, rounds) is the row's float, exactly; workspaces the run has not are NaN."""
    from avr.sweep.vpr_table1_exp import CELLS, SOLVE, WORKSPACES
    from avr.vpr.pipeline import METHODS
    blocks = {f"WS{w + 1}": summary["workspaces"][f"WS{w + 1}"]["methods"] for w in workspaces}
    blocks["pooled"] = summary["pooled"]["methods"]
    for b, methods in blocks.items():
        assert set(methods) == set(METHODS)
        for m in METHODS:
            for c in CELLS:
                assert float(row[f"{b}.{m}.{c}"]) == methods[m][c], f"{b}.{m}.{c}"
    for w in workspaces:
        solve = summary["workspaces"][f"WS{w + 1}"]["solver"]
        for k in SOLVE:
            assert float(row[f"WS{w + 1}.solver.{k}"]) == solve[k], f"WS{w + 1}.solver.{k}"
    for b in set(WORKSPACES) - set(blocks):
        assert all(math.isnan(float(row[f"{b}.{m}.{c}"])) for m in METHODS for c in CELLS), b
        assert all(math.isnan(float(row[f"{b}.solver.{k}"])) for k in SOLVE), b


# ---------------------------------------------------------------------------------------------
# Cheap: the specs, the columns, the refusals.

def test_specs_plan_one_evaluation_per_point_with_the_base_point():
    from avr.sweep import load_spec, make_plan
    from avr.sweep.aor_table1_exp import METRICS as AOR_METRICS
    from avr.sweep.vpr_table1_exp import METRICS as VPR_METRICS
    for path, axis, base, n in ((VPR_SPEC, "costs.image_cost", 5.0, 4 * 5 * 3 + 3 * 3),
                                (AOR_SPEC, "proposed.lambda_e", 0.3, 8 * 7 * 5 + 3)):
        spec, source = load_spec(path)
        plan = make_plan(spec, source)
        assert len(plan.runs) == len(plan.groups) == len(plan.chunks) == 3   # one run a group
        assert base in plan.axis_values[axis] and spec.seed_list() == (0,)
        assert len(plan.definition.metrics) == n
        cfg = next(c for c, r in zip(plan.configs, plan.runs) if dict(r.values)[axis] == base)
        assert cfg.seed == 0
    assert "WS2.random_matched.mean_travel" in VPR_METRICS
    assert "all.nvp_matched.torque_per_scan" in AOR_METRICS and "lambda_scale" in AOR_METRICS


def test_table_experiments_refuse_what_their_columns_cannot_hold():
    from avr.aor.pipeline import load_config as aor_config
    from avr.sweep import aor_table1_exp, vpr_table1_exp
    from avr.vpr.pipeline import load_config as vpr_config
    small = REPO / "configs" / "vpr_small.yaml"
    with pytest.raises(ConfigError, match=r"spec: 'seed' = 3: a vpr_table1 run's seed is the "
                                          r"sweep's \(`seeds: \[3\]`"):
        vpr_table1_exp.make(vpr_config(small, ["seed=3"]), "spec")
    with pytest.raises(ConfigError, match=r"'workspaces' = \[0, 3\]: vpr_table1 has columns"):
        vpr_table1_exp.check(vpr_config(small, ["workspaces=[0,3]",
                                                "scene.difficulty_by_workspace=[]",
                                                "calibration.targets=[0.8,0.7,0.6,0.5]"]), "spec")
    aor_small = REPO / "configs" / "aor_small.yaml"
    with pytest.raises(ConfigError, match=r"'eval.targets' = \['mug', 'can'\]: aor_table1 has "
                                          r"columns for the paper's targets"):
        aor_table1_exp.make(aor_config(aor_small, ["eval.targets=[mug,can]"]), "spec")
    with pytest.raises(ConfigError, match=r"'seed' = 1: an aor_table1 run's seed"):
        aor_table1_exp.make(aor_config(aor_small, ["seed=1"]), "spec")
    assert vpr_table1_exp.make(vpr_config(small), "spec").config.seed == 0


def test_plots_must_name_metrics():
    from avr.sweep.registry import ExperimentDef, check
    from avr.sweep.vpr_table1_exp import DEF
    with pytest.raises(ValueError, match=r"'plots' names no metric: \['WS4.proposed.x'\]"):
        check(ExperimentDef(name="t", schema=DEF.schema, vmapped=(), metrics=DEF.metrics,
                            make=DEF.make, plots=DEF.plots + ("WS4.proposed.x",)))
    assert check(DEF).plots == DEF.plots and set(DEF.plots) <= set(DEF.metrics)


def test_aor_rows_of_pools_targets_and_maps_nulls_to_nan():
    """rows_of on a hand-made evaluation: one row per target class from object 0's entries
    only (two seeds of mug pooled), `all` over every target; method_row's None -> NaN."""
    from avr.aor.pipeline import METHODS
    from avr.sweep.aor_table1_exp import metrics_of, rows_of

    def runs(steps, torque):
        n = len(steps)
        return dict(belief=np.full(n, 0.5), steps=np.asarray(steps), torque=np.asarray(torque),
                    correct=np.ones(n, bool), guess=np.zeros(n, int),
                    e_loc_cm=np.full(n, np.nan), e_ori_deg=np.zeros(n), x0=np.zeros(n, int))

    def entry(cls, steps, torque):
        return dict({m: runs(steps, torque) for m in METHODS}, _truth=dict(cls=cls))
    ev = type("Ev", (), {})()
    ev.main = {m: None for m in METHODS}
    ev.runs = {(1, 0, 0): entry("mug", [1, 3], [10.0, 30.0]),
               (2, 0, 0): entry("mug", [2], [20.0]),
               (1, 1, 0): entry("bottle", [4], [80.0]),
               (1, 0, 1): entry("glasses", [9], [900.0])}          # not a target: object 1
    rows = rows_of(ev)
    assert set(rows) == {"mug", "bottle", "all"}
    assert rows["mug"]["proposed"]["steps"] == 2.0 and rows["mug"]["proposed"]["torque"] == 20.0
    assert rows["all"]["static"]["torque_per_scan"] == 140.0 / 10.0
    lam = dict(scale=2.0, matched_scan_cost=0.25, nvp=dict(wrong_cost=12.0))
    out = metrics_of(rows, lam)
    assert out["bottle.greedy.steps"] == 4.0 and out["lambda_scale"] == 2.0
    assert math.isnan(out["mug.proposed.e_loc_cm"])                 # rms of NaN -> None -> NaN
    assert math.isnan(out["glasses.proposed.steps"]) and math.isnan(out["handlebottle.nvp.belief"])


# ---------------------------------------------------------------------------------------------
# Paper 1 against its runner, in one process, synthetic PDVs in place of the CNN stage.

def _synthetic_perception(config, workspace, *, training=0, log=None):
    """A stand-in for avr.vpr.pipeline.perception (same fields): synthetic PDVs of the
    workspace, training and seed, no images and no CNN."""
    from avr.vpr.perception import ROLES, SAMPLE_FRAMES, Perception
    from avr.vpr.pipeline import synthetic_pdv
    sc = config.scene
    seed = 1000 * config.seed + 100 * workspace + 10 * training
    pdv = {r: synthetic_pdv(sc.num_routes, sc.route_length, 2.0, 1.0, seed + i)
           for i, r in enumerate(ROLES)}
    truth = np.arange(sc.num_routes)[:, None]
    return Perception(pdv=pdv, accuracy={r: float((p.argmax(-1) == truth).mean())
                                         for r, p in pdv.items()},
                      history=[dict(epoch=0, loss=0.0, accuracy=0.0)], train_s=0.0,
                      sample={r: np.zeros((sc.num_routes, SAMPLE_FRAMES, 4, 4, 3), np.uint8)
                              for r in ROLES},
                      key=f"synthetic-{seed}", cached=False, checkpoint="")


def test_vpr_table1_base_row_is_the_runners_table(tmp_path, monkeypatch):
    from avr.sweep import load_spec, make_plan, run_sweep
    from avr.vpr import pipeline
    from experiments import vpr as runner
    monkeypatch.setattr(pipeline, "perception", _synthetic_perception)
    # Workspace index 1 alone (WS2): its keys are not the first workspace's defaults, and a
    # column mix-up leaves WS2 NaN.
    sets = VPR_TINY + ["workspaces=[1]", f"cache_dir={tmp_path / 'cache'}"]
    assert runner.main(["--config", str(REPO / "configs" / "vpr_small.yaml"), "--out",
                        str(tmp_path / "runner"), "--no-ablations", *_sets(sets)]) == 0
    summary = json.loads((tmp_path / "runner" / "summary.json").read_text())
    spec, source = load_spec(VPR_SPEC, ["base." + s for s in sets]
                             + ["axes={costs.image_cost: [10.0, 5.0]}"])
    run_sweep(make_plan(spec, source), tmp_path / "sweep", progress=False)
    rows = _rows(tmp_path / "sweep" / "results.csv")
    assert [float(r["costs.image_cost"]) for r in rows] == [10.0, 5.0]
    assert_vpr_row_is_table(_one_row(rows, "costs.image_cost", 5.0), summary, [1])
    other = _one_row(rows, "costs.image_cost", 10.0)
    assert all(np.isfinite(float(other[f"WS2.{m}.success_rate"])) for m in pipeline.METHODS)
    assert float(other["WS2.single.mean_observations"]) == 1.0
    from avr.sweep.vpr_table1_exp import PLOTS               # plots/ only for these columns
    assert sorted(f.stem for f in (tmp_path / "sweep" / "plots").iterdir()) == sorted(PLOTS)


# ---------------------------------------------------------------------------------------------
# Slow: both command lines end to end.

@pytest.mark.slow
def test_vpr_table1_cli_reproduces_the_runner_end_to_end(tmp_path):
    """`python -m experiments.vpr` and `avr sweep configs/sweeps/vpr_table1.yaml`, each in a
    process of its own, CNN stage included (two workspaces, two trainings each)."""
    sets = VPR_TINY + ["workspaces=[0,1]", "classifier.trainings=2",
                       f"cache_dir={tmp_path / 'cache'}"]
    subprocess.run([sys.executable, "-m", "experiments.vpr", "--config",
                    "configs/vpr_small.yaml", "--out", str(tmp_path / "runner"), "--no-ablations",
                    *_sets(sets)], cwd=REPO, env=_env(), check=True, timeout=1500,
                   capture_output=True)
    summary = json.loads((tmp_path / "runner" / "summary.json").read_text())
    res = subprocess.run([sys.executable, "-m", "avr.cli", "sweep", str(VPR_SPEC), "--out",
                          str(tmp_path / "sweep"), "--no-progress", "--json",
                          *_sets(["base." + s for s in sets]
                                 + ["axes.costs.image_cost=[5.0,10.0]"])],
                         cwd=REPO, env=_env(), timeout=1500, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = _rows(tmp_path / "sweep" / "results.csv")
    assert_vpr_row_is_table(_one_row(rows, "costs.image_cost", 5.0), summary, [0, 1])


@pytest.mark.slow
def test_aor_table1_base_row_is_the_runners_tables(tmp_path):
    """`python -m experiments.aor` and `avr sweep configs/sweeps/aor_table1.yaml` (one process
    each) on the tiny protocol: the base row holds the runner's `objects` / `all_targets` rows
    and lambda selection, exactly."""
    from avr.aor.pipeline import METHODS
    from avr.sweep.aor_table1_exp import CELLS, TARGETS
    sets = AOR_TINY + [f"cache_dir={tmp_path / 'cache'}"]
    subprocess.run([sys.executable, "-m", "experiments.aor", "--config", "configs/aor_small.yaml",
                    "--out", str(tmp_path / "runner"), "--no-progress", *_sets(sets)],
                   cwd=REPO, env=_env(), check=True, timeout=1500, capture_output=True)
    summary = json.loads((tmp_path / "runner" / "summary.json").read_text())
    res = subprocess.run([sys.executable, "-m", "avr.cli", "sweep", str(AOR_SPEC), "--out",
                          str(tmp_path / "sweep"), "--no-progress", "--json",
                          *_sets(["base." + s for s in sets]
                                 + ["axes.proposed.lambda_e=[0.3,0.6]"])],
                         cwd=REPO, env=_env(), timeout=1500, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    row = _one_row(_rows(tmp_path / "sweep" / "results.csv"), "proposed.lambda_e", 0.3)
    blocks = dict(summary["objects"], all=summary["all_targets"])
    assert set(blocks) == {"mug", "bottle", "all"}
    for b, methods in blocks.items():
        assert set(methods) == set(METHODS)
        for m in METHODS:
            for c in CELLS:
                want = methods[m][c]
                got = float(row[f"{b}.{m}.{c}"])
                assert (math.isnan(got) if want is None else got == want), f"{b}.{m}.{c}"
    for b in set(TARGETS) - set(blocks):
        assert math.isnan(float(row[f"{b}.proposed.torque"]))
    lam = summary["lambda_selection"]
    assert float(row["lambda_scale"]) == lam["scale"]
    assert float(row["nvp_wrong_cost"]) == lam["nvp"]["wrong_cost"]
    assert float(row["matched_scan_cost"]) == lam["matched_scan_cost"]
