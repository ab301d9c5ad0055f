"""Configuration of the paper-2 experiment (configs/aor*.yaml) as frozen dataclasses.

Every YAML section maps to one dataclass below; an unknown key, a wrong type or a bad value
raises ConfigError naming the file and the dotted key. `--set a.b=value` overrides on the command
line go through the same checks.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml


class ConfigError(ValueError):
    """A bad configuration: the message names the file and the dotted key."""


@dataclass(frozen=True)
class PerceptionConfig:
    width: int = 160                 # depth image resolution (D415 scaled down)
    height: int = 120
    noise: bool = True               # D415-like depth noise and dropout
    tree_branching: int = 8          # vocabulary tree (Atanasov used k = 16, L = 5 on more views)
    tree_levels: int = 4
    # VP-tree training views per class (yaw 0): azimuth step x these elevations, radius as below.
    train_azimuth_step_deg: float = 30.0
    train_elevations_deg: tuple = (15.0, 35.0, 55.0, 75.0)
    keypoint_leaf: float = 0.02      # m, uniform-sampling keypoints (Atanasov's settings)
    normal_radius: float = 0.04
    fpfh_radius: float = 0.063
    segment_gate: float = 0.08       # m: a segment belongs to an object within this of its centre
    cluster_radius: float = 0.015    # m: Euclidean clustering distance of the segmentation
    # Test objects are instances, not the prototypes: each test scan sees every object scaled by
    # 1 + instance_jitter * N(0, 1) radially and, independently, vertically (clipped at 2.5
    # sigma). Training views and the observation-model scans use the prototypes (jitter 0).
    instance_jitter: float = 0.0


@dataclass(frozen=True)
class ViewpointConfig:
    # Planning viewpoints V(rho): rings of this azimuth step (a multiple of the 30-degree yaw
    # step) at these elevations, on the hemisphere of radius rho about each object.
    azimuth_step_deg: float = 30.0
    elevations_deg: tuple = (20.0, 45.0, 70.0)
    radius: float = 0.6              # rho (m), as the paper
    look_height: float = 0.08        # m: the hemisphere's centre (and every optical axis's aim)
                                     # is this far above the object's base


@dataclass(frozen=True)
class RobotConfig:
    payload: str = "hand+camera"
    base: tuple = (-0.3, 0.0, 0.0)   # robot base position in the table frame (m)


@dataclass(frozen=True)
class TrainingConfig:
    scans: int = 10                  # noisy scans per (viewpoint, hypothesis) for Pr(o | v, h)


@dataclass(frozen=True)
class ObsConfig:
    yaw_bins: int = 4                # observation yaw resolution (see avr/aor/obsmodel.py)
    laplace: float = 1.0             # add-alpha smoothing of the confusion counts


@dataclass(frozen=True)
class CostConfig:
    wrong_class: float = 4.0         # K* (eq. 2); must exceed pi * orientation_weight
    orientation_weight: float = 1.0  # multiplies K(r_hat, r) in radians
    move_fixed: float = 0.05         # cost of any scan
    move_per_m: float = 0.5          # cost per metre of sensor travel


@dataclass(frozen=True)
class ProposedConfig:
    lambda_m: float = 0.05           # lambda1 (J_M / mean J_M)
    lambda_e: float = 0.3            # lambda2 (J_E / mean J_E)


@dataclass(frozen=True)
class SolverConfig:
    timeout: float = 30.0
    precision: float = 1e-3
    discount: float = 0.99
    lookahead: bool = True           # act by one-step lookahead on the alpha vectors


@dataclass(frozen=True)
class NvpConfig:
    # NVP as Atanasov et al. define it: each scan costs measurement_cost + the great-circle
    # distance (m) on the viewing sphere, any wrong hypothesis (class or yaw) costs wrong_cost,
    # and it acts by the best alpha vector (no lookahead) of a solve of `timeout` seconds.
    measurement_cost: float = 1.0
    wrong_cost: float = 12.0
    timeout: float = 120.0


@dataclass(frozen=True)
class TuneConfig:
    # lambda (both weights times a scale) is chosen on these held-out seeds and on initial
    # viewpoints disjoint from the evaluation's (even reachable-view indices; evaluation: odd).
    seeds: tuple = (101, 102)
    runs: int = 10                   # runs per target and tuning seed
    lambda_scales: tuple = (0.5, 1.0, 2.0)


@dataclass(frozen=True)
class ParetoConfig:
    # Constant scan costs added to NVP (lambda = 0) for the energy / final-belief front; the
    # proposed planner's points are the tuning scales, its chosen one and nvp_matched's constant.
    scan_costs: tuple = (0.1, 0.3)


@dataclass(frozen=True)
class GreedyConfig:
    beta: float = 2.0                # nats per unit of move cost


@dataclass(frozen=True)
class RandomConfig:
    stop_belief: float = 0.9         # stop once the top class marginal reaches this
    max_steps: int = 6               # or after this many scans (initial one included)


@dataclass(frozen=True)
class EvalConfig:
    targets: tuple = ("mug", "bottle", "handlebottle", "glasses")
    runs: int = 5                    # runs per target from random initial viewpoints
    large_runs: int = 0              # > 0: also this many runs per target, written to DIR/runs<N>/
    test_scans: int = 4              # fresh test scans per (object, viewpoint)
    horizon: int = 12                # at most this many scans after the initial one
    target_position: tuple = (0.0, 0.0)
    target_yaw_deg: float = 60.0
    # Evaluation seeds: each draws the test scans' noise, the object instances (jitter), the
    # target yaw (random_yaw) and the initial viewpoints. The perception stages use `seed`.
    seeds: tuple = (1, 2, 3)
    # Target yaw drawn per seed and scene, uniform on [0, 360) at least yaw_grid_margin_deg from
    # the 30-degree hypothesis grid (false: target_yaw_deg).
    random_yaw: bool = False
    yaw_grid_margin_deg: float = 5.0
    # Overview scans that locate the objects (cameras on the sphere about the table centre).
    overview_azimuths_deg: tuple = (180.0, 60.0, 300.0)
    overview_elevation_deg: float = 65.0
    overview_radius: float = 0.9
    # Plans (viewpoint table, policies) are kept for object positions on this grid (m); each
    # object uses the plan of its estimated position snapped to the grid.
    plan_grid_m: float = 0.1
    # Other objects in the scene, [class, x, y, yaw_deg]; all are recognised, object by object.
    distractors: tuple = ()


@dataclass(frozen=True)
class Config:
    seed: int = 0
    cache_dir: str = ".cache/aor"
    # Hypothesis classes (names from avr.aor.objects), or "all" for the 23 of the catalogue.
    classes: Any = "all"
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    viewpoints: ViewpointConfig = field(default_factory=ViewpointConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    obs: ObsConfig = field(default_factory=ObsConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    proposed: ProposedConfig = field(default_factory=ProposedConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    nvp: NvpConfig = field(default_factory=NvpConfig)
    tune: TuneConfig = field(default_factory=TuneConfig)
    pareto: ParetoConfig = field(default_factory=ParetoConfig)
    greedy: GreedyConfig = field(default_factory=GreedyConfig)
    random: RandomConfig = field(default_factory=RandomConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def _coerce(value, default, where: str):
    """Check `value` against the type of the default; tuples from lists; ints accepted as floats."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    return value


def _build(cls, data, where: str, source: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{where or 'top level'}' must be a mapping, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{where}.{key}" if where else str(key)
        if key not in fields:
            raise ConfigError(f"{source}: unknown key '{dotted}' (known in "
                              f"'{where or 'top level'}': {', '.join(sorted(fields))})")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if cls is Config and key == "classes":
            if isinstance(value, list):
                value = tuple(value)
            if not (value == "all" or (isinstance(value, tuple) and value
                                       and all(isinstance(c, str) for c in value))):
                raise ConfigError(f"{source}: 'classes' must be \"all\" or a non-empty list of "
                                  f"class names, got {value!r}")
            kwargs[key] = value
        elif dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, dotted, source)
        else:
            kwargs[key] = _coerce(value, default, f"{source}: '{dotted}'")
    return cls(**kwargs)


def _parse_override(text: str):
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. eval.runs=50")
    key, value = text.split("=", 1)
    return key.strip().split("."), yaml.safe_load(value)


def load_config(path, overrides=()) -> Config:
    """Read a YAML config, apply dotted `overrides` ("eval.runs=50"), validate, return Config."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}{line}: not valid YAML ({getattr(err, 'problem', err)})") from None
    for text in overrides:
        keys, value = _parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text}: '{k}' is not a section")
        node[keys[-1]] = value
    cfg = _build(Config, data, "", str(path))
    validate(cfg, str(path))
    return cfg


def validate(cfg: Config, source: str) -> None:
    """Value checks that types cannot express (before anything heavy runs)."""
    from avr.aor import objects
    names = objects.class_names()
    classes = names if cfg.classes == "all" else cfg.classes
    if isinstance(classes, str) or not isinstance(classes, (list, tuple)):
        raise ConfigError(f"{source}: 'classes' must be \"all\" or a list of class names")
    for c in classes:
        if c not in names:
            raise ConfigError(f"{source}: 'classes': unknown class {c!r} (known: {', '.join(names)})")
    for c in cfg.eval.targets:
        if c not in classes:
            raise ConfigError(f"{source}: 'eval.targets': {c!r} is not among 'classes'")
    for i, d in enumerate(cfg.eval.distractors):
        if len(d) != 4 or d[0] not in classes:
            raise ConfigError(f"{source}: 'eval.distractors[{i}]' must be [class in 'classes', x, y, "
                              f"yaw_deg], got {d!r}")
    step = cfg.viewpoints.azimuth_step_deg
    if step <= 0 or abs(step / 30.0 - round(step / 30.0)) > 1e-9 or 360.0 % step > 1e-9:
        raise ConfigError(f"{source}: 'viewpoints.azimuth_step_deg' must be a multiple of 30 that "
                          f"divides 360 (the yaw grid, see avr/aor/recognition.py), got {step}")
    tstep = cfg.perception.train_azimuth_step_deg
    if tstep <= 0 or 360.0 % tstep > 1e-9:
        raise ConfigError(f"{source}: 'perception.train_azimuth_step_deg' must divide 360, got {tstep}")
    for key, els in (("viewpoints.elevations_deg", cfg.viewpoints.elevations_deg),
                     ("perception.train_elevations_deg", cfg.perception.train_elevations_deg)):
        if not els or not all(isinstance(e, (int, float)) and 0 < e < 90 for e in els):
            raise ConfigError(f"{source}: '{key}' must be a non-empty list of angles in (0, 90)")
    positive = {"training.scans": cfg.training.scans,
                "eval.runs": cfg.eval.runs, "eval.test_scans": cfg.eval.test_scans,
                "eval.horizon": cfg.eval.horizon, "obs.yaw_bins": cfg.obs.yaw_bins,
                "solver.timeout": cfg.solver.timeout, "viewpoints.radius": cfg.viewpoints.radius,
                "obs.laplace": cfg.obs.laplace}
    for key, value in positive.items():
        if not value > 0:
            raise ConfigError(f"{source}: '{key}' must be > 0, got {value!r}")
    if not 0 < cfg.solver.discount <= 1:
        raise ConfigError(f"{source}: 'solver.discount' must be in (0, 1], got {cfg.solver.discount}")
    if cfg.cost.wrong_class <= cfg.cost.orientation_weight * 3.141592653589793:
        raise ConfigError(f"{source}: 'cost.wrong_class' ({cfg.cost.wrong_class}) must exceed "
                          f"pi * 'cost.orientation_weight' (the paper's K < K*)")
    for key in ("lambda_m", "lambda_e"):
        if getattr(cfg.proposed, key) < 0:
            raise ConfigError(f"{source}: 'proposed.{key}' must be >= 0")
    for key, value in (("nvp.measurement_cost", cfg.nvp.measurement_cost),
                       ("nvp.wrong_cost", cfg.nvp.wrong_cost), ("nvp.timeout", cfg.nvp.timeout),
                       ("eval.plan_grid_m", cfg.eval.plan_grid_m),
                       ("eval.overview_radius", cfg.eval.overview_radius)):
        if not value > 0:
            raise ConfigError(f"{source}: '{key}' must be > 0, got {value!r}")
    for key, seeds in (("eval.seeds", cfg.eval.seeds), ("tune.seeds", cfg.tune.seeds)):
        if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
            raise ConfigError(f"{source}: '{key}' must be a list of integers, got {seeds!r}")
    if not cfg.eval.seeds:
        raise ConfigError(f"{source}: 'eval.seeds' must not be empty")
    overlap = set(cfg.eval.seeds) & set(cfg.tune.seeds)
    if overlap:
        raise ConfigError(f"{source}: 'tune.seeds' and 'eval.seeds' share {sorted(overlap)}: lambda "
                          f"must be chosen on held-out seeds")
    if cfg.tune.seeds and (cfg.tune.runs < 1 or not cfg.tune.lambda_scales
                           or not all(isinstance(x, (int, float)) and x >= 0
                                      for x in cfg.tune.lambda_scales)):
        raise ConfigError(f"{source}: 'tune.runs' must be >= 1 and 'tune.lambda_scales' a non-empty "
                          f"list of numbers >= 0")
    if not all(isinstance(x, (int, float)) and x >= 0 for x in cfg.pareto.scan_costs):
        raise ConfigError(f"{source}: 'pareto.scan_costs' must be numbers >= 0")
    if not cfg.eval.overview_azimuths_deg:
        raise ConfigError(f"{source}: 'eval.overview_azimuths_deg' must not be empty")
    if not 0 <= cfg.eval.yaw_grid_margin_deg < 15:
        raise ConfigError(f"{source}: 'eval.yaw_grid_margin_deg' must be in [0, 15), got "
                          f"{cfg.eval.yaw_grid_margin_deg}")
    if not 0 <= cfg.perception.instance_jitter < 0.4:
        raise ConfigError(f"{source}: 'perception.instance_jitter' must be in [0, 0.4), got "
                          f"{cfg.perception.instance_jitter}")
    if len(cfg.robot.base) != 3 or len(cfg.eval.target_position) != 2:
        raise ConfigError(f"{source}: 'robot.base' must be [x, y, z] and 'eval.target_position' [x, y]")


def section(cfg: Config, *names) -> dict:
    """Plain-dict view of config sections, for cache keys."""
    out = {}
    for n in names:
        v = getattr(cfg, n)
        out[n] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out
