"""Paper 1 end to end: cross-season visual route classification with a PDV-based NBV planner.

    python -m experiments.vpr --config configs/vpr_small.yaml --out DIR [--set key.sub=value ...]

Per workspace: render the three domains (classifier / planner / test), train the place
classifier on the classifier domain, estimate O(o | x, c) from planner-domain PDVs, build the
MOMDP (exported to POMDPX), solve it, and evaluate single / random (the paper's) / random_legal /
random_matched / proposed on the test domain
(45 starts x 4 routes), then the configured planner ablations and a C_b x C_l sweep of the
proposed method. Writes DIR/summary.json ({meta, workspaces: {WS: {methods, paired, answer_rule,
...}}, ablations, sweep}; docs/vpr.md's tables are made from it by experiments.tables_vpr),
per_test.npz (per-test outcomes), table.{csv,md}, sweep.{csv,md}, details.json, plots,
checkpoints and POMDPX models.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from avr import config as _avr_config

from avr.vpr.classifier import ClassifierConfig
from avr.vpr.obsmodel import ObsConfig
from avr.vpr.scenes import SEASONS, SceneConfig
from avr.vpr.task import Costs

METHODS = ("single", "random", "random_legal", "random_matched", "proposed")
# Paired comparisons written to summary.json: proposed against each baseline.
PAIRS = tuple(("proposed", m) for m in METHODS if m != "proposed")
# Sections an ablation may override: they change the planner, not the images or the CNN.
ABLATION_SECTIONS = ("obs", "task", "costs", "solver", "mht")


# Bad configurations raise avr.config.ConfigError ("FILE:LINE: 'dotted.key' = value: message").
ConfigError = _avr_config.ConfigError


@dataclass(frozen=True)
class TaskConfig:
    refine: int = 1                  # grid cells per L/8 (G = 8 refine)
    discount: float = 0.95           # gamma (the paper has none; see docs/vpr.md)
    horizon: int = 0                 # step cap T in the state (0: none); used with gamma near 1


@dataclass(frozen=True)
class SolverConfig:
    timeout: float = 10.0            # s per solve
    precision: float = 0.5


@dataclass(frozen=True)
class PureSolverConfig:
    """avr.vpr.run's in-graph solve (not used by this runner's host solver)."""
    steps: int = 32                  # rounds ...
    trials: int = 8                  # ... of this many trials ...
    depth: Optional[int] = None      # ... of this depth (None: from the discount)


@dataclass(frozen=True)
class MHTConfig:
    hypotheses: int = 5              # H
    spread: float = 14.0             # frames: hypothesised starts = true start + U[-spread, spread]


@dataclass(frozen=True)
class EvalConfig:
    starts: int = 45
    spacing: int = 5
    max_steps: int = 10
    seeds: int = 1                   # repetitions (hypotheses and random actions re-drawn)


@dataclass(frozen=True)
class DomainConfig:
    classifier: str = "late_spring"  # NCLT 2012-05-26
    planner: str = "spring"          # NCLT 2012-05-11
    test: str = "early_spring"       # NCLT 2012-03-31


@dataclass(frozen=True)
class SweepConfig:
    image_cost: tuple = (0.0, 5.0, 20.0)     # C_b values
    move_cost: tuple = (0.0, 15.0, 40.0)     # C_l values
    workspaces: tuple = (0,)
    seeds: int = 1
    timeout: float = 5.0                     # s per solve


@dataclass(frozen=True)
class NCLTConfig:
    root: str = ""                           # empty: synthetic images; else an NCLT root folder
    camera: int = 5
    starts_m: tuple = (0.0, 700.0, 1400.0)   # workspace k starts this far along the trajectory
    length_m: float = 600.0                  # and covers this travel distance (C equal routes)
    sessions: tuple = ("2012-05-26", "2012-05-11", "2012-03-31")   # classifier, planner, test


@dataclass(frozen=True)
class Config:
    seed: int = 0
    workspaces: tuple = (0, 1, 2)
    scene: SceneConfig = field(default_factory=SceneConfig)
    domains: DomainConfig = field(default_factory=DomainConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    obs: ObsConfig = field(default_factory=ObsConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    costs: Costs = field(default_factory=Costs)
    solver: SolverConfig = field(default_factory=SolverConfig)
    pure_solver: PureSolverConfig = field(default_factory=PureSolverConfig)
    mht: MHTConfig = field(default_factory=MHTConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    nclt: NCLTConfig = field(default_factory=NCLTConfig)
    plot_episodes: int = 4
    cache_dir: str = ".cache/vpr"
    # {name: {"section.key": value}}: planner variants re-solved on the same CNN and tests
    ablations: dict = field(default_factory=dict)


def load_config(path, overrides=()) -> Config:
    """Read a YAML config through avr.config (pydantic schema VPRConfig: unknown keys, types,
    ranges, seasons, obs kinds and every ablation's overrides checked, errors naming the file,
    line, key and value), apply dotted `overrides` ("task.discount=0.9"), return the Config
    dataclasses this runner passes on (avr.vpr's SceneConfig, ClassifierConfig, ObsConfig, Costs)."""
    model = _avr_config.load(path, _avr_config.VPRConfig, overrides)
    cfg = _avr_config.to_dataclass(model, Config)
    for name, sets in cfg.ablations.items():
        apply_overrides(cfg, sets, f"{path}: ablations.{name}")          # raises on a bad key
    return cfg


def apply_overrides(cfg: Config, sets, where: str) -> Config:
    """cfg with dotted overrides {"section.key": value} applied (sections: ABLATION_SECTIONS),
    each section re-validated by its avr.config schema."""
    if not isinstance(sets, dict):
        raise ConfigError(f"{where}: expected a mapping of section.key: value, got {sets!r}")
    by_section: dict = {}
    for key, value in sets.items():
        parts = str(key).split(".")
        if len(parts) != 2 or parts[0] not in ABLATION_SECTIONS:
            raise ConfigError(f"{where}.{key}: expected section.key with section in {ABLATION_SECTIONS}")
        by_section.setdefault(parts[0], {})[parts[1]] = value
    out = cfg
    for section, values in by_section.items():
        current = getattr(cfg, section)
        merged = {f.name: getattr(current, f.name) for f in dataclasses.fields(current)}
        for k in values:
            if k not in merged:
                raise ConfigError(f"{where}.{section}.{k}: unknown key (known: {sorted(merged)})")
        schema = _avr_config.VPRConfig.model_fields[section].annotation
        data = json.loads(json.dumps({**merged, **values}))
        model = _avr_config.validate(data, schema, source=where, prefix=section)
        out = dataclasses.replace(out, **{section: _avr_config.to_dataclass(model, type(current))})
    return out


def _log(msg: str) -> None:
    print(f"[vpr {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _bar(total, desc):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, mininterval=2.0)


def render_cached(cfg: Config, workspace: int, season: str) -> np.ndarray:
    """render_workspace with an on-disk cache keyed by the scene config (deterministic renders)."""
    from avr.vpr.scenes import render_workspace
    key = hashlib.sha1(repr((cfg.scene, workspace, season, cfg.seed)).encode()).hexdigest()[:16]
    path = Path(cfg.cache_dir) / f"ws{workspace}_{season}_{key}.npy"
    if path.is_file():
        return np.load(path)
    with _bar(cfg.scene.num_routes * cfg.scene.route_length, f"render ws{workspace + 1} {season}") as bar:
        imgs = render_workspace(cfg.scene, workspace, season, seed=cfg.seed, progress=bar.update)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, imgs)
    return imgs


def prepare_workspace(cfg: Config, workspace: int, out: Path, reuse: Path | None = None) -> dict:
    """Images -> classifier -> PDVs of every domain. Returns dict of PDVs [C, L, C] per role.

    reuse: a previous run's output folder of the same config: its pdv_wsN.npz (the PDVs of the
    CNN trained there) replaces training; its summary.json supplies the training record."""
    import jax
    from avr.vpr.classifier import predict_pdv, preprocess, save_checkpoint, train_classifier
    sc = cfg.scene
    k, length = sc.num_routes, sc.route_length
    roles = ("classifier", "planner", "test")
    if cfg.nclt.root:
        from avr.vpr.nclt import load_workspace
        if workspace >= len(cfg.nclt.starts_m):
            raise ConfigError(f"nclt.starts_m has no entry for workspace {workspace}")
        imgs = {}
        for role, session in zip(roles, cfg.nclt.sessions):
            with _bar(k * length, f"load ws{workspace + 1} {session}") as bar:
                imgs[role] = load_workspace(cfg.nclt.root, session, camera=cfg.nclt.camera,
                                            num_routes=k, route_length=length, size=sc.image_size,
                                            start_m=cfg.nclt.starts_m[workspace],
                                            length_m=cfg.nclt.length_m, progress=bar.update)[0]
    else:
        imgs = {role: render_cached(cfg, workspace, getattr(cfg.domains, role)) for role in roles}
    if reuse is not None:
        name = f"WS{workspace + 1}"
        data = np.load(reuse / f"pdv_{name.lower()}.npz")
        pdv = {role: data[f"pdv_{role}"] for role in roles}
        acc = {role: float((p.argmax(-1) == np.arange(k)[:, None]).mean()) for role, p in pdv.items()}
        old = json.loads((reuse / "summary.json").read_text()) if (reuse / "summary.json").is_file() else {}
        rec = old.get("workspaces", {}).get(name, {}).get("classifier", {})
        history = [{"epoch": cfg.classifier.epochs, "loss": rec.get("final_loss", float("nan")),
                    "accuracy": rec.get("final_batch_accuracy", float("nan"))}]
        _log(f"{name}: PDVs reused from {reuse}; single-view accuracy " +
             ", ".join(f"{r} {100 * a:.1f}%" for r, a in acc.items()))
        sample = {role: im[:, ::75][:, :3] for role, im in imgs.items()}
        return dict(pdv=pdv, accuracy=acc, history=history, train_s=rec.get("train_s", float("nan")),
                    sample=sample)
    flat = lambda a: preprocess(a.reshape((-1,) + a.shape[2:]), cfg.classifier.input_size)
    labels = np.repeat(np.arange(k), length)
    t0 = time.perf_counter()
    with _bar(cfg.classifier.epochs, f"train ws{workspace + 1}") as bar:
        def progress(h):
            bar.update(1)
            bar.set_postfix(loss=f"{h['loss']:.3f}", acc=f"{h['accuracy']:.2f}")
        state, history = train_classifier(cfg.classifier, flat(imgs["classifier"]), labels,
                                          jax.random.PRNGKey(cfg.seed * 1000 + workspace),
                                          progress=progress)
    train_s = time.perf_counter() - t0
    save_checkpoint(state, out / f"classifier_ws{workspace + 1}.msgpack")
    pdv = {role: predict_pdv(state, flat(im)).reshape(k, length, k) for role, im in imgs.items()}
    acc = {role: float((p.argmax(-1) == np.arange(k)[:, None]).mean()) for role, p in pdv.items()}
    _log(f"ws{workspace + 1}: classifier trained in {train_s:.0f} s, final loss "
         f"{history[-1]['loss']:.3f}; single-view accuracy " +
         ", ".join(f"{r} {100 * a:.1f}%" for r, a in acc.items()))
    sample = {role: im[:, ::75][:, :3] for role, im in imgs.items()}
    return dict(pdv=pdv, accuracy=acc, history=history, train_s=train_s, sample=sample)


_WARM: set = set()      # MOMDP shapes already compiled by the solver in this process


def build_planner(cfg: Config, image_obs: np.ndarray, costs: Costs, timeout: float, seed: int):
    import jax.numpy as jnp
    from avr.pomdp.solver import solve
    from avr.vpr import mht
    from avr.vpr.evaluate import Planner
    from avr.vpr.task import Grid, build_momdp
    grid = Grid(cfg.scene.route_length, cfg.task.refine)
    model = build_momdp(grid, image_obs, costs, cfg.task.discount, horizon=cfg.task.horizon)
    # The solver compiles per shape and per discount (its trial depth follows from the discount).
    shape = (model.num_actions, model.num_x, model.num_y, model.num_observations, float(cfg.task.discount))
    if shape not in _WARM:
        # The solver stops at its deadline even while compiling (trivial bounds if nothing
        # compiled in time), and keeps compiled rounds across solves: a throw-away solve with the
        # same timeout compiles first, so the real solve's timeout is spent on rounds. (A 5 s
        # warm-up left the full run's first solve at the trivial bounds at a load of ~16.)
        solve(model, timeout=timeout, precision=cfg.solver.precision, seed=seed)
        _WARM.add(shape)
    res = solve(model, timeout=timeout, precision=cfg.solver.precision, seed=seed)
    planner = Planner(model=model, alphas=res.alphas, image_obs=np.asarray(image_obs, np.float32),
                      costs=np.asarray(mht.paper_action_costs(costs.image_cost, costs.move_cost)),
                      horizon=cfg.task.horizon)
    return model, res, planner


def evaluate_methods(cfg: Config, planner, pdv_test: np.ndarray, seed: int, methods=METHODS):
    import jax
    from avr.vpr.evaluate import EpisodeDomain, hypothesis_starts, run_tests, test_set
    from avr.vpr.obsmodel import discretise
    sc = cfg.scene
    domain = EpisodeDomain(obs=np.asarray(discretise(cfg.obs, pdv_test)),
                           log_pdv=np.log(np.maximum(pdv_test, 1e-12)).astype(np.float32))
    routes, starts = test_set(sc.route_length, sc.num_routes, cfg.eval.starts, cfg.eval.spacing)
    if "random_matched" in methods and "proposed" not in methods:
        raise ValueError("random_matched needs proposed's image counts: evaluate proposed too")
    # proposed first: random_matched copies its image count on each test.
    order = sorted(methods, key=lambda m: (m != "proposed", methods.index(m)))
    out = {m: [] for m in methods}
    traces = {}
    for rep in range(cfg.eval.seeds):
        key = jax.random.PRNGKey(seed * 7919 + rep)
        k_h, k_e = jax.random.split(key)
        hyp = hypothesis_starts(k_h, starts, cfg.mht.hypotheses, cfg.mht.spread, sc.route_length)
        keys = jax.random.split(k_e, len(starts))
        for m in order:
            targets = out["proposed"][rep]["n_obs"] if m == "random_matched" else None
            res, trace = run_tests(planner, domain, routes, starts, hyp, keys, targets, method=m,
                                   route_length=sc.route_length, cells=8 * cfg.task.refine,
                                   max_steps=cfg.eval.max_steps)
            out[m].append(jax.tree.map(np.asarray, res))
            if rep == 0:
                traces[m] = jax.tree.map(np.asarray, trace)
    merged = {m: {k: np.concatenate([r[k] for r in rs]) for k in rs[0]} for m, rs in out.items()}
    return merged, traces, (routes, starts)


def run_sweep(cfg: Config, image_obs_by_ws: dict, pdv_by_ws: dict, out: Path) -> list:
    import jax
    from avr.vpr.evaluate import (Planner, EpisodeDomain, hypothesis_starts, pad_alphas, run_sweep as sweep_fn,
                                  summarise, test_set)
    from avr.vpr.obsmodel import discretise
    sc, sw = cfg.scene, cfg.sweep
    grid_pts = [(cb, cl) for cb in sw.image_cost for cl in sw.move_cost]
    rows = []
    routes, starts = test_set(sc.route_length, sc.num_routes, cfg.eval.starts, cfg.eval.spacing)
    total = len(sw.workspaces) * len(grid_pts)
    with _bar(total, "sweep solves") as bar:
        for ws in sw.workspaces:
            planners = []
            for i, (cb, cl) in enumerate(grid_pts):
                costs = dataclasses.replace(cfg.costs, image_cost=cb, move_cost=cl)
                _, res, planner = build_planner(cfg, image_obs_by_ws[ws], costs, sw.timeout, cfg.seed + i)
                planners.append(planner)
                bar.update(1)
            n_max = max(int(p.alphas.values.shape[0]) for p in planners)
            planners = [p.replace(alphas=pad_alphas(p.alphas, n_max)) for p in planners]
            stacked = jax.tree.map(lambda *xs: np.stack(xs), *planners)
            pdv = pdv_by_ws[ws]
            domain = EpisodeDomain(obs=np.asarray(discretise(cfg.obs, pdv)),
                                log_pdv=np.log(np.maximum(pdv, 1e-12)).astype(np.float32))
            for rep in range(sw.seeds):
                key = jax.random.PRNGKey(10_000 + 31 * ws + rep)
                k_h, k_e = jax.random.split(key)
                hyp = np.stack([hypothesis_starts(jax.random.fold_in(k_h, i), starts, cfg.mht.hypotheses,
                                                  cfg.mht.spread, sc.route_length)
                                for i in range(len(grid_pts))])                       # [M, E, H]
                keys = jax.random.split(k_e, len(grid_pts) * len(starts)).reshape(len(grid_pts), len(starts), -1)
                res = sweep_fn(stacked, domain, routes, starts, hyp, keys, route_length=sc.route_length,
                               cells=8 * cfg.task.refine, max_steps=cfg.eval.max_steps)
                res = jax.tree.map(np.asarray, res)
                for i, (cb, cl) in enumerate(grid_pts):
                    s = summarise({k: v[i] for k, v in res.items()})
                    cost = cb * s["mean_observations"] + cl * s["mean_travel"] / (sc.route_length / 8)
                    rows.append(dict(workspace=f"WS{ws + 1}", seed=rep, image_cost=cb, move_cost=cl,
                                     **s, mean_cost_paper_units=cost))
    return rows


def write_table(summary: dict, out: Path) -> str:
    """Table I of the paper: (a) success rate, (b) observations, (c) travel; CSV + Markdown."""
    wss = list(summary)
    parts = [("(a) success rate [%]", "success_rate", "{:.1f}"),
             ("(b) average number of observations", "mean_observations", "{:.2f}"),
             ("(c) average travel distance [frames]", "mean_travel", "{:.1f}")]
    md = []
    csv = ["metric,method," + ",".join(wss)]
    for title, key, fmt in parts:
        md += [f"**{title}**", "", "| method | " + " | ".join(wss) + " |",
               "|---|" + "---|" * len(wss)]
        for m in METHODS:
            vals = [fmt.format(summary[w][m][key]) for w in wss]
            md.append(f"| {m} | " + " | ".join(vals) + " |")
            csv.append(f"{key},{m}," + ",".join(vals))
        md.append("")
    (out / "table.csv").write_text("\n".join(csv) + "\n")
    text = "\n".join(md)
    (out / "table.md").write_text(text)
    return text


def write_rows(rows: list, path_csv: Path, path_md: Path) -> None:
    if not rows:
        return
    keys = list(rows[0])
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)
    path_csv.write_text("\n".join([",".join(keys)] + [",".join(fmt(r[k]) for k in keys) for r in rows]) + "\n")
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    md += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    path_md.write_text("\n".join(md) + "\n")


def plot_beliefs(traces: dict, routes, starts, path: Path, episodes: int, route_length: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tr = traces["proposed"]
    # One episode per route where possible, preferring those that took more than one image.
    length = (tr["action"] >= 0).sum(1)                                  # decisions per episode
    pick = []
    for c in range(int(routes.max()) + 1):
        idx = np.flatnonzero(routes == c)
        pick.append(int(idx[np.argmax(length[idx])]))
    pick = pick[:episodes]
    episodes = len(pick)
    fig, axes = plt.subplots(1, episodes, figsize=(3.2 * episodes, 2.8), squeeze=False)
    for ax, e in zip(axes[0], pick):
        acts = tr["action"][e]
        t_end = int(np.argmax(acts == 6)) if (acts == 6).any() else len(acts) - 1
        b = tr["belief"][e][: t_end + 1]
        for c in range(b.shape[1]):
            ax.plot(np.arange(len(b)), b[:, c], marker="o", label=f"c={c}" + (" (true)" if c == routes[e] else ""))
        ax.set_title(f"route {routes[e]}, start {int(starts[e])}", fontsize=9)
        ax.set_xlabel("decision step")
        ax.set_ylim(0, 1)
        names = ["a1", "a2", "a3", "a4", "a5", "a6", "a7"]
        for t in range(t_end + 1):
            ax.annotate(names[acts[t]], (t, 0.02), fontsize=7, ha="center")
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("mean belief over hypotheses")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tradeoff(rows: list, summary: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ws in sorted({r["workspace"] for r in rows}):
        rs = [r for r in rows if r["workspace"] == ws]
        for ax, key, label in ((axes[0], "mean_observations", "mean observations"),
                               (axes[1], "mean_travel", "mean travel [frames]")):
            ax.scatter([r[key] for r in rs], [r["success_rate"] for r in rs], label=f"proposed {ws} sweep")
            for r in rs:
                ax.annotate(f"({r['image_cost']:g},{r['move_cost']:g})", (r[key], r["success_rate"]), fontsize=7)
            for m, mk in (("single", "s"), ("random", "^"), ("random_legal", "v")):
                if ws in summary:
                    ax.scatter([summary[ws][m][key]], [summary[ws][m]["success_rate"]], marker=mk, s=60,
                               label=f"{m} {ws}")
            ax.set_xlabel(label)
            ax.set_ylabel("success rate [%]")
    axes[0].set_title("accuracy vs observations, labels (C_b, C_l)", fontsize=9)
    axes[1].set_title("accuracy vs travel", fontsize=9)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_samples(samples: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    roles = list(samples)
    rows = [np.concatenate([samples[r][c, j] for c in range(samples[r].shape[0])
                            for j in range(samples[r].shape[1])], axis=1) for r in roles]
    fig, ax = plt.subplots(figsize=(12, 3.2))
    ax.imshow(np.concatenate(rows, axis=0), interpolation="nearest")
    ax.set_yticks([(i + 0.5) * samples[roles[0]].shape[2] for i in range(len(roles))], roles)
    ax.set_xticks([])
    ax.set_title("WS1: 3 frames of each route (left to right: routes 0..3) in each domain", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def paired_tests(results: dict, pairs=PAIRS) -> dict:
    """{"a_vs_b": {success: McNemar, n_obs / travel: paired differences}} from per-test results."""
    from avr.stats import compare
    out = {}
    for a, b in pairs:
        if a in results and b in results:
            fa = {"success": results[a]["correct"], "n_obs": results[a]["n_obs"], "travel": results[a]["travel"]}
            fb = {"success": results[b]["correct"], "n_obs": results[b]["n_obs"], "travel": results[b]["travel"]}
            out[f"{a}_vs_{b}"] = compare(fa, fb, success="success", continuous=("n_obs", "travel"))
    return out


def answer_rule_test(result: dict) -> dict:
    """Belief-argmax answer vs PDV-product answer on the same episodes (McNemar)."""
    from avr.stats import mcnemar
    return mcnemar(result["correct_belief"], result["correct"])


def _git_commit() -> str:
    import subprocess
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def run_ablations(cfg: Config, prep_by_ws: dict, main_results: dict, out: dict | None = None,
                  on_done=None) -> dict:
    """Each ablation re-solves the planner with its overrides on the same CNN, PDVs and tests
    (same seeds, so the same hypotheses), evaluates proposed, and compares it (paired) with the
    main proposed and with the paper's random. Fills `out` as it goes and calls on_done() after
    each variant (so a long run leaves every finished variant in summary.json)."""
    from avr.vpr.evaluate import summarise
    from avr.vpr.obsmodel import estimate_observation_model
    out = {} if out is None else out
    for name, sets in cfg.ablations.items():
        var = apply_overrides(cfg, sets, f"ablations.{name}")
        out[name] = {"overrides": dict(sets), "workspaces": {}}
        for ws, prep in prep_by_ws.items():
            wname = f"WS{ws + 1}"
            image_obs = estimate_observation_model(var.obs, prep["pdv"]["planner"], 8 * var.task.refine)
            t0 = time.perf_counter()
            model, res, planner = build_planner(var, image_obs, var.costs, var.solver.timeout, var.seed)
            solve_s = time.perf_counter() - t0
            results, _, _ = evaluate_methods(var, planner, prep["pdv"]["test"], cfg.seed + ws,
                                             methods=("proposed",))
            r = results["proposed"]
            both = {"proposed": main_results[ws]["proposed"], "random": main_results[ws]["random"],
                    "ablation": r}
            entry = dict(summary=summarise(r), solver=dict(solve_s=solve_s, lower=res.lower, upper=res.upper,
                                                           num_alpha=res.num_alpha, num_x=model.num_x),
                         paired=paired_tests(both, (("ablation", "proposed"), ("ablation", "random"))),
                         answer_rule=answer_rule_test(r))
            out[name]["workspaces"][wname] = entry
            sm = entry["summary"]
            _log(f"ablation {name} {wname}: {sm['success_rate']:.1f}% obs {sm['mean_observations']:.2f} "
                 f"travel {sm['mean_travel']:.1f}; bounds [{res.lower:.2f}, {res.upper:.2f}] in {solve_s:.0f} s")
        if on_done is not None:
            on_done()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.vpr", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--reuse-pdv", metavar="DIR", default=None,
                    help="take each workspace's PDVs from DIR/pdv_wsN.npz (a run of the same config) "
                         "instead of training the CNN again")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import jax
    jax.config.update("jax_compilation_cache_dir", str(Path(".cache/jax").resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from avr.pomdp.io import save_model
    from avr.vpr.evaluate import summarise
    from avr.vpr.obsmodel import estimate_observation_model

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(Path(args.config).read_text())
    t_start = time.perf_counter()
    commit_at_start = _git_commit()     # the code this run loaded (HEAD may move while it runs)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    table, details, image_obs_by_ws, pdv_test_by_ws = {}, {}, {}, {}
    workspaces, prep_by_ws, results_by_ws, per_test = {}, {}, {}, {}
    samples = None
    for ws in cfg.workspaces:
        name = f"WS{ws + 1}"
        prep = prepare_workspace(cfg, ws, out, Path(args.reuse_pdv) if args.reuse_pdv else None)
        prep_by_ws[ws] = prep
        if samples is None:
            samples = prep["sample"]
        image_obs = estimate_observation_model(cfg.obs, prep["pdv"]["planner"], 8 * cfg.task.refine)
        image_obs_by_ws[ws], pdv_test_by_ws[ws] = image_obs, prep["pdv"]["test"]
        np.savez_compressed(out / f"pdv_{name.lower()}.npz", image_obs=image_obs,
                            **{f"pdv_{role}": p for role, p in prep["pdv"].items()})
        t0 = time.perf_counter()
        model, res, planner = build_planner(cfg, image_obs, cfg.costs, cfg.solver.timeout, cfg.seed)
        solve_s = time.perf_counter() - t0
        _log(f"{name}: MOMDP X={model.num_x} Y={model.num_y} A={model.num_actions} "
             f"O={model.num_observations}; solved in {solve_s:.1f} s, bounds [{res.lower:.2f}, "
             f"{res.upper:.2f}], {res.num_alpha} alpha vectors")
        pomdpx_note = "ok"
        try:
            save_model(model, out / f"vpr_{name.lower()}.pomdpx")
        except Exception as err:            # io is being finished by another helper
            pomdpx_note = f"save_model failed: {type(err).__name__}: {err}"
            _log(f"{name}: POMDPX export failed: {pomdpx_note}")
        t0 = time.perf_counter()
        results, traces, (routes, starts) = evaluate_methods(cfg, planner, prep["pdv"]["test"], cfg.seed + ws)
        eval_s = time.perf_counter() - t0
        results_by_ws[ws] = results
        table[name] = {m: summarise(results[m]) for m in METHODS}
        _log(f"{name}: " + "; ".join(f"{m} {v['success_rate']:.1f}% obs {v['mean_observations']:.2f} "
                                     f"travel {v['mean_travel']:.1f}" for m, v in table[name].items())
             + f" ({eval_s:.1f} s)")
        workspaces[name] = dict(
            methods=table[name], paired=paired_tests(results),
            answer_rule={m: answer_rule_test(results[m]) for m in METHODS},
            single_view_accuracy=prep["accuracy"],
            classifier=dict(train_s=prep["train_s"], final_loss=prep["history"][-1]["loss"],
                            final_batch_accuracy=prep["history"][-1]["accuracy"]),
            solver=dict(solve_s=solve_s, lower=res.lower, upper=res.upper, num_alpha=res.num_alpha,
                        num_x=model.num_x, num_observations=model.num_observations),
            tests=int(len(results["proposed"]["correct"])))
        for m in METHODS:
            for k in ("correct", "correct_belief", "n_obs", "travel", "illegal_end"):
                per_test[f"{name}/{m}/{k}"] = np.asarray(results[m][k])
        details[name] = dict(single_view_accuracy=prep["accuracy"], classifier_train_s=prep["train_s"],
                             classifier_history=prep["history"], solve_s=solve_s, lower=res.lower,
                             upper=res.upper, num_alpha=res.num_alpha, eval_s=eval_s,
                             clamped={m: int(results[m]["clamped"].sum()) for m in METHODS},
                             pomdpx=pomdpx_note)
        if ws == cfg.workspaces[0] and cfg.plot_episodes > 0:
            plot_beliefs(traces, routes, starts, out / "vpr_beliefs.png", cfg.plot_episodes,
                         cfg.scene.route_length)
    summary = dict(meta=dict(config=str(args.config), overrides=list(args.set), commit=commit_at_start,
                             started=started,
                             reuse_pdv=args.reuse_pdv,
                             eval_seeds=cfg.eval.seeds, discount=cfg.task.discount,
                             horizon=cfg.task.horizon, refine=cfg.task.refine, obs_kind=cfg.obs.kind,
                             classifier=dataclasses.asdict(cfg.classifier),
                             date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())),
                   workspaces=workspaces, ablations={}, sweep=[])

    def write_summary():
        summary["meta"]["total_s"] = time.perf_counter() - t_start
        (out / "summary.json").write_text(json.dumps(summary, indent=1))

    write_summary()
    np.savez_compressed(out / "per_test.npz", **per_test)
    text = write_table(table, out)
    plot_samples(samples, out / "vpr_domains.png")
    if cfg.ablations and not args.no_ablations:
        t0 = time.perf_counter()
        run_ablations(cfg, prep_by_ws, results_by_ws, out=summary["ablations"], on_done=write_summary)
        details["ablations_s"] = time.perf_counter() - t0
        write_summary()
    rows = []
    if not args.no_sweep and cfg.sweep.workspaces:
        missing = [w for w in cfg.sweep.workspaces if w not in image_obs_by_ws]
        if missing:
            print(f"error: {args.config}: sweep.workspaces {missing} not in workspaces", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        rows = run_sweep(cfg, image_obs_by_ws, pdv_test_by_ws, out)
        details["sweep_s"] = time.perf_counter() - t0
        write_rows(rows, out / "sweep.csv", out / "sweep.md")
        plot_tradeoff(rows, table, out / "vpr_tradeoff.png")
        summary["sweep"] = rows
        write_summary()
    details["total_s"] = time.perf_counter() - t_start
    (out / "details.json").write_text(json.dumps(details, indent=2))
    print(text)
    _log(f"done in {details['total_s']:.0f} s -> {out}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
