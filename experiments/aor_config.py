"""Configuration of the paper-2 experiment (configs/aor*.yaml) as frozen dataclasses.

Files are read and validated by avr.config (pydantic schema `AORConfig`, the one config system
of avr): an unknown key, a wrong type or a bad value raises ConfigError naming the file, line,
dotted key and value; `--set a.b=value` overrides go through the same checks. The validated
config is returned as the frozen dataclasses below (field for field the schema's,
tests/test_config.py checks), the form experiments/aor.py passes on and hashes into its cache
keys.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from avr import config as _avr_config

# "FILE:LINE: 'dotted.key' = value: message"
ConfigError = _avr_config.ConfigError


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
class PureSolverConfig:
    """avr.aor.run's in-graph solve (not used by experiments.aor's host solver; not in its cache
    keys)."""
    steps: int = 32                  # rounds ...
    trials: int = 8                  # ... of this many trials ...
    depth: Optional[int] = 32        # ... of this depth (an episode has <= eval.horizon + 1 scans)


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
    pure_solver: PureSolverConfig = field(default_factory=PureSolverConfig)
    nvp: NvpConfig = field(default_factory=NvpConfig)
    tune: TuneConfig = field(default_factory=TuneConfig)
    pareto: ParetoConfig = field(default_factory=ParetoConfig)
    greedy: GreedyConfig = field(default_factory=GreedyConfig)
    random: RandomConfig = field(default_factory=RandomConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def load_config(path, overrides=()) -> Config:
    """Read a YAML config, apply dotted `overrides` ("eval.runs=50"), validate (avr.config's
    AORConfig: types, ranges, class names, the cross-field rules), return Config."""
    return _avr_config.to_dataclass(_avr_config.load(path, _avr_config.AORConfig, overrides), Config)


def as_config(cfg) -> Config:
    """A Config from a Config or a validated avr.config.AORConfig."""
    if isinstance(cfg, Config):
        return cfg
    if isinstance(cfg, _avr_config.AORConfig):
        return _avr_config.to_dataclass(cfg, Config)
    raise TypeError(f"as_config: expected Config or AORConfig, got {type(cfg).__name__}")


def section(cfg: Config, *names) -> dict:
    """Plain-dict view of config sections, for cache keys."""
    out = {}
    for n in names:
        v = getattr(cfg, n)
        out[n] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out
